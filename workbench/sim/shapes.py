"""Object shapes: each class as a few primitives in its own frame, with random proportions.

Convention: the object frame has x forward, y left, z up, its origin at the centre of the box
footprint on the ground (z = 0 at the bottom). `Shape.size_m` is the tight box (length, width,
height) around all primitives, which is the ground-truth box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.sim.raycast import BOX, CYLINDER, ELLIPSOID

__all__ = ["Shape", "make_shape", "SHAPE_CLASSES"]


@dataclass(frozen=True)
class Shape:
    cls: str
    local: np.ndarray  # (n, 9): kind, cx, cy, cz, hx, hy, hz, yaw, refl (object frame)
    size_m: np.ndarray  # (3,) length, width, height
    porous: bool = False


def _box(cx, cy, z0, length, width, height, refl, yaw=0.0):
    return (BOX, cx, cy, z0 + height / 2, length / 2, width / 2, height / 2, yaw, refl)


def _cyl(cx, cy, z0, radius, height, refl):
    return (CYLINDER, cx, cy, z0 + height / 2, radius, radius, height / 2, 0.0, refl)


def _ell(cx, cy, cz, ax, ay, az, refl, yaw=0.0):
    return (ELLIPSOID, cx, cy, cz, ax, ay, az, yaw, refl)


def _vehicle(rng, length, width, body_h, cabin_frac, cabin_h, clearance, refl):
    wheel = clearance + 0.35
    rows = [
        _box(0, 0, clearance, length, width, body_h, refl),
        _box(-0.1 * length, 0, clearance + body_h, cabin_frac * length, 0.92 * width, cabin_h,
             refl * 0.8),
    ]
    for ax in (0.32 * length, -0.32 * length):  # axles: dark tyres under the body
        rows.append(_box(ax, 0, 0, 0.65, width * 0.98, wheel, 0.08))
    return rows


def _person(rng, cx=0.0, cy=0.0, z0=0.0, height=None, sitting=False):
    h = rng.uniform(1.55, 1.92) if height is None else height
    refl = rng.uniform(0.15, 0.55)
    rows = []
    if not sitting:
        rows.append(_box(cx, cy, z0, 0.25, 0.32, 0.47 * h, refl * 0.8))  # legs
        z_torso = z0 + 0.47 * h
    else:
        z_torso = z0
    torso_h = 0.35 * h
    rows.append(_cyl(cx, cy, z_torso, rng.uniform(0.16, 0.22), torso_h, refl))
    rows.append(_ell(cx, cy, z_torso + torso_h + 0.11, 0.1, 0.1, 0.12, 0.3))
    return rows


def _odd(rng):
    rows = []
    for _ in range(rng.integers(2, 6)):
        kind = rng.integers(0, 3)
        c = rng.uniform([-1.2, -0.8, 0.3], [1.2, 0.8, 1.5])
        h = rng.uniform(0.15, 0.8, 3)
        refl = rng.uniform(0.1, 0.9)
        if kind == BOX:
            rows.append((BOX, *c, *h, rng.uniform(-0.8, 0.8), refl))
        elif kind == CYLINDER:
            rows.append((CYLINDER, *c, h[0], h[0], h[2], 0.0, refl))
        else:
            rows.append((ELLIPSOID, *c, *h, rng.uniform(-0.8, 0.8), refl))
    return rows


def _rows_for(cls: str, rng: np.random.Generator) -> list[tuple]:
    u = rng.uniform
    if cls in ("car", "parked_car"):
        length = u(3.8, 5.0)
        return _vehicle(rng, length, u(1.7, 1.95), u(0.6, 0.8), u(0.45, 0.6), u(0.45, 0.6),
                        0.3, u(0.15, 0.7))
    if cls == "truck":
        length, width = u(6.5, 10.0), u(2.3, 2.55)
        rows = [_box(length / 2 - 1.1, 0, 0.5, 2.2, width, u(2.2, 2.7), u(0.2, 0.6)),
                _box(-1.1, 0, 0.9, length - 2.3, width, u(2.4, 3.2), u(0.3, 0.7))]
        for ax in (length / 2 - 1.2, -length / 2 + 1.5, -length / 2 + 2.8):
            rows.append(_box(ax, 0, 0, 1.0, width, 1.0, 0.08))
        return rows
    if cls == "bus":
        length, width = u(10.5, 13.0), 2.55
        return [_box(0, 0, 0.35, length, width, u(2.8, 3.1), u(0.25, 0.6)),
                _box(length * 0.3, 0, 0, 1.0, width, 0.9, 0.08),
                _box(-length * 0.3, 0, 0, 1.0, width, 0.9, 0.08)]
    if cls == "pedestrian":
        return _person(rng)
    if cls == "cyclist":
        return [_box(0, 0, 0, 1.75, 0.12, 0.95, u(0.2, 0.6))] + _person(rng, -0.15, 0, 0.55,
                                                                           sitting=True)
    if cls == "scooter":
        return [_box(0, 0, 0.05, 1.1, 0.2, 0.15, 0.4), _cyl(0.45, 0, 0.2, 0.03, 0.9, 0.5)] + \
            _person(rng, -0.1, 0, 0.2)
    if cls == "wheelchair":
        return [_box(0, 0, 0, 1.0, 0.66, 0.55, 0.3), _box(-0.4, 0, 0.55, 0.12, 0.6, 0.5, 0.35)] + \
            _person(rng, -0.05, 0, 0.5, height=u(1.5, 1.8), sitting=True)
    if cls == "stroller":
        return [_box(0, 0, 0.35, 0.8, 0.55, 0.55, u(0.2, 0.6)),
                _box(0, 0, 0, 0.8, 0.55, 0.35, 0.1),
                _box(-0.45, 0, 0.7, 0.1, 0.5, 0.35, 0.5)]
    if cls == "cart":
        return [_box(0, 0, 0.25, u(0.9, 1.2), u(0.55, 0.7), u(0.7, 0.9), u(0.4, 0.8)),
                _box(0, 0, 0, 0.8, 0.5, 0.25, 0.3)]
    if cls == "dog":
        s = u(0.5, 1.2)
        return [_ell(0, 0, 0.45 * s, 0.4 * s, 0.15 * s, 0.15 * s, u(0.2, 0.6)),
                _ell(0.42 * s, 0, 0.62 * s, 0.12 * s, 0.09 * s, 0.1 * s, 0.4),
                _box(0, 0, 0, 0.6 * s, 0.2 * s, 0.32 * s, 0.3)]
    if cls == "animal":  # deer/horse-sized or goat-sized
        s = u(0.8, 2.2)
        return [_ell(0, 0, 0.55 * s, 0.55 * s, 0.22 * s, 0.25 * s, u(0.2, 0.5)),
                _ell(0.6 * s, 0, 0.85 * s, 0.18 * s, 0.1 * s, 0.12 * s, 0.35),
                _box(0, 0, 0, 0.8 * s, 0.3 * s, 0.38 * s, 0.25)]
    if cls == "construction":
        length, width = u(4.5, 7.0), u(2.2, 2.8)
        return [_box(0, 0, 0, length, width, u(1.2, 1.6), u(0.4, 0.8)),
                _box(-0.5, 0, 1.4, 2.0, 1.8, 1.6, u(0.3, 0.7)),
                _box(length / 2 + 0.6, 0, 0.6, 1.6, 0.5, 0.5, 0.5, yaw=0.0)]
    if cls == "odd":
        return _odd(rng)
    raise ValueError(f"no shape for class {cls!r}")


SHAPE_CLASSES = ("car", "parked_car", "truck", "bus", "pedestrian", "cyclist", "scooter",
                 "wheelchair", "stroller", "cart", "dog", "animal", "construction", "odd")


def make_shape(cls: str, rng: np.random.Generator) -> Shape:
    local = np.asarray(_rows_for(cls, rng), np.float64)
    # Tight box of the primitives (yawed boxes by their bounding circle in xy, conservatively).
    ext = local[:, 4:7].copy()
    rot = np.abs(local[:, 7]) > 1e-9
    ext[rot, 0] = ext[rot, 1] = np.hypot(local[rot, 4], local[rot, 5])
    lo = local[:, 1:4] - ext
    hi = local[:, 1:4] + ext
    lo_all, hi_all = lo.min(axis=0), hi.max(axis=0)
    mid = (lo_all + hi_all) / 2
    local[:, 1] -= mid[0]
    local[:, 2] -= mid[1]
    local[:, 3] -= lo_all[2]  # bottom on the ground
    return Shape(cls, local, hi_all - lo_all)
