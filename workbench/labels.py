"""Training labels: boxes with velocities rasterised onto the BEV grid (paper §1, "Labels").

Convention: boxes and points are in the sensor frame of one sweep (REP-103), box velocities are
over the ground in m/s in the same axes. A cell belongs to a box when its `cell_centers` point is
inside the rotated box footprint (edges included). Cell geometry comes only from `workbench.grid`.

Per cell the velocity is the box's rigid-body velocity at the cell centre,
`v(p) = v_box + omega_z x (p - c_box)`, using the box's yaw rate when one is given, and is
"known" only where the cell also holds LiDAR points (the paper's refinement step). A known cell is
dynamic when its speed exceeds `dynamic_threshold_mps` (the paper's theta = 0.8 m/s); every other
cell is static (p = 0) unless it is `ignore`d, which a caller asks for with `ignore_points`
(the simulator's ground truth: points of movers that no label box covers, so the model is not
taught that unseen movers are static).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from workbench.grid import GridConfig, cell_centers, metric_to_cell, point_cells

__all__ = ["DYNAMIC_THRESHOLD_MPS", "LabelBoxes", "Labels", "occupied_cells", "rasterize_labels"]

DYNAMIC_THRESHOLD_MPS = 0.8


@dataclass(frozen=True)
class LabelBoxes:
    """K boxes as arrays, in one sweep's sensor frame.

    center (K, 3) m, size (K, 3) length/width/height m, yaw (K,) rad, velocity (K, 2) m/s over the
    ground, yaw_rate (K,) rad/s (zeros when unknown).
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    yaw_rate: np.ndarray

    def __post_init__(self) -> None:
        K = self.center.shape[0]
        shapes = {"center": (K, 3), "size": (K, 3), "yaw": (K,), "velocity": (K, 2),
                  "yaw_rate": (K,)}
        for name, shape in shapes.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"LabelBoxes.{name} must have shape {shape}, got {got}")

    def __len__(self) -> int:
        return self.center.shape[0]

    @classmethod
    def empty(cls) -> "LabelBoxes":
        z = np.zeros
        return cls(z((0, 3)), z((0, 3)), z((0,)), z((0, 2)), z((0,)))

    @classmethod
    def from_boxes(cls, boxes, yaw_rate: np.ndarray | None = None) -> "LabelBoxes":
        """From `readers.groundtruth.Box`es that all carry a velocity."""
        if not boxes:
            return cls.empty()
        missing = [b.id for b in boxes if b.velocity is None]
        if missing:
            raise ValueError(f"label boxes need velocities; boxes {missing[:5]} have none "
                             "(run the tracker over detections first)")
        return cls(
            center=np.stack([b.center for b in boxes]).astype(np.float64),
            size=np.stack([b.size for b in boxes]).astype(np.float64),
            yaw=np.array([b.yaw for b in boxes], np.float64),
            velocity=np.stack([b.velocity[:2] for b in boxes]).astype(np.float64),
            yaw_rate=np.zeros(len(boxes)) if yaw_rate is None else np.asarray(yaw_rate, np.float64),
        )


@dataclass(frozen=True)
class Labels:
    """One sweep's targets on a grid of shape (H, W).

    velocity (2, H, W) float32 m/s (vx, vy), zero where unknown; known (H, W) bool: inside a
    label box and occupied; dynamic (H, W) float32 0/1; ignore (H, W) bool: excluded from both
    losses; background (H, W) bool or None: occupied, outside every label box and not ignored,
    i.e. the static world, whose velocity over the ground is 0 (used by the loss only when asked:
    `amdnet_loss(..., background_weight=)`). Fields may be numpy arrays or (after `stack`) torch
    tensors with a leading batch axis.
    """

    velocity: np.ndarray | torch.Tensor
    known: np.ndarray | torch.Tensor
    dynamic: np.ndarray | torch.Tensor
    ignore: np.ndarray | torch.Tensor
    background: np.ndarray | torch.Tensor | None = None

    @staticmethod
    def stack(labels: list["Labels"], device: torch.device | str = "cpu") -> "Labels":
        """A batch: velocity (B, 2, H, W), known/dynamic/ignore/background (B, H, W) torch
        tensors (background None unless every item has it)."""
        def cat(name: str) -> torch.Tensor:
            return torch.from_numpy(np.stack([getattr(lab, name) for lab in labels])).to(device)

        has_bg = all(lab.background is not None for lab in labels)
        return Labels(cat("velocity"), cat("known"), cat("dynamic"), cat("ignore"),
                      cat("background") if has_bg else None)

    def to(self, device: torch.device | str) -> "Labels":
        """The same (stacked) labels on `device`."""
        return Labels(*(None if x is None else x.to(device) for x in
                        (self.velocity, self.known, self.dynamic, self.ignore, self.background)))


