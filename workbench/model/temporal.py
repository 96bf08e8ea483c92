"""The 3D conv over time of AMDNet-3Dconv and -PCT: T aligned BEV maps -> one map."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["TemporalConv"]


class TemporalConv(nn.Module):
    """Conv3d with kernel (T, 3, 3) over a (B, C, T, H, W) stack, oldest sweep first -> (B, C', H, W).

    The temporal kernel spans all `num_sweeps` maps (no temporal padding), so the output is one map;
    missing sweeps at the start of a stream are zero maps.
    """

    def __init__(self, in_channels: int, out_channels: int, num_sweeps: int):
        super().__init__()
        self.num_sweeps = num_sweeps
        self.conv = nn.Conv3d(in_channels, out_channels, (num_sweeps, 3, 3), padding=(0, 1, 1), bias=False)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, stack: torch.Tensor) -> torch.Tensor:
        B, C, T, H, W = stack.shape
        assert T == self.num_sweeps, (T, self.num_sweeps)
        y = self.conv(stack).squeeze(2)  # (B, C', H, W)
        return torch.relu(self.norm(y))
