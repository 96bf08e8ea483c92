"""What an `.rrd` holds, read with rerun's own reader before any viewer is started.

A file that rerun cannot read (empty, truncated to nothing, not an RRD at all) is an
`InputError` here, with rerun's reason, instead of the viewer's "Failed to load" page.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viz.log import PLOT_MOVING
from workbench.errors import InputError

__all__ = ["RecordingSummary", "read_recording"]


@dataclass(frozen=True)
class RecordingSummary:
    """The frames a workbench recording logged (its `frame` timeline, ascending) and the number
    of moving objects at each. Both are empty for a recording that workbench did not write."""

    path: Path
    frames: tuple[int, ...]
    moving_objects: tuple[int, ...]

    def pick_frame(self, frame: int | None) -> int | None:
        """`frame` if the recording has it, else the frame with the most moving objects (the
        first of equals); None for a recording without workbench frames and no `frame` asked."""
        if frame is not None:
            if self.frames and frame not in self.frames:
                raise InputError(f"{self.path} has no frame {frame}; it holds frames "
                                 f"{self.frames[0]}..{self.frames[-1]} ({len(self.frames)} "
                                 "logged)")
            if not self.frames:
                raise InputError(f"{self.path} has no workbench `frame` timeline, so --frame "
                                 "cannot pick one")
            return frame
        if not self.frames:
            return None
        return self.frames[int(np.argmax(self.moving_objects))]


def read_recording(path: str | os.PathLike) -> RecordingSummary:
    """Validate `path` as a rerun recording and summarise its frames; InputError otherwise."""
    import rerun as rr

    path = Path(path)
    try:
        reader = rr.chunk.RrdReader(path)
        if not reader.recordings():
            raise InputError(f"{path} holds no recording (only {len(reader.blueprints())} "
                             "blueprint(s)); expected a rerun recording (.rrd)")
        moving: dict[int, int] = {}
        for chunk in reader.stream().filter(content=PLOT_MOVING):
            rb = chunk.to_record_batch()
            if "frame" not in rb.schema.names:
                continue
            for f, s in zip(rb.column("frame").to_pylist(), rb.column("Scalars:scalars")
                            .to_pylist()):
                moving[int(f)] = int(round(s[0])) if s else 0
    except (RuntimeError, ValueError, OSError) as e:  # rerun raises RuntimeError for bad files
        reason = str(e).removeprefix(f"Failed to read RRD file at {path}: ")
        raise InputError(f"{path} is not a readable rerun recording (.rrd): {reason}") from None
    frames = tuple(sorted(moving))
    return RecordingSummary(path, frames, tuple(moving[f] for f in frames))
