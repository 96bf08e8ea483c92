"""The static world: a grid city with gentle terrain, kerbs and street furniture.

Layout: roads run along x = i P and y = j P (P = `block_pitch_m`), `road_half_width_m` either
side of the centre line (right-hand traffic, lanes at 1.75 and 5.25 m, a parking strip at
8 m). Between roads, square blocks are raised by `kerb_height_m`: sidewalk, trees, poles and
furniture along the kerb, then buildings, walls and hedges set back from it. Parked cars stand
in the parking strips; they are objects (instance ids, class `parked_car`, zero velocity).

The ground height is `base(x, y)` (a planar grade plus a long-wave undulation) on roads and
`base + kerb` inside blocks. Its ray intersection is analytic per surface plus Newton steps.
Rough ground (`WorldConfig.road_crown_m`, `bump_m`) adds a crowned road cross-section and short
bumps to `base`; its rays are marched and bisected instead (`Ground.rough`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from workbench.sim.config import WorldConfig
from workbench.sim.paths import Path, path_from_corners
from workbench.sim.raycast import BOX, CYLINDER, ELLIPSOID, Prims
from workbench.sim.shapes import Shape, make_shape

__all__ = ["Ground", "StaticObject", "World", "build_world", "drive_route", "pose_rows",
           "LANE_OFFSETS_M", "PARKING_OFFSET_M"]

LANE_OFFSETS_M = (1.75, 5.25)
PARKING_OFFSET_M = 8.0
ROAD, SIDEWALK, KERB = 0, 1, 2


@dataclass(frozen=True)
class Ground:
    grade: tuple[float, float]
    amp_m: float
    wavenumber: tuple[float, float]
    phase: tuple[float, float]
    pitch_m: float
    road_half_m: float
    kerb_m: float
    crown_m: float = 0.0  # road centre line above the kerb line (parabolic cross-section)
    bump_m: float = 0.0  # amplitude of the short bumps
    bump_wavenumber: tuple[float, float] = (1.0, 1.0)
    bump_phase: tuple[float, float] = (0.0, 0.0)

    @property
    def rough(self) -> bool:
        """Crowned or bumpy: rays are marched (`_intersect_rough`), not Newton-stepped."""
        return self.crown_m > 0 or self.bump_m > 0

    def base(self, x, y):
        (gx, gy), (kx, ky), (px, py) = self.grade, self.wavenumber, self.phase
        if self.rough:  # float32 trigonometry, as in `base_and_gradient` (see there)
            ax, ay = (kx * x + px).astype(np.float32), (ky * y + py).astype(np.float32)
            return gx * x + gy * y + self.amp_m * np.sin(ax) * np.sin(ay) + \
                self._relief(x, y, gradient=False)[0]
        return gx * x + gy * y + self.amp_m * np.sin(kx * x + px) * np.sin(ky * y + py)

    def _relief(self, x, y, gradient: bool = True):
        """Crown plus bumps (height, d/dx, d/dy) at world (x, y); no gradient unless asked.

        Crown: c (1 - (d / w)^2) on roads, d the distance to the nearest road's centre line, so
        it is 0 at the kerb line and inside blocks; a ridge runs along a junction's diagonals.
        """
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        P, w, c = self.pitch_m, self.road_half_m, self.crown_m
        lx, ly = x - np.floor(x / P + 0.5) * P, y - np.floor(y / P + 0.5) * P
        x_nearer = np.abs(lx) < np.abs(ly)  # nearest centre line is a road along y (x = iP)
        d = np.where(x_nearer, lx, ly)
        on = np.abs(d) < w
        h = np.where(on, c - (c / (w * w)) * d * d, 0.0)
        gx = gy = None
        if gradient:
            slope = np.where(on, -2.0 * c * d / (w * w), 0.0)
            gx, gy = np.where(x_nearer, slope, 0.0), np.where(x_nearer, 0.0, slope)
        if self.bump_m > 0:
            (kx, ky), (px, py), b = self.bump_wavenumber, self.bump_phase, self.bump_m
            ax, ay = (kx * x + px).astype(np.float32), (ky * y + py).astype(np.float32)
            sx, sy = np.sin(ax), np.sin(ay)
            h = h + b * sx * sy
            if gradient:
                gx, gy = gx + b * kx * np.cos(ax) * sy, gy + b * ky * sx * np.cos(ay)
        return h, gx, gy

    def base_and_gradient(self, x, y):
        """Height and its gradient (gx, gy) at once, sharing the trigonometry."""
        (gx, gy), (kx, ky), (px, py) = self.grade, self.wavenumber, self.phase
        # float32 trigonometry is ~50x faster in numpy; the phase error (~1e-6 rad) moves the
        # surface by < 1 um.
        ax, ay = (kx * x + px).astype(np.float32), (ky * y + py).astype(np.float32)
        sx, sy, cx, cy = np.sin(ax), np.sin(ay), np.cos(ax), np.cos(ay)
        h, hx, hy = (gx * x + gy * y + self.amp_m * sx * sy, gx + self.amp_m * kx * cx * sy,
                     gy + self.amp_m * ky * sx * cy)
        if self.rough:
            rh, rx, ry = self._relief(x, y)
            h, hx, hy = h + rh, hx + rx, hy + ry
        return h, hx, hy

    def gradient(self, x, y):
        return self.base_and_gradient(x, y)[1:]

    def in_block(self, x, y):
        P = self.pitch_m
        fx, fy = x - np.floor(x / P) * P, y - np.floor(y / P) * P  # np.mod is ~40x slower
        w, top = self.road_half_m, self.pitch_m - self.road_half_m
        return (fx > w) & (fx < top) & (fy > w) & (fy < top)

    def height(self, x, y):
        return self.base(x, y) + self.kerb_m * self.in_block(x, y)

    def intersect(self, o: tuple, d: tuple, offset: np.ndarray, max_range_m: float):
        """Range (N,), normal (nx, ny, nz) and surface code (N,) of rays on the ground.

        o = (ox, oy, oz) and d = (dx, dy, dz), each (N,) float32, in a frame translated by
        `offset` (3,) from the world (e.g. centred at the sensor, for float32 precision).
        Misses (rays that do not descend onto the ground within ~`max_range_m`) get inf.
        """
        if self.rough:
            return self._intersect_rough(o, d, offset, max_range_m)
        ox, oy, oz = o
        dx, dy, dz = d
        cx, cy, cz = (float(v) for v in offset)
        gx0, gy0 = self.grade
        fp0 = dz - gx0 * dx - gy0 * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            t_plane = (gx0 * ox + gy0 * oy + (gx0 * cx + gy0 * cy - cz) - oz) / fp0
        # Only rays that reach the mean plane well within range can hit the ground in range.
        idx = np.flatnonzero((fp0 < -1e-4) & (t_plane > 0) & (t_plane < 2.5 * max_range_m))
        n = len(dx)
        t = np.full(n, np.inf, np.float32)
        nx, ny, nz = np.zeros(n, np.float32), np.zeros(n, np.float32), np.ones(n, np.float32)
        surface = np.zeros(n, np.int8)
        sub = [a[idx] for a in (ox, oy, oz, dx, dy, dz)]
        ti, (sx, sy, sz), si = self._intersect(*sub, t_plane[idx], (cx, cy, cz))
        t[idx], nx[idx], ny[idx], nz[idx], surface[idx] = ti, sx, sy, sz, si
        return t, (nx, ny, nz), surface

    def _local_bag(self, x, y, offset):
        """Height above `offset` and gradient at local (x, y): float32, world-consistent."""
        (gx, gy), (kx, ky), (px, py) = self.grade, self.wavenumber, self.phase
        cx, cy, cz = offset
        ax = kx * x + np.float32(kx * cx + px)
        ay = ky * y + np.float32(ky * cy + py)
        sx, sy, cxs, cys = np.sin(ax), np.sin(ay), np.cos(ax), np.cos(ay)
        h = gx * x + gy * y + np.float32(gx * cx + gy * cy - cz) + self.amp_m * sx * sy
        return h, gx + self.amp_m * kx * cxs * sy, gy + self.amp_m * ky * sx * cys

    def _intersect(self, ox, oy, oz, dx, dy, dz, t, offset):
        """Newton steps onto the road surface from the mean plane; the sidewalk top and the
        kerb face follow from the last step without more trigonometry."""
        cx, cy, _ = offset
        for _ in range(2):
            h, gx, gy = self._local_bag(ox + t * dx, oy + t * dy, offset)
            fp = np.minimum(dz - gx * dx - gy * dy, -1e-6)
            t = t - (oz + t * dz - h) / fp
        t_road = t
        t_walk = t_road + self.kerb_m / fp  # the raised surface is parallel, kerb_m higher
        on_walk = self.in_block(ox + t_walk * dx + cx, oy + t_walk * dy + cy)
        rx, ry = ox + t_road * dx + cx, oy + t_road * dy + cy  # world xy (float32: ~0.1 mm)
        kerb = ~on_walk & self.in_block(rx, ry)
        # Kerb face: where the ray enters the block rectangle between the two surfaces.
        P, w = self.pitch_m, self.road_half_m
        bx, by = np.floor(rx / P) * P - cx, np.floor(ry / P) * P - cy
        with np.errstate(divide="ignore", invalid="ignore"):
            enter_x = np.minimum((bx + w - ox) / dx, (bx + P - w - ox) / dx)
            enter_y = np.minimum((by + w - oy) / dy, (by + P - w - oy) / dy)
        t_kerb = np.clip(np.maximum(enter_x, enter_y), t_walk, t_road)
        t = np.where(on_walk, t_walk, np.where(kerb, t_kerb, t_road))
        t = np.where(t > 0, t, np.inf)
        surface = np.where(on_walk, SIDEWALK, np.where(kerb, KERB, ROAD)).astype(np.int8)
        inv = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
        face_x = enter_x >= enter_y
        nx = np.where(kerb, np.where(face_x, -np.sign(dx), 0.0), -gx * inv)
        ny = np.where(kerb, np.where(face_x, 0.0, -np.sign(dy)), -gy * inv)
        nz = np.where(kerb, 0.0, inv)
        return t, (nx, ny, nz), surface

    def _intersect_rough(self, o: tuple, d: tuple, offset: np.ndarray, max_range_m: float,
                         step_m: float = 1.0, halvings: int = 10, chunk: int = 8192):
        """`intersect` for rough ground: the first crossing of the surface along each ray.

        Each ray is sampled every <= `step_m` between the ranges where it enters and leaves the
        band that holds the whole surface (the mean plane +- every relief term); the first
        bracket that goes under the surface is bisected `halvings` times and finished by one
        secant step. A crossing where the surface height jumps by the kerb is the kerb face.
        Shadows behind bump crests follow; a crest that a grazing ray clips for less than a
        step is missed (that ray returns from behind it, still on the surface).
        """
        cx, cy, cz = (float(v) for v in offset)
        ox, oy, oz = (np.asarray(a, np.float64) for a in o)
        dx, dy, dz = (np.asarray(a, np.float64) for a in d)
        gx0, gy0 = self.grade
        band = self.amp_m + self.bump_m
        hi, lo = band + self.crown_m + self.kerb_m, -band
        q0 = oz + cz - gx0 * (ox + cx) - gy0 * (oy + cy)  # ray height over the mean plane at t=0
        fp0 = dz - gx0 * dx - gy0 * dy
        n = len(dx)
        t = np.full(n, np.inf, np.float32)
        nx, ny, nz = np.zeros(n, np.float32), np.zeros(n, np.float32), np.ones(n, np.float32)
        surface = np.zeros(n, np.int8)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_enter = np.maximum((hi - q0) / fp0, 0.0)
            t_leave = np.minimum((lo - q0) / fp0, 1.02 * max_range_m)
        idx = np.flatnonzero((fp0 < -1e-4) & (t_enter < t_leave))
        for start in range(0, len(idx), chunk):
            k = idx[start:start + chunk]
            rx, ry, rz = ox[k] + cx, oy[k] + cy, oz[k] + cz
            ux, uy, uz = dx[k], dy[k], dz[k]
            t0, span = t_enter[k], t_leave[k] - t_enter[k]
            ns = np.ceil(span / step_m).astype(np.int64) + 1  # samples per ray, both ends in
            row = np.repeat(np.arange(len(k)), ns)
            j = np.arange(int(ns.sum())) - np.repeat(np.cumsum(ns) - ns, ns)
            ts = t0[row] + span[row] * (j / (ns[row] - 1))
            under = np.flatnonzero(self._below(rx, ry, rz, ux, uy, uz, row, ts) <= 0)
            rows, at = np.unique(row[under], return_index=True)  # first sample under, per ray
            first = under[at]
            k = k[rows]
            a, b = ts[first - 1], ts[first]  # sample 0 is above the band: first >= 1
            rx, ry, rz, ux, uy, uz = (v[rows] for v in (rx, ry, rz, ux, uy, uz))
            every = np.arange(len(k))

            def below(tt):
                return self._below(rx, ry, rz, ux, uy, uz, every, tt)

            for _ in range(halvings):
                m = 0.5 * (a + b)
                go_under = below(m) <= 0
                a, b = np.where(go_under, a, m), np.where(go_under, m, b)
            fa, fb = below(a), below(b)
            kerb = (fa - fb) > 0.5 * self.kerb_m
            with np.errstate(divide="ignore", invalid="ignore"):
                secant = a + (b - a) * fa / (fa - fb)
            tk = np.where(kerb | ~np.isfinite(secant), b, np.clip(secant, a, b))
            px, py = rx + tk * ux, ry + tk * uy
            walk = ~kerb & self.in_block(px, py)
            _, gx, gy = self.base_and_gradient(px, py)
            inv = 1.0 / np.sqrt(1.0 + gx * gx + gy * gy)
            P, w = self.pitch_m, self.road_half_m
            fx, fy = px - np.floor(px / P) * P, py - np.floor(py / P) * P
            face_x = (np.minimum(np.abs(fx - w), np.abs(fx - (P - w))) <
                      np.minimum(np.abs(fy - w), np.abs(fy - (P - w))))
            t[k] = tk
            nx[k] = np.where(kerb, np.where(face_x, -np.sign(ux), 0.0), -gx * inv)
            ny[k] = np.where(kerb, np.where(face_x, 0.0, -np.sign(uy)), -gy * inv)
            nz[k] = np.where(kerb, 0.0, inv)
            surface[k] = np.where(kerb, KERB, np.where(walk, SIDEWALK, ROAD))
        return t, (nx, ny, nz), surface

    def _below(self, rx, ry, rz, ux, uy, uz, row, tt):
        """Height of rays `row` over the surface at ranges `tt` (both (S,)); rays o + t u."""
        return rz[row] + tt * uz[row] - self.height(rx[row] + tt * ux[row],
                                                    ry[row] + tt * uy[row])

    def marking(self, x, y):
        """True on painted lines: a centre line and dashed lane dividers, not in junctions."""
        P, w = self.pitch_m, self.road_half_m
        lx, ly = x - np.round(x / P) * P, y - np.round(y / P) * P
        on_x_road = (np.abs(ly) < w) & (np.abs(lx) > w)
        on_y_road = (np.abs(lx) < w) & (np.abs(ly) > w)
        dash_x, dash_y = x - np.floor(x / 9.0) * 9.0 < 3.0, y - np.floor(y / 9.0) * 9.0 < 3.0
        line_x = (np.abs(ly) < 0.08) | ((np.abs(np.abs(ly) - 3.5) < 0.07) & dash_x)
        line_y = (np.abs(lx) < 0.08) | ((np.abs(np.abs(lx) - 3.5) < 0.07) & dash_y)
        return (on_x_road & line_x) | (on_y_road & line_y)


@dataclass(frozen=True)
class StaticObject:
    """A labelled object that does not move (a parked car)."""

    shape: Shape
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float


@dataclass(frozen=True)
class World:
    ground: Ground
    static: Prims  # background structure and parked cars (owner = index into `objects`)
    objects: list[StaticObject]


_DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def _right(u):
    return np.array([u[1], -u[0]])


def drive_route(rng: np.random.Generator, node_ij: tuple[int, int], dir_index: int,
                back_m: float, length_m: float, turn_prob: float, lane_offset_m: float,
                cfg: WorldConfig) -> Path:
    """A lane-following route through the road grid, starting `back_m` before a junction."""
    P, w = cfg.block_pitch_m, cfg.road_half_width_m
    node = np.array(node_ij, np.float64) * P
    u = _DIRS[dir_index % 4]
    corners = [node - back_m * u + lane_offset_m * _right(u)]
    radii = [0.0]
    travelled = back_m
    while travelled < length_m + P:
        choice = rng.random()
        if choice < turn_prob and travelled > 15.0:
            left = choice < turn_prob / 2
            dir_index = (dir_index + (1 if left else -1)) % 4
            u_out = _DIRS[dir_index]
            corners.append(node + lane_offset_m * (_right(u) + _right(u_out)))
            radii.append(min(10.0, w + lane_offset_m - 0.5) if left
                         else min(6.0, w - lane_offset_m - 0.3))
            u = u_out
        node = node + P * u
        travelled += P
    corners.append(node + lane_offset_m * _right(u))
    radii.append(0.0)
    return path_from_corners(np.array(corners), np.array(radii))


def pose_rows(local: np.ndarray, x, y, z, yaw, owner: int, porous: bool) -> list[tuple]:
    """Rows for `Prims.from_rows` of a shape's local primitives posed at (x, y, z, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rows = []
    for kind, lx, ly, lz, hx, hy, hz, lyaw, refl in local:
        rows.append((kind, x + c * lx - s * ly, y + s * lx + c * ly, z + lz, hx, hy, hz,
                     yaw + lyaw, refl, owner, porous))
    return rows


