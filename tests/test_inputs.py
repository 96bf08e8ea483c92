"""InputAdapter: the model sees one intensity scale and one road height, whatever the log's frame."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from readers import Sweep
from workbench.inputs import TRAINED_GROUND_Z_M, InputAdapter, estimate_ground_z

FEATURES = ("x", "y", "z", "intensity")


def _street(road_z: float, n: int = 20_000, seed: int = 0, intensity_max: float = 1.0) -> Sweep:
    """A road plane at `road_z` with a wall and two car-sized blocks standing on it."""
    rng = np.random.default_rng(seed)
    road = np.c_[rng.uniform(-40, 40, (n, 2)), road_z + rng.normal(0, 0.02, n)]
    wall = np.c_[rng.uniform(-40, 40, n // 4), np.full(n // 4, 12.0), road_z + rng.uniform(0, 6, n // 4)]
    cars = np.c_[rng.uniform(5, 9, (n // 8, 2)), road_z + rng.uniform(0.3, 1.5, n // 8)]
    xyz = np.vstack([road, wall, cars])
    inten = rng.uniform(0, intensity_max, len(xyz))
    points = np.c_[xyz, inten].astype(np.float32)
    return Sweep(t_ns=1, points=points, fields=FEATURES, frame_id="base_link",
                 world_from_sensor=np.eye(4), topic="/lidar")


def test_estimate_ground_z_finds_the_road_under_walls_and_cars():
    """The road height comes out within a few cm although walls and blocks stand on it."""
    for road_z in (-1.8, -1.73, 0.0, 0.4):
        assert estimate_ground_z(_street(road_z).xyz) == pytest.approx(road_z, abs=0.05)


def test_estimate_ground_z_declines_a_sparse_cloud():
    """A handful of points (or points only next to the car) gives no estimate."""
    assert estimate_ground_z(np.zeros((0, 3), np.float32)) is None
    assert estimate_ground_z(np.array([[1.0, 0.5, -1.8], [0.5, -1.0, -1.8]], np.float32)) is None


def test_a_cloud_at_road_level_is_shifted_to_the_trained_height_with_a_warning():
    """A base_link cloud (road at 0 m) reaches the model with its road at the trained -1.8 m."""
    sweep = _street(0.0)
    before = sweep.points.copy()
    adapter = InputAdapter(FEATURES)
    with pytest.warns(UserWarning, match="shifting the model's input z"):
        out = adapter(sweep)
    assert adapter.z_shift_m == pytest.approx(TRAINED_GROUND_Z_M, abs=0.05)
    assert estimate_ground_z(out[:, :3]) == pytest.approx(TRAINED_GROUND_Z_M, abs=0.05)
    np.testing.assert_array_equal(out[:, :2], sweep.points[:, :2])
    np.testing.assert_array_equal(sweep.points, before)  # the sweep itself is not touched
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shift is fixed per log: no second warning
        again = adapter(_street(0.2, seed=1))
    assert estimate_ground_z(again[:, :3]) == pytest.approx(TRAINED_GROUND_Z_M + 0.2, abs=0.05)


def test_a_cloud_near_the_trained_height_is_left_alone():
    """A roof LiDAR a few cm off the trained mount (KITTI: 1.73 m) is not shifted."""
    sweep = _street(-1.73)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = InputAdapter(FEATURES)(sweep)
    np.testing.assert_array_equal(out[:, :3], sweep.points[:, :3])


def test_no_ground_height_means_no_shift():
    """`ground_z_m=None` passes z through for any cloud."""
    sweep = _street(0.0)
    out = InputAdapter(FEATURES, ground_z_m=None)(sweep)
    np.testing.assert_array_equal(out[:, 2], sweep.points[:, 2])


def test_intensity_on_the_8bit_scale_is_divided_by_255():
    """0..255 intensities reach the model in [0, 1]; [0, 1] ones are kept."""
    eight_bit = _street(-1.8, intensity_max=255.0)
    out = InputAdapter(FEATURES)(eight_bit)
    np.testing.assert_allclose(out[:, 3], eight_bit.points[:, 3] / 255.0, rtol=1e-6)
    unit = _street(-1.8)
    np.testing.assert_array_equal(InputAdapter(FEATURES)(unit)[:, 3], unit.points[:, 3])
