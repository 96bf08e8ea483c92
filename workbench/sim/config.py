"""Simulator configuration: frozen dataclasses, one per component, units in the field names.

`SimConfig` composes them. Every field is plain data so that the whole config serialises to JSON
(`config_to_json`) and travels in the log's `motion_workbench.sim` metadata record. Fields made
with `_added(default)` came after logs were published: the JSON names them only when they differ
from their default, so a config that does not use them serialises (and simulates) byte for byte
as before.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from dataclasses import dataclass, field

from readers.writer import Compression
from workbench.errors import ConfigError

__all__ = [
    "Encoding",
    "Preset",
    "SensorConfig",
    "WorldConfig",
    "TrafficConfig",
    "EgoConfig",
    "DetectorConfig",
    "SimConfig",
    "config_to_json",
    "parse_enum",
]


class Encoding(enum.Enum):
    ROS2 = "ros2"
    FOXGLOVE = "foxglove"


class Preset(enum.Enum):
    TRAIN = "train"
    BENCHMARK = "benchmark"
    DEMO = "demo"
    HARD = "hard"


def _added(default):
    """A field that `config_to_json` writes only when it differs from `default`."""
    return field(default=default, metadata={"omit_default": True})


def parse_enum(cls: type[enum.Enum], value, what: str):
    """`cls(value)` with a `ConfigError` naming the choices when `value` is not one of them."""
    if isinstance(value, cls):
        return value
    try:
        return cls(str(value).lower())
    except ValueError:
        choices = ", ".join(m.value for m in cls)
        raise ConfigError(f"unknown {what} {value!r}; expected one of: {choices}") from None


@dataclass(frozen=True)
class SensorConfig:
    """A rotating multi-beam LiDAR.

    Convention: the sensor spins clockwise seen from above (like Velodyne and Ouster units);
    column `c` of `columns` fires at `c / columns` of the sweep period after the scan start, at
    sensor-frame azimuth `pi - 2 pi (c + 0.5) / columns` (the scan starts and ends behind the
    car). All beams of a column fire together. Ring 0 is the lowest beam.
    """

    name: str
    beam_elevations_deg: tuple[float, ...]
    columns: int
    rate_hz: float = 10.0
    max_range_m: float = 120.0
    min_range_m: float = 1.0
    range_noise_m: float = 0.02
    dropout_prob: float = 0.01
    intensity_noise: float = 0.02
    # base_link -> lidar mount: base_link sits on the ground under the car's centre.
    mount_xyz_m: tuple[float, float, float] = (0.0, 0.0, 1.8)
    mount_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if len(self.beam_elevations_deg) < 1 or self.columns < 8:
            raise ConfigError(f"sensor {self.name}: need >= 1 beam and >= 8 columns, got "
                              f"{len(self.beam_elevations_deg)} beams, {self.columns} columns")
        if not 0.5 <= self.rate_hz <= 50.0:
            raise ConfigError(f"sensor rate_hz must be in [0.5, 50], got {self.rate_hz}")
        if not 0.0 < self.min_range_m < self.max_range_m:
            raise ConfigError(f"need 0 < min_range_m < max_range_m, got {self.min_range_m}, "
                              f"{self.max_range_m}")
        if not 0.0 <= self.dropout_prob < 1.0 or self.range_noise_m < 0:
            raise ConfigError("dropout_prob must be in [0, 1) and range_noise_m >= 0")
        if any(abs(e) >= 89.0 for e in self.beam_elevations_deg):
            raise ConfigError("beam elevations must be within (-89, 89) degrees")

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))

    @property
    def beams(self) -> int:
        return len(self.beam_elevations_deg)


@dataclass(frozen=True)
class WorldConfig:
    """A grid city: square blocks (raised by a kerb) between roads, with gentle terrain."""

    block_pitch_m: float = 110.0
    road_half_width_m: float = 9.0  # two 3.5 m lanes and a 2 m parking strip per side
    kerb_height_m: float = 0.15
    sidewalk_width_m: float = 4.5
    max_slope: float = 0.02  # planar grade, rise over run
    undulation_m: float = 0.3  # amplitude of the long-wave height variation
    building_prob: float = 0.75  # chance that a frontage slot holds a building
    tree_spacing_m: float = 12.0
    pole_spacing_m: float = 30.0
    parked_car_prob: float = 0.45  # chance per parking slot
    furniture_per_100m: float = 4.0
    area_margin_m: float = 140.0  # world built this far around the ego route
    # Road crown: the road surface is this much higher on its centre line than at the kerb
    # (parabolic cross-section, like a drained road).
    road_crown_m: float = _added(0.0)
    # Short bumps: amplitude of an egg-crate height field (peak to trough twice this) of random
    # wavelength within `bump_wavelength_m` on both axes, on roads and sidewalks alike.
    bump_m: float = _added(0.0)
    bump_wavelength_m: tuple[float, float] = _added((8.0, 14.0))
    building_setback_m: tuple[float, float] = _added((0.5, 5.0))  # facade behind the sidewalk
    tree_skip_prob: float = _added(0.35)  # chance a tree slot stays empty
    tree_trunk_m: tuple[float, float] = _added((2.0, 3.5))  # trunk height
    tree_crown_radius_m: tuple[float, float] = _added((1.5, 3.0))  # along the kerb
    tree_crown_half_height_m: tuple[float, float] = _added((1.5, 3.0))
    # The crown's centre sits this far out over the road from the trunk (0: above the trunk).
    tree_overhang_m: float = _added(0.0)

    def __post_init__(self) -> None:
        if self.block_pitch_m < 4 * self.road_half_width_m:
            raise ConfigError("block_pitch_m must be at least 4x road_half_width_m")
        if not 0 <= self.max_slope <= 0.1:
            raise ConfigError(f"max_slope must be in [0, 0.1], got {self.max_slope}")
        if not 0 <= self.road_crown_m <= 0.3 or not 0 <= self.bump_m <= 0.3:
            raise ConfigError(f"road_crown_m and bump_m must be in [0, 0.3], got "
                              f"{self.road_crown_m}, {self.bump_m}")
        if not 2.0 <= self.bump_wavelength_m[0] <= self.bump_wavelength_m[1]:
            raise ConfigError(f"bump_wavelength_m must be (lo, hi) with 2 <= lo <= hi, got "
                              f"{self.bump_wavelength_m}")
        if not 0 <= self.tree_overhang_m <= self.road_half_width_m:
            raise ConfigError(f"tree_overhang_m must be in [0, road_half_width_m], got "
                              f"{self.tree_overhang_m}")


@dataclass(frozen=True)
class TrafficConfig:
    """How many movers of each kind. Weights are relative; `n_movers` is the total."""

    n_movers: int = 40
    class_weights: tuple[tuple[str, float], ...] = (
        ("car", 8.0), ("truck", 1.5), ("bus", 1.0), ("pedestrian", 7.0), ("cyclist", 2.5),
        ("dog", 1.0), ("animal", 0.5), ("stroller", 0.7), ("scooter", 1.0),
        ("wheelchair", 0.5), ("cart", 0.5), ("construction", 0.5), ("odd", 1.0),
    )
    stop_prob: float = 0.25  # chance a mover stops (and maybe restarts) during the log
    start_prob: float = 0.2  # chance a mover starts from standstill during the log
    min_speed_mps: float = 0.3
    max_speed_mps: float = 20.0
    # Chance a mover of any class cruises at a speed drawn from `slow_speed_mps` instead.
    slow_prob: float = _added(0.0)
    slow_speed_mps: tuple[float, float] = _added((0.3, 1.5))
    # Chance a sidewalk walker keeps to the back of the sidewalk, `wall_gap_m` (centre to the
    # sidewalk's back edge, where facades start) from it.
    wall_walk_prob: float = _added(0.0)
    wall_gap_m: tuple[float, float] = _added((0.3, 0.6))

    def __post_init__(self) -> None:
        from readers.groundtruth import CLASSES

        if self.n_movers < 0 or self.n_movers > 500:
            raise ConfigError(f"n_movers must be in [0, 500], got {self.n_movers}")
        for name, w in self.class_weights:
            if name not in CLASSES:
                raise ConfigError(f"unknown mover class {name!r}; expected one of {CLASSES}")
            if w < 0:
                raise ConfigError(f"class weight of {name} must be >= 0, got {w}")
        if not 0 < self.min_speed_mps <= self.max_speed_mps:
            raise ConfigError("need 0 < min_speed_mps <= max_speed_mps")
        if not 0 < self.slow_speed_mps[0] <= self.slow_speed_mps[1]:
            raise ConfigError(f"slow_speed_mps must be (lo, hi) with 0 < lo <= hi, got "
                              f"{self.slow_speed_mps}")


@dataclass(frozen=True)
class EgoConfig:
    max_speed_mps: float = 15.0
    accel_mps2: float = 2.0
    decel_mps2: float = 3.5
    lateral_accel_mps2: float = 2.5
    stop_prob: float = 0.35  # chance of one full stop during the log
    turn_prob: float = 0.7  # chance per intersection of turning
    moving_start_prob: float = _added(0.6)  # else it starts from standstill during the log

    def __post_init__(self) -> None:
        if not 0 < self.max_speed_mps <= 40:
            raise ConfigError(f"ego max_speed_mps must be in (0, 40], got {self.max_speed_mps}")


@dataclass(frozen=True)
class DetectorConfig:
    """The noisy "detector" on `/gt/detections` (cars and pedestrians only, no velocity)."""

    miss_prob: float = 0.1
    position_sigma_m: float = 0.1
    position_sigma_per_m: float = 0.003  # extra sigma per metre of range
    yaw_sigma_rad: float = 0.05
    size_sigma_frac: float = 0.05
    false_positives_per_sweep: float = 0.3
    min_points: int = 5
    max_range_m: float = 70.0


@dataclass(frozen=True)
class SimConfig:
    preset: Preset
    seed: int
    duration_s: float
    sensor: SensorConfig
    world: WorldConfig = field(default_factory=WorldConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    ego: EgoConfig = field(default_factory=EgoConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    encoding: Encoding = Encoding.ROS2
    # zstd (default) gives ~30 % smaller logs; lz4 costs ~3x less CPU to write.
    compression: Compression = Compression.ZSTD
    # Movers are posed at this many instants per sweep (see lidar.py); the ego is exact per column.
    time_slices: int = 36
    tf_rate_hz: float = 100.0
    lidar_topic: str = "/lidar/points"
    lidar_frame: str = "lidar"
    start_time_ns: int = 1_700_000_000_000_000_000  # fixed, so logs are deterministic
    # `/gt/points` carries `is_ground` (uint8, 1 = a return from the terrain: road, kerb face
    # or sidewalk).
    gt_ground_flag: bool = _added(False)

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (math.isfinite(self.duration_s) and 0 < self.duration_s <= 3600):
            raise ConfigError(f"duration_s must be in (0, 3600], got {self.duration_s}")
        if self.duration_s * self.sensor.rate_hz < 1:
            raise ConfigError(f"duration_s={self.duration_s} is shorter than one sweep "
                              f"({1 / self.sensor.rate_hz:.3f} s)")
        if not 1 <= self.time_slices <= self.sensor.columns:
            raise ConfigError(f"time_slices must be in [1, columns], got {self.time_slices}")
        if self.tf_rate_hz < 50:
            raise ConfigError(f"tf_rate_hz must be >= 50 (untwisting needs it), got "
                              f"{self.tf_rate_hz}")

    @property
    def n_sweeps(self) -> int:
        return int(math.floor(self.duration_s * self.sensor.rate_hz + 1e-9))

    def replace(self, **changes) -> "SimConfig":
        return dataclasses.replace(self, **changes)


def _plain(obj):
    if isinstance(obj, enum.Enum):
        return obj.value
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not (f.metadata.get("omit_default") and getattr(obj, f.name) == f.default)}
    if isinstance(obj, (tuple, list)):
        return [_plain(v) for v in obj]
    return obj


def config_to_json(config: SimConfig) -> str:
    return json.dumps(_plain(config), sort_keys=True, separators=(",", ":"))
