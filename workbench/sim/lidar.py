"""Ray-cast LiDAR: one rotating sweep of a scene, vectorised over rays (no loop over rays).

Timing model (the skew that untwisting corrects): column `c` fires at `c / C` of the period
after the scan start (the header stamp). Each column's ray origins and directions come from the
ego pose at its own fire time, exactly. Movers are posed at `time_slices` instants per sweep
(the middle of each slice of columns), which bounds the error on a mover at
`speed * period / (2 * time_slices)`: 2.8 cm at 20 m/s with 36 slices at 10 Hz.

Culling: every primitive's oriented box is projected into the sensor frame (scan-middle pose,
padded for the ego's and the mover's motion during the sweep) to a window of columns x beams;
only the rays in that window are tested. Windows of movers are split by time slice. All
(primitive, ray) candidate pairs are tested at once per primitive kind; the nearest hit per ray
wins (`np.minimum.at`), so objects occlude each other and the ground.

Returns: range noise (Gaussian), random dropouts, a reflectivity-dependent detection range and
intensity `refl * (0.25 + 0.75 cos(incidence))` + noise, clipped to [0, 1] like KITTI's
reflectance. Point coordinates are in the sensor frame at each point's own fire time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from readers.transforms import invert
from workbench.sim.config import SensorConfig
from workbench.sim.movers import rigid_velocity
from workbench.sim.raycast import CYLINDER, ELLIPSOID, BOX, Prims, intersect, normals
from workbench.sim.scene import Scene
from workbench.sim.world import KERB, ROAD, SIDEWALK

__all__ = ["Scan", "make_scan", "SweepPoints", "simulate_sweep"]

_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
_GROUND_REFL = np.zeros(3)
_GROUND_REFL[[ROAD, SIDEWALK, KERB]] = (0.12, 0.25, 0.3)
_MARKING_REFL = 0.65
_DISTANCE_BANDS = ((-np.inf, 12.0), (12.0, 30.0), (30.0, 60.0), (60.0, np.inf))


@dataclass(frozen=True)
class Scan:
    """A sensor's fixed ray geometry. Columns in firing order, beams by ring (lowest first)."""

    sensor: SensorConfig
    azimuth_rad: np.ndarray  # (C,)
    elevation_rad: np.ndarray  # (B,) ascending
    ring_beam: np.ndarray  # (B,) index into the config's table of ring r
    fire_frac: np.ndarray  # (C,) fire time / period
    slices: int
    dir_sensor: np.ndarray  # (C * B, 3) unit directions in the sensor frame, ray = c * B + b

    @property
    def columns(self) -> int:
        return len(self.azimuth_rad)

    @property
    def beams(self) -> int:
        return len(self.elevation_rad)


def _take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows `idx` of `a`: np.take is ~10x faster than fancy indexing for row gathers."""
    return np.take(a, idx, axis=0)


def make_scan(sensor: SensorConfig, slices: int) -> Scan:
    C = sensor.columns
    az = np.pi - 2 * np.pi * (np.arange(C) + 0.5) / C  # clockwise, starting behind the car
    table = np.radians(np.asarray(sensor.beam_elevations_deg, np.float64))
    order = np.argsort(table, kind="stable")
    el = table[order]
    d = np.stack([np.cos(el)[None, :] * np.cos(az)[:, None],
                  np.cos(el)[None, :] * np.sin(az)[:, None],
                  np.broadcast_to(np.sin(el)[None, :], (C, len(el)))], axis=-1)
    return Scan(sensor, az, el, order, np.arange(C) / C, slices,
                d.reshape(-1, 3).astype(np.float32))


@dataclass(frozen=True)
class SweepPoints:
    """One sweep's returns in firing order (N rows) with per-point ground truth."""

    xyz: np.ndarray  # (N, 3) float32, sensor frame at each point's fire time
    intensity: np.ndarray  # (N,) float32 in [0, 1]
    ring: np.ndarray  # (N,) uint16
    time_offset_ns: np.ndarray  # (N,) uint32 from the header stamp (the scan start)
    velocity: np.ndarray  # (N, 3) float32 m/s over the ground, sensor axes at the stamp
    owner: np.ndarray  # (N,) int32 object index, -1 = static background
    world_from_sensor: np.ndarray  # (4, 4) at the stamp
    ground: np.ndarray  # (N,) bool: a return from the terrain (road, kerb face, sidewalk)


