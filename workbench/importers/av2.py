"""Argoverse 2 sensor log -> ROS 2 MCAP with LiDAR, ego poses and ground truth.

Layout read (one log folder, the dataset's own; needs `pyarrow`):
- `sensors/lidar/<t_ns>.feather`: `x, y, z` (float16, egovehicle frame), `intensity` (uint8),
  `laser_number` (uint8, both lidars merged), `offset_ns` (int32). In the data `offset_ns` is
  >= 0 and spans ~3-106 ms: the file's timestamp is the sweep start and the offsets count
  from it, so they are kept as-is, relative to the header stamp. The dataset has already
  ego-motion compensated every sweep to its timestamp (av2-api, `av2.structures.sweep.Sweep`:
  "We have egomotion-compensated the lidar sensor data to the egovehicle reference timestamp").
  The offsets are therefore written as `offset_ns`, a name that readers do not take for a
  per-point time: untwisting them again would move every point a second time by the ego motion
  since its offset (until 5037c8a, 2026-12-17, they were written as `t`, and every reader
  untwisted AV2 twice: on the sample pair, which yaws 0.36 deg a sweep, up to 0.2 m at 35 m).
- `city_SE3_egovehicle.feather`: `timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m`
  (city_from_egovehicle, ~200 Hz in the sample).
- `annotations.feather`: tracked cuboids in the egovehicle frame per sweep timestamp.
- optional: `calibration/egovehicle_SE3_sensor.feather`, `map/ground_height_surface.npy` +
  `map/img_Sim2_city.json`.

Written:
- `/lidar/points` PointCloud2, frame `egovehicle`: `x, y, z, intensity` float32, `offset_ns`
  (uint32 ns from the header stamp = the sweep timestamp; int32 if a log has negative offsets;
  not a time field for the readers, see above), `laser_number` uint8. Non-finite and all-zero
  returns are dropped (none in the sample).
- `/tf`: `city -> egovehicle` at every pose timestamp; `/tf_static`: `egovehicle -> <sensor>`.
- `/gt/boxes` and `/gt/points` in the form of `readers.groundtruth`, derived by
  `cuboid_gt.box_flow` against the next annotated timestamp (the previous one for the last);
  `/gt/points` adds `is_valid` and, with a map, `is_ground`.
- metadata `av2_tracks`: integer track id -> AV2 `track_uuid`; metadata `import`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from readers.groundtruth import (
    BOXES_SCHEMA, BOXES_SCHEMA_NAME, BOXES_TOPIC, CLASSES, POINTS_TOPIC, Box, boxes_to_json,
    point_gt_dtype,
)
from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import yaw_of
from readers.writer import LogWriter
from workbench.errors import DatasetLayoutError, ExtrapolationError, MissingDependencyError
from workbench.importers.cuboid_gt import (
    Cuboids, GroundRaster, box_flow, ground_flags, track_velocities,
)
from workbench.importers.summary import LIDAR_TOPIC, TF_STATIC_TOPIC, TF_TOPIC, ImportSummary

__all__ = ["AV2_CLASSES", "import_av2", "read_annotations", "read_city_poses", "read_ground",
           "read_sweep", "pose_at", "gt_point_dtype"]

WORLD_FRAME = "city"
EGO_FRAME = "egovehicle"
_POSE_TOL_NS = 50_000_000  # poses are ~200 Hz; farther than this outside them is an error

# AV2 category -> `readers.groundtruth.CLASSES` name; anything not listed is "other".
AV2_CLASSES = {
    "REGULAR_VEHICLE": "car",
    "LARGE_VEHICLE": "truck", "BOX_TRUCK": "truck", "TRUCK": "truck", "TRUCK_CAB": "truck",
    "VEHICULAR_TRAILER": "truck",
    "BUS": "bus", "SCHOOL_BUS": "bus", "ARTICULATED_BUS": "bus",
    "PEDESTRIAN": "pedestrian", "OFFICIAL_SIGNALER": "pedestrian",
    "BICYCLE": "cyclist", "BICYCLIST": "cyclist", "MOTORCYCLE": "cyclist",
    "MOTORCYCLIST": "cyclist", "WHEELED_RIDER": "cyclist",
    "WHEELED_DEVICE": "scooter", "STROLLER": "stroller", "WHEELCHAIR": "wheelchair",
    "DOG": "dog", "ANIMAL": "animal",
    "CONSTRUCTION_CONE": "construction", "CONSTRUCTION_BARREL": "construction",
    "MESSAGE_BOARD_TRAILER": "construction", "TRAFFIC_LIGHT_TRAILER": "construction",
}


def _read(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        import pyarrow.feather as feather
    except ImportError:
        raise MissingDependencyError(
            "reading Argoverse 2 needs pyarrow: pip install 'motion-workbench[data]'") from None
    if not path.is_file():
        raise DatasetLayoutError(f"expected the Argoverse 2 file {path}, found nothing")
    table = feather.read_table(path)
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise DatasetLayoutError(f"{path}: expected columns {missing}, found {table.column_names}")
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}


def _poses(cols: dict[str, np.ndarray]) -> np.ndarray:
    """(K, 4, 4) from qw, qx, qy, qz, tx_m, ty_m, tz_m columns."""
    q = np.stack([cols["qx"], cols["qy"], cols["qz"], cols["qw"]], axis=1)  # wxyz -> xyzw
    norm = np.linalg.norm(q, axis=1)
    if not np.all(np.abs(norm - 1) < 1e-2):
        raise DatasetLayoutError(f"quaternions are not unit length (|q| in {norm.min():.4g}.."
                                 f"{norm.max():.4g})")
    out = np.tile(np.eye(4), (len(q), 1, 1))
    out[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    out[:, :3, 3] = np.stack([cols["tx_m"], cols["ty_m"], cols["tz_m"]], axis=1)
    return out


_POSE_COLS = ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def read_city_poses(log_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (K,) int64 ns increasing, city_from_egovehicle (K, 4, 4))."""
    path = Path(log_dir) / "city_SE3_egovehicle.feather"
    cols = _read(path, ("timestamp_ns",) + _POSE_COLS)
    ts = cols["timestamp_ns"].astype(np.int64)
    if len(ts) == 0 or np.any(np.diff(ts) <= 0):
        raise DatasetLayoutError(f"{path}: timestamps must be present and strictly increasing")
    return ts, _poses(cols)


