"""The cloud decode's shortcuts (no-drop check, cached layouts, flat walk) change no result."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_ros2._dynamic import serialize_dynamic

from readers.cloud import _invalid_returns
from readers.pointcloud2 import decode_pointcloud2
from readers.ros2_encode import pointcloud2
from readers.ros2_msgdefs import msgdef
from tests._readers import PC2, cloud_dtype

_ENCODE = serialize_dynamic(PC2, msgdef(PC2))[PC2]
_SPECIAL = [0.0, -0.0, np.nan, np.inf, -np.inf, 3e38, -3e38, 1.5e38, 1e-45, 1.0, -2.5]


def _exact_keep(cols: np.ndarray) -> np.ndarray:
    """The documented rule, written out: 0 < |x| + |y| + |z| < inf in float32."""
    with np.errstate(over="ignore", invalid="ignore"):
        s = np.abs(cols[0]) + np.abs(cols[1]) + np.abs(cols[2])
        return (s > 0) & (s < np.inf)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(*[st.sampled_from(_SPECIAL) | st.floats(-100, 100, width=32)] * 3),
                min_size=1, max_size=40))
def test_the_no_drop_shortcut_agrees_with_the_exact_rule(rows):
    """Whatever the mix of NaN, inf, zeros, -0 and values near float32 max, the dropped count
    and the kept rows are those of the exact rule."""
    cols = np.ascontiguousarray(np.array(rows, np.float32).T)
    keep = _exact_keep(cols)
    dropped, mask = _invalid_returns(cols)
    assert dropped == int((~keep).sum())
    if dropped:
        np.testing.assert_array_equal(mask, keep)


def test_clouds_of_different_layouts_in_turn_decode_each_by_its_own():
    """Two layouts decoded alternately (each layout is worked out once, then reused) give each
    cloud its own columns."""
    a = np.zeros(5, cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                                 ("intensity", "<f4", 12)], 16))
    b = np.zeros(5, cloud_dtype([("z", "<f4", 0), ("x", "<f4", 4), ("y", "<f4", 8),
                                 ("ring", "<u2", 12)], 16))
    a["x"], a["y"], a["z"], a["intensity"] = 1, 2, 3, 4
    b["x"], b["y"], b["z"], b["ring"] = 5, 6, 7, 8
    for _ in range(2):
        ca = decode_pointcloud2(_ENCODE(pointcloud2(1, "l", a)))
        cb = decode_pointcloud2(_ENCODE(pointcloud2(1, "l", b)))
        assert ca.fields == ("x", "y", "z", "intensity") and cb.fields == ("x", "y", "z", "ring")
        np.testing.assert_array_equal(ca.points, np.tile([1, 2, 3, 4], (5, 1)))
        np.testing.assert_array_equal(cb.points, np.tile([5, 6, 7, 8], (5, 1)))


def test_a_cloud_longer_than_one_block_matches_field_by_field_casts():
    """200k points (several copy blocks), organised or not: every column equals numpy's own
    cast of that field, NaN rows dropped."""
    rng = np.random.default_rng(3)
    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                      ("intensity", "<f4", 16), ("t", "<u4", 20), ("ring", "<u2", 24)], 32)
    a = np.zeros(200_000, dt)
    for name in ("x", "y", "z", "intensity"):
        a[name] = rng.normal(0, 20, a.size)
    a["t"], a["ring"] = rng.integers(0, 10**8, a.size), rng.integers(0, 128, a.size)
    a["x"][::997] = np.nan
    keep = np.isfinite(a["x"])
    for height in (1, 400):
        c = decode_pointcloud2(_ENCODE(pointcloud2(7, "l", a, height=height)))
        assert c.dropped == int((~keep).sum())
        for k, name in enumerate(("x", "y", "z", "intensity", "t", "ring")):
            np.testing.assert_array_equal(c.points[:, k], a[name][keep].astype(np.float32))


# -- the compiled kernel (readers/_cdecode.c) against the numpy path ----------------------------
_TYPES = ["i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8"]
_TIME_VALUES = {  # per-point time magnitudes that pick each of `_time_scale`'s units
    "rel_s": lambda rng, n: rng.uniform(0, 0.1, n),
    "abs_s": lambda rng, n: 1.7e9 + rng.uniform(0, 0.1, n),
    "abs_ns": lambda rng, n: 1.7e18 + rng.uniform(0, 1e8, n),
}


def _both_paths(view: np.ndarray, stamp_ns: int):
    """points_from_structured by numpy and by the kernel; asserts they agree bit for bit."""
    import readers.cloud as rc

    try:
        rc.use_compiled = False
        ref = rc.points_from_structured(view, stamp_ns)
        rc.use_compiled = True
        got = rc.points_from_structured(view, stamp_ns)
    finally:
        rc.use_compiled = True
    assert got[1] == ref[1] and got[2] == ref[2]
    assert got[0].shape == ref[0].shape and got[0].dtype == np.float32
    # bit for bit, NaN payloads and -0.0 included
    np.testing.assert_array_equal(got[0].view(np.uint32), ref[0].view(np.uint32))
    return got


def test_the_c_kernel_is_built_where_a_compiler_is():
    """setup.py builds `readers._cdecode` as optional: a machine with a C compiler must have it
    (else the readers silently fall back to the slower numpy path)."""
    import shutil
    import sysconfig

    import readers.cloud as rc

    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None and shutil.which("cc") is None:
        pytest.skip(f"no C compiler ({cc}) here: the numpy path is the one in use")
    header = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not header.is_file():
        pytest.skip(f"no Python headers ({header}) here: the numpy path is the one in use")
    assert rc._cdecode is not None, "readers._cdecode was not built: see `pip install -e .`'s log"


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_the_c_kernel_decodes_any_layout_as_numpy_does(data):
    """Random layouts: field order, types INT8..FLOAT64 (xyz float32 or float64), byte order,
    padding, count > 1, each per-point time unit, organised clouds with padded rows, NaN, inf,
    zero and -0 returns: the kernel gives numpy's points, fields and dropped count exactly."""
    import readers.cloud as rc

    if rc._cdecode is None:
        pytest.skip("readers._cdecode is not built here")
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    order = data.draw(st.sampled_from("<>"))
    xyz_type = data.draw(st.sampled_from(["f4", "f8"]))
    extra = data.draw(st.lists(st.tuples(st.sampled_from(_TYPES), st.integers(1, 3)),
                               max_size=4))
    time = data.draw(st.sampled_from([None, "u4", "rel_s", "abs_s", "abs_ns"]))
    time_type = data.draw(st.sampled_from(["f4", "f8"]))
    fields = [(n, xyz_type, 1) for n in ("x", "y", "z")]
    fields += [(f"e{k}", t, c) for k, (t, c) in enumerate(extra)]
    if time == "u4":
        fields.append(("t", "u4", 1))
    elif time is not None:
        fields.append(("t", time_type, 1))
    fields = data.draw(st.permutations(fields))
    offset, spec = 0, []
    for name, t, count in fields:
        offset += data.draw(st.integers(0, 3))  # padding, unaligned fields too
        spec.append((name, order + t if count == 1 else (order + t, (count,)), offset))
        offset += np.dtype(t).itemsize * count
    itemsize = offset + data.draw(st.integers(0, 8))
    dtype = cloud_dtype(spec, itemsize)
    height, width = data.draw(st.sampled_from([(1, 0), (1, 1), (1, 37), (1, 1500), (3, 11),
                                               (16, 64)]))
    pad = data.draw(st.integers(0, 5))
    cloud = np.zeros((height, width + pad), dtype)
    n = cloud.size
    for name, t, count in fields:
        shape = (height, width + pad) + ((count,) if count > 1 else ())
        if name == "t" and time in _TIME_VALUES:
            vals = _TIME_VALUES[time](rng, n).reshape(shape)
        elif np.dtype(t).kind == "f":
            vals = rng.normal(0, 50, shape)
        else:
            info = np.iinfo(np.dtype(t))
            vals = rng.integers(info.min, info.max, shape, endpoint=True)
        cloud[name] = vals
    special = np.array(_SPECIAL)
    for name in ("x", "y", "z"):  # some invalid and edge-case returns
        hits = rng.random((height, width + pad)) < 0.1
        cloud[name][hits] = rng.choice(special, int(hits.sum()))
    zero = rng.random((height, width + pad)) < 0.05
    for name in ("x", "y", "z"):
        cloud[name][zero] = 0.0
    stamp = 1_700_000_000_000_000_000 + data.draw(st.integers(0, 10**9 - 1))
    view = cloud[:, :width]  # padded rows when pad > 0 (not contiguous)
    _both_paths(view, stamp)
    _both_paths(np.ascontiguousarray(view).reshape(-1), stamp)


