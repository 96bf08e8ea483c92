"""Primitives and vectorised ray/primitive intersection.

Every primitive is stored the same way, as an oriented bounding box: `center` (3,), `half`
(3,) and `yaw` about z. What fills the box depends on `kind`:
- BOX: the box itself;
- CYLINDER: a vertical cylinder of radius `half[0]` and half-height `half[2]`;
- ELLIPSOID: the ellipsoid with semi-axes `half` (a sphere when they are equal).
So the same box serves for culling (lidar.py) and the kind only matters for the exact test.

Convention: rays are `o + t d` with unit `d`, so `t` is the range in m; a miss is `inf`. A ray
that starts inside a primitive does not hit it (the sensor is never inside geometry on purpose).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BOX", "CYLINDER", "ELLIPSOID", "Prims", "intersect", "normals"]

BOX, CYLINDER, ELLIPSOID = 0, 1, 2


@dataclass(frozen=True)
class Prims:
    """N primitives as a structure of arrays (world frame unless stated)."""

    center: np.ndarray  # (N, 3) m
    half: np.ndarray  # (N, 3) m
    yaw: np.ndarray  # (N,) rad
    kind: np.ndarray  # (N,) int8: BOX, CYLINDER, ELLIPSOID
    refl: np.ndarray  # (N,) reflectivity in [0, 1]
    owner: np.ndarray  # (N,) int32: object index, -1 = static world
    porous: np.ndarray  # (N,) bool: foliage, which rays partly pass through

    def __len__(self) -> int:
        return len(self.kind)

    def take(self, idx) -> "Prims":
        idx = np.flatnonzero(idx) if np.asarray(idx).dtype == bool else idx
        return Prims(*(np.take(getattr(self, f), idx, axis=0) for f in _FIELDS))

    @staticmethod
    def concat(parts: list["Prims"]) -> "Prims":
        return Prims(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    @staticmethod
    def empty() -> "Prims":
        return Prims(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int8),
                     np.zeros(0), np.zeros(0, np.int32), np.zeros(0, bool))

    @staticmethod
    def from_rows(rows: list[tuple]) -> "Prims":
        """From rows (kind, cx, cy, cz, hx, hy, hz, yaw, refl, owner, porous)."""
        if not rows:
            return Prims.empty()
        a = np.asarray(rows, np.float64)
        return Prims(a[:, 1:4].copy(), a[:, 4:7].copy(), a[:, 7].copy(), a[:, 0].astype(np.int8),
                     a[:, 8].copy(), a[:, 9].astype(np.int32), a[:, 10].astype(bool))


_FIELDS = ("center", "half", "yaw", "kind", "refl", "owner", "porous")


def _to_local(v: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, ...]:
    """Rotate the xy of (P, 3) vectors by -yaw (c = cos yaw, s = sin yaw)."""
    return c * v[:, 0] + s * v[:, 1], c * v[:, 1] - s * v[:, 0], v[:, 2]


def intersect(kind: int, o: np.ndarray, d: np.ndarray, center: np.ndarray, half: np.ndarray,
              cos_yaw: np.ndarray, sin_yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit range (P,), (P,) of P rays against P primitives of one `kind`.

    o, d: (P, 3) ray origins and unit directions; center, half: (P, 3); cos_yaw, sin_yaw: (P,).
    Works in the arrays' dtype: callers pass float32 in a frame centred near the sensor, which
    keeps mm precision out to the max range and halves the memory traffic.
    """
    q = o - center
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == CYLINDER:
            # Vertical: no rotation needed. Side from the 2D quadratic, plus the top cap.
            r, hz = half[:, 0], half[:, 2]
            a = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
            b = q[:, 0] * d[:, 0] + q[:, 1] * d[:, 1]
            cc = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] - r * r
            disc = b * b - a * cc
            root = np.sqrt(np.maximum(disc, 0.0))
            t_side = (-b - root) / a
            z_side = q[:, 2] + t_side * d[:, 2]
            ok_side = (disc >= 0) & (t_side > 0) & (np.abs(z_side) <= hz)
            t_top = (hz - q[:, 2]) / d[:, 2]
            rx, ry = q[:, 0] + t_top * d[:, 0], q[:, 1] + t_top * d[:, 1]
            ok_top = (q[:, 2] > hz) & (d[:, 2] < 0) & (rx * rx + ry * ry <= r * r)
            t_in = np.minimum(np.where(ok_side, t_side, np.inf), np.where(ok_top, t_top, np.inf))
            t_out = np.where(np.isfinite(t_in), (-b + root) / a, np.inf)
            return t_in, t_out
        c, s = cos_yaw, sin_yaw
        qx, qy, qz = _to_local(q, c, s)
        dx, dy, dz = _to_local(d, c, s)
        if kind == BOX:
            t_near = t_far = None
            for qa, da, ha in ((qx, dx, half[:, 0]), (qy, dy, half[:, 1]), (qz, dz, half[:, 2])):
                inv = 1.0 / da
                t1, t2 = (-ha - qa) * inv, (ha - qa) * inv
                # fmin/fmax skip the nan of a ray lying in a face's plane.
                lo, hi = np.fmin(t1, t2), np.fmax(t1, t2)
                t_near = lo if t_near is None else np.fmax(t_near, lo)
                t_far = hi if t_far is None else np.fmin(t_far, hi)
            hit = (t_near <= t_far) & (t_near > 0)
            return np.where(hit, t_near, np.inf), np.where(hit, t_far, np.inf)
        assert kind == ELLIPSOID, kind
        qx, qy, qz = qx / half[:, 0], qy / half[:, 1], qz / half[:, 2]
        dx, dy, dz = dx / half[:, 0], dy / half[:, 1], dz / half[:, 2]
        a = dx * dx + dy * dy + dz * dz
        b = qx * dx + qy * dy + qz * dz
        cc = qx * qx + qy * qy + qz * qz - 1.0
        disc = b * b - a * cc
        root = np.sqrt(np.maximum(disc, 0.0))
        t_in = (-b - root) / a
        hit = (disc >= 0) & (t_in > 0)
        return np.where(hit, t_in, np.inf), np.where(hit, (-b + root) / a, np.inf)


def normals(kind: int, p: np.ndarray, center: np.ndarray, half: np.ndarray,
            yaw: np.ndarray) -> np.ndarray:
    """(P, 3) outward unit normals at surface points `p` (P, 3) of primitives of one `kind`."""
    q = p - center
    c, s = np.cos(yaw), np.sin(yaw)
    if kind == CYLINDER:
        top = q[:, 2] >= half[:, 2] - 1e-6
        n = np.stack([q[:, 0], q[:, 1], np.zeros(len(q))], axis=1)
        n[top] = (0.0, 0.0, 1.0)
    else:
        lx, ly, lz = _to_local(q, c, s)
        loc = np.stack([lx, ly, lz], axis=1) / half
        if kind == BOX:
            axis = np.argmax(np.abs(loc), axis=1)
            n_loc = np.zeros_like(loc)
            rows = np.arange(len(loc))
            n_loc[rows, axis] = np.sign(loc[rows, axis])
        else:
            n_loc = loc / half  # gradient of the implicit ellipsoid
        n = np.stack([c * n_loc[:, 0] - s * n_loc[:, 1], s * n_loc[:, 0] + c * n_loc[:, 1],
                      n_loc[:, 2]], axis=1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
