"""FlowNet3D's input from two consecutive sweeps, as the authors prepared KITTI: both clouds in
the current sensor frame (the previous one moved by the poses: ego compensation), ground
removed, cropped to the region, and each subsampled to a fixed number of points.

The network runs backwards in time, `FlowNet3D(current, previous)`: the flow it returns moves
each current point to where it was one sweep earlier, so the current sweep's own points get a
flow without waiting for the next sweep (eval scores the current sweep's points). Their velocity
over the ground is `-flow / dt`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from readers import Sweep
from readers.transforms import transform_points
from workbench.flownet3d.model import FlowNet3DConfig
from workbench.grid import curr_from_prev

__all__ = ["PairInput", "backward_flow", "pair_input", "subsample"]


class PairInput(NamedTuple):
    curr_xyz: np.ndarray  # (N1, 3) float32, the current sweep's kept points, its sensor frame
    curr_rows: np.ndarray  # (N1,) int64, their rows in the sweep
    prev_xyz: np.ndarray  # (N2, 3) float32, the previous sweep's kept points in the current frame
    dt_s: float  # current minus previous sweep time


def _kept(xyz: np.ndarray, config: FlowNet3DConfig) -> np.ndarray:
    """(N, 3) sensor-frame points -> (N,) bool: in the region and not ground."""
    from workbench.eval.metrics import estimate_road

    (x0, x1), (y0, y1) = config.x_range_m, config.y_range_m
    keep = (xyz[:, 0] > x0) & (xyz[:, 0] < x1) & (xyz[:, 1] > y0) & (xyz[:, 1] < y1)
    rows = np.flatnonzero(keep)
    # The height map is built from the region's points only: the ground under the region.
    keep[rows[estimate_road(xyz[rows], config.ground_clearance_m)]] = False
    return keep


def pair_input(sweep: Sweep, previous: Sweep, config: FlowNet3DConfig) -> PairInput:
    """The kept points of `sweep` and of `previous` (moved into `sweep`'s frame by the poses)."""
    dt_s = (sweep.t_ns - previous.t_ns) * 1e-9
    if not dt_s > 0:
        raise ValueError(f"sweep times must increase, got {previous.t_ns} then {sweep.t_ns}")
    xyz = sweep.xyz.astype(np.float64)
    prev = transform_points(curr_from_prev(previous.world_from_sensor, sweep.world_from_sensor),
                            previous.xyz.astype(np.float64))
    rows = np.flatnonzero(_kept(xyz, config))
    return PairInput(xyz[rows].astype(np.float32), rows,
                     prev[_kept(prev, config)].astype(np.float32), dt_s)


def subsample(n: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` row indices of n rows: a random subset, or every row plus random repeats when
    there are fewer than `count` (duplicates change neither FPS nor the max-pools)."""
    if n == 0:
        raise ValueError("cannot subsample an empty cloud")
    if n >= count:
        return rng.choice(n, count, replace=False)
    return np.concatenate([np.arange(n), rng.choice(n, count - n, replace=True)])


def backward_flow(velocity: np.ndarray, dt_s: float) -> np.ndarray:
    """(N, 3) velocity m/s over the ground -> (N, 3) flow m back to the previous sweep's time."""
    return -np.asarray(velocity, np.float32) * np.float32(dt_s)
