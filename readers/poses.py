"""Pose sources: which channels carry ego poses, and how their messages feed a `FrameGraph`.

Supported (schema encoding, schema name):
- `tf2_msgs/msg/TFMessage` (ROS 2): every transform is a `parent_from_child` edge. Topics whose
  name ends in `tf_static` are static mounts.
- `foxglove.FrameTransform` / `foxglove.FrameTransforms` (protobuf): edges, like `/tf`.
- `nav_msgs/msg/Odometry`: edge `header.frame_id -> child_frame_id` (pose.pose).
- `geometry_msgs/msg/PoseStamped`, `foxglove.PoseInFrame`: the pose of an unnamed body in
  `frame_id`. The body is named `BODY`; the log reader ties it to the top of the LiDAR frame's
  static mount chain (lidar -> base_link on /tf_static gives base_link), or to the LiDAR frame
  itself when it has no mount.
`foxglove.PosesInFrame` is a path (many poses at one time), not an ego pose: it is not a source.
ROS 1 (`ros1msg` schemas, `ros1` messages) has the same sources under their ROS 1 names
(`tf2_msgs/TFMessage`, and `tf/tfMessage` of the older tf package, `nav_msgs/Odometry`,
`geometry_msgs/PoseStamped`), decoded by `mcap_ros1`; its stamps are `secs`/`nsecs`.

Frame ids lose a leading "/" (ROS 1 style), as tf2 does. An all-zero protobuf quaternion is the
proto3 default for "unset" and is read as identity.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from readers.framegraph import FrameGraph
from workbench.errors import DecodeError, PoseError

__all__ = ["BODY", "PoseKind", "PoseSource", "PoseMessageReader", "pose_candidates",
           "transform_kind", "clean_frame"]

BODY = "<body>"


class PoseKind(enum.Enum):
    TF = "tf"
    ODOMETRY = "odometry"
    POSE_STAMPED = "pose_stamped"
    POSE_IN_FRAME = "pose_in_frame"
    NONE = "none"  # no ego motion: every sweep gets the identity pose (`pose_source="none"`)


_ROS_TF = ("ros2msg", "tf2_msgs/msg/TFMessage")
_FOX_TF = ("protobuf", "foxglove.FrameTransform")
_FOX_TFS = ("protobuf", "foxglove.FrameTransforms")
_ROS1_NAMES = {  # ROS 1 schema name -> the kind of pose it carries
    "tf2_msgs/TFMessage": PoseKind.TF, "tf/tfMessage": PoseKind.TF,
    "nav_msgs/Odometry": PoseKind.ODOMETRY, "geometry_msgs/PoseStamped": PoseKind.POSE_STAMPED,
}
_SCHEMA_KINDS = {
    **{("ros1msg", name): kind for name, kind in _ROS1_NAMES.items()},
    _ROS_TF: PoseKind.TF,
    ("ros2msg", "tf2_msgs/TFMessage"): PoseKind.TF,
    _FOX_TF: PoseKind.TF,
    _FOX_TFS: PoseKind.TF,
    ("ros2msg", "nav_msgs/msg/Odometry"): PoseKind.ODOMETRY,
    ("ros2msg", "nav_msgs/Odometry"): PoseKind.ODOMETRY,
    ("ros2msg", "geometry_msgs/msg/PoseStamped"): PoseKind.POSE_STAMPED,
    ("ros2msg", "geometry_msgs/PoseStamped"): PoseKind.POSE_STAMPED,
    ("protobuf", "foxglove.PoseInFrame"): PoseKind.POSE_IN_FRAME,
}


def transform_kind(schema_encoding: str, schema_name: str) -> PoseKind | None:
    return _SCHEMA_KINDS.get((schema_encoding, schema_name))


def clean_frame(frame_id: str) -> str:
    return frame_id[1:] if frame_id.startswith("/") else frame_id


def _is_static_topic(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


@dataclass(frozen=True)
class PoseSource:
    """A chosen pose source. `name` is what a user passes as `pose_source` ("tf" or a topic);
    `topics` are every topic read for it (a pose topic brings the static mounts along)."""

    kind: PoseKind
    name: str
    topics: tuple[str, ...]

    def describe(self) -> str:
        if self.kind is PoseKind.TF:
            return f"tf: transform tree from {', '.join(self.topics)}"
        mounts = [t for t in self.topics if t != self.name]
        extra = f" (+ mounts from {', '.join(mounts)})" if mounts else ""
        return f"{self.kind.value}: {self.name}{extra}"


def pose_candidates(channels: Iterable[tuple[str, str, str]]) -> list[PoseSource]:
    """Pose sources among (topic, schema encoding, schema name) channels: one `tf` source when
    any non-static transform topic exists, plus one per Odometry/PoseStamped/PoseInFrame topic."""
    tf_topics, static_topics, others = [], [], []
    for topic, enc, name in channels:
        kind = transform_kind(enc, name)
        if kind is PoseKind.TF:
            (static_topics if _is_static_topic(topic) else tf_topics).append(topic)
        elif kind is not None:
            others.append((kind, topic))
    out = []
    if tf_topics:
        out.append(PoseSource(PoseKind.TF, "tf", tuple(sorted(tf_topics + static_topics))))
    for kind, topic in sorted(others, key=lambda x: x[1]):
        out.append(PoseSource(kind, topic, (topic, *sorted(static_topics))))
    return out


def _ros_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _ros1_ns(stamp) -> int:  # genpy's Time
    return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)


def _pb_ns(ts) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def _q(r, protobuf: bool) -> tuple:
    q = (r.x, r.y, r.z, r.w)
    if protobuf and q == (0.0, 0.0, 0.0, 0.0):
        return (0.0, 0.0, 0.0, 1.0)  # proto3 default of an unset Quaternion
    return q


def _v(v) -> tuple:
    return (v.x, v.y, v.z)


# Each extractor: decoded message -> [(parent, child, t_ns, q_xyzw, t_xyz)]. The ROS ones
# take the stamp reader too: ROS 2 and ROS 1 messages differ only in their time fields.
def _ros_tf(m, ns=_ros_ns) -> list:
    return [(tr.header.frame_id, tr.child_frame_id, ns(tr.header.stamp),
             _q(tr.transform.rotation, False), _v(tr.transform.translation))
            for tr in m.transforms]


def _ros_odom(m, ns=_ros_ns) -> list:
    p = m.pose.pose
    return [(m.header.frame_id, m.child_frame_id or BODY, ns(m.header.stamp),
             _q(p.orientation, False), _v(p.position))]


def _ros_pose(m, ns=_ros_ns) -> list:
    return [(m.header.frame_id, BODY, ns(m.header.stamp), _q(m.pose.orientation, False),
             _v(m.pose.position))]


def _fox_tf(m) -> list:
    return [(m.parent_frame_id, m.child_frame_id, _pb_ns(m.timestamp), _q(m.rotation, True),
             _v(m.translation))]


def _fox_tfs(m) -> list:
    return [e for tr in m.transforms for e in _fox_tf(tr)]


def _fox_pose(m) -> list:
    return [(m.frame_id, BODY, _pb_ns(m.timestamp), _q(m.pose.orientation, True),
             _v(m.pose.position))]


_ROS_BY_KIND = {PoseKind.TF: _ros_tf, PoseKind.ODOMETRY: _ros_odom,
                PoseKind.POSE_STAMPED: _ros_pose}
_EXTRACTORS: dict[tuple[str, str], Callable[[Any], list]] = {
    _ROS_TF: _ros_tf, ("ros2msg", "tf2_msgs/TFMessage"): _ros_tf,
    ("ros2msg", "nav_msgs/msg/Odometry"): _ros_odom, ("ros2msg", "nav_msgs/Odometry"): _ros_odom,
    ("ros2msg", "geometry_msgs/msg/PoseStamped"): _ros_pose,
    ("ros2msg", "geometry_msgs/PoseStamped"): _ros_pose,
    _FOX_TF: _fox_tf, _FOX_TFS: _fox_tfs, ("protobuf", "foxglove.PoseInFrame"): _fox_pose,
    **{("ros1msg", name): functools.partial(_ROS_BY_KIND[kind], ns=_ros1_ns)
       for name, kind in _ROS1_NAMES.items()},
}


class PoseMessageReader:
    """Decodes pose messages (any supported schema) and adds their samples to a `FrameGraph`."""

    def __init__(self) -> None:
        from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
        from mcap_ros1.decoder import DecoderFactory as Ros1Decoders
        from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

        self._factories = (Ros2Decoders(), Ros1Decoders(), ProtobufDecoders())
        self._decoders: dict[int, tuple[Callable, Callable]] = {}

    def _decoder(self, schema, channel) -> tuple[Callable, Callable]:
        key = (schema.encoding, schema.name)
        if key not in _EXTRACTORS:
            raise DecodeError(f"channel {channel.topic}: schema {schema.name!r} "
                              f"({schema.encoding}) is not a pose schema")
        for factory in self._factories:
            decode = factory.decoder_for(channel.message_encoding, schema)
            if decode is not None:
                return decode, _EXTRACTORS[key]
        raise DecodeError(f"channel {channel.topic}: cannot decode message encoding "
                          f"{channel.message_encoding!r} for schema {schema.name!r}")

    def add(self, graph: FrameGraph, schema, channel, message) -> int:
        """Add one message's transforms to `graph`; returns how many were added."""
        return self.add_samples(graph, channel, self.samples(schema, channel, message))

    def samples(self, schema, channel, message) -> list:
        """Decode one message into its (parent, child, t_ns, quat xyzw, translation) samples
        (no graph needed: a reading thread can decode ahead of `add_samples`)."""
        entry = self._decoders.get(channel.id)
        if entry is None:
            entry = self._decoders[channel.id] = self._decoder(schema, channel)
        decode, extract = entry
        try:
            samples = extract(decode(message.data))
        except (PoseError, DecodeError):
            raise
        except Exception as e:  # a malformed payload surfaces from deep inside the decoder
            raise DecodeError(f"channel {channel.topic}: cannot decode {schema.name} message at "
                              f"log time {message.log_time} ns: {e}") from e
        return samples

    def add_samples(self, graph: FrameGraph, channel, samples: list) -> int:
        """Add samples from `samples` to `graph`; returns how many were added."""
        static = _is_static_topic(channel.topic)
        for parent, child, t_ns, q, t in samples:
            graph.add(clean_frame(parent), clean_frame(child), t_ns, q, t, static=static)
        return len(samples)
