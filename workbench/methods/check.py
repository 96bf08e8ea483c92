"""What decides that something moves: the network, the rigid-motion check, or both.

- `amdnet`: the network's grids as published so far (the ground gate, and nothing moves before
  the network has seen `min_history` earlier sweeps).
- `rigid`: no network: every non-ground cluster of the sweep and the previous one is fitted by a
  rigid motion (`workbench.methods.rigid`); only motions that clearly beat zero motion are
  published.
- `hybrid` (the default): the network proposes (clusters holding its moving cells, with its
  velocity as a hypothesis), the rigid check disposes: a cluster that fits zero motion about as
  well is published static, one that fits its own rigid motion gets that motion. Clusters the
  network did not propose are checked as by `rigid`, with its stricter margins.

`MotionCheck` is the per-sweep stage after the model that annotate and eval share: it takes the
model's step result (or a `StaticStream`'s, for `rigid`) and returns the step to publish, with
per-point velocities where the rigid check decided them. Objects are then extracted from the
published grids, so a rejected cluster gives no object.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import numpy as np

from workbench.errors import InputError
from workbench.grid import GridConfig
from workbench.methods.rigid import RigidConfig, rigid_motion

__all__ = ["Method", "MotionCheck", "PublishedStep", "StaticStream", "published_tracker"]


class Method(str, enum.Enum):
    AMDNET = "amdnet"
    RIGID = "rigid"
    HYBRID = "hybrid"

    @property
    def uses_network(self) -> bool:
        return self is not Method.RIGID


class PublishedStep(NamedTuple):
    """A step result as published: `velocity` (2, H, W) m/s, `dynamic_prob` (H, W) (both in the
    stream's layout), `reset`, `history` as the stream said; `point_velocity` (N, 2) float32 and
    `point_dynamic` (N,) bool when decided per point (rigid, hybrid), else None (read the grid);
    `point_loose` (N,) bool with them: `workbench.methods.rigid.RigidResult.point_loose`;
    `bodies` (H, W) int32 with them: the rigid body (`RigidResult.point_body`) of a cell's moving
    points, 0 elsewhere, so that the objects keep one body whole."""

    velocity: np.ndarray
    dynamic_prob: np.ndarray
    reset: bool
    history: int
    point_velocity: np.ndarray | None = None
    point_dynamic: np.ndarray | None = None
    point_loose: np.ndarray | None = None
    bodies: np.ndarray | None = None


class StaticStream:
    """The `MotionStream` interface without a network, for `rigid`: all-zero grids, with the
    stream's reset rules (a gap above `max_gap_ns`, time not increasing, no pose) and history."""

    def __init__(self, grid: GridConfig, max_gap_ns: int = 300_000_000) -> None:
        self.grid, self.max_gap_ns = grid, int(max_gap_ns)
        self.reset()

    def reset(self) -> None:
        self._last_t: int | None = None
        self._steps = 0

    def step(self, points, world_from_sensor, t_ns: int):
        """A `workbench.model.stream.StepResult` of all-zero grids for the sweep at `t_ns`."""
        from workbench.model.step import StepResult, reset_reason

        t_ns = int(t_ns)
        reason = reset_reason(world_from_sensor, t_ns, self._last_t, self.max_gap_ns)
        if reason is not None:
            self.reset()
        self._last_t = t_ns
        history = self._steps
        self._steps = 0 if world_from_sensor is None else self._steps + 1
        H, W = self.grid.shape
        return StepResult(np.zeros((2, H, W), np.float32), np.zeros((H, W), np.float32),
                          reason is not None, reason, 0, history)


class MotionCheck:
    """Per sweep, in log order: the step that `method` publishes (module docstring).

    `__call__(sweep, step, objects, cells)`: `sweep` a `readers.Sweep` with its (refined) pose,
    `step` the stream's result, `objects` the `ObjectConfig` (ground gate, history rule,
    segmentation threshold), `cells` the points' `point_cell_index` (or None). Keeps the
    previous sweep (dropped at a reset)."""

    def __init__(self, method: Method, grid: GridConfig, config: RigidConfig = RigidConfig()) -> None:
        self.method = check_method(method)
        self.grid, self.config = grid, config
        self._prev = None
        self.checked = self.accepted = 0  # clusters, summed over sweeps

    def reset(self) -> None:
        self._prev = None

    def __call__(self, sweep, step, objects, cells=None) -> PublishedStep:
        from workbench.objects import published_grids

        if step.reset:
            self._prev = None
        prev, self._prev = self._prev, sweep
        if self.method is Method.AMDNET:
            gated = published_grids(step, sweep.xyz, self.grid, objects, cells)
            return PublishedStep(gated.velocity, gated.dynamic_prob, step.reset, step.history)
        H, W = self.grid.shape
        n = len(sweep.xyz)
        none = PublishedStep(np.zeros((2, H, W), np.float32), np.zeros((H, W), np.float32),
                             step.reset, step.history, np.zeros((n, 2), np.float32),
                             np.zeros(n, bool), np.zeros(n, bool), np.zeros((H, W), np.int32))
        if prev is None or step.history < 1:
            return none
        dt_s = (int(sweep.t_ns) - int(prev.t_ns)) * 1e-9
        curr_from_prev = np.linalg.inv(sweep.world_from_sensor) @ prev.world_from_sensor
        candidates = proposed = None
        if self.method is Method.HYBRID:
            from workbench.objects import point_cell_index

            # The network's proposals: its moving cells after the ground gate, at any history
            # (the check confirms them), read at the points' cells (0 outside the grid).
            cells = point_cell_index(self.grid, sweep.xyz) if cells is None else cells
            gated = published_grids(step, sweep.xyz, self.grid,
                                    dataclasses.replace(objects, min_history=0), cells)
            inside = cells >= 0
            at = np.where(inside, cells, 0)
            candidates = (gated.dynamic_prob.ravel().take(at) >= self.config.proposal_prob) & inside
            flat = gated.velocity.reshape(2, -1)  # (2, H * W)
            proposed = np.stack([flat[0].take(at), flat[1].take(at)], axis=1) * inside[:, None]
        res = rigid_motion(sweep.xyz, prev.xyz, curr_from_prev, dt_s, self.grid, self.config,
                           candidates=candidates, proposed_velocity=proposed)
        self.checked += res.clusters
        self.accepted += res.accepted
        velocity, dynamic_prob = rasterise(self.grid, sweep.xyz, res.point_velocity,
                                           res.point_dynamic)
        return PublishedStep(velocity, dynamic_prob, step.reset, step.history,
                             res.point_velocity, res.point_dynamic, res.point_loose,
                             rasterise_bodies(self.grid, sweep.xyz, res.point_body))


def published_tracker(method: Method, tracker):
    """The tracker settings a method publishes with: a track of the checked methods (rigid,
    hybrid) is confirmed at its second detection instead of its third (`TrackerConfig.min_hits`):
    their detections passed a geometric check, and a mover that one sweep's fit misses (too few
    returns on it in one sweep) would otherwise wait three more sweeps."""
    return tracker if Method(method) is Method.AMDNET else dataclasses.replace(
        tracker, min_hits=min(tracker.min_hits, 2))


def rasterise(grid: GridConfig, xyz: np.ndarray, point_velocity: np.ndarray,
              point_dynamic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-point decisions -> grids: (2, H, W) velocity (the mean of a cell's moving points) and
    (H, W) dynamic probability (1 where a cell holds a moving point, else 0)."""
    from workbench.objects import point_cell_index

    H, W = grid.shape
    velocity = np.zeros((2, H * W), np.float32)
    dynamic = np.zeros(H * W, np.float32)
    if point_dynamic is None or not point_dynamic.any():
        return velocity.reshape(2, H, W), dynamic.reshape(H, W)
    cells = point_cell_index(grid, xyz[point_dynamic])
    v = point_velocity[point_dynamic]
    ok = cells >= 0
    cells, v = cells[ok], v[ok]
    counts = np.bincount(cells, minlength=H * W).astype(np.float32)
    hit = counts > 0
    for k in range(2):
        velocity[k] = np.bincount(cells, weights=v[:, k], minlength=H * W)
        velocity[k][hit] /= counts[hit]
    dynamic[hit] = 1.0
    return velocity.reshape(2, H, W), dynamic.reshape(H, W)


def rasterise_bodies(grid: GridConfig, xyz: np.ndarray, point_body: np.ndarray) -> np.ndarray:
    """(H, W) int32: the body number of a cell's moving points (the largest where a cell holds
    two bodies' points), 0 where it holds none."""
    from workbench.objects import point_cell_index

    H, W = grid.shape
    bodies = np.zeros(H * W, np.int32)
    moving = np.flatnonzero(point_body > 0)
    if len(moving):
        cells = point_cell_index(grid, xyz[moving])
        ok = cells >= 0
        np.maximum.at(bodies, cells[ok], point_body[moving[ok]])
    return bodies.reshape(H, W)


def check_method(method) -> Method:
    try:
        return Method(method)
    except ValueError:
        raise InputError(f"method must be one of {[m.value for m in Method]}, got {method!r}") \
            from None
