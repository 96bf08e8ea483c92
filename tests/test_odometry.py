"""Ego motion from the scans (`workbench.odometry`): refined, LiDAR-only, and the fallbacks."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from readers import Sweep
from readers.transforms import from_xyz_yaw
from workbench.odometry import EgoMotion, EgoMotionConfig, PoseMode

RNG_SEED = 7


def _surface(rng, n, lo, hi):
    return rng.uniform(lo, hi, size=(n, 3))


def street(rng: np.random.Generator, n: int = 30_000) -> np.ndarray:
    """(n, 3) world points of a static street: ground, facades along both sides with recesses,
    cross walls, poles and boxes (enough structure in x, y and yaw for a registration)."""
    parts = [
        _surface(rng, n // 4, (-60, -15, 0.0), (60, 15, 0.0)),  # ground
        _surface(rng, n // 8, (-60, 12, 0), (60, 12, 8)),  # facade left
        _surface(rng, n // 8, (-60, -12, 0), (60, -12, 8)),  # facade right
    ]
    for x in (-40, -15, 5, 25, 45):  # cross walls of recesses, poles, parked boxes
        parts.append(_surface(rng, n // 40, (x, 9, 0), (x, 12, 6)))
        parts.append(_surface(rng, n // 40, (x + 7, -12, 0), (x + 7, -9, 6)))
        parts.append(_surface(rng, n // 80, (x + 3, 6, 0), (x + 3.2, 6.2, 5)))
        parts.append(_surface(rng, n // 60, (x - 2, -7, 0), (x + 2, -7, 1.5)))
        parts.append(_surface(rng, n // 60, (x - 2, -7, 1.5), (x + 2, -5.2, 1.5)))
    return np.concatenate(parts)


def corridor(rng: np.random.Generator, n: int = 20_000) -> np.ndarray:
    """Ground and two endless parallel walls: nothing fixes the motion along x."""
    return np.concatenate([_surface(rng, n // 2, (-80, -4, 0), (80, 4, 0)),
                           _surface(rng, n // 4, (-80, 4, 0), (80, 4, 5)),
                           _surface(rng, n // 4, (-80, -4, 0), (80, -4, 5))])


def sweeps_of(world_xyz_fn, poses, rng) -> list[Sweep]:
    """One sweep a pose, 0.1 s apart, each a fresh sample of the world (as LiDAR resamples)."""
    out = []
    for i, pose in enumerate(poses):
        pts = world_xyz_fn(rng)
        local = (pts - pose[:3, 3]) @ pose[:3, :3]  # sensor_from_world
        local = local[np.hypot(local[:, 0], local[:, 1]) < 60].astype(np.float32)
        out.append(Sweep(t_ns=1_000_000_000 + i * 100_000_000, points=local,
                         fields=("x", "y", "z"), frame_id="lidar", world_from_sensor=pose))
    return out


def driving(n: int, step_m: float, yaw_step: float = 0.0) -> list[np.ndarray]:
    poses, x, y, yaw = [], 0.0, 0.0, 0.0
    for _ in range(n):
        poses.append(from_xyz_yaw(x, y, 1.8, yaw))
        x += step_m * np.cos(yaw)
        y += step_m * np.sin(yaw)
        yaw += yaw_step
    return poses


def _motion(a: Sweep, b: Sweep) -> np.ndarray:
    return np.linalg.inv(b.world_from_sensor) @ a.world_from_sensor


def test_refine_replaces_a_biased_logged_motion_by_the_scans():
    """Logged poses 20 % long: the refined motion between sweeps is the true one within 3 cm."""
    rng = np.random.default_rng(RNG_SEED)
    truth = driving(4, 1.0, np.radians(2.0))
    biased = driving(4, 1.2, np.radians(2.0))
    swept = sweeps_of(street, truth, rng)
    logged = [Sweep(s.t_ns, s.points, s.fields, s.frame_id, p) for s, p in zip(swept, biased)]
    em = EgoMotion(EgoMotionConfig(mode=PoseMode.REFINE))
    refined = [em.step(s) for s in logged]
    for k in range(1, 4):
        err = np.linalg.inv(_motion(swept[k - 1], swept[k])) @ _motion(refined[k - 1], refined[k])
        assert np.linalg.norm(err[:3, 3]) < 0.03
    np.testing.assert_array_equal(refined[0].world_from_sensor, biased[0])  # anchored at the log
    # 0.2 m a sweep of disagreement over 0.1 s: about 2 m/s, flagged.
    assert em.health.median_disagreement_mps == pytest.approx(2.0, abs=0.3)
    assert em.health.suspect and "disagree" in em.health.describe()


def test_lidar_mode_recovers_a_turning_drive_without_any_pose():
    """LiDAR-only odometry from identity poses: the chained poses follow the true drive."""
    rng = np.random.default_rng(RNG_SEED + 1)
    truth = driving(5, 0.8, np.radians(3.0))
    swept = sweeps_of(street, truth, rng)
    blind = [Sweep(s.t_ns, s.points, s.fields, s.frame_id, np.eye(4)) for s in swept]
    em = EgoMotion(EgoMotionConfig(mode=PoseMode.LIDAR))
    out = [em.step(s) for s in blind]
    for k in range(1, 5):
        err = np.linalg.inv(_motion(swept[k - 1], swept[k])) @ _motion(out[k - 1], out[k])
        assert np.linalg.norm(err[:3, 3]) < 0.03
        assert abs(np.degrees(np.arctan2(err[1, 0], err[0, 0]))) < 0.3
    assert em.health.registered == 4 and em.health.median_disagreement_mps is None


def test_logged_mode_keeps_the_log_poses():
    """--ego-motion logged: the sweep comes back as it went in."""
    rng = np.random.default_rng(RNG_SEED)
    s = sweeps_of(street, driving(1, 1.0), rng)[0]
    assert EgoMotion(EgoMotionConfig(mode=PoseMode.LOGGED)).step(s) is s


def test_a_degenerate_corridor_falls_back_to_the_logged_pose_with_a_counted_warning():
    """Two endless walls: the registration is not trusted; the logged motion is kept, counted."""
    rng = np.random.default_rng(RNG_SEED)
    truth = driving(3, 1.0)
    swept = sweeps_of(corridor, truth, rng)
    em = EgoMotion()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = [em.step(s) for s in swept]
    for k in range(1, 3):
        np.testing.assert_allclose(_motion(out[k - 1], out[k]), _motion(swept[k - 1], swept[k]),
                                   atol=1e-9)
    assert sum(em.health.fallbacks.values()) == 2
    assert len([w for w in caught if "could not be registered" in str(w.message)]) == 1


def test_too_few_points_fall_back_instead_of_jumping():
    """A near-empty sweep: the logged pose is kept and the fallback counted, no exception."""
    rng = np.random.default_rng(RNG_SEED)
    swept = sweeps_of(street, driving(2, 1.0), rng)
    sparse = Sweep(swept[1].t_ns, swept[1].points[:50], swept[1].fields, "lidar",
                   swept[1].world_from_sensor)
    em = EgoMotion()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = [em.step(swept[0]), em.step(sparse)]
    np.testing.assert_allclose(out[1].world_from_sensor, swept[1].world_from_sensor, atol=1e-9)
    assert em.health.fallbacks == {"too_few_points": 1}


def test_a_time_gap_starts_a_new_segment_at_the_log_pose():
    """After a gap longer than max_gap_ns the chain restarts from the logged pose."""
    rng = np.random.default_rng(RNG_SEED)
    swept = sweeps_of(street, driving(3, 1.0), rng)
    late = Sweep(swept[2].t_ns + 2_000_000_000, swept[2].points, swept[2].fields, "lidar",
                 swept[2].world_from_sensor)
    em = EgoMotion()
    out = [em.step(swept[0]), em.step(swept[1]), em.step(late)]
    np.testing.assert_array_equal(out[2].world_from_sensor, swept[2].world_from_sensor)
