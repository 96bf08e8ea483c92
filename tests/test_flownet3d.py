"""FlowNet3D: its PointNet++ pieces against known answers, the flow embedding's symmetry, a tiny
overfit, its checkpoints beside AMDNet's, and its eval method on a synthetic pair."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from readers import Sweep
from readers.transforms import from_xyz_yaw, invert, transform_points
from workbench.errors import CheckpointError
from workbench.eval.baselines import EvalFrame
from workbench.flownet3d import (FlowNet3D, FlowNet3DConfig, FlowNet3DMethod, load_flownet3d,
                                 save_flownet3d)
from workbench.flownet3d.model import FlowEmbedding
from workbench.flownet3d.pointnet2 import ball_query, farthest_point_sample, knn

# A network small enough to train in seconds: the published layers, fewer centroids.
TINY = FlowNet3DConfig(num_points=64, sa1_points=32, sa1_radius_m=1.0, sa2_points=16,
                       sa2_radius_m=2.0, embed_neighbours=16, sa3_points=8, sa3_radius_m=3.0,
                       sa4_points=4, sa4_radius_m=6.0)


def _fps_reference(xyz: np.ndarray, m: int) -> list[int]:
    """Farthest-point sampling written out: start at 0, then the point whose distance to the
    chosen set is largest (first on ties)."""
    chosen = [0]
    for _ in range(m - 1):
        d = np.array([min(np.sum((p - xyz[c]) ** 2) for c in chosen) for p in xyz])
        chosen.append(int(np.argmax(d)))
    return chosen


def test_farthest_point_sample_matches_brute_force():
    """Each cloud of a batch gets the indices of the brute-force farthest-point order."""
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-10, 10, (2, 200, 3)).astype(np.float32)
    got = farthest_point_sample(torch.from_numpy(xyz), 20).numpy()
    for b in range(2):
        assert got[b].tolist() == _fps_reference(xyz[b].astype(np.float64), 20)


def test_ball_query_takes_the_first_points_in_the_ball():
    """With more than k points in the ball: the first k in index order, all within the radius."""
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-2, 2, (1, 300, 3)).astype(np.float32)
    query = np.zeros((1, 1, 3), np.float32)
    idx = ball_query(torch.from_numpy(xyz), torch.from_numpy(query), 1.0, 8)[0, 0].numpy()
    inside = np.flatnonzero(np.linalg.norm(xyz[0], axis=1) <= 1.0)
    assert len(inside) > 8
    assert idx.tolist() == inside[:8].tolist()


def test_ball_query_pads_an_underfilled_ball_and_falls_back_to_the_nearest():
    """Fewer than k in the ball: the found ones, then the first repeated; none: the nearest."""
    xyz = torch.tensor([[[5.0, 0, 0], [0.1, 0, 0], [9.0, 0, 0], [-0.2, 0, 0], [4.0, 0, 0]]])
    queries = torch.tensor([[[0.0, 0, 0], [7.4, 0, 0]]])
    idx = ball_query(xyz, queries, 0.5, 4)[0].tolist()
    assert idx[0] == [1, 3, 1, 1]
    assert idx[1] == [2, 2, 2, 2]  # nothing within 0.5 m of x = 7.4: x = 9 is nearest


def test_knn_returns_the_nearest_first():
    """k nearest neighbours of a query, sorted by distance."""
    xyz = torch.tensor([[[3.0, 0, 0], [1.0, 0, 0], [-0.5, 0, 0], [10.0, 0, 0]]])
    assert knn(xyz, torch.zeros(1, 1, 3), 3)[0, 0].tolist() == [2, 1, 0]


def test_flow_embedding_shape_and_permutation_invariance():
    """(B, N1, C_out) out; reordering the second cloud changes nothing, reordering the first
    reorders the output alike."""
    torch.manual_seed(0)
    layer = FlowEmbedding(channels=5, k=4, out=[8, 7]).eval()
    xyz1, xyz2 = torch.randn(2, 10, 3), torch.randn(2, 12, 3)
    f1, f2 = torch.randn(2, 10, 5), torch.randn(2, 12, 5)
    with torch.no_grad():
        out = layer(xyz1, xyz2, f1, f2)
        p2, p1 = torch.randperm(12), torch.randperm(10)
        shuffled2 = layer(xyz1, xyz2[:, p2], f1, f2[:, p2])
        shuffled1 = layer(xyz1[:, p1], xyz2, f1[:, p1], f2)
    assert out.shape == (2, 10, 7)
    torch.testing.assert_close(shuffled2, out)
    torch.testing.assert_close(shuffled1, out[:, p1])
    with torch.no_grad():  # and it does read the second cloud
        assert not torch.allclose(layer(xyz1, xyz2 + 0.5, f1, f2), out)


def test_tiny_network_overfits_one_pair():
    """One pair (a block moving 0.45 m, the rest still) is learnt to near-zero EPE."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    pc1 = torch.rand(1, 64, 3, generator=g) * torch.tensor([6.0, 6.0, 1.0])
    flow = torch.zeros(1, 64, 3)
    flow[0, pc1[0, :, 0] > 3] = torch.tensor([0.4, -0.2, 0.0])
    pc2 = (pc1 + flow)[:, torch.randperm(64, generator=g)]
    model = FlowNet3D(TINY)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 120 steps of small ops: threads only add their start-up cost
    try:
        for _ in range(120):
            loss = (model(pc1, pc2).flow - flow).square().sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_num_threads(threads)
    with torch.no_grad():  # BatchNorm on the pair's own statistics, as in training
        epe = (model(pc1, pc2).flow - flow).norm(dim=-1).mean().item()
    assert epe < 0.01


