"""The ego vehicle: a lane-following route through the city and a speed plan with stops.

The ego drives the inner lane (1.75 m right of the centre line); its pose follows the ground:
base_link sits on the road surface under the car's centre, with roll and pitch from the
terrain gradient, so the sensor keeps its height over the local ground like a real car.
"""

from __future__ import annotations

import numpy as np

from readers.transforms import from_rt
from scipy.spatial.transform import Rotation

from workbench.sim.config import EgoConfig, SensorConfig, WorldConfig
from workbench.sim.paths import Path, SpeedPlan, Trajectories
from workbench.sim.world import LANE_OFFSETS_M, Ground, drive_route

__all__ = ["plan_ego", "poses_at", "base_from_sensor"]


def plan_ego(cfg: EgoConfig, world: WorldConfig, rng: np.random.Generator,
             duration_s: float) -> tuple[Path, SpeedPlan]:
    """A route long enough for `duration_s` at top speed and a speed plan over it."""
    path = drive_route(rng, (0, 0), int(rng.integers(0, 4)), rng.uniform(30, 70),
                       duration_s * cfg.max_speed_mps + 80.0, cfg.turn_prob, LANE_OFFSETS_M[0],
                       world)
    cruise = rng.uniform(0.65, 1.0) * cfg.max_speed_mps
    events: list[tuple[float, float]] = []
    if rng.random() < cfg.moving_start_prob:
        initial = cruise
    else:  # starts from standstill during the log
        initial = 0.0
        events.append((rng.uniform(0.2, 0.15 * duration_s + 0.3), cruise))
    if rng.random() < 0.6:
        events.append((rng.uniform(0.3, 0.6) * duration_s, rng.uniform(0.45, 1.0) *
                       cfg.max_speed_mps))
    if rng.random() < cfg.stop_prob:
        t_stop = rng.uniform(0.35, 0.7) * duration_s
        events.append((t_stop, 0.0))
        events.append((t_stop + rng.uniform(1.5, 3.5), cruise))
    events.sort()
    plan = SpeedPlan(tuple(t for t, _ in events), tuple(v for _, v in events), initial,
                     cfg.accel_mps2, cfg.decel_mps2, cfg.lateral_accel_mps2)
    return path, plan


def poses_at(traj: Trajectories, ground: Ground, t_s: np.ndarray) -> np.ndarray:
    """(T, 4, 4) `world_from_base` of agent 0 of `traj` at times `t_s` (T,)."""
    st = traj.at(t_s)
    x, y, yaw = st["x"][0], st["y"][0], st["yaw"][0]
    gx, gy = ground.gradient(x, y)
    up = np.stack([-gx, -gy, np.ones_like(x)], axis=1)
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(x)], axis=1)
    fwd -= np.sum(fwd * up, axis=1, keepdims=True) * up
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.cross(up, fwd)
    out = np.zeros((len(x), 4, 4))
    out[:, :3, 0], out[:, :3, 1], out[:, :3, 2] = fwd, left, up
    out[:, 0, 3], out[:, 1, 3], out[:, 2, 3] = x, y, ground.base(x, y)
    out[:, 3, 3] = 1.0
    return out


def base_from_sensor(sensor: SensorConfig) -> np.ndarray:
    """The static mount transform (4, 4) from the sensor's configured xyz and roll-pitch-yaw."""
    rot = Rotation.from_euler("xyz", sensor.mount_rpy_rad).as_matrix()
    return from_rt(rot, np.asarray(sensor.mount_xyz_m, np.float64))