def _windows(p: Prims, half: np.ndarray, sensor_from_world: np.ndarray, pad_az, pad_el,
             scan: Scan):
    """Column start (unwrapped, in [0, C)), column count, beam start, beam count per primitive."""
    C = scan.columns
    R, t = sensor_from_world[:3, :3], sensor_from_world[:3, 3]
    c, s = np.cos(p.yaw)[:, None], np.sin(p.yaw)[:, None]
    loc = _CORNERS[None] * half[:, None, :]  # (n, 8, 3)
    corners = np.stack([c * loc[..., 0] - s * loc[..., 1], s * loc[..., 0] + c * loc[..., 1],
                        loc[..., 2]], axis=-1) + p.center[:, None, :]
    cs = corners @ R.T + t  # (n, 8, 3) sensor frame
    cen = p.center @ R.T + t
    az0 = np.arctan2(cen[:, 1], cen[:, 0])
    daz = np.angle(np.exp(1j * (np.arctan2(cs[..., 1], cs[..., 0]) - az0[:, None])))
    lo, hi = daz.min(axis=1) - pad_az, daz.max(axis=1) + pad_az
    # Horizontal distance from the sensor to the footprint (in the primitive's frame).
    sensor_w = invert(sensor_from_world)[:3, 3]
    q = sensor_w[None, :2] - p.center[:, :2]
    qx = np.abs(c[:, 0] * q[:, 0] + s[:, 0] * q[:, 1])
    qy = np.abs(c[:, 0] * q[:, 1] - s[:, 0] * q[:, 0])
    rho_min = np.hypot(np.maximum(qx - half[:, 0], 0), np.maximum(qy - half[:, 1], 0))
    rho_max = np.hypot(cs[..., 0], cs[..., 1]).max(axis=1)
    zmin, zmax = cs[..., 2].min(axis=1), cs[..., 2].max(axis=1)
    el_hi = np.where(zmax > 0, np.arctan2(zmax, rho_min), np.arctan2(zmax, rho_max)) + pad_el
    el_lo = np.where(zmin > 0, np.arctan2(zmin, rho_max), np.arctan2(zmin, rho_min)) - pad_el
    scale = C / (2 * np.pi)
    c_lo = np.floor((np.pi - (az0 + hi)) * scale - 0.5).astype(np.int64)
    c_hi = np.ceil((np.pi - (az0 + lo)) * scale - 0.5).astype(np.int64)
    nc = c_hi - c_lo + 1
    full = (rho_min < 0.5) | (nc >= C)
    c_lo = np.where(full, 0, np.mod(c_lo, C))
    nc = np.where(full, C, nc)
    b_lo = np.searchsorted(scan.elevation_rad, el_lo, side="left")
    nb = np.searchsorted(scan.elevation_rad, el_hi, side="right") - b_lo
    return c_lo, nc, b_lo, np.maximum(nb, 0), rho_min


