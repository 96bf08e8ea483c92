"""The AMDNet training loss (paper §1, "Loss"): `L = L_vel + alpha * L_seg`.

- `L_vel`: SmoothL1 (beta 1 m/s) between predicted and labelled (vx, vy), averaged over the
  cells whose velocity is known (summed over the two components, then averaged over cells);
  0 when a batch has no known cell.
- `L_seg`: weighted BCE `-(1/N) sum(beta p log p_hat + (1 - p) log(1 - p_hat))` over the N
  cells that are not ignored, computed from logits with `binary_cross_entropy_with_logits`
  (`pos_weight = beta`), which is stable for large |logit|.
The loss uses the raw velocity head output (not masked by the segmentation), so a dynamic cell
that the segmentation misses still teaches the velocity branch.

Ours, off by default (`background_weight` 0 is the paper's loss): `background_weight * L_bg`
added to `L_vel`, with `L_bg` the same SmoothL1 against velocity 0, averaged over the background
cells (occupied, outside every label box, not ignored: the static world). The paper's `L_vel`
leaves the velocity head free outside label boxes, so where the segmentation wrongly says
"dynamic" (parked cars, walls) the masked output carries whatever speed the head makes up there,
and such points rank among the movers. Averaged on its own, the background term does not drown
the few box cells.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import torch
import torch.nn.functional as F

__all__ = ["LossParts", "LossTargets", "amdnet_loss"]


class LossTargets(Protocol):
    """What the loss needs: velocity (B, 2, H, W) m/s, known/ignore (B, H, W) bool,
    dynamic (B, H, W) float 0/1 (e.g. `workbench.labels.Labels.stack(...)`)."""

    velocity: torch.Tensor
    known: torch.Tensor
    dynamic: torch.Tensor
    ignore: torch.Tensor
    background: torch.Tensor | None  # (B, H, W) bool, for background_weight > 0


class _Predictions(Protocol):
    velocity: torch.Tensor  # (B, 2, H, W)
    seg_logit: torch.Tensor  # (B, 1, H, W)


class LossParts(NamedTuple):
    total: torch.Tensor
    vel: torch.Tensor
    seg: torch.Tensor


def amdnet_loss(output: _Predictions, labels: LossTargets, *, alpha: float = 5.0,
                beta: float = 100.0, background_weight: float = 0.0) -> LossParts:
    """Scalar loss parts of a batch; `output` is an `AMDNetOutput` (velocity, seg_logit).
    `vel` includes the background term when `background_weight` > 0."""
    B, _, H, W = output.velocity.shape
    if output.seg_logit.shape != (B, 1, H, W) or labels.velocity.shape != (B, 2, H, W):
        raise ValueError(f"loss expects velocity (B, 2, H, W), seg_logit (B, 1, H, W) and labels "
                         f"of the same grid; got {tuple(output.velocity.shape)}, "
                         f"{tuple(output.seg_logit.shape)}, {tuple(labels.velocity.shape)}")
    known = labels.known.bool()  # (B, H, W)
    keep = ~labels.ignore.bool()
    n_known = known.sum()
    per_cell = F.smooth_l1_loss(output.velocity, labels.velocity.to(output.velocity.dtype),
                                reduction="none").sum(dim=1)  # (B, H, W)
    # Masked sum / clamped count: 0 (not NaN) without known cells, and gradients stay finite.
    vel = (per_cell * known).sum() / n_known.clamp(min=1)
    if background_weight > 0:
        bg = getattr(labels, "background", None)
        if bg is None:
            raise ValueError("background_weight > 0 needs labels with background cells")
        bg = bg.bool()
        # Labels are 0 outside known cells, so per_cell there is already SmoothL1 against 0.
        vel = vel + background_weight * (per_cell * bg).sum() / bg.sum().clamp(min=1)

    logit = output.seg_logit[:, 0]  # (B, H, W)
    target = labels.dynamic.to(logit.dtype)
    bce = F.binary_cross_entropy_with_logits(
        logit, target, pos_weight=logit.new_tensor(beta), reduction="none")
    seg = (bce * keep).sum() / keep.sum().clamp(min=1)
    return LossParts(total=vel + alpha * seg, vel=vel, seg=seg)
