"""The `Sweep`: one LiDAR sweep with its exact ego pose, the unit every stage consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Sweep", "TIME_FIELD"]

# Per-point time, when the cloud has one: float32 nanoseconds relative to `Sweep.t_ns`
# (float32 keeps ~8 ns precision over a 0.1 s sweep).
TIME_FIELD = "time_offset_ns"


@dataclass(frozen=True)
class Sweep:
    """One sweep.

    Convention: `points` is (N, C) float32 in the sensor frame `frame_id` (REP-103: x forward,
    y left, z up), columns named by `fields`, the first three always x, y, z. Rows with
    non-finite xyz and all-zero returns have been dropped. `world_from_sensor` (4, 4) float64
    is the pose interpolated at `t_ns`. When `untwisted` is true every point has been moved to
    `t_ns` by the ego motion at its own time.
    """

    t_ns: int
    points: np.ndarray
    fields: tuple[str, ...]
    frame_id: str
    world_from_sensor: np.ndarray
    topic: str = ""
    log_time_ns: int = 0
    untwisted: bool = False
    index: int = 0
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        assert self.points.ndim == 2 and self.points.shape[1] == len(self.fields), (
            self.points.shape,
            self.fields,
        )
        assert self.fields[:3] == ("x", "y", "z"), self.fields
        assert self.world_from_sensor.shape == (4, 4)

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float32 view."""
        return self.points[:, :3]

    def has(self, name: str) -> bool:
        return name in self.fields

    def field(self, name: str) -> np.ndarray:
        """(N,) float32 view of one column."""
        try:
            return self.points[:, self.fields.index(name)]
        except ValueError:
            raise KeyError(f"sweep has no field {name!r}; it has {self.fields}") from None

    def __len__(self) -> int:
        return self.points.shape[0]
