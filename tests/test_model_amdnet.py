"""AMDNet's batch forward and its variants (model/amdnet.py)."""

from __future__ import annotations

import pytest
import torch

from workbench.errors import ConfigError, InputError
from workbench.grid import GridConfig, crop_like
from workbench.model import AMDNet, AMDNetOutput, ModelConfig, Variant

from tests.model_helpers import SMALL_GRID, poses, small_model, sweep


def _batch(B: int = 2, T: int = 3, grid: GridConfig = SMALL_GRID):
    points = [torch.from_numpy(sweep(300, seed=t)).repeat(B, 1) for t in range(T)]
    batch_index = [torch.arange(B).repeat_interleave(300) for _ in range(T)]
    world_from_sensor = torch.from_numpy(poses(T)).unsqueeze(0).repeat(B, 1, 1, 1)
    return points, batch_index, world_from_sensor, grid


@pytest.mark.parametrize("variant", list(Variant))
def test_each_variant_runs_forward_and_backward(variant):
    """Every variant maps a batch to full-resolution grids and back-propagates to all its weights."""
    model = small_model(variant).train()
    out = model(*_batch())
    assert out.velocity.shape == (2, 2, SMALL_GRID.H, SMALL_GRID.W)
    assert out.seg_logit.shape == (2, 1, SMALL_GRID.H, SMALL_GRID.W)
    (out.velocity.square().mean() + out.seg_logit.mean()).backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert no_grad == []


def test_odd_sized_crop_gives_grids_of_the_crop():
    """A crop with an odd number of cells comes out at exactly its own resolution."""
    grid = GridConfig(-3.0, 2.2, -2.6, 3.2, 0.2)  # 29 rows x 26 columns
    out = small_model()(*_batch(grid=grid))
    assert out.velocity.shape[-2:] == (grid.H, grid.W) == (29, 26)


def test_steps_returns_the_last_sweeps():
    """steps=k gives (B, k, ...) grids whose last step is the plain forward's output."""
    model = small_model()
    with torch.no_grad():
        every = model(*_batch(), steps=3)
        two = model(*_batch(), steps=2)
        last = model(*_batch())
    assert every.velocity.shape == (2, 3, 2, SMALL_GRID.H, SMALL_GRID.W)
    assert two.seg_logit.shape == (2, 2, 1, SMALL_GRID.H, SMALL_GRID.W)
    torch.testing.assert_close(every.velocity[:, -1], last.velocity, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(every.seg_logit[:, -1], last.seg_logit, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(two.velocity, every.velocity[:, 1:], atol=1e-5, rtol=1e-4)
    # The first step has no history: its grids differ from the last one's.
    assert not torch.allclose(every.velocity[:, 0], every.velocity[:, -1])


def test_steps_needs_a_recurrent_variant_and_a_valid_count():
    """steps on the 3Dconv variant, or beyond the sequence, is a typed error."""
    with pytest.raises(InputError, match="recurrent"):
        small_model(Variant.CONV3D)(*_batch(), steps=2)
    with pytest.raises(InputError, match=r"steps must be in \[1, 3\]"):
        small_model()(*_batch(), steps=4)


def test_odometry_changes_the_rnn_output_and_no_odo_ignores_it():
    """RNN depends on the poses, RNN-no-odo does not."""
    for variant, should_differ in ((Variant.RNN, True), (Variant.NO_ODO, False)):
        model = small_model(variant)
        pts, bi, wfs, grid = _batch()
        with torch.no_grad():
            a = model(pts, bi, wfs, grid).velocity
            b = model(pts, bi, torch.eye(4, dtype=torch.float64).repeat(2, 3, 1, 1), grid).velocity
        assert (not torch.allclose(a, b, atol=1e-6)) == should_differ


def test_masked_velocity_zeroes_static_cells():
    """masked_velocity keeps the velocity where p_dynamic > threshold and is 0 elsewhere."""
    v = torch.ones(1, 2, 2, 2)
    logit = torch.tensor([[[[3.0, -3.0], [0.1, -0.1]]]])
    masked = AMDNetOutput(v, logit).masked_velocity(0.5)
    torch.testing.assert_close(masked[0, 0], torch.tensor([[1.0, 0.0], [1.0, 0.0]]))


def test_intensity_is_scaled_into_unit_range():
    """Raw intensity is divided by intensity_scale and clipped to [0, 1] before the VFE."""
    model = small_model(intensity_scale=255.0)
    pts = torch.tensor([[0.1, 0.1, 0.1, 510.0], [0.5, 0.5, 0.1, 127.5]])
    v = model.voxelize(pts, torch.zeros(2, dtype=torch.int64), SMALL_GRID, 1)
    torch.testing.assert_close(v.features[:, 6], torch.tensor([1.0, 0.5]))


def test_wrong_point_columns_are_a_typed_error():
    """Points without the configured columns raise InputError naming them."""
    pts, bi, wfs, grid = _batch()
    with pytest.raises(InputError, match="intensity"):
        small_model()([p[:, :3] for p in pts], bi, wfs, grid)


def test_a_grid_with_other_cells_is_rejected():
    """A grid whose cell size differs from the model's raises ConfigError."""
    pts, bi, wfs, _ = _batch()
    with pytest.raises(ConfigError, match="cell"):
        small_model()(pts, bi, wfs, GridConfig.square(3.2, cell_m=0.4))


def test_config_round_trips_through_a_dict():
    """ModelConfig.from_dict(to_dict()) gives back the same config."""
    cfg = ModelConfig(variant=Variant.PCT, grid=crop_like(GridConfig(), 8.0), vfe_channels=(8, 12))
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_unknown_config_keys_are_rejected():
    """A config dict with an unknown key raises ConfigError naming it."""
    with pytest.raises(ConfigError, match="dropout"):
        ModelConfig.from_dict({**ModelConfig().to_dict(), "dropout": 0.1})


def test_default_model_builds_at_the_default_grid():
    """The lean default config builds and keeps the paper's structure sizes."""
    model = AMDNet()
    assert model.config.grid.shape == (400, 400)
    assert model.backbone.layer4[0].conv1.out_channels == 8 * model.config.backbone_width
