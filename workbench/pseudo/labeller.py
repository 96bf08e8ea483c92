"""`pseudo_label_log(log, out)`: one unlabelled log -> a sidecar MCAP of pseudo ground truth.

The teacher is the training-free `rigid` method with refined ego motion, built from the pieces
annotate uses (`workbench.odometry.EgoMotion`, `workbench.methods.StaticStream` and
`MotionCheck(Method.RIGID)`); the clusters it fitted but did not accept, whose motion still
beats zero motion, are told apart by its `point_loose` (`workbench.methods.rigid.RigidResult`,
`workbench.pseudo.labels`). The sidecar holds only the pseudo channels of `readers.groundtruth`
(`/pseudo/points`, `/pseudo/boxes`, `/pseudo/ego`) and their metadata; the source log is named
there, never copied.

What is ignored whole: the first sweep of a segment (no previous sweep to compare with) and a
sweep whose ego motion fell back to the initial guess (its static world may seem to move).

Bad input raises a `WorkbenchError` naming the log: no LiDAR (`SourceNotFoundError`), a damaged
or truncated log (`CorruptLogError`: the reader had to salvage it, so its end is unknown), poses
that cannot be refined (`PoseRefineError`: more than `max_fallback_share` of its sweep pairs
could not be registered), no sweep at all.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from readers.groundtruth import (BOXES_SCHEMA, BOXES_SCHEMA_NAME, CLASSES, POSE_SCHEMA,
                                 POSE_SCHEMA_NAME, PSEUDO_BOXES_TOPIC, PSEUDO_EGO_TOPIC,
                                 PSEUDO_METADATA_NAME, PSEUDO_POINTS_TOPIC, boxes_to_json,
                                 pseudo_point_dtype)
from readers.transforms import transform_points
from workbench.batch.sources import sha256_of
from workbench.errors import CorruptLogError, PoseError, SourceNotFoundError
from workbench.odometry import EgoMotionConfig, PoseMode
from workbench.pseudo.labels import LabelConfig, SweepLabels, ignore_all, sweep_labels
from workbench.methods.rigid import RigidConfig

__all__ = ["PseudoLabelConfig", "PseudoSummary", "PoseRefineError", "pseudo_label_log"]

_OTHER = CLASSES.index("other")


class PoseRefineError(PoseError):
    """The log's ego motion could not be refined from its scans on most sweeps."""


@dataclass(frozen=True)
class PseudoLabelConfig:
    """`rigid`: the teacher's acceptance (annotate's defaults); `labels`: ranges, ignore and
    confidence (`workbench.pseudo.labels`); `ego_motion`: `refine` (a log without a pose source
    gets LiDAR-only odometry, as in annotate); `max_fallback_share`: above this share of sweep
    pairs whose registration fell back, the log's poses count as not refinable."""

    rigid: RigidConfig = RigidConfig()
    labels: LabelConfig = LabelConfig()
    ego_motion: EgoMotionConfig = EgoMotionConfig()
    lidar_topic: str | None = None
    max_gap_ns: int = 300_000_000
    max_fallback_share: float = 0.5

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["ego_motion"]["mode"] = self.ego_motion.mode.value
        return d


@dataclass
class PseudoSummary:
    log: str
    out: str
    sweeps: int = 0
    labelled_sweeps: int = 0
    boxes: int = 0
    points: int = 0
    ignored_points: int = 0
    seconds: float = 0.0
    pose_health: dict = field(default_factory=dict)

    @property
    def ignored_share(self) -> float:
        return self.ignored_points / self.points if self.points else 0.0


