"""The BEV grid: the one place that knows its geometry (the paper's mapping `D`).

Convention (used by the model, labels, projection to points, output channels and viz):
- A BEV tensor is (..., H, W). Column j follows metric x (forward), row i follows metric y (left):
  `x = x_min_m + (j + 0.5) * cell_m`, `y = y_min_m + (i + 0.5) * cell_m`. So tensor axes and
  metric axes agree and `grid_sample`'s (u, v) is (x, y), with no axis swap.
- Vertical layers: k = floor((z - z_min_m) / z_cell_m), k in [0, Z).
- Normalised coordinates for `affine_grid` / `grid_sample` use `align_corners=False`:
  u = 2 (x - x_min) / (x_max - x_min) - 1, the outer cell edges at +-1.
- Velocities in the grid are (vx, vy) in m/s in the sensor frame of the sweep.
The default extent is a 360 degree square around the sensor, 80 m x 80 m at 0.2 m (400 x 400).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported by the functions that take tensors: the numpy users
    import torch  # of the grid (the rigid method, outputs, objects) do not pay for it

__all__ = [
    "ALIGN_CORNERS",
    "GridConfig",
    "cell_centers",
    "cell_values_at",
    "crop_like",
    "curr_from_prev",
    "metric_to_cell",
    "point_cells",
    "warp_theta",
]

ALIGN_CORNERS = False


@dataclass(frozen=True)
class GridConfig:
    x_min_m: float = -40.0
    x_max_m: float = 40.0
    y_min_m: float = -40.0
    y_max_m: float = 40.0
    cell_m: float = 0.2
    z_min_m: float = -3.0
    z_max_m: float = 2.0
    z_cell_m: float = 0.5

    def __post_init__(self) -> None:
        for lo, hi, cell, name in (
            (self.x_min_m, self.x_max_m, self.cell_m, "x"),
            (self.y_min_m, self.y_max_m, self.cell_m, "y"),
            (self.z_min_m, self.z_max_m, self.z_cell_m, "z"),
        ):
            if not (hi > lo and cell > 0):
                raise ValueError(f"grid {name} range must be increasing with a positive cell, "
                                 f"got ({lo}, {hi}) / {cell}")
            n = (hi - lo) / cell
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"grid {name} extent {hi - lo} m is not a multiple of {cell} m")

    @property
    def W(self) -> int:
        return round((self.x_max_m - self.x_min_m) / self.cell_m)

    @property
    def H(self) -> int:
        return round((self.y_max_m - self.y_min_m) / self.cell_m)

    @property
    def Z(self) -> int:
        return round((self.z_max_m - self.z_min_m) / self.z_cell_m)

    @property
    def shape(self) -> tuple[int, int]:
        return self.H, self.W

    @classmethod
    def square(cls, half_extent_m: float, cell_m: float = 0.2, **kw) -> "GridConfig":
        return cls(-half_extent_m, half_extent_m, -half_extent_m, half_extent_m, cell_m, **kw)


def metric_to_cell(grid: GridConfig, xy: np.ndarray) -> np.ndarray:
    """(N, 2) metric x, y -> (N, 2) integer (row i, col j); out-of-grid rows are -1."""
    j = np.floor((xy[:, 0] - grid.x_min_m) / grid.cell_m).astype(np.int64)
    i = np.floor((xy[:, 1] - grid.y_min_m) / grid.cell_m).astype(np.int64)
    ok = (i >= 0) & (i < grid.H) & (j >= 0) & (j < grid.W)
    out = np.stack([i, j], axis=1)
    out[~ok] = -1
    return out


def point_cells(grid: GridConfig, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) points -> ((N, 3) int64 (k, i, j) voxel indices, (N,) bool inside the grid)."""
    import torch

    k = torch.floor((xyz[:, 2] - grid.z_min_m) / grid.z_cell_m).long()
    i = torch.floor((xyz[:, 1] - grid.y_min_m) / grid.cell_m).long()
    j = torch.floor((xyz[:, 0] - grid.x_min_m) / grid.cell_m).long()
    ok = (k >= 0) & (k < grid.Z) & (i >= 0) & (i < grid.H) & (j >= 0) & (j < grid.W)
    return torch.stack([k, i, j], dim=1), ok


