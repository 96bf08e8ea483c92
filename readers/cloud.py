"""From a structured point view to the `Sweep` column layout, and the decoder protocol.

Columns (all float32): `x, y, z`, then `intensity`, then `time_offset_ns`, then every other
field in offset order (a field with `count > 1` becomes `name_0 .. name_{count-1}`).

- **Intensity** is the first of `intensity`, `reflectance`, `i` (case-insensitive). Its raw value
  is kept, never rescaled (drivers use 0..1, 0..255 or 0..65535: the scale is the driver's).
- **Per-point time** is the first field named (case-insensitive) `time_offset_ns`, `t`, `time`,
  `timestamp`, `offset_time`, `time_offset`, `time_stamp` or `ts`, converted to float32 ns
  relative to the cloud's stamp. The unit comes from the dtype and the magnitude (the max |v| over
  a sample of the values):
  - integer types: ns relative to the stamp (Ouster `t` uint32, Livox `offset_time` uint32);
  - floats with max |v| > 1e17: absolute ns;
  - floats with max |v| > 1e8 (later than 1973 in seconds): absolute seconds (Hesai, Robosense
    `timestamp` float64); the stamp is subtracted in float64 before the conversion;
  - other floats: seconds relative to the stamp (Velodyne ROS driver `time` float32).
- **Invalid returns**: rows whose x, y, z are non-finite, or all exactly zero (the "no return"
  many drivers emit in organised clouds) are dropped, whatever `is_dense` says.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from readers.sweep import TIME_FIELD
from workbench.errors import DecodeError

__all__ = ["CloudDecoder", "DecodedCloud", "packed_dtype", "INTENSITY_NAMES", "TIME_NAMES",
           "points_from_structured"]

INTENSITY_NAMES = ("intensity", "reflectance", "i")
TIME_NAMES = (TIME_FIELD, "t", "time", "timestamp", "offset_time", "time_offset", "time_stamp",
              "ts")


@dataclass(frozen=True)
class DecodedCloud:
    """One decoded cloud message.

    `points` (N, C) float32 named by `fields` (x, y, z first), in the cloud's own coordinates.
    `frame_from_cloud` (4, 4) is the pose a message may carry of its points in `frame_id`
    (foxglove.PointCloud `pose`), None when the points are in `frame_id` itself (PointCloud2).
    `dropped` counts the invalid returns removed.
    """

    t_ns: int
    frame_id: str
    points: np.ndarray
    fields: tuple[str, ...]
    frame_from_cloud: np.ndarray | None = None
    dropped: int = 0


class CloudDecoder(Protocol):
    """One point-cloud encoding. Register an instance in `readers.decoders.DECODERS` (or pass
    a list to `open_log(decoders=...)`): it is found by (schema encoding, schema name)."""

    schema_encoding: str  # e.g. "ros2msg", "protobuf"
    schema_names: tuple[str, ...]  # e.g. ("sensor_msgs/msg/PointCloud2",)

    def decode(self, data: bytes) -> DecodedCloud:
        """Decode one message payload; raise `DecodeError` on malformed input."""
        ...


def packed_dtype(what: str, fields: list[tuple[str, str, int]], stride: int,
                 stride_name: str = "point stride") -> np.dtype:
    """The numpy dtype of one packed point: `fields` are (name, numpy format, byte offset),
    `stride` the bytes per point. Raises `DecodeError` for a field outside the stride or a
    repeated name (shared by every packed-cloud decoder)."""
    names, formats, offsets = [], [], []
    for name, fmt, offset in fields:
        size = np.dtype(fmt).itemsize
        if offset + size > stride:
            raise DecodeError(f"{what} field {name!r}: bytes [{offset}, {offset + size}) lie "
                              f"outside {stride_name} {stride}")
        if name in names:
            raise DecodeError(f"{what}: field {name!r} appears twice")
        names.append(name)
        formats.append(fmt)
        offsets.append(offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": stride})


def _time_scale(col: np.ndarray, stamp_ns: int) -> tuple[str, float]:
    """("rel_ns" | "abs_ns" | "abs_s" | "rel_s", scale) for a per-point time column."""
    if col.dtype.kind in "iu":
        return "rel_ns", 1.0
    sample = col[..., :: max(1, col.shape[-1] // 1024)].astype(np.float64).reshape(-1)
    sample = sample[np.isfinite(sample)]
    top = float(np.abs(sample).max()) if sample.size else 0.0
    if top > 1e17:
        return "abs_ns", 1.0
    if top > 1e8:
        return "abs_s", 1e9
    return "rel_s", 1e9


def _pick(names_lower: dict[str, str], wanted: tuple[str, ...]) -> str | None:
    for w in wanted:
        if w in names_lower:
            return names_lower[w]
    return None


def points_from_structured(view: np.ndarray, stamp_ns: int, *, what: str = "cloud"
                           ) -> tuple[np.ndarray, tuple[str, ...], int]:
    """Structured view (any shape, e.g. (H, W)) -> ((N, C) float32, fields, dropped).

    Straight from the (strided, possibly byte-swapped) view into the output, so the payload is
    read from memory once and never copied whole: by the C kernel `readers._cdecode` where it
    was built (one pass, the GIL released: with numpy, the decode's many short calls and the
    read-ahead thread take turns at the GIL), else column by column with numpy, in cache-sized
    blocks of points (`_columns`, the reference the kernel is tested against, bit for bit).
    The result is a transposed view of a (C, N) array: each column is contiguous (Fortran
    order); use `np.ascontiguousarray` where row-major matters.
    """
    columns, out_names, time = _layout(view.dtype, what)
    times = {}
    if time is not None:
        times[time] = _time_scale(view[time], stamp_ns)
    compiled = _compiled(view, columns, times, len(out_names), stamp_ns) \
        if _cdecode is not None and use_compiled else None
    if compiled is not None:
        cols, dropped, valid = compiled
    else:
        cols = _columns(view, columns, times, len(out_names), stamp_ns)
        dropped, valid = _invalid_returns(cols)
    out = cols.T  # (N, C)
    if dropped:
        # compress, not cols[:, valid]: boolean indexing along the second axis is ~3.5x slower
        # (a 120k-point organised cloud with 20 % no-returns: ~5 -> ~1.4 ms).
        out = np.compress(valid, cols, axis=1).T
    return out, out_names, dropped


def _compiled(view: np.ndarray, columns: list[tuple[str, int]], times: dict, n_out: int,
              stamp_ns: int) -> tuple[np.ndarray, int, np.ndarray | None] | None:
    """`_columns` + `_invalid_returns` in one pass of `readers._cdecode` (same results bit for
    bit); None where it does not apply (a view of more than 2 padded dimensions, a field of a
    type other than INT8..FLOAT64, more columns than the kernel takes)."""
    if n_out > _MAX_KERNEL_COLUMNS or (not view.flags.c_contiguous and view.ndim != 2):
        return None
    if view.flags.c_contiguous:
        view = view.reshape(-1)
    n_points = view.size
    key = (view.dtype, tuple(times.items()))
    spec = _SPECS.get(key)
    if spec is None:
        if len(_SPECS) >= 64:
            _SPECS.clear()
        spec = _SPECS[key] = _spec(view.dtype, columns, times)
    if (spec[1::4] < 0).any():  # a field of a type the kernel does not know: numpy's path
        return None
    cols = np.empty((n_out, n_points), np.float32)
    keep = np.empty(n_points, np.uint8)
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    dropped = _cdecode.decode(view, cols, keep, spec, float(sec), float(nsec), float(stamp_ns))
    return cols, dropped, (keep.view(bool) if dropped else None)


def _spec(dtype: np.dtype, columns: list[tuple[str, int]], times: dict) -> np.ndarray:
    """The kernel's column spec: (byte offset, type, time kind, byte swap) per output column."""
    rows = []
    for n, width in columns:
        field, offset = dtype.fields[n][:2]
        base = field.base
        code = _KERNEL_TYPES.get((base.kind, base.itemsize), -1)
        kind = _KERNEL_KINDS[times[n][0]] if n in times and width == 1 else 0
        swap = int(not base.isnative) if base.itemsize > 1 else 0
        for k in range(width):
            rows.append((offset + k * base.itemsize, code, kind, swap))
    return np.array(rows, np.int32).reshape(-1)


