"""Ground-truth and detection channels: the documented form that the simulator and importers
write and that training and eval read. Users can write their own logs in this form.

Channels (defaults):
- `/gt/boxes` (JSON, schema `motion_workbench.Boxes`): every object's 3D box with class, id and
  velocity, one message per LiDAR sweep, `log_time` = the sweep's `t_ns`.
- `/gt/detections` (same schema): a detector's boxes: no velocity (null), with a score.
- `/gt/points` (ROS 2 PointCloud2): row-for-row with the LiDAR cloud of the same `t_ns`, fields
  `vx, vy, vz` (float32, m/s over the ground, sensor axes), `instance_id` (int32, -1 = static
  world) and `class_id` (uint16, index into `CLASSES`). Optional extra uint8 fields (read by
  name; `point_gt_dtype()` is the required part): `is_valid` (0 = flow unknown, e.g. a tracked
  box with no box at the next timestamp; its vx, vy, vz are NaN) and `is_ground` (1 = within
  0.3 m of, or below, the map's ground height; eval's "without road" metric drops these).
  `workbench import av2` writes both (`is_ground` when the log has a map); the simulator's
  `hard` preset writes `is_ground` (1 = a return from the terrain surface).
Boxes are in the sensor frame of the sweep (`frame_id`) at the sweep time; `center` is the box
centre, `size` is (length, width, height) in m, `yaw` in rad about z, `velocity` (vx, vy, vz)
m/s over the ground in sensor axes (null = unknown: detections, or a track seen only once).

Pseudo-labels (`workbench pseudo-label`, `workbench.pseudo`) use the same form under their own
topics, in a sidecar log of their own, so they are never mistaken for ground truth:
- `/pseudo/points` (ROS 2 PointCloud2): `point_gt_dtype()` plus `is_valid` (uint8, 0 = ignore:
  the first sweep of a segment, a sweep whose ego motion could not be registered, points beyond
  the labelled range, clusters whose rigid fit was ambiguous) and `confidence` (float32, the
  object's confidence on its points, 1 on the static world, 0 where ignored). Row-for-row with
  the sweep as `readers.open_log` reads it (non-finite and all-zero returns dropped); `class_id`
  is `other` on movers (the rigid method does not classify), `instance_id` the box id.
- `/pseudo/boxes` (schema `motion_workbench.Boxes`): the moving objects, class `other`, with
  velocity, `score` = confidence in [0, 1] and an extra `yaw_rate` (rad/s, from the fit). A
  sweep without a message here has no labels (the first sweep of a segment, for one).
- `/pseudo/ego` (JSON, schema `motion_workbench.Pose`): the refined `world_from_sensor` the
  labels were made with (row-major 4 x 4), per sweep, and whether it was registered.
- Metadata `motion_workbench.pseudo_labels`: the source log (path, size, sha256), its LiDAR
  topic and pose source, the method, the configuration and the tool version.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from workbench.errors import DecodeError

__all__ = [
    "BOXES_SCHEMA",
    "BOXES_SCHEMA_NAME",
    "CLASSES",
    "LABELLED_CLASSES",
    "POINTS_TOPIC",
    "BOXES_TOPIC",
    "DETECTIONS_TOPIC",
    "Box",
    "boxes_to_json",
    "boxes_from_json",
    "point_gt_dtype",
    "PSEUDO_POINTS_TOPIC",
    "PSEUDO_BOXES_TOPIC",
    "PSEUDO_EGO_TOPIC",
    "PSEUDO_METADATA_NAME",
    "POSE_SCHEMA",
    "POSE_SCHEMA_NAME",
    "pseudo_point_dtype",
]

BOXES_TOPIC = "/gt/boxes"
DETECTIONS_TOPIC = "/gt/detections"
POINTS_TOPIC = "/gt/points"
PSEUDO_POINTS_TOPIC = "/pseudo/points"
PSEUDO_BOXES_TOPIC = "/pseudo/boxes"
PSEUDO_EGO_TOPIC = "/pseudo/ego"
PSEUDO_METADATA_NAME = "motion_workbench.pseudo_labels"

# Index = class_id in `/gt/points`. "background" is the static world.
CLASSES = (
    "background", "car", "truck", "bus", "pedestrian", "cyclist",
    "dog", "animal", "stroller", "scooter", "wheelchair", "cart", "construction", "odd",
    "parked_car", "other",
)
# What a paper-style label pipeline sees (detector channel): everything else is "unseen".
LABELLED_CLASSES = ("car", "pedestrian")

BOXES_SCHEMA_NAME = "motion_workbench.Boxes"
BOXES_SCHEMA = {
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer"},
        "frame_id": {"type": "string"},
        "boxes": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "id": {"type": "integer"},
                    "class": {"type": "string"},
                    "center": {"type": "array", "items": {"type": "number"}},
                    "size": {"type": "array", "items": {"type": "number"}},
                    "yaw": {"type": "number"},
                    "velocity": {"type": ["array", "null"], "items": {"type": "number"}},
                    "score": {"type": "number"},
                },
                "required": ["id", "class", "center", "size", "yaw"],
            },
        },
    },
    "required": ["t_ns", "frame_id", "boxes"],
}


@dataclass(frozen=True)
class Box:
    id: int
    cls: str
    center: np.ndarray  # (3,) m
    size: np.ndarray  # (3,) length, width, height m
    yaw: float  # rad
    velocity: np.ndarray | None = None  # (3,) m/s or None (detections)
    score: float = 1.0


def boxes_to_json(t_ns: int, frame_id: str, boxes: list[Box]) -> dict:
    return {
        "t_ns": int(t_ns),
        "frame_id": frame_id,
        "boxes": [
            {
                "id": int(b.id), "class": b.cls,
                "center": [float(v) for v in b.center], "size": [float(v) for v in b.size],
                "yaw": float(b.yaw),
                "velocity": None if b.velocity is None else [float(v) for v in b.velocity],
                "score": float(b.score),
            }
            for b in boxes
        ],
    }


def boxes_from_json(data: bytes | str | dict) -> tuple[int, str, list[Box]]:
    try:
        obj = json.loads(data) if not isinstance(data, dict) else data
        out = []
        for b in obj["boxes"]:
            v = b.get("velocity")
            out.append(Box(
                id=int(b["id"]), cls=str(b["class"]),
                center=np.asarray(b["center"], np.float64).reshape(3),
                size=np.asarray(b["size"], np.float64).reshape(3),
                yaw=float(b["yaw"]),
                velocity=None if v is None else np.asarray(v, np.float64).reshape(3),
                score=float(b.get("score", 1.0)),
            ))
        return int(obj["t_ns"]), str(obj["frame_id"]), out
    except (KeyError, TypeError, ValueError) as e:
        raise DecodeError(f"malformed boxes message: {e!r}") from e


def point_gt_dtype() -> np.dtype:
    return np.dtype([("vx", "<f4"), ("vy", "<f4"), ("vz", "<f4"), ("instance_id", "<i4"),
                     ("class_id", "<u2")])


def pseudo_point_dtype() -> np.dtype:
    """`/pseudo/points` rows: `point_gt_dtype()` plus `is_valid` and `confidence`."""
    return np.dtype(point_gt_dtype().descr + [("is_valid", "u1"), ("confidence", "<f4")])


POSE_SCHEMA_NAME = "motion_workbench.Pose"
POSE_SCHEMA = {
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer"},
        "frame_id": {"type": "string"},
        "world_from_sensor": {"type": "array", "items": {"type": "number"}},
        "registered": {"type": "boolean"},
    },
    "required": ["t_ns", "frame_id", "world_from_sensor"],
}
