"""ROS 2 `sensor_msgs/msg/PointCloud2`, decoded zero-copy.

The CDR payload is parsed here, not by `mcap_ros2`: its generic decoder copies `data` into a new
bytes object, while this parser only reads the fixed header (a few dozen bytes) and lays a numpy
structured view over `data` where it lies in the message buffer. The points are then read once,
block by block and column by column, into the (N, C) float32 output
(`readers.cloud.points_from_structured`).

CDR layout (XCDR1, plain CDR; alignment counted from the end of the 4-byte encapsulation header):
  encapsulation (2 bytes kind: 0x0000 big-endian, 0x0001 little-endian; 2 bytes options)
  header.stamp.sec int32, header.stamp.nanosec uint32, header.frame_id string
  height uint32, width uint32
  fields sequence<PointField{string name, uint32 offset, uint8 datatype, uint32 count}>
  is_bigendian bool, point_step uint32, row_step uint32, data sequence<uint8>, is_dense bool
A string is uint32 length (counting the NUL) then bytes; a sequence is uint32 count then items.
`is_bigendian` (the points' byte order) is independent of the CDR encapsulation's.

ROS 1 layout (`ros1` message encoding, `ros1msg` schema `sensor_msgs/PointCloud2`): the same
fields, little-endian, packed (no encapsulation, no alignment), and a header that starts with
`seq` uint32 and a `time` stamp of uint32 secs, uint32 nsecs; strings carry no NUL. Only this
header differs: `parse_pointcloud2_ros1` reads it, and the payload goes through the same view
and decode as ROS 2's.

Checks (each a `DecodeError` naming what was expected and what came): a truncated header,
width*height > 10M points, point_step > 4096 bytes, a field outside point_step, an unknown
datatype, row_step < width*point_step, len(data) != height*row_step, no x/y/z.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass

import numpy as np

from readers.cloud import DecodedCloud, packed_dtype, points_from_structured
from workbench.errors import DecodeError

__all__ = [
    "MAX_POINTS",
    "MAX_POINT_STEP",
    "PointCloud2Decoder",
    "PointCloud2Header",
    "PointCloud2Ros1Decoder",
    "PointField",
    "decode_pointcloud2",
    "decode_pointcloud2_ros1",
    "parse_pointcloud2",
    "parse_pointcloud2_ros1",
    "structured_view",
]

MAX_POINTS = 10_000_000
MAX_POINT_STEP = 4096
_MAX_FIELDS = 1024

# sensor_msgs/PointField datatype -> numpy type code (byte order added later).
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

_U32 = {"<": struct.Struct("<I").unpack_from, ">": struct.Struct(">I").unpack_from}
_STAMP = {"<": struct.Struct("<iI").unpack_from, ">": struct.Struct(">iI").unpack_from}
_HW = {"<": struct.Struct("<II").unpack_from, ">": struct.Struct(">II").unpack_from}
_ROS1_HEAD = struct.Struct("<III").unpack_from  # header.seq, stamp.secs, stamp.nsecs
_ROS1_DIMS = struct.Struct("<III").unpack_from
_ROS1_FIELD = struct.Struct("<IBI").unpack_from  # offset, datatype, count (packed: 9 bytes)


@dataclass(frozen=True)
class PointField:
    name: str
    offset: int
    datatype: int
    count: int


@dataclass(frozen=True)
class PointCloud2Header:
    """Everything in a PointCloud2 but the points; `data_offset`/`data_size` locate `data` in
    the message buffer."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    fields: tuple[PointField, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    is_dense: bool
    data_offset: int
    data_size: int