def _layout(dtype: np.dtype, what: str
            ) -> tuple[list[tuple[str, int]], tuple[str, ...], str | None]:
    """(source columns (field, width), output column names, time field) of a point dtype.

    Cached per dtype: a log's clouds share one layout, and working it out costs more than
    parsing the message header."""
    key = (dtype, what)
    hit = _LAYOUTS.get(key)
    if hit is not None:
        return hit
    names = dtype.names or ()
    lower = {}
    for n in names:
        lower.setdefault(n.lower(), n)
    missing = [a for a in ("x", "y", "z") if a not in lower]
    if missing:
        raise DecodeError(f"{what}: no {'/'.join(missing)} field; fields are {list(names)}")
    xyz = [lower["x"], lower["y"], lower["z"]]
    for n in xyz:
        if dtype.fields[n][0].shape:
            raise DecodeError(f"{what}: field {n!r} has count > 1; expected a scalar coordinate")
    intensity = _pick(lower, INTENSITY_NAMES)
    time = _pick(lower, TIME_NAMES)
    order = xyz + [n for n in (intensity, time) if n is not None]
    order += sorted((n for n in names if n not in order), key=lambda n: dtype.fields[n][1])

    columns: list[tuple[str, int]] = []  # (source field, width)
    out_names: list[str] = []
    for n in order:
        shape = dtype.fields[n][0].shape
        width = int(np.prod(shape)) if shape else 1
        columns.append((n, width))
        if n == intensity:
            out_names.append("intensity")
        elif n == time:
            out_names.append(TIME_FIELD)
        elif n in xyz:
            out_names.append(n.lower())
        elif width == 1:
            out_names.append(n)
        else:
            out_names += [f"{n}_{k}" for k in range(width)]

    if len(set(out_names)) != len(out_names):
        raise DecodeError(f"{what}: fields {list(names)} map to duplicate columns {out_names}")
    if len(_LAYOUTS) >= 64:
        _LAYOUTS.clear()
    _LAYOUTS[key] = hit = (columns, tuple(out_names), time)
    return hit


