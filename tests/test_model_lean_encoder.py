"""The lean voxeliser and VFE: one sort, points voxel by voxel, segment maxima, and the eval-mode
VFE that never builds the per-point concatenations. They must compute what VoxelNet's layers as
written compute, so trained weights keep their meaning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from workbench.grid import GridConfig
from workbench.model import AMDNet, ModelConfig, default_weights_path, load_checkpoint
from workbench.model.inference import optimize_for_inference
from workbench.model.vfe import VoxelFeatureEncoder, _voxel_max
from workbench.model.voxelize import voxelize

from tests.model_helpers import SMALL_GRID, small_model, sweep

GRID = GridConfig(-1.0, 1.0, -0.6, 0.6, 0.2, -1.0, 1.0, 0.5)  # 6 x 10 cells, 4 layers


def _cloud(n: int = 400, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lo, size = torch.tensor([-1.3, -0.8, -1.3]), torch.tensor([2.6, 1.6, 2.6])
    xyz = lo + size * torch.rand(n, 3, generator=g)
    batch = torch.randint(0, 2, (n,), generator=g)
    return torch.cat([xyz, torch.rand(n, 1, generator=g)], 1), batch


def _as_written(vfe: VoxelFeatureEncoder, features: torch.Tensor, point_voxel: torch.Tensor,
                num_voxels: int) -> torch.Tensor:
    """VoxelNet's layers as written: per-point Linear + BN + ReLU, then [f, voxel max of f]."""
    x = features
    for layer in vfe.layers:
        x = layer(x, point_voxel, num_voxels)
    return _voxel_max(torch.relu(vfe.last_norm(vfe.last(x))), point_voxel, num_voxels)


def _random_norms(module: torch.nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(-1.5, 1.5)  # negative scales too: max and BN do not commute
            m.bias.data.uniform_(-0.5, 0.5)


def test_sorted_rows_are_the_kept_points_voxel_by_voxel():
    """`order` lists the kept points voxel by voxel; counts add up; the input-order views agree."""
    pts, b = _cloud()
    v = voxelize(pts, b, GRID, 2)
    assert bool((v.sorted_voxel[1:] >= v.sorted_voxel[:-1]).all())
    assert torch.equal(torch.bincount(v.sorted_voxel, minlength=v.num_voxels), v.counts)
    assert sorted(v.order.tolist()) == list(range(int(v.keep.sum())))
    torch.testing.assert_close(v.features[v.order], v.sorted_features, atol=0, rtol=0)
    assert torch.equal(v.point_voxel[v.order], v.sorted_voxel)
    kept = pts[v.keep]
    torch.testing.assert_close(v.sorted_features[:, :3], kept[v.order, :3], atol=0, rtol=0)


@pytest.mark.parametrize("channels", [(8, 6), (8, 8, 6), (5,)])
@pytest.mark.parametrize("folded", [False, True])
def test_eval_vfe_equals_the_layers_as_written(channels, folded):
    """Eval-mode VFE (split linears, max before the last ReLU) equals the written layers, in input
    order with scatters and voxel by voxel with segment maxima, with or without folded norms."""
    torch.manual_seed(1)
    vfe = VoxelFeatureEncoder(7, channels)
    _random_norms(vfe)
    vfe.eval()
    pts, b = _cloud(seed=2)
    v = voxelize(pts, b, GRID, 2)
    with torch.no_grad():
        ref = _as_written(vfe, v.features, v.point_voxel, v.num_voxels)
        fast = optimize_for_inference(vfe) if folded else vfe
        by_voxel = fast(v.sorted_features, v.sorted_voxel, v.num_voxels, v.counts)
        by_input = fast(v.features, v.point_voxel, v.num_voxels)
    torch.testing.assert_close(by_voxel, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(by_input, ref, atol=1e-5, rtol=1e-5)


def test_training_mode_keeps_the_layers_as_written_and_their_gradients():
    """In training mode the VFE runs the written layers, and gradients reach every weight."""
    torch.manual_seed(0)
    vfe = VoxelFeatureEncoder(7, (8, 6)).train()
    pts, b = _cloud()
    v = voxelize(pts, b, GRID, 2)
    out = vfe(v.sorted_features, v.sorted_voxel, v.num_voxels)
    ref = _as_written(vfe, v.sorted_features, v.sorted_voxel, v.num_voxels)
    torch.testing.assert_close(out, ref)
    out.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in vfe.parameters())


def test_an_empty_sweep_gives_empty_voxel_features():
    """A cloud with no point in the grid gives no voxels and a (0, C) feature matrix."""
    vfe = VoxelFeatureEncoder(7, (8, 6)).eval()
    v = voxelize(torch.full((5, 4), 50.0), torch.zeros(5, dtype=torch.int64), GRID, 1)
    with torch.no_grad():
        assert vfe(v.sorted_features, v.sorted_voxel, 0, v.counts).shape == (0, 6)


def _reference_bev(model: AMDNet, points: torch.Tensor, grid: GridConfig) -> torch.Tensor:
    """The BEV features X with the VFE as written (input order, scatters)."""
    v = model.voxelize(points, torch.zeros(len(points), dtype=torch.int64), grid, 1)
    enc = model.encoder
    vf = _as_written(enc.vfe, v.features, v.point_voxel, v.num_voxels)
    return enc.convs(enc.scatter_dense(enc.squash(enc.stack_columns(vf, v)), v, 1, grid))


def test_small_model_bev_features_equal_the_reference():
    """The lean encoder of a small model gives the reference BEV features."""
    model = small_model()
    pts = torch.from_numpy(sweep(2000, seed=3))
    with torch.no_grad():
        voxels = model.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64), SMALL_GRID, 1)
        got = model.encode(voxels, 1, SMALL_GRID)
        ref = _reference_bev(model, pts, SMALL_GRID)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def test_shipped_weights_bev_features_equal_the_reference_on_a_full_sweep():
    """With the shipped weights, folded for inference, a 120k-point sweep on the default grid
    gives the reference BEV features within 1e-4 (float32 sums in another order)."""
    model, _ = load_checkpoint(default_weights_path())
    fast = optimize_for_inference(model)
    rng = np.random.default_rng(0)
    n = 120_000
    r = rng.uniform(2.0, 45.0, n)
    a = rng.uniform(-np.pi, np.pi, n)
    xyz = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-2.0, 1.5, n)]
    pts = torch.from_numpy(np.c_[xyz, rng.uniform(0, 1, n)].astype(np.float32))
    grid = model.config.grid
    with torch.no_grad():
        ref = _reference_bev(model.eval(), pts, grid)
        got = fast.encode(fast.voxelize(pts, torch.zeros(n, dtype=torch.int64), grid, 1), 1, grid)
    assert float(ref.abs().max()) > 0.1
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)


def test_config_with_a_single_vfe_width_still_builds():
    """A VFE with no stacked layer (one width) runs in eval mode as in training."""
    config = ModelConfig(grid=SMALL_GRID, vfe_channels=(6,), bev_channels=4, hidden_channels=4,
                         backbone_width=4, fpn_channels=4, head_channels=4)
    model = AMDNet(config).eval()
    pts = torch.from_numpy(sweep(300))
    with torch.no_grad():
        voxels = model.voxelize(pts, torch.zeros(300, dtype=torch.int64), SMALL_GRID, 1)
        got = model.encode(voxels, 1, SMALL_GRID)
        ref = _reference_bev(model, pts, SMALL_GRID)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)
