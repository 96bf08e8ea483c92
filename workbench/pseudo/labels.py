"""One sweep's pseudo-labels from the rigid method's decisions (pure functions, no I/O).

Input: the current sweep's points, the rigid check's per-point velocity and moving flag (its
accepted clusters), its moving flag with the acceptance margins opened (every cluster whose
fitted motion beats zero motion at all: `RigidResult.point_loose`), and the previous sweep moved into the current frame.
Output (`SweepLabels`): per point a velocity, an object id, a confidence and an ignore flag, and
one box per moving object.

- Objects: the moving points grouped by 8-connected BEV cells (`cell_m`, dilated by one cell,
  as the rigid method clusters) into boxes: the minimum-area rectangle of their xy, z from their
  lowest to highest point, velocity their mean, yaw rate the least-squares rotation of their
  velocity field about the centre (`v(p) = v_c + omega x (p - c)`, the rasteriser's model).
- Confidence of an object, in [0, 1]: how much better its motion explains it than zero motion
  does, `(inliers(T) - inliers(0)) / gain_full`, times `min(1, points / points_full)`, floored
  at `min_confidence` (it was accepted). inliers(T): the share of the object's points that,
  moved back by their velocity over dt, lie within `inlier_m` of a previous point.
- Ignore: clusters that the looser check moves and the rigid check does not (an ambiguous fit:
  neither "static" nor "moving" can be taught), and points beyond `max_range_m`. A whole sweep
  is ignored by the caller (`ignore_all`).

Convention: sensor frame of the current sweep, metres, m/s over the ground; `prev_in_curr`
already moved by `curr_from_prev` (the refined ego motion).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from readers.groundtruth import Box
from workbench.errors import ConfigError

__all__ = ["LabelConfig", "SweepLabels", "ignore_all", "sweep_labels"]


@dataclass(frozen=True)
class LabelConfig:
    max_range_m: float = 40.0  # points farther from the sensor are ignored (sparse fits)
    cell_m: float = 0.2
    inlier_m: float = 0.15
    gain_full: float = 0.5  # an inlier gain this large gives full confidence
    points_full: int = 40  # an object with this many points or more gives full confidence
    min_confidence: float = 0.1
    min_side_m: float = 0.3

    def __post_init__(self) -> None:
        for name in ("max_range_m", "cell_m", "inlier_m", "gain_full", "min_side_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.min_confidence <= 1 or self.points_full < 1:
            raise ConfigError(f"need 0 < min_confidence <= 1 and points_full >= 1, got "
                              f"{self.min_confidence} and {self.points_full}")


class SweepLabels(NamedTuple):
    """`velocity` (N, 2) float32 m/s, `instance_id` (N,) int32 (-1 static), `confidence` (N,)
    float32, `valid` (N,) bool (False = ignore); `boxes` the moving objects (their `score` is the
    confidence) and `yaw_rate` (K,) rad/s, row for row."""

    velocity: np.ndarray
    instance_id: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    boxes: list[Box]
    yaw_rate: np.ndarray


def ignore_all(n: int) -> SweepLabels:
    """Labels of a sweep that teaches nothing: every point ignored, no box."""
    return SweepLabels(np.zeros((n, 2), np.float32), np.full(n, -1, np.int32),
                       np.zeros(n, np.float32), np.zeros(n, bool), [], np.zeros(0))


def sweep_labels(xyz: np.ndarray, velocity: np.ndarray, moving: np.ndarray,
                 loosely_moving: np.ndarray, prev_in_curr: np.ndarray, dt_s: float,
                 config: LabelConfig = LabelConfig(), first_id: int = 0) -> SweepLabels:
    """See the module docstring. `xyz` (N, 3), `velocity` (N, 2), `moving` / `loosely_moving`
    (N,) bool, `prev_in_curr` (M, 3); box ids count up from `first_id`."""
    from workbench.objects import min_area_rect

    c = config
    xyz = np.asarray(xyz, np.float32)[:, :3]
    n = len(xyz)
    moving = np.asarray(moving, bool)
    out_v = np.where(moving[:, None], velocity, 0).astype(np.float32)
    instance = np.full(n, -1, np.int32)
    confidence = np.ones(n, np.float32)
    far = np.hypot(xyz[:, 0], xyz[:, 1]) > c.max_range_m
    ambiguous = np.asarray(loosely_moving, bool) & ~moving
    valid = ~(far | ambiguous)
    boxes, rates = [], []
    groups = _groups(xyz[:, :2], moving, c.cell_m)
    tree = cKDTree(prev_in_curr[:, :3]) if len(prev_in_curr) else None
    for k, idx in enumerate(groups):
        p, v = xyz[idx].astype(np.float64), out_v[idx].astype(np.float64)
        centre_xy, size_lw, yaw = min_area_rect(p[:, :2], c.min_side_m)
        z0, z1 = float(p[:, 2].min()), float(p[:, 2].max())
        v_mean = v.mean(axis=0)
        d = p[:, :2] - centre_xy
        den = float((d ** 2).sum())
        # omega minimises sum |v - v_mean - omega (-dy, dx)|^2
        omega = float((d[:, 0] * (v[:, 1] - v_mean[1]) - d[:, 1] * (v[:, 0] - v_mean[0])).sum()
                      / den) if den > 1e-6 else 0.0
        conf = _confidence(p, v, tree, dt_s, c)
        box_id = first_id + k
        boxes.append(Box(id=box_id, cls="other",
                         center=np.array([centre_xy[0], centre_xy[1], (z0 + z1) / 2]),
                         size=np.array([size_lw[0], size_lw[1], max(z1 - z0, c.min_side_m)]),
                         yaw=yaw, velocity=np.array([v_mean[0], v_mean[1], 0.0]), score=conf))
        rates.append(omega)
        instance[idx] = box_id
        confidence[idx] = conf
        valid[idx] = True  # an accepted object is taught, even where it crosses the range
    confidence[~valid] = 0.0
    return SweepLabels(out_v, instance, confidence, valid, boxes, np.asarray(rates, np.float64))


def _groups(xy: np.ndarray, moving: np.ndarray, cell_m: float) -> list[np.ndarray]:
    """Indices of the moving points, one array per 8-connected group of (dilated) BEV cells."""
    idx = np.flatnonzero(moving)
    if len(idx) == 0:
        return []
    ij = np.floor(xy[idx] / cell_m).astype(np.int64)
    lo = ij.min(axis=0) - 1
    ij -= lo
    H, W = ij.max(axis=0) + 2
    occ = np.zeros((H, W), bool)
    occ[ij[:, 0], ij[:, 1]] = True
    occ = ndimage.binary_dilation(occ, structure=np.ones((3, 3), bool))
    lab, count = ndimage.label(occ, structure=np.ones((3, 3), bool))
    point_lab = lab[ij[:, 0], ij[:, 1]]
    order = np.argsort(point_lab, kind="stable")
    starts = np.searchsorted(point_lab[order], np.arange(1, count + 2))
    return [idx[order[starts[k]:starts[k + 1]]] for k in range(count)
            if starts[k + 1] > starts[k]]


def _confidence(p: np.ndarray, v: np.ndarray, tree: cKDTree | None, dt_s: float,
                c: LabelConfig) -> float:
    size = min(1.0, len(p) / c.points_full)
    if tree is None or dt_s <= 0:
        return c.min_confidence
    back = p.copy()
    back[:, :2] -= v * dt_s  # where each point was one sweep ago under its motion
    d_t, _ = tree.query(back, k=1, distance_upper_bound=c.inlier_m)
    d_0, _ = tree.query(p, k=1, distance_upper_bound=c.inlier_m)
    gain = float(np.mean(d_t <= c.inlier_m) - np.mean(d_0 <= c.inlier_m))
    return float(np.clip(gain / c.gain_full * size, c.min_confidence, 1.0))