def _columns(view: np.ndarray, columns: list[tuple[str, int]], times: dict, n_out: int,
             stamp_ns: int) -> np.ndarray:
    """(C, N) float32 from the structured view, one contiguous row per output column.

    Column-major: each column is one contiguous write (about 1.5x faster than strided writes
    into a row-major array); the caller's (N, C) points are the transpose view of it. The copies
    go in blocks of about _BLOCK_BYTES of the payload, so that every column of a block reads it
    from cache: column by column over the whole cloud reads the payload from memory C times.
    Evenly spaced points (an unorganised cloud, or rows without padding) are walked as one
    flat run, sliced in 1-D (cheaper per block than 2-D indexing); padded rows go by rows.
    """
    n_points = int(np.prod(view.shape))
    cols = np.empty((n_out, n_points), np.float32)
    if view.flags.c_contiguous:  # reshape is then a view: never a copy of the payload
        rows, dst_all = view.reshape(-1), cols
        step = max(1, _BLOCK_BYTES // max(1, view.dtype.itemsize))
        length = n_points
    else:  # (H, W) with padded rows: block along H
        rows = view if view.ndim == 2 else view.reshape(view.shape[0], -1)
        dst_all = cols.reshape(n_out, *rows.shape)  # (C, H, W), a view of `cols`
        step = max(1, _BLOCK_BYTES // max(1, rows.dtype.itemsize * rows.shape[1]))
        length = rows.shape[0]
    plan, c = [], 0  # (destination, source, kind, scale); blocks slice the points axis
    for n, width in columns:
        src = rows[n]  # strided view, no copy
        if width > 1:
            plan.append((dst_all[c:c + width], np.moveaxis(src, -1, 0), "multi", 1.0))
        else:
            plan.append((dst_all[c], src) + times.get(n, ("", 1.0)))
        c += width
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    for a in range(0, length, step):
        b = a + step
        for dst, src, kind, scale in plan:
            if kind == "":
                dst[a:b] = src[a:b]
            elif kind == "multi":
                dst[:, a:b] = src[:, a:b]
            elif kind == "abs_s":  # subtract in float64 first: float32 s since 1970 is ~100 s
                dst[a:b] = (src[a:b] - float(sec)) * scale - float(nsec)
            elif kind == "abs_ns":
                dst[a:b] = src[a:b] - float(stamp_ns)
            else:
                dst[a:b] = src[a:b]
                if kind == "rel_s":
                    dst[a:b] *= np.float32(scale)
    return cols


def _invalid_returns(cols: np.ndarray) -> tuple[int, np.ndarray | None]:
    """(rows to drop, their keep-mask or None): non-finite xyz, or all three exactly zero.

    The exact rule is `0 < |x| + |y| + |z| < inf` in float32 (NaN compares false). Most clouds
    drop nothing, and three reductions prove that at about half the cost of the mask: when xyz
    lie within +-1e38 (so finite, and their sum cannot overflow) and no x is exactly zero
    (so no row is all zero), every row is kept.
    """
    xyz = cols[:3]
    if xyz.shape[1] == 0:
        return 0, None
    lo, hi = xyz.min(), xyz.max()  # NaN propagates into both, failing the test
    if -_SAFE < lo and hi < _SAFE and not (cols[0] == 0).any():
        return 0, None
    with np.errstate(over="ignore", invalid="ignore"):
        s = np.abs(cols[0])
        s += np.abs(cols[1])
        s += np.abs(cols[2])
        valid = (s > 0) & (s < np.inf)
    return int(valid.size - np.count_nonzero(valid)), valid


_BLOCK_BYTES = 512 << 10  # of payload per block of column copies: well inside L2
_KERNEL_ABI = 1  # readers/_cdecode.c's ABI: a build from an older source is not used
try:  # the optional C extension (setup.py); the numpy path above is the fallback and reference
    from readers import _cdecode
except ImportError:  # pragma: no cover - built wherever a C compiler was found at install
    _cdecode = None
if _cdecode is not None and getattr(_cdecode, "ABI", None) != _KERNEL_ABI:
    import warnings

    warnings.warn(f"{_cdecode.__file__} was built from another version of readers/_cdecode.c: "
                  f"not used (numpy decodes instead); rebuild it with `pip install -e .` or "
                  f"`make setup`", RuntimeWarning, stacklevel=1)
    _cdecode = None
use_compiled = True  # False: always the numpy path (tests compare the two)
_KERNEL_TYPES = {("i", 1): 0, ("u", 1): 1, ("i", 2): 2, ("u", 2): 3, ("i", 4): 4, ("u", 4): 5,
                 ("f", 4): 6, ("f", 8): 7}  # as in readers/_cdecode.c
_KERNEL_KINDS = {"": 0, "rel_ns": 0, "rel_s": 1, "abs_ns": 2, "abs_s": 3}
_SPECS: dict = {}  # (dtype, time kinds) -> `_spec` result
_MAX_KERNEL_COLUMNS = 256  # as in readers/_cdecode.c
_LAYOUTS: dict = {}  # (dtype, what) -> `_layout` result
_SAFE = np.float32(1e38)  # |x| + |y| + |z| of values inside +-_SAFE stays below float32 max
