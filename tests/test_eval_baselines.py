"""Eval baselines: ICP recovers known rigid motions, ICP-pointwise finds a mover, the oracle is
the ground truth through the grid."""

from __future__ import annotations

import numpy as np
import pytest

from readers import Sweep
from readers.transforms import from_xyz_yaw, invert, transform_points
from workbench.errors import InputError
from workbench.eval.baselines import (EvalFrame, IcpGlobal, IcpPointwise, Oracle, PointGT, ZeroMotion,
                                      icp, make_baseline, oracle_velocity)
from workbench.grid import GridConfig

DT_NS = 100_000_000


def _room(n_wall: int = 3000, seed: int = 0) -> np.ndarray:
    """(N, 3) world points scattered at random (no lattice to alias on) over the four walls of a
    24 x 18 m room, three pillars and the floor, 0-3 m high."""
    rng = np.random.default_rng(seed)
    pts = []
    for x0, x1, y0, y1 in ((-12, 12, -9, -9), (-12, 12, 9, 9), (-12, -12, -9, 9), (12, 12, -9, 9)):
        s = rng.random(n_wall)
        pts.append(np.c_[x0 + s * (x1 - x0), y0 + s * (y1 - y0), rng.uniform(0, 3, n_wall)])
    for cx, cy, r in ((3.0, 2.0, 0.5), (-4.0, -3.0, 0.8), (6.0, -5.0, 0.4)):
        a = rng.uniform(0, 2 * np.pi, 600)
        pts.append(np.c_[cx + r * np.cos(a), cy + r * np.sin(a), rng.uniform(0, 3, 600)])
    pts.append(np.c_[rng.uniform(-11.5, 11.5, (4000, 2)), np.zeros(4000)])
    return np.concatenate(pts)


def _sweep(world_pts: np.ndarray, world_from_sensor: np.ndarray, t_ns: int) -> Sweep:
    xyz = transform_points(invert(world_from_sensor), world_pts).astype(np.float32)
    pts = np.c_[xyz, np.zeros(len(xyz), np.float32)]
    return Sweep(t_ns, pts, ("x", "y", "z", "intensity"), "lidar", world_from_sensor)


def test_icp_recovers_a_known_rigid_motion():
    """A cloud moved by 0.3 m, -0.2 m and 2 degrees of yaw is aligned back to within 1 mm."""
    src = _room()
    truth = from_xyz_yaw(0.3, -0.2, 0.0, np.radians(2.0))
    result = icp(src, transform_points(truth, src))
    np.testing.assert_allclose(result.target_from_source, truth, atol=1e-3)
    assert result.fitness > 0.99


def test_icp_rejects_clouds_that_are_not_n_by_3():
    """A (N, 2) cloud is an InputError naming both shapes."""
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        icp(np.zeros((5, 2)), np.zeros((5, 3)))


def test_icp_global_finds_the_motion_left_after_ego_compensation():
    """The ego drives 1 m and turns; the whole world also shifts by (0.15, -0.1) m in 0.1 s:
    ICP-global predicts that shift, in the current sensor axes, as every point's velocity."""
    world = _room()
    pose0, pose1 = from_xyz_yaw(-1.0, 0.0, 1.8, 0.0), from_xyz_yaw(0.0, 0.2, 1.8, 0.05)
    shift = np.array([0.15, -0.1, 0.0])
    prev, curr = _sweep(world, pose0, 0), _sweep(world + shift, pose1, DT_NS)
    v = IcpGlobal().predict(EvalFrame(curr, prev, None))
    expected = (pose1[:3, :3].T @ shift)[:2] / 0.1
    np.testing.assert_allclose(v, np.broadcast_to(expected, v.shape), atol=0.05)


