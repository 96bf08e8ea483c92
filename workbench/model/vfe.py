"""VoxelNet-style Voxel Feature Encoder and the BEV column encoder (paper §VFE; no 3D convs)."""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from workbench.grid import GridConfig
from workbench.model.voxelize import Voxels

__all__ = ["VFELayer", "VoxelFeatureEncoder", "ColumnSquash", "BevEncoder"]


def _voxel_max(x: torch.Tensor, point_voxel: torch.Tensor, num_voxels: int,
               counts: torch.Tensor | None = None) -> torch.Tensor:
    """(N, C) per-point features -> (M, C) per-voxel max (every voxel has >= 1 point).

    With `counts` (M,) the rows come voxel by voxel (`Voxels.sorted_features`), `counts[v]` of
    them for voxel v, and the max is a segment reduction over contiguous rows (no scatter).
    """
    N, C = x.shape
    if counts is not None and N > 0:  # segment_reduce refuses empty input
        return torch.segment_reduce(x, "max", lengths=counts, axis=0)
    out = x.new_full((num_voxels, C), float("-inf"))
    index = point_voxel.unsqueeze(1).expand(N, C)
    return out.scatter_reduce(0, index, x, reduce="amax", include_self=True)


class VFELayer(nn.Module):
    """Shared Linear + BN + ReLU per point, then concatenation with the voxel's max-pooled feature."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        assert out_channels % 2 == 0, out_channels
        self.linear = nn.Linear(in_channels, out_channels // 2, bias=False)
        self.norm = nn.BatchNorm1d(out_channels // 2)

    def forward(self, x: torch.Tensor, point_voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
        f = torch.relu(self.norm(self.linear(x)))  # (N, C/2)
        pooled = _voxel_max(f, point_voxel, num_voxels)  # (M, C/2)
        return torch.cat([f, pooled[point_voxel]], dim=1)  # (N, C)


def _narrow_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """F.linear for many rows and a few outputs (N, C_in) -> (N, C_out): computed as the
    (C_out, N) product and transposed back, since CPU GEMMs are several times slower when the
    output has under 16 columns."""
    return torch.addmm(bias[:, None], weight, x.t()).t().contiguous()  # (N, C_out)


def _affine(linear: nn.Linear, norm: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """An eval-mode Linear followed by its norm (BatchNorm with running statistics, or Identity once
    folded) as one affine map: weight (C_out, C_in), bias (C_out,)."""
    weight = linear.weight
    bias = linear.bias if linear.bias is not None else weight.new_zeros(weight.shape[0])
    if isinstance(norm, nn.BatchNorm1d):
        scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)  # (C_out,)
        weight, bias = weight * scale[:, None], (bias - norm.running_mean) * scale + norm.bias
    else:
        assert isinstance(norm, nn.Identity), type(norm)
    return weight, bias


class VoxelFeatureEncoder(nn.Module):
    """Stacked VFE layers, a last pointwise Linear + BN + ReLU, then a max-pool per voxel.

    `channels` = (c_1, ..., c_L): VFE layers of widths c_1..c_{L-1}, then the last linear to c_L.

    In eval mode the same map is computed without building the (N, c) concatenations. A layer's
    input is [f, pooled[voxel]], so its linear is W_a f + (W_b pooled)[voxel]: the second term is
    computed once per voxel and gathered. The last layer needs no per-point output at all: with
    a per-voxel constant c and a monotone ReLU, max_n relu(a_n + c) = relu(max_n a_n + c), which
    holds in floating point too (rounding is monotone), so only the max of W_a f is taken over
    the points. Training mode runs the layers as written (BatchNorm needs the per-point batch).
    """

    def __init__(self, in_channels: int, channels: tuple[int, ...]):
        super().__init__()
        layers, c = [], in_channels
        for out in channels[:-1]:
            layers.append(VFELayer(c, out))
            c = out
        self.layers = nn.ModuleList(layers)
        self.last = nn.Linear(c, channels[-1], bias=False)
        self.last_norm = nn.BatchNorm1d(channels[-1])
        self.out_channels = channels[-1]

    def forward(self, features: torch.Tensor, point_voxel: torch.Tensor, num_voxels: int,
                counts: torch.Tensor | None = None) -> torch.Tensor:
        """(N, F) point features -> (M, C) voxel features. `counts` (M,): the rows are sorted by
        voxel with that many per voxel (see `_voxel_max`; eval mode only)."""
        if not self.training:
            return self._forward_eval(features, point_voxel, num_voxels, counts)
        assert counts is None, "training takes the points in any order"
        x = features
        for layer in self.layers:
            x = layer(x, point_voxel, num_voxels)
        x = torch.relu(self.last_norm(self.last(x)))  # (N, C)
        return _voxel_max(x, point_voxel, num_voxels)

    def _forward_eval(self, features: torch.Tensor, point_voxel: torch.Tensor, num_voxels: int,
                      counts: torch.Tensor | None) -> torch.Tensor:
        return self.forward_pooled(features, point_voxel,
                                   lambda x: _voxel_max(x, point_voxel, num_voxels, counts))

    def forward_pooled(self, features: torch.Tensor, point_voxel: torch.Tensor,
                       voxel_max: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """The eval-mode VFE with the caller's max-pool `voxel_max`: (N, C) -> (M, C) per voxel."""
        assert not self.training, "the split form needs fixed norms (eval mode)"
        point, voxel = features, None  # the layer input is [point, voxel[point_voxel]]
        for layer in self.layers:
            weight, bias = _affine(layer.linear, layer.norm)
            pre = self._split_linear(point, voxel, point_voxel, weight, bias)
            point = torch.relu(pre)  # (N, C/2)
            voxel = voxel_max(point)  # (M, C/2)
        weight, bias = _affine(self.last, self.last_norm)
        c = point.shape[1]
        pooled = voxel_max(F.linear(point, weight[:, :c].contiguous()))  # (M, C)
        if voxel is not None:
            pooled = torch.addmm(pooled, voxel, weight[:, c:].t())
        return torch.relu(pooled + bias)

    @staticmethod
    def _split_linear(point: torch.Tensor, voxel: torch.Tensor | None, point_voxel: torch.Tensor,
                      weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """linear([point, voxel[point_voxel]]), the voxel half computed per voxel -> (N, C_out)."""
        if voxel is None:
            return _narrow_linear(point, weight, bias)
        c = point.shape[1]
        per_voxel = F.linear(voxel, weight[:, c:], bias)  # (M, C_out)
        return torch.addmm(per_voxel.index_select(0, point_voxel), point, weight[:, :c].t())


class ColumnSquash(nn.Module):
    """The paper's 1x1 convs over the non-empty BEV columns only.

    A 1x1 conv is a Linear over channels, so it is applied to the (Ncol, C*Z) matrix of the
    non-empty columns and the result scattered into the dense map; empty columns stay 0 (they hold
    no points, as in a sparse conv). BN statistics are taken over the non-empty columns.
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.linear1 = nn.Linear(in_channels, out_channels, bias=False)
        self.norm1 = nn.BatchNorm1d(out_channels)
        self.linear2 = nn.Linear(out_channels, out_channels, bias=False)
        self.norm2 = nn.BatchNorm1d(out_channels)
        self.out_channels = out_channels

    def forward(self, stacked: torch.Tensor) -> torch.Tensor:
        """(Ncol, C*Z) -> (Ncol, C')."""
        x = torch.relu(self.norm1(self.linear1(stacked)))
        return torch.relu(self.norm2(self.linear2(x)))


class BevEncoder(nn.Module):
    """Voxels -> BEV features X (B, C', H, W): VFE, vertical stack, sparse 1x1 squash, two 3x3 convs.

    `stride` 2 makes the first 3x3 conv strided: X is then (B, C', H/2, W/2).
    """

    def __init__(self, in_point_features: int, vfe_channels: tuple[int, ...], num_layers_z: int,
                 bev_channels: int, stride: int = 1):
        super().__init__()
        self.stride = stride
        self.vfe = VoxelFeatureEncoder(in_point_features, vfe_channels)
        self.num_layers_z = num_layers_z
        self.squash = ColumnSquash(vfe_channels[-1] * num_layers_z, bev_channels)
        self.convs = nn.Sequential(
            nn.Conv2d(bev_channels, bev_channels, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(bev_channels), nn.ReLU(inplace=True),
            nn.Conv2d(bev_channels, bev_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(bev_channels), nn.ReLU(inplace=True),
        )
        self.out_channels = bev_channels

    def stack_columns(self, voxel_features: torch.Tensor, voxels: Voxels) -> torch.Tensor:
        """(M, C) voxel features -> (Ncol, Z*C) column stack (empty layers are 0)."""
        M, C = voxel_features.shape
        Z = self.num_layers_z
        ncol = voxels.columns.shape[0]
        flat = voxels.column * Z + voxels.coords[:, 1]  # (M,) row in the (Ncol*Z, C) matrix
        stacked = voxel_features.new_zeros((ncol * Z, C)).index_copy_(0, flat, voxel_features)
        return stacked.view(ncol, Z * C)  # (Ncol, Z*C), layer-major

    def scatter_dense(self, column_features: torch.Tensor, voxels: Voxels, batch_size: int,
                      grid: GridConfig) -> torch.Tensor:
        """(Ncol, C') -> (B, C', H, W) dense map, 0 at empty columns."""
        ncol, C = column_features.shape
        H, W = grid.H, grid.W
        cols = voxels.columns
        flat = (cols[:, 0] * H + cols[:, 1]) * W + cols[:, 2]
        dense = column_features.new_zeros((batch_size * H * W, C)).index_copy_(0, flat, column_features)
        return dense.view(batch_size, H, W, C).permute(0, 3, 1, 2)  # (B, C', H, W), channels-last memory

    def forward(self, voxels: Voxels, batch_size: int, grid: GridConfig) -> torch.Tensor:
        assert grid.Z == self.num_layers_z, (grid.Z, self.num_layers_z)
        counts = None if self.training else voxels.counts  # eval: segment maxima, no scatter
        vf = self.vfe(voxels.sorted_features, voxels.sorted_voxel, voxels.num_voxels,
                      counts)  # (M, C)
        cols = self.squash(self.stack_columns(vf, voxels))  # (Ncol, C')
        x = self.scatter_dense(cols, voxels, batch_size, grid)  # (B, C', H, W)
        return self.convs(x)