def _split_by_slice(c_lo, nc, scan: Scan):
    """Cut windows at time-slice boundaries: (window index, slice, column start, count)."""
    C, S = scan.columns, scan.slices
    u_lo = c_lo * S // C
    u_hi = (c_lo + nc - 1) * S // C
    n = u_hi - u_lo + 1
    w = np.repeat(np.arange(len(c_lo)), n)
    u = u_lo[w] + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    start = -((-u * C) // S)
    stop = -((-(u + 1) * C) // S)  # exclusive
    a = np.maximum(c_lo[w], start)
    b = np.minimum(c_lo[w] + nc[w], stop)
    return w, np.mod(u, S), a, b - a


def _pairs(c_lo, nc, b_lo, nb, scan: Scan):
    """All (window, ray) candidates: window index (P,), column (P,), ray index (P,)."""
    cnt = nc * nb
    wid = np.repeat(np.arange(len(cnt)), cnt)
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    nbw = nb[wid]
    col = np.mod(c_lo[wid] + k // nbw, scan.columns)
    return wid, col, col * scan.beams + b_lo[wid] + k % nbw


def simulate_sweep(scene: Scene, scan: Scan, t0_s: float, rng: np.random.Generator,
                   ) -> SweepPoints:
    """The sweep whose scan starts at `t0_s` (s since the log's first stamp)."""
    sensor = scan.sensor
    C, B, S = scan.columns, scan.beams, scan.slices
    period = 1.0 / sensor.rate_hz
    max_r = sensor.max_range_m
    wfs = scene.world_from_sensor(t0_s + scan.fire_frac * period)  # (C, 4, 4) per column
    mid = wfs[C // 2]
    # Rays live in float32 in a frame translated to the scan-middle sensor position `centre`
    # (mm precision to the max range, half the memory traffic); ray r = c * B + b.
    centre = mid[:3, 3].copy()
    origin = (wfs[:, :3, 3] - centre).astype(np.float32)  # (C, 3)
    # Each column's beams rotated by the column's own pose:
    # d = cos(el) (cos(az) R e_x + sin(az) R e_y) + sin(el) R e_z.
    rot = wfs[:, :3, :3]
    h_dir = (np.cos(scan.azimuth_rad)[:, None] * rot[:, :, 0] +
             np.sin(scan.azimuth_rad)[:, None] * rot[:, :, 1]).astype(np.float32)
    z_dir = rot[:, :, 2].astype(np.float32)
    ce = np.cos(scan.elevation_rad).astype(np.float32)[None, :]
    se = np.sin(scan.elevation_rad).astype(np.float32)[None, :]
    d = tuple((ce * h_dir[:, i:i + 1] + se * z_dir[:, i:i + 1]).reshape(-1) for i in range(3))
    o_ray = tuple(np.repeat(origin[:, i], B) for i in range(3))
    depth, n_ground, surface = scene.world.ground.intersect(o_ray, d, centre, max_r)

    sfw = invert(mid)
    dpos = float(np.linalg.norm(origin[-1] - origin[0]))
    dyaw = abs(float(np.angle(np.exp(1j * (np.arctan2(wfs[-1, 1, 0], wfs[-1, 0, 0]) -
                                           np.arctan2(wfs[0, 1, 0], wfs[0, 0, 0]))))))

    # Static world (and parked cars): one window each for the whole sweep.
    st_prims = scene.world.static
    dist = np.linalg.norm(st_prims.center - centre, axis=1)
    near = np.flatnonzero(dist - np.linalg.norm(st_prims.half, axis=1) < max_r)
    st = st_prims.take(near)
    pad = dpos / 2 / np.maximum(dist[near], 1.0)
    sw = _windows(st, st.half, sfw, dyaw / 2 + pad + 1e-3, pad + 0.004, scan)

    # Movers: posed per time slice; windows from the scan middle, inflated by their motion.
    mv = scene.movers
    t_slices = t0_s + (np.arange(S) + 0.5) / S * period
    ms = mv.states(scene.world.ground, np.append(t_slices, t0_s + period / 2))
    m_mid = np.stack([ms["x"][:, -1], ms["y"][:, -1]], axis=1)
    m_near = np.linalg.norm(m_mid - centre[:2], axis=1) < max_r + 20.0
    prim_idx = np.flatnonzero(m_near[mv.prim_mover])
    posed_mid = mv.prims(ms, prim_idx, np.full(len(prim_idx), S))
    pm = mv.prim_mover[prim_idx]
    speed = np.hypot(ms["vx"][pm, -1], ms["vy"][pm, -1])
    reach = np.hypot(posed_mid.half[:, 0], posed_mid.half[:, 1]) + \
        np.hypot(*(posed_mid.center[:, :2] - m_mid[pm]).T)
    grow = (speed + np.abs(ms["yaw_rate"][pm, -1]) * reach) * period / 2 + 0.02
    inflated = posed_mid.half + np.stack([grow, grow, np.zeros_like(grow)], axis=1)
    mdist = np.linalg.norm(posed_mid.center - centre, axis=1)
    mpad = dpos / 2 / np.maximum(mdist, 1.0)
    mw = _windows(posed_mid, inflated, sfw, dyaw / 2 + mpad + 1e-3, mpad + 0.004, scan)
    w_idx, w_slice, m_clo, m_nc = _split_by_slice(mw[0], mw[1], scan)
    pieces = mv.prims(ms, prim_idx[w_idx], w_slice)

    prims = Prims.concat([st, pieces])
    c_lo = np.concatenate([sw[0], m_clo])
    nc = np.concatenate([sw[1], m_nc])
    b_lo = np.concatenate([sw[2], mw[2][w_idx]])
    nb = np.concatenate([sw[3], mw[3][w_idx]])
    slice_of = np.concatenate([np.full(len(st), -1), w_slice])
    # Lower bound of the range of any ray to a primitive (ray origins move by <= dpos / 2).
    d_min = (np.concatenate([sw[4], mw[4][w_idx]]) - dpos / 2 - 0.05).astype(np.float32)

    # Near to far, so that rays already stopped by the ground or nearer primitives are dropped
    # before the (costly) exact test: a candidate survives only if its ray's current depth
    # exceeds the primitive's lower-bound distance.
    winner = np.full(len(depth), -1, np.int64)
    live = (nc > 0) & (nb > 0)
    pc = [np.ascontiguousarray(prims.center[:, i] - centre[i], np.float32) for i in range(3)]
    ph = [np.ascontiguousarray(prims.half[:, i], np.float32) for i in range(3)]
    cos32, sin32 = np.cos(prims.yaw).astype(np.float32), np.sin(prims.yaw).astype(np.float32)
    oc = [np.ascontiguousarray(origin[:, i]) for i in range(3)]
    for lo_m, hi_m in _DISTANCE_BANDS:
        for kind in (BOX, CYLINDER, ELLIPSOID):
            sel = np.flatnonzero(live & (prims.kind == kind) & (d_min >= lo_m) & (d_min < hi_m))
            if not len(sel):
                continue
            wid, col, ray = _pairs(c_lo[sel], nc[sel], b_lo[sel], nb[sel], scan)
            wid = sel[wid]
            open_ = np.flatnonzero(depth[ray] > d_min[wid])
            wid, col, ray = wid[open_], col[open_], ray[open_]
            t_in, t_out = intersect(
                kind, tuple(oc[i][col] - pc[i][wid] for i in range(3)),
                tuple(d[i][ray] for i in range(3)), tuple(ph[i][wid] for i in range(3)),
                cos32[wid], sin32[wid])
            porous = prims.porous[wid] & np.isfinite(t_in)
            if porous.any():  # foliage: some rays pass, the rest return from inside the crown
                k = np.flatnonzero(porous)
                u = rng.random((2, len(k)), np.float32)
                depth_in = np.minimum(t_out[k] - t_in[k], 1.5)
                t_in[k] = np.where(u[0] < 0.35, np.inf, t_in[k] + 0.6 * u[1] * depth_in)
            hit = np.flatnonzero(t_in < depth[ray])
            if not len(hit):
                continue
            ray, t_in, wid = ray[hit], t_in[hit], wid[hit]
            np.minimum.at(depth, ray, t_in)
            won = t_in == depth[ray]
            winner[ray[won]] = wid[won]
    return _returns(scene, scan, rng, wfs[0], centre, origin, d, depth, winner, n_ground,
                    surface, prims, slice_of, ms)


def _returns(scene, scan, rng, stamp, centre, origin, d, depth, winner, n_ground, surface,
             prims, slice_of, ms) -> SweepPoints:
    """Intensity, dropouts, noise and ground truth of the rays that hit something."""
    sensor = scan.sensor
    B, max_r = scan.beams, sensor.max_range_m
    rays = np.flatnonzero((depth > sensor.min_range_m) & (depth < max_r))
    wr = winner[rays]
    col = rays // B
    r = depth[rays]
    dr = np.stack([d[i][rays] for i in range(3)], axis=1)  # (n, 3)
    p = _take(origin, col) + r[:, None] * dr  # (n, 3) local frame
    normal = [n_ground[i][rays] for i in range(3)]  # 1-D each: fast scatters below
    surf = surface[rays]
    mark = scene.world.ground.marking(p[:, 0] + centre[0], p[:, 1] + centre[1])
    refl = np.where(mark & (surf == ROAD), _MARKING_REFL, _GROUND_REFL[surf]).astype(np.float32)
    k_prim = np.flatnonzero(wr >= 0)
    wk = wr[k_prim]
    kinds = prims.kind[wk]
    for kind in (BOX, CYLINDER, ELLIPSOID):
        k = np.flatnonzero(kinds == kind)
        if len(k):
            w = wk[k]
            nk = normals(kind, _take(p, k_prim[k]).astype(np.float64),
                         _take(prims.center, w) - centre, _take(prims.half, w), prims.yaw[w])
            for i in range(3):  # 1-D scatters: row scatters are slow in numpy 2.x
                normal[i][k_prim[k]] = nk[:, i]
    refl[k_prim] = prims.refl[wk]
    cos_inc = np.abs(normal[0] * dr[:, 0] + normal[1] * dr[:, 1] + normal[2] * dr[:, 2])
    clean = refl * (0.25 + 0.75 * cos_inc)
    # Dark, grazing surfaces return only close by: detection range ~ sqrt(returned energy).
    r_detect = max_r * np.sqrt(np.clip(clean / 0.2, 0.02, 1.0))
    u = rng.random((2, len(rays)), np.float32)
    keep = np.flatnonzero((r < r_detect * (0.85 + 0.3 * u[0])) & (u[1] >= sensor.dropout_prob))
    rays, wr, clean, r, col = rays[keep], wr[keep], clean[keep], r[keep], col[keep]
    p = _take(p, keep)
    n = len(rays)
    r_noisy = r + rng.normal(0.0, sensor.range_noise_m, n).astype(np.float32)
    # Quantised like a driver's output: ~2 mm coordinates (1/512 m; range resolution of the
    # real units is 2-4 mm) and 8-bit intensity. It also lets zstd shrink the logs by ~40 %.
    xyz = np.round(_take(scan.dir_sensor, rays) * (r_noisy[:, None] * 512.0)) / 512.0
    intensity = np.round(255.0 * np.clip(
        clean + rng.normal(0.0, sensor.intensity_noise, n).astype(np.float32), 0, 1)) / 255.0

    # Ground truth: rigid velocity of the owning mover at the hit, in sensor axes at the stamp.
    owner = np.full(n, -1, np.int32)
    velocity = np.zeros((n, 3), np.float32)
    hit = np.flatnonzero(wr >= 0)
    owner[hit] = prims.owner[wr[hit]]
    moving = hit[slice_of[wr[hit]] >= 0]
    if len(moving):
        m = owner[moving] - scene.movers.owner_offset
        u_s = slice_of[wr[moving]]
        v = np.stack([ms["vx"][m, u_s], ms["vy"][m, u_s], ms["vz"][m, u_s]], axis=1)
        c = np.stack([ms["x"][m, u_s], ms["y"][m, u_s], ms["z"][m, u_s]], axis=1) - centre
        vm = rigid_velocity(v, ms["yaw_rate"][m, u_s], c, _take(p, moving).astype(np.float64))
        rs = stamp[:3, :3]  # world -> sensor axes at the stamp: R^T v per row
        vs = vm[:, :1] * rs[0] + vm[:, 1:2] * rs[1] + vm[:, 2:3] * rs[2]
        for i in range(3):
            velocity[moving, i] = vs[:, i]
    return SweepPoints(
        xyz=xyz.astype(np.float32), intensity=intensity.astype(np.float32),
        ring=(rays % B).astype(np.uint16),
        time_offset_ns=np.round(scan.fire_frac[col] * sensor.period_ns).astype(np.uint32),
        velocity=velocity, owner=owner, world_from_sensor=stamp, ground=wr < 0,
    )
