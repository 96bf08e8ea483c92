"""The paper's recurrent cell: Ĥ = W(H_prev, T), X̂ = Conv2D([X, Ĥ]), H = Conv2D(X̂)."""

from __future__ import annotations

import torch
from torch import nn

from workbench.grid import GridConfig
from workbench.model.egomotion import warp

__all__ = ["MotionCell"]


class MotionCell(nn.Module):
    """One step of AMDNet's recurrence on BEV maps.

    Each Conv2D is 3x3 + BatchNorm + ReLU: BN keeps the state's scale fixed over steps (in eval it is
    a fixed affine map, so streaming equals the batch forward) and ReLU keeps the state >= 0, so
    the warp's zero padding reads as "nothing seen there yet". With `use_odometry=False`
    (AMDNet-RNN-no-odo) the previous state is used as it is, unwarped.
    """

    def __init__(self, in_channels: int, hidden_channels: int, *, use_odometry: bool = True):
        super().__init__()
        self.use_odometry = use_odometry
        self.hidden_channels = hidden_channels
        self.fuse = nn.Sequential(  # X̂ = Conv2D([X, Ĥ])
            nn.Conv2d(in_channels + hidden_channels, hidden_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden_channels), nn.ReLU(inplace=True))
        self.update = nn.Sequential(  # H = Conv2D(X̂)
            nn.Conv2d(hidden_channels, hidden_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(hidden_channels), nn.ReLU(inplace=True))

    def initial_state(self, x: torch.Tensor) -> torch.Tensor:
        """The zero state matching features `x` (B, C, H, W) -> (B, C_h, H, W)."""
        B, C, H, W = x.shape
        return x.new_zeros((B, self.hidden_channels, H, W))

    def compensate(self, hidden: torch.Tensor, curr_from_prev: torch.Tensor | None,
                   grid: GridConfig) -> torch.Tensor:
        """Ĥ_{i-1} = W(H_{i-1}, T_{i-1,i}, D), or H_{i-1} itself without odometry."""
        if not self.use_odometry:
            return hidden
        assert curr_from_prev is not None, "the odometry cell needs curr_from_prev"
        return warp(hidden, curr_from_prev, grid)

    def forward(self, x: torch.Tensor, hidden_prev: torch.Tensor | None,
                curr_from_prev: torch.Tensor | None, grid: GridConfig) -> torch.Tensor:
        """`x` (B, C, H, W) features of sweep i, `hidden_prev` (B, C_h, H, W) in frame i-1 or None
        (start of a sequence: zeros, nothing to warp), `curr_from_prev` (B, 4, 4) float64 -> H_i."""
        B, C, H, W = x.shape
        if hidden_prev is None:
            warped = self.initial_state(x)
        else:
            warped = self.compensate(hidden_prev, curr_from_prev, grid)  # (B, C_h, H, W)
        return self.update(self.fuse(torch.cat([x, warped], dim=1)))
