"""Build ROS 2 message dicts (for `LogWriter.write_ros2`) from numpy arrays and 4x4 poses."""

from __future__ import annotations

import numpy as np

from readers.transforms import to_quat_xyzw

__all__ = ["POINTFIELD_DATATYPES", "header", "pointcloud2", "transform_stamped"]

# sensor_msgs/PointField datatype codes.
POINTFIELD_DATATYPES = {
    np.dtype(np.int8): 1, np.dtype(np.uint8): 2, np.dtype(np.int16): 3, np.dtype(np.uint16): 4,
    np.dtype(np.int32): 5, np.dtype(np.uint32): 6, np.dtype(np.float32): 7,
    np.dtype(np.float64): 8,
}


def header(t_ns: int, frame_id: str) -> dict:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}


def pointcloud2(t_ns: int, frame_id: str, points: np.ndarray, *, height: int = 1,
                is_dense: bool = True) -> dict:
    """PointCloud2 dict from a structured array (little-endian fields, any layout/padding)."""
    assert points.dtype.names, "pass a structured array"
    dtype = points.dtype
    fields = []
    for name in dtype.names:
        fdt, offset = dtype.fields[name][:2]
        base = fdt.base.newbyteorder("=") if fdt.base.byteorder in "<>" else fdt.base
        count = int(np.prod(fdt.shape)) if fdt.shape else 1
        fields.append({"name": name, "offset": offset, "datatype": POINTFIELD_DATATYPES[np.dtype(base)],
                       "count": count})
    n = points.size
    width = n // height
    return {
        "header": header(t_ns, frame_id),
        "height": height,
        "width": width,
        "fields": fields,
        "is_bigendian": dtype.fields[dtype.names[0]][0].byteorder == ">",
        "point_step": dtype.itemsize,
        "row_step": dtype.itemsize * width,
        "data": np.ascontiguousarray(points).tobytes(),
        "is_dense": is_dense,
    }


def transform_stamped(t_ns: int, parent: str, child: str, parent_from_child: np.ndarray) -> dict:
    q, t = to_quat_xyzw(parent_from_child)
    return {
        "header": header(t_ns, parent),
        "child_frame_id": child,
        "transform": {
            "translation": {"x": t[0], "y": t[1], "z": t[2]},
            "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
        },
    }