def _edges(x0, y0, x1, y1):
    """(origin, along, inward) of the four kerbs of a block; inward = left of along."""
    return [((x0, y0), (1, 0)), ((x1, y1), (-1, 0)), ((x0, y1), (0, -1)), ((x1, y0), (0, 1))]


def _frontage(rng, cfg: WorldConfig, ground: Ground, o, a, length, rows, objects):
    a = np.asarray(a, np.float64)
    o = np.asarray(o, np.float64)
    n = np.array([-a[1], a[0]])
    yaw = float(np.arctan2(a[1], a[0]))
    sw = cfg.sidewalk_width_m

    def at(u, w):
        p = o + u * a + w * n
        return p[0], p[1], float(ground.height(p[0], p[1]))

    def add(kind, u, w, z_bottom_off, hx, hy, hz, yaw_, refl, porous=False, owner=-1):
        x, y, zg = at(u, w)
        rows.append((kind, x, y, zg + z_bottom_off + hz, hx, hy, hz, yaw_, refl, owner, porous))

    u = rng.uniform(0, 5)
    while u < length - 8:  # building frontage
        slot = rng.uniform(10, 35)
        slot = min(slot, length - u)
        depth, setback = rng.uniform(8, 25), rng.uniform(*cfg.building_setback_m)
        r = rng.random()
        if r < cfg.building_prob:
            height = rng.uniform(4, 12) if rng.random() < 0.6 else rng.uniform(12, 35)
            add(BOX, u + slot / 2, sw + setback + depth / 2, -1.0, slot / 2, depth / 2,
                (height + 1.0) / 2, yaw, rng.uniform(0.15, 0.6))
        elif r < cfg.building_prob + 0.1:
            add(BOX, u + slot / 2, sw + 0.3, -0.2, slot / 2, 0.12, rng.uniform(0.6, 1.3), yaw,
                rng.uniform(0.2, 0.5))  # wall or fence
        elif r < cfg.building_prob + 0.2:
            add(ELLIPSOID, u + slot / 2, sw + 0.8, 0.0, slot / 2, 0.7, rng.uniform(0.5, 1.0),
                yaw, rng.uniform(0.3, 0.5), porous=True)  # hedge
        u += slot + rng.uniform(1, 8)
    for u in np.arange(6.0, length - 6.0, cfg.tree_spacing_m):  # street trees
        if rng.random() < cfg.tree_skip_prob:
            continue
        u = u + rng.uniform(-2, 2)
        trunk = rng.uniform(*cfg.tree_trunk_m)
        r = rng.uniform(0.12, 0.25)
        add(CYLINDER, u, 1.5, -0.1, r, r, (trunk + 0.1) / 2, 0.0, 0.3)
        ch, cw = rng.uniform(*cfg.tree_crown_half_height_m), rng.uniform(*cfg.tree_crown_radius_m)
        # The crown hangs out over the road (negative w) but keeps the trunk's height.
        x, y, _ = at(u, 1.5 - cfg.tree_overhang_m)
        zt = at(u, 1.5)[2]
        rows.append((ELLIPSOID, x, y, zt + trunk - 0.3 * ch + ch, cw,
                     cw * rng.uniform(0.8, 1.0), ch, yaw, rng.uniform(0.3, 0.5), -1, True))
    for u in np.arange(5.0, length - 3.0, cfg.pole_spacing_m):  # street lights
        h = rng.uniform(6, 9)
        add(CYLINDER, u, 0.5, -0.1, 0.1, 0.1, (h + 0.1) / 2, 0.0, 0.5)
        add(BOX, u, -0.75, h - 0.15, 0.06, 1.25, 0.08, yaw, 0.5)
    for _ in range(rng.poisson(cfg.furniture_per_100m * length / 100)):
        u, w, kind = rng.uniform(8, length - 8), rng.uniform(0.8, 3.5), rng.integers(0, 6)
        if kind == 0:  # bin
            add(CYLINDER, u, w, 0.0, 0.3, 0.3, 0.5, 0.0, 0.3)
        elif kind == 1:  # bench
            add(BOX, u, w, 0.0, 0.9, 0.25, 0.4, yaw, 0.35)
        elif kind == 2:  # bollard
            add(CYLINDER, u, 0.4, 0.0, 0.1, 0.1, 0.45, 0.0, 0.6)
        elif kind == 3:  # sign: post + retro-reflective plate
            add(CYLINDER, u, 0.4, 0.0, 0.04, 0.04, 1.2, 0.0, 0.5)
            add(BOX, u, 0.4, 2.4, 0.03, 0.35, 0.35, yaw + np.pi / 2, 0.95)
        elif kind == 4:  # bus shelter
            add(BOX, u, 2.5, 0.0, 2.0, 0.75, 1.25, yaw, 0.25)
        else:  # hydrant
            add(CYLINDER, u, w, 0.0, 0.15, 0.15, 0.35, 0.0, 0.5)
    for u in np.arange(14.0, length - 14.0, 6.5):  # parking strip
        if rng.random() >= cfg.parked_car_prob:
            continue
        shape = make_shape("parked_car", rng)
        x, y, _ = at(u, PARKING_OFFSET_M - cfg.road_half_width_m)
        zg = float(ground.base(x, y))
        car_yaw = yaw + np.pi + rng.normal(0, 0.03)
        owner = len(objects)
        objects.append(StaticObject(shape, float(x), float(y), zg, float(car_yaw)))
        rows.extend(pose_rows(shape.local, x, y, zg, car_yaw, owner, False))


