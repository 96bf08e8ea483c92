"""PointCloud2 decoding: every field layout real drivers produce, and malformed messages."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from readers.pointcloud2 import decode_pointcloud2, parse_pointcloud2
from readers.ros2_encode import pointcloud2
from readers.ros2_msgdefs import msgdef
from readers.sweep import TIME_FIELD
from tests._readers import PC2, cloud_dtype, encode_pc2
from workbench.errors import DecodeError

STAMP = 1_700_000_000_250_000_000
_ENCODE = serialize_dynamic(PC2, msgdef(PC2))[PC2]


def _decode(arr: np.ndarray, **kw):
    return decode_pointcloud2(_ENCODE(pointcloud2(STAMP, "lidar", arr, **kw)))


def _xyz(n: int = 6) -> np.ndarray:
    return np.stack([np.arange(1, n + 1), -np.arange(n), np.full(n, 0.5)], 1).astype(np.float32)


def test_field_order_and_padding():
    """Fields in any order with gaps between them decode to x, y, z, intensity, then the rest."""
    dt = cloud_dtype([("intensity", "<f4", 0), ("z", "<f4", 8), ("x", "<f4", 16),
                      ("y", "<f4", 24), ("ring", "<u2", 30)], 32)
    a = np.zeros(6, dt)
    xyz = _xyz()
    a["x"], a["y"], a["z"], a["intensity"], a["ring"] = *xyz.T, np.arange(6) * 10, 7
    c = _decode(a)
    assert c.fields == ("x", "y", "z", "intensity", "ring")
    np.testing.assert_array_equal(c.points[:, :3], xyz)
    np.testing.assert_array_equal(c.points[:, 3], np.arange(6) * 10)
    np.testing.assert_array_equal(c.points[:, 4], 7)


def test_point_step_larger_than_fields():
    """Trailing bytes after the last field (point_step > fields) are skipped."""
    a = np.zeros(4, cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 48))
    a["x"] = [1, 2, 3, 4]
    c = _decode(a)
    assert c.fields == ("x", "y", "z") and c.points.shape == (4, 3)
    np.testing.assert_array_equal(c.points[:, 0], [1, 2, 3, 4])


@pytest.mark.parametrize("fmt", ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"])
def test_each_datatype(fmt):
    """x, y, z and an extra field of each datatype INT8..FLOAT64 convert exactly to float32."""
    size = int(fmt[1])
    dt = cloud_dtype([("x", "<" + fmt, 0), ("y", "<" + fmt, size), ("z", "<" + fmt, 2 * size),
                      ("val", "<" + fmt, 3 * size)], 4 * size)
    a = np.zeros(5, dt)
    a["x"], a["y"], a["z"], a["val"] = [1, 2, 3, 4, 5], 3, [5, 4, 3, 2, 1], [0, 1, 2, 100, 127]
    c = _decode(a)
    assert c.fields == ("x", "y", "z", "val")
    np.testing.assert_array_equal(c.points[:, 0], [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(c.points[:, 3], [0, 1, 2, 100, 127])


def test_float64_xyz_uint16_ring_float64_absolute_timestamps():
    """Hesai-style float64 xyz and absolute float64 seconds become ns offsets to the stamp."""
    dt = cloud_dtype([("x", "<f8", 0), ("y", "<f8", 8), ("z", "<f8", 16), ("intensity", "<f4", 24),
                      ("ring", "<u2", 28), ("timestamp", "<f8", 32)], 40)
    a = np.zeros(4, dt)
    a["x"] = [10.125, 20.5, 30.25, 40.0]
    a["ring"] = [0, 1, 31, 127]
    offsets_ns = np.array([-5e6, 0.0, 12.5e6, 99e6])
    a["timestamp"] = STAMP / 1e9 + offsets_ns / 1e9
    c = _decode(a)
    assert c.fields == ("x", "y", "z", "intensity", TIME_FIELD, "ring")
    np.testing.assert_array_equal(c.points[:, 0], a["x"])
    np.testing.assert_array_equal(c.points[:, 5], [0, 1, 31, 127])
    # float64 seconds near 1.7e9 resolve to ~0.24 us
    np.testing.assert_allclose(c.points[:, 4], offsets_ns, atol=1e3)


def test_uint32_ns_offsets():
    """Ouster-style `t` uint32 is nanoseconds after the stamp."""
    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("t", "<u4", 12)], 16)
    a = np.zeros(3, dt)
    a["x"], a["t"] = 1, [0, 50_000_000, 99_999_000]
    np.testing.assert_allclose(_decode(a).points[:, 3], [0, 5e7, 99_999_000], rtol=1e-7)


def test_float32_relative_seconds():
    """Velodyne-style `time` float32 is seconds relative to the stamp (may be negative)."""
    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("time", "<f4", 12)], 16)
    a = np.zeros(3, dt)
    a["x"], a["time"] = 1, [-0.1, 0.0, 0.05]
    c = _decode(a)
    assert c.fields[3] == TIME_FIELD
    np.testing.assert_allclose(c.points[:, 3], [-1e8, 0, 5e7], rtol=1e-6)


def test_reflectance_maps_to_raw_intensity():
    """`reflectance` becomes the intensity column with its raw value (no rescaling)."""
    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                      ("reflectance", "<u2", 12)], 16)
    a = np.zeros(2, dt)
    a["x"], a["reflectance"] = 1, [0, 65535]
    c = _decode(a)
    assert c.fields == ("x", "y", "z", "intensity")
    np.testing.assert_array_equal(c.points[:, 3], [0, 65535])


def test_count_greater_than_one():
    """A field with count > 1 becomes name_0 .. name_{k-1}."""
    dt = np.dtype({"names": ["x", "y", "z", "rgb"], "formats": ["<f4", "<f4", "<f4", ("<u1", (3,))],
                   "offsets": [0, 4, 8, 12], "itemsize": 16})
    a = np.zeros(2, dt)
    a["x"], a["rgb"] = 1, [[1, 2, 3], [4, 5, 6]]
    c = _decode(a)
    assert c.fields == ("x", "y", "z", "rgb_0", "rgb_1", "rgb_2")
    np.testing.assert_array_equal(c.points[:, 3:], [[1, 2, 3], [4, 5, 6]])


def test_organised_cloud_with_row_padding():
    """height > 1 with row_step > width*point_step reads each row and skips its padding."""
    h, w = 3, 4
    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 12)
    grid = np.zeros((h, w), dt)
    grid["x"] = np.arange(1, h * w + 1).reshape(h, w)
    row_step = w * 12 + 8
    data = b"".join(grid[r].tobytes() + b"\xff" * 8 for r in range(h))
    msg = pointcloud2(STAMP, "lidar", grid.reshape(-1), height=h)
    msg.update(row_step=row_step, data=data)
    c = decode_pointcloud2(encode_pc2(msg))
    np.testing.assert_array_equal(c.points[:, 0], np.arange(1, h * w + 1))


def test_nan_and_zero_returns_dropped():
    """is_dense=false clouds lose their NaN and all-zero returns, and say how many."""
    a = np.zeros(5, cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 12))
    a["x"] = [1, np.nan, 0, 2, np.inf]
    a["z"] = [0, 1, 0, 0, 0]
    c = _decode(a, is_dense=False)
    np.testing.assert_array_equal(c.points[:, 0], [1, 2])
    assert c.dropped == 3


def test_big_endian_points_and_cdr():
    """is_bigendian points inside a big-endian CDR encapsulation decode like little-endian."""
    dt = cloud_dtype([("x", ">f4", 0), ("y", ">f4", 4), ("z", ">f4", 8), ("ring", ">u2", 12),
                      ("t", ">u4", 16)], 20)
    a = np.zeros(3, dt)
    a["x"], a["ring"], a["t"] = [1.5, 2.5, 3.5], [1, 256, 1000], [1, 2, 70000]
    msg = pointcloud2(STAMP, "lidar", a)
    assert msg["is_bigendian"]
    c = decode_pointcloud2(encode_pc2(msg, big_endian_cdr=True))
    assert c.t_ns == STAMP and c.frame_id == "lidar"
    np.testing.assert_array_equal(c.points[:, 0], [1.5, 2.5, 3.5])
    np.testing.assert_array_equal(c.points[:, 3], [1, 2, 70000])
    np.testing.assert_array_equal(c.points[:, 4], [1, 256, 1000])


@pytest.mark.parametrize("big", [False, True])
def test_header_matches_mcap_ros2(big):
    """The hand-written CDR parser agrees with mcap_ros2's generic decoder."""
    a = np.zeros(3, cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 16))
    data = encode_pc2(pointcloud2(STAMP, "velodyne_top", a, is_dense=False), big_endian_cdr=big)
    ref = generate_dynamic(PC2, msgdef(PC2))[PC2](data)
    h = parse_pointcloud2(data)
    assert (h.stamp_ns, h.frame_id, h.width, h.height, h.point_step, h.is_dense) == (
        ref.header.stamp.sec * 10**9 + ref.header.stamp.nanosec, ref.header.frame_id, ref.width,
        ref.height, ref.point_step, ref.is_dense)
    assert [(f.name, f.offset, f.datatype, f.count) for f in h.fields] == [
        (f.name, f.offset, f.datatype, f.count) for f in ref.fields]
    assert bytes(data[h.data_offset:h.data_offset + h.data_size]) == bytes(ref.data)


