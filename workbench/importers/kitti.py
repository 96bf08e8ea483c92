"""KITTI odometry -> ROS 2 MCAP: `sensor_msgs/msg/PointCloud2` sweeps plus `/tf` and `/tf_static`.

Layout read (the dataset's own):
- `sequences/<seq>/velodyne/NNNNNN.bin`: float32 rows `x, y, z, reflectance` in the velodyne frame
  (REP-103: x forward, y left, z up). Frame index = file name.
- `sequences/<seq>/times.txt`: one time per frame, seconds from the sequence start.
- `sequences/<seq>/calib.txt`: `Tr` (3x4 row-major) = `cam0_from_velodyne`.
- `poses/<seq>.txt`: per frame the 3x4 row-major pose of cam0 in the cam0 frame of frame 0
  (camera axes: x right, y down, z forward).

Written:
- `/lidar/points` (PointCloud2, frame `velodyne`): fields `x, y, z, intensity` float32
  (intensity = KITTI reflectance, 0..1). KITTI has no per-point time, so no time field.
- `/tf`: `world -> velodyne` per frame, at the frame time. `world` is the velodyne frame of
  frame 0, so it is z up and x forward (REP-103), unlike KITTI's cam0 world (y down):
  `world_from_velodyne_i = inv(Tr) @ P_i @ Tr`.
- `/tf_static`: `velodyne -> cam0` (`velodyne_from_cam0 = inv(Tr)`), for reference.
- Time: `times.txt` seconds -> int ns, plus `epoch_ns` (default `KITTI_EPOCH_NS`, the recording
  day of the odometry set, 2011-10-03 00:00 UTC). It is a nominal base, not the true capture time:
  it keeps times non-zero and plausible in viewers.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import invert, validate_rotation
from readers.writer import LogWriter
from workbench.errors import DatasetLayoutError
from workbench.importers.summary import LIDAR_TOPIC, TF_STATIC_TOPIC, TF_TOPIC, ImportSummary

__all__ = ["KITTI_EPOCH_NS", "import_kitti", "read_calib_tr", "read_poses", "velodyne_poses"]

KITTI_EPOCH_NS = 1_317_600_000 * 1_000_000_000  # 2011-10-03T00:00:00Z
WORLD_FRAME = "world"
LIDAR_FRAME = "velodyne"
_POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])


def _pad44(m34: np.ndarray) -> np.ndarray:
    """(..., 3, 4) -> (..., 4, 4) with a [0, 0, 0, 1] last row."""
    out = np.zeros(m34.shape[:-2] + (4, 4))
    out[..., :3, :] = m34
    out[..., 3, 3] = 1.0
    return out


def read_calib_tr(calib_txt: str | os.PathLike) -> np.ndarray:
    """`cam0_from_velodyne` (4, 4) float64 from the `Tr:` line of a KITTI odometry calib.txt."""
    path = Path(calib_txt)
    if not path.is_file():
        raise DatasetLayoutError(f"expected the KITTI calibration {path}, found nothing")
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        if key.strip() == "Tr":
            try:
                tr = _pad44(np.array(values.split(), dtype=np.float64).reshape(3, 4))
            except ValueError as e:
                raise DatasetLayoutError(f"{path}: Tr must hold 12 numbers: {e}") from None
            validate_rotation(tr[:3, :3], what=f"{path} Tr")
            return tr
    raise DatasetLayoutError(f"{path} has no 'Tr:' line (velodyne -> cam0)")


def read_poses(poses_txt: str | os.PathLike) -> np.ndarray:
    """(F, 4, 4) float64 cam0 poses `world_cam0_from_cam0_i` from a KITTI poses file."""
    path = Path(poses_txt)
    if not path.is_file():
        raise DatasetLayoutError(
            f"expected the ground-truth poses {path} (KITTI has them for sequences 00-10 only)")
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise DatasetLayoutError(f"{path}: {e}") from None
    if rows.shape[1] != 12:
        raise DatasetLayoutError(f"{path}: expected 12 values per row, found {rows.shape[1]}")
    return _pad44(rows.reshape(-1, 3, 4))


def velodyne_poses(cam0_poses: np.ndarray, cam0_from_velodyne: np.ndarray) -> np.ndarray:
    """(F, 4, 4) `world_from_velodyne_i = inv(Tr) @ P_i @ Tr`, world = velodyne frame of frame 0."""
    return invert(cam0_from_velodyne) @ cam0_poses @ cam0_from_velodyne


def _read_sweep(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    if len(raw) % _POINT_DTYPE.itemsize:
        raise DatasetLayoutError(
            f"{path}: {len(raw)} bytes is not a multiple of {_POINT_DTYPE.itemsize} "
            "(float32 x, y, z, reflectance)")
    pts = np.frombuffer(raw, dtype=_POINT_DTYPE)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1)
    # Drop what every reader drops anyway (non-finite and all-zero returns).
    keep = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
    return pts if keep.all() else pts[keep]


def import_kitti(
    dataset_dir: str | os.PathLike, out: str | os.PathLike, *, sequence: str = "00",
    overwrite: bool = False, epoch_ns: int = KITTI_EPOCH_NS,
) -> ImportSummary:
    """Write KITTI odometry sequence `sequence` of `dataset_dir` as a ROS 2 MCAP log at `out`.

    `dataset_dir` holds `sequences/<sequence>/` and `poses/<sequence>.txt`. See the module
    docstring for the frames and times written.
    """
    root = Path(dataset_dir)
    seq_dir = root / "sequences" / sequence
    velo_dir = seq_dir / "velodyne"
    bins = sorted(velo_dir.glob("*.bin")) if velo_dir.is_dir() else []
    if not bins:
        raise DatasetLayoutError(f"expected KITTI sweeps {velo_dir}/NNNNNN.bin, found none")
    try:
        frames = np.array([int(p.stem) for p in bins])
    except ValueError:
        raise DatasetLayoutError(f"{velo_dir}: sweep names must be frame numbers") from None
    times_txt = seq_dir / "times.txt"
    if not times_txt.is_file():
        raise DatasetLayoutError(f"expected {times_txt}, found nothing")
    times_s = np.loadtxt(times_txt, dtype=np.float64, ndmin=1)
    tr = read_calib_tr(seq_dir / "calib.txt")
    poses = velodyne_poses(read_poses(root / "poses" / f"{sequence}.txt"), tr)
    if frames.max() >= min(len(times_s), len(poses)):
        raise DatasetLayoutError(
            f"frame {frames.max()} has no time or pose: times.txt has {len(times_s)} rows, "
            f"poses {len(poses)}")
    t_ns = epoch_ns + np.round(times_s[frames] * 1e9).astype(np.int64)
    if np.any(np.diff(t_ns) <= 0):
        raise DatasetLayoutError(f"{times_txt}: times must increase")

    n_points = 0
    with LogWriter(out, overwrite=overwrite) as log:
        log.add_metadata("import", {
            "dataset": "kitti-odometry", "sequence": sequence, "source": str(root.resolve()),
            "lidar_topic": LIDAR_TOPIC, "frame_id": LIDAR_FRAME, "world_frame": WORLD_FRAME,
            "epoch_ns": epoch_ns,
            "poses": "world_from_velodyne = inv(Tr) @ P_i @ Tr; world = velodyne frame of frame 0",
        })
        log.write_ros2(TF_STATIC_TOPIC, "tf2_msgs/msg/TFMessage", {"transforms": [
            transform_stamped(int(t_ns[0]), LIDAR_FRAME, "cam0", invert(tr))]}, int(t_ns[0]))
        for path, frame, t in zip(bins, frames, t_ns):
            t = int(t)
            log.write_ros2(TF_TOPIC, "tf2_msgs/msg/TFMessage", {"transforms": [
                transform_stamped(t, WORLD_FRAME, LIDAR_FRAME, poses[frame])]}, t)
            pts = _read_sweep(path)
            n_points += len(pts)
            # Clouds get chunks of their own so pose lookups never decompress point data.
            log.flush_chunk()
            log.write_ros2(LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2",
                           pointcloud2(t, LIDAR_FRAME, pts), t)
            log.flush_chunk()
    return ImportSummary(
        path=Path(out), dataset="kitti-odometry", sweeps=len(bins), points=n_points,
        pose_messages=len(bins), start_ns=int(t_ns[0]), end_ns=int(t_ns[-1]),
        first_sweep_ns=int(t_ns[0]), last_sweep_ns=int(t_ns[-1]),
        topics=(LIDAR_TOPIC, TF_TOPIC, TF_STATIC_TOPIC),
        notes={"sequence": sequence, "epoch_ns": epoch_ns},
    )