def test_icp_global_predicts_zero_when_the_poses_explain_everything():
    """A static world seen from two poses: the residual motion is nil."""
    world = _room()
    prev = _sweep(world, from_xyz_yaw(0.0, 0.0, 1.8, 0.0), 0)
    curr = _sweep(world, from_xyz_yaw(0.8, 0.1, 1.8, 0.03), DT_NS)
    np.testing.assert_allclose(IcpGlobal().predict(EvalFrame(curr, prev, None)), 0, atol=0.02)


def test_icp_pointwise_gives_a_moving_object_a_forward_flow():
    """A small 0.2 m object that moves 0.4 m forward in 0.1 s among static walls: its points'
    nearest matches lie behind them (2-4 m/s forward); the walls get ~0."""
    world = _room()
    ox, oy, oz = np.meshgrid(*(np.arange(0, 0.2, 0.04),) * 3)
    obj = np.c_[ox.ravel() - 6, oy.ravel() + 4, oz.ravel() + 1.0]
    pose = from_xyz_yaw(0.0, 0.0, 1.8, 0.0)
    prev = _sweep(np.r_[world, obj], pose, 0)
    curr = _sweep(np.r_[world, obj + [0.4, 0.0, 0.0]], pose, DT_NS)
    v = IcpPointwise().predict(EvalFrame(curr, prev, None))
    on_obj = np.arange(len(v)) >= len(world)
    assert 2.0 <= np.median(v[on_obj, 0]) <= 4.2
    assert np.median(np.abs(v[~on_obj])) < 0.05


def test_baselines_predict_zero_without_a_previous_sweep():
    """The first sweep of a log has nothing to match: 0 everywhere."""
    s = _sweep(_room(), np.eye(4), 0)
    for method in (IcpGlobal(), IcpPointwise(), ZeroMotion()):
        assert not method.predict(EvalFrame(s, None, None)).any()


def test_oracle_takes_the_fastest_point_of_each_cell():
    """Two points in one 0.2 m cell at 1 and 2 m/s both read 2 m/s; an unknown (NaN) point is
    ignored; a point alone keeps its own velocity."""
    grid = GridConfig.square(4.0)
    xy = np.array([[1.01, 1.01], [1.05, 1.15], [1.02, 1.03], [3.0, -2.0]])
    v = np.array([[1.0, 0.0], [0.0, 2.0], [np.nan, np.nan], [0.5, 0.5]])
    known = np.array([True, True, False, True])
    np.testing.assert_allclose(oracle_velocity(grid, xy, v, known),
                               [[0, 2], [0, 2], [0, 2], [0.5, 0.5]])


def test_oracle_is_zero_outside_the_grid():
    """A point beyond the grid's extent reads 0."""
    grid = GridConfig.square(4.0)
    out = oracle_velocity(grid, np.array([[10.0, 0.0]]), np.array([[3.0, 0.0]]))
    np.testing.assert_allclose(out, [[0, 0]])


def test_oracle_method_reads_the_sweeps_ground_truth():
    """The Oracle method passes the sweep's points and GT velocity through its grid."""
    s = _sweep(np.array([[2.0, 0.0, 0.0], [2.05, 0.05, 0.5]]), np.eye(4), 0)
    gt = PointGT(np.array([[1.0, 0, 0], [3.0, 0, 0]], np.float32), np.array([1, 1]),
                 np.array([1, 1]), np.array([True, True]))
    np.testing.assert_allclose(Oracle(GridConfig.square(4.0)).predict(EvalFrame(s, None, gt)),
                               [[3, 0], [3, 0]])


def test_unknown_baseline_names_are_rejected():
    """A typo lists the baselines there are."""
    with pytest.raises(InputError, match="icp-global"):
        make_baseline("icp")


def test_eval_lists_every_method_name_it_takes_for_a_typo():
    """`build_methods` (the CLI's --baselines) names the rigid method and FlowNet3D too, before
    loading anything."""
    from workbench.eval.runner import build_methods

    with pytest.raises(InputError, match="'rigid', 'flownet3d'") as err:
        build_methods({}, ["zero", "flownet"])
    assert "['flownet']" in str(err.value)
