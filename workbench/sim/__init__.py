"""The simulator: labelled LiDAR logs of a city street with every kind of mover.

`simulate_log(preset_config("demo", seed=1), "demo.mcap")` writes a standard MCAP log (ROS 2
or Foxglove encoding) with per-point and per-object ground truth. The simulator writes
through `readers.writer.LogWriter` and knows nothing of the model.
"""

from workbench.sim.config import (
    DetectorConfig, EgoConfig, Encoding, Preset, SensorConfig, SimConfig, TrafficConfig,
    WorldConfig,
)
from workbench.sim.log import SimSummary, simulate_log
from workbench.sim.presets import SensorPreset, preset_config, sensor_preset

__all__ = [
    "DetectorConfig", "EgoConfig", "Encoding", "Preset", "SensorConfig", "SimConfig",
    "TrafficConfig", "WorldConfig", "SimSummary", "simulate_log", "SensorPreset",
    "preset_config", "sensor_preset",
]
