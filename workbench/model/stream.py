"""Streaming inference: one sweep at a time, keeping AMDNet's state between sweeps."""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import torch

from workbench.errors import ConfigError, InputError, PoseError
from workbench.grid import GridConfig, curr_from_prev
from workbench.model.amdnet import AMDNet, AMDNetOutput, transform_points
from workbench.model.config import Variant
from workbench.model.egomotion import warp
from workbench.model.inference import optimize_for_inference
from workbench.model.runtime import OnnxStep, Runtime
from workbench.model.step import ResetReason, StepResult, reset_reason
from workbench.model.traced import TracedStep

__all__ = ["MotionStream", "ResetReason", "StepResult", "reset_reason"]


class MotionStream:
    """Feed sweeps one by one; the model's state is kept between them.

    Per variant: RNN / NO_ODO keep the hidden state H_{i-1}, so a sweep costs one VFE pass, one cell
    step and one backbone pass. CONV3D keeps the BEV features of the last `num_sweeps` sweeps and
    warps them into the current frame at each step. PCT keeps the last `num_sweeps` raw clouds and
    re-runs the VFE on all of them, moved into the current frame, at each step.

    Reset rule: the state is dropped before a sweep when the gap since the previous sweep exceeds
    `max_gap_ns`, when time goes backwards or repeats, or (odometry variants: RNN, CONV3D, PCT)
    when the sweep's pose is None. A sweep without a pose is processed from a fresh state and its
    state is not kept (it cannot be warped into the next frame). NO_ODO ignores poses.
    `points` rows with a NaN or inf are dropped and counted; `grid` defaults to the model's. The
    stream runs on its own inference copy of `model` (`optimize=True`); the caller's is untouched.
    `runtime=Runtime.ONNXRUNTIME` (RNN, CPU; the `onnx` extra) runs everything after the
    voxelisation as the exported graph (`export.py`) in ONNX Runtime, with the same state rules;
    `onnx_graph` runs another file with that graph's inputs and outputs (e.g. a quantised copy).
    On the torch runtime an RNN step on the CPU runs as TorchScript graphs of the same eager code
    (`workbench.model.traced`; the outputs bit for bit, two Python calls a sweep; `traced=False`,
    `optimize=False` or CPU autocast: eagerly), traced at the first sweeps or, with
    `graph_cache`, loaded from the disk cache. Module hooks do not fire inside a graph: pass
    `traced=False` to hook the layers.
    """

    def __init__(self, model: AMDNet, *, device: str | torch.device = "cpu", grid: GridConfig | None = None,
                 max_gap_ns: int = 300_000_000, optimize: bool = True,
                 runtime: Runtime | str = Runtime.TORCH, onnx_graph: str | Path | None = None,
                 traced: bool = True, graph_cache: bool = False):
        # optimize: run a BN-folded, channels-last copy (`inference.optimize_for_inference`).
        self.model = (optimize_for_inference(model) if optimize else model.eval()).to(device)
        self.config = model.config
        self.device = torch.device(device)
        self.grid = grid if grid is not None else self.config.grid
        self.config.check_grid(self.grid)
        # ONNXRUNTIME: the step after voxelisation runs as the exported graph (`runtime.py`).
        self.runtime = Runtime(runtime)
        self._onnx = None
        if onnx_graph is not None:
            if self.runtime is not Runtime.ONNXRUNTIME:
                raise ConfigError(f"an ONNX graph ({onnx_graph}) runs with --runtime onnxruntime, "
                                  f"got {self.runtime.value}")
            if not Path(onnx_graph).is_file():
                raise InputError(f"{onnx_graph}: no such ONNX graph")
        if self.runtime is Runtime.ONNXRUNTIME:
            if self.config.variant is not Variant.RNN or self.device.type != "cpu":
                raise ConfigError(f"--runtime onnxruntime runs the {Variant.RNN.value} variant on "
                                  f"the CPU, got {self.config.variant.value} on {self.device}")
            self._onnx = OnnxStep(model, self.grid, graph=onnx_graph)
        # torch, RNN on the CPU: the step as TorchScript graphs of the eager code (`traced.py`).
        self._traced = None
        # (Of the inference copy only: `optimize=False` runs the model as it is, eagerly.)
        if (traced and optimize and self.runtime is Runtime.TORCH
                and self.config.variant is Variant.RNN and self.device.type == "cpu"):
            self._traced = TracedStep(model, self.model, self.grid, cache=graph_cache)
        if max_gap_ns <= 0:
            raise InputError(f"max_gap_ns must be > 0, got {max_gap_ns}")
        self.max_gap_ns = int(max_gap_ns)
        self.reset()

    def reset(self) -> None:
        """Forget all state (the next sweep starts a new sequence)."""
        self._hidden: torch.Tensor | None = None
        self._history: deque = deque(maxlen=self.config.num_sweeps)  # (features or cloud, pose)
        self._last_pose: np.ndarray | None = None
        self._last_t_ns: int | None = None
        self._steps = 0  # sweeps in the state since the last reset

    @torch.inference_mode()
    def step(self, points: np.ndarray, world_from_sensor: np.ndarray | None, t_ns: int) -> StepResult:
        """`points` (N, C) float in `config.point_features` order (sensor frame, raw intensity);
        `world_from_sensor` (4, 4) pose of this sweep or None; `t_ns` its time in integer ns."""
        pts, dropped = self._check_points(points)
        pose = self._check_pose(world_from_sensor)
        if not isinstance(t_ns, (int, np.integer)) or isinstance(t_ns, bool):
            raise InputError(f"t_ns must be an integer (ns), got {type(t_ns).__name__}")
        t_ns = int(t_ns)
        use_odo = self.config.variant.uses_odometry
        reason = self._reset_reason(pose if use_odo else np.eye(4), t_ns)
        if reason is not None:
            self.reset()
        self._last_t_ns = t_ns
        history = self._steps
        out = self._run(torch.from_numpy(pts).to(self.device), pose if use_odo else None)
        if use_odo and pose is None:
            self._hidden, self._last_pose = None, None
            self._history.clear()
            self._steps = 0
        else:
            self._last_pose = pose
            self._steps += 1
        masked = out.masked_velocity(self.config.seg_threshold)
        return StepResult(
            velocity=masked[0].float().cpu().numpy(),
            dynamic_prob=out.dynamic_prob()[0, 0].float().cpu().numpy(),
            reset=reason is not None, reset_reason=reason, num_dropped=dropped, history=history)

    # ---- internals ----------------------------------------------------------------------------
    def _reset_reason(self, pose: np.ndarray | None, t_ns: int) -> ResetReason | None:
        return reset_reason(pose, t_ns, self._last_t_ns, self.max_gap_ns)

    def _run(self, pts: torch.Tensor, pose: np.ndarray | None) -> AMDNetOutput:
        model, grid, variant = self.model, self.grid, self.config.variant
        if variant is Variant.PCT:
            return self._run_pct(pts, pose)
        traced = self._traced if self._traced is not None and self._traced.active() else None
        voxels = traced.voxelize(pts) if traced is not None else None
        if voxels is None:
            zeros = torch.zeros(pts.shape[0], dtype=torch.int64, device=self.device)
            voxels = model.voxelize(pts, zeros, grid, 1)
        # RNN: the ego motion that warps the state (none at a sequence's start).
        cfp = None
        if self._hidden is not None and variant is Variant.RNN:
            cfp = self._curr_from(self._last_pose, pose)
        if self._onnx is not None:
            self._hidden, out = self._onnx.step(voxels, self._hidden, cfp)
            return out
        if traced is not None and voxels.num_voxels > 0:
            out = traced.step(voxels, self._hidden, cfp)
            if out is not None:
                self._hidden = out[0]
                return AMDNetOutput(out[1], out[2])
        x = model.encode(voxels, 1, grid)  # (1, C, H, W)
        if variant.is_recurrent:
            self._hidden = model.cell_step(x, self._hidden, cfp, grid)
            return model.decode(self._hidden)
        # CONV3D: warp the cached maps of earlier sweeps into this frame.
        frames = [warp(f, self._curr_from(p, pose), grid) for f, p in self._history]
        self._history.append((x, pose))
        return model.decode(model.fuse(frames + [x]))

    def _run_pct(self, pts: torch.Tensor, pose: np.ndarray | None) -> AMDNetOutput:
        model, grid = self.model, self.grid
        self._history.append((pts, pose))
        earlier = list(self._history)[:-1]
        clouds = [transform_points(c, self._zeros(c), self._curr_from(p, pose)) for c, p in earlier] + [pts]
        frame = torch.cat([torch.full((c.shape[0],), t, dtype=torch.int64, device=self.device)
                           for t, c in enumerate(clouds)])
        n = len(clouds)
        x = model.encode(model.voxelize(torch.cat(clouds), frame, grid, n), n, grid)  # (n, C, H, W)
        return model.decode(model.fuse(list(x.split(1, dim=0))))

    def _zeros(self, cloud: torch.Tensor) -> torch.Tensor:
        return torch.zeros(cloud.shape[0], dtype=torch.int64, device=self.device)

    def _curr_from(self, world_from_prev: np.ndarray, world_from_curr: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(curr_from_prev(world_from_prev, world_from_curr)[None]).to(self.device)  # (1, 4, 4)

    def _check_points(self, points) -> tuple[np.ndarray, int]:
        C = self.config.num_point_features
        if not isinstance(points, np.ndarray) or points.ndim != 2 or points.shape[1] != C:
            got = f"{type(points).__name__} {getattr(points, 'shape', '')}"
            raise InputError(f"points must be an (N, {C}) array with columns {self.config.point_features}, got {got}")
        if not np.issubdtype(points.dtype, np.floating):
            raise InputError(f"points must be float32 (or another float dtype), got {points.dtype}")
        finite = np.isfinite(points).all(axis=1)
        dropped = int(points.shape[0] - finite.sum())
        pts = points[finite] if dropped else points
        return np.ascontiguousarray(pts, dtype=np.float32), dropped

    @staticmethod
    def _check_pose(pose) -> np.ndarray | None:
        if pose is None:
            return None
        pose = np.asarray(pose)
        if pose.shape != (4, 4):
            raise InputError(f"world_from_sensor must be a (4, 4) matrix or None, got shape {pose.shape}")
        if not np.isfinite(pose).all():
            raise PoseError("world_from_sensor has non-finite entries; pass None for a missing pose")
        return pose.astype(np.float64)