def test_the_c_kernel_leaves_hostile_column_counts_to_numpy():
    """A field with a huge count (more columns than the kernel takes) still decodes."""
    import readers.cloud as rc

    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                      ("v", ("<u1", (300,)), 12)], 312)
    a = np.zeros(4, dt)
    a["x"] = 1.0
    a["v"] = 7
    points, fields, dropped = _both_paths(a, 1)
    assert len(fields) == 303 and dropped == 0
    assert rc._MAX_KERNEL_COLUMNS < 303


def test_the_c_kernel_falls_back_where_it_would_differ():
    """A time field of a type outside INT8..FLOAT64 (float16 here, which only a caller of
    `points_from_structured` can pass) goes to numpy, units and all; a stamp beyond int64 ns (a
    hostile foxglove Timestamp) decodes as numpy decodes it."""
    dt = cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("t", "<f2", 12)], 16)
    a = np.zeros(5, dt)
    a["x"], a["t"] = 1.0, np.linspace(0, 0.05, 5)
    points, fields, _ = _both_paths(a, 1_700_000_000_000_000_000)
    assert fields[3] == "time_offset_ns" and points[4, 3] > 1e7  # seconds became ns
    b = np.zeros(3, cloud_dtype([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)], 12))
    b["x"] = 2.0
    _both_paths(b, 10**19)