def test_checkpoint_round_trip(tmp_path):
    """Weights and config come back; the file is safetensors with the config inside."""
    torch.manual_seed(0)
    model = FlowNet3D(TINY).eval()
    path = save_flownet3d(tmp_path / "f.safetensors", model, metadata={"step": "7"})
    loaded, meta = load_flownet3d(path)
    assert loaded.config == TINY and meta["step"] == "7"
    pc = torch.rand(1, 64, 3) * 5
    with torch.no_grad():
        torch.testing.assert_close(loaded(pc, pc + 0.1).flow, model(pc, pc + 0.1).flow)


def test_amdnet_and_flownet3d_checkpoints_refuse_each_other(tmp_path):
    """Loading one network's checkpoint as the other is an error that names both configs."""
    from tests.model_helpers import small_config
    from workbench.model import AMDNet, load_checkpoint, save_checkpoint

    fn3d = save_flownet3d(tmp_path / "f.safetensors", FlowNet3D(TINY))
    amd = save_checkpoint(tmp_path / "a.safetensors", AMDNet(small_config()))
    with pytest.raises(CheckpointError, match="FlowNet3DConfig.*not an AMDNet.*ModelConfig"):
        load_checkpoint(fn3d)
    with pytest.raises(CheckpointError, match="ModelConfig.*not a FlowNet3D.*FlowNet3DConfig"):
        load_flownet3d(amd)


def _sweep(t_ns: int, xyz: np.ndarray, world_from_sensor: np.ndarray) -> Sweep:
    return Sweep(t_ns, xyz.astype(np.float32), ("x", "y", "z"), "lidar", world_from_sensor)


def test_method_compensates_ego_motion_and_keeps_ground_and_far_points_static():
    """A still world seen from a moving ego: the network sees both clouds in one frame; ground
    and out-of-region points are 0, every kept point has the flow of a sampled neighbour."""
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(1, 30, (400, 2)) * [1, 0.5], np.zeros(400)]
    box = np.c_[rng.uniform(10, 12, (300, 2)), rng.uniform(0.5, 2.0, 300)]
    world = np.r_[ground, box, [[-20.0, 0.0, 1.0]]]  # the last point lies behind the sensor
    world_from_prev, world_from_curr = from_xyz_yaw(0, 0, 0, 0), from_xyz_yaw(1.0, 0.5, 0, 0.1)
    prev = _sweep(0, transform_points(invert(world_from_prev), world), world_from_prev)
    curr = _sweep(100_000_000, transform_points(invert(world_from_curr), world), world_from_curr)

    seen = {}

    class Recorder(FlowNet3D):
        def forward(self, pc1, pc2):
            seen["pc1"], seen["pc2"] = pc1, pc2
            return super().forward(pc1, pc2)

    config = FlowNet3DConfig(**{**TINY.to_dict(), "num_points": 128, "x_range_m": (0.0, 40.0),
                                "y_range_m": (-40.0, 40.0)})
    method = FlowNet3DMethod("FlowNet3D", Recorder(config))
    assert not method.predict(EvalFrame(prev, None, None)).any()  # no pair yet: static
    v = method.predict(EvalFrame(curr, prev, None))
    assert v.shape == (len(world), 2)
    assert not v[:400].any() and not v[-1].any()  # ground, and the point outside the region
    assert np.abs(v[400:700]).sum(axis=1).min() > 0  # every kept point got a flow
    # The still box is at the same place in both inputs (ego motion compensated).
    pc1, pc2 = seen["pc1"][0].numpy(), seen["pc2"][0].numpy()
    from scipy.spatial import cKDTree

    assert np.median(cKDTree(pc2).query(pc1)[0]) < 0.3


def test_eval_tells_the_checkpoints_apart(tmp_path):
    """`--weights` takes either network: FlowNet3D runs as itself, the rigid check goes on the
    AMDNet checkpoint."""
    from tests.model_helpers import small_config
    from workbench.eval import ModelMethod, build_methods
    from workbench.model import AMDNet, save_checkpoint

    fn3d = save_flownet3d(tmp_path / "f.safetensors", FlowNet3D(TINY))
    amd = save_checkpoint(tmp_path / "a.safetensors", AMDNet(small_config()))
    methods = build_methods({"FlowNet3D": fn3d, "AMDNet": amd}, [])
    assert [m.name for m in methods] == ["FlowNet3D", "AMDNet", "AMDNet + rigid check"]
    assert isinstance(methods[0], FlowNet3DMethod) and isinstance(methods[2], ModelMethod)
