"""Sweeps -> model input columns, the same way for annotate, eval and batch.

Two conventions differ between sensors, datasets and drivers, and the network (trained on one of
them) would silently see another scene if they went through unchanged:

- **Intensity.** KITTI reflectance and our simulator are in [0, 1]; Argoverse 2 and most
  Velodyne/Ouster drivers give 0..255. The model sees intensity in [0, 1]: a log whose first
  sweep has intensities above 1 is taken to be on the 0..255 scale and divided by 255 (clipped),
  for the whole log, so the scale never changes mid-log. A log without intensity gets zeros (and
  a warning, once).
- **Height of the cloud's frame.** The VFE stacks fixed z layers (`GridConfig.z_min_m` ..
  `z_max_m`, sensor frame), so where the ground falls among them is part of what the network
  learnt. The shipped weights were trained on clouds in a roof LiDAR's frame, 1.8 m above the
  road (`TRAINED_GROUND_Z_M`; KITTI's Velodyne sits at 1.73 m). Clouds published in a vehicle
  frame at road level (Argoverse 2's `egovehicle`, many merged multi-LiDAR clouds in
  `base_link`) put the road 1.8 m higher in those layers and cut off everything above 2 m. The
  adapter estimates the road height of the log's first sweep (`estimate_ground_z`) and, when it
  is more than `GROUND_TOLERANCE_M` away from the trained one, shifts the model's z column by
  the difference for the whole log (a warning says so). Only the model input moves: the sweep,
  its points, the per-point velocities and the object heights stay in the log's own frame.
  Velocities are horizontal, so the shift changes nothing but what the network sees.
"""

from __future__ import annotations

import warnings

import numpy as np

from readers import Sweep

__all__ = ["InputAdapter", "estimate_ground_z", "TRAINED_GROUND_Z_M", "GROUND_TOLERANCE_M"]

TRAINED_GROUND_Z_M = -1.8  # road height in the training clouds' frame (the simulator's mount)
GROUND_TOLERANCE_M = 0.3  # closer than this, a log's road height is left as it is
_GROUND_CELL_M = 2.0
_GROUND_RING_M = (3.0, 40.0)  # ignore the ego vehicle's own returns and sparse far cells
_MIN_CELLS = 20


def estimate_ground_z(xyz: np.ndarray) -> float | None:
    """Road height (m, in the cloud's frame) of one sweep, or None if it cannot tell.

    The median over 2 m BEV cells between 3 and 40 m of each cell's lowest point: most cells of a
    street hold road returns, and those under buildings, cars or trees still reach down to the
    road, so their minimum is the road too; walls and outliers move the median little.
    """
    xyz = np.asarray(xyz)
    finite = np.isfinite(xyz).all(axis=1)
    rng = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = finite & (rng >= _GROUND_RING_M[0]) & (rng <= _GROUND_RING_M[1])
    if not keep.any():
        return None
    p = xyz[keep]
    n = int(np.ceil(2 * _GROUND_RING_M[1] / _GROUND_CELL_M)) + 1
    ij = np.floor((p[:, :2] + _GROUND_RING_M[1]) / _GROUND_CELL_M).astype(np.int64)
    cell = ij[:, 0] * n + ij[:, 1]
    lowest = np.full(n * n, np.inf)
    np.minimum.at(lowest, cell, p[:, 2].astype(np.float64))
    lowest = lowest[np.isfinite(lowest)]
    if lowest.size < _MIN_CELLS:
        return None
    return float(np.median(lowest))


class InputAdapter:
    """Picks `features` (e.g. ("x", "y", "z", "intensity")) out of each sweep of one log.

    `ground_z_m`: the road height the model was trained with (None: never shift z). One adapter
    per log: the intensity scale and the z shift are fixed by the log's first sweep.
    """

    def __init__(self, features: tuple[str, ...], *,
                 ground_z_m: float | None = TRAINED_GROUND_Z_M) -> None:
        self.features = tuple(features)
        self.ground_z_m = ground_z_m
        self.z_shift_m: float | None = None if ground_z_m is not None else 0.0
        self._intensity_div: float | None = None
        self._warned: set[str] = set()

    def __call__(self, sweep: Sweep) -> np.ndarray:
        """(N, len(features)) float32, C-contiguous."""
        if self.z_shift_m is None:
            self._fix_z_shift(sweep)
        out = np.empty((len(sweep), len(self.features)), dtype=np.float32)
        for k, name in enumerate(self.features):
            if sweep.has(name):
                col = sweep.field(name)
                if name == "intensity":
                    if self._intensity_div is None:
                        finite = col[np.isfinite(col)]
                        self._intensity_div = 255.0 if finite.size and finite.max() > 1.0 else 1.0
                    col = np.clip(col / self._intensity_div, 0.0, 1.0)
                elif name == "z" and self.z_shift_m:
                    col = col + np.float32(self.z_shift_m)
                out[:, k] = col
            else:
                if name not in self._warned:
                    warnings.warn(f"{sweep.topic}: the cloud has no {name!r} field; "
                                  f"the model gets zeros for it", stacklevel=2)
                    self._warned.add(name)
                out[:, k] = 0.0
        return out

    def _fix_z_shift(self, sweep: Sweep) -> None:
        ground = estimate_ground_z(sweep.xyz) if len(sweep) else None
        if ground is None:
            if len(sweep):  # an empty first sweep decides nothing; wait for one with points
                self.z_shift_m = 0.0
            return
        offset = self.ground_z_m - ground
        self.z_shift_m = offset if abs(offset) > GROUND_TOLERANCE_M else 0.0
        if self.z_shift_m:
            warnings.warn(
                f"{sweep.topic}: the road lies at z = {ground:+.2f} m in frame "
                f"{sweep.frame_id!r}, the model was trained with it at {self.ground_z_m:+.2f} m; "
                f"shifting the model's input z by {self.z_shift_m:+.2f} m for this log "
                f"(outputs stay in {sweep.frame_id!r})", stacklevel=3)