def _valid_msg() -> dict:
    a = np.zeros(4, cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 12))
    return pointcloud2(STAMP, "lidar", a)


@pytest.mark.parametrize("change, expected", [
    ({"data": b"\0" * 47}, "data has 47 bytes"),
    ({"width": 5}, "expected height"),
    ({"width": 5_000, "height": 5_000}, "at most 10000000"),
    ({"point_step": 5000}, "point_step 5000"),
    ({"fields": [{"name": "x", "offset": 10, "datatype": 7, "count": 1}]}, "outside point_step"),
    ({"fields": [{"name": "x", "offset": 0, "datatype": 9, "count": 1}]}, "datatype 9"),
    ({"fields": [{"name": "a", "offset": 0, "datatype": 7, "count": 1}]}, "no x/y/z field"),
    ({"height": 2, "width": 2, "row_step": 12}, "row_step 12"),
])
def test_bad_sizes_raise_decode_error(change, expected):
    """Sizes that disagree, absurd sizes and bad fields are a DecodeError naming the problem."""
    msg = {**_valid_msg(), **change}
    with pytest.raises(DecodeError, match=expected):
        decode_pointcloud2(encode_pc2(msg))


def test_truncated_message_raises_decode_error():
    """A payload cut inside its header is a DecodeError, not a struct.error."""
    data = encode_pc2(_valid_msg())
    for cut in (0, 3, 10, 30, 60):
        with pytest.raises(DecodeError):
            decode_pointcloud2(data[:cut])


