"""AMDNet: VFE -> ego-motion compensation + RNN cell (or 3D conv over time) -> ResNet18-FPN -> heads.

The four variants of the paper's Table 1 are options of this one module (`ModelConfig.variant`):
- RNN: H_i = cell(X_i, W(H_{i-1}, T_{i-1,i})), the warp compensating the ego motion.
- NO_ODO: the same cell without the warp.
- CONV3D: the T feature maps X_t are warped into the last frame, stacked, and a 3D conv over
  time fuses them.
- PCT: the T raw clouds are moved into the last frame before the VFE (no warp); a 3D conv over
  time fuses the T maps. The whole sequence is recomputed for each new sweep.
The stage methods (`voxelize`, `encode`, `cell_step`, `fuse`, `decode`) are public so that the
streaming API (`stream.py`) and the benchmark run exactly the code the batch forward runs.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from workbench.errors import InputError
from workbench.grid import GridConfig, curr_from_prev
from workbench.model.config import ModelConfig, Variant
from workbench.model.backbone import ResNet18FPN
from workbench.model.egomotion import warp
from workbench.model.heads import MotionHeads
from workbench.model.rnn import MotionCell
from workbench.model.temporal import TemporalConv
from workbench.model.vfe import BevEncoder
from workbench.model.voxelize import Voxels, voxelize

__all__ = ["AMDNet", "AMDNetOutput", "transform_points"]


class AMDNetOutput(NamedTuple):
    """The grids of the last sweep, in its sensor frame (`workbench.grid` axes).

    `velocity` (B, 2, H, W) raw (unmasked) vx, vy in m/s; `seg_logit` (B, 1, H, W) dynamic logit.
    With `forward(..., steps=k)` (RNN variants) each of the last k sweeps has its grids:
    `velocity` (B, k, 2, H, W), `seg_logit` (B, k, 1, H, W), each step in its own sweep's frame.
    """

    velocity: torch.Tensor
    seg_logit: torch.Tensor

    def dynamic_prob(self) -> torch.Tensor:
        return torch.sigmoid(self.seg_logit)

    def masked_velocity(self, threshold: float = 0.5) -> torch.Tensor:
        """The paper's output: velocity x binarised segmentation (p_dynamic > threshold)."""
        return self.velocity * (self.dynamic_prob() > threshold).to(self.velocity.dtype)


def transform_points(points: torch.Tensor, batch_index: torch.Tensor, dst_from_src: torch.Tensor) -> torch.Tensor:
    """Move the x, y, z columns of `points` (N, C) by the (B, 4, 4) float64 `dst_from_src` of each
    point's batch element (`batch_index` (N,)); other columns are kept. Computed in float64."""
    m = dst_from_src.to(device=points.device, dtype=torch.float64)[batch_index]  # (N, 4, 4)
    xyz = points[:, :3].double()
    moved = torch.einsum("nab,nb->na", m[:, :3, :3], xyz) + m[:, :3, 3]  # (N, 3)
    return torch.cat([moved.to(points.dtype), points[:, 3:]], dim=1)


