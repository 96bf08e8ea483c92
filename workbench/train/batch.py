"""From sampled sequences to one model batch: a shared random BEV crop, points inside it, labels.

The model takes one grid per batch (`AMDNet.forward(..., grid)`), so the B sequences share a crop
extent in their own (augmented) sensor frames; since every sequence has its own random rotation,
the crop still covers a different part of each scene. Crops are not re-centred on the sensor:
the VFE sees absolute point coordinates, which must keep the meaning they have at inference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from workbench.grid import GridConfig, crop_like
from workbench.labels import DYNAMIC_THRESHOLD_MPS, LabelBoxes, Labels, rasterize_labels
from workbench.train.augment import SequenceSample
from workbench.train.confidence import box_weight_grid

__all__ = ["Batch", "choose_crop", "make_batch"]


@dataclass(frozen=True)
class Batch:
    """Model inputs and targets for B sequences of T sweeps.

    points[t] (N_t, C) float32 and batch_index[t] (N_t,) int64: sweep t of every sequence;
    world_from_sensor (B, T, 4, 4) float64; grid: the crop; labels: those of the last
    `label_sweeps` sweeps of each sequence, (B * label_sweeps, ...) with sequence b's sweeps at
    b * label_sweeps + i, oldest first (the order of `AMDNet.forward(..., steps=k)` flattened);
    weight: None, or (B * label_sweeps, H, W) float32 loss weights in the labels' order when a
    sample carries box weights (`workbench.train.confidence`).
    """

    points: list[torch.Tensor]
    batch_index: list[torch.Tensor]
    world_from_sensor: torch.Tensor
    grid: GridConfig
    labels: Labels
    label_sweeps: int = 1
    weight: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(
            points=[p.to(device) for p in self.points],
            batch_index=[b.to(device) for b in self.batch_index],
            world_from_sensor=self.world_from_sensor.to(device),
            grid=self.grid,
            labels=self.labels.to(device),
            label_sweeps=self.label_sweeps,
            weight=None if self.weight is None else self.weight.to(device),
        )


def choose_crop(rng: np.random.Generator, grid: GridConfig, crop_m: float,
                boxes: list[LabelBoxes], *, mover_prob: float = 0.5,
                dynamic_threshold_mps: float = DYNAMIC_THRESHOLD_MPS) -> GridConfig:
    """A `crop_m` x `crop_m` grid inside `grid` (same cells and layers).

    With probability `mover_prob` it is centred (with jitter of a quarter crop) on a random moving
    box among `boxes` (the samples' label boxes), else uniformly; either way it stays inside `grid`.
    """
    half = crop_m / 2
    lo = np.array([grid.x_min_m + half, grid.y_min_m + half])
    hi = np.array([grid.x_max_m - half, grid.y_max_m - half])
    if (hi < lo).any():
        return grid  # the crop is at least the whole grid
    movers = [b.center[np.hypot(*b.velocity.T) > dynamic_threshold_mps, :2] for b in boxes]
    movers = np.concatenate(movers) if movers else np.zeros((0, 2))
    movers = movers[((movers >= [grid.x_min_m, grid.y_min_m])
                     & (movers <= [grid.x_max_m, grid.y_max_m])).all(axis=1)]
    if len(movers) and rng.random() < mover_prob:
        centre = movers[rng.integers(len(movers))] + rng.uniform(-half / 2, half / 2, 2)
    else:
        centre = rng.uniform(lo, hi)
    centre = np.clip(centre, lo, hi)
    crop = crop_like(grid, half, (float(centre[0]), float(centre[1])))
    return crop


def make_batch(samples: list[SequenceSample], grid: GridConfig, *,
               dynamic_threshold_mps: float = DYNAMIC_THRESHOLD_MPS) -> Batch:
    """Crop every sweep to `grid` (x, y only: the voxeliser owns the z layers) and label each
    sample's labelled sweeps (the last one, or the last `label_sweeps`: all samples alike)."""
    T, k = len(samples[0].points), samples[0].label_sweeps
    if any(len(s.points) != T or s.label_sweeps != k for s in samples):
        raise ValueError(f"all samples need {T} sweeps with {k} labelled, got "
                         f"{[(len(s.points), s.label_sweeps) for s in samples]}")
    inside = [[_inside(grid, p) for p in s.points] for s in samples]
    points = [torch.from_numpy(np.concatenate([s.points[t][m[t]] for s, m in zip(samples, inside)]))
              for t in range(T)]
    batch_index = [torch.from_numpy(np.concatenate(
        [np.full(int(m[t].sum()), b, np.int64) for b, m in enumerate(inside)])) for t in range(T)]
    labels, weights = [], []
    weighted = any(s.box_weights is not None for s in samples)
    for s, m in zip(samples, inside):
        for (t, boxes, ignore), w in zip(s.step_labels(), s.step_weights()):
            labels.append(rasterize_labels(grid, boxes, s.points[t][m[t], :3],
                                           dynamic_threshold_mps=dynamic_threshold_mps,
                                           ignore_points=None if ignore is None else ignore[m[t]]))
            if weighted:
                weights.append(box_weight_grid(grid, boxes, w))
    poses = torch.from_numpy(np.stack([s.world_from_sensor for s in samples]))  # (B, T, 4, 4)
    weight = torch.from_numpy(np.stack(weights)) if weighted else None  # (B * k, H, W)
    return Batch(points, batch_index, poses, grid, Labels.stack(labels), label_sweeps=k,
                 weight=weight)


def _inside(grid: GridConfig, p: np.ndarray) -> np.ndarray:
    return ((p[:, 0] >= grid.x_min_m) & (p[:, 0] < grid.x_max_m)
            & (p[:, 1] >= grid.y_min_m) & (p[:, 1] < grid.y_max_m))
