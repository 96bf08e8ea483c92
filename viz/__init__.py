"""Rerun visualisation of sweeps and frame results: HSV velocity grids, points, tracked boxes.

Consumes `readers.Sweep` and `workbench.frame.MotionFrame` only, never the model's internals.
"""

from viz.colors import hsv_wheel, point_rgb, velocity_rgb, velocity_rgba
from viz.recorder import Recorder, VizConfig, default_blueprint

__all__ = [
    "Recorder",
    "VizConfig",
    "default_blueprint",
    "hsv_wheel",
    "point_rgb",
    "velocity_rgb",
    "velocity_rgba",
]
