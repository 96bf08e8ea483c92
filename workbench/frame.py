"""Per-sweep results shared by annotate, viz and eval (no torch, no MCAP)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from workbench.grid import GridConfig

__all__ = ["MotionObject", "MotionFrame"]


@dataclass(frozen=True)
class MotionObject:
    """A moving object in the sensor frame of its sweep.

    `center_m` (3,), `size_m` (length, width, height), `yaw_rad` about z, `velocity_mps` (vx, vy)
    over the ground in sensor axes. `track_id` is -1 before tracking assigns one.
    """

    center_m: np.ndarray
    size_m: np.ndarray
    yaw_rad: float
    velocity_mps: np.ndarray
    track_id: int = -1
    num_cells: int = 0

    @property
    def speed_mps(self) -> float:
        return float(np.hypot(*self.velocity_mps[:2]))


@dataclass
class MotionFrame:
    """What the pipeline knows about one sweep.

    `velocity` (2, H, W) float32 m/s, already masked by the binarised segmentation;
    `dynamic_prob` (H, W) float32 in [0, 1]; `point_velocity` (N, 2) float32 m/s for the sweep's
    points in order; `point_dynamic` (N,) bool. Grid geometry: `workbench.grid`.
    """

    t_ns: int
    index: int
    grid: GridConfig
    velocity: np.ndarray
    dynamic_prob: np.ndarray
    point_velocity: np.ndarray
    point_dynamic: np.ndarray
    objects: list[MotionObject] = field(default_factory=list)
    world_from_sensor: np.ndarray = field(default_factory=lambda: np.eye(4))
    frame_id: str = ""
