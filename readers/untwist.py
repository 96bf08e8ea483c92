"""Untwisting (de-skew): move every point from its own measurement time to the sweep time.

Convention: a point p measured at t_p in the sensor frame goes to
`sensor_at_sweep_from_world @ world_from_sensor(t_p) @ p`, so the whole sweep is expressed in the
sensor frame at `t_ns` (AMDNet, "untwisted" sweeps). Per-point times are bucketed into `bin_ns`
bins (0.1 ms by default: in half a bin a 20 m/s vehicle moves 1 mm, and a 1 rad/s turn moves a
point 50 m away by 2.5 mm) and the pose is interpolated once per non-empty bin (at most ~1000
for a 0.1 s sweep), never per point. The time column keeps the original offsets (when each
point was measured); `Sweep.untwisted` says the geometry now refers to `t_ns`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from readers.sweep import TIME_FIELD
from workbench.errors import DecodeError

__all__ = ["BIN_NS", "MAX_SPAN_NS", "untwist_points"]

BIN_NS = 100_000
MAX_SPAN_NS = 1_000_000_000  # a sweep longer than 1 s means the time field was misread


def untwist_points(
    points: np.ndarray, fields: tuple[str, ...], t_ns: int,
    world_from_sensor_at: Callable[[np.ndarray], np.ndarray], *, bin_ns: int = BIN_NS,
) -> np.ndarray:
    """(N, C) float32 points with a `time_offset_ns` column -> new (N, C) array, xyz untwisted.

    `world_from_sensor_at(times (K,) int64 ns) -> (K, 4, 4)` gives the sensor pose.
    """
    N, C = points.shape
    if N == 0:
        return points.copy()
    offsets = np.nan_to_num(points[:, fields.index(TIME_FIELD)], nan=0.0).astype(np.float64)
    lo, hi = float(offsets.min()), float(offsets.max())
    if hi - lo > MAX_SPAN_NS:
        raise DecodeError(f"per-point times span {(hi - lo) / 1e9:.3f} s (offsets {lo:.4g} .. "
                          f"{hi:.4g} ns); expected under {MAX_SPAN_NS / 1e9:.0f} s for one sweep")
    b = np.floor(offsets / bin_ns).astype(np.int64)  # (N,)
    b0 = int(b.min())
    present = np.bincount(b - b0) > 0  # (B_all,)
    bins = np.flatnonzero(present) + b0  # (B,) non-empty bins
    lookup = np.cumsum(present) - 1  # bin index -> row in `bins`
    idx = lookup[b - b0]  # (N,)

    times = np.append(t_ns + bins * bin_ns + bin_ns // 2, t_ns).astype(np.int64)  # (B + 1,)
    poses = world_from_sensor_at(times)  # (B + 1, 4, 4)
    sweep_r = poses[-1, :3, :3]
    # sensor_at_sweep_from_sensor_at_bin = inv(W_sweep) @ W_bin
    rot = np.einsum("ji,bjk->bik", sweep_r, poses[:-1, :3, :3])  # (B, 3, 3)
    trans = np.einsum("ji,bj->bi", sweep_r, poses[:-1, :3, 3] - poses[-1, :3, 3])  # (B, 3)

    out = points.copy()
    xyz = points[:, :3].astype(np.float64)  # (N, 3)
    out[:, :3] = np.einsum("nij,nj->ni", rot[idx], xyz) + trans[idx]
    return out
