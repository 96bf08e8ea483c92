"""Hand-built simulator scenes for the physics tests: flat ground, a wall, scripted motions."""

from __future__ import annotations

import numpy as np

from workbench.sim.config import SensorConfig
from workbench.sim.ego import base_from_sensor
from workbench.sim.movers import Movers
from workbench.sim.paths import Trajectories
from workbench.sim.presets import preset_config
from workbench.sim.raycast import BOX, Prims
from workbench.sim.scene import Scene
from workbench.sim.shapes import make_shape
from workbench.sim.world import Ground, World

T0_S, T1_S, DT_S = -1.0, 3.0, 0.01


BEAMS, FOV_DEG = 32, 25.0


def sensor(columns: int = 1440, noise: bool = False) -> SensorConfig:
    """A small 32-beam sensor (-15..+10 deg), noise-free unless asked."""
    return SensorConfig(
        "test-32", tuple(np.linspace(-15.0, -15.0 + FOV_DEG, BEAMS).tolist()), columns=columns,
        max_range_m=80.0, range_noise_m=0.02 if noise else 0.0,
        dropout_prob=0.01 if noise else 0.0, intensity_noise=0.02 if noise else 0.0)


def flat_ground() -> Ground:
    # Blocks a 100 km apart: everything within reach is road at z = 0.
    return Ground((0.0, 0.0), 0.0, (1.0, 1.0), (0.0, 0.0), 1e5, 5e4, 0.15)


def wall_rows(x_m: float, width_m: float = 60.0, height_m: float = 8.0) -> list[tuple]:
    """A 0.3 m thick wall whose near face is the plane x = `x_m`."""
    return [(BOX, x_m + 0.15, 0.0, height_m / 2, 0.15, width_m / 2, height_m / 2, 0.0, 0.4, -1,
             False)]


def arc(speed_mps: float, yaw_rate_rps: float, heading0: float = 0.0,
        start=(0.0, 0.0)) -> Trajectories:
    """One agent moving at constant speed and yaw rate (a straight line when the rate is 0)."""
    t = np.arange(T0_S, T1_S + DT_S / 2, DT_S)
    h = heading0 + yaw_rate_rps * t
    if abs(yaw_rate_rps) < 1e-12:
        x = start[0] + speed_mps * t * np.cos(heading0)
        y = start[1] + speed_mps * t * np.sin(heading0)
    else:
        r = speed_mps / yaw_rate_rps
        x = start[0] + r * (np.sin(h) - np.sin(heading0))
        y = start[1] - r * (np.cos(h) - np.cos(heading0))
    one = np.ones_like(t)
    return Trajectories(T0_S, DT_S, x[None], y[None], h[None], speed_mps * one[None],
                        yaw_rate_rps * one[None])


def stack(trajs: list[Trajectories]) -> Trajectories:
    if not trajs:
        z = np.zeros((0, int(round((T1_S - T0_S) / DT_S)) + 1))
        return Trajectories(T0_S, DT_S, z, z, z, z, z)
    return Trajectories(T0_S, DT_S, *(np.concatenate([getattr(t, f) for t in trajs]) for f in (
        "x_m", "y_m", "heading_rad", "speed_mps", "yaw_rate_rps")))


def scene(ego: Trajectories, static_rows: list[tuple] = (), movers: list[tuple] = (),
          sensor_cfg: SensorConfig | None = None, duration_s: float = 0.3, seed: int = 0,
          ) -> Scene:
    """A scene on flat ground; `movers` = [(class, Trajectories)]."""
    cfg = preset_config("train", seed=seed, duration_s=duration_s,
                        sensor=sensor_cfg or sensor())
    rng = np.random.default_rng(seed)
    shapes = [make_shape(cls, rng) for cls, _ in movers]
    local = np.concatenate([s.local for s in shapes]) if shapes else np.zeros((0, 9))
    prim_mover = np.concatenate([np.full(len(s.local), i) for i, s in enumerate(shapes)]) \
        if shapes else np.zeros(0, np.int64)
    mv = Movers(tuple(c for c, _ in movers),
                np.stack([s.size_m for s in shapes]) if shapes else np.zeros((0, 3)),
                local, prim_mover.astype(np.int64), np.zeros(len(local), bool),
                stack([t for _, t in movers]), owner_offset=0)
    world = World(flat_ground(), Prims.from_rows(list(static_rows)), [])
    return Scene(cfg, world, ego, mv, base_from_sensor(cfg.sensor))
