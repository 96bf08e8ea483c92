"""ROS 1 PointCloud2 decoding: every field layout of the ROS 2 tests, serialized by rosbags, decodes
as its ROS 2 twin does; the header agrees with mcap_ros1's generic decoder."""

from __future__ import annotations

import numpy as np
import pytest
from mcap_ros1.decoder import DecoderFactory
from mcap.records import Schema

from readers.decoders import DECODERS, find_decoder
from readers.pointcloud2 import (PointCloud2Ros1Decoder, decode_pointcloud2,
                                 decode_pointcloud2_ros1, parse_pointcloud2_ros1)
from readers.ros2_encode import pointcloud2
from readers.sweep import TIME_FIELD
from tests._bags import ROS1, ros1_payload
from tests._readers import cloud_dtype, encode_pc2
from workbench.errors import DecodeError

STAMP = 1_700_000_000_250_000_000


def _xyz_cloud(dt: np.dtype, n: int = 6) -> np.ndarray:
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = np.arange(1, n + 1), -np.arange(n), 3
    return a


def _each_datatype(fmt: str) -> np.ndarray:
    size = int(fmt[1])
    a = _xyz_cloud(cloud_dtype([("x", "<" + fmt, 0), ("y", "<" + fmt, size),
                                ("z", "<" + fmt, 2 * size), ("val", "<" + fmt, 3 * size)],
                               4 * size), 5)
    a["val"] = [0, 1, 2, 100, 127]
    return a


def _layouts() -> dict[str, dict]:
    """name -> PointCloud2 dict: the layouts tests/test_pointcloud2.py covers for ROS 2."""
    out = {}
    a = _xyz_cloud(cloud_dtype([("intensity", "<f4", 0), ("z", "<f4", 8), ("x", "<f4", 16),
                                ("y", "<f4", 24), ("ring", "<u2", 30)], 32))
    a["intensity"], a["ring"] = np.arange(6) * 10, 7
    out["field order and padding"] = pointcloud2(STAMP, "lidar", a)
    out["point_step beyond the fields"] = pointcloud2(
        STAMP, "lidar", _xyz_cloud(cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4),
                                                ("z", "<f4", 8)], 48)))
    for fmt in ("i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"):
        out[f"datatype {fmt}"] = pointcloud2(STAMP, "lidar", _each_datatype(fmt))
    a = _xyz_cloud(cloud_dtype([("x", "<f8", 0), ("y", "<f8", 8), ("z", "<f8", 16),
                                ("intensity", "<f4", 24), ("ring", "<u2", 28),
                                ("timestamp", "<f8", 32)], 40), 4)
    a["timestamp"] = STAMP / 1e9 + np.array([-5e6, 0.0, 12.5e6, 99e6]) / 1e9
    out["float64 absolute seconds (Hesai)"] = pointcloud2(STAMP, "lidar", a)
    a = _xyz_cloud(cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                                ("t", "<u4", 12)], 16), 3)
    a["t"] = [0, 50_000_000, 99_999_000]
    out["uint32 ns offsets (Ouster)"] = pointcloud2(STAMP, "lidar", a)
    a = _xyz_cloud(cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                                ("time", "<f4", 12)], 16), 3)
    a["time"] = [-0.1, 0.0, 0.05]
    out["float32 relative seconds (Velodyne)"] = pointcloud2(STAMP, "lidar", a)
    a = _xyz_cloud(cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                                ("reflectance", "<u2", 12)], 16), 2)
    a["reflectance"] = [0, 65535]
    out["reflectance"] = pointcloud2(STAMP, "lidar", a)
    a = _xyz_cloud(np.dtype({"names": ["x", "y", "z", "rgb"],
                             "formats": ["<f4", "<f4", "<f4", ("<u1", (3,))],
                             "offsets": [0, 4, 8, 12], "itemsize": 16}), 2)
    a["rgb"] = [[1, 2, 3], [4, 5, 6]]
    out["count > 1"] = pointcloud2(STAMP, "lidar", a)
    h, w = 3, 4
    grid = _xyz_cloud(cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 12),
                      h * w)
    msg = pointcloud2(STAMP, "lidar", grid, height=h)
    msg.update(row_step=w * 12 + 8, data=b"".join(grid.reshape(h, w)[r].tobytes() + b"\xff" * 8
                                                   for r in range(h)))
    out["organised, padded rows"] = msg
    a = _xyz_cloud(cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 12), 5)
    a["x"], a["z"] = [1, np.nan, 0, 2, np.inf], [0, 1, 0, 0, 0]
    a["y"] = 0
    out["NaN and zero returns"] = pointcloud2(STAMP, "lidar", a, is_dense=False)
    a = _xyz_cloud(cloud_dtype([("x", ">f4", 0), ("y", ">f4", 4), ("z", ">f4", 8),
                                ("ring", ">u2", 12), ("t", ">u4", 16)], 20), 3)
    a["ring"], a["t"] = [1, 256, 1000], [1, 2, 70000]
    out["big-endian points"] = pointcloud2(STAMP, "lidar", a)
    return out


