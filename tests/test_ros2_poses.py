"""The struct-based pose parsers read what mcap_ros2 reads, and leave it what they do not know."""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.records import Channel, Message, Schema
from mcap_ros2._cdr import CdrWriter, EncapsulationKind
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from readers._ros2_poses import parse_tf, parser_for, standard_layout
from readers.poses import PoseMessageReader, _ros_odom, _ros_pose, _ros_tf
from readers.ros2_msgdefs import msgdef
from workbench.errors import DecodeError

TF, ODOM, POSE = "tf2_msgs/msg/TFMessage", "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped"
EXTRACT = {TF: _ros_tf, ODOM: _ros_odom, POSE: _ros_pose}

# A TFMessage definition as rosbag2 (Humble) stores it: comments, defaults, every section.
ROSBAG2_TF = """geometry_msgs/TransformStamped[] transforms

================================================================================
MSG: geometry_msgs/TransformStamped
# This expresses a transform from coordinate frame header.frame_id
# to the coordinate frame child_frame_id at the time of header.stamp
std_msgs/Header header
# The frame id of the child frame to which this transform points.
string child_frame_id
Transform transform

================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp  # Two-integer timestamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec

================================================================================
MSG: geometry_msgs/Transform
Vector3 translation
Quaternion rotation

================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z

================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""


def _stamp(rng) -> dict:
    return {"sec": int(rng.integers(-2**31, 2**31)), "nanosec": int(rng.integers(0, 10**9))}


def _frame(rng) -> str:
    n = int(rng.choice([0, 1, 3, 17, 300]))
    return "".join(rng.choice(list("abc_/éü9"), n))


def _tf_msg(rng, n: int) -> dict:
    return {"transforms": [{
        "header": {"stamp": _stamp(rng), "frame_id": _frame(rng)},
        "child_frame_id": _frame(rng),
        "transform": {"translation": dict(zip("xyz", rng.normal(0, 1e3, 3).tolist())),
                      "rotation": dict(zip("xyzw", rng.normal(0, 1, 4).tolist()))},
    } for _ in range(n)]}


def _pose(rng) -> dict:
    return {"position": dict(zip("xyz", rng.normal(0, 1e3, 3).tolist())),
            "orientation": dict(zip("xyzw", rng.normal(0, 1, 4).tolist()))}


def _reference(datatype: str, data: bytes) -> list:
    return EXTRACT[datatype](generate_dynamic(datatype, msgdef(datatype))[datatype](data))


def _encode(datatype: str, msg: dict) -> bytes:
    return serialize_dynamic(datatype, msgdef(datatype))[datatype](msg)


def _tf_big_endian(msg: dict) -> bytes:
    buf = io.BytesIO()
    w = CdrWriter(buf, EncapsulationKind.CDR_BE)
    w.write_uint32(len(msg["transforms"]))
    for tr in msg["transforms"]:
        w.write_int32(tr["header"]["stamp"]["sec"])
        w.write_uint32(tr["header"]["stamp"]["nanosec"])
        w.write_string(tr["header"]["frame_id"])
        w.write_string(tr["child_frame_id"])
        for key, names in (("translation", "xyz"), ("rotation", "xyzw")):
            for k in names:
                w.write_float64(tr["transform"][key][k])
    return buf.getvalue()


def _fast(datatype: str):
    parser = parser_for(datatype, msgdef(datatype), "cdr")
    assert parser is not None
    return parser


def test_tf_matches_mcap_ros2_on_generated_messages():
    """0-6 transforms, empty to 300-character (non-ASCII) frame ids: the same samples."""
    rng = np.random.default_rng(0)
    for i in range(300):
        data = _encode(TF, _tf_msg(rng, i % 7))
        assert _fast(TF)(data) == _reference(TF, data)


@pytest.mark.parametrize("datatype", [ODOM, POSE])
def test_odometry_and_pose_stamped_match_mcap_ros2(datatype):
    """Header, child frame (Odometry; empty -> the unnamed body) and pose read alike."""
    rng = np.random.default_rng(1)
    for i in range(100):
        msg = {"header": {"stamp": _stamp(rng), "frame_id": _frame(rng)}, "pose": _pose(rng)}
        if datatype == ODOM:
            msg = {**msg, "child_frame_id": _frame(rng) if i % 3 else "",
                   "pose": {"pose": msg["pose"], "covariance": rng.normal(size=36).tolist()},
                   "twist": {"twist": {"linear": dict(zip("xyz", rng.normal(size=3).tolist())),
                                       "angular": dict(zip("xyz", rng.normal(size=3).tolist()))},
                             "covariance": rng.normal(size=36).tolist()}}
        data = _encode(datatype, msg)
        assert _fast(datatype)(data) == _reference(datatype, data)


def test_big_endian_tf_matches_mcap_ros2():
    """Big-endian CDR (encapsulation 0x0000) is read too, to the same samples."""
    rng = np.random.default_rng(2)
    for i in range(50):
        data = _tf_big_endian(_tf_msg(rng, i % 4))
        assert data[:2] == b"\x00\x00"
        assert _fast(TF)(data) == _reference(TF, data)


def test_empty_tf_has_no_samples():
    """A TFMessage without transforms gives an empty list (not None: it was understood)."""
    assert _fast(TF)(_encode(TF, {"transforms": []})) == []


@pytest.mark.parametrize("datatype", [TF, ODOM, POSE])
def test_truncated_message_is_a_decode_error(datatype):
    """Every cut-off prefix of a message raises DecodeError, never another exception."""
    rng = np.random.default_rng(3)
    if datatype == TF:
        data = _encode(TF, _tf_msg(rng, 2))
    else:
        base = {"header": {"stamp": _stamp(rng), "frame_id": "odom"}, "pose": _pose(rng)}
        if datatype == ODOM:
            base = {**base, "child_frame_id": "base", "pose": {"pose": base["pose"]}}
        data = _encode(datatype, base)
    for n in range(len(data)):
        with pytest.raises(DecodeError):
            _fast(datatype)(data[:n])


def test_absurd_transform_count_is_a_decode_error():
    """A count that cannot fit in the message is refused before any allocation."""
    with pytest.raises(DecodeError, match="transforms declared"):
        parse_tf(b"\x00\x01\x00\x00" + (2**31).to_bytes(4, "little") + bytes(64))


def test_other_encapsulations_are_left_to_mcap_ros2():
    """Parameter-list or XCDR2 encapsulations are not parsed here (None: decode elsewhere)."""
    data = _encode(TF, _tf_msg(np.random.default_rng(4), 1))
    for kind in (b"\x00\x03", b"\x00\x07", b"\x01\x01"):
        assert parse_tf(kind + data[2:]) is None


def test_rosbag2_definition_is_standard_and_custom_ones_are_not():
    """Comments, defaults and Time sections do not matter; a changed field does."""
    assert standard_layout(TF, ROSBAG2_TF)
    assert standard_layout("tf2_msgs/TFMessage", msgdef(TF))
    assert not standard_layout(TF, ROSBAG2_TF.replace("float64 z 0", "float32 z 0"))
    assert not standard_layout(TF, ROSBAG2_TF.replace("string child_frame_id",
                                                      "string child_frame_id\nuint8 flags"))
    assert parser_for(TF, msgdef(TF), "json") is None


def _record(datatype: str, text: str, data: bytes):
    schema = Schema(id=1, name=datatype, encoding="ros2msg", data=text.encode())
    channel = Channel(id=1, topic="/tf", message_encoding="cdr", metadata={}, schema_id=1)
    return schema, channel, Message(channel_id=1, log_time=7, data=data, publish_time=7,
                                    sequence=0)


def test_reader_decodes_a_custom_definition_with_mcap_ros2():
    """A TFMessage whose definition differs from the standard one is still read correctly."""
    text = msgdef(TF).replace("string child_frame_id\n", "string child_frame_id\nuint32 flags\n")
    msg = _tf_msg(np.random.default_rng(5), 2)
    for tr in msg["transforms"]:
        tr["flags"] = 7
    data = serialize_dynamic(TF, text)[TF](msg)
    want = _ros_tf(generate_dynamic(TF, text)[TF](data))
    assert PoseMessageReader().samples(*_record(TF, text, data)) == want


def test_reader_names_the_channel_of_a_truncated_message():
    """Through PoseMessageReader a cut-off TFMessage is a DecodeError with topic and time."""
    data = _encode(TF, _tf_msg(np.random.default_rng(6), 1))
    with pytest.raises(DecodeError, match="/tf.*log time 7"):
        PoseMessageReader().samples(*_record(TF, msgdef(TF), data[:-3]))
