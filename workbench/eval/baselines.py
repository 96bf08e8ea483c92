"""The methods that eval compares, behind one small protocol, and the baselines of Table 1.

A method sees one `EvalFrame` at a time (this sweep, the previous one of the same log, and the
ground truth) and returns the (N, 2) velocity in m/s of each point (sensor axes, over the ground).
- Zero motion: 0 everywhere. Velocities are over the ground, so this is the ego-compensated
  "nothing moves" answer.
- ICP-global (the paper's baseline): the previous cloud is moved into the current frame with the
  poses (ego compensation), then one rigid point-to-point ICP aligns it to the current cloud; the
  residual rigid motion, applied to every point, is the flow over one period.
- ICP-pointwise: after that alignment, each point's flow is the vector from its nearest neighbour
  in the aligned previous cloud (the "ICP match"); points with no match within
  `max_match_m` (new surfaces, disocclusions) get 0.
- Oracle: the ground-truth velocity rasterised onto the BEV grid (per cell the fastest point's,
  i.e. the max-norm flow) and projected back to the points with `workbench.grid.cell_values_at`:
  the floor that a perfect grid predictor reaches, i.e. the error of the discretisation alone.

ICP is a small vectorised scipy cKDTree implementation (Besl-McKay point-to-point with a Kabsch
step and a correspondence distance cap), estimated on a random subset of the non-ground points.
Point-to-point ICP between two sparse scans keeps a bias towards "no motion" (the nearest point
on a wall is where the other scan's ring happened to hit it): on a simulated VLP-32 pair at
11 m/s it leaves a 0.07-0.14 m residual although the poses are exact. That is this baseline's
real behaviour (a point-to-plane variant with normals from the sparse subset was worse, 0.18 m).
open3d was not used: its wheel pulls in ~40 packages (dash, flask, ipython, plotly, ...) that
this project does not otherwise need.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from scipy.spatial import cKDTree

from readers import Sweep
from readers.transforms import transform_points
from workbench.errors import InputError
from workbench.eval.metrics import estimate_road
from workbench.grid import GridConfig, cell_values_at, curr_from_prev, metric_to_cell

__all__ = [
    "Baseline",
    "EvalFrame",
    "IcpConfig",
    "IcpGlobal",
    "IcpPointwise",
    "IcpResult",
    "Method",
    "Oracle",
    "PointGT",
    "ZeroMotion",
    "icp",
    "make_baseline",
    "oracle_velocity",
]


@dataclass(frozen=True)
class PointGT:
    """Row-aligned ground truth of one sweep (the `/gt/points` form of `readers.groundtruth`).

    `velocity` (N, 3) float32 m/s over the ground, sensor axes (NaN where unknown); `instance_id`
    (N,) int32 (-1 = static world); `class_id` (N,) int64 into `CLASSES`; `valid` (N,) bool;
    `ground` (N,) bool or None when the log does not say (eval then estimates it).
    """

    velocity: np.ndarray
    instance_id: np.ndarray
    class_id: np.ndarray
    valid: np.ndarray
    ground: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.velocity)


class EvalFrame(NamedTuple):
    sweep: Sweep
    previous: Sweep | None  # the log's previous sweep, None at its start
    gt: PointGT | None  # None where the sweep has no ground truth (it is not scored)


class Method(Protocol):
    """What eval runs: `predict` gets every sweep of a log in order, `reset` starts a new log."""

    name: str

    def reset(self) -> None: ...

    def predict(self, frame: EvalFrame) -> np.ndarray:
        """(N, 2) float velocity m/s of the sweep's points (sensor axes, over the ground)."""
        ...


class Baseline(str, enum.Enum):
    ZERO = "zero"
    ICP_GLOBAL = "icp-global"
    ICP_POINTWISE = "icp-pointwise"
    ORACLE = "oracle"


