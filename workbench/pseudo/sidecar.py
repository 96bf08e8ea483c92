"""Reading a pseudo-label sidecar back: its metadata, and the source log it labels.

`read_sidecar(path)` -> `Sidecar` or None for a log that is no sidecar (no
`motion_workbench.pseudo_labels` metadata). `Sidecar.source_log()` finds the labelled log: the
path recorded at labelling time, else a file of the recorded name beside the sidecar; its size
must match the recorded one (a changed log's labels would not line up with its points).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from readers.groundtruth import PSEUDO_METADATA_NAME
from workbench.errors import InputChangedError, SourceNotFoundError

__all__ = ["Sidecar", "is_sidecar", "read_sidecar"]


@dataclass(frozen=True)
class Sidecar:
    path: Path
    meta: dict[str, str]

    @property
    def lidar_topic(self) -> str:
        return self.meta["lidar_topic"]

    @property
    def pose_source(self) -> str | None:
        """The source log's pose source as labelled ("none": LiDAR odometry), None = auto."""
        p = self.meta.get("pose_source", "auto")
        return None if p == "auto" else p

    @property
    def config(self) -> dict:
        return json.loads(self.meta.get("config", "{}"))

    def source_log(self) -> Path:
        recorded = Path(self.meta["source"])
        candidates = [recorded, self.path.parent / self.meta.get("source_name", recorded.name)]
        for c in candidates:
            if c.is_file():
                size = c.stat().st_size
                if str(size) != self.meta.get("source_size", str(size)):
                    raise InputChangedError(
                        f"{self.path}: its source log {c} has {size} bytes, the labelled one had "
                        f"{self.meta['source_size']}; pseudo-label it again")
                return c
        raise SourceNotFoundError(f"{self.path}: its source log is missing (looked for "
                                  f"{', '.join(str(c) for c in candidates)})")


def read_sidecar(path: str | os.PathLike) -> Sidecar | None:
    from readers.mcap_io import McapSource

    path = Path(path)
    if not path.is_file():
        return None
    for md in McapSource(path).iter_metadata():
        if md.name == PSEUDO_METADATA_NAME:
            return Sidecar(path, dict(md.metadata))
    return None


def is_sidecar(path: str | os.PathLike) -> bool:
    return read_sidecar(path) is not None
