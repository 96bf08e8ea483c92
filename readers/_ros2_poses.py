"""Struct-based CDR parsers for the ROS 2 pose messages: TFMessage, Odometry, PoseStamped.

`mcap_ros2` decodes a message generically, field by field in Python (~13 us for a one-transform
TFMessage here); these read the few fields a pose needs with a handful of `struct` calls (~2 us),
straight into the (parent, child, t_ns, quat xyzw, translation) samples of `readers.poses`.

They are used only where they are sure to read what `mcap_ros2` would: the channel's schema must
be the standard definition (`standard_layout`: field names and types compared, comments,
defaults and constants ignored), and the message plain CDR, little- or big-endian (encapsulation
0x0000 / 0x0001). Anything else (another encapsulation, a customised definition under a standard
name) is left to `mcap_ros2` (the parser returns None / `parser_for` returns None).

CDR (XCDR1): after the 4-byte encapsulation header, each primitive is aligned to its size
(float64 to 8) counted from the end of that header; a string is a uint32 length (counting its
NUL) then the bytes; a sequence is a uint32 count then the items. A message too short for what
it declares raises `DecodeError`.
"""

from __future__ import annotations

import re
import struct
from typing import Callable

from workbench.errors import DecodeError

__all__ = ["parser_for", "standard_layout"]

BODY = "<body>"  # readers.poses.BODY (kept here to avoid an import cycle)

Sample = tuple  # (parent, child, t_ns, (qx, qy, qz, qw), (tx, ty, tz))
Parser = Callable[[bytes | memoryview], "list[Sample] | None"]

_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string", "wstring"}
_F3 = [("float64", "x"), ("float64", "y"), ("float64", "z")]
_TIME = [("int32", "sec"), ("uint32", "nanosec")]
_COMMON = {
    "builtin_interfaces/Time": _TIME,
    "std_msgs/Header": [("builtin_interfaces/Time", "stamp"), ("string", "frame_id")],
    "geometry_msgs/Vector3": _F3,
    "geometry_msgs/Point": _F3,
    "geometry_msgs/Quaternion": _F3 + [("float64", "w")],
    "geometry_msgs/Pose": [("geometry_msgs/Point", "position"),
                           ("geometry_msgs/Quaternion", "orientation")],
}
# What each supported message needs, sub-messages included (rosbag2 may leave out the builtin
# Time, which mcap_ros2 knows by itself).
_STANDARD = {
    "tf2_msgs/TFMessage": {
        "tf2_msgs/TFMessage": [("geometry_msgs/TransformStamped[]", "transforms")],
        "geometry_msgs/TransformStamped": [("std_msgs/Header", "header"),
                                           ("string", "child_frame_id"),
                                           ("geometry_msgs/Transform", "transform")],
        "geometry_msgs/Transform": [("geometry_msgs/Vector3", "translation"),
                                    ("geometry_msgs/Quaternion", "rotation")],
    },
    "nav_msgs/Odometry": {
        "nav_msgs/Odometry": [("std_msgs/Header", "header"), ("string", "child_frame_id"),
                              ("geometry_msgs/PoseWithCovariance", "pose"),
                              ("geometry_msgs/TwistWithCovariance", "twist")],
        "geometry_msgs/PoseWithCovariance": [("geometry_msgs/Pose", "pose"),
                                             ("float64[36]", "covariance")],
        "geometry_msgs/TwistWithCovariance": [("geometry_msgs/Twist", "twist"),
                                              ("float64[36]", "covariance")],
        "geometry_msgs/Twist": [("geometry_msgs/Vector3", "linear"),
                                ("geometry_msgs/Vector3", "angular")],
    },
    "geometry_msgs/PoseStamped": {
        "geometry_msgs/PoseStamped": [("std_msgs/Header", "header"),
                                      ("geometry_msgs/Pose", "pose")],
    },
}


def _short(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) > 1 else name


def _norm_type(token: str, package: str) -> str:
    base, bracket, rest = token.partition("[")
    if base in _PRIMITIVES or base.startswith(("string<", "wstring<")):
        base = base.split("<")[0]
    elif base == "Header":
        base = "std_msgs/Header"  # rosidl's one special case
    elif "/" not in base:
        base = f"{package}/{base}"
    else:
        base = _short(base)
    return base + bracket + rest


def _sections(schema_name: str, text: str) -> dict[str, list[tuple[str, str]]]:
    """{message type: [(normalised field type, field name), ...]} of a concatenated schema."""
    out = {}
    for part in re.split(r"^={3,}\s*$", text, flags=re.MULTILINE):
        lines = [ln.split("#", 1)[0].strip() for ln in part.splitlines()]
        lines = [ln for ln in lines if ln]
        name = _short(schema_name)
        if lines and lines[0].startswith("MSG:"):
            name = _short(lines.pop(0)[4:].strip())
        package = name.split("/")[0]
        fields = []
        for ln in lines:
            tokens = ln.split()
            constant = len(tokens) > 2 and tokens[2].startswith("=")
            if len(tokens) < 2 or "=" in tokens[1] or constant:
                continue  # a constant (`uint8 X=1`, `uint8 X = 1`), not a field
            fields.append((_norm_type(tokens[0], package), tokens[1]))
        out[name] = fields
    return out