def cell_values_at(grid: GridConfig, values: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Project a grid onto points: (C, H, W) values, (N, 2) metric x, y -> (N, C), 0 outside."""
    C = values.shape[0]
    ij = metric_to_cell(grid, xy)
    out = np.zeros((xy.shape[0], C), dtype=values.dtype)
    ok = ij[:, 0] >= 0
    out[ok] = values[:, ij[ok, 0], ij[ok, 1]].T
    return out


def cell_centers(grid: GridConfig) -> np.ndarray:
    """(H, W, 2) float64 metric (x, y) of every cell centre."""
    x = grid.x_min_m + (np.arange(grid.W) + 0.5) * grid.cell_m
    y = grid.y_min_m + (np.arange(grid.H) + 0.5) * grid.cell_m
    xx, yy = np.meshgrid(x, y)  # (H, W) each: rows follow y, columns follow x
    return np.stack([xx, yy], axis=-1)


def voxel_centers(grid: GridConfig, kij: torch.Tensor) -> torch.Tensor:
    """(M, 3) int (k, i, j) -> (M, 3) float metric (x, y, z) voxel centres."""
    import torch

    x = grid.x_min_m + (kij[:, 2].float() + 0.5) * grid.cell_m
    y = grid.y_min_m + (kij[:, 1].float() + 0.5) * grid.cell_m
    z = grid.z_min_m + (kij[:, 0].float() + 0.5) * grid.z_cell_m
    return torch.stack([x, y, z], dim=1)


def curr_from_prev(world_from_prev: np.ndarray, world_from_curr: np.ndarray) -> np.ndarray:
    """The paper's `T_{i-1,i} = T_i^{-1} T_{i-1}`: (..., 4, 4) maps previous-frame points to the current one."""
    return np.linalg.inv(world_from_curr) @ world_from_prev


def warp_theta(grid: GridConfig, curr_from_prev_: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) `curr_from_prev` -> (B, 2, 3) `theta` for `affine_grid(theta, align_corners=False)`.

    Convention: `grid_sample` pulls, so theta maps each output (current-frame) cell's normalised
    (u, v) to the input (previous-frame) normalised position: theta = N @ prev_from_curr @ N^-1,
    where N maps metric (x, y) to (u, v). Only the yaw and the planar shift of the transform are
    used (a BEV warp cannot represent roll, pitch or dz). Output dtype follows the input.
    """
    import torch

    m = curr_from_prev_
    assert m.ndim == 3 and m.shape[1:] == (4, 4), m.shape
    yaw = torch.atan2(m[:, 1, 0], m[:, 0, 0])
    c, s = torch.cos(yaw), torch.sin(yaw)
    tx, ty = m[:, 0, 3], m[:, 1, 3]
    # prev_from_curr in 2D: R^T (p - t)
    r = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)  # (B, 2, 2) = R^T
    t = -(r @ torch.stack([tx, ty], -1).unsqueeze(-1)).squeeze(-1)  # (B, 2)
    sx = (grid.x_max_m - grid.x_min_m) / 2
    sy = (grid.y_max_m - grid.y_min_m) / 2
    cx = (grid.x_max_m + grid.x_min_m) / 2
    cy = (grid.y_max_m + grid.y_min_m) / 2
    scale = m.new_tensor([sx, sy])
    centre = m.new_tensor([cx, cy])
    # p_metric = scale * uv + centre; uv_in = (R^T (scale*uv + centre) + t - centre) / scale
    a = r * scale.view(1, 1, 2) / scale.view(1, 2, 1)
    b = ((r @ centre.view(1, 2, 1)).squeeze(-1) + t - centre) / scale
    return torch.cat([a, b.unsqueeze(-1)], dim=-1)


def crop_like(grid: GridConfig, half_extent_m: float, centre_xy_m=(0.0, 0.0)) -> GridConfig:
    """A smaller grid with the same cells and layers (for training on random BEV crops)."""
    cx, cy = centre_xy_m
    snap = lambda v: math.floor(v / grid.cell_m + 0.5) * grid.cell_m  # noqa: E731
    return GridConfig(
        snap(cx - half_extent_m), snap(cx - half_extent_m) + 2 * half_extent_m,
        snap(cy - half_extent_m), snap(cy - half_extent_m) + 2 * half_extent_m,
        grid.cell_m, grid.z_min_m, grid.z_max_m, grid.z_cell_m,
    )
