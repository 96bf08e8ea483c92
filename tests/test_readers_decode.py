"""The cloud decode's shortcuts (no-drop check, cached layouts, flat walk) change no result."""

from __future__ import annotations

import numpy as np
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