# ---- ICP ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IcpConfig:
    max_iterations: int = 30
    max_distance_m: float = 1.0  # correspondences farther than this are ignored
    tolerance_m: float = 1e-4  # stop when the mean matched distance changes less than this
    sample_points: int = 20_000  # random subset of each cloud used to estimate the transform
    max_range_m: float = 60.0  # points farther from the sensor are not used to estimate it
    max_match_m: float = 3.0  # ICP-pointwise: beyond this a point has no match (flow 0)
    # Ground returns are left out of the estimate: their rings move with the sensor, and
    # point-to-point matching of ring to ring pulls the alignment back to "the ego did not move"
    # (on the Argoverse 2 pair it cancels the ego's 0.066 m exactly). Ground = less than this
    # above the min-z height map (`metrics.estimate_road`).
    ground_clearance_m: float = 0.3
    seed: int = 0


class IcpResult(NamedTuple):
    target_from_source: np.ndarray  # (4, 4) float64
    iterations: int
    inlier_rmse_m: float
    fitness: float  # fraction of source points with a match within max_distance_m


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(M, 3), (M, 3) matched points -> the (4, 4) rigid transform minimising |T src - dst|^2."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    d = np.sign(np.linalg.det(vt.T @ u.T))  # guard against a reflection
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, cd - r @ cs
    return out


def icp(source: np.ndarray, target: np.ndarray, config: IcpConfig = IcpConfig(),
        init: np.ndarray | None = None) -> IcpResult:
    """Rigid point-to-point ICP: the (4, 4) `target_from_source` aligning `source` (N, 3) to
    `target` (M, 3). Bounded by `max_iterations`; each iteration is one vectorised KD-tree query
    and one Kabsch solve."""
    if source.ndim != 2 or source.shape[1] != 3 or target.ndim != 2 or target.shape[1] != 3:
        raise InputError(f"icp needs (N, 3) and (M, 3) clouds, got {source.shape} and {target.shape}")
    src = np.asarray(source, np.float64)
    tree = cKDTree(np.asarray(target, np.float64))
    tgt = tree.data
    T = np.eye(4) if init is None else np.asarray(init, np.float64).copy()
    prev_err, it, dist, ok = np.inf, 0, np.zeros(0), np.zeros(len(src), bool)
    for it in range(1, config.max_iterations + 1):
        moved = src @ T[:3, :3].T + T[:3, 3]
        dist, idx = tree.query(moved, distance_upper_bound=config.max_distance_m)
        ok = np.isfinite(dist)
        if ok.sum() < 3:
            break
        T = _kabsch(moved[ok], tgt[idx[ok]]) @ T
        err = float(dist[ok].mean())
        if abs(prev_err - err) < config.tolerance_m:
            break
        prev_err = err
    rmse = float(np.sqrt(np.mean(dist[ok] ** 2))) if ok.any() else float("nan")
    return IcpResult(T, it, rmse, float(ok.mean()) if len(ok) else 0.0)


def _sample(xyz: np.ndarray, config: IcpConfig, rng: np.random.Generator) -> np.ndarray:
    near = xyz[np.linalg.norm(xyz[:, :2], axis=1) <= config.max_range_m]
    if config.ground_clearance_m > 0:
        near = near[~estimate_road(near, config.ground_clearance_m)]
    if len(near) > config.sample_points:
        near = near[rng.choice(len(near), config.sample_points, replace=False)]
    return near.astype(np.float64)


def _dt_s(frame: EvalFrame) -> float:
    dt = (frame.sweep.t_ns - frame.previous.t_ns) * 1e-9
    if not dt > 0:
        raise InputError(f"sweep times must increase, got {frame.previous.t_ns} then {frame.sweep.t_ns}")
    return dt


def _aligned_previous(frame: EvalFrame, config: IcpConfig) -> tuple[np.ndarray, np.ndarray]:
    """(previous cloud in the current frame after ego compensation + ICP, the residual transform)."""
    curr_from_prev_pose = curr_from_prev(frame.previous.world_from_sensor, frame.sweep.world_from_sensor)
    prev = transform_points(curr_from_prev_pose, frame.previous.xyz.astype(np.float64))
    rng = np.random.default_rng(config.seed)
    result = icp(_sample(prev, config, rng), _sample(frame.sweep.xyz, config, rng), config)
    residual = result.target_from_source  # current_from_compensated_previous
    return transform_points(residual, prev), residual


class ZeroMotion:
    name = Baseline.ZERO.value

    def reset(self) -> None:
        pass

    def predict(self, frame: EvalFrame) -> np.ndarray:
        return np.zeros((len(frame.sweep), 2), np.float32)