LAYOUTS = _layouts()


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_ros1_decodes_as_ros2(name):
    """Each layout, serialized as ROS 1 by rosbags, decodes as the same cloud does in ROS 2."""
    msg = LAYOUTS[name]
    want = decode_pointcloud2(encode_pc2(msg))
    got = decode_pointcloud2_ros1(ros1_payload(msg))
    assert (got.t_ns, got.frame_id, got.fields, got.dropped) == (
        want.t_ns, want.frame_id, want.fields, want.dropped)
    np.testing.assert_array_equal(got.points, want.points)


def test_time_columns_are_ns_after_the_stamp():
    """Per-point time of a ROS 1 cloud becomes ns after its stamp, as for ROS 2."""
    c = decode_pointcloud2_ros1(ros1_payload(LAYOUTS["float32 relative seconds (Velodyne)"]))
    assert c.fields[3] == TIME_FIELD
    np.testing.assert_allclose(c.points[:, 3], [-1e8, 0, 5e7], rtol=1e-6)


def test_header_matches_mcap_ros1():
    """The ROS 1 header parse agrees with mcap_ros1's generic decoder, data blob included."""
    data = ros1_payload(LAYOUTS["organised, padded rows"])
    text, _ = ROS1.generate_msgdef("sensor_msgs/msg/PointCloud2")
    schema = Schema(id=1, name="sensor_msgs/PointCloud2", encoding="ros1msg", data=text.encode())
    ref = DecoderFactory().decoder_for("ros1", schema)(data)
    h = parse_pointcloud2_ros1(data)
    assert (h.stamp_ns, h.frame_id, h.height, h.width, h.point_step, h.row_step, h.is_dense) == (
        ref.header.stamp.secs * 10**9 + ref.header.stamp.nsecs, ref.header.frame_id, ref.height,
        ref.width, ref.point_step, ref.row_step, ref.is_dense)
    assert [(f.name, f.offset, f.datatype, f.count) for f in h.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in ref.fields]
    assert data[h.data_offset:h.data_offset + h.data_size] == bytes(ref.data)


def test_ros1msg_schema_finds_the_ros1_decoder():
    """A `ros1msg` sensor_msgs/PointCloud2 schema picks the ROS 1 decoder, not the CDR one."""
    assert isinstance(find_decoder("ros1msg", "sensor_msgs/PointCloud2", DECODERS),
                      PointCloud2Ros1Decoder)


def test_truncated_ros1_message_raises_decode_error():
    """A ROS 1 payload cut anywhere inside its header or data is a DecodeError."""
    data = ros1_payload(LAYOUTS["reflectance"])
    for cut in (0, 3, 11, 20, 40, 60, len(data) - 3):
        with pytest.raises(DecodeError):
            decode_pointcloud2_ros1(data[:cut])
