"""The AMDNet loss on hand-made cases: L = L_vel + alpha * L_seg (numbers worked out by hand)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from workbench.model.loss import amdnet_loss

LN2 = math.log(2.0)


def _case(pred_v, seg_logit, label_v, known, dynamic, ignore):
    """One batch item on a 1 x W grid; pred_v / label_v are lists of (vx, vy) per cell."""
    t = lambda x, dt=torch.float32: torch.tensor(x, dtype=dt)  # noqa: E731
    output = SimpleNamespace(
        velocity=t(pred_v).T.reshape(1, 2, 1, -1).requires_grad_(),
        seg_logit=t(seg_logit).reshape(1, 1, 1, -1).requires_grad_(),
    )
    labels = SimpleNamespace(
        velocity=t(label_v).T.reshape(1, 2, 1, -1), known=t(known, torch.bool).reshape(1, 1, -1),
        dynamic=t(dynamic).reshape(1, 1, -1), ignore=t(ignore, torch.bool).reshape(1, 1, -1),
    )
    return output, labels


def test_hand_computed_total() -> None:
    """SmoothL1 over known cells plus 5 x weighted BCE (beta = 100) over all cells."""
    out, lab = _case(pred_v=[[0.5, 0.0], [3.0, 0.0]], seg_logit=[0.0, 0.0],
                     label_v=[[0.0, 0.0], [0.0, 0.0]], known=[True, True],
                     dynamic=[1.0, 0.0], ignore=[False, False])
    parts = amdnet_loss(out, lab)
    vel = (0.5 * 0.5 ** 2 + (3.0 - 0.5)) / 2  # SmoothL1: 0.5 d^2 below 1, |d| - 0.5 above
    seg = (100 * LN2 + LN2) / 2  # p_hat = 0.5: -100 log 0.5 for the dynamic cell, -log 0.5 else
    assert parts.vel.item() == pytest.approx(vel)
    assert parts.seg.item() == pytest.approx(seg)
    assert parts.total.item() == pytest.approx(vel + 5.0 * seg)


def test_velocity_only_on_known_cells() -> None:
    """An unknown cell's velocity error does not count, and the mean is over known cells only."""
    out, lab = _case(pred_v=[[0.0, 2.0], [9.0, 9.0], [0.0, 0.0]], seg_logit=[0.0, 0.0, 0.0],
                     label_v=[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], known=[True, False, True],
                     dynamic=[0.0, 0.0, 0.0], ignore=[False, False, False])
    parts = amdnet_loss(out, lab)
    assert parts.vel.item() == pytest.approx((2.0 - 0.5) / 2)


def test_no_known_cells_gives_zero_velocity_loss() -> None:
    """Without known cells L_vel is exactly 0, not NaN, and gradients stay finite."""
    out, lab = _case(pred_v=[[1.0, 1.0]], seg_logit=[2.0], label_v=[[0.0, 0.0]], known=[False],
                     dynamic=[0.0], ignore=[False])
    parts = amdnet_loss(out, lab)
    assert parts.vel.item() == 0.0
    parts.total.backward()
    assert torch.isfinite(out.velocity.grad).all() and torch.isfinite(out.seg_logit.grad).all()
    assert parts.seg.item() == pytest.approx(math.log1p(math.exp(2.0)))


def test_ignored_cells_leave_the_segmentation_loss() -> None:
    """Ignored cells are neither in the BCE sum nor in its count N."""
    out, lab = _case(pred_v=[[0.0, 0.0], [0.0, 0.0]], seg_logit=[0.0, 0.0],
                     label_v=[[0.0, 0.0], [0.0, 0.0]], known=[False, False],
                     dynamic=[1.0, 0.0], ignore=[True, False])
    assert amdnet_loss(out, lab).seg.item() == pytest.approx(LN2)


def test_large_logits_are_stable() -> None:
    """Confidently wrong logits give large but finite losses (computed from logits)."""
    out, lab = _case(pred_v=[[0.0, 0.0], [0.0, 0.0]], seg_logit=[-200.0, 200.0],
                     label_v=[[0.0, 0.0], [0.0, 0.0]], known=[False, False],
                     dynamic=[1.0, 0.0], ignore=[False, False])
    parts = amdnet_loss(out, lab)
    assert parts.seg.item() == pytest.approx((100 * 200.0 + 200.0) / 2)


def test_alpha_and_beta_are_parameters() -> None:
    """alpha scales L_seg in the total; beta weights the positive (dynamic) term."""
    out, lab = _case(pred_v=[[0.0, 0.0]], seg_logit=[0.0], label_v=[[0.0, 0.0]], known=[True],
                     dynamic=[1.0], ignore=[False])
    parts = amdnet_loss(out, lab, alpha=2.0, beta=10.0)
    assert parts.seg.item() == pytest.approx(10 * LN2)
    assert parts.total.item() == pytest.approx(2.0 * 10 * LN2)


def test_shape_mismatch_is_a_clear_error() -> None:
    """Labels of another grid size are refused, naming both shapes."""
    out, lab = _case(pred_v=[[0.0, 0.0]], seg_logit=[0.0], label_v=[[0.0, 0.0]], known=[True],
                     dynamic=[1.0], ignore=[False])
    lab.velocity = torch.zeros(1, 2, 1, 3)
    with pytest.raises(ValueError, match=r"\(1, 2, 1, 3\)"):
        amdnet_loss(out, lab)


def _with_background(background):
    out, lab = _case(pred_v=[[0.5, 0.0], [3.0, 0.0], [0.2, -0.1]], seg_logit=[0.0, 0.0, 0.0],
                     label_v=[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], known=[True, False, False],
                     dynamic=[0.0, 0.0, 0.0], ignore=[False, False, False])
    lab.background = None if background is None else torch.tensor(background).reshape(1, 1, -1)
    return out, lab


def test_background_velocity_term_pulls_the_static_world_to_zero() -> None:
    """With background_weight w, L_vel gains w x the mean SmoothL1 of the background cells'
    predicted velocity; w = 0 is the paper's loss whatever the labels hold."""
    out, lab = _with_background([False, True, True])
    paper = amdnet_loss(out, lab).vel.item()
    assert paper == pytest.approx(0.5 * 0.5 ** 2)  # the one known cell
    bg = ((3.0 - 0.5) + (0.5 * 0.2 ** 2 + 0.5 * 0.1 ** 2)) / 2
    parts = amdnet_loss(out, lab, background_weight=2.0)
    assert parts.vel.item() == pytest.approx(paper + 2.0 * bg)
    assert parts.total.item() == pytest.approx(parts.vel.item() + 5.0 * parts.seg.item())
    parts.total.backward()
    assert out.velocity.grad[0, 0, 0, 1].item() == pytest.approx(2.0 / 2)  # d/dv of w * |v| / 2


def test_background_weight_without_background_labels_is_an_error() -> None:
    out, lab = _with_background(None)
    assert amdnet_loss(out, lab).vel.item() == pytest.approx(0.125)
    with pytest.raises(ValueError, match="background"):
        amdnet_loss(out, lab, background_weight=1.0)
