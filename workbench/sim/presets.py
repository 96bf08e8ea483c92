"""Named presets: sensors (VLP-32C, HDL-64E, 128-beam Ouster-like) and scenes (train, benchmark,
demo, hard), plus the seed streams that keep the benchmark and hard logs held out from training.

Beam tables follow the manufacturers' data sheets: the HDL-64E (KITTI's sensor) has an upper
block of 32 lasers from +2.0 to -8.33 deg (~1/3 deg apart) and a lower block from -8.83 to
-24.33 deg (~1/2 deg apart); the VLP-32C (Argoverse 2 stacks two) has its non-uniform table
denser near the horizon; the OS1-128 spreads 128 beams uniformly over +-22.5 deg.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from readers.groundtruth import LABELLED_CLASSES
from workbench.errors import ConfigError
from workbench.sim.config import (
    EgoConfig, Preset, SensorConfig, SimConfig, TrafficConfig, WorldConfig, parse_enum,
)

__all__ = ["SensorPreset", "sensor_preset", "preset_config", "seed_sequence"]


class SensorPreset(enum.Enum):
    HDL64 = "hdl64"
    VLP32C = "vlp32c"
    OS128 = "os128"


_VLP32C_DEG = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
    -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333,
    1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
)
_HDL64_DEG = tuple(np.round(np.concatenate([
    np.linspace(-24.33, -8.83, 32), np.linspace(-8.33, 2.0, 32)]), 3).tolist())
_OS128_DEG = tuple(np.round(np.linspace(-22.5, 22.5, 128), 3).tolist())


def sensor_preset(name: str | SensorPreset, **overrides) -> SensorConfig:
    """The `SensorConfig` of a named sensor; `overrides` replace fields (e.g. `columns=900`)."""
    which = parse_enum(SensorPreset, name, "sensor")
    base = {
        # 0.173 deg at 10 Hz: ~133k rays, ~120k returns in a street (KITTI's density).
        SensorPreset.HDL64: SensorConfig("HDL-64E", _HDL64_DEG, columns=2083, max_range_m=120.0,
                                         range_noise_m=0.02, dropout_prob=0.01),
        SensorPreset.VLP32C: SensorConfig("VLP-32C", _VLP32C_DEG, columns=1800,
                                          max_range_m=200.0, range_noise_m=0.03,
                                          dropout_prob=0.01),
        SensorPreset.OS128: SensorConfig("OS1-128", _OS128_DEG, columns=1024, max_range_m=120.0,
                                         range_noise_m=0.03, dropout_prob=0.015),
    }[which]
    try:
        return dataclasses.replace(base, **overrides)
    except TypeError as e:
        raise ConfigError(f"bad sensor override: {e}") from None


# Disjoint seed streams: benchmark seed 7 never reproduces the world of train seed 7.
_STREAM_TAG = {Preset.TRAIN: 0x7A1, Preset.BENCHMARK: 0xBE9C, Preset.DEMO: 0xDE30,
               Preset.HARD: 0x4A2D}


def seed_sequence(preset: Preset, seed: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([_STREAM_TAG[preset], int(seed)])


def _unseen_weighted(traffic: TrafficConfig, factor: float) -> TrafficConfig:
    weights = tuple((c, w if c in LABELLED_CLASSES else w * factor)
                    for c, w in traffic.class_weights)
    return dataclasses.replace(traffic, class_weights=weights)


# The hard preset: the failure modes of real streets (docs/sim.md, "The hard preset").
_HARD_WORLD = WorldConfig(
    max_slope=0.06, kerb_height_m=0.2, road_crown_m=0.15, bump_m=0.08,
    building_setback_m=(0.0, 0.5), parked_car_prob=0.8,
    tree_spacing_m=8.0, tree_skip_prob=0.15, tree_trunk_m=(3.5, 4.5),
    tree_crown_radius_m=(3.0, 4.5), tree_crown_half_height_m=(0.9, 1.4), tree_overhang_m=2.5,
)
_HARD_EGO = EgoConfig(max_speed_mps=25.0, accel_mps2=3.0, decel_mps2=4.0, lateral_accel_mps2=3.5,
                      stop_prob=0.2, turn_prob=0.5, moving_start_prob=0.8)
_HARD_TRAFFIC = TrafficConfig(n_movers=50, slow_prob=0.35, wall_walk_prob=0.5)


def preset_config(preset: str | Preset, *, seed: int = 0, duration_s: float | None = None,
                  sensor: str | SensorPreset | SensorConfig | None = None,
                  **changes) -> SimConfig:
    """The `SimConfig` of a named scene preset.

    train: 20 s, HDL-64E, the default traffic mix. benchmark: 20 s, HDL-64E, held-out seed
    stream, unseen classes weighted 3x. demo: 8 s, VLP-32C, a busy street with every class.
    hard: 20 s, HDL-64E, held-out seed stream: a fast ego, slow movers, walkers along facades,
    overhanging canopy, rough ground, and `is_ground` on `/gt/points`.
    `changes` replace top-level `SimConfig` fields (e.g. `encoding=Encoding.FOXGLOVE`).
    """
    which = parse_enum(Preset, preset, "preset")
    traffic = TrafficConfig()
    ego = EgoConfig()
    world = WorldConfig()
    default_sensor: str | SensorPreset = SensorPreset.HDL64
    default_duration = 20.0
    if which is Preset.BENCHMARK:
        traffic = _unseen_weighted(traffic, 3.0)
    elif which is Preset.DEMO:
        traffic = dataclasses.replace(_unseen_weighted(traffic, 2.0), n_movers=45)
        ego = dataclasses.replace(ego, max_speed_mps=11.0, stop_prob=0.0)
        default_sensor, default_duration = SensorPreset.VLP32C, 8.0
    elif which is Preset.HARD:
        world, traffic, ego = _HARD_WORLD, _HARD_TRAFFIC, _HARD_EGO
        changes = {"gt_ground_flag": True, **changes}
    if isinstance(sensor, SensorConfig):
        sensor_cfg = sensor
    else:
        sensor_cfg = sensor_preset(default_sensor if sensor is None else sensor)
    try:
        return SimConfig(
            preset=which, seed=seed,
            duration_s=default_duration if duration_s is None else float(duration_s),
            sensor=sensor_cfg, world=world, traffic=traffic, ego=ego, **changes,
        )
    except TypeError as e:
        raise ConfigError(f"bad simulator option: {e}") from None
