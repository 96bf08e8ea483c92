"""Points -> voxels with one sort and no loop over points (the paper's mapping `D`; geometry
from `workbench.grid`)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from workbench.grid import GridConfig, point_cells, voxel_centers

__all__ = ["Voxels", "voxelize"]


class Voxels(NamedTuple):
    """The non-empty voxels of a batch of clouds, and their points voxel by voxel.

    `coords` (M, 4) int64 (b, k, i, j), sorted by column (b, i, j) then layer k; `keep` (N,) bool,
    the input points inside the grid; `column` (M,) int64 index of each voxel's (b, i, j) column
    in `columns`; `columns` (Ncol, 3) int64 (b, i, j) of the non-empty columns, sorted.
    The N' kept points, voxel by voxel: `sorted_features` (N', 6 + E) float32
    (x, y, z, x-xc, y-yc, z-zc, extras...), `sorted_voxel` (N',) int64 their voxel
    (non-decreasing), `counts` (M,) int64 points per voxel, `order` (N',) int64 each row's
    position among the kept points (input order). A max over each voxel's points is a segment
    reduction over contiguous rows. `features` and `point_voxel` give the same rows in input order.
    """

    coords: torch.Tensor
    keep: torch.Tensor
    column: torch.Tensor
    columns: torch.Tensor
    sorted_features: torch.Tensor
    sorted_voxel: torch.Tensor
    counts: torch.Tensor
    order: torch.Tensor

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def features(self) -> torch.Tensor:
        """(N', 6 + E) point features of the kept points in input order."""
        return self.sorted_features.new_empty(self.sorted_features.shape).index_copy_(
            0, self.order, self.sorted_features)

    @property
    def point_voxel(self) -> torch.Tensor:
        """(N',) int64 voxel of each kept point, in input order."""
        return torch.empty_like(self.sorted_voxel).index_copy_(0, self.order, self.sorted_voxel)


def voxelize(points: torch.Tensor, batch_index: torch.Tensor, grid: GridConfig,
             batch_size: int) -> Voxels:
    """Assign points to voxels and build the VoxelNet point features.

    Convention: `points` (N, C) float, columns x, y, z (metres, sensor frame) then C-3 extra
    channels passed through as they are; `batch_index` (N,) int64 in [0, batch_size). Points outside
    the grid (x, y extent and z range) are dropped. Voxel (k, i, j) follows `grid.point_cells`
    and its centre `grid.voxel_centers`.

    One sort of the kept points' voxel keys gives the voxels, the voxel of each point and the
    points' voxel order; every other step is elementwise or a gather.
    """
    N, C = points.shape
    assert C >= 3 and batch_index.shape == (N,), (points.shape, batch_index.shape)
    H, W, Z = grid.H, grid.W, grid.Z
    kij, inside = point_cells(grid, points[:, :3])
    keep = inside & (batch_index >= 0) & (batch_index < batch_size)
    # Key ordered (b, i, j, k): voxels of one BEV column are contiguous after the sort.
    key = ((batch_index * H + kij[:, 1]) * W + kij[:, 2]) * Z + kij[:, 0]  # (N,), valid where kept
    rows = keep.nonzero().squeeze(1)
    key = key.index_select(0, rows)
    if batch_size * H * W * Z < 2**31:
        key = key.int()  # int32 keys sort about twice as fast
    sorted_key, order = torch.sort(key)
    pts = points.index_select(0, rows.index_select(0, order))  # (N', C) voxel by voxel
    voxel_key, sorted_voxel, counts = torch.unique_consecutive(sorted_key, return_inverse=True,
                                                               return_counts=True)
    k = voxel_key % Z
    col_key = voxel_key // Z
    j = col_key % W
    i = (col_key // W) % H
    vb = col_key // (W * H)
    coords = torch.stack([vb, k, i, j], dim=1).long()  # (M, 4)
    col_unique, column = torch.unique_consecutive(col_key, return_inverse=True)
    columns = torch.stack([col_unique // (W * H), (col_unique // W) % H, col_unique % W], dim=1)
    columns = columns.long()
    centres = voxel_centers(grid, coords[:, 1:]).to(pts.dtype)  # (M, 3) metric x, y, z
    features = pts.new_empty((pts.shape[0], 3 + C))  # (N', 6 + E), filled in place
    features[:, :3] = pts[:, :3]
    torch.sub(pts[:, :3], centres.index_select(0, sorted_voxel), out=features[:, 3:6])
    features[:, 6:] = pts[:, 3:]
    return Voxels(coords, keep, column, columns, features, sorted_voxel, counts, order)