class IcpGlobal:
    """The residual rigid motion after ego compensation, as the flow of every point."""

    name = Baseline.ICP_GLOBAL.value

    def __init__(self, config: IcpConfig = IcpConfig()) -> None:
        self.config = config

    def reset(self) -> None:
        pass

    def predict(self, frame: EvalFrame) -> np.ndarray:
        if frame.previous is None:
            return np.zeros((len(frame.sweep), 2), np.float32)
        _, residual = _aligned_previous(frame, self.config)
        xyz = frame.sweep.xyz.astype(np.float64)
        # The last period's motion continued over the next one: flow(p) = T p - p.
        flow = transform_points(residual, xyz) - xyz
        return (flow[:, :2] / _dt_s(frame)).astype(np.float32)


class IcpPointwise:
    """Each point's flow: from its nearest neighbour in the aligned previous cloud to it."""

    name = Baseline.ICP_POINTWISE.value

    def __init__(self, config: IcpConfig = IcpConfig()) -> None:
        self.config = config

    def reset(self) -> None:
        pass

    def predict(self, frame: EvalFrame) -> np.ndarray:
        n = len(frame.sweep)
        if frame.previous is None:
            return np.zeros((n, 2), np.float32)
        prev, _ = _aligned_previous(frame, self.config)
        xyz = frame.sweep.xyz.astype(np.float64)
        dist, idx = cKDTree(prev).query(xyz, distance_upper_bound=self.config.max_match_m)
        ok = np.isfinite(dist)
        flow = np.zeros((n, 3))
        flow[ok] = xyz[ok] - prev[idx[ok]]
        return (flow[:, :2] / _dt_s(frame)).astype(np.float32)


# ---- Oracle ------------------------------------------------------------------------------------
def oracle_velocity(grid: GridConfig, xy: np.ndarray, velocity_xy: np.ndarray,
                    known: np.ndarray | None = None) -> np.ndarray:
    """Ground truth through the grid: (N, 2) metric x, y and (N, 2) velocity -> (N, 2).

    Each cell takes the velocity of its fastest point (`known` rows only; the max-norm flow),
    then every point reads its cell back (`cell_values_at`; 0 outside the grid or in cells
    without a known point).
    """
    n = len(xy)
    known = np.ones(n, bool) if known is None else known & np.isfinite(velocity_xy).all(axis=1)
    ij = metric_to_cell(grid, xy)
    use = known & (ij[:, 0] >= 0)
    if not use.any():
        return np.zeros((n, 2), np.float32)
    cell = ij[use, 0] * grid.W + ij[use, 1]
    v = velocity_xy[use].astype(np.float32)
    order = np.lexsort((np.hypot(v[:, 0], v[:, 1]), cell))  # by cell, then speed ascending
    last = np.r_[cell[order][1:] != cell[order][:-1], True]  # the fastest row of each cell
    values = np.zeros((2, grid.H * grid.W), np.float32)
    values[:, cell[order][last]] = v[order][last].T
    return cell_values_at(grid, values.reshape(2, grid.H, grid.W), xy)


class Oracle:
    name = Baseline.ORACLE.value

    def __init__(self, grid: GridConfig = GridConfig()) -> None:
        self.grid = grid

    def reset(self) -> None:
        pass

    def predict(self, frame: EvalFrame) -> np.ndarray:
        if frame.gt is None:
            return np.zeros((len(frame.sweep), 2), np.float32)
        return oracle_velocity(self.grid, frame.sweep.xyz[:, :2], frame.gt.velocity[:, :2],
                               frame.gt.valid)


def make_baseline(which: Baseline | str, *, grid: GridConfig = GridConfig(),
                  icp_config: IcpConfig = IcpConfig()) -> Method:
    """The baseline named `which` ("zero", "icp-global", "icp-pointwise", "oracle")."""
    try:
        which = Baseline(which)
    except ValueError:
        raise InputError(f"unknown baseline {which!r}; expected one of "
                         f"{[b.value for b in Baseline]}") from None
    if which is Baseline.ZERO:
        return ZeroMotion()
    if which is Baseline.ICP_GLOBAL:
        return IcpGlobal(icp_config)
    if which is Baseline.ICP_POINTWISE:
        return IcpPointwise(icp_config)
    return Oracle(grid)
