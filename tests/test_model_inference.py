"""Inference rewrites (model/inference.py) and the CPU-friendly layers they rely on."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from workbench.model import Variant
from workbench.model.heads import _pointwise
from workbench.model.inference import fold_batchnorm, optimize_for_inference

from tests.model_helpers import SMALL_GRID, poses, small_model, sweep


@pytest.mark.parametrize("variant", list(Variant))
def test_optimised_copy_gives_the_eval_model_outputs(variant):
    """The BN-folded, channels-last copy computes what the eval-mode model computes."""
    model = small_model(variant)
    fast = optimize_for_inference(model)
    T = model.config.num_sweeps
    points = [torch.from_numpy(sweep(300, seed=t)) for t in range(T)]
    batch_index = [torch.zeros(300, dtype=torch.int64) for _ in range(T)]
    wfs = torch.from_numpy(poses(T))[None]
    with torch.no_grad():
        ref, got = model(points, batch_index, wfs, SMALL_GRID), fast(points, batch_index, wfs, SMALL_GRID)
    torch.testing.assert_close(got.velocity, ref.velocity, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(got.seg_logit, ref.seg_logit, atol=1e-4, rtol=1e-4)


def test_folding_removes_every_batchnorm_and_leaves_the_original():
    """After folding no BatchNorm remains in the copy; the original model keeps its norms."""
    model = small_model()
    fast = optimize_for_inference(model)
    norms = (nn.BatchNorm1d, nn.BatchNorm2d)
    assert not any(isinstance(m, norms) for m in fast.modules())
    assert any(isinstance(m, norms) for m in model.modules())


def test_folding_needs_eval_mode():
    """Folding a model in training mode is refused (batch statistics cannot be folded)."""
    with pytest.raises(AssertionError, match="eval"):
        fold_batchnorm(small_model().train())


def test_pointwise_matmul_equals_a_1x1_conv():
    """The matmul form of a 1x1 conv gives the conv's result."""
    torch.manual_seed(0)
    conv = nn.Conv2d(5, 3, 1)
    x = torch.randn(2, 5, 7, 6)
    torch.testing.assert_close(_pointwise(conv, x), conv(x), atol=1e-5, rtol=1e-5)
