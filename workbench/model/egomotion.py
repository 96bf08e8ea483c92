"""The ego-motion compensation layer `W(H, T_{i-1,i}, D)`: a differentiable BEV warp."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from workbench.errors import InputError
from workbench.grid import ALIGN_CORNERS, GridConfig, warp_theta

__all__ = ["warp"]


def warp(hidden: torch.Tensor, curr_from_prev: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """Resample a BEV map of the previous sensor frame into the current one.

    Convention:
    - `hidden` (B, C, H, W), a map on `grid` in the previous sensor frame (column j follows x,
      row i follows y; `workbench.grid`). Output (B, C, H, W) on the same grid, current frame.
    - `curr_from_prev` (B, 4, 4), the paper's `T_{i-1,i} = T_i^{-1} T_{i-1}`
      (`workbench.grid.curr_from_prev`): it maps previous-frame points (metres) to the current
      frame. Only its yaw and planar shift are used (`workbench.grid.warp_theta`).
    - Bilinear interpolation, zeros outside the previous map, `align_corners=ALIGN_CORNERS`
      (False): content at metric p in the previous frame lands at `curr_from_prev @ p`.
    - Differentiable with respect to `hidden` (and the transform); any float dtype. A channels-last
      input gives a channels-last output.
    """
    B, C, H, W = hidden.shape
    if curr_from_prev.shape != (B, 4, 4):
        raise InputError(f"curr_from_prev must be a ({B}, 4, 4) tensor, got {tuple(curr_from_prev.shape)}")
    if (H, W) != grid.shape:
        raise InputError(f"hidden is {H}x{W} but the grid is {grid.H}x{grid.W}")
    theta = warp_theta(grid, curr_from_prev.to(device=hidden.device)).to(hidden.dtype)  # (B, 2, 3)
    sample_at = F.affine_grid(theta, [B, C, H, W], align_corners=ALIGN_CORNERS)  # (B, H, W, 2)
    out = F.grid_sample(hidden, sample_at, mode="bilinear", padding_mode="zeros", align_corners=ALIGN_CORNERS)
    if hidden.is_contiguous(memory_format=torch.channels_last) and not hidden.is_contiguous():
        out = out.contiguous(memory_format=torch.channels_last)  # keep the caller's layout for its convs
    return out
