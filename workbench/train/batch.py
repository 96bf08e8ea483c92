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

__all__ = ["Batch", "choose_crop", "make_batch"]


@dataclass(frozen=True)
class Batch:
    """Model inputs and targets for B sequences of T sweeps.

    points[t] (N_t, C) float32 and batch_index[t] (N_t,) int64: sweep t of every sequence;
    world_from_sensor (B, T, 4, 4) float64; grid: the crop; labels: the last sweep's (B, ...).
    """

    points: list[torch.Tensor]
    batch_index: list[torch.Tensor]
    world_from_sensor: torch.Tensor
    grid: GridConfig
    labels: Labels

    def to(self, device: torch.device | str) -> "Batch":
        lab = self.labels
        return Batch(
            points=[p.to(device) for p in self.points],
            batch_index=[b.to(device) for b in self.batch_index],
            world_from_sensor=self.world_from_sensor.to(device),
            grid=self.grid,
            labels=Labels(lab.velocity.to(device), lab.known.to(device), lab.dynamic.to(device),
                          lab.ignore.to(device)),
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
    """Crop every sweep to `grid` (x, y only: the voxeliser owns the z layers) and label the
    last sweep of each sample."""
    T = len(samples[0].points)
    if any(len(s.points) != T for s in samples):
        raise ValueError(f"all samples need {T} sweeps, got {[len(s.points) for s in samples]}")
    points, batch_index = [], []
    labels = []
    for t in range(T):
        per_t, idx_t = [], []
        for b, s in enumerate(samples):
            p = s.points[t]
            inside = ((p[:, 0] >= grid.x_min_m) & (p[:, 0] < grid.x_max_m)
                      & (p[:, 1] >= grid.y_min_m) & (p[:, 1] < grid.y_max_m))
            per_t.append(p[inside])
            idx_t.append(np.full(int(inside.sum()), b, np.int64))
            if t == T - 1:
                ign = None if s.ignore_points is None else s.ignore_points[inside]
                labels.append(rasterize_labels(grid, s.boxes, p[inside, :3],
                                               dynamic_threshold_mps=dynamic_threshold_mps,
                                               ignore_points=ign))
        points.append(torch.from_numpy(np.concatenate(per_t)))
        batch_index.append(torch.from_numpy(np.concatenate(idx_t)))
    poses = torch.from_numpy(np.stack([s.world_from_sensor for s in samples]))  # (B, T, 4, 4)
    return Batch(points, batch_index, poses, grid, Labels.stack(labels))