def standard_layout(schema_name: str, schema_text: str) -> bool:
    """Whether the schema is the standard definition of a supported pose message."""
    want = _STANDARD.get(_short(schema_name))
    if want is None:
        return False
    try:
        have = _sections(schema_name, schema_text)
    except (ValueError, IndexError):
        return False
    needed = _needed(want)
    for name, fields in {**_COMMON, **want}.items():
        got = have.get(name)
        if got is None and (name == "builtin_interfaces/Time" or name not in needed):
            continue
        if got != fields:
            return False
    return True


def _needed(want: dict) -> set[str]:
    """Every message type reachable from the supported message's own fields."""
    seen, todo = set(), [next(iter(want))]
    table = {**_COMMON, **want}
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo += [t.partition("[")[0] for t, _ in table.get(name, []) if "/" in t]
    return seen


class _Cursor:
    """Reads aligned CDR primitives from one message."""

    __slots__ = ("buf", "pos", "n", "e", "what")

    def __init__(self, buf, e: str, what: str) -> None:
        self.buf, self.pos, self.n, self.e, self.what = buf, 4, len(buf), e, what

    def _need(self, size: int, align: int) -> int:
        pos = 4 + ((self.pos - 4 + align - 1) & -align)
        if pos + size > self.n:
            raise DecodeError(f"{self.what}: message truncated ({self.n} bytes): {size} bytes "
                              f"expected at offset {pos}")
        self.pos = pos + size
        return pos

    def unpack(self, fmt: struct.Struct, align: int) -> tuple:
        return fmt.unpack_from(self.buf, self._need(fmt.size, align))

    def string(self) -> str:
        (length,) = self.unpack(_U32[self.e], 4)
        start = self._need(length, 1)
        raw = bytes(self.buf[start:start + max(0, length - 1)])  # without the NUL
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise DecodeError(f"{self.what}: a string at offset {start} is not UTF-8 ({exc})") \
                from None


def _formats(fmt: str) -> dict[str, struct.Struct]:
    return {e: struct.Struct(e + fmt) for e in "<>"}


_U32, _STAMP, _POSE7 = _formats("I"), _formats("iI"), _formats("7d")
_ODOM_TAIL = 8 * (36 + 6 + 36)  # bytes after Odometry's pose: covariance, twist, covariance


def _header(c: _Cursor) -> tuple[int, str]:
    sec, nsec = c.unpack(_STAMP[c.e], 4)
    return sec * 1_000_000_000 + nsec, c.string()


def _cursor(data, what: str) -> _Cursor | None:
    if len(data) < 4:
        raise DecodeError(f"{what}: message of {len(data)} bytes; expected at least the 4-byte "
                          f"CDR encapsulation header")
    if data[0] != 0 or data[1] not in (0, 1):
        return None  # not plain CDR: left to mcap_ros2
    return _Cursor(data, "<" if data[1] == 1 else ">", what)


def parse_tf(data) -> list[Sample] | None:
    """TFMessage -> one sample per transform; None when not plain CDR."""
    c = _cursor(data, "TFMessage")
    if c is None:
        return None
    (count,) = c.unpack(_U32[c.e], 4)
    if count > c.n // 32:  # each transform takes more than 32 bytes
        raise DecodeError(f"TFMessage: {count} transforms declared in {c.n} bytes")
    out = []
    for _ in range(count):
        t_ns, parent = _header(c)
        child = c.string()
        tx, ty, tz, qx, qy, qz, qw = c.unpack(_POSE7[c.e], 8)
        out.append((parent, child, t_ns, (qx, qy, qz, qw), (tx, ty, tz)))
    return out


def _parse_pose(data, what: str, has_child: bool) -> list[Sample] | None:
    c = _cursor(data, what)
    if c is None:
        return None
    t_ns, parent = _header(c)
    child = (c.string() or BODY) if has_child else BODY
    px, py, pz, qx, qy, qz, qw = c.unpack(_POSE7[c.e], 8)
    if has_child:  # the rest must be there too, as mcap_ros2 would read it
        c._need(_ODOM_TAIL, 8)
    return [(parent, child, t_ns, (qx, qy, qz, qw), (px, py, pz))]


def parse_odometry(data) -> list[Sample] | None:
    """Odometry -> [(frame_id, child_frame_id or BODY, t, pose.pose)]; None when not plain CDR."""
    return _parse_pose(data, "Odometry", True)


def parse_pose_stamped(data) -> list[Sample] | None:
    """PoseStamped -> [(frame_id, BODY, t, pose)]; None when not plain CDR."""
    return _parse_pose(data, "PoseStamped", False)


_PARSERS = {"tf2_msgs/TFMessage": parse_tf, "nav_msgs/Odometry": parse_odometry,
            "geometry_msgs/PoseStamped": parse_pose_stamped}


def parser_for(schema_name: str, schema_text: str, message_encoding: str) -> Parser | None:
    """The fast parser for a channel, or None when `mcap_ros2` must decode it."""
    if message_encoding != "cdr" or not standard_layout(schema_name, schema_text):
        return None
    return _PARSERS[_short(schema_name)]
