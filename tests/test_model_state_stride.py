"""`ModelConfig.state_stride=2` (the fast network): the cell and the backbone run on cells twice
the size, the outputs stay on the grid's cells; streaming equals the batch forward, the exported
graph equals torch, and the config refuses what it cannot run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from workbench.errors import ConfigError
from workbench.grid import GridConfig
from workbench.model import AMDNet, MotionStream, Variant

from tests.model_helpers import SMALL_GRID, poses, small_config, small_model, sweep


def _fast(seed: int = 0):
    return small_model(Variant.RNN, seed=seed, state_stride=2)


def test_the_state_is_on_cells_twice_the_size_and_the_outputs_on_the_grid() -> None:
    model = _fast()
    state = model.config.state_grid(SMALL_GRID)
    assert (state.H, state.W) == (SMALL_GRID.H // 2, SMALL_GRID.W // 2)
    assert (state.x_min_m, state.x_max_m, state.cell_m) == (SMALL_GRID.x_min_m, SMALL_GRID.x_max_m,
                                                           2 * SMALL_GRID.cell_m)
    stream = MotionStream(model, grid=SMALL_GRID)
    out = stream.step(sweep(), poses(1)[0], 100_000_000)
    assert out.velocity.shape == (2, SMALL_GRID.H, SMALL_GRID.W)
    assert out.dynamic_prob.shape == SMALL_GRID.shape
    assert tuple(stream._hidden.shape) == (1, model.config.hidden_channels, state.H, state.W)
    # The default layout keeps the state on the grid itself.
    assert small_config().state_grid(SMALL_GRID) == SMALL_GRID


def test_streaming_equals_the_batch_forward_with_the_warp() -> None:
    """Three sweeps of an ego on a curve (the state is warped twice at half resolution): the
    stream's last grids equal the batch forward's, which runs training's code path."""
    model = _fast(seed=2)
    T = 3
    clouds = [sweep(seed=t) for t in range(T)]
    world = poses(T, speed_mps=6.0, yaw_rate=0.5)
    with torch.no_grad():
        ref = model([torch.from_numpy(c) for c in clouds],
                    [torch.zeros(len(c), dtype=torch.int64) for c in clouds],
                    torch.from_numpy(world)[None], SMALL_GRID)
    stream = MotionStream(model, grid=SMALL_GRID)
    for t in range(T):
        out = stream.step(clouds[t], world[t], 100_000_000 * (t + 1))
    np.testing.assert_allclose(out.dynamic_prob, ref.dynamic_prob()[0, 0].numpy(), atol=1e-5)
    with torch.inference_mode():
        raw = stream.model.decode(stream._hidden).velocity[0].numpy()
    np.testing.assert_allclose(raw, ref.velocity[0].numpy(), atol=1e-4)
    # An unwarped state gives other grids: the warp is exercised.
    still = MotionStream(model, grid=SMALL_GRID)
    for t in range(T):
        other = still.step(clouds[t], world[0], 100_000_000 * (t + 1))
    assert np.abs(other.dynamic_prob - out.dynamic_prob).max() > 1e-4


def test_the_exported_graph_equals_torch() -> None:
    pytest.importorskip("onnxruntime")
    model = _fast(seed=5)
    world = poses(3, speed_mps=6.0, yaw_rate=0.5)
    torch_stream = MotionStream(model, grid=SMALL_GRID)
    onnx_stream = MotionStream(model, grid=SMALL_GRID, runtime="onnxruntime")
    for t in range(3):
        a = torch_stream.step(sweep(seed=t), world[t], 100_000_000 * (t + 1))
        b = onnx_stream.step(sweep(seed=t), world[t], 100_000_000 * (t + 1))
        np.testing.assert_allclose(b.dynamic_prob, a.dynamic_prob, atol=1e-4)
        np.testing.assert_allclose(b.velocity, a.velocity, atol=1e-4)


def test_the_config_refuses_what_it_cannot_run() -> None:
    with pytest.raises(ConfigError, match="state_stride must be 1 or 2"):
        small_config(state_stride=3)
    with pytest.raises(ConfigError, match="recurrent variants"):
        small_config(Variant.CONV3D, state_stride=2)
    model = _fast()
    odd = GridConfig.square(3.1)  # 31 cells a side
    with pytest.raises(ConfigError, match="multiple of 2 cells"):
        MotionStream(model, grid=odd)
    with pytest.raises(ConfigError, match="multiple of 2 cells"):
        AMDNet(small_config(grid=odd, state_stride=2))


def test_the_fast_layout_has_fewer_operations() -> None:
    """Convolution multiply-adds of one step at the default widths: the fast layout (stride 2,
    backbone and FPN 16 wide) needs under a third of the default's."""
    from workbench.model import ModelConfig

    grid = GridConfig.square(12.8)

    def macs(config) -> int:
        model = AMDNet(config).eval()
        total = 0

        def hook(module, inputs, output):
            nonlocal total
            k = module.weight[0].numel()  # C_in / groups x kh x kw
            total += output.numel() * k

        handles = [m.register_forward_hook(hook) for m in model.modules()
                   if isinstance(m, torch.nn.Conv2d)]
        stream = MotionStream(model, grid=grid, optimize=False)
        cloud = np.c_[np.random.default_rng(0).uniform(-12, 12, (2000, 2)),
                      np.full(2000, -1.0), np.zeros(2000)].astype(np.float32)
        stream.step(cloud, np.eye(4), 100_000_000)
        for h in handles:
            h.remove()
        return total

    default = macs(ModelConfig(grid=grid))
    fast = macs(ModelConfig(grid=grid, state_stride=2, backbone_width=16, fpn_channels=16))
    assert fast < default / 3