def parse_pointcloud2(buf) -> PointCloud2Header:
    """Parse the CDR header of a PointCloud2 payload (bytes or memoryview)."""
    n = len(buf)
    if n < 4 or buf[0] != 0 or buf[1] not in (0, 1):
        kind = bytes(buf[:2]).hex() if n >= 2 else "<none>"
        raise DecodeError(f"PointCloud2: expected a plain CDR encapsulation (0000 or 0001), "
                          f"found {kind} in a {n}-byte message")
    e = "<" if buf[1] == 1 else ">"
    u32 = _U32[e]
    pos = 4

    def align4(p: int) -> int:
        return 4 + ((p - 4 + 3) & ~3)

    def string(p: int) -> tuple[str, int]:
        (length,) = u32(buf, align4(p))
        p = align4(p) + 4
        if length > n - p:
            raise DecodeError(f"PointCloud2: string of {length} bytes at offset {p} runs past "
                              f"the {n}-byte message")
        return bytes(buf[p:p + length]).rstrip(b"\0").decode("utf-8", "replace"), p + length

    try:
        sec, nsec = _STAMP[e](buf, pos)
        frame_id, pos = string(pos + 8)
        pos = align4(pos)
        height, width = _HW[e](buf, pos)
        (nfields,) = u32(buf, pos + 8)
        pos += 12
        if nfields > _MAX_FIELDS:
            raise DecodeError(f"PointCloud2: {nfields} fields; expected at most {_MAX_FIELDS}")
        fields = []
        for _ in range(nfields):
            name, pos = string(pos)
            pos = align4(pos)
            (offset,) = u32(buf, pos)
            datatype = buf[pos + 4]
            pos = align4(pos + 5)
            (count,) = u32(buf, pos)
            pos += 4
            fields.append(PointField(name, offset, datatype, count))
        is_bigendian = buf[pos] != 0
        pos = align4(pos + 1)
        point_step, row_step, data_size = struct.unpack_from(e + "III", buf, pos)
        pos += 12
        if data_size > n - pos:
            raise DecodeError(f"PointCloud2: data of {data_size} bytes at offset {pos} runs past "
                              f"the {n}-byte message")
        is_dense = pos + data_size < n and buf[pos + data_size] != 0
    except (struct.error, IndexError):
        raise DecodeError(f"PointCloud2: message truncated ({n} bytes) inside its header") from None
    return PointCloud2Header(
        stamp_ns=sec * 1_000_000_000 + nsec, frame_id=frame_id, height=height, width=width,
        fields=tuple(fields), is_bigendian=is_bigendian, point_step=point_step,
        row_step=row_step, is_dense=is_dense, data_offset=pos, data_size=data_size,
    )


@functools.lru_cache(maxsize=64)  # a log's clouds share one layout; building it costs ~10 us
def structured_dtype(fields: tuple[PointField, ...], point_step: int, bigendian: bool) -> np.dtype:
    """The numpy dtype of one point: fields at their offsets, itemsize = point_step."""
    order = ">" if bigendian else "<"
    packed = []
    for f in fields:
        if not f.name or f.count == 0:
            continue
        code = DATATYPES.get(f.datatype)
        if code is None:
            raise DecodeError(f"PointCloud2 field {f.name!r}: datatype {f.datatype}; expected "
                              f"1..8 (INT8..FLOAT64)")
        packed.append((f.name, (order + code, (f.count,)) if f.count > 1 else order + code,
                       f.offset))
    return packed_dtype("PointCloud2", packed, point_step, "point_step")


def structured_view(buf, h: PointCloud2Header) -> np.ndarray:
    """(height, width) structured view over `data` inside `buf` (no copy), after validation."""
    npts = h.height * h.width
    if npts > MAX_POINTS:
        raise DecodeError(f"PointCloud2: width*height = {h.width}*{h.height} = {npts} points; "
                          f"expected at most {MAX_POINTS}")
    if h.point_step > MAX_POINT_STEP or (npts and h.point_step == 0):
        raise DecodeError(f"PointCloud2: point_step {h.point_step}; expected 1..{MAX_POINT_STEP}")
    if h.height > 1 and h.row_step < h.width * h.point_step:
        raise DecodeError(f"PointCloud2: row_step {h.row_step} < width*point_step = "
                          f"{h.width * h.point_step}")
    row_step = max(h.row_step, h.width * h.point_step) if h.height <= 1 else h.row_step
    expected = h.height * row_step
    if h.data_size != expected:
        raise DecodeError(
            f"PointCloud2: data has {h.data_size} bytes; expected height*row_step = "
            f"{h.height}*{row_step} = {expected} (width*height*point_step = "
            f"{h.width}*{h.height}*{h.point_step} = {npts * h.point_step})")
    dtype = structured_dtype(h.fields, h.point_step, h.is_bigendian)
    return np.ndarray((h.height, h.width), dtype=dtype, buffer=buf, offset=h.data_offset,
                      strides=(row_step, h.point_step))


