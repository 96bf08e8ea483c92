"""PointNet++ sampling, grouping and interpolation in plain torch (no custom ops), as FlowNet3D
uses them: farthest-point sampling, ball query, k nearest neighbours, gathering, the set-conv
(set abstraction) layer and the feature-propagation layer.

Convention: points are (B, N, 3) float tensors in metres, features (B, N, C) (channels last, as
in the authors' TensorFlow code); index tensors are int64. Each function matches the behaviour of
the PointNet++ CUDA kernels it replaces, so that the published layer settings mean what they
meant there:
- `farthest_point_sample` starts at index 0 and takes, at each step, the point farthest from the
  chosen set (first index on ties);
- `ball_query` returns, per query, the first `k` point indices (in index order) within the
  radius, padded with the first of them; a query with no point within the radius (possible only
  when the queries are not a subset of the points) gets its nearest point instead.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["FeaturePropagation", "SetConv", "ball_query", "farthest_point_sample", "gather",
           "knn", "mlp"]


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """(B, N, 3) points -> (B, m) indices of `m` farthest-point samples, starting at index 0."""
    B, N, _ = xyz.shape
    if not 0 < m <= N:
        raise ValueError(f"farthest_point_sample needs 0 < m <= N, got m={m}, N={N}")
    rows = torch.arange(B, device=xyz.device)
    chosen = torch.zeros(B, m, dtype=torch.long, device=xyz.device)
    nearest = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=xyz.device)
    last = torch.zeros(B, dtype=torch.long, device=xyz.device)
    for i in range(m):
        chosen[:, i] = last
        d = (xyz - xyz[rows, last].unsqueeze(1)).square().sum(-1)  # (B, N)
        nearest = torch.minimum(nearest, d)
        last = nearest.argmax(-1)  # the first maximum on ties
    return chosen


def gather(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, N, C) values and (B, ...) indices into N -> (B, ..., C)."""
    B, _, C = values.shape
    flat = idx.reshape(B, -1)  # (B, M*K)
    out = torch.gather(values, 1, flat.unsqueeze(-1).expand(-1, -1, C))
    return out.reshape(*idx.shape, C)


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, M, 3), (B, N, 3) -> (B, M, N) squared distances, for choosing neighbours only.

    |a|^2 + |b|^2 - 2ab (one matrix product) about the mean of `b`: at the 45 m of the eval
    region float32 leaves ~1e-4 m^2, far below the 0.25 m^2 of the smallest ball. Distances
    that enter features are recomputed exactly from the gathered points."""
    centre = b.mean(dim=1, keepdim=True)
    a, b = a - centre, b - centre
    d2 = a.square().sum(-1, keepdim=True) + b.square().sum(-1).unsqueeze(1) - 2 * a @ b.transpose(1, 2)
    return d2.clamp_min_(0)


def ball_query(xyz: torch.Tensor, queries: torch.Tensor, radius_m: float, k: int) -> torch.Tensor:
    """(B, N, 3) points, (B, M, 3) queries -> (B, M, k) indices into N (see the module docstring)."""
    B, N, _ = xyz.shape
    d2 = _sq_dist(queries, xyz)  # (B, M, N)
    # float keys: topk over float32 is ~2x faster than over int64 (exact below 2^24 points)
    order = torch.arange(N, device=xyz.device, dtype=d2.dtype).expand_as(d2)
    key = torch.where(d2 <= radius_m * radius_m, order, float(N))
    first = key.topk(min(k, N), dim=-1, largest=False, sorted=True).values.long()  # (B, M, k')
    if first.shape[-1] < k:  # fewer points than k: pad like an under-filled ball
        first = torch.cat([first, first.new_full((*first.shape[:-1], k - first.shape[-1]), N)], -1)
    lead = first[..., :1]
    lead = torch.where(lead == N, d2.argmin(-1, keepdim=True), lead)  # empty ball: the nearest
    return torch.where(first == N, lead, first)


def knn(xyz: torch.Tensor, queries: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, 3) points, (B, M, 3) queries -> (B, M, k) indices of the k nearest, nearest first."""
    d2 = _sq_dist(queries, xyz)
    return d2.topk(min(k, xyz.shape[1]), dim=-1, largest=False, sorted=True).indices


def mlp(channels: list[int]) -> nn.Sequential:
    """Shared per-point layers: Linear + BatchNorm + ReLU for each step of `channels`
    (the authors' 1x1 conv + BN + ReLU), applied on the last axis of (B, ..., C)."""
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += [_PointLinear(c_in, c_out)]
    return nn.Sequential(*layers)


class _PointLinear(nn.Module):
    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=False)
        self.bn = nn.BatchNorm1d(c_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        y = self.linear(x.reshape(-1, shape[-1]))  # (B*..., C_out)
        return torch.relu(self.bn(y)).reshape(*shape[:-1], -1)


class SetConv(nn.Module):
    """Set abstraction (PointNet++'s `pointnet_sa_module`, FlowNet3D's set-conv layer):
    `samples` farthest-point centroids, a ball of `radius_m` with `k` neighbours around each,
    neighbours' features concatenated with their offsets from the centroid, a shared MLP and a
    max-pool over the ball."""

    def __init__(self, samples: int, radius_m: float, k: int, channels: list[int]) -> None:
        super().__init__()
        self.samples, self.radius_m, self.k = samples, radius_m, k
        self.mlp = mlp(channels)

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3), (B, N, C) or None -> centroids (B, S, 3), features (B, S, C_out)."""
        centre = gather(xyz, farthest_point_sample(xyz, self.samples))  # (B, S, 3)
        idx = ball_query(xyz, centre, self.radius_m, self.k)  # (B, S, K)
        grouped = gather(xyz, idx) - centre.unsqueeze(2)  # (B, S, K, 3)
        if feats is not None:
            grouped = torch.cat([grouped, gather(feats, idx)], dim=-1)  # (B, S, K, 3+C)
        return centre, self.mlp(grouped).max(dim=2).values


class FeaturePropagation(nn.Module):
    """PointNet++'s `pointnet_fp_module`: features of the sparse points interpolated at the dense
    ones (inverse-distance weights of the 3 nearest), concatenated with the dense points' own
    features, then a shared MLP."""

    def __init__(self, channels: list[int]) -> None:
        super().__init__()
        self.mlp = mlp(channels)

    def forward(self, dense_xyz: torch.Tensor, sparse_xyz: torch.Tensor,
                dense_feats: torch.Tensor | None, sparse_feats: torch.Tensor) -> torch.Tensor:
        """(B, N, 3), (B, S, 3), (B, N, C1) or None, (B, S, C2) -> (B, N, C_out)."""
        idx = knn(sparse_xyz, dense_xyz, 3)  # (B, N, 3)
        d = (gather(sparse_xyz, idx) - dense_xyz.unsqueeze(2)).norm(dim=-1)  # (B, N, 3)
        w = 1.0 / (d + 1e-8)
        w = w / w.sum(-1, keepdim=True)
        x = (gather(sparse_feats, idx) * w.unsqueeze(-1)).sum(2)  # (B, N, C2)
        if dense_feats is not None:
            x = torch.cat([x, dense_feats], dim=-1)
        return self.mlp(x)
