"""Decode the `/motion/*` channels of an annotated log back into (Sweep, MotionFrame) pairs.

The contract (DESIGN.md section 4; `workbench.annotate.outputs.MotionChannelWriter` writes it, and a
test decodes that writer's output):
- All messages of one sweep share one MCAP log time, and sweeps have increasing log times.
  Messages are grouped by log time; `t_ns` is the grids' `timestamp`.
- `/motion/velocity_grid`: `foxglove.Grid` in the sweep's sensor frame (`frame_id`). `pose` is
  the grid's (x_min_m, y_min_m) corner with identity orientation; `cell_size` = (cell_m, cell_m);
  `column_count` = W; H = len(data) / row_stride. Cell (row i, column j) is `workbench.grid`'s
  cell (i, j): row 0 at y_min_m, rows along +y, columns along +x. Float32 fields `vx`, `vy`,
  `speed` (m/s; `speed` is not needed to decode). Strides and field offsets are honoured.
- `/motion/dynamic_grid`: `foxglove.Grid`, same geometry, float32 field `p_dynamic`.
- `/motion/points` (optional): `foxglove.PointCloud`, identity pose, fields `x`, `y`, `z`, any
  input fields, float32 `vx`, `vy` and `dynamic` (any numeric type; non-zero = dynamic).
- `/motion/objects` (optional): `foxglove.SceneUpdate`, one `SceneEntity` per object with one
  cube (pose = centre + yaw quaternion, size = (length, width, height)) and one arrow whose +x
  axis points along the velocity (its position is not used); metadata `track_id` (int) and
  `speed_mps` (float). Velocity = speed_mps times the arrow's heading; metadata `vx_mps` and
  `vy_mps`, when present, are used instead. Deletions are ignored (each update is complete).
World poses are not in these channels: pass `world_from_sensor(t_ns)` (e.g. from the input
log's pose source, see `viz.view`); without it every sweep is at the world origin.
"""

from __future__ import annotations

import os
from typing import Callable, Iterator

import numpy as np

from readers.mcap_io import McapSource
from readers.sweep import Sweep
from workbench.errors import DecodeError
from workbench.frame import MotionFrame, MotionObject
from workbench.grid import GridConfig

__all__ = ["MOTION_TOPICS", "read_motion_frames", "decode_grid", "decode_cloud",
           "decode_objects"]

MOTION_TOPICS = {
    "velocity_grid": "/motion/velocity_grid",
    "dynamic_grid": "/motion/dynamic_grid",
    "points": "/motion/points",
    "objects": "/motion/objects",
}

# foxglove.PackedElementField.NumericType -> numpy dtype (little-endian, as foxglove specifies)
_NUMERIC = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}
_POINT_MOTION_FIELDS = ("vx", "vy", "dynamic")


def _ns(ts) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def _yaw(q) -> float:
    """Yaw of a foxglove.Quaternion; an all-zero quaternion (proto3 "unset") is identity."""
    if q.x == q.y == q.z == q.w == 0:
        return 0.0
    return float(np.arctan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z)))


def _packed(data: bytes, fields, stride: int, count: int, names: tuple[str, ...], what: str
            ) -> dict[str, np.ndarray]:
    """Zero-copy strided views of `names` in `count` packed elements of `stride` bytes."""
    by_name = {f.name: f for f in fields}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise DecodeError(f"{what}: expected fields {list(names)}, missing {missing}; it has "
                          f"{sorted(by_name)}")
    buf = np.frombuffer(data, dtype=np.uint8)
    out = {}
    for n in names:
        f = by_name[n]
        dt = np.dtype(_NUMERIC.get(f.type, "V0"))
        if dt.itemsize == 0 or f.offset + dt.itemsize > stride:
            raise DecodeError(f"{what}: field {n!r} has type {f.type} at offset {f.offset}, "
                              f"which does not fit a {stride}-byte element")
        out[n] = np.ndarray((count,), dtype=dt, buffer=buf, offset=f.offset, strides=(stride,))
    return out