def parse_pointcloud2_ros1(buf) -> PointCloud2Header:
    """Parse the ROS 1 header of a PointCloud2 payload (bytes or memoryview)."""
    n = len(buf)

    def string(p: int) -> tuple[str, int]:
        (length,) = _U32["<"](buf, p)
        p += 4
        if length > n - p:
            raise DecodeError(f"PointCloud2 (ros1): string of {length} bytes at offset {p} runs "
                              f"past the {n}-byte message")
        return bytes(buf[p:p + length]).decode("utf-8", "replace"), p + length

    try:
        _seq, sec, nsec = _ROS1_HEAD(buf, 0)
        frame_id, pos = string(12)
        height, width, nfields = _ROS1_DIMS(buf, pos)
        pos += 12
        if nfields > _MAX_FIELDS:
            raise DecodeError(f"PointCloud2 (ros1): {nfields} fields; expected at most "
                              f"{_MAX_FIELDS}")
        fields = []
        for _ in range(nfields):
            name, pos = string(pos)
            offset, datatype, count = _ROS1_FIELD(buf, pos)
            pos += 9
            fields.append(PointField(name, offset, datatype, count))
        is_bigendian = buf[pos] != 0
        point_step, row_step, data_size = _ROS1_DIMS(buf, pos + 1)
        pos += 13
        if data_size > n - pos:
            raise DecodeError(f"PointCloud2 (ros1): data of {data_size} bytes at offset {pos} "
                              f"runs past the {n}-byte message")
        is_dense = pos + data_size < n and buf[pos + data_size] != 0
    except (struct.error, IndexError):
        raise DecodeError(f"PointCloud2 (ros1): message truncated ({n} bytes) inside its "
                          f"header") from None
    return PointCloud2Header(
        stamp_ns=sec * 1_000_000_000 + nsec, frame_id=frame_id, height=height, width=width,
        fields=tuple(fields), is_bigendian=is_bigendian, point_step=point_step,
        row_step=row_step, is_dense=is_dense, data_offset=pos, data_size=data_size,
    )


def decode_pointcloud2(data) -> DecodedCloud:
    """A PointCloud2 CDR payload -> `DecodedCloud` (points in `frame_id`)."""
    return _decode(data, parse_pointcloud2(data))


def decode_pointcloud2_ros1(data) -> DecodedCloud:
    """A PointCloud2 ROS 1 payload -> `DecodedCloud` (points in `frame_id`)."""
    return _decode(data, parse_pointcloud2_ros1(data))


def _decode(data, h: PointCloud2Header) -> DecodedCloud:
    view = structured_view(data, h)
    points, fields, dropped = points_from_structured(view, h.stamp_ns, what="PointCloud2")
    return DecodedCloud(t_ns=h.stamp_ns, frame_id=h.frame_id, points=points, fields=fields,
                        dropped=dropped)


class PointCloud2Decoder:
    """`CloudDecoder` for ROS 2 PointCloud2 (cdr)."""

    schema_encoding = "ros2msg"
    schema_names = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")

    def decode(self, data) -> DecodedCloud:
        return decode_pointcloud2(data)


class PointCloud2Ros1Decoder:
    """`CloudDecoder` for ROS 1 PointCloud2 (ros1)."""

    schema_encoding = "ros1msg"
    schema_names = ("sensor_msgs/PointCloud2",)

    def decode(self, data) -> DecodedCloud:
        return decode_pointcloud2_ros1(data)
