"""The two output branches: velocity (2 channels, m/s) and dynamic/static segmentation (1 logit)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["OutputHead", "MotionHeads"]


class OutputHead(nn.Module):
    """A 3x3 conv at the FPN's stride 2, a learned 2x upsampling back to the full grid, plus a 1x1
    skip from the full-resolution state so each 0.2 m cell keeps its own detail.

    `forward(features (B, C_f, h, w), full (B, C_h, H, W))` -> (B, out, H, W), h = ceil(H/2).
    """

    def __init__(self, in_channels: int, full_channels: int, head_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, head_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(head_channels), nn.ReLU(inplace=True))
        self.up = nn.ConvTranspose2d(head_channels, out_channels, 2, stride=2)
        self.skip = nn.Conv2d(full_channels, out_channels, 1, bias=False)

    def forward(self, features: torch.Tensor, full: torch.Tensor) -> torch.Tensor:
        B, C, H, W = full.shape
        up = self.up(self.conv(features))[:, :, :H, :W]  # (B, out, H, W): crop the odd-size pad
        return up + self.skip(full)


class MotionHeads(nn.Module):
    """Velocity (vx, vy in m/s, sensor axes) and segmentation logit grids at full resolution."""

    def __init__(self, in_channels: int, full_channels: int, head_channels: int):
        super().__init__()
        self.velocity = OutputHead(in_channels, full_channels, head_channels, 2)
        self.segmentation = OutputHead(in_channels, full_channels, head_channels, 1)

    def forward(self, features: torch.Tensor, full: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.velocity(features, full), self.segmentation(features, full)
