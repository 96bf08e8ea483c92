"""`foxglove.PointCloud` (protobuf), decoded with a numpy structured view over `data`.

Layout: `fields` are packed elements (name, byte offset, numeric type) inside `point_stride`-byte
points, little-endian; `len(data)` must be a multiple of `point_stride`.

Pose convention: `pose` is the pose of the cloud's own origin in `frame_id` (`frame_from_cloud`).
The points are left in the cloud's coordinates (the sensor's, for a driver that sets the pose to
the mount, or for a log that publishes clouds in a world frame with the sensor pose in `pose`);
the log reader then sets `Sweep.frame_id = frame_id` (the frame the log names),
`Sweep.world_from_sensor = world_from_<frame_id> @ frame_from_cloud`, and keeps the pose in
`Sweep.meta["frame_from_cloud"]`. An unset pose, or one with an all-zero quaternion (the proto3
default), is identity.
"""

from __future__ import annotations

import numpy as np

from readers.cloud import DecodedCloud, packed_dtype, points_from_structured
from readers.pointcloud2 import MAX_POINT_STEP, MAX_POINTS
from readers.posetrack import matrices_from_quat, normalise_quats
from workbench.errors import DecodeError

__all__ = ["FoxglovePointCloudDecoder", "decode_foxglove_pointcloud"]

# foxglove.PackedElementField.NumericType -> numpy (little-endian)
_NUMERIC = {1: "<u1", 2: "<i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}


def _dtype(fields, stride: int) -> np.dtype:
    packed = []
    for f in fields:
        code = _NUMERIC.get(f.type)
        if code is None:
            raise DecodeError(f"foxglove.PointCloud field {f.name!r}: numeric type {f.type}; "
                              f"expected 1..8 (UINT8..FLOAT64)")
        packed.append((f.name, code, f.offset))
    return packed_dtype("foxglove.PointCloud", packed, stride, "point_stride")


def _pose(msg) -> np.ndarray | None:
    if not msg.HasField("pose"):
        return None
    p, o = msg.pose.position, msg.pose.orientation
    q = np.array([o.x, o.y, o.z, o.w])
    if not q.any():
        q[3] = 1.0  # unset quaternion
    t = np.array([p.x, p.y, p.z])
    if np.array_equal(q, [0, 0, 0, 1]) and not t.any():
        return None
    return matrices_from_quat(normalise_quats(q, what="foxglove.PointCloud pose"), t)


def decode_foxglove_pointcloud(data) -> DecodedCloud:
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    try:
        msg = PointCloud.FromString(bytes(data) if isinstance(data, memoryview) else data)
    except Exception as e:  # protobuf's DecodeError, from deep inside the runtime
        raise DecodeError(f"foxglove.PointCloud: cannot parse the protobuf message: {e}") from e
    stride, payload = msg.point_stride, msg.data
    if stride == 0 or stride > MAX_POINT_STEP:
        raise DecodeError(f"foxglove.PointCloud: point_stride {stride}; expected "
                          f"1..{MAX_POINT_STEP}")
    if len(payload) % stride:
        raise DecodeError(f"foxglove.PointCloud: data has {len(payload)} bytes, not a multiple of "
                          f"point_stride {stride}")
    n = len(payload) // stride
    if n > MAX_POINTS:
        raise DecodeError(f"foxglove.PointCloud: {n} points; expected at most {MAX_POINTS}")
    view = np.frombuffer(payload, dtype=_dtype(msg.fields, stride), count=n)
    t_ns = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos
    points, fields, dropped = points_from_structured(view, t_ns, what="foxglove.PointCloud")
    return DecodedCloud(t_ns=t_ns, frame_id=msg.frame_id, points=points, fields=fields,
                        frame_from_cloud=_pose(msg), dropped=dropped)


class FoxglovePointCloudDecoder:
    """`CloudDecoder` for foxglove.PointCloud (protobuf)."""

    schema_encoding = "protobuf"
    schema_names = ("foxglove.PointCloud",)

    def decode(self, data) -> DecodedCloud:
        return decode_foxglove_pointcloud(data)
