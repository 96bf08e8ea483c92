"""ROS 1 and rosbag2 logs for the readers' tests, written by the libraries' own writers: mcap's
`Writer` with `ros1msg` schemas, `rosbags.rosbag1.Writer` and `rosbags.rosbag2.Writer`, the
messages serialized by rosbags' type stores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer as McapWriter
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin, Writer as Bag2Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from readers.ros2_encode import pointcloud2
from readers.transforms import from_xyz_yaw, to_quat_xyzw

__all__ = ["FORMATS", "POSE_KINDS", "ROS1", "ROS2", "T0", "PERIOD_NS", "cloud_message",
           "ros1_payload", "split_bag", "write_log"]

ROS1 = get_typestore(Stores.ROS1_NOETIC)
# rosbags' Noetic store has no tf2_msgs: TFMessage is one line of tf2_msgs/msg/TFMessage.msg
ROS1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                 "tf2_msgs/msg/TFMessage"))
ROS2 = get_typestore(Stores.LATEST)
T0 = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
SPEED_MPS = 2.0
MOUNT = from_xyz_yaw(1.0, 0.0, 1.8, 0.0)  # base_link_from_lidar
# How a log is stored: ROS 1 MCAP, ROS 1 bag, rosbag2 folders (sqlite3, mcap), a lone .db3.
FORMATS = ("ros1-mcap", "ros1-bag", "rosbag2-sqlite3", "rosbag2-mcap", "rosbag2-db3")
POSE_KINDS = ("tf", "odometry", "pose_stamped")
PC2, TF = "sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage"
ODOM, POSE = "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped"


def _header(store, t_ns: int, frame_id: str, seq: int = 0):
    T = store.types
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    if "seq" in T["std_msgs/msg/Header"].__dataclass_fields__:  # ROS 1
        return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def cloud_message(store, msg: dict, seq: int = 0):
    """A rosbags PointCloud2 from a `readers.ros2_encode.pointcloud2` dict (any sizes)."""
    T = store.types
    h = msg["header"]
    t_ns = h["stamp"]["sec"] * 1_000_000_000 + h["stamp"]["nanosec"]
    return T[PC2](header=_header(store, t_ns, h["frame_id"], seq), height=msg["height"],
                  width=msg["width"],
                  fields=[T["sensor_msgs/msg/PointField"](**f) for f in msg["fields"]],
                  is_bigendian=msg["is_bigendian"], point_step=msg["point_step"],
                  row_step=msg["row_step"], data=np.frombuffer(msg["data"], np.uint8),
                  is_dense=msg["is_dense"])


def ros1_payload(msg: dict) -> bytes:
    """ROS 1 bytes of a PointCloud2 dict, serialized by rosbags."""
    return bytes(ROS1.serialize_ros1(cloud_message(ROS1, msg), PC2))


def _pose(store, pose: np.ndarray):
    T = store.types
    q, t = to_quat_xyzw(pose)
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=t[0], y=t[1], z=t[2]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def _tf(store, t_ns: int, parent: str, child: str, pose: np.ndarray):
    T = store.types
    p = _pose(store, pose)
    tr = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=p.position.x, y=p.position.y, z=p.position.z),
        rotation=p.orientation)
    stamped = T["geometry_msgs/msg/TransformStamped"](
        header=_header(store, t_ns, parent), child_frame_id=child, transform=tr)
    return T[TF](transforms=[stamped])


def _odometry(store, t_ns: int, pose: np.ndarray):
    T = store.types
    cov, zero = np.zeros(36), T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0)
    return T[ODOM](
        header=_header(store, t_ns, "odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(store, pose), covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=cov))


def _pose_stamped(store, t_ns: int, pose: np.ndarray):
    return store.types[POSE](header=_header(store, t_ns, "odom"), pose=_pose(store, pose))


def _events(store, pose_kind: str, cloud: np.ndarray, n_sweeps: int):
    """(log time, topic, type, message) in log-time order, and the true odom_from_lidar."""
    def odom_from_base(t_ns: int) -> np.ndarray:
        return from_xyz_yaw(SPEED_MPS * (t_ns - T0) / 1e9, 0.0, 0.0, 0.0)

    events = [(T0, "/tf_static", TF, _tf(store, T0, "base_link", "lidar", MOUNT))]
    for k in range(2 * n_sweeps + 3):  # poses at twice the sweep rate, past the last sweep
        t = T0 + k * PERIOD_NS // 2
        if pose_kind == "tf":
            events.append((t, "/tf", TF, _tf(store, t, "odom", "base_link", odom_from_base(t))))
        elif pose_kind == "odometry":
            events.append((t, "/odom", ODOM, _odometry(store, t, odom_from_base(t))))
        else:
            events.append((t, "/pose", POSE, _pose_stamped(store, t, odom_from_base(t))))
    truth = []
    for i in range(n_sweeps):
        t = T0 + i * PERIOD_NS + PERIOD_NS // 4
        msg = cloud_message(store, pointcloud2(t, "lidar", cloud), seq=i)
        events.append((t + 1000, "/lidar", PC2, msg))
        truth.append(odom_from_base(t) @ MOUNT)
    return sorted(events, key=lambda e: e[0]), truth


def write_log(folder: Path, fmt: str, *, pose_kind: str = "tf", cloud: np.ndarray,
              n_sweeps: int = 4) -> tuple[Path, list[np.ndarray]]:
    """A drive at SPEED_MPS in the storage `fmt` (one of FORMATS) under `folder`: /tf_static
    base_link -> lidar, ego poses by `pose_kind`, /lidar clouds. Returns (the path to give
    the workbench, the true odom_from_lidar of each sweep)."""
    ros1 = fmt.startswith("ros1")
    store = ROS1 if ros1 else ROS2
    events, truth = _events(store, pose_kind, cloud, n_sweeps)
    if fmt == "ros1-mcap":
        path = folder / "drive.mcap"
        with open(path, "wb") as f:
            w = McapWriter(f, compression=CompressionType.ZSTD)
            w.start(profile="ros1", library="tests")
            channels = {}
            for t, topic, typename, msg in events:
                if topic not in channels:
                    text, _ = ROS1.generate_msgdef(typename)
                    sid = w.register_schema(typename.replace("/msg/", "/"), "ros1msg",
                                            text.encode())
                    channels[topic] = w.register_channel(topic, "ros1", sid)
                w.add_message(channels[topic], t, bytes(ROS1.serialize_ros1(msg, typename)), t)
            w.finish()
        return path, truth
    if fmt == "ros1-bag":
        path = folder / "drive.bag"
        writer = Bag1Writer(path)
        writer.set_compression(Bag1Writer.CompressionFormat.LZ4)
        with writer as w:
            conns = {}
            for t, topic, typename, msg in events:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, typename, typestore=ROS1,
                                                    latching=1 if topic == "/tf_static" else None)
                w.write(conns[topic], t, ROS1.serialize_ros1(msg, typename))
        return path, truth
    bag = folder / "drive"
    plugin = StoragePlugin.MCAP if fmt == "rosbag2-mcap" else StoragePlugin.SQLITE3
    with Bag2Writer(bag, version=9, storage_plugin=plugin) as w:
        conns = {}
        for t, topic, typename, msg in events:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typename, typestore=ROS2)
            w.write(conns[topic], t, ROS2.serialize_cdr(msg, typename))
    if fmt == "rosbag2-db3":  # a storage file on its own, without its folder's metadata.yaml
        (bag / "metadata.yaml").unlink()
        return bag / "drive.db3", truth
    return bag, truth


def split_bag(bag: Path, at_ns: int) -> list[Path]:
    """Split a one-file rosbag2 sqlite3 folder in two at `at_ns`, as `ros2 bag record
    --max-bag-size` leaves a long recording: `<name>_0.db3` holds the messages before it,
    `<name>_1.db3` the rest, and metadata.yaml lists both."""
    import shutil
    import sqlite3

    from ruamel.yaml import YAML  # rosbags' own YAML library

    (single,) = bag.glob("*.db3")
    parts = [bag / f"{bag.name}_{i}.db3" for i in range(2)]
    for i, part in enumerate(parts):
        shutil.copyfile(single, part)
        with sqlite3.connect(part) as db:
            db.execute("DELETE FROM messages WHERE timestamp " + (">= ?" if i == 0 else "< ?"),
                       (at_ns,))
        db.close()
    single.unlink()
    meta_path = bag / "metadata.yaml"
    yaml = YAML(typ="safe")
    meta = yaml.load(meta_path.read_text())
    info = meta["rosbag2_bagfile_information"]
    info["relative_file_paths"] = [p.name for p in parts]
    info["files"] = [dict(info["files"][0], path=p.name) for p in parts]
    with open(meta_path, "w") as f:
        yaml.dump(meta, f)
    return parts