_FORMATS = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_random_layouts_round_trip(data):
    """Any field order, padding, datatypes and byte order round-trips through the decoder."""
    extra = data.draw(st.lists(st.sampled_from(_FORMATS), max_size=4))
    coord = data.draw(st.sampled_from(["f4", "f8", "i2"]))
    order = data.draw(st.sampled_from("<>"))
    specs = [("x", coord), ("y", coord), ("z", coord)] + [(f"f{k}", f) for k, f in enumerate(extra)]
    specs = data.draw(st.permutations(specs))
    fields, offset = [], 0
    for name, fmt in specs:
        offset += data.draw(st.integers(0, 3))  # padding before each field
        fields.append((name, order + fmt, offset))
        offset += int(fmt[1])
    step = offset + data.draw(st.integers(0, 8))
    n = data.draw(st.integers(1, 20))
    a = np.zeros(n, cloud_dtype(fields, step))
    rng = np.random.default_rng(n)
    for name, fmt in specs:
        a[name] = rng.integers(1, 100, n)  # exact in every datatype and in float32
    msg = {**pointcloud2(STAMP, "l", a), "is_bigendian": order == ">"}
    c = decode_pointcloud2(encode_pc2(msg, big_endian_cdr=order == ">"))
    others = tuple(f for f, _, _ in sorted(fields, key=lambda f: f[2]) if f not in {"x", "y", "z"})
    assert c.fields == ("x", "y", "z") + others
    for k, name in enumerate(c.fields):
        np.testing.assert_array_equal(c.points[:, k], a[name].astype(np.float32))
