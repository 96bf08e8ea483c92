"""Pseudo-labels as training labels: a sidecar of `workbench pseudo-label` read for the cache.

A sidecar (`readers.groundtruth`, "Pseudo-labels") labels a source log that it names; the
points come from that log (read as the labeller read it: the same LiDAR topic and pose source,
untwisted), the labels from the sidecar, never from the source's own `/gt/*` channels (so a
simulated log's ground truth is withheld from a pseudo-label run). Per sweep:
- boxes: `/pseudo/boxes` (every class: the rigid method does not classify), each with its
  `yaw_rate` and its confidence (`score`), which weights the loss on its cells;
- ignore: the `/pseudo/points` rows with `is_valid` 0 (cells they fall in are ignored unless a
  box covers them, as unlabelled movers are for the simulator's logs);
- pose: `/pseudo/ego`, the refined pose the labels were made with, replaces the log's;
- a sweep without a `/pseudo/boxes` message is unlabelled (no window ends on it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from readers.groundtruth import (PSEUDO_BOXES_TOPIC, PSEUDO_EGO_TOPIC, PSEUDO_POINTS_TOPIC, Box,
                                 boxes_from_json)
from workbench.errors import SourceNotFoundError

__all__ = ["PseudoLabels", "read_pseudo_labels"]


@dataclass(frozen=True)
class PseudoLabels:
    """What the cache needs from one sidecar, keyed by sweep `t_ns`: `boxes` (with confidences
    as `score`), `yaw_rate` (rad/s, row for row), `ignore` (N,) bool, `world_from_sensor` (4, 4);
    `source` the labelled log, `lidar_topic` and `pose_source` as it was read."""

    source: Path
    lidar_topic: str
    pose_source: str | None
    boxes: dict[int, list[Box]]
    yaw_rate: dict[int, np.ndarray]
    ignore: dict[int, np.ndarray]
    world_from_sensor: dict[int, np.ndarray]


def read_pseudo_labels(sidecar_path: str | Path) -> PseudoLabels:
    from readers.mcap_io import McapSource
    from readers.pointcloud2 import parse_pointcloud2, structured_view
    from workbench.pseudo.sidecar import read_sidecar

    side = read_sidecar(sidecar_path)
    if side is None:
        raise SourceNotFoundError(f"{sidecar_path}: not a pseudo-label sidecar (no "
                                  "motion_workbench.pseudo_labels metadata); make one with "
                                  "`workbench pseudo-label`")
    source = side.source_log()
    boxes, rates, ignore, poses = {}, {}, {}, {}
    mcap = McapSource(side.path)
    for _, _, msg in mcap.iter_messages(topics=[PSEUDO_BOXES_TOPIC]):
        t_ns, _, bx = boxes_from_json(msg.data)
        boxes[t_ns] = bx
        rates[t_ns] = np.array([float(b.get("yaw_rate", 0.0))
                                for b in json.loads(msg.data)["boxes"]], np.float64)
    for _, _, msg in mcap.iter_messages(topics=[PSEUDO_POINTS_TOPIC]):
        h = parse_pointcloud2(msg.data)
        ignore[h.stamp_ns] = structured_view(msg.data, h).reshape(-1)["is_valid"] == 0
    for _, _, msg in mcap.iter_messages(topics=[PSEUDO_EGO_TOPIC]):
        obj = json.loads(msg.data)
        poses[int(obj["t_ns"])] = np.asarray(obj["world_from_sensor"], np.float64).reshape(4, 4)
    return PseudoLabels(source, side.lidar_topic, side.pose_source, boxes, rates, ignore, poses)
