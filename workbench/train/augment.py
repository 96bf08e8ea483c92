"""Whole-sequence augmentation (paper §1, "Training"): a random rotation about z and a random
scale, applied consistently to the points, poses, boxes and velocities of all T sweeps.

Convention: the augmentation is the similarity `M = [s R_z(theta) | 0]` applied to every local
(sensor) frame: `p' = M p`. For the poses to stay consistent the world is scaled by the same s
(`S = diag(s, s, s, 1)`): `world_from_sensor' = S @ world_from_sensor @ M^-1`, which is still
rigid (rotation `R_t R^T`, translation `s t_t`) and gives `curr_from_prev' = M curr_from_prev M^-1`,
so static points of sweep t-1 mapped by the new `curr_from_prev` land on the new sweep t points.
Velocities scale and rotate with the points (`v' = s R v`, time is not scaled); box centres
`c' = M c`, sizes `s * size`, yaws `yaw + theta`; yaw rates are unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from workbench.labels import LabelBoxes

__all__ = ["SequenceSample", "augment_boxes", "augment_sequence", "random_augmentation",
           "similarity"]


@dataclass(frozen=True)
class SequenceSample:
    """T consecutive sweeps ending at the labelled one.

    points: T arrays (N_t, C) float32 in each sweep's sensor frame (x, y, z first);
    world_from_sensor (T, 4, 4) float64; boxes: the last sweep's label boxes (its sensor frame);
    ignore_points (N_last,) bool or None: last-sweep points of movers no label covers.
    earlier_boxes / earlier_ignore: the same for the k sweeps before the last one (oldest
    first, each in its own sensor frame) when a loss covers several steps; empty otherwise.
    box_weights: None (every label weighs 1), or one (K,) array of loss weights per labelled
    sweep, oldest first, row for row with its boxes (pseudo-labels' confidences).
    """

    points: tuple[np.ndarray, ...]
    world_from_sensor: np.ndarray
    boxes: LabelBoxes
    ignore_points: np.ndarray | None = None
    earlier_boxes: tuple[LabelBoxes, ...] = ()
    earlier_ignore: tuple[np.ndarray | None, ...] = ()
    box_weights: tuple[np.ndarray, ...] | None = None

    def __post_init__(self) -> None:
        T = len(self.points)
        assert self.world_from_sensor.shape == (T, 4, 4), (self.world_from_sensor.shape, T)
        k = len(self.earlier_boxes)
        assert len(self.earlier_ignore) == k < T, (k, len(self.earlier_ignore), T)
        for ign, p in zip((*self.earlier_ignore, self.ignore_points), self.points[T - 1 - k:]):
            assert ign is None or ign.shape == (p.shape[0],), (ign.shape, p.shape)
        if self.box_weights is not None:
            assert [len(w) for w in self.box_weights] == \
                [len(b) for b in (*self.earlier_boxes, self.boxes)], self.box_weights

    @property
    def label_sweeps(self) -> int:
        """How many of the last sweeps carry labels (1 + len(earlier_boxes))."""
        return 1 + len(self.earlier_boxes)

    def step_labels(self) -> list[tuple[int, LabelBoxes, np.ndarray | None]]:
        """(sweep index, boxes, ignore_points) of every labelled sweep, oldest first."""
        T, k = len(self.points), len(self.earlier_boxes)
        boxes = (*self.earlier_boxes, self.boxes)
        ignore = (*self.earlier_ignore, self.ignore_points)
        return [(T - 1 - k + i, b, ign) for i, (b, ign) in enumerate(zip(boxes, ignore))]

    def step_weights(self) -> list[np.ndarray]:
        """(K,) loss weights of every labelled sweep's boxes, in `step_labels`' order."""
        if self.box_weights is not None:
            return list(self.box_weights)
        return [np.ones(len(b)) for b in (*self.earlier_boxes, self.boxes)]


def similarity(rotation_rad: float, scale: float) -> np.ndarray:
    """(4, 4) float64 `M = [s R_z | 0]`."""
    c, s = math.cos(rotation_rad), math.sin(rotation_rad)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, :3] *= scale
    return m


def augment_sequence(sample: SequenceSample, rotation_rad: float, scale: float) -> SequenceSample:
    """The sample seen through `M = [scale R_z(rotation_rad) | 0]` (see the module docstring)."""
    m = similarity(rotation_rad, scale)
    m_inv = similarity(-rotation_rad, 1.0 / scale)
    world_scale = np.diag([scale, scale, scale, 1.0])
    lin = m[:3, :3].astype(np.float32)

    points = []
    for p in sample.points:  # T sweeps, each vectorised
        q = p.copy()
        q[:, :3] = p[:, :3] @ lin.T
        points.append(q)
    poses = world_scale @ sample.world_from_sensor @ m_inv  # (T, 4, 4)

    boxes = augment_boxes(sample.boxes, rotation_rad, scale)
    earlier = tuple(augment_boxes(b, rotation_rad, scale) for b in sample.earlier_boxes)
    return replace(sample, points=tuple(points), world_from_sensor=poses, boxes=boxes,
                   earlier_boxes=earlier)


def augment_boxes(boxes: LabelBoxes, rotation_rad: float, scale: float) -> LabelBoxes:
    """Label boxes seen through `M = [scale R_z(rotation_rad) | 0]`."""
    m = similarity(rotation_rad, scale)
    return LabelBoxes(
        center=boxes.center @ m[:3, :3].T,
        size=boxes.size * scale,
        yaw=boxes.yaw + rotation_rad,
        velocity=boxes.velocity @ m[:2, :2].T,  # s R in the plane
        yaw_rate=boxes.yaw_rate.copy(),
    )


def random_augmentation(rng: np.random.Generator, rotation_max_rad: float,
                        scale_range: tuple[float, float]) -> tuple[float, float]:
    """(rotation_rad, scale): rotation uniform in +-rotation_max_rad, scale uniform in range."""
    theta = float(rng.uniform(-rotation_max_rad, rotation_max_rad))
    scale = float(rng.uniform(*scale_range))
    return theta, scale
