"""AMDNet-RNN's streaming step as one ONNX graph, and the inputs it takes (docs/export.md).

The graph is the whole per-sweep work after voxelisation: VFE, vertical stack, sparse 1x1
squash, the two 3x3 convs, the ego-motion warp of the previous hidden state, the RNN cell, the
ResNet18-FPN and both heads. Voxelisation (a sort and integer arithmetic) and the ego motion
(two poses -> one 4x4 matrix) stay outside, in the caller's language.
"""

from __future__ import annotations

import io
import json
import logging
import os
import warnings
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from workbench.errors import ConfigError, OutputExistsError
from workbench.grid import ALIGN_CORNERS, GridConfig, warp_theta
from workbench.model.amdnet import AMDNet
from workbench.model.config import Variant
from workbench.model.inference import optimize_for_inference
from workbench.model.voxelize import Voxels, voxelize

__all__ = ["INPUT_NAMES", "OUTPUT_NAMES", "OPSET", "StepInputs", "StreamingStep", "export_onnx",
           "onnx_bytes", "step_inputs"]

INPUT_NAMES = ("point_features", "point_voxel", "voxel_slot", "column_cell", "hidden_prev",
               "curr_from_prev")
OUTPUT_NAMES = ("hidden", "velocity", "seg_logit")
OPSET = 18  # ScatterElements with reduction="max" (the voxel max-pool) needs opset 18


class StepInputs(NamedTuple):
    """The voxelised sweep as the graph takes it (one sweep, batch 1).

    `point_features` (N, 6 + E) float32 (x, y, z, x-xc, y-yc, z-zc, extras; intensity already
    scaled to [0, 1]); `point_voxel` (N,) int64 voxel row of each point, in [0, M); `voxel_slot`
    (M,) int64 = column * Z + layer k, each voxel's row in the (Ncol * Z) column stack;
    `column_cell` (Ncol,) int64 = i * W + j, each non-empty column's flat BEV cell. Points may
    come in any order; voxels and columns in any order that keeps these indices consistent.
    """

    point_features: torch.Tensor
    point_voxel: torch.Tensor
    voxel_slot: torch.Tensor
    column_cell: torch.Tensor


def step_inputs(voxels: Voxels, grid: GridConfig) -> StepInputs:
    """A batch-1 `Voxels` -> the graph's voxel inputs."""
    assert voxels.num_voxels == 0 or int(voxels.coords[:, 0].max()) == 0, "one sweep (batch 1) only"
    slot = voxels.column * grid.Z + voxels.coords[:, 1]  # (M,)
    cell = voxels.columns[:, 1] * grid.W + voxels.columns[:, 2]  # (Ncol,)
    return StepInputs(voxels.sorted_features, voxels.sorted_voxel, slot, cell)


class StreamingStep(nn.Module):
    """One streaming step of AMDNet-RNN on a BN-folded copy of `model`.

    `forward(point_features, point_voxel, voxel_slot, column_cell, hidden_prev, curr_from_prev)`
    -> (hidden (1, C_h, h, w), velocity (1, 2, H, W) raw m/s, seg_logit (1, 1, H, W)), H x W the
    grid's cells and h x w the state's (`ModelConfig.state_grid`: the same, or half at
    `state_stride` 2). `hidden_prev` (1, C_h, h, w) float32 is the previous step's `hidden`
    (zeros for a sequence's first sweep: the warp of zeros is zeros, so this equals the stream's
    fresh state);
    `curr_from_prev` (1, 4, 4) float64 is `workbench.grid.curr_from_prev` of the two poses
    (any matrix, e.g. the identity, with a zero state).
    """

    def __init__(self, model: AMDNet, grid: GridConfig | None = None):
        super().__init__()
        if model.config.variant is not Variant.RNN:
            raise ConfigError(f"only the {Variant.RNN.value} variant exports as a streaming step, "
                              f"got {model.config.variant.value}")
        self.net = optimize_for_inference(model)
        self.grid = g = grid if grid is not None else model.config.grid
        model.config.check_grid(g)
        # `F.affine_grid`'s base grid (normalised x, y, 1 at the cell centres) as a constant, so
        # that the graph samples with one MatMul (the exporter's affine_grid is slow).
        # The state's grid: the outputs' one, or cells `state_stride` times the size.
        self.state_grid = s = model.config.state_grid(g)
        identity = torch.eye(2, 3)[None]
        base = F.affine_grid(identity, [1, 1, s.H, s.W], align_corners=ALIGN_CORNERS)  # (1,h,w,2)
        base = torch.cat([base, torch.ones(1, s.H, s.W, 1)], -1).reshape(1, s.H * s.W, 3)
        self.register_buffer("base_grid", base, persistent=False)

    def forward(self, point_features: torch.Tensor, point_voxel: torch.Tensor,
                voxel_slot: torch.Tensor, column_cell: torch.Tensor, hidden_prev: torch.Tensor,
                curr_from_prev: torch.Tensor):
        net, grid = self.net, self.grid
        enc = net.encoder
        Z, H, W = grid.Z, grid.H, grid.W
        M, ncol = voxel_slot.shape[0], column_cell.shape[0]
        vf = enc.vfe.forward_pooled(point_features, point_voxel,
                                    lambda f: _scatter_max(f, point_voxel, M))  # (M, C)
        C = vf.shape[1]
        stacked = vf.new_zeros((ncol * Z, C)).index_put((voxel_slot,), vf).reshape(ncol, Z * C)
        cols = enc.squash(stacked)  # (Ncol, C')
        dense = cols.new_zeros((H * W, cols.shape[1])).index_put((column_cell,), cols)  # (H*W, C')
        x = enc.convs(dense.reshape(1, H, W, -1).permute(0, 3, 1, 2))  # (1, C', h, w)
        # The warp's theta in float32: ONNX Runtime has no float64 Atan; a BEV warp needs no more.
        state = self.state_grid
        theta = warp_theta(state, curr_from_prev.to(torch.float32))  # (1, 2, 3)
        sample_at = (self.base_grid @ theta.transpose(1, 2)).reshape(1, state.H, state.W, 2)
        warped = F.grid_sample(hidden_prev, sample_at, mode="bilinear", padding_mode="zeros",
                               align_corners=ALIGN_CORNERS)  # (1, C_h, h, w)
        cell = net.cell
        hidden = cell.update(cell.fuse(torch.cat([x, warped], dim=1)))
        out = net.decode(hidden)
        return hidden, out.velocity, out.seg_logit