def decode_grid(msg, names: tuple[str, ...], what: str) -> tuple[GridConfig, dict[str, np.ndarray]]:
    """foxglove.Grid -> (its GridConfig, {name: (H, W) float32}) in `workbench.grid` order."""
    W, cs, rs = int(msg.column_count), int(msg.cell_stride), int(msg.row_stride)
    if W <= 0 or cs <= 0 or rs < W * cs or len(msg.data) % rs:
        raise DecodeError(f"{what}: inconsistent Grid layout: column_count {W}, cell_stride {cs}, "
                          f"row_stride {rs}, {len(msg.data)} data bytes")
    H = len(msg.data) // rs
    if abs(_yaw(msg.pose.orientation)) > 1e-6 or msg.cell_size.x != msg.cell_size.y:
        raise DecodeError(f"{what}: expected an axis-aligned grid with square cells, got yaw "
                          f"{_yaw(msg.pose.orientation):.3g} rad, cell size "
                          f"({msg.cell_size.x}, {msg.cell_size.y})")
    cell = float(msg.cell_size.x)
    x0, y0 = float(msg.pose.position.x), float(msg.pose.position.y)
    try:
        grid = GridConfig(x0, x0 + W * cell, y0, y0 + H * cell, cell)
    except ValueError as e:
        raise DecodeError(f"{what}: {e}") from None
    # Each row is a run of W elements; rows may be padded to row_stride.
    rows = np.frombuffer(msg.data, dtype=np.uint8).reshape(H, rs)[:, : W * cs]
    flat = _packed(np.ascontiguousarray(rows).tobytes() if rs != W * cs else msg.data,
                   msg.fields, cs, H * W, names, what)
    return grid, {n: v.astype(np.float32).reshape(H, W) for n, v in flat.items()}


def decode_cloud(msg, what: str) -> tuple[np.ndarray, tuple[str, ...], np.ndarray, np.ndarray]:
    """foxglove.PointCloud -> ((N, C) float32 points, their field names from x, y, z,
    (N, 2) float32 vx, vy, (N,) bool dynamic)."""
    stride = int(msg.point_stride)
    if stride <= 0 or len(msg.data) % stride:
        raise DecodeError(f"{what}: {len(msg.data)} data bytes are not a multiple of the point "
                          f"stride {stride}")
    names = [f.name for f in msg.fields]
    rest = [n for n in names if n not in ("x", "y", "z") + _POINT_MOTION_FIELDS]
    point_names = ("x", "y", "z", *rest)
    cols = _packed(msg.data, msg.fields, stride, len(msg.data) // stride,
                   point_names + _POINT_MOTION_FIELDS, what)
    points = np.stack([cols[n].astype(np.float32) for n in point_names], axis=1)
    vxy = np.stack([cols["vx"], cols["vy"]], axis=1).astype(np.float32)
    return points, point_names, vxy, cols["dynamic"] != 0


def decode_objects(msg, what: str) -> list[MotionObject]:
    """foxglove.SceneUpdate -> one MotionObject per entity (see the module contract)."""
    objects = []
    for e in msg.entities:
        meta = {kv.key: kv.value for kv in e.metadata}
        if len(e.cubes) != 1 or "speed_mps" not in meta:
            raise DecodeError(f"{what}: entity {e.id!r}: expected one cube and metadata "
                              f"speed_mps, got {len(e.cubes)} cubes and keys {sorted(meta)}")
        try:
            speed = float(meta["speed_mps"])
            track = int(meta.get("track_id", "-1"))
            if "vx_mps" in meta and "vy_mps" in meta:
                vel = np.array([float(meta["vx_mps"]), float(meta["vy_mps"])])
            else:
                heading = _yaw(e.arrows[0].pose.orientation) if e.arrows else 0.0
                vel = speed * np.array([np.cos(heading), np.sin(heading)])
        except ValueError as err:
            raise DecodeError(f"{what}: entity {e.id!r}: bad metadata {meta}: {err}") from None
        cube = e.cubes[0]
        p = cube.pose.position
        objects.append(MotionObject(
            center_m=np.array([p.x, p.y, p.z]),
            size_m=np.array([cube.size.x, cube.size.y, cube.size.z]),
            yaw_rad=_yaw(cube.pose.orientation), velocity_mps=vel, track_id=track,
        ))
    return objects


