"""Sweeps -> model input columns, the same way for annotate, eval and training.

Intensity conventions differ between sensors and datasets (KITTI reflectance and our simulator
are in [0, 1], Argoverse 2 and most Velodyne/Ouster drivers give 0..255). The model sees
intensity in [0, 1]: a log whose first sweep has intensities above 1 is taken to be on the
0..255 scale and divided by 255 (clipped), for the whole log, so the scale never changes mid-log.
A log without intensity gets zeros (and a warning, once).
"""

from __future__ import annotations

import warnings

import numpy as np

from readers import Sweep

__all__ = ["InputAdapter"]


class InputAdapter:
    """Picks `features` (e.g. ("x", "y", "z", "intensity")) out of each sweep of one log."""

    def __init__(self, features: tuple[str, ...]) -> None:
        self.features = tuple(features)
        self._intensity_div: float | None = None
        self._warned: set[str] = set()

    def __call__(self, sweep: Sweep) -> np.ndarray:
        """(N, len(features)) float32, C-contiguous."""
        out = np.empty((len(sweep), len(self.features)), dtype=np.float32)
        for k, name in enumerate(self.features):
            if sweep.has(name):
                col = sweep.field(name)
                if name == "intensity":
                    if self._intensity_div is None:
                        finite = col[np.isfinite(col)]
                        self._intensity_div = 255.0 if finite.size and finite.max() > 1.0 else 1.0
                    col = np.clip(col / self._intensity_div, 0.0, 1.0)
                out[:, k] = col
            else:
                if name not in self._warned:
                    warnings.warn(f"{sweep.topic}: the cloud has no {name!r} field; "
                                  f"the model gets zeros for it", stacklevel=2)
                    self._warned.add(name)
                out[:, k] = 0.0
        return out