def pose_at(ts: np.ndarray, poses: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """(Q, 4, 4) poses at `t_ns` (Q,): linear in translation, SLERP in rotation."""
    t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
    if t_ns.min() < ts[0] - _POSE_TOL_NS or t_ns.max() > ts[-1] + _POSE_TOL_NS:
        raise ExtrapolationError(f"pose wanted at {t_ns.min()}..{t_ns.max()} ns, poses cover "
                                 f"{ts[0]}..{ts[-1]} ns")
    tq = np.clip(t_ns, ts[0], ts[-1])
    rel = (ts - ts[0]).astype(np.float64)  # relative ns keep float64 exact
    q_rel = (tq - ts[0]).astype(np.float64)
    out = np.tile(np.eye(4), (len(tq), 1, 1))
    if len(ts) == 1:
        out[:] = poses[0]
        return out
    out[:, :3, :3] = Slerp(rel, Rotation.from_matrix(poses[:, :3, :3]))(q_rel).as_matrix()
    for a in range(3):
        out[:, a, 3] = np.interp(q_rel, rel, poses[:, a, 3])
    return out


def read_annotations(log_dir: Path) -> tuple[dict[int, Cuboids], tuple[str, ...]]:
    """Boxes per timestamp and the track uuids; track id i (1-based) is `uuids[i - 1]`."""
    cols = _read(Path(log_dir) / "annotations.feather",
                 ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m")
                 + _POSE_COLS)
    uuids, ids = np.unique(cols["track_uuid"].astype(str), return_inverse=True)
    ids = ids.astype(np.int64) + 1  # sorted uuids -> stable ids; 0 stays free, -1 = static world
    categories, cat_of = np.unique(cols["category"].astype(str), return_inverse=True)
    lut = np.array([CLASSES.index(AV2_CLASSES.get(c, "other")) for c in categories], np.uint16)
    class_id = lut[cat_of] if len(cat_of) else np.zeros(0, np.uint16)
    ego_from_box = _poses(cols)
    size = np.stack([cols["length_m"], cols["width_m"], cols["height_m"]], axis=1)
    ts = cols["timestamp_ns"].astype(np.int64)
    out = {}
    for t in np.unique(ts):
        sel = ts == t
        out[int(t)] = Cuboids(ids[sel], ego_from_box[sel], size[sel], class_id[sel])
    return out, tuple(uuids.tolist())


def read_sweep(path: Path) -> np.ndarray:
    """One sweep as a structured array (x, y, z, intensity float32, offset_ns, laser_number
    uint8); the points are already ego-motion compensated (module docstring)."""
    cols = _read(Path(path), ("x", "y", "z", "intensity", "laser_number", "offset_ns"))
    offset = cols["offset_ns"].astype(np.int64)
    t_type = "<u4" if offset.size == 0 or offset.min() >= 0 else "<i4"
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                      ("offset_ns", t_type), ("laser_number", "u1")], align=True)
    pts = np.empty(len(offset), dtype=dtype)
    for name in ("x", "y", "z", "intensity", "laser_number"):
        pts[name] = cols[name]
    pts["offset_ns"] = offset
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
    keep = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
    return pts if keep.all() else pts[keep]


