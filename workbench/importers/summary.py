"""What an importer wrote: the `ImportSummary` every importer returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["LIDAR_TOPIC", "TF_TOPIC", "TF_STATIC_TOPIC", "ImportSummary"]

# Topic names shared by every importer, so a downstream tool needs no per-dataset options.
LIDAR_TOPIC = "/lidar/points"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"


@dataclass(frozen=True)
class ImportSummary:
    """One imported log. Times are integer ns in the log's clock: `start_ns`, `end_ns` span every
    message (poses may run well past the sweeps: an Argoverse 2 log has ~16 s of poses for its
    sweeps), `first_sweep_ns`, `last_sweep_ns` the LiDAR sweeps."""

    path: Path
    dataset: str
    sweeps: int
    points: int  # total over all sweeps
    pose_messages: int
    start_ns: int
    end_ns: int
    first_sweep_ns: int
    last_sweep_ns: int
    topics: tuple[str, ...]
    notes: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        """From the first sweep to the last."""
        return (self.last_sweep_ns - self.first_sweep_ns) / 1e9
