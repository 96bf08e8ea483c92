"""Small builders for the readers' tests: structured clouds, CDR payloads and driving logs."""

from __future__ import annotations

import io

import numpy as np
from mcap_ros2._cdr import CdrWriter, EncapsulationKind

from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import from_xyz_yaw
from readers.writer import Compression, LogWriter

__all__ = ["PC2", "TF", "cloud_dtype", "encode_pc2", "ring_cloud", "write_drive"]

PC2 = "sensor_msgs/msg/PointCloud2"
TF = "tf2_msgs/msg/TFMessage"


def cloud_dtype(fields: list[tuple[str, str, int]], itemsize: int) -> np.dtype:
    """[(name, numpy format, offset)] -> structured dtype of `itemsize` bytes."""
    names, formats, offsets = zip(*fields)
    return np.dtype({"names": list(names), "formats": list(formats), "offsets": list(offsets),
                     "itemsize": itemsize})


def encode_pc2(msg: dict, *, big_endian_cdr: bool = False) -> bytes:
    """CDR bytes of a PointCloud2 dict, with any (even inconsistent) sizes."""
    buf = io.BytesIO()
    w = CdrWriter(buf, EncapsulationKind.CDR_BE if big_endian_cdr else EncapsulationKind.CDR_LE)
    w.write_int32(msg["header"]["stamp"]["sec"])
    w.write_uint32(msg["header"]["stamp"]["nanosec"])
    w.write_string(msg["header"]["frame_id"])
    w.write_uint32(msg["height"])
    w.write_uint32(msg["width"])
    w.write_uint32(len(msg["fields"]))
    for f in msg["fields"]:
        w.write_string(f["name"])
        w.write_uint32(f["offset"])
        w.write_uint8(f["datatype"])
        w.write_uint32(f["count"])
    w.write_boolean(msg["is_bigendian"])
    w.write_uint32(msg["point_step"])
    w.write_uint32(msg["row_step"])
    w.write_uint32(len(msg["data"]))
    w.write_bytes(msg["data"])
    w.write_boolean(msg["is_dense"])
    return buf.getvalue()


def ring_cloud(n: int = 64, radius: float = 10.0, *, with_time_ns: int | None = None) -> np.ndarray:
    """x, y, z, intensity (float32) [+ t uint32 ns spread over `with_time_ns`] on a circle."""
    fields = [("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 12)]
    if with_time_ns is not None:
        fields.append(("t", "<u4", 16))
    a = np.zeros(n, cloud_dtype(fields, 20 if with_time_ns is not None else 16))
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    a["x"], a["y"], a["z"] = radius * np.cos(ang), radius * np.sin(ang), 0.5
    a["intensity"] = np.arange(n)
    if with_time_ns is not None:
        a["t"] = np.linspace(0, with_time_ns, n, endpoint=False).astype(np.uint32)
    return a


def write_drive(path, *, n_sweeps: int = 5, period_ns: int = 100_000_000,
                t0_ns: int = 1_700_000_000_000_000_000, speed: float = 10.0,
                yaw_rate: float = 0.0, mount=None, tf_per_sweep: int = 2, cloud=None,
                lidar_topic: str = "/lidar", lidar_frame: str = "lidar",
                compression: Compression = Compression.NONE, extra=None,
                map_from_odom=None) -> list[np.ndarray]:
    """A log driving at `speed` m/s, turning at `yaw_rate` rad/s: /tf map -> odom (identity,
    once) and odom -> base_link, /tf_static base_link -> lidar (`mount`), and clouds. Returns
    the true map_from_lidar of each sweep. `extra(writer)` may add channels."""
    mount = from_xyz_yaw(1.0, 0.0, 1.8, 0.0) if mount is None else mount
    cloud = ring_cloud() if cloud is None else cloud

    def base_pose(t_ns: int) -> np.ndarray:
        s = (t_ns - t0_ns) / 1e9
        yaw = yaw_rate * s
        if yaw_rate:
            x, y = speed / yaw_rate * np.sin(yaw), speed / yaw_rate * (1 - np.cos(yaw))
        else:
            x, y = speed * s, 0.0
        return from_xyz_yaw(x, y, 0.0, yaw)

    truth, events = [], []  # (log_time, topic, message), written in log-time order
    step = period_ns // tf_per_sweep
    for k in range((n_sweeps + 1) * tf_per_sweep + 1):
        t = t0_ns + k * step
        events.append((t, "/tf", {"transforms": [
            transform_stamped(t, "odom", "base_link", base_pose(t))]}))
    for i in range(n_sweeps):
        t = t0_ns + i * period_ns + period_ns // 3
        events.append((t + 1000, lidar_topic, pointcloud2(t, lidar_frame, cloud)))
        truth.append((np.eye(4) if map_from_odom is None else map_from_odom)
                     @ base_pose(t) @ mount)
    with LogWriter(path, compression=compression) as w:
        w.write_ros2("/tf_static", TF, {"transforms": [
            transform_stamped(t0_ns, "base_link", lidar_frame, mount)]}, t0_ns)
        w.write_ros2("/tf", TF, {"transforms": [
            transform_stamped(t0_ns, "map", "odom",
                              np.eye(4) if map_from_odom is None else map_from_odom)]}, t0_ns)
        for t, topic, msg in sorted(events, key=lambda e: e[0]):
            w.write_ros2(topic, PC2 if topic == lidar_topic else TF, msg, t)
        if extra is not None:
            extra(w)
    return truth
