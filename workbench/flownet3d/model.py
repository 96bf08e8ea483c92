"""FlowNet3D (Liu, Qi, Guibas, "FlowNet3D: Learning Scene Flow in 3D Point Clouds", CVPR 2019):
the published architecture, in plain torch.

Layers and settings follow the authors' `model_concat_upsa.py` (the paper's Table 5 / Fig. 5):
- two set-conv layers per cloud with shared weights: 1024 centroids, r 0.5 m, 16 neighbours,
  MLP (32, 32, 64); 256 centroids, r 1.0 m, 16 neighbours, MLP (64, 64, 128);
- the flow embedding at the 256 points of the first cloud: its 64 nearest points of the second
  cloud, each [offset, f2, f1] (the "concat" correlation), MLP (128, 128, 128), max-pool;
- two more set-conv layers on the first cloud: 64 / r 2.0 m / 8, MLP (128, 128, 256) and
  16 / r 4.0 m / 8, MLP (256, 256, 512);
- three set-upconv layers (8 nearest sparse points per dense point, MLP, max-pool, then the
  dense point's skip features and a second MLP) back to 64, 256 and 1024 points, and one
  feature-propagation layer (3-NN interpolation) to every input point;
- the flow head: a shared layer of 128 with BN + ReLU, then a linear layer to the 3D flow.

Convention: `forward(pc1, pc2)` takes (B, N1, 3) and (B, N2, 3) clouds in one frame (metres) and
returns the (B, N1, 3) flow that moves each point of `pc1` to where it is in `pc2`'s time.
The input points carry no features other than their coordinates (the authors fed colour on
FlyingThings3D; LiDAR has none they used).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import torch
from torch import nn

from workbench.errors import ConfigError
from workbench.flownet3d.pointnet2 import FeaturePropagation, SetConv, gather, knn, mlp

__all__ = ["FlowEmbedding", "FlowNet3D", "FlowNet3DConfig", "FlowNet3DOutput", "SetUpConv"]


@dataclass(frozen=True)
class FlowNet3DConfig:
    """The network's settings (the paper's by default) and the input it expects.

    `num_points`: points of each sweep fed to the network (8192 as in the original); the set-conv
    layers' centroid counts are absolute, so a run may train on fewer points than it evaluates.
    `ground_clearance_m`: points less than this above the min-z height map are ground, removed
    from the input and given zero flow. `x_range_m` / `y_range_m`: the input region (sensor
    frame), the eval region of the paper.
    """

    num_points: int = 8192
    sa1_points: int = 1024
    sa1_radius_m: float = 0.5
    sa1_neighbours: int = 16
    sa2_points: int = 256
    sa2_radius_m: float = 1.0
    sa2_neighbours: int = 16
    embed_neighbours: int = 64
    sa3_points: int = 64
    sa3_radius_m: float = 2.0
    sa3_neighbours: int = 8
    sa4_points: int = 16
    sa4_radius_m: float = 4.0
    sa4_neighbours: int = 8
    up_neighbours: int = 8
    ground_clearance_m: float = 0.3
    x_range_m: tuple[float, float] = (0.0, 40.0)
    y_range_m: tuple[float, float] = (-40.0, 40.0)

    def __post_init__(self) -> None:
        counts = (self.sa1_points, self.sa2_points, self.sa3_points, self.sa4_points)
        if not all(a > b > 0 for a, b in zip(counts, counts[1:])):
            raise ConfigError(f"set-conv centroid counts must decrease, got {counts}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FlowNet3DConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown FlowNet3DConfig fields {unknown}")
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**d)


class FlowEmbedding(nn.Module):
    """The flow embedding layer (paper §4.2): for each point of the first cloud, its `k` nearest
    points of the second, each described by [p2 - p1, f2, f1], a shared MLP and a max-pool."""

    def __init__(self, channels: int, k: int, out: list[int]) -> None:
        super().__init__()
        self.k = k
        self.mlp = mlp([3 + 2 * channels, *out])

    def forward(self, xyz1: torch.Tensor, xyz2: torch.Tensor, f1: torch.Tensor,
                f2: torch.Tensor) -> torch.Tensor:
        """(B, N1, 3), (B, N2, 3), (B, N1, C), (B, N2, C) -> (B, N1, C_out)."""
        idx = knn(xyz2, xyz1, self.k)  # (B, N1, K)
        offset = gather(xyz2, idx) - xyz1.unsqueeze(2)  # (B, N1, K, 3)
        K = idx.shape[-1]
        x = torch.cat([offset, gather(f2, idx), f1.unsqueeze(2).expand(-1, -1, K, -1)], -1)
        return self.mlp(x).max(dim=2).values


class SetUpConv(nn.Module):
    """The set-upconv layer (paper §4.3): each dense point groups its `k` nearest sparse points
    ([offset, sparse features]), a shared MLP and a max-pool, then its own skip features are
    concatenated and a second MLP follows."""

    def __init__(self, sparse_channels: int, skip_channels: int, k: int, mlp1: list[int],
                 mlp2: list[int]) -> None:
        super().__init__()
        self.k = k
        self.mlp1 = mlp([3 + sparse_channels, *mlp1])
        pooled = mlp1[-1] if mlp1 else 3 + sparse_channels
        self.mlp2 = mlp([pooled + skip_channels, *mlp2])

    def forward(self, dense_xyz: torch.Tensor, sparse_xyz: torch.Tensor,
                skip: torch.Tensor, sparse_feats: torch.Tensor) -> torch.Tensor:
        """(B, N, 3), (B, S, 3), (B, N, C_skip), (B, S, C) -> (B, N, C_out)."""
        idx = knn(sparse_xyz, dense_xyz, self.k)  # (B, N, K)
        x = torch.cat([gather(sparse_xyz, idx) - dense_xyz.unsqueeze(2),
                       gather(sparse_feats, idx)], -1)  # (B, N, K, 3+C)
        x = self.mlp1(x).max(dim=2).values
        return self.mlp2(torch.cat([x, skip], -1))


class FlowNet3DOutput(NamedTuple):
    flow: torch.Tensor  # (B, N1, 3) m, pc1's points to pc2's time


class FlowNet3D(nn.Module):
    def __init__(self, config: FlowNet3DConfig = FlowNet3DConfig()) -> None:
        super().__init__()
        c = config
        self.config = c
        self.sa1 = SetConv(c.sa1_points, c.sa1_radius_m, c.sa1_neighbours, [3, 32, 32, 64])
        self.sa2 = SetConv(c.sa2_points, c.sa2_radius_m, c.sa2_neighbours, [3 + 64, 64, 64, 128])
        self.embed = FlowEmbedding(128, c.embed_neighbours, [128, 128, 128])
        self.sa3 = SetConv(c.sa3_points, c.sa3_radius_m, c.sa3_neighbours, [3 + 128, 128, 128, 256])
        self.sa4 = SetConv(c.sa4_points, c.sa4_radius_m, c.sa4_neighbours, [3 + 256, 256, 256, 512])
        self.up3 = SetUpConv(512, 256, c.up_neighbours, [], [256, 256])
        self.up2 = SetUpConv(256, 128 + 128, c.up_neighbours, [128, 128, 256], [256])
        self.up1 = SetUpConv(256, 64, c.up_neighbours, [128, 128, 256], [256])
        self.fp = FeaturePropagation([256, 256, 256])
        self.head = nn.Sequential(mlp([256, 128]), nn.Linear(128, 3))

    def forward(self, pc1: torch.Tensor, pc2: torch.Tensor) -> FlowNet3DOutput:
        B, N1, _ = pc1.shape
        xyz1a, f1a = self.sa1(pc1, None)  # (B, 1024, 3), (B, 1024, 64)
        xyz1b, f1b = self.sa2(xyz1a, f1a)  # (B, 256, 3), (B, 256, 128)
        xyz2a, f2a = self.sa1(pc2, None)  # shared weights: the same layers on the second cloud
        xyz2b, f2b = self.sa2(xyz2a, f2a)
        emb = self.embed(xyz1b, xyz2b, f1b, f2b)  # (B, 256, 128)
        xyz1c, f1c = self.sa3(xyz1b, emb)  # (B, 64, 256)
        xyz1d, f1d = self.sa4(xyz1c, f1c)  # (B, 16, 512)
        u3 = self.up3(xyz1c, xyz1d, f1c, f1d)  # (B, 64, 256)
        u2 = self.up2(xyz1b, xyz1c, torch.cat([f1b, emb], -1), u3)  # (B, 256, 256)
        u1 = self.up1(xyz1a, xyz1b, f1a, u2)  # (B, 1024, 256)
        u0 = self.fp(pc1, xyz1a, None, u1)  # (B, N1, 256)
        return FlowNet3DOutput(self.head(u0))