def read_ground(log_dir: Path) -> GroundRaster | None:
    """The map's ground-height raster, or None when the log has no map."""
    npy = Path(log_dir) / "map/ground_height_surface.npy"
    sim = Path(log_dir) / "map/img_Sim2_city.json"
    if not (npy.is_file() and sim.is_file()):
        return None
    s = json.loads(sim.read_text())
    return GroundRaster(np.load(npy).astype(np.float32),
                        np.asarray(s["R"], np.float64).reshape(2, 2),
                        np.asarray(s["t"], np.float64).reshape(2), float(s["s"]))


def _read_extrinsics(log_dir: Path) -> dict[str, np.ndarray]:
    path = Path(log_dir) / "calibration/egovehicle_SE3_sensor.feather"
    if not path.is_file():
        return {}
    cols = _read(path, ("sensor_name",) + _POSE_COLS)
    return dict(zip(cols["sensor_name"].astype(str).tolist(), _poses(cols)))


def gt_point_dtype(with_ground: bool) -> np.dtype:
    """`point_gt_dtype()` plus `is_valid` (and `is_ground`) uint8."""
    extra = [("is_valid", "u1")] + ([("is_ground", "u1")] if with_ground else [])
    return np.dtype(point_gt_dtype().descr + extra)


def _gt_points(pts, t0, ann_ts, boxes, poses, ground) -> np.ndarray:
    """Row-aligned per-point ground truth of the sweep `pts` at `t0` (an annotated time)."""
    k = int(np.searchsorted(ann_ts, t0))
    k1 = k + 1 if k + 1 < len(ann_ts) else k - 1  # next annotated time; previous for the last
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
    world_0, world_1 = poses(np.array([t0, ann_ts[k1]]))
    flow = box_flow(xyz, boxes[t0], boxes[int(ann_ts[k1])], world_0, world_1,
                    (int(ann_ts[k1]) - t0) * 1e-9)
    gt = np.zeros(len(pts), dtype=gt_point_dtype(ground is not None))
    gt["vx"], gt["vy"], gt["vz"] = flow.velocity.T
    gt["instance_id"], gt["class_id"], gt["is_valid"] = flow.instance_id, flow.class_id, flow.valid
    if ground is not None:
        gt["is_ground"] = ground_flags(xyz, world_0, ground)
    return gt


