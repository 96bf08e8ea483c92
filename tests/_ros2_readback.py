"""Read a ROS 2 MCAP log back with the stock `mcap` reader only (independent of `readers/`)."""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from readers.transforms import from_quat_xyzw

_NP = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


def read_ros2(path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time_ns, message)] in log-time order: cdr decoded, json as a dict."""
    out = defaultdict(list)
    decode = DecoderFactory()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                msg = json.loads(message.data)
            else:
                msg = decode.decoder_for(channel.message_encoding, schema)(message.data)
            out[channel.topic].append((message.log_time, msg))
    return dict(out)


def read_metadata(path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def cloud_array(msg) -> np.ndarray:
    """Structured array of a decoded PointCloud2 (little-endian, count 1 fields)."""
    dtype = np.dtype({"names": [f.name for f in msg.fields],
                      "formats": [_NP[f.datatype] for f in msg.fields],
                      "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    return np.frombuffer(bytes(msg.data), dtype=dtype, count=msg.width * msg.height)


def tf_pose(transform_stamped) -> np.ndarray:
    """parent_from_child (4, 4) of a decoded geometry_msgs/TransformStamped."""
    tr, q = transform_stamped.transform.translation, transform_stamped.transform.rotation
    return from_quat_xyzw([q.x, q.y, q.z, q.w], [tr.x, tr.y, tr.z])
