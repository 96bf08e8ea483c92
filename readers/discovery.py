"""Which channels of a log are LiDAR clouds and which are pose sources, and picking one of each.

Topics under `/gt/` and `/motion/` are the project's own ground-truth and output channels
(`readers.groundtruth`, DESIGN §4): they are never LiDAR candidates, so an annotated or simulated
log still auto-detects its one input cloud.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from readers.cloud import CloudDecoder
from readers.decoders import find_decoder, looks_like_cloud
from readers.mcap_io import McapSource
from readers.poses import PoseSource, pose_candidates, transform_kind
from workbench.errors import AmbiguousSourceError, SourceNotFoundError, UnknownSchemaError

__all__ = ["Candidates", "ChannelInfo", "LidarCandidate", "OWN_PREFIXES", "list_channels",
           "find_candidates", "select_lidar", "select_pose_source"]

OWN_PREFIXES = ("/gt/", "/motion/")


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema_encoding: str
    schema_name: str
    message_encoding: str
    message_count: int | None  # None when the log has no statistics


@dataclass(frozen=True)
class LidarCandidate:
    topic: str
    schema_name: str
    schema_encoding: str
    message_count: int | None


@dataclass(frozen=True)
class Candidates:
    """`lidar`: decodable cloud topics; `undecodable`: topics that look like clouds but have no
    decoder; `poses`: pose sources (see `readers.poses.pose_candidates`)."""

    lidar: tuple[LidarCandidate, ...]
    undecodable: tuple[LidarCandidate, ...]
    poses: tuple[PoseSource, ...]


def list_channels(source: McapSource) -> list[ChannelInfo]:
    """The log's channels (from its summary, or from the recovery scan when it has none), with
    message counts where the log has statistics (else None: counting would read every chunk)."""
    counts = source.statistics.channel_message_counts if source.statistics else None
    out = []
    for cid, ch in source.channels.items():
        schema = source.schemas.get(ch.schema_id)
        out.append(ChannelInfo(ch.topic, schema.encoding if schema else "",
                               schema.name if schema else "", ch.message_encoding,
                               None if counts is None else counts.get(cid, 0)))
    return sorted(out, key=lambda c: c.topic)


def find_candidates(channels: Sequence[ChannelInfo],
                    decoders: Sequence[CloudDecoder]) -> Candidates:
    lidar, undecodable = [], []
    for c in channels:
        if c.topic.startswith(OWN_PREFIXES):
            continue
        cand = LidarCandidate(c.topic, c.schema_name, c.schema_encoding, c.message_count)
        if find_decoder(c.schema_encoding, c.schema_name, decoders) is not None:
            lidar.append(cand)
        elif looks_like_cloud(c.schema_name):
            undecodable.append(cand)
    poses = pose_candidates((c.topic, c.schema_encoding, c.schema_name) for c in channels)
    return Candidates(tuple(lidar), tuple(undecodable), tuple(poses))


def _known(decoders: Sequence[CloudDecoder]) -> str:
    return ", ".join(f"{n} ({d.schema_encoding})" for d in decoders for n in d.schema_names[:1])


def select_lidar(path, channels: Sequence[ChannelInfo], cands: Candidates,
                 decoders: Sequence[CloudDecoder], topic: str | None) -> ChannelInfo:
    by_topic = {c.topic: c for c in channels}
    if topic is not None:
        ch = by_topic.get(topic)
        if ch is None:
            raise SourceNotFoundError(
                f"{path}: no LiDAR topic {topic!r}; cloud topics are "
                f"{[c.topic for c in cands.lidar] or 'none'}, all topics {sorted(by_topic)}")
        if find_decoder(ch.schema_encoding, ch.schema_name, decoders) is None:
            raise UnknownSchemaError(
                f"{path}: topic {topic!r} has schema {ch.schema_name!r} ({ch.schema_encoding}); "
                f"expected a point-cloud schema: {_known(decoders)}")
        return ch
    if len(cands.lidar) == 1:
        return by_topic[cands.lidar[0].topic]
    if len(cands.lidar) > 1:
        raise AmbiguousSourceError(
            f"{path}: several LiDAR topics: "
            + ", ".join(f"{c.topic} ({c.schema_name})" for c in cands.lidar)
            + "; pick one with lidar_topic= (--lidar-topic)")
    if cands.undecodable:
        raise UnknownSchemaError(
            f"{path}: point-cloud topics with schemas we cannot decode: "
            + ", ".join(f"{c.topic} ({c.schema_name}, {c.schema_encoding})"
                        for c in cands.undecodable)
            + f"; supported: {_known(decoders)}")
    raise SourceNotFoundError(f"{path}: no LiDAR topic; expected a channel with one of "
                              f"{_known(decoders)}; topics are {sorted(by_topic) or 'none'}")


def select_pose_source(path, channels: Sequence[ChannelInfo], cands: Candidates,
                       name: str | None) -> PoseSource:
    if name is not None:
        for p in cands.poses:
            if p.name == name:
                return p
        ch = next((c for c in channels if c.topic == name), None)
        if ch is not None and transform_kind(ch.schema_encoding, ch.schema_name) is None:
            raise UnknownSchemaError(
                f"{path}: topic {name!r} has schema {ch.schema_name!r}; expected a pose schema "
                f"(TFMessage, Odometry, PoseStamped, foxglove FrameTransform(s)/PoseInFrame)")
        raise SourceNotFoundError(
            f"{path}: no pose source {name!r}; available: "
            f"{[p.name for p in cands.poses] or 'none'}")
    if len(cands.poses) == 1:
        return cands.poses[0]
    if len(cands.poses) > 1:
        raise AmbiguousSourceError(
            f"{path}: several pose sources: " + "; ".join(p.describe() for p in cands.poses)
            + "; pick one with pose_source= (--pose-source) by its name "
            + str([p.name for p in cands.poses]))
    raise SourceNotFoundError(
        f"{path}: no pose source; expected /tf (tf2_msgs/msg/TFMessage), nav_msgs/msg/Odometry, "
        f"geometry_msgs/msg/PoseStamped or foxglove FrameTransform(s)/PoseInFrame channels "
        f"(a /tf_static alone holds no motion)")
