"""How a BEV grid tensor is shown: as a 2D image and as a ground-plane texture.

Convention:
- The tensor follows `workbench.grid`: (..., H, W), row i follows metric y, column j metric x,
  row 0 at `y_min_m`, column 0 at `x_min_m`.
- The 2D BEV image is what a driver sees from above: up is +x (forward), left is +y (left).
  So image row r = W - 1 - j and image column c = H - 1 - i, i.e. the image is the tensor
  transposed and flipped both ways, of shape (W, H). In image pixel coordinates (u right,
  v down, pixel edges at integers), metric (x, y) lands at
  u = H - (y - y_min_m) / cell_m, v = W - (x - x_min_m) / cell_m.
- The 3D ground plane: rerun's `GridMap` reads its data as an image whose *last* row starts at
  its translation (the "lower-left corner"): columns run along +x, data row 0 lies at
  `translation.y + H * cell_m` and rows run towards -y (checked with a rendered screenshot,
  rerun 0.41). So the texture is the tensor with its rows reversed (`ground_texture`), placed
  at the grid's (x_min_m, y_min_m) corner.
"""

from __future__ import annotations

import numpy as np

from workbench.grid import GridConfig, metric_to_cell
from workbench.objects.ground import road_only_cells

__all__ = ["bev_image", "bev_pixels", "bev_vectors", "box_corners_xy", "ground_texture",
           "occupied_cells"]


def bev_image(tensor_hw: np.ndarray) -> np.ndarray:
    """(H, W, ...) grid-ordered array -> (W, H, ...) contiguous BEV image (up +x, left +y)."""
    return np.ascontiguousarray(np.swapaxes(tensor_hw, 0, 1)[::-1, ::-1])


def ground_texture(tensor_hw: np.ndarray) -> np.ndarray:
    """(H, W, ...) grid-ordered array -> (H, W, ...) contiguous `GridMap` data (rows reversed)."""
    return np.ascontiguousarray(tensor_hw[::-1])


def bev_pixels(grid: GridConfig, xy: np.ndarray) -> np.ndarray:
    """(..., 2) metric x, y in the sensor frame -> (..., 2) float32 BEV pixel (u, v)."""
    xy = np.asarray(xy, dtype=np.float64)
    u = grid.H - (xy[..., 1] - grid.y_min_m) / grid.cell_m
    v = grid.W - (xy[..., 0] - grid.x_min_m) / grid.cell_m
    return np.stack([u, v], axis=-1).astype(np.float32)


def bev_vectors(grid: GridConfig, vxy: np.ndarray) -> np.ndarray:
    """(..., 2) metric vectors (dx, dy) -> (..., 2) float32 BEV pixel vectors (du, dv)."""
    vxy = np.asarray(vxy, dtype=np.float64)
    return np.stack([-vxy[..., 1], -vxy[..., 0]], axis=-1).astype(np.float32) / grid.cell_m


def box_corners_xy(center_xy: np.ndarray, length_width: np.ndarray, yaw_rad: np.ndarray
                   ) -> np.ndarray:
    """(M, 2) centres, (M, 2) length along heading / width, (M,) yaw -> (M, 5, 2) closed outline."""
    unit = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=np.float64) / 2.0
    local = unit[None] * np.asarray(length_width, dtype=np.float64)[:, None, :]  # (M, 5, 2)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (M, 2, 2) sensor_from_box
    return np.einsum("mij,mkj->mki", rot, local) + np.asarray(center_xy)[:, None, :]


def occupied_cells(grid: GridConfig, xyz: np.ndarray, *, clearance_m: float) -> np.ndarray:
    """(N, 3) sensor-frame points -> (H, W) bool, grid-ordered: the cells holding a point at
    least `clearance_m` above the local ground (`workbench.objects.ground`). Cells with road returns
    only are not occupied: the road would otherwise paint the whole sensor range."""
    H, W = grid.shape
    xyz = np.asarray(xyz, dtype=np.float32)
    ij = metric_to_cell(grid, xyz[:, :2])
    flat = np.where(ij[:, 0] >= 0, ij[:, 0] * W + ij[:, 1], -1)  # (N,) flat cell, -1 outside
    has_points = np.zeros(H * W, dtype=bool)
    has_points[flat[flat >= 0]] = True
    road = road_only_cells(grid, flat, xyz[:, 2], clearance_m)
    return has_points.reshape(H, W) & ~road
