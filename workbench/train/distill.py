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
from typing import NamedTuple

import torch
import torch.nn.functional as F

__all__ = ["DistillParts", "distill_loss", "init_from_teacher", "load_teacher"]


class DistillParts(NamedTuple):
    total: torch.Tensor
    vel: torch.Tensor
    seg: torch.Tensor


def load_teacher(path: str | Path, device: torch.device):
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


def distill_loss(student, teacher, keep: torch.Tensor, *, seg_weight: float = 100.0) -> DistillParts:
    """`student`, `teacher`: `AMDNetOutput`s of one batch (B, 2 | 1, H, W); `keep` (B, H, W) bool,
    the cells the labels do not ignore."""
    if student.velocity.shape != teacher.velocity.shape:
        raise ValueError(f"student and teacher grids differ: {tuple(student.velocity.shape)} "
                         f"against {tuple(teacher.velocity.shape)}")
    p_teacher = torch.sigmoid(teacher.seg_logit[:, 0]).detach()  # (B, H, W)
    per_cell = F.smooth_l1_loss(student.velocity, teacher.velocity.detach(),
                                reduction="none").sum(dim=1)  # (B, H, W)
    vel = (per_cell * p_teacher).sum() / p_teacher.sum().clamp(min=1.0)
    bce = F.binary_cross_entropy_with_logits(student.seg_logit[:, 0], p_teacher, reduction="none")
    keep = keep.to(bce.dtype)
    seg = (bce * keep).sum() / keep.sum().clamp(min=1.0)
    return DistillParts(total=vel + seg_weight * seg, vel=vel, seg=seg)
