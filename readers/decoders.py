"""The point-cloud decoders, in one list. A new encoding is one `CloudDecoder` object added here
(or passed to `open_log(decoders=...)`): nothing else needs to change."""

from __future__ import annotations

from typing import Sequence

from readers.cloud import CloudDecoder
from readers.foxglove_cloud import FoxglovePointCloudDecoder
from readers.pointcloud2 import PointCloud2Decoder, PointCloud2Ros1Decoder

__all__ = ["DECODERS", "find_decoder", "looks_like_cloud"]

DECODERS: tuple[CloudDecoder, ...] = (PointCloud2Decoder(), PointCloud2Ros1Decoder(),
                                      FoxglovePointCloudDecoder())


def find_decoder(schema_encoding: str, schema_name: str,
                 decoders: Sequence[CloudDecoder] = DECODERS) -> CloudDecoder | None:
    for d in decoders:
        if d.schema_encoding == schema_encoding and schema_name in d.schema_names:
            return d
    return None


def looks_like_cloud(schema_name: str) -> bool:
    """A schema we cannot decode but that is probably a point cloud (for a helpful error)."""
    return "pointcloud" in schema_name.replace("_", "").lower()
