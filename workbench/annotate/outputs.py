"""Encoders for the new channels of an annotated log (the contract of DESIGN.md §4).

Foxglove protobuf (default, whatever the input's encoding):
- `/motion/velocity_grid`: `foxglove.Grid`, float32 fields vx, vy, speed (m/s), sensor frame.
  The grid's `pose` is the corner of cell (0, 0); columns run along x and rows along y, which is
  `workbench.grid`'s own layout, so the tensor is written as is, row-major.
- `/motion/dynamic_grid`: `foxglove.Grid`, float32 field p_dynamic.
- `/motion/points`: `foxglove.PointCloud`, the input points (sweep order, NaN/zero rows dropped)
  plus float32 vx, vy and uint8 dynamic.
- `/motion/objects`: `foxglove.SceneUpdate`: per object an entity `track/<id>` with a cube, a
  velocity arrow (length = speed * 1 s) and metadata track_id, speed_mps, vx_mps, vy_mps;
  previous entities are removed with a deletion of type ALL first.
What the grids and points hold (`workbench.objects.published_grids`): the model's velocity,
masked by its binarised segmentation, with cells that hold only road returns (no point 0.1 m above
the local ground) static; a sweep the model saw without an earlier one in its state (a log's
first sweep, the first after a reset) is all static and has no objects.
ROS 2 (`--encoding ros2`), for replay with ROS tools:
- velocity grid: `sensor_msgs/PointCloud2` organised as the grid (height H, width W) with
  float32 x, y (cell centres), vx, vy, speed: RViz shows it as a cloud, and no float grid
  type exists in common ROS messages.
- dynamic grid: `nav_msgs/OccupancyGrid`, p_dynamic as int8 0..100 (RViz's map display); row
  i, column j is `workbench.grid`'s cell (i, j), origin at the grid's (x_min_m, y_min_m) corner.
- points: `sensor_msgs/PointCloud2` with the input fields plus vx, vy (float32), dynamic (uint8).
- objects: `visualization_msgs/MarkerArray`: DELETEALL, then a CUBE, an ARROW and a TEXT per object.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from mcap_ros2._dynamic import serialize_dynamic

from readers import Sweep
from readers.ros2_encode import header, pointcloud2
from readers.ros2_msgdefs import msgdef
from readers.writer import LogWriter
from workbench.frame import MotionFrame
from workbench.grid import cell_centers

__all__ = ["Encoding", "OutputTopics", "MotionChannelWriter"]


class Encoding(enum.Enum):
    FOXGLOVE = "foxglove"
    ROS2 = "ros2"


@dataclass(frozen=True)
class OutputTopics:
    velocity_grid: str = "/motion/velocity_grid"
    dynamic_grid: str = "/motion/dynamic_grid"
    points: str = "/motion/points"
    objects: str = "/motion/objects"


def _set_time(ts, t_ns: int) -> None:
    ts.seconds, ts.nanos = divmod(int(t_ns), 1_000_000_000)


def _yaw_quat_xyzw(yaw_rad: float) -> tuple[float, float, float, float]:
    # A rotation about +z only: xyzw = (0, 0, sin(yaw/2), cos(yaw/2)); no matrix round trip
    # (scipy's from_matrix costs ~0.1 ms, three times per object per frame).
    return 0.0, 0.0, float(np.sin(yaw_rad / 2)), float(np.cos(yaw_rad / 2))


def _set_pose(pose, x: float, y: float, z: float, yaw_rad: float) -> None:
    pose.position.x, pose.position.y, pose.position.z = float(x), float(y), float(z)
    (pose.orientation.x, pose.orientation.y, pose.orientation.z,
     pose.orientation.w) = _yaw_quat_xyzw(yaw_rad)


def _pose_dict(x: float, y: float, z: float, yaw_rad: float) -> dict:
    """geometry_msgs/Pose as a dict for mcap_ros2."""
    return {"position": {"x": float(x), "y": float(y), "z": float(z)},
            "orientation": dict(zip("xyzw", _yaw_quat_xyzw(yaw_rad)))}


def _packed(name: str, offset: int, dtype: int) -> PackedElementField:
    return PackedElementField(name=name, offset=offset, type=dtype)


_OCCUPANCY = "nav_msgs/msg/OccupancyGrid"
_F32 = PackedElementField.FLOAT32
_U8 = PackedElementField.UINT8


def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _with_data(msg, data: np.ndarray) -> tuple:
    """`msg` serialised with its bytes field `data` set to the array's buffer, as message parts
    for `LogWriter.write_raw` (the array is not copied here: it is copied once, into the chunk).
    protobuf writes fields in field-number order and `data` is the highest-numbered field of
    foxglove.Grid and foxglove.PointCloud, so the parts are exactly `SerializeToString()` of
    the message with `data` set; length-delimited field: tag (number << 3 | 2), varint size."""
    field = msg.DESCRIPTOR.fields_by_name["data"]
    assert field.number == max(f.number for f in msg.DESCRIPTOR.fields) and not msg.data
    data = np.ascontiguousarray(data)
    if data.nbytes == 0:  # proto3 leaves an empty bytes field out
        return (msg.SerializeToString(),)
    return msg.SerializeToString(), _varint(field.number << 3 | 2) + _varint(data.nbytes), data


def _grid_msg(frame: MotionFrame, names: list[str]) -> Grid:
    """foxglove.Grid (without its data) of float32 fields `names`, interleaved per cell: the
    data is an (H, W, K) <f4 array, row-major (`workbench.grid`'s own layout)."""
    K, (H, W), g = len(names), frame.grid.shape, frame.grid
    msg = Grid(frame_id=frame.frame_id, column_count=W, row_stride=W * 4 * K, cell_stride=4 * K)
    _set_time(msg.timestamp, frame.t_ns)
    _set_pose(msg.pose, g.x_min_m, g.y_min_m, 0.0, 0.0)
    msg.cell_size.x = msg.cell_size.y = g.cell_m
    msg.fields.extend(_packed(n, 4 * k, _F32) for k, n in enumerate(names))
    return msg


def _point_records(sweep: Sweep, frame: MotionFrame) -> np.ndarray:
    names = list(sweep.fields) + ["vx", "vy"]
    dt = np.dtype([(n, "<f4") for n in names] + [("dynamic", "u1")])
    rec = np.empty(len(sweep), dtype=dt)
    points, velocity = sweep.points, frame.point_velocity
    c = len(sweep.fields)
    if (points.dtype == "<f4" and points.flags.c_contiguous and velocity.dtype == "<f4"
            and velocity.flags.c_contiguous):
        # Each point's input columns and its velocity are one run of bytes in both arrays, so
        # they are copied as such (3 copies of whole rows, ~3x faster than 9 strided columns).
        rows = rec.view(np.dtype({"names": ["points", "velocity", "dynamic"],
                                  "formats": [f"V{4 * c}", "V8", "u1"],
                                  "offsets": [0, 4 * c, 4 * c + 8], "itemsize": dt.itemsize}))
        rows["points"] = points.view(f"V{4 * c}").reshape(-1)
        rows["velocity"] = velocity.view("V8").reshape(-1)
        rows["dynamic"] = frame.point_dynamic
        return rec
    for k, n in enumerate(sweep.fields):
        rec[n] = points[:, k]
    rec["vx"] = velocity[:, 0]
    rec["vy"] = velocity[:, 1]
    rec["dynamic"] = frame.point_dynamic
    return rec


class MotionChannelWriter:
    """Writes one frame's four motion channels through a `LogWriter`."""

    def __init__(self, writer: LogWriter, encoding: Encoding = Encoding.FOXGLOVE,
                 topics: OutputTopics = OutputTopics()) -> None:
        self.w = writer
        self.encoding = encoding
        self.topics = topics
        self._occupancy_encoder = None

    def write(self, sweep: Sweep, frame: MotionFrame) -> None:
        if self.encoding is Encoding.FOXGLOVE:
            self._write_foxglove(sweep, frame)
        else:
            self._write_ros2(sweep, frame)

    # -- foxglove ----------------------------------------------------------------------------
    def _write_foxglove(self, sweep: Sweep, frame: MotionFrame) -> None:
        t = frame.t_ns
        vx, vy = frame.velocity
        cells = np.empty((*vx.shape, 3), "<f4")  # (H, W, 3): the grid's interleaved layout
        cells[..., 0], cells[..., 1] = vx, vy
        np.hypot(vx, vy, out=cells[..., 2])
        self._write_large(self.topics.velocity_grid, _grid_msg(frame, ["vx", "vy", "speed"]),
                          cells, t)
        self._write_large(self.topics.dynamic_grid, _grid_msg(frame, ["p_dynamic"]),
                          np.asarray(frame.dynamic_prob, "<f4"), t)
        rec = _point_records(sweep, frame)
        cloud = PointCloud(frame_id=frame.frame_id, point_stride=rec.dtype.itemsize)
        _set_time(cloud.timestamp, t)
        cloud.pose.orientation.w = 1.0
        cloud.fields.extend(_packed(n, rec.dtype.fields[n][1], _U8 if n == "dynamic" else _F32)
                            for n in rec.dtype.names)
        self._write_large(self.topics.points, cloud, rec, t)
        self.w.write_protobuf(self.topics.objects, self._scene(frame), t)

    def _write_large(self, topic: str, msg, data: np.ndarray, t_ns: int) -> None:
        self.w.write_raw(self.w.protobuf_channel(topic, type(msg)), _with_data(msg, data), t_ns)

    def _scene(self, frame: MotionFrame) -> SceneUpdate:
        up = SceneUpdate()
        d = up.deletions.add(type=SceneEntityDeletion.ALL)
        _set_time(d.timestamp, frame.t_ns)
        for obj in frame.objects:
            e = up.entities.add(frame_id=frame.frame_id, id=f"track/{obj.track_id}")
            _set_time(e.timestamp, frame.t_ns)
            cx, cy, cz = (float(v) for v in obj.center_m)
            cube = e.cubes.add()
            _set_pose(cube.pose, cx, cy, cz, obj.yaw_rad)
            cube.size.x, cube.size.y, cube.size.z = (float(v) for v in obj.size_m)
            cube.color.r, cube.color.g, cube.color.b, cube.color.a = 1.0, 0.5, 0.0, 0.4
            speed = obj.speed_mps
            arrow = e.arrows.add(shaft_length=max(speed, 1e-3), shaft_diameter=0.1,
                                 head_length=0.4, head_diameter=0.3)
            heading = float(np.arctan2(obj.velocity_mps[1], obj.velocity_mps[0]))
            _set_pose(arrow.pose, cx, cy, cz + obj.size_m[2] / 2, heading)
            arrow.color.r, arrow.color.g, arrow.color.b, arrow.color.a = 1.0, 1.0, 0.0, 1.0
            for k, v in (("track_id", obj.track_id), ("speed_mps", f"{speed:.3f}"),
                         ("vx_mps", f"{obj.velocity_mps[0]:.3f}"),
                         ("vy_mps", f"{obj.velocity_mps[1]:.3f}")):
                e.metadata.add(key=k, value=str(v))
        return up

    # -- ROS 2 -------------------------------------------------------------------------------
    def _write_ros2(self, sweep: Sweep, frame: MotionFrame) -> None:
        t, fid, g = frame.t_ns, frame.frame_id, frame.grid
        H, W = g.shape
        centres = cell_centers(g).astype(np.float32)
        cells = np.empty((H, W), dtype=[(n, "<f4") for n in ("x", "y", "vx", "vy", "speed")])
        cells["x"], cells["y"] = centres[..., 0], centres[..., 1]
        cells["vx"], cells["vy"] = frame.velocity[0], frame.velocity[1]
        cells["speed"] = np.hypot(frame.velocity[0], frame.velocity[1])
        self.w.write_ros2(self.topics.velocity_grid, "sensor_msgs/msg/PointCloud2",
                          pointcloud2(t, fid, cells.reshape(-1), height=H), t)
        occ = np.clip(np.rint(frame.dynamic_prob * 100), 0, 100).astype(np.int8)
        self.w.write_raw(self.w.ros2_channel(self.topics.dynamic_grid, _OCCUPANCY),
                         self._occupancy_cdr({
                             "header": header(t, fid),
                             "info": {"map_load_time": header(t, fid)["stamp"],
                                      "resolution": g.cell_m, "width": W, "height": H,
                                      "origin": _pose_dict(g.x_min_m, g.y_min_m, 0.0, 0.0)},
                         }, occ), t)
        self.w.write_ros2(self.topics.points, "sensor_msgs/msg/PointCloud2",
                          pointcloud2(t, fid, _point_records(sweep, frame)), t)
        self.w.write_ros2(self.topics.objects, "visualization_msgs/msg/MarkerArray",
                          {"markers": self._markers(frame)}, t)

    def _occupancy_cdr(self, msg: dict, occ: np.ndarray) -> bytes:
        """CDR of an OccupancyGrid. mcap_ros2 writes an int8[] one Python call per cell (~0.3 s
        for 400 x 400), so the message is encoded with empty `data` and the cells appended: `data`
        is the last field, and a CDR int8[] is a uint32 count (4-aligned, which the empty
        array's count already is) followed by the raw bytes."""
        if self._occupancy_encoder is None:
            self._occupancy_encoder = serialize_dynamic(_OCCUPANCY, msgdef(_OCCUPANCY))[_OCCUPANCY]
        head = self._occupancy_encoder({**msg, "data": []})
        assert head[1] == 1 and head[-4:] == b"\0\0\0\0"  # little-endian CDR, empty count last
        return head[:-4] + struct.pack("<I", occ.size) + occ.tobytes()

    def _markers(self, frame: MotionFrame) -> list[dict]:
        t, fid = frame.t_ns, frame.frame_id

        def marker(mid: int, mtype: int, pose: dict, scale, color, text="", action=0):
            return {
                "header": header(t, fid), "ns": "motion", "id": mid, "type": mtype,
                "action": action, "pose": pose,
                "scale": dict(zip("xyz", map(float, scale))),
                "color": dict(zip("rgba", color)), "lifetime": {"sec": 0, "nanosec": 0},
                "frame_locked": False, "points": [], "colors": [], "texture_resource": "",
                "texture_format": "", "texture": b"", "mesh_resource": "",
                "mesh_use_embedded_materials": False, "text": text,
            }

        out = [marker(0, 1, _pose_dict(0, 0, 0, 0), (0, 0, 0), (0, 0, 0, 0), action=3)]  # DELETEALL
        for obj in frame.objects:
            cx, cy, cz = (float(v) for v in obj.center_m)
            base = 3 * max(obj.track_id, 0)
            speed = obj.speed_mps
            heading = float(np.arctan2(obj.velocity_mps[1], obj.velocity_mps[0]))
            out.append(marker(base + 1, 1, _pose_dict(cx, cy, cz, obj.yaw_rad), obj.size_m,
                              (1.0, 0.5, 0.0, 0.4)))
            out.append(marker(base + 2, 0, _pose_dict(cx, cy, cz + obj.size_m[2] / 2, heading),
                              (max(speed, 1e-3), 0.1, 0.1), (1.0, 1.0, 0.0, 1.0)))
            out.append(marker(base + 3, 9, _pose_dict(cx, cy, cz + obj.size_m[2], 0.0),
                              (0, 0, 0.5), (1.0, 1.0, 1.0, 1.0),
                              text=f"#{obj.track_id} {speed:.1f} m/s"))
        return out
