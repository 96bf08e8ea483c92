"""The ground gate on the model's grids: cells that hold only road are static (no torch, no MCAP).

The grid predicts one velocity per 0.2 m BEV cell, and the paper reads it back at every point of
the cell. Around a moving car the prediction spreads a cell or two past the body, and those cells
hold only road returns: read back, the road beside every mover is called moving. On the
validation logs that halo is what kept the dynamic AP with the road at 0.689 against 0.858 without
it. The **ground gate** makes a cell static (velocity 0, dynamic probability 0) when it holds
points and every one of them lies less than `clearance_m` above the local ground: something that
moves has a body. Cells without points keep the model's values, and a cell with one body point
keeps them for all its points (a wheel's lowest returns move with the car). With 0.1 m (the
default, `ObjectConfig.ground_gate_m`) the validation AP with the road went from 0.689 to 0.817
and EPE-dyn from 0.287 to 0.290 (the `st800` weights of 2026-12-16), and every figure without
the road stayed as it was; 0.2 m also silenced pedestrians' feet (`docs/NOTES.md`, Annotate).

The local ground is a min-z height map on `ground_cell_m` blocks of grid cells (1 m: 5 x 5
cells of 0.2 m): per block the lowest point of its 3 x 3 neighbourhood of blocks, so that a block
that saw only a roof or a wall's top borrows the road seen beside it (the same rule as eval's road
estimate, `workbench.eval.metrics.estimate_road`, here on the grid's own cells). On a slope it
sits below the road, which only makes the gate gentler. Cost: two scatter passes over the points
and a few passes over the grid, ~3.5 ms for a 130k-point sweep on a 400 x 400 grid, plus ~2 ms
for the gated copies (`gate_grids`).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import minimum_filter

from workbench.grid import GridConfig

__all__ = ["gate_grids", "road_only_cells"]


def road_only_cells(grid: GridConfig, cells: np.ndarray, z: np.ndarray, clearance_m: float,
                    ground_cell_m: float = 1.0) -> np.ndarray:
    """(H, W) bool: the cells that hold at least one point and no point `clearance_m` or more
    above the local ground. `cells`: (N,) flat cell index per point (-1 outside the grid,
    `workbench.objects.point_cell_index`); `z`: (N,) the points' heights (sensor frame)."""
    H, W = grid.H, grid.W
    inside = cells >= 0
    at, zz = cells[inside], np.asarray(z, np.float32)[inside]
    low = np.full(H * W, np.inf, np.float32)
    np.minimum.at(low, at, zz)
    high = np.full(H * W, -np.inf, np.float32)
    np.maximum.at(high, at, zz)
    f = max(1, int(round(ground_cell_m / grid.cell_m)))  # grid cells per ground block side
    hb, wb = -(-H // f), -(-W // f)
    padded = np.full((hb * f, wb * f), np.inf, np.float32)
    padded[:H, :W] = low.reshape(H, W)
    ground = minimum_filter(_block_min(padded, f), size=3, mode="nearest")
    ground = np.repeat(np.repeat(ground, f, axis=0), f, axis=1)[:H, :W]
    high = high.reshape(H, W)
    return np.isfinite(high) & (high - ground < clearance_m)


def _block_min(a: np.ndarray, f: int) -> np.ndarray:
    """(f*h, f*w) -> (h, w): the minimum of each f x f block. Strided slices, f - 1 elementwise
    minimums per axis (~0.4 ms on 400 x 400; `reshape(h, f, w, f).min(axis=(1, 3))` ~4 ms)."""
    cols = a[:, 0::f].copy()
    for k in range(1, f):
        np.minimum(cols, a[:, k::f], out=cols)
    out = cols[0::f].copy()
    for k in range(1, f):
        np.minimum(out, cols[k::f], out=out)
    return out


def gate_grids(velocity: np.ndarray, dynamic_prob: np.ndarray, road_only: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """(2, H, W) velocity and (H, W) dynamic probability with the `road_only` cells set to 0
    (new arrays in the inputs' memory layout; the inputs are not written)."""
    velocity = velocity.copy(order="K")  # the stream's grids are channels-last, (H, W, 2) in memory
    np.moveaxis(velocity, 0, -1)[road_only] = 0.0  # ~1 ms; `velocity * ~road_only` ~2.3 ms
    dynamic_prob = dynamic_prob.copy(order="K")
    dynamic_prob[road_only] = 0.0
    return velocity, dynamic_prob
