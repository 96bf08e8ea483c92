"""Write a simulated log: `simulate_log(config, path)`.

Channels (ROS 2 encoding, the default):
- `/lidar/points` sensor_msgs/msg/PointCloud2, frame `lidar`: x, y, z, intensity (float32),
  t (uint32, ns after the header stamp), ring (uint16; 0 = lowest beam), 24-byte points in
  firing order. The header stamp is the scan START; the message's log time is the scan end
  (when a driver would publish it).
- `/tf` tf2_msgs/msg/TFMessage map -> base_link at `tf_rate_hz` over the log plus 0.5 s;
  `/tf_static` base_link -> lidar once, at the first log time.
- `/gt/points`, `/gt/boxes`, `/gt/detections`: the documented ground-truth form
  (`readers.groundtruth`), stamped with the sweep's header stamp; `/gt/points` always ROS 2,
  with `is_ground` (uint8, 1 = a return from the terrain) where `SimConfig.gt_ground_flag` is set.
- Metadata `motion_workbench.sim`: seed, preset, sensor and the config as JSON.
With `Encoding.FOXGLOVE`, `/lidar/points` is a foxglove.PointCloud (same fields, same bytes)
and `/tf`, `/tf_static` are foxglove.FrameTransforms.
Nothing in the file depends on the wall clock, so a seed and a config give the same bytes.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from readers.groundtruth import (
    BOXES_SCHEMA, BOXES_SCHEMA_NAME, BOXES_TOPIC, CLASSES, DETECTIONS_TOPIC, POINTS_TOPIC,
    boxes_to_json, point_gt_dtype,
)
from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import to_quat_xyzw
from readers.writer import LogWriter, atomic_path
from workbench.sim.config import Encoding, SimConfig, config_to_json
from workbench.sim.labels import detections, gt_boxes, object_classes
from workbench.sim.lidar import SweepPoints, make_scan, simulate_sweep
from workbench.sim.presets import seed_sequence
from workbench.sim.scene import TIME_MARGIN_S, Scene, build_scene

__all__ = ["SimSummary", "simulate_log", "write_log", "LIDAR_DTYPE", "METADATA_NAME"]

METADATA_NAME = "motion_workbench.sim"
LIDAR_DTYPE = np.dtype({
    "names": ["x", "y", "z", "intensity", "t", "ring"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
    "offsets": [0, 4, 8, 12, 16, 20], "itemsize": 24,
})
_PC2 = "sensor_msgs/msg/PointCloud2"
_TF = "tf2_msgs/msg/TFMessage"


@dataclass(frozen=True)
class SimSummary:
    path: Path
    sweeps: int
    points: int  # LiDAR returns over all sweeps
    movers: int
    objects: int  # movers + parked cars
    duration_s: float
    elapsed_s: float  # wall time of the run (not written into the log)


def _lidar_array(sp: SweepPoints) -> np.ndarray:
    arr = np.zeros(len(sp.xyz), LIDAR_DTYPE)  # zeroed padding keeps the bytes deterministic
    arr["x"], arr["y"], arr["z"] = sp.xyz[:, 0], sp.xyz[:, 1], sp.xyz[:, 2]
    arr["intensity"], arr["t"], arr["ring"] = sp.intensity, sp.time_offset_ns, sp.ring
    return arr


def _gt_array(sp: SweepPoints, class_of_owner: np.ndarray, ground_flag: bool) -> np.ndarray:
    dtype = point_gt_dtype()
    if ground_flag:
        dtype = np.dtype(dtype.descr + [("is_ground", "u1")])
    arr = np.zeros(len(sp.xyz), dtype)
    arr["vx"], arr["vy"], arr["vz"] = sp.velocity[:, 0], sp.velocity[:, 1], sp.velocity[:, 2]
    arr["instance_id"] = np.where(sp.owner >= 0, sp.owner + 1, -1)
    arr["class_id"] = class_of_owner[sp.owner + 1]
    if ground_flag:
        arr["is_ground"] = sp.ground
    return arr


class _Out:
    """The encoding-specific half of the writer: LiDAR clouds and transforms."""

    def __init__(self, w: LogWriter, encoding: Encoding) -> None:
        self.w, self.encoding = w, encoding
        if encoding is Encoding.FOXGLOVE:
            from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
            from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
            from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
            from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
            self._pb = (FrameTransform, FrameTransforms, PackedElementField, PointCloud)

    def cloud(self, topic: str, t_ns: int, frame: str, arr: np.ndarray, log_ns: int) -> None:
        if self.encoding is Encoding.ROS2:
            self.w.write_ros2(topic, _PC2, pointcloud2(t_ns, frame, arr), log_ns)
            return
        _, _, field_cls, cloud_cls = self._pb
        types = {np.dtype("<f4"): field_cls.FLOAT32, np.dtype("<u4"): field_cls.UINT32,
                 np.dtype("<u2"): field_cls.UINT16}
        msg = cloud_cls(frame_id=frame, point_stride=arr.dtype.itemsize, data=arr.tobytes())
        msg.timestamp.FromNanoseconds(int(t_ns))
        msg.pose.orientation.w = 1.0
        for name in arr.dtype.names:
            fdt, off = arr.dtype.fields[name][:2]
            msg.fields.add(name=name, offset=off, type=types[fdt])
        self.w.write_protobuf(topic, msg, log_ns)

    def transform(self, topic: str, t_ns: int, parent: str, child: str, pose: np.ndarray,
                  log_ns: int) -> None:
        if self.encoding is Encoding.ROS2:
            self.w.write_ros2(topic, _TF, {"transforms": [
                transform_stamped(t_ns, parent, child, pose)]}, log_ns)
            return
        tf_cls, tfs_cls, _, _ = self._pb
        q, t = to_quat_xyzw(pose)
        tf = tf_cls(parent_frame_id=parent, child_frame_id=child)
        tf.timestamp.FromNanoseconds(int(t_ns))
        tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in t)
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in q)
        self.w.write_protobuf(topic, tfs_cls(transforms=[tf]), log_ns)


def simulate_log(config: SimConfig, path: str | Path, *, overwrite: bool = False,
                 progress: Callable[[int, int], None] | None = None) -> SimSummary:
    """Simulate `config` into the MCAP log `path` (atomic: nothing at `path` on error).

    Raises `OutputExistsError` if `path` exists and not `overwrite`, `WorkbenchError` if its
    directory is missing or not writable, `ConfigError` for a bad config.
    """
    started = time.perf_counter()
    atomic_path(path, overwrite=overwrite)  # fail on a bad output before any work
    return write_log(build_scene(config), path, overwrite=overwrite, progress=progress,
                     _started=started)


def write_log(scene: Scene, path: str | Path, *, overwrite: bool = False,
              progress: Callable[[int, int], None] | None = None,
              _started: float | None = None) -> SimSummary:
    """Write the log of an already built `scene` (tests build scenes by hand)."""
    started = time.perf_counter() if _started is None else _started
    config = scene.config
    sensor = config.sensor
    period_ns = sensor.period_ns
    t0_ns = config.start_time_ns
    scan = make_scan(sensor, config.time_slices)
    classes = object_classes(scene)
    class_of_owner = np.array([0] + [CLASSES.index(c) for c in classes], np.uint16)
    n_sweeps = config.n_sweeps
    # Children 0-2 of the stream build the scene (scene.py); 3 and 4 are the sensor's noise
    # and the detector's.
    rng_sensor, rng_detect = (np.random.default_rng(s) for s in
                              seed_sequence(config.preset, config.seed).spawn(5)[3:])
    margin_ns = int(TIME_MARGIN_S * 1e9)
    tf_step_ns = int(round(1e9 / config.tf_rate_hz))
    tf_times = np.arange(t0_ns - margin_ns, t0_ns + n_sweeps * period_ns + margin_ns + 1,
                         tf_step_ns)
    tf_poses = scene.world_from_base((tf_times - t0_ns) / 1e9)
    base_lidar = scene.base_from_sensor
    total_points = 0
    # One writer thread: sweep k is encoded, compressed and written while sweep k + 1 is ray
    # cast (numpy and zstd release the GIL). Writes keep their order, so bytes stay the same.
    with LogWriter(path, overwrite=overwrite, compression=config.compression) as w, \
            ThreadPoolExecutor(max_workers=1) as pool:
        out = _Out(w, config.encoding)
        w.add_metadata(METADATA_NAME, {
            "seed": str(config.seed), "preset": config.preset.value, "sensor": sensor.name,
            "encoding": config.encoding.value, "config": config_to_json(config),
            "classes": ",".join(CLASSES),
        })
        out.transform("/tf_static", int(tf_times[0]), "base_link", config.lidar_frame,
                      base_lidar, int(tf_times[0]))
        next_tf = [0]

        def write_tf(until_ns: int) -> None:
            while next_tf[0] < len(tf_times) and tf_times[next_tf[0]] <= until_ns:
                t = int(tf_times[next_tf[0]])
                out.transform("/tf", t, "map", "base_link", tf_poses[next_tf[0]], t)
                next_tf[0] += 1

        def write_sweep(stamp_ns: int, sp: SweepPoints, boxes, dets) -> None:
            end_ns = stamp_ns + period_ns
            write_tf(end_ns)
            out.cloud(config.lidar_topic, stamp_ns, config.lidar_frame, _lidar_array(sp), end_ns)
            w.write_ros2(POINTS_TOPIC, _PC2, pointcloud2(stamp_ns, config.lidar_frame,
                                                         _gt_array(sp, class_of_owner,
                                                                   config.gt_ground_flag)),
                       end_ns)
            w.write_json(BOXES_TOPIC, BOXES_SCHEMA_NAME, BOXES_SCHEMA,
                         boxes_to_json(stamp_ns, config.lidar_frame, boxes), stamp_ns)
            w.write_json(DETECTIONS_TOPIC, BOXES_SCHEMA_NAME, BOXES_SCHEMA,
                         boxes_to_json(stamp_ns, config.lidar_frame, dets), stamp_ns)

        pending = None
        for k in range(n_sweeps):
            stamp_ns = t0_ns + k * period_ns
            t_s = (stamp_ns - t0_ns) / 1e9
            sp = simulate_sweep(scene, scan, t_s, rng_sensor)
            boxes = gt_boxes(scene, t_s, sp.world_from_sensor, sensor.max_range_m)
            counts = np.bincount(sp.owner + 1, minlength=len(classes) + 1)
            dets = detections(boxes, counts, config.detector, rng_detect,
                              -float(sensor.mount_xyz_m[2]))
            if pending is not None:
                pending.result()  # at most one sweep in flight; re-raises a writer error
            pending = pool.submit(write_sweep, stamp_ns, sp, boxes, dets)
            total_points += len(sp.xyz)
            if progress is not None:
                progress(k + 1, n_sweeps)
        if pending is not None:
            pending.result()
        write_tf(tf_times[-1])
    return SimSummary(Path(path), n_sweeps, total_points, len(scene.movers), len(classes),
                      config.duration_s, time.perf_counter() - started)
