"""The two output branches: velocity (2 channels, m/s) and dynamic/static segmentation (1 logit)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["OutputHead", "MotionHeads"]


def _pointwise(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """A 1x1 conv as a matmul over channels (B, C, H, W) -> (B, C', H, W): the same result, but
    torch's CPU conv picks a slow path for 1x1 kernels with few output channels."""
    y = F.linear(x.permute(0, 2, 3, 1), conv.weight.flatten(1), conv.bias)  # (B, H, W, C')
    return y.permute(0, 3, 1, 2)  # (B, C', H, W), channels-last memory


class OutputHead(nn.Module):
    """A 3x3 conv at the FPN's stride 2, a learned 2x upsampling back to the full grid, plus a 1x1
    skip from the full-resolution state so each 0.2 m cell keeps its own detail.

    `forward(features (B, C_f, h, w), full (B, C_h, H, W))` -> (B, out, H, W), h = ceil(H/2).
    With `full_channels=0` there is no skip: `full` is None and the output is (B, out, 2h, 2w).
    """

    def __init__(self, in_channels: int, full_channels: int, head_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, head_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(head_channels), nn.ReLU(inplace=True))
        # A 2x2 stride-2 transposed conv written as a 1x1 conv to 4 sub-cells + pixel shuffle:
        # the same map, on CPU several times faster than ConvTranspose2d.
        self.up = nn.Conv2d(head_channels, 4 * out_channels, 1)
        self.skip = nn.Conv2d(full_channels, out_channels, 1, bias=False) if full_channels else None

    def forward(self, features: torch.Tensor, full: torch.Tensor | None) -> torch.Tensor:
        up = F.pixel_shuffle(_pointwise(self.up, self.conv(features)), 2)  # (B, out, 2h, 2w)
        if self.skip is None:
            return up
        B, C, H, W = full.shape
        return up[:, :, :H, :W] + _pointwise(self.skip, full)


class MotionHeads(nn.Module):
    """Velocity (vx, vy in m/s, sensor axes) and segmentation logit grids at full resolution."""

    def __init__(self, in_channels: int, full_channels: int, head_channels: int):
        super().__init__()
        self.velocity = OutputHead(in_channels, full_channels, head_channels, 2)
        self.segmentation = OutputHead(in_channels, full_channels, head_channels, 1)

    def forward(self, features: torch.Tensor, full: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.velocity(features, full), self.segmentation(features, full)
