"""Labels weighted by their confidence: pseudo-labels teach in proportion to how sure they are.

`box_weight_grid` paints each box's weight on the cells of its footprint (the rasteriser's rule:
a cell belongs to a box when its centre is inside the rotated footprint, and a later box wins a
shared cell); every other cell weighs 1 (the static world and the ignore marks are the
labeller's own decisions, and ignored cells are out of the loss anyway).

`confidence_weighted_loss` is `workbench.model.loss.amdnet_loss` with a per-cell weight `w`:
`L_vel = sum(w SmoothL1 over known cells) / #known`, `L_seg = sum(w BCE over kept cells) /
#kept` (and the background term likewise). The counts, not the weights, normalise, so a batch of
doubtful labels moves the network less than a batch of sure ones. With every weight 1 it is
`amdnet_loss` exactly.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from workbench.grid import GridConfig, cell_centers
from workbench.labels import LabelBoxes

__all__ = ["box_weight_grid", "confidence_weighted_loss"]


def box_weight_grid(grid: GridConfig, boxes: LabelBoxes, weights: np.ndarray) -> np.ndarray:
    """(H, W) float32: `weights[k]` on box k's footprint cells, 1 elsewhere."""
    out = np.ones(grid.shape, np.float32)
    if not len(boxes):
        return out
    centres = cell_centers(grid)  # (H, W, 2) metric x, y
    for k in range(len(boxes)):  # tens of boxes, each vectorised over the cells
        d = centres - boxes.center[k, :2]
        c, s = np.cos(boxes.yaw[k]), np.sin(boxes.yaw[k])
        half = boxes.size[k, :2] / 2
        inside = ((np.abs(d[..., 0] * c + d[..., 1] * s) <= half[0])
                  & (np.abs(-d[..., 0] * s + d[..., 1] * c) <= half[1]))
        out[inside] = weights[k]
    return out


def confidence_weighted_loss(output, labels, weight: torch.Tensor, *, alpha: float = 5.0,
                             beta: float = 100.0, background_weight: float = 0.0):
    """`amdnet_loss` with the per-cell `weight` (B, H, W) (module docstring); returns its
    `LossParts`."""
    from workbench.model.loss import LossParts

    B, _, H, W = output.velocity.shape
    if weight.shape != (B, H, W):
        raise ValueError(f"weight must be (B, H, W) = {(B, H, W)}, got {tuple(weight.shape)}")
    w = weight.to(output.velocity.dtype)
    known = labels.known.bool()  # (B, H, W)
    keep = ~labels.ignore.bool()
    per_cell = F.smooth_l1_loss(output.velocity, labels.velocity.to(output.velocity.dtype),
                                reduction="none").sum(dim=1)  # (B, H, W)
    vel = (per_cell * w * known).sum() / known.sum().clamp(min=1)
    if background_weight > 0:
        bg = labels.background.bool()
        vel = vel + background_weight * (per_cell * w * bg).sum() / bg.sum().clamp(min=1)
    logit = output.seg_logit[:, 0]  # (B, H, W)
    bce = F.binary_cross_entropy_with_logits(
        logit, labels.dynamic.to(logit.dtype), pos_weight=logit.new_tensor(beta), reduction="none")
    seg = (bce * w * keep).sum() / keep.sum().clamp(min=1)
    return LossParts(total=vel + alpha * seg, vel=vel, seg=seg)