def import_av2(log_dir: str | os.PathLike, out: str | os.PathLike, *,
               overwrite: bool = False) -> ImportSummary:
    """Write one Argoverse 2 sensor log folder as a ROS 2 MCAP log at `out` (see module doc)."""
    log_dir = Path(log_dir)
    lidar = sorted((log_dir / "sensors/lidar").glob("*.feather"))
    if not lidar:
        raise DatasetLayoutError(f"expected sweeps {log_dir}/sensors/lidar/<t_ns>.feather, "
                                 "found none")
    try:
        sweep_ts = np.array([int(p.stem) for p in lidar], dtype=np.int64)
    except ValueError:
        raise DatasetLayoutError(f"{log_dir}/sensors/lidar: names must be ns timestamps") from None
    pose_ts, city_from_ego = read_city_poses(log_dir)
    poses = lambda t: pose_at(pose_ts, city_from_ego, t)  # noqa: E731
    poses(sweep_ts)  # fail before writing anything if a sweep has no pose
    boxes, uuids = (read_annotations(log_dir) if (log_dir / "annotations.feather").is_file()
                    else ({}, ()))
    ann_ts = np.array(sorted(boxes), dtype=np.int64)
    if len(ann_ts):
        box_vel = dict(zip(ann_ts.tolist(), track_velocities(
            ann_ts, [boxes[int(t)] for t in ann_ts], poses(ann_ts))))
    ground = read_ground(log_dir)
    extrinsics = _read_extrinsics(log_dir)

    n_points, n_gt = 0, 0
    with LogWriter(out, overwrite=overwrite) as log:
        log.add_metadata("import", {
            "dataset": "argoverse2", "log_id": log_dir.name, "source": str(log_dir.resolve()),
            "lidar_topic": LIDAR_TOPIC, "frame_id": EGO_FRAME, "world_frame": WORLD_FRAME,
            "time_field": "t: ns from the header stamp (sweep start)",
            "gt": "box_flow vs the next annotated timestamp; velocity over ground, ego axes",
        })
        if uuids:
            log.add_metadata("av2_tracks", {str(i + 1): u for i, u in enumerate(uuids)})
        if extrinsics:
            log.write_ros2(TF_STATIC_TOPIC, "tf2_msgs/msg/TFMessage", {"transforms": [
                transform_stamped(int(pose_ts[0]), EGO_FRAME, name, pose)
                for name, pose in extrinsics.items()]}, int(pose_ts[0]))
        # Interleave in log-time order: the poses before each sweep, then the sweep.
        split = np.searchsorted(pose_ts, sweep_ts, side="right")
        for path, t0, start, stop in zip(lidar, sweep_ts.tolist(), np.r_[0, split[:-1]], split):
            _write_poses(log, pose_ts[start:stop], city_from_ego[start:stop])
            pts = read_sweep(path)
            n_points += len(pts)
            log.flush_chunk()  # clouds get chunks of their own
            log.write_ros2(LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2",
                           pointcloud2(t0, EGO_FRAME, pts), t0)
            if t0 in boxes and len(ann_ts) > 1:
                log.write_ros2(POINTS_TOPIC, "sensor_msgs/msg/PointCloud2", pointcloud2(
                    t0, EGO_FRAME, _gt_points(pts, t0, ann_ts, boxes, poses, ground)), t0)
                log.flush_chunk()
                log.write_json(BOXES_TOPIC, BOXES_SCHEMA_NAME, BOXES_SCHEMA, boxes_to_json(
                    t0, EGO_FRAME, _boxes(boxes[t0], box_vel[t0])), t0)
                n_gt += 1
            log.flush_chunk()
        _write_poses(log, pose_ts[split[-1]:], city_from_ego[split[-1]:])
    return ImportSummary(
        path=Path(out), dataset="argoverse2", sweeps=len(lidar), points=n_points,
        pose_messages=len(pose_ts), start_ns=int(min(pose_ts[0], sweep_ts[0])),
        end_ns=int(max(pose_ts[-1], sweep_ts[-1])), first_sweep_ns=int(sweep_ts[0]),
        last_sweep_ns=int(sweep_ts[-1]),
        topics=(LIDAR_TOPIC, TF_TOPIC) + ((TF_STATIC_TOPIC,) if extrinsics else ())
        + ((POINTS_TOPIC, BOXES_TOPIC) if n_gt else ()),
        notes={"log_id": log_dir.name, "gt_sweeps": n_gt, "tracks": len(uuids),
               "ground": ground is not None},
    )


def _write_poses(log: LogWriter, ts: np.ndarray, city_from_ego: np.ndarray) -> None:
    for t, pose in zip(ts.tolist(), city_from_ego):
        log.write_ros2(TF_TOPIC, "tf2_msgs/msg/TFMessage", {
            "transforms": [transform_stamped(t, WORLD_FRAME, EGO_FRAME, pose)]}, t)


def _boxes(cuboids: Cuboids, velocity: np.ndarray) -> list[Box]:
    return [
        Box(id=int(cuboids.ids[j]), cls=CLASSES[cuboids.class_id[j]],
            center=cuboids.ego_from_box[j, :3, 3], size=cuboids.size_m[j],
            yaw=yaw_of(cuboids.ego_from_box[j]),
            velocity=None if np.isnan(velocity[j]).any() else velocity[j])
        for j in range(len(cuboids))
    ]
