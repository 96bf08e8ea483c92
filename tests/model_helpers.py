"""Small AMDNet configs and synthetic sweeps shared by the model tests."""

from __future__ import annotations

import numpy as np
import torch

from readers.transforms import from_xyz_yaw
from workbench.grid import GridConfig
from workbench.model import AMDNet, ModelConfig, Variant

SMALL_GRID = GridConfig.square(3.2)  # 32 x 32 cells, the default 10 z layers


def small_config(variant: Variant = Variant.RNN, **kw) -> ModelConfig:
    widths = dict(grid=SMALL_GRID, vfe_channels=(8, 8), bev_channels=8, hidden_channels=8,
                  backbone_width=8, fpn_channels=8, head_channels=8, num_sweeps=3)
    widths.update(kw)
    return ModelConfig(variant=variant, **widths)


def small_model(variant: Variant = Variant.RNN, seed: int = 0, **kw) -> AMDNet:
    torch.manual_seed(seed)
    model = AMDNet(small_config(variant, **kw))
    # Non-trivial BN statistics so that eval-mode equivalence tests cannot pass by accident.
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 1.5)
    return model.eval()


def sweep(n: int = 400, seed: int = 0) -> np.ndarray:
    """(n, 4) float32 x, y, z, intensity (0..1): a ground plane and a box, inside SMALL_GRID."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-3.1, 3.1, (n // 2, 2)), rng.normal(-1.7, 0.05, n // 2)]
    box = np.c_[rng.uniform(0.5, 1.5, (n - n // 2, 1)), rng.uniform(-1.0, 0.0, (n - n // 2, 1)),
                rng.uniform(-1.7, 0.0, (n - n // 2, 1))]
    xyz = np.r_[ground, box]
    return np.c_[xyz, rng.uniform(0, 1, n)].astype(np.float32)


def poses(T: int, speed_mps: float = 5.0, yaw_rate: float = 0.2, dt: float = 0.1) -> np.ndarray:
    """(T, 4, 4) world_from_sensor of an ego driving a gentle left curve."""
    return np.stack([from_xyz_yaw(speed_mps * dt * t, 0.3 * t * dt, 0.0, yaw_rate * dt * t) for t in range(T)])
