"""The voxeliser and the VFE / sparse column encoder (model/voxelize.py, model/vfe.py)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from workbench.grid import GridConfig
from workbench.model.vfe import BevEncoder
from workbench.model.voxelize import voxelize

GRID = GridConfig(-1.0, 1.0, -0.6, 0.6, 0.2, -1.0, 1.0, 0.5)  # 6 x 10 cells, 4 layers


def _cloud(n: int = 300, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-1.3, -0.8, -1.3])
    hi = torch.tensor([1.3, 0.8, 1.3])
    xyz = lo + (hi - lo) * torch.rand(n, 3, generator=g)  # some points fall outside the grid
    extra = torch.rand(n, 1, generator=g)
    return torch.cat([xyz, extra], 1), torch.randint(0, 2, (n,), generator=g)


def _reference(points, batch, grid):
    """Loop-based voxeliser (test only): {(b, k, i, j): [point indices]} and per-point features."""
    voxels, feats = {}, {}
    for n, (p, b) in enumerate(zip(points.tolist(), batch.tolist())):
        x, y, z = p[:3]
        j = int((x - grid.x_min_m) // grid.cell_m)
        i = int((y - grid.y_min_m) // grid.cell_m)
        k = int((z - grid.z_min_m) // grid.z_cell_m)
        if not (0 <= i < grid.H and 0 <= j < grid.W and 0 <= k < grid.Z):
            continue
        voxels.setdefault((b, k, i, j), []).append(n)
        xc = grid.x_min_m + (j + 0.5) * grid.cell_m
        yc = grid.y_min_m + (i + 0.5) * grid.cell_m
        zc = grid.z_min_m + (k + 0.5) * grid.z_cell_m
        feats[n] = [x, y, z, x - xc, y - yc, z - zc] + p[3:]
    return voxels, feats


def test_voxeliser_matches_a_loop_reference():
    """Voxel membership, kept points and point features equal a plain loop's."""
    pts, b = _cloud()
    v = voxelize(pts, b, GRID, 2)
    ref_vox, ref_feats = _reference(pts, b, GRID)
    kept = torch.nonzero(v.keep).squeeze(1).tolist()
    assert sorted(kept) == sorted(ref_feats)
    got = {}
    for row, n in enumerate(kept):
        got.setdefault(tuple(v.coords[v.point_voxel[row]].tolist()), []).append(n)
    assert got == ref_vox
    expected = torch.tensor([ref_feats[n] for n in kept])
    torch.testing.assert_close(v.features, expected, atol=1e-5, rtol=0)


def test_voxel_columns_index_their_voxels():
    """Each voxel's column entry holds its (b, i, j); columns are unique."""
    pts, b = _cloud()
    v = voxelize(pts, b, GRID, 2)
    torch.testing.assert_close(v.columns[v.column], v.coords[:, [0, 2, 3]])
    assert torch.unique(v.columns, dim=0).shape == v.columns.shape


def test_points_of_other_batches_are_dropped():
    """Batch indices outside [0, batch_size) are not kept."""
    pts, _ = _cloud(50)
    v = voxelize(pts, torch.full((50,), 3), GRID, 2)
    assert v.num_voxels == 0 and not v.keep.any()


def test_sparse_column_squash_equals_a_dense_1x1_conv():
    """The 1x1 convs over non-empty columns equal dense 1x1 convs, masked to occupied columns."""
    torch.manual_seed(0)
    enc = BevEncoder(7, (8, 6), GRID.Z, 5).eval()
    for bn in (enc.squash.norm1, enc.squash.norm2):  # non-trivial running statistics
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
    pts, b = _cloud()
    v = voxelize(pts, b, GRID, 2)
    with torch.no_grad():
        vf = enc.vfe(v.features, v.point_voxel, v.num_voxels)  # (M, 6)
        sparse = enc.scatter_dense(enc.squash(enc.stack_columns(vf, v)), v, 2, GRID)
        # Dense reference: the (B, Z*C, H, W) voxel tensor through the same weights as 1x1 convs.
        Z, C = GRID.Z, vf.shape[1]
        dense_in = torch.zeros(2, Z, C, GRID.H, GRID.W)
        bb, k, i, j = v.coords.unbind(1)
        dense_in[bb, k, :, i, j] = vf
        dense_in = dense_in.view(2, Z * C, GRID.H, GRID.W)  # (B, Z*C, H, W)
        sq = enc.squash
        y = F.conv2d(dense_in, sq.linear1.weight[:, :, None, None])
        y = torch.relu(F.batch_norm(y, sq.norm1.running_mean, sq.norm1.running_var, sq.norm1.weight,
                                    sq.norm1.bias, eps=sq.norm1.eps))
        y = F.conv2d(y, sq.linear2.weight[:, :, None, None])
        y = torch.relu(F.batch_norm(y, sq.norm2.running_mean, sq.norm2.running_var, sq.norm2.weight,
                                    sq.norm2.bias, eps=sq.norm2.eps))
        occupied = (dense_in != 0).any(1, keepdim=True)
        torch.testing.assert_close(sparse, y * occupied, atol=1e-5, rtol=1e-5)
    assert occupied.sum() == v.columns.shape[0]


def test_vfe_voxel_feature_is_the_max_over_its_points():
    """The encoder's voxel feature is the max of its points' last-layer features."""
    torch.manual_seed(0)
    enc = BevEncoder(7, (8, 6), GRID.Z, 5).eval()
    pts, b = _cloud()
    v = voxelize(pts, b, GRID, 2)
    with torch.no_grad():
        vf = enc.vfe(v.features, v.point_voxel, v.num_voxels)
        voxel0 = (v.point_voxel == 0).nonzero().squeeze(1)
        x = v.features[voxel0]
        for layer in enc.vfe.layers:
            x = layer(x, torch.zeros(len(voxel0), dtype=torch.int64), 1)
        per_point = torch.relu(enc.vfe.last_norm(enc.vfe.last(x)))
        torch.testing.assert_close(vf[0], per_point.max(0).values)