def read_motion_frames(
    path: str | os.PathLike, *, world_from_sensor: Callable[[int], np.ndarray] | None = None,
    topics: dict[str, str] = MOTION_TOPICS,
) -> Iterator[tuple[Sweep, MotionFrame]]:
    """Stream (Sweep, MotionFrame) pairs from an annotated log, in log-time order.

    The Sweep holds the `/motion/points` cloud without its motion fields (empty when the log has
    no points channel). `MotionFrame.index` counts sweeps from 0. Raises `DecodeError` when a
    sweep lacks either grid or a message breaks the contract.
    """
    from foxglove_schemas_protobuf.Grid_pb2 import Grid
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    kinds = {topic: kind for kind, topic in topics.items()}
    classes = {"velocity_grid": Grid, "dynamic_grid": Grid, "points": PointCloud,
               "objects": SceneUpdate}
    source = McapSource(path)
    group: dict[str, tuple[int, object]] = {}
    group_time: int | None = None
    index = 0
    for schema, channel, message in source.iter_messages(list(kinds)):
        kind = kinds[channel.topic]
        if schema is None or schema.encoding != "protobuf" or \
                schema.name != classes[kind].DESCRIPTOR.full_name:
            raise DecodeError(f"{path}: {channel.topic}: expected protobuf "
                              f"{classes[kind].DESCRIPTOR.full_name}, got "
                              f"{schema.name if schema else None!r}")
        if group_time is not None and message.log_time != group_time:
            yield _assemble(path, group_time, group, index, world_from_sensor)
            index += 1
            group = {}
        group_time = message.log_time
        msg = classes[kind]()
        try:
            msg.ParseFromString(message.data)
        except Exception as e:  # protobuf raises its own DecodeError type
            raise DecodeError(f"{path}: {channel.topic} at log time {message.log_time}: {e}") \
                from None
        group[kind] = (message.log_time, msg)
    if group_time is not None:
        yield _assemble(path, group_time, group, index, world_from_sensor)


def _assemble(path, log_time: int, group: dict, index: int, world_from_sensor
              ) -> tuple[Sweep, MotionFrame]:
    where = f"{path}: sweep at log time {log_time}"
    if "velocity_grid" not in group or "dynamic_grid" not in group:
        raise DecodeError(f"{where}: expected both /motion/velocity_grid and "
                          f"/motion/dynamic_grid, found {sorted(group)}")
    vmsg = group["velocity_grid"][1]
    grid, v = decode_grid(vmsg, ("vx", "vy"), f"{where}: velocity_grid")
    dgrid, d = decode_grid(group["dynamic_grid"][1], ("p_dynamic",), f"{where}: dynamic_grid")
    if dgrid != grid:
        raise DecodeError(f"{where}: the dynamic grid {dgrid} differs from the velocity grid "
                          f"{grid}")
    t_ns = _ns(vmsg.timestamp)
    if "points" in group:
        points, fields, vxy, dyn = decode_cloud(group["points"][1], f"{where}: points")
    else:
        points, fields = np.zeros((0, 3), np.float32), ("x", "y", "z")
        vxy, dyn = np.zeros((0, 2), np.float32), np.zeros(0, bool)
    objects = decode_objects(group["objects"][1], f"{where}: objects") if "objects" in group \
        else []
    pose = np.eye(4) if world_from_sensor is None else np.asarray(world_from_sensor(t_ns),
                                                                   dtype=np.float64)
    sweep = Sweep(t_ns=t_ns, points=points, fields=fields, frame_id=vmsg.frame_id,
                  world_from_sensor=pose, topic="/motion/points", log_time_ns=int(log_time),
                  index=index)
    frame = MotionFrame(t_ns=t_ns, index=index, grid=grid,
                        velocity=np.stack([v["vx"], v["vy"]]), dynamic_prob=d["p_dynamic"],
                        point_velocity=vxy, point_dynamic=dyn, objects=objects,
                        world_from_sensor=pose, frame_id=vmsg.frame_id)
    return sweep, frame
