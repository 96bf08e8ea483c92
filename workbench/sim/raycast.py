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


def intersect(kind: int, q: tuple, d: tuple, half: tuple, cos_yaw: np.ndarray,
              sin_yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit range (P,), (P,) of P rays against P primitives of one `kind`.

    q = (qx, qy, qz): ray origins minus primitive centres; d = (dx, dy, dz): unit directions;
    half = (hx, hy, hz); each (P,). Works in the arrays' dtype: callers pass float32 in a frame
    centred near the sensor, which keeps mm precision out to the max range.
    """
    qx, qy, qz = q
    dx, dy, dz = d
    hx, hy, hz = half
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if kind == CYLINDER:
            # Vertical: no rotation needed. Side from the 2D quadratic, plus the top cap.
            a = dx * dx + dy * dy
            b = qx * dx + qy * dy
            disc = b * b - a * (qx * qx + qy * qy - hx * hx)
            root = np.sqrt(np.maximum(disc, 0.0))
            t_side = (-b - root) / a
            ok_side = (disc >= 0) & (t_side > 0) & (np.abs(qz + t_side * dz) <= hz)
            t_top = (hz - qz) / dz
            rx, ry = qx + t_top * dx, qy + t_top * dy
            ok_top = (qz > hz) & (dz < 0) & (rx * rx + ry * ry <= hx * hx)
            t_in = np.minimum(np.where(ok_side, t_side, np.inf), np.where(ok_top, t_top, np.inf))
            t_out = np.where(np.isfinite(t_in), (-b + root) / a, np.inf)
            return t_in, t_out
        c, s = cos_yaw, sin_yaw
        lqx, lqy = c * qx + s * qy, c * qy - s * qx  # rotate by -yaw into the primitive frame
        ldx, ldy = c * dx + s * dy, c * dy - s * dx
        if kind == BOX:
            t_near = t_far = None
            for qa, da, ha in ((lqx, ldx, hx), (lqy, ldy, hy), (qz, dz, hz)):
                inv = 1.0 / da
                t1, t2 = (-ha - qa) * inv, (ha - qa) * inv
                # fmin/fmax skip the nan of a ray lying in a face's plane.
                lo, hi = np.fmin(t1, t2), np.fmax(t1, t2)
                t_near = lo if t_near is None else np.fmax(t_near, lo)
                t_far = hi if t_far is None else np.fmin(t_far, hi)
            hit = (t_near <= t_far) & (t_near > 0)
            return np.where(hit, t_near, np.inf), np.where(hit, t_far, np.inf)
        assert kind == ELLIPSOID, kind
        ux, uy, uz = lqx / hx, lqy / hy, qz / hz
        vx, vy, vz = ldx / hx, ldy / hy, dz / hz
        a = vx * vx + vy * vy + vz * vz
        b = ux * vx + uy * vy + uz * vz
        disc = b * b - a * (ux * ux + uy * uy + uz * uz - 1.0)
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
        loc = np.stack([c * q[:, 0] + s * q[:, 1], c * q[:, 1] - s * q[:, 0], q[:, 2]],
                       axis=1) / half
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