def _scatter_max(x: torch.Tensor, index: torch.Tensor, num_rows: int) -> torch.Tensor:
    """(N, C) rows -> (num_rows, C) row-wise max by `index` (N,): exported as one ScatterND with
    reduction "max" (ONNX Runtime runs it ~20x faster than ScatterElements' elementwise form)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "index_reduce() is in beta"
        return x.new_full((num_rows, x.shape[1]), float("-inf")).index_reduce(0, index, x, "amax")


def _index_amax_onnx(self, dim: int, index, source, reduce: str, include_self: bool = True):
    """aten.index_reduce(self, 0, index, source, "amax")
    -> ScatterND(self, index[:, None], source, reduction="max")."""
    from onnxscript import opset18 as op

    return op.ScatterND(self, op.Unsqueeze(index, [1]), source, reduction="max")


def example_points(grid: GridConfig, config, n: int = 512) -> torch.Tensor:
    """(n, C) points of a small synthetic sweep inside `grid`, in `config.point_features`
    order, to trace graphs with (their sizes are traced as sizes, not kept)."""
    g = torch.Generator().manual_seed(0)
    lo = torch.tensor([grid.x_min_m, grid.y_min_m, grid.z_min_m])
    hi = torch.tensor([grid.x_max_m, grid.y_max_m, grid.z_max_m])
    xyz = lo + (hi - lo) * torch.rand(n, 3, generator=g)
    return torch.cat([xyz, torch.rand(n, config.num_point_features - 3, generator=g)], 1)


def _example(step: StreamingStep) -> tuple[torch.Tensor, ...]:
    """Inputs of a small synthetic sweep, to trace the graph with."""
    grid, config = step.grid, step.net.config
    pts = example_points(grid, config)
    inputs = step_inputs(voxelize(pts, torch.zeros(len(pts), dtype=torch.int64), grid, 1), grid)
    state = step.state_grid
    hidden = torch.zeros(1, config.hidden_channels, state.H, state.W)
    return (*inputs, hidden, torch.eye(4, dtype=torch.float64)[None])


def _export(step: StreamingStep, example: tuple, dynamic: tuple):
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        return torch.onnx.export(
            step, example, dynamo=True, opset_version=OPSET, input_names=list(INPUT_NAMES),
            output_names=list(OUTPUT_NAMES), dynamic_shapes=dynamic, verbose=False, optimize=True,
            custom_translation_table={torch.ops.aten.index_reduce.default: _index_amax_onnx})


def onnx_bytes(model: AMDNet, *, grid: GridConfig | None = None,
               metadata: dict[str, str] | None = None) -> bytes:
    """The serialised ONNX model of `StreamingStep(model, grid)` (opset `OPSET`).

    Its metadata holds the model config (`model_config`, JSON), the graph's I/O convention
    (`io`) and any `metadata` strings given. Needs the `onnx` extra (onnx, onnxscript).
    """
    try:
        import onnx  # noqa: F401  (the exporter needs both)
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise ConfigError(f"ONNX export needs the onnx extra: "
                          f"pip install 'motion-workbench[onnx]' ({e})") from e
    step = StreamingStep(model, grid).eval()
    example = _example(step)
    N, M, ncol = (torch.export.Dim(n, min=1) for n in ("num_points", "num_voxels", "num_columns"))
    dynamic = ({0: N}, {0: N}, {0: M}, {0: ncol}, None, None)
    # The exporter logs a line for every torchvision op it cannot register; none is used here.
    registry_log = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registry_log.level
    registry_log.setLevel(logging.ERROR)
    try:
        program = _export(step, example, dynamic)
    finally:
        registry_log.setLevel(level)
    meta = {"model_config": json.dumps(model.config.to_dict(), sort_keys=True),
            "grid": json.dumps(step.grid.__dict__, sort_keys=True),
            "io": f"see docs/export.md: inputs {', '.join(INPUT_NAMES)}; "
                  f"outputs {', '.join(OUTPUT_NAMES)}",
            **(metadata or {})}
    program.model.metadata_props.update(meta)
    buf = io.BytesIO()
    program.save(buf)
    return buf.getvalue()


def export_onnx(model: AMDNet, path: str | Path, *, grid: GridConfig | None = None,
                metadata: dict[str, str] | None = None, force: bool = False) -> Path:
    """Write `onnx_bytes(model, ...)` to `path` (a temporary file renamed into place; an existing
    `path` is refused unless `force`)."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; pass force=True (--force) to replace it")
    data = onnx_bytes(model, grid=grid, metadata=metadata)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path
