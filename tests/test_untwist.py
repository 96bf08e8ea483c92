"""Untwisting: a static wall scanned while the ego moves comes out straight."""

from __future__ import annotations

import numpy as np
import pytest

from readers import open_log
from readers.posetrack import PoseTrack
from readers.ros2_encode import pointcloud2, transform_stamped
from readers.sweep import TIME_FIELD
from readers.transforms import from_xyz_yaw, invert, transform_points
from readers.untwist import untwist_points
from readers.writer import LogWriter
from tests._readers import PC2, TF, cloud_dtype

T0 = 1_700_000_000_000_000_000
MS = 1_000_000
SWEEP_NS = 100 * MS


def _motion(speed: float, yaw_rate: float):
    def world_from_sensor(t_ns):
        s = (np.asarray(t_ns, dtype=np.int64) - T0) / 1e9
        return np.stack([from_xyz_yaw(speed * si, 0.3 * speed * si, 0.0, yaw_rate * si)
                         for si in np.atleast_1d(s)])
    return world_from_sensor


def _wall() -> np.ndarray:
    """(N, 3) world points on the plane x = 25 m, plus a pole at (15, 5)."""
    y, z = np.meshgrid(np.linspace(-15, 15, 200), np.linspace(0.2, 3.0, 8))
    wall = np.stack([np.full(y.size, 25.0), y.ravel(), z.ravel()], 1)
    pole = np.stack([np.full(40, 15.0), np.full(40, 5.0), np.linspace(0, 3, 40)], 1)
    return np.concatenate([wall, pole])


def _skewed_sweep(motion):
    """Each world point seen at its own time in [0, 100 ms) after T0, in the sensor frame."""
    world = _wall()
    offsets = np.random.default_rng(0).integers(0, SWEEP_NS, len(world))
    poses = motion(T0 + offsets)  # (N, 4, 4)
    r_t = np.swapaxes(poses[:, :3, :3], 1, 2)
    seen = np.einsum("nij,nj->ni", r_t, world - poses[:, :3, 3])
    truth = transform_points(invert(motion(T0)[0]), world)
    return seen, offsets, truth


@pytest.mark.parametrize("speed, yaw_rate", [(15.0, 0.0), (10.0, 0.8)])
def test_untwist_points_removes_skew(speed, yaw_rate):
    """With the true poses the untwisted points match the wall seen at the sweep time."""
    motion = _motion(speed, yaw_rate)
    seen, offsets, truth = _skewed_sweep(motion)
    points = np.concatenate([seen, offsets[:, None]], 1).astype(np.float32)
    fields = ("x", "y", "z", TIME_FIELD)
    out = untwist_points(points, fields, T0, motion)
    assert np.abs(seen - truth).max() > 0.5  # the skew is real
    assert np.abs(out[:, :3] - truth).max() < 0.005  # 0.1 ms bins
    np.testing.assert_array_equal(out[:, 3], points[:, 3])


def test_untwist_matches_pose_track_interpolation():
    """Untwisting through a PoseTrack equals it through the exact motion (smooth, dense poses)."""
    motion = _motion(12.0, 0.5)
    times = T0 + np.arange(-2, 13) * 10 * MS
    track = PoseTrack(times, motion(times))
    seen, offsets, truth = _skewed_sweep(motion)
    points = np.concatenate([seen, offsets[:, None]], 1).astype(np.float32)
    out = untwist_points(points, ("x", "y", "z", TIME_FIELD), T0, track.at)
    assert np.abs(out[:, :3] - truth).max() < 0.005


def _write(path, motion, *, with_time: bool = True):
    seen, offsets, truth = _skewed_sweep(motion)
    fields = [("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)]
    if with_time:
        fields.append(("t", "<u4", 12))
    a = np.zeros(len(seen), cloud_dtype(fields, 16))
    a["x"], a["y"], a["z"] = seen.T
    if with_time:
        a["t"] = offsets
    with LogWriter(path) as w:
        w.write_ros2("/tf_static", TF, {"transforms": [
            transform_stamped(T0, "base_link", "lidar", np.eye(4))]}, T0 - 50 * MS)
        tf_times = T0 + np.arange(-5, 16) * 10 * MS
        for t, pose in zip(tf_times, motion(tf_times)):
            if t == T0 + SWEEP_NS:  # the cloud arrives after the sweep ends, as drivers do
                w.write_ros2("/lidar", PC2, pointcloud2(T0, "lidar", a), t)
            w.write_ros2("/tf", TF, {"transforms": [
                transform_stamped(int(t), "odom", "base_link", pose)]}, int(t))
    return seen, truth


def test_log_untwist_option(tmp_path):
    """open_log(untwist=True) removes the skew; untwist=False leaves the points as measured."""
    motion = _motion(15.0, 0.6)
    seen, truth = _write(tmp_path / "skew.mcap", motion)
    raw = next(open_log(tmp_path / "skew.mcap").sweeps())
    fixed = next(open_log(tmp_path / "skew.mcap", untwist=True).sweeps())
    assert not raw.untwisted and fixed.untwisted
    np.testing.assert_allclose(raw.xyz, seen, atol=1e-5)
    assert np.abs(fixed.xyz - truth).max() < 0.005
    np.testing.assert_allclose(fixed.world_from_sensor, motion(T0)[0], atol=1e-9)


def test_untwist_without_point_times_warns(tmp_path):
    """A cloud with no per-point time is left as measured, with a warning."""
    _write(tmp_path / "notime.mcap", _motion(5.0, 0.0), with_time=False)
    with pytest.warns(UserWarning, match="no per-point time"):
        s = next(open_log(tmp_path / "notime.mcap", untwist=True).sweeps())
    assert not s.untwisted
