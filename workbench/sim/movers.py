"""Movers: every kind of moving thing, placed along the ego's route, with plausible kinematics.

Vehicles (car, truck, bus, construction machines) follow lanes through the road grid and turn at
junctions (kinematic bicycle model via `paths`); cyclists and scooters ride the road edge;
pedestrians, dogs, strollers (pushed), wheelchairs, carts (pushed) and animals walk the
sidewalks and sometimes cross; "odd" multi-primitive shapes go anywhere. Some start from
standstill or stop during the log. A mover's box centre moves along its path; its rigid velocity
at a point p is `v + yaw_rate * z x (p - c)` (`rigid_velocity`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.sim.config import TrafficConfig, WorldConfig
from workbench.sim.paths import Path, SpeedPlan, Trajectories, integrate, path_from_corners
from workbench.sim.raycast import Prims
from workbench.sim.shapes import Shape, make_shape
from workbench.sim.world import LANE_OFFSETS_M, Ground, drive_route

__all__ = ["Movers", "spawn_movers", "rigid_velocity"]

_VEHICLES = ("car", "truck", "bus", "construction")
_RIDERS = ("cyclist", "scooter")
# (min, max) cruise speed m/s, accel, decel.
_SPEED = {
    "car": (5.0, 20.0, 2.5, 4.0), "truck": (4.0, 13.0, 1.5, 3.0), "bus": (4.0, 12.0, 1.2, 2.5),
    "construction": (0.3, 2.5, 0.4, 1.0), "cyclist": (3.0, 8.0, 1.2, 2.5),
    "scooter": (2.0, 7.0, 1.2, 2.5), "pedestrian": (0.6, 2.2, 1.0, 1.5),
    "dog": (0.5, 4.0, 2.0, 3.0), "animal": (0.4, 6.0, 1.5, 2.5), "stroller": (0.5, 1.4, 0.6, 1.0),
    "wheelchair": (0.4, 1.5, 0.6, 1.0), "cart": (0.4, 1.4, 0.6, 1.0), "odd": (0.3, 10.0, 1.0, 2.0),
}


@dataclass(frozen=True)
class Movers:
    classes: tuple[str, ...]  # (M,)
    sizes_m: np.ndarray  # (M, 3)
    local: np.ndarray  # (Np, 9) primitives in their mover's frame (shapes.Shape.local rows)
    prim_mover: np.ndarray  # (Np,) index of the owning mover
    porous: np.ndarray  # (Np,)
    traj: Trajectories
    owner_offset: int  # mover m is object `owner_offset + m`

    def __len__(self) -> int:
        return len(self.classes)

    def states(self, ground: Ground, t_s: np.ndarray) -> dict[str, np.ndarray]:
        """Box states at times `t_s` (T,): x, y, z (box centre), yaw, vx, vy, vz, yaw_rate.

        Each (M, T); world frame, m, rad, m/s, rad/s.
        """
        st = self.traj.at(t_s)
        gx, gy = ground.gradient(st["x"], st["y"])
        st["z"] = ground.height(st["x"], st["y"]) + self.sizes_m[:, 2:3] / 2
        st["vz"] = gx * st["vx"] + gy * st["vy"]  # follows the terrain (kerb steps ignored)
        return st

    def prims(self, st: dict[str, np.ndarray], prim_idx: np.ndarray, time_idx: np.ndarray,
              ) -> Prims:
        """World primitives `prim_idx` (P,) posed at state column `time_idx` (P,) of `st`."""
        m = self.prim_mover[prim_idx]
        loc = self.local[prim_idx]
        x, y = st["x"][m, time_idx], st["y"][m, time_idx]
        z = st["z"][m, time_idx] - self.sizes_m[m, 2] / 2
        yaw = st["yaw"][m, time_idx]
        c, s = np.cos(yaw), np.sin(yaw)
        center = np.stack([x + c * loc[:, 1] - s * loc[:, 2], y + s * loc[:, 1] + c * loc[:, 2],
                           z + loc[:, 3]], axis=1)
        return Prims(center, loc[:, 4:7].copy(), yaw + loc[:, 7], loc[:, 0].astype(np.int8),
                     loc[:, 8].copy(), (self.owner_offset + m).astype(np.int32),
                     self.porous[prim_idx])


def rigid_velocity(v_xyz: np.ndarray, yaw_rate: np.ndarray, center: np.ndarray,
                   p: np.ndarray) -> np.ndarray:
    """(P, 3) velocity at points `p` of rigid bodies (centre velocity (P, 3), yaw rate (P,))."""
    out = v_xyz.copy()
    out[:, 0] -= yaw_rate * (p[:, 1] - center[:, 1])
    out[:, 1] += yaw_rate * (p[:, 0] - center[:, 0])
    return out


def _plan(rng, cls: str, traffic: TrafficConfig, duration_s: float, s0: float = 0.0):
    lo, hi, acc, dec = _SPEED[cls]
    lo, hi = max(lo, traffic.min_speed_mps), min(hi, traffic.max_speed_mps)
    cruise = rng.uniform(lo, max(lo, hi))
    # Drawn only where slow movers are asked for, so other traffic keeps its draws.
    if traffic.slow_prob > 0 and rng.random() < traffic.slow_prob:
        cruise = rng.uniform(*traffic.slow_speed_mps)
    events: list[tuple[float, float]] = []
    initial = cruise
    if rng.random() < traffic.start_prob:
        initial = 0.0
        events.append((rng.uniform(0.0, 0.6) * duration_s, cruise))
    if rng.random() < traffic.stop_prob:
        t_stop = rng.uniform(0.2, 0.8) * duration_s
        events.append((t_stop, 0.0))
        if rng.random() < 0.5:
            events.append((t_stop + rng.uniform(1.0, 4.0), cruise))
    events.sort()
    return SpeedPlan(tuple(t for t, _ in events), tuple(v for _, v in events), initial, acc,
                     dec, 3.0, s0)


def _walk_path(rng, cls: str, anchor: np.ndarray, road_axis: int, cfg: WorldConfig,
               traffic: TrafficConfig) -> Path:
    """A sidewalk path beside the road through `anchor`, sometimes crossing it; with
    `traffic.wall_walk_prob`, some keep to the back of the sidewalk, along the facades."""
    P, w = cfg.block_pitch_m, cfg.road_half_width_m
    along = np.eye(2)[road_axis] * rng.choice([-1.0, 1.0])
    across = np.eye(2)[1 - road_axis]
    centre = np.round(anchor[1 - road_axis] / P) * P
    side = rng.choice([-1.0, 1.0])
    lateral = w + rng.uniform(0.8, cfg.sidewalk_width_m - 0.5)
    wanders = cls in ("dog", "animal", "odd")
    if not wanders and traffic.wall_walk_prob > 0 and rng.random() < traffic.wall_walk_prob:
        lateral = w + cfg.sidewalk_width_m - rng.uniform(*traffic.wall_gap_m)
    start = anchor * np.eye(2)[road_axis] + across * (centre + side * lateral)
    start = start + along * rng.uniform(-45, 15)
    corners = [start]
    if wanders:  # dogs, animals and odd shapes roam
        for _ in range(40):
            step = corners[-1] + along * rng.uniform(3, 7) + across * rng.normal(0, 0.8)
            if cls == "dog":  # stays on its sidewalk
                lo, hi = sorted((side * (w + 0.5), side * (w + cfg.sidewalk_width_m - 0.3)))
            else:
                lo, hi = -(w + 4.0), w + 4.0
            lat = np.clip(step @ across - centre, lo, hi)
            step = step - across * (step @ across - centre - lat)
            corners.append(step)
        return path_from_corners(np.array(corners), 1.5)
    if rng.random() < 0.3:  # cross the road, then go on along the far side
        first = start + along * rng.uniform(5, 30)
        corners += [first, first - across * side * 2 * lateral]
        corners.append(corners[-1] + along * 150.0)
    else:
        corners.append(start + along * 200.0)
    return path_from_corners(np.array(corners), 1.0)


def spawn_movers(rng: np.random.Generator, traffic: TrafficConfig, world: WorldConfig,
                 ego_path: Path, ego: Trajectories, ego_reach_m: float, duration_s: float,
                 owner_offset: int) -> Movers:
    """`traffic.n_movers` movers near the first `ego_reach_m` of the ego's route.

    Movers that would come within reach of the ego car (the simulator does not model traffic
    interaction) are dropped, so the count can come out a little below `n_movers`.
    """
    names = [c for c, w in traffic.class_weights if w > 0]
    weights = np.array([w for _, w in traffic.class_weights if w > 0])
    classes: list[str] = []
    shapes: list[Shape] = []
    paths: list[Path] = []
    plans: list[SpeedPlan] = []
    P = world.block_pitch_m
    # Candidates beyond the count replace those dropped for crossing the ego's path.
    n_candidates = int(np.ceil(traffic.n_movers * 1.5)) if len(names) else 0
    primary = []  # candidate index of each mover (a pusher shares its cart's)
    for cand in range(n_candidates):
        cls = str(rng.choice(names, p=weights / weights.sum()))
        s = rng.uniform(0, min(ego_reach_m, ego_path.length_m))
        anchor = np.array([np.interp(s, ego_path.s_m, ego_path.xy_m[:, i]) for i in range(2)])
        heading = np.interp(s, ego_path.s_m, ego_path.heading_rad)
        road_axis = int(abs(np.sin(heading)) > abs(np.cos(heading)))
        shape = make_shape(cls, rng)
        on_road = cls in _VEHICLES or cls in _RIDERS or (cls == "odd" and rng.random() < 0.5)
        if on_road:
            node = tuple(np.round(anchor / P).astype(int))
            if cls in _RIDERS:
                lane = 6.3
            elif cls == "construction":
                lane = 6.0
            else:
                lane = float(rng.choice(LANE_OFFSETS_M, p=(0.3, 0.7)))  # ego keeps the inner
            path = drive_route(rng, node, int(rng.integers(0, 4)), rng.uniform(10, P - 15),
                               duration_s * 20.0 + 60.0, 0.4, lane, world)
            s0 = 0.0
        else:
            path = _walk_path(rng, cls, anchor, road_axis, world, traffic)
            s0 = 2.0
        classes.append(cls)
        shapes.append(shape)
        paths.append(path)
        plans.append(_plan(rng, cls, traffic, duration_s, s0))
        primary.append(cand)
        if cls in ("stroller", "cart"):  # someone pushes it, one step behind on the same path
            gap = shape.size_m[0] / 2 + 0.45
            pusher = make_shape("pedestrian", rng)
            pl = plans[-1]
            classes.append("pedestrian")
            shapes.append(pusher)
            paths.append(path)
            plans.append(SpeedPlan(pl.times_s, pl.targets_mps, pl.initial_mps, pl.accel_mps2,
                                   pl.decel_mps2, pl.lateral_accel_mps2, pl.s0_m - gap))
            primary.append(cand)
    t_end_s = ego.t0_s + ego.dt_s * (ego.x_m.shape[1] - 1)
    traj = integrate(paths, plans, ego.t0_s, t_end_s, dt_s=ego.dt_s)
    gap = np.hypot(traj.x_m[:, ::5] - ego.x_m[:, ::5], traj.y_m[:, ::5] - ego.y_m[:, ::5])
    radius = np.array([np.hypot(sh.size_m[0], sh.size_m[1]) / 2 for sh in shapes])
    clear = gap.min(axis=1, initial=np.inf) > radius + 3.0 if shapes else np.zeros(0, bool)
    primary_arr = np.asarray(primary, np.int64)
    # A candidate is kept whole (cart and pusher together) if all its movers stay clear.
    bad = np.unique(primary_arr[~clear])
    ok_cands = np.setdiff1d(np.unique(primary_arr), bad)[:traffic.n_movers]
    keep = np.flatnonzero(np.isin(primary_arr, ok_cands))
    classes = [classes[i] for i in keep]
    shapes = [shapes[i] for i in keep]
    traj = Trajectories(traj.t0_s, traj.dt_s, *(getattr(traj, f)[keep] for f in (
        "x_m", "y_m", "heading_rad", "speed_mps", "yaw_rate_rps")))
    if shapes:
        local = np.concatenate([sh.local for sh in shapes])
        prim_mover = np.concatenate([np.full(len(sh.local), i) for i, sh in enumerate(shapes)])
        sizes = np.stack([sh.size_m for sh in shapes])
    else:
        local, prim_mover, sizes = np.zeros((0, 9)), np.zeros(0, np.int64), np.zeros((0, 3))
    return Movers(tuple(classes), sizes, local, prim_mover.astype(np.int64),
                  np.zeros(len(local), bool), traj, owner_offset)
