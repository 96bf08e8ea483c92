"""ResNet18 with a Feature Pyramid Network, on BEV maps (composed in code like torchvision's)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BasicBlock", "ResNet18FPN"]


def _conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)


def _conv_bn_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(_conv3x3(in_channels, out_channels, stride), nn.BatchNorm2d(out_channels),
                         nn.ReLU(inplace=True))


class BasicBlock(nn.Module):
    """ResNet's two-conv residual block (torchvision `BasicBlock`, expansion 1)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = _conv3x3(in_channels, out_channels, stride)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.conv2 = _conv3x3(out_channels, out_channels)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = torch.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return torch.relu(out + identity)


def _stage(in_channels: int, out_channels: int, stride: int) -> nn.Sequential:
    # ResNet18: two BasicBlocks per stage, the first one strided.
    return nn.Sequential(BasicBlock(in_channels, out_channels, stride), BasicBlock(out_channels, out_channels))


class ResNet18FPN(nn.Module):
    """ResNet18 (base width `width`) + FPN merged top-down to stride 2.

    The stem is two strided 3x3 convs (strides 2 and 4) instead of ResNet's 7x7 + max-pool: the
    same stride 4 for the four stages (strides 4, 8, 16, 32, widths w, 2w, 4w, 8w), with the
    stride-2 stem output kept as the finest FPN level so the heads see 0.4 m detail.
    `forward`: (B, C_in, H, W) -> (B, fpn_channels, ceil(H/2), ceil(W/2)).

    `input_stride=2`: the input is already at stride 2 (`ModelConfig.state_stride`): no first
    stem conv, the input itself is the finest FPN level, and `forward` keeps its size,
    (B, C_in, h, w) -> (B, fpn_channels, h, w).
    """

    def __init__(self, in_channels: int, width: int = 64, fpn_channels: int = 64,
                 input_stride: int = 1):
        super().__init__()
        assert input_stride in (1, 2), input_stride
        w = width
        finest = w
        if input_stride == 1:
            self.stem1 = _conv_bn_relu(in_channels, w, stride=2)  # stride 2
            self.stem2 = _conv_bn_relu(w, w, stride=2)  # stride 4
        else:
            self.stem1 = nn.Identity()  # the input is at stride 2
            self.stem2 = _conv_bn_relu(in_channels, w, stride=2)  # stride 4
            finest = in_channels
        self.layer1 = _stage(w, w, 1)  # stride 4
        self.layer2 = _stage(w, 2 * w, 2)  # stride 8
        self.layer3 = _stage(2 * w, 4 * w, 2)  # stride 16
        self.layer4 = _stage(4 * w, 8 * w, 2)  # stride 32
        self.lateral = nn.ModuleList(
            nn.Conv2d(c, fpn_channels, 1) for c in (finest, w, 2 * w, 4 * w, 8 * w))
        self.out_channels = fpn_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, H, W = x.shape
        c1 = self.stem1(x)  # (B, w, H/2, W/2), or the input itself at input_stride 2
        c2 = self.layer1(self.stem2(c1))  # (B, w, H/4, W/4)
        c3 = self.layer2(c2)  # (B, 2w, H/8, W/8)
        c4 = self.layer3(c3)  # (B, 4w, H/16, W/16)
        c5 = self.layer4(c4)  # (B, 8w, H/32, W/32)
        feats = (c1, c2, c3, c4, c5)
        p = self.lateral[-1](c5)
        for lateral, c in zip(reversed(self.lateral[:-1]), reversed(feats[:-1])):
            # Sizes are ceil-halved per stride, so upsample to the finer map's exact size.
            p = lateral(c) + F.interpolate(p, size=c.shape[-2:], mode="nearest")
        # No 3x3 smoothing of the merged map here: each head starts with its own 3x3 conv.
        return p  # (B, fpn, H/2, W/2)
