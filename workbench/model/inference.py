"""Inference-only rewrites of a trained AMDNet: BatchNorm folded into the layer before it, and
channels-last convolutions (both faster on CPU; the outputs equal the eval-mode model's)."""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["fold_batchnorm", "optimize_for_inference"]

_FOLDABLE = (nn.Linear, nn.Conv2d, nn.Conv3d)
_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d)


@torch.no_grad()
def _fold_pair(layer: nn.Module, bn: nn.modules.batchnorm._BatchNorm) -> None:
    """layer(x) then bn -> one layer: W' = W * g / sqrt(v + eps), b' = (b - m) * g / sqrt(v + eps) + beta."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)  # (C_out,)
    shape = (-1,) + (1,) * (layer.weight.ndim - 1)
    layer.weight.mul_(scale.view(shape))
    bias = layer.bias if layer.bias is not None else torch.zeros_like(bn.running_mean)
    new_bias = (bias - bn.running_mean) * scale + bn.bias
    layer.bias = nn.Parameter(new_bias)


def fold_batchnorm(model: nn.Module) -> nn.Module:
    """Fold, in place, every BatchNorm into the Linear / Conv registered just before it.

    Relies on this package's convention: a BatchNorm registered right after a Linear or Conv in
    the same parent (a Sequential, or attributes such as `conv1`, `bn1`) normalises exactly that
    layer's output. Folded norms become `nn.Identity`. Only valid in eval mode (running statistics).
    """
    assert not model.training, "fold_batchnorm needs an eval-mode model"
    for parent in list(model.modules()):
        children = list(parent.named_children())
        for (_, layer), (bn_name, bn) in zip(children, children[1:]):
            if isinstance(layer, _FOLDABLE) and isinstance(bn, _NORMS) and bn.track_running_stats:
                _fold_pair(layer, bn)
                setattr(parent, bn_name, nn.Identity())  # also replaces a Sequential's entry
    return model


def optimize_for_inference(model: nn.Module) -> nn.Module:
    """A folded, channels-last, eval-mode copy of `model` (the original is left untouched)."""
    fast = fold_batchnorm(copy.deepcopy(model).eval())
    for m in fast.modules():
        if isinstance(m, nn.Conv2d):
            m.to(memory_format=torch.channels_last)
    return fast