def build_world(cfg: WorldConfig, rng: np.random.Generator, route_xy: np.ndarray) -> World:
    """The ground and the static structure of every block within `area_margin_m` of the route."""
    # Python floats, not numpy scalars: numpy 2 promotes float32 arrays by numpy scalars.
    ground = Ground(
        grade=tuple(float(v) for v in rng.uniform(-cfg.max_slope, cfg.max_slope, 2) * 0.7),
        amp_m=float(cfg.undulation_m),
        wavenumber=tuple(float(v) for v in 2 * np.pi / rng.uniform(150, 300, 2)),
        phase=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 2)), pitch_m=cfg.block_pitch_m,
        road_half_m=cfg.road_half_width_m, kerb_m=cfg.kerb_height_m,
        crown_m=float(cfg.road_crown_m), bump_m=float(cfg.bump_m),
    )
    if cfg.bump_m > 0:  # drawn only for bumpy worlds, so other worlds keep their draws
        ground = dataclasses.replace(
            ground,
            bump_wavenumber=tuple(float(v) for v in 2 * np.pi / rng.uniform(
                *cfg.bump_wavelength_m, 2)),
            bump_phase=tuple(float(v) for v in rng.uniform(0, 2 * np.pi, 2)))
    P, w, m = cfg.block_pitch_m, cfg.road_half_width_m, cfg.area_margin_m
    lo = np.floor((route_xy.min(axis=0) - m) / P).astype(int)
    hi = np.floor((route_xy.max(axis=0) + m) / P).astype(int)
    rows: list[tuple] = []
    objects: list[StaticObject] = []
    for bi in range(lo[0], hi[0] + 1):
        for bj in range(lo[1], hi[1] + 1):
            x0, y0, x1, y1 = bi * P + w, bj * P + w, (bi + 1) * P - w, (bj + 1) * P - w
            cx = np.clip(route_xy[:, 0], x0, x1)
            cy = np.clip(route_xy[:, 1], y0, y1)
            if np.min(np.hypot(route_xy[:, 0] - cx, route_xy[:, 1] - cy)) > m:
                continue
            for o, a in _edges(x0, y0, x1, y1):
                _frontage(rng, cfg, ground, o, a, P - 2 * w, rows, objects)
    return World(ground, Prims.from_rows(rows), objects)
