"""What one streaming step gives, and when a stream starts afresh: the parts of
`workbench.model.stream` that the network-free methods share (no torch here)."""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np

__all__ = ["ResetReason", "StepResult", "reset_reason"]


class ResetReason(str, enum.Enum):
    TIME_GAP = "time_gap"  # more than max_gap_ns since the previous sweep
    TIME_NOT_INCREASING = "time_not_increasing"  # t_ns went backwards or repeated
    NO_POSE = "no_pose"  # odometry variants: this sweep has no pose


def reset_reason(pose: np.ndarray | None, t_ns: int, last_t_ns: int | None,
                 max_gap_ns: int) -> ResetReason | None:
    """Why a stream starts afresh at a sweep at `t_ns` with `pose` after one at `last_t_ns`
    (None: the first), or None: the reset rule of `MotionStream` (and of its network-free
    twin, `workbench.methods.StaticStream`)."""
    if pose is None:
        return ResetReason.NO_POSE
    if last_t_ns is None:
        return None
    if t_ns <= last_t_ns:
        return ResetReason.TIME_NOT_INCREASING
    if t_ns - last_t_ns > max_gap_ns:
        return ResetReason.TIME_GAP
    return None


class StepResult(NamedTuple):
    """The grids of one sweep in its sensor frame (`workbench.grid` axes).

    `velocity` (2, H, W) float32 m/s, masked by the binarised segmentation; `dynamic_prob` (H, W)
    float32 in [0, 1]; `reset` True when a reset rule fired at this sweep (it was processed from a
    fresh state), `reset_reason` which one; `num_dropped` input rows dropped as non-finite;
    `history` how many earlier sweeps the state held when this one came (0: a log's first sweep,
    one after a reset or one without a pose: the model saw no motion).
    """

    velocity: np.ndarray
    dynamic_prob: np.ndarray
    reset: bool
    reset_reason: ResetReason | None
    num_dropped: int
    history: int
