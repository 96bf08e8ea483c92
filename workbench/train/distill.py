"""Distillation: a student network learns a trained teacher's grids beside the labels.

The teacher (a checkpoint, frozen, in eval mode) runs the same batch as the student; the student
is also pulled towards the teacher's outputs on every cell of the crop, not only the labelled
ones, which a lean network learns from far faster than from boxes alone:

- velocity: SmoothL1 (beta 1 m/s) to the teacher's raw velocity, each cell weighted by the
  teacher's p(dynamic) (the output is velocity x segmentation, so the velocity matters where the
  teacher sees motion);
- segmentation: binary cross-entropy to the teacher's p(dynamic) as a soft target (no positive
  weight, so that the student's probabilities, and hence the shipped threshold, mean what the
  teacher's mean), averaged over the cells the labels do not ignore.

`L_distill = L_vel + seg_weight * L_seg`; the trainer adds `distill_weight * L_distill` to the
labels' loss. A fresh student starts from the teacher's tensors wherever a parameter or buffer
has the same name and shape (`init_from_teacher`): the point encoder, the column squash, the
recurrent cell and the heads' last layers of a leaner config carry over as they are.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import torch
import torch.nn.functional as F

if TYPE_CHECKING:
    from workbench.model import AMDNet, AMDNetOutput

__all__ = ["DistillParts", "distill_loss", "init_from_teacher", "load_teacher", "student_config"]


class DistillParts(NamedTuple):
    """Scalar parts of the distillation loss: `total = vel + seg_weight * seg`."""

    total: torch.Tensor
    vel: torch.Tensor
    seg: torch.Tensor


def student_config(teacher: str | Path | None, overrides: dict):
    """The `ModelConfig` of a new student: the teacher checkpoint's (its inputs, grid, threshold
    and widths; the defaults without a teacher) with the `overrides` fields replaced."""
    from workbench.model import ModelConfig, load_checkpoint

    base = {} if teacher is None else load_checkpoint(teacher)[0].config.to_dict()
    return ModelConfig.from_dict({**base, **overrides})


def load_teacher(path: str | Path, device: torch.device) -> "AMDNet":
    """The frozen, eval-mode teacher network of checkpoint `path`, on `device`."""
    from workbench.model import load_checkpoint

    teacher, _ = load_checkpoint(path)
    teacher.to(device).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher


@torch.no_grad()
def init_from_teacher(student: torch.nn.Module, teacher: torch.nn.Module) -> list[str]:
    """Copy into `student` every teacher tensor (parameters and buffers) whose name and shape
    match; returns the copied names."""
    theirs = teacher.state_dict()
    ours = student.state_dict()
    copied = [k for k, v in ours.items() if k in theirs and theirs[k].shape == v.shape]
    student.load_state_dict({**ours, **{k: theirs[k] for k in copied}})
    return copied


def distill_loss(student: "AMDNetOutput", teacher: "AMDNetOutput", keep: torch.Tensor, *,
                 seg_weight: float = 100.0) -> DistillParts:
    """`student`, `teacher`: the grids of one batch, velocity (B, 2, H, W) and seg_logit
    (B, 1, H, W); `keep` (B, H, W) bool, the cells the labels do not ignore."""
    if student.velocity.shape != teacher.velocity.shape:
        raise ValueError(f"student and teacher grids differ: {tuple(student.velocity.shape)} "
                         f"against {tuple(teacher.velocity.shape)}")
    B, _, H, W = student.velocity.shape
    if keep.shape != (B, H, W):
        raise ValueError(f"keep must be ({B}, {H}, {W}), got {tuple(keep.shape)}")
    p_teacher = torch.sigmoid(teacher.seg_logit[:, 0]).detach()  # (B, H, W)
    per_cell = F.smooth_l1_loss(student.velocity, teacher.velocity.detach(),
                                reduction="none").sum(dim=1)  # (B, H, W)
    vel = (per_cell * p_teacher).sum() / p_teacher.sum().clamp(min=1.0)
    bce = F.binary_cross_entropy_with_logits(student.seg_logit[:, 0], p_teacher, reduction="none")
    keep = keep.to(bce.dtype)
    seg = (bce * keep).sum() / keep.sum().clamp(min=1.0)
    return DistillParts(total=vel + seg_weight * seg, vel=vel, seg=seg)
