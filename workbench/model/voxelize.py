"""Points -> voxels with scatter ops (the paper's mapping `D`; geometry from `workbench.grid`)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from workbench.grid import GridConfig, point_cells, voxel_centers

__all__ = ["Voxels", "voxelize"]


class Voxels(NamedTuple):
    """The non-empty voxels of a batch of clouds.

    `coords` (M, 4) int64 (b, k, i, j), sorted by column (b, i, j) then layer k; `point_voxel` (N',)
    int64 voxel of each kept point; `features` (N', 6 + E) float32 per kept point
    (x, y, z, x-xc, y-yc, z-zc, extras...); `keep` (N,) bool, the input points inside the grid;
    `column` (M,) int64 index of each voxel's (b, i, j) column in `columns`; `columns` (Ncol, 3)
    int64 (b, i, j) of the non-empty columns, sorted.
    """

    coords: torch.Tensor
    point_voxel: torch.Tensor
    features: torch.Tensor
    keep: torch.Tensor
    column: torch.Tensor
    columns: torch.Tensor

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])


def voxelize(points: torch.Tensor, batch_index: torch.Tensor, grid: GridConfig, batch_size: int) -> Voxels:
    """Assign points to voxels and build the VoxelNet point features.

    Convention: `points` (N, C) float, columns x, y, z (metres, sensor frame) then C-3 extra
    channels passed through as they are; `batch_index` (N,) int64 in [0, batch_size). Points outside
    the grid (x, y extent and z range) are dropped. Voxel (k, i, j) follows `grid.point_cells`
    and its centre `grid.voxel_centers`.
    """
    N, C = points.shape
    assert C >= 3 and batch_index.shape == (N,), (points.shape, batch_index.shape)
    H, W, Z = grid.H, grid.W, grid.Z
    kij, inside = point_cells(grid, points[:, :3])
    keep = inside & (batch_index >= 0) & (batch_index < batch_size)
    rows = keep.nonzero().squeeze(1)  # one nonzero for the three gathers
    pts, kij, b = points.index_select(0, rows), kij.index_select(0, rows), batch_index.index_select(0, rows)
    # Key ordered (b, i, j, k): voxels of one BEV column are contiguous after the sort.
    key = ((b * H + kij[:, 1]) * W + kij[:, 2]) * Z + kij[:, 0]
    voxel_key, point_voxel = torch.unique(key, sorted=True, return_inverse=True)
    k = voxel_key % Z
    col_key = voxel_key // Z
    j = col_key % W
    i = (col_key // W) % H
    vb = col_key // (W * H)
    coords = torch.stack([vb, k, i, j], dim=1)  # (M, 4)
    col_unique, column = torch.unique_consecutive(col_key, return_inverse=True)
    columns = torch.stack([col_unique // (W * H), (col_unique // W) % H, col_unique % W], dim=1)
    centres = voxel_centers(grid, coords[:, 1:]).to(pts.dtype)  # (M, 3) metric x, y, z
    xyz = pts[:, :3]
    features = torch.cat([xyz, xyz - centres[point_voxel], pts[:, 3:]], dim=1)  # (N', 6 + E)
    return Voxels(coords, point_voxel, features, keep, column, columns)
