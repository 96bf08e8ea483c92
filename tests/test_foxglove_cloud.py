"""foxglove.PointCloud decoding, and what its `pose` does to a sweep."""

from __future__ import annotations

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from google.protobuf.timestamp_pb2 import Timestamp

from readers import open_log
from readers.foxglove_cloud import decode_foxglove_pointcloud
from readers.transforms import from_xyz_yaw, to_quat_xyzw
from readers.writer import LogWriter
from tests._readers import cloud_dtype
from workbench.errors import DecodeError

T0 = 1_700_000_000_000_000_000
F32, F64, U8 = PackedElementField.FLOAT32, PackedElementField.FLOAT64, PackedElementField.UINT8


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 10**9, nanos=t_ns % 10**9)


def _cloud(t_ns: int, frame: str = "lidar", pose=None, n: int = 5) -> PointCloud:
    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<u1", 12),
                      ("range", "<f8", 16)], 24)
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = np.arange(1, n + 1), 2.0, -1.0
    a["intensity"], a["range"] = np.arange(n) * 50, 0.25
    msg = PointCloud(timestamp=_stamp(t_ns), frame_id=frame, point_stride=24, data=a.tobytes(),
                     fields=[PackedElementField(name="x", offset=0, type=F32),
                             PackedElementField(name="y", offset=4, type=F32),
                             PackedElementField(name="z", offset=8, type=F32),
                             PackedElementField(name="intensity", offset=12, type=U8),
                             PackedElementField(name="range", offset=16, type=F64)])
    if pose is not None:
        q, t = to_quat_xyzw(pose)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = t
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = q
    return msg


def test_fields_and_timestamp_decode():
    """Packed fields of mixed types decode to x, y, z, intensity, then the rest, at the stamp."""
    c = decode_foxglove_pointcloud(_cloud(T0 + 5).SerializeToString())
    assert c.t_ns == T0 + 5 and c.frame_id == "lidar"
    assert c.fields == ("x", "y", "z", "intensity", "range")
    np.testing.assert_array_equal(c.points[:, 0], [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(c.points[:, 3], [0, 50, 100, 150, 200])  # raw, not rescaled
    np.testing.assert_array_equal(c.points[:, 4], 0.25)
    assert c.frame_from_cloud is None


def test_pose_is_reported_as_frame_from_cloud():
    """A non-identity pose comes back as frame_from_cloud; the points stay as sent."""
    pose = from_xyz_yaw(1.0, 2.0, 0.5, 0.3)
    c = decode_foxglove_pointcloud(_cloud(T0, pose=pose).SerializeToString())
    np.testing.assert_allclose(c.frame_from_cloud, pose, atol=1e-12)
    np.testing.assert_array_equal(c.points[:, 0], [1, 2, 3, 4, 5])


@pytest.mark.parametrize("stride, data, expected", [
    (0, b"", "point_stride 0"),
    (24, b"\0" * 25, "not a multiple"),
    (8, b"\0" * 16, "outside point_stride"),
])
def test_bad_layout_raises_decode_error(stride, data, expected):
    """A bad stride, a ragged payload or a field outside the stride is a DecodeError."""
    msg = _cloud(T0)
    msg.point_stride, msg.data = stride, data
    with pytest.raises(DecodeError, match=expected):
        decode_foxglove_pointcloud(msg.SerializeToString())


def test_garbage_payload_raises_decode_error():
    """Bytes that are not a protobuf message are a DecodeError."""
    with pytest.raises(DecodeError):
        decode_foxglove_pointcloud(b"\xff\xff\xff\xff")


def _tf(t_ns: int, parent: str, child: str, pose) -> FrameTransform:
    q, t = to_quat_xyzw(pose)
    msg = FrameTransform(timestamp=_stamp(t_ns), parent_frame_id=parent, child_frame_id=child)
    msg.translation.x, msg.translation.y, msg.translation.z = t
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = q
    return msg


def test_log_pose_composes_with_frame_transforms(tmp_path):
    """world_from_sensor = world_from_<frame_id> @ pose, with foxglove FrameTransforms as TF."""
    path = tmp_path / "fox.mcap"
    mount = from_xyz_yaw(1.5, 0.0, 1.8, np.pi / 2)

    def world_from_base(t_ns):
        return from_xyz_yaw(5.0 * (t_ns - T0) / 1e9, 0.0, 0.0, 0.0)

    with LogWriter(path) as w:
        for k in range(5):
            t = T0 + k * 50_000_000
            w.write_protobuf("/tf", _tf(t, "world", "base_link", world_from_base(t)), t)
            if k in (1, 3):
                w.write_protobuf("/points", _cloud(t + 1000, "base_link", pose=mount), t + 1000)
    log = open_log(path)
    assert log.lidar_topic == "/points" and log.pose_source.name == "tf"
    sweeps = list(log.sweeps())
    assert [s.t_ns for s in sweeps] == [T0 + 50_000_000 + 1000, T0 + 150_000_000 + 1000]
    for s in sweeps:
        assert s.frame_id == "base_link"
        np.testing.assert_allclose(s.world_from_sensor, world_from_base(s.t_ns) @ mount, atol=1e-9)
        np.testing.assert_allclose(s.meta["frame_from_cloud"], mount, atol=1e-12)
        np.testing.assert_array_equal(s.xyz[:, 0], [1, 2, 3, 4, 5])
