"""A scene: the world, the ego trajectory and the movers of one log, built from a seed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workbench.sim.config import SimConfig
from workbench.sim.ego import base_from_sensor, plan_ego, poses_at
from workbench.sim.movers import Movers, spawn_movers
from workbench.sim.paths import Trajectories, integrate
from workbench.sim.presets import seed_sequence
from workbench.sim.world import World, build_world

__all__ = ["Scene", "build_scene", "TIME_MARGIN_S"]

# Trajectories cover the log plus this margin on both sides (TF is written over it too).
TIME_MARGIN_S = 0.5


@dataclass(frozen=True)
class Scene:
    config: SimConfig
    world: World
    ego: Trajectories  # one agent: the base_link
    movers: Movers
    base_from_sensor: np.ndarray  # (4, 4)

    def world_from_base(self, t_s: np.ndarray) -> np.ndarray:
        """(T, 4, 4) ego poses at times `t_s` (s since the first sweep's stamp)."""
        return poses_at(self.ego, self.world.ground, np.atleast_1d(t_s))

    def world_from_sensor(self, t_s: np.ndarray) -> np.ndarray:
        return self.world_from_base(t_s) @ self.base_from_sensor


def build_scene(config: SimConfig) -> Scene:
    """Deterministic in `config` (seeded from its preset's stream and its seed only)."""
    ss_world, ss_traffic, ss_ego = seed_sequence(config.preset, config.seed).spawn(3)
    t0, t1 = -TIME_MARGIN_S, config.duration_s + TIME_MARGIN_S + 0.2
    ego_path, ego_plan = plan_ego(config.ego, config.world, np.random.default_rng(ss_ego),
                                  config.duration_s)
    ego = integrate([ego_path], [ego_plan], t0, t1)
    reach = float(ego.speed_mps.sum() * ego.dt_s) + 60.0
    route = ego_path.xy_m[ego_path.s_m <= reach + config.world.area_margin_m * 0.25]
    world = build_world(config.world, np.random.default_rng(ss_world), route[::8])
    movers = spawn_movers(np.random.default_rng(ss_traffic), config.traffic, config.world,
                          ego_path, ego, reach, config.duration_s, len(world.objects))
    return Scene(config, world, ego, movers, base_from_sensor(config.sensor))