def pseudo_label_log(log_path: str | os.PathLike, out_path: str | os.PathLike,
                     config: PseudoLabelConfig = PseudoLabelConfig(), *,
                     overwrite: bool = False, input_sha256: str | None = None) -> PseudoSummary:
    """Write the pseudo-labels of `log_path` to the sidecar `out_path` (atomically: nothing at
    `out_path` unless the whole log was labelled). See the module docstring for errors."""
    from readers.bags import open_source
    from readers.writer import LogWriter
    from workbench import __version__
    from workbench.grid import GridConfig
    from workbench.methods import Method, MotionCheck, StaticStream
    from workbench.objects import ObjectConfig
    from workbench.odometry import EgoMotion

    t0 = time.perf_counter()
    log_path, out_path = Path(log_path), Path(out_path)
    if not log_path.is_file():
        raise SourceNotFoundError(f"{log_path}: no such log")
    source = open_source(log_path, temp_dir=out_path.parent)
    try:
        log, ego_config, pose_source = _open(source, config, log_path)
        grid = GridConfig()
        egomotion = EgoMotion(ego_config, max_gap_ns=config.max_gap_ns)
        stream = StaticStream(grid, max_gap_ns=config.max_gap_ns)
        strict = MotionCheck(Method.RIGID, grid, config.rigid)
        objects = ObjectConfig()
        summary = PseudoSummary(str(log_path), str(out_path))
        prev = None
        next_id = 0
        with LogWriter(out_path, overwrite=overwrite, protect=(log_path,)) as w:
            for sweep in log.sweeps():
                before = sum(egomotion.health.fallbacks.values())
                sw = egomotion.step(sweep)
                registered = sum(egomotion.health.fallbacks.values()) == before
                step = stream.step(None, sw.world_from_sensor, int(sw.t_ns))
                if step.reset:
                    prev = None
                pub = strict(sw, step, objects)
                if prev is None or step.history < 1 or not registered:
                    labels = ignore_all(len(sw.xyz))
                    labelled = False
                else:
                    curr_from_prev = np.linalg.inv(sw.world_from_sensor) @ prev.world_from_sensor
                    prev_in_curr = transform_points(curr_from_prev, prev.xyz)
                    labels = sweep_labels(sw.xyz, pub.point_velocity, pub.point_dynamic,
                                          pub.point_loose, prev_in_curr,
                                          (int(sw.t_ns) - int(prev.t_ns)) * 1e-9, config.labels,
                                          first_id=next_id)
                    next_id += len(labels.boxes)
                    labelled = True
                prev = sw
                _write_sweep(w, sw, labels, labelled, registered)
                summary.sweeps += 1
                summary.labelled_sweeps += int(labelled)
                summary.boxes += len(labels.boxes)
                summary.points += len(labels.valid)
                summary.ignored_points += int((~labels.valid).sum())
            if summary.sweeps == 0:
                raise SourceNotFoundError(f"{log_path}: no LiDAR sweep could be read "
                                          f"(topic {log.lidar_topic!r})")
            if not log.health.ok:
                raise CorruptLogError(f"{log_path}: the log is damaged or truncated ("
                                      + "; ".join(log.health.describe())
                                      + "); its pseudo-labels would stop at an unknown point")
            health = egomotion.health
            pairs = health.registered + sum(health.fallbacks.values())
            if pairs and sum(health.fallbacks.values()) > config.max_fallback_share * pairs:
                raise PoseRefineError(f"{log_path}: its ego motion cannot be refined: "
                                      f"{health.describe()}")
            summary.pose_health = health.to_dict()
            st = log_path.stat()
            w.add_metadata(PSEUDO_METADATA_NAME, {
                "source": str(log_path.resolve()), "source_name": log_path.name,
                "source_size": str(st.st_size),
                "source_sha256": input_sha256 or sha256_of(str(log_path)),
                "lidar_topic": log.lidar_topic, "pose_source": pose_source,
                "method": Method.RIGID.value, "ego_motion": ego_config.mode.value,
                "pose_health": json.dumps(summary.pose_health),
                "config": json.dumps(config.to_dict(), sort_keys=True),
                "tool_version": __version__, "sweeps": str(summary.sweeps),
                "labelled_sweeps": str(summary.labelled_sweeps),
                "rows": "the reader's sweep rows (non-finite and all-zero returns dropped)",
            })
    finally:
        source.close()
    summary.seconds = time.perf_counter() - t0
    return summary


def _open(source, config: PseudoLabelConfig, log_path: Path):
    """The log with its pose source (untwisted), the ego-motion settings and the pose source's
    name; a log without any pose source gets LiDAR-only odometry (as annotate does)."""
    from readers import open_log
    from readers.log import MissingPose

    kw = dict(lidar_topic=config.lidar_topic, on_missing_pose=MissingPose.SKIP)
    try:
        log = open_log(source, untwist=True, **kw)
        return log, config.ego_motion, "auto"
    except SourceNotFoundError as e:
        if "pose" not in str(e).lower() or config.ego_motion.mode is PoseMode.LOGGED:
            raise SourceNotFoundError(f"{log_path}: {e}") if str(log_path) not in str(e) else e
    log = open_log(source, pose_source="none", **kw)
    warnings.warn(f"{log_path.name} has no pose source: its ego motion comes from LiDAR "
                  "odometry", stacklevel=3)
    return log, dataclasses.replace(config.ego_motion, mode=PoseMode.LIDAR), "none"


def _write_sweep(w, sw, labels: SweepLabels, labelled: bool, registered: bool) -> None:
    from readers.ros2_encode import pointcloud2

    t = int(sw.t_ns)
    arr = np.zeros(len(labels.valid), pseudo_point_dtype())
    arr["vx"], arr["vy"] = labels.velocity[:, 0], labels.velocity[:, 1]
    arr["instance_id"] = labels.instance_id
    arr["class_id"] = np.where(labels.instance_id >= 0, _OTHER, 0)
    arr["is_valid"] = labels.valid
    arr["confidence"] = labels.confidence
    w.write_ros2(PSEUDO_POINTS_TOPIC, "sensor_msgs/msg/PointCloud2",
                 pointcloud2(t, sw.frame_id, arr), t)
    if labelled:
        msg = boxes_to_json(t, sw.frame_id, labels.boxes)
        for b, rate in zip(msg["boxes"], labels.yaw_rate):
            b["yaw_rate"] = float(rate)
        w.write_json(PSEUDO_BOXES_TOPIC, BOXES_SCHEMA_NAME, BOXES_SCHEMA, msg, t)
    w.write_json(PSEUDO_EGO_TOPIC, POSE_SCHEMA_NAME, POSE_SCHEMA, {
        "t_ns": t, "frame_id": sw.frame_id,
        "world_from_sensor": [float(x) for x in np.asarray(sw.world_from_sensor).ravel()],
        "registered": bool(registered)}, t)