class AMDNet(nn.Module):
    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = c = config
        in_features = 6 + (c.num_point_features - 3)  # x, y, z, x-xc, y-yc, z-zc + extras
        self.encoder = BevEncoder(in_features, c.vfe_channels, c.grid.Z, c.bev_channels,
                                  stride=c.state_stride)
        if c.variant.is_recurrent:
            self.cell = MotionCell(c.bev_channels, c.hidden_channels, use_odometry=c.variant is Variant.RNN)
        else:
            self.temporal = TemporalConv(c.bev_channels, c.hidden_channels, c.num_sweeps)
        self.backbone = ResNet18FPN(c.hidden_channels, c.backbone_width, c.fpn_channels,
                                    input_stride=c.state_stride)
        # At state_stride 2 the state is at the FPN's stride: no full-resolution skip.
        skip = c.hidden_channels if c.state_stride == 1 else 0
        self.heads = MotionHeads(c.fpn_channels, skip, c.head_channels)
        names = c.point_features
        self._intensity_col = names.index("intensity") if "intensity" in names else None

    # ---- stages -------------------------------------------------------------------------------
    def voxelize(self, points: torch.Tensor, batch_index: torch.Tensor, grid: GridConfig,
                 batch_size: int) -> Voxels:
        """Raw points (N, C) in `config.point_features` order -> voxels (intensity scaled here)."""
        if self._intensity_col is not None:
            col = self._intensity_col
            scaled = (points[:, col:col + 1] / self.config.intensity_scale).clamp(0.0, 1.0)
            points = torch.cat([points[:, :col], scaled, points[:, col + 1:]], dim=1)
        return voxelize(points, batch_index, grid, batch_size)

    def encode(self, voxels: Voxels, batch_size: int, grid: GridConfig) -> torch.Tensor:
        """Voxels -> BEV features X (batch_size, bev_channels, H, W) on `config.state_grid(grid)`."""
        return self.encoder(voxels, batch_size, grid)

    def cell_step(self, x: torch.Tensor, hidden_prev: torch.Tensor | None,
                  curr_from_prev_: torch.Tensor | None, grid: GridConfig) -> torch.Tensor:
        """RNN variants: (B, C, H, W) features + previous state (or None) -> H_i (B, C_h, H, W),
        on `config.state_grid(grid)` (`grid` is the outputs' grid)."""
        return self.cell(x, hidden_prev, curr_from_prev_, self.config.state_grid(grid))

    def fuse(self, frames: list[torch.Tensor | None]) -> torch.Tensor:
        """3Dconv / PCT: the aligned maps of the last sweeps, oldest first, each (B, C, H, W) or None
        (missing) -> (B, C_h, H, W). Fewer than `num_sweeps` are zero-padded at the oldest end."""
        T = self.config.num_sweeps
        frames = list(frames)[-T:]
        ref = next(f for f in frames if f is not None)
        frames = [None] * (T - len(frames)) + frames
        stack = torch.stack([torch.zeros_like(ref) if f is None else f for f in frames], dim=2)  # (B, C, T, H, W)
        return self.temporal(stack)

    def decode(self, hidden: torch.Tensor) -> AMDNetOutput:
        """H (B, C_h, h, w) -> velocity (B, 2, H, W) and segmentation logit (B, 1, H, W) on the
        outputs' grid (h = H / state_stride)."""
        velocity, seg_logit = self.heads(self.backbone(hidden),
                                         hidden if self.config.state_stride == 1 else None)
        return AMDNetOutput(velocity, seg_logit)

    # ---- training / batch forward ------------------------------------------------------------
    def forward(self, points: list[torch.Tensor], batch_index: list[torch.Tensor],
                world_from_sensor: torch.Tensor, grid: GridConfig, *, steps: int | None = None) -> AMDNetOutput:
        """Run a batch of B sequences of T sweeps and return the grids of the last sweep.

        `points[t]` (N_t, C) float32 in `config.point_features` order (raw intensity);
        `batch_index[t]` (N_t,) int64 in [0, B); `world_from_sensor` (B, T, 4, 4) float64 poses of
        each sweep (the model computes `curr_from_prev` itself); `grid` this batch's extent, with
        the model's cells and layers. `steps=k` (RNN variants only, 1 <= k <= T) returns the
        grids of the last k sweeps, (B, k, ...), for a loss on several steps of a sequence.
        """
        B, T = self._check_inputs(points, batch_index, world_from_sensor, grid)
        poses = world_from_sensor.detach().to("cpu", torch.float64).numpy()  # (B, T, 4, 4)
        variant = self.config.variant
        if steps is not None:
            if not variant.is_recurrent:
                raise InputError(f"steps={steps} needs a recurrent variant, got {variant.value}")
            if not 1 <= steps <= T:
                raise InputError(f"steps must be in [1, {T}] for {T} sweeps, got {steps}")
        if variant is Variant.PCT:
            # Move every sweep's cloud into the last sweep's frame before the VFE.
            last_from_t = torch.from_numpy(curr_from_prev(poses, poses[:, -1:]))  # (B, T, 4, 4)
            points = [transform_points(p, b, last_from_t[:, t]) for t, (p, b) in enumerate(zip(points, batch_index))]
        x = self._encode_sequence(points, batch_index, B, grid)  # (T, B, C, H, W)
        if variant.is_recurrent:
            cfp = torch.from_numpy(curr_from_prev(poses[:, :-1], poses[:, 1:]))  # (B, T-1, 4, 4)
            hidden, states = None, []
            for t in range(T):
                hidden = self.cell_step(x[t], hidden, cfp[:, t - 1] if t > 0 else None, grid)
                states.append(hidden)
            if steps is None:
                return self.decode(hidden)
            out = self.decode(torch.cat(states[T - steps:], dim=0))  # (steps*B, ...)
            return AMDNetOutput(*(y.view(steps, B, *y.shape[1:]).transpose(0, 1) for y in out))
        frames = list(x.unbind(0))
        if variant is Variant.CONV3D:
            last_from_t = torch.from_numpy(curr_from_prev(poses, poses[:, -1:]))  # (B, T, 4, 4)
            frames = [warp(f, last_from_t[:, t], grid) if t < T - 1 else f for t, f in enumerate(frames)]
        return self.decode(self.fuse(frames))

    def _encode_sequence(self, points: list[torch.Tensor], batch_index: list[torch.Tensor], B: int,
                         grid: GridConfig) -> torch.Tensor:
        """All T sweeps through one voxelise + VFE pass (frame t*B + b) -> (T, B, C, H, W)."""
        T = len(points)
        frame = torch.cat([b + t * B for t, b in enumerate(batch_index)])
        voxels = self.voxelize(torch.cat(points), frame, grid, T * B)
        x = self.encode(voxels, T * B, grid)  # (T*B, C, H, W)
        return x.view(T, B, *x.shape[1:])  # (T, B, C, H, W)

    def _check_inputs(self, points, batch_index, world_from_sensor, grid) -> tuple[int, int]:
        if world_from_sensor.ndim != 4 or world_from_sensor.shape[2:] != (4, 4):
            raise InputError(f"world_from_sensor must be (B, T, 4, 4), got {tuple(world_from_sensor.shape)}")
        B, T = world_from_sensor.shape[:2]
        if len(points) != T or len(batch_index) != T:
            raise InputError(f"expected {T} point tensors and batch indices (one per sweep), "
                             f"got {len(points)} and {len(batch_index)}")
        C = self.config.num_point_features
        for t, (p, b) in enumerate(zip(points, batch_index)):
            if p.ndim != 2 or p.shape[1] != C:
                raise InputError(f"points[{t}] must be (N, {C}) with columns {self.config.point_features}, "
                                 f"got {tuple(p.shape)}")
            if b.shape != (p.shape[0],) or b.dtype != torch.int64:
                raise InputError(f"batch_index[{t}] must be ({p.shape[0]},) int64, got "
                                 f"{tuple(b.shape)} {b.dtype}")
        self.config.check_grid(grid)
        return B, T