def occupied_cells(grid: GridConfig, xyz: np.ndarray) -> np.ndarray:
    """(N, 3) points -> (H, W) bool: the BEV cells holding at least one point inside the grid
    (z layers included, exactly the points the model's voxeliser keeps)."""
    kij, ok = point_cells(grid, torch.from_numpy(np.ascontiguousarray(xyz, np.float32)))
    occ = np.zeros(grid.shape, dtype=bool)
    ij = kij[ok][:, 1:].numpy()
    occ[ij[:, 0], ij[:, 1]] = True
    return occ


def _box_window(grid: GridConfig, center_xy: np.ndarray, radius: float):
    """Row and column slices of the cells whose centres can lie within `radius` of the centre."""
    lo = np.array([[center_xy[0] - radius, center_xy[1] - radius]])
    hi = np.array([[center_xy[0] + radius, center_xy[1] + radius]])
    eps = 1e-6 * grid.cell_m
    # Clip into the grid so metric_to_cell does not flag the corners as outside.
    clip_lo = np.array([grid.x_min_m + eps, grid.y_min_m + eps])
    clip_hi = np.array([grid.x_max_m - eps, grid.y_max_m - eps])
    if (hi[0] < clip_lo).any() or (lo[0] > clip_hi).any():
        return None
    i0, j0 = metric_to_cell(grid, np.clip(lo, clip_lo, clip_hi))[0]
    i1, j1 = metric_to_cell(grid, np.clip(hi, clip_lo, clip_hi))[0]
    return slice(i0, i1 + 1), slice(j0, j1 + 1)


def rasterize_labels(
    grid: GridConfig,
    boxes: LabelBoxes,
    xyz: np.ndarray,
    *,
    dynamic_threshold_mps: float = DYNAMIC_THRESHOLD_MPS,
    ignore_points: np.ndarray | None = None,
) -> Labels:
    """Labels of one sweep.

    grid: the (crop) grid; boxes: label boxes in the sweep's sensor frame; xyz (N, 3): the sweep's
    points in the same frame; ignore_points (N,) bool or None: points whose cells are ignored
    unless a label box covers them. Boxes are painted in order, so a later box wins a shared cell.
    """
    H, W = grid.shape
    centres = cell_centers(grid)  # (H, W, 2) metric x, y
    inside_any = np.zeros((H, W), dtype=bool)
    velocity = np.zeros((2, H, W), dtype=np.float32)
    for k in range(len(boxes)):  # a loop over boxes (tens), each one vectorised over its cells
        cxy = boxes.center[k, :2]
        half = boxes.size[k, :2] / 2
        window = _box_window(grid, cxy, float(np.hypot(*half)))
        if window is None:
            continue
        rows, cols = window
        d = centres[rows, cols] - cxy  # (h, w, 2) offsets from the box centre
        c, s = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
        along = d[..., 0] * c + d[..., 1] * s  # box-frame coordinates: R(yaw)^T d
        across = -d[..., 0] * s + d[..., 1] * c
        inside = (np.abs(along) <= half[0]) & (np.abs(across) <= half[1])
        w = boxes.yaw_rate[k]
        # Rigid motion about the box centre: v + omega_z x d = (vx - w dy, vy + w dx).
        vx = boxes.velocity[k, 0] - w * d[..., 1]
        vy = boxes.velocity[k, 1] + w * d[..., 0]
        velocity[0, rows, cols] = np.where(inside, vx, velocity[0, rows, cols])
        velocity[1, rows, cols] = np.where(inside, vy, velocity[1, rows, cols])
        inside_any[rows, cols] |= inside

    occupied = occupied_cells(grid, xyz)
    known = inside_any & occupied
    velocity *= known
    speed = np.hypot(velocity[0], velocity[1])
    dynamic = (known & (speed > dynamic_threshold_mps)).astype(np.float32)
    if ignore_points is not None and ignore_points.any():
        ignore = occupied_cells(grid, xyz[ignore_points]) & ~inside_any
    else:
        ignore = np.zeros((H, W), dtype=bool)
    background = occupied & ~inside_any & ~ignore
    return Labels(velocity=velocity, known=known, dynamic=dynamic, ignore=ignore,
                  background=background)
