"""The direction of the ego motion, end to end: a static world seen from a driving, turning ego
stays in place in what the model carries from sweep to sweep (batch forward and stream, every
odometry variant), and the shipped weights beat zero motion on a simulated drive.

The warp tests (test_model_warp.py) pin the warp function; these pin the pose the model feeds it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from readers import open_log
from readers.transforms import from_xyz_yaw, yaw_of
from workbench import sim
from workbench.eval import EvalConfig, ModelMethod, evaluate, make_baseline
from workbench.grid import GridConfig, cell_centers
from workbench.model import AMDNet, MotionStream, Variant, default_weights_path

from tests.model_helpers import small_model

GRID = GridConfig.square(12.8)  # 128 x 128 cells: room for 4 m of driving around the scene
T = 5
DT_NS = 100_000_000
STEP_M, YAW_STEP_RAD = 1.0, math.radians(6.0)  # 10 m/s and 60 deg/s at 10 Hz
# Neither the world origin nor its axes: a transform composed in the wrong order is wrong here.
START = from_xyz_yaw(30.0, -12.0, 1.7, math.radians(35.0))
SENSOR_HEIGHT_M = 1.7
# Maps lined up by the right pose correlate at 0.8 to 0.98 with these models; a pose inverted,
# composed in the wrong order or with its yaw flipped leaves them at 0.5 or below.
ALIGNED = 0.7
# The static world: boxes standing on the ground, (centre x, centre y, yaw deg, length, width,
# height) in metres in the first sensor frame: a car, a crate, an L of walls, a slanted low wall
# and four poles. No two alike and no symmetry, so that no wrong motion maps it onto itself.
OBJECTS = (
    (6.0, 3.0, 20.0, 4.2, 1.8, 1.5),
    (-4.0, -5.0, 0.0, 1.0, 1.0, 1.0),
    (8.0, -4.0, 0.0, 0.3, 4.0, 2.5),
    (5.5, -6.0, 0.0, 5.0, 0.3, 2.5),
    (-6.0, 2.0, 70.0, 6.0, 0.3, 1.2),
    (2.0, 6.0, 0.0, 0.3, 0.3, 3.0),
    (-3.0, 4.0, 0.0, 0.3, 0.3, 3.0),
    (10.0, 1.5, 0.0, 0.3, 0.3, 3.0),
    (3.0, -2.5, 0.0, 0.3, 0.3, 3.0),
)
ODOMETRY_VARIANTS = [Variant.RNN, Variant.CONV3D, Variant.PCT]


def _drive() -> np.ndarray:
    """(T, 4, 4) world_from_sensor of an ego turning left: STEP_M forward and YAW_STEP_RAD a sweep."""
    poses = [START]
    for _ in range(T - 1):
        poses.append(poses[-1] @ from_xyz_yaw(STEP_M, 0.0, 0.0, YAW_STEP_RAD))
    return np.stack(poses)


def _world_points(seed: int, per_m2: float = 40.0) -> np.ndarray:
    """(N, 3) world points on the faces and tops of OBJECTS, a fresh sample for each seed."""
    rng = np.random.default_rng(seed)
    parts = []
    for cx, cy, yaw_deg, length, width, height in OBJECTS:
        size = np.array([length, width, height])
        n = int(per_m2 * (2 * (length + width) * height + length * width))
        local = rng.uniform(-0.5, 0.5, (n, 3)) * size
        face = rng.integers(0, 3, n)  # x faces, y faces or the top
        rows = np.arange(n)
        local[rows, face] = np.where(face == 2, 0.5, np.sign(local[rows, face]) * 0.5) * size[face]
        local[:, 2] += height / 2  # standing on the ground
        box = from_xyz_yaw(cx, cy, -SENSOR_HEIGHT_M, math.radians(yaw_deg))
        parts.append(local @ box[:3, :3].T + box[:3, 3])
    first = np.concatenate(parts)  # first sensor frame
    return first @ START[:3, :3].T + START[:3, 3]


def _sweeps(poses: np.ndarray) -> list[np.ndarray]:
    """One (N, 4) float32 sweep (x, y, z, intensity) per pose, in its sensor frame."""
    out = []
    for t, world_from_sensor in enumerate(poses):
        world = _world_points(seed=t)
        xyz = (world - world_from_sensor[:3, 3]) @ world_from_sensor[:3, :3]  # R^T (p - t)
        out.append(np.c_[xyz, np.full(len(xyz), 0.5)].astype(np.float32))
    return out


def _model(variant: Variant) -> AMDNet:
    return small_model(variant, grid=GRID, num_sweeps=T)


def _forward(model: AMDNet, clouds: list[np.ndarray], poses: np.ndarray) -> None:
    points = [torch.from_numpy(c) for c in clouds]
    batch_index = [torch.zeros(len(c), dtype=torch.int64) for c in clouds]
    with torch.no_grad():
        model(points, batch_index, torch.from_numpy(poses)[None], GRID)


def _stream(stream: MotionStream, clouds: list[np.ndarray], poses: np.ndarray) -> None:
    for t, (cloud, pose) in enumerate(zip(clouds, poses)):
        stream.step(cloud, pose, t * DT_NS)


def _fused_maps(model: AMDNet, run) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """Run `run()` and read the maps that `model` fuses, each (1, C, H, W) in the current frame:
    (i, X_i, the state the earlier sweeps left, aligned into frame i).

    RNN: the cell's first conv takes [X_i, Ĥ_{i-1}] (every sweep after the first). 3Dconv and PCT:
    the 3D conv takes the aligned maps of all sweeps, oldest first (the last call, T maps)."""
    seen = []
    recurrent = model.config.variant.is_recurrent
    layer = model.cell.fuse if recurrent else model.temporal
    hook = layer.register_forward_pre_hook(lambda module, args: seen.append(args[0].detach().clone()))
    try:
        run()
    finally:
        hook.remove()
    if recurrent:
        C = model.config.bev_channels
        return [(i, x[:, :C], x[:, C:]) for i, x in enumerate(seen) if i > 0]
    stack = seen[-1]  # (1, C, T, H, W)
    return [(T - 1, stack[:, :, -1], stack[:, :, t]) for t in range(T - 1)]


def _seen_cells(poses: np.ndarray, margin_m: float = 1.5) -> np.ndarray:
    """(H, W) bool: the cells of the last pose's frame that every earlier sweep's grid covered,
    `margin_m` inside its border (elsewhere the aligned state is the warp's zero padding)."""
    xy = cell_centers(GRID).reshape(-1, 2)
    last = np.c_[xy, np.zeros(len(xy)), np.ones(len(xy))].T  # (4, H*W)
    ok = np.ones(len(xy), bool)
    half_m = GRID.x_max_m - margin_m  # a square grid centred on the sensor
    for world_from_earlier in poses:
        earlier = (np.linalg.inv(world_from_earlier) @ poses[-1] @ last)[:2]  # earlier_from_last
        ok &= (np.abs(earlier) < half_m).all(axis=0)
    return ok.reshape(GRID.shape)


def _footprint(maps: torch.Tensor, cells: np.ndarray) -> torch.Tensor:
    """(1, C, H, W) -> (M,) at the M `cells`: how far each cell's feature is from an empty cell's
    (the median over the cells, most of which are empty)."""
    f = maps[0][:, torch.from_numpy(cells)].double()  # (C, M)
    return (f - f.median(dim=1, keepdim=True).values).norm(dim=0)


def _correlation(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()))


def _alignment(fused, poses: np.ndarray) -> list[float]:
    """Per fused pair: the correlation of the current sweep's footprint with the earlier state's."""
    scores = []
    for i, current, earlier in fused:
        cells = _seen_cells(poses[: i + 1])
        scores.append(round(_correlation(_footprint(current, cells), _footprint(earlier, cells)), 3))
    return scores


@pytest.mark.parametrize("variant", ODOMETRY_VARIANTS, ids=lambda v: v.value)
def test_batch_forward_keeps_a_static_world_in_place(variant):
    """AMDNet.forward: what earlier sweeps of a static world left in the state lies on the current sweep."""
    poses = _drive()
    clouds, model = _sweeps(poses), _model(variant)
    fused = _fused_maps(model, lambda: _forward(model, clouds, poses))
    assert len(fused) == T - 1
    scores = _alignment(fused, poses)
    assert min(scores) > ALIGNED, scores


@pytest.mark.parametrize("variant", ODOMETRY_VARIANTS, ids=lambda v: v.value)
def test_stream_keeps_a_static_world_in_place_as_the_batch_forward_does(variant):
    """MotionStream.step: a static world's earlier state lies on the current sweep, as in AMDNet.forward."""
    poses = _drive()
    clouds, model = _sweeps(poses), _model(variant)
    stream = MotionStream(model, traced=False)  # the hook sees eager modules, not a graph
    fused = _fused_maps(stream.model, lambda: _stream(stream, clouds, poses))
    assert len(fused) == T - 1
    scores = _alignment(fused, poses)
    assert min(scores) > ALIGNED, scores
    batch = _fused_maps(model, lambda: _forward(model, clouds, poses))
    for (i, _, earlier), (j, _, batch_earlier) in zip(fused, batch, strict=True):
        assert i == j
        torch.testing.assert_close(earlier, batch_earlier, atol=1e-4, rtol=0)


def test_shipped_weights_beat_zero_motion_on_a_simulated_drive(tmp_path):
    """The shipped weights, streamed over one second of a simulated drive, beat zero motion on
    EPE-dynamic, alone and as the default method (with the rigid check)."""
    log = tmp_path / "drive.mcap"
    sim.simulate_log(sim.preset_config("benchmark", seed=1, duration_s=1.0,
                                       sensor=sim.sensor_preset("vlp32c", columns=900)), log)
    poses = np.stack([s.world_from_sensor for s in open_log(log).sweeps()])
    assert (np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) > 0.8).all()  # it drives, no stop
    assert abs(abs(yaw_of(poses[0])) - math.pi / 2) < 0.1  # along the world's y axis: no shortcut
    methods = [ModelMethod.from_checkpoint("amdnet", default_weights_path(), method="amdnet"),
               ModelMethod.from_checkpoint("hybrid", default_weights_path(), method="hybrid"),
               make_baseline("zero")]
    result = evaluate([log], methods, EvalConfig(objects=None))
    zero = result.methods["zero"].all
    assert zero.split_count[:, 1].sum() > 100  # enough moving points to score
    # The network alone by a fifth; annotate's default method (the network checked by the rigid
    # fit, which drops sparse VLP-32C clusters it cannot fit: 0.45 against 0.56 today) by a tenth.
    for name, bound in (("amdnet", 0.8), ("hybrid", 0.9)):
        model = result.methods[name].all
        assert model.epe_dynamic() < bound * zero.epe_dynamic(), (name, model.epe_dynamic(),
                                                                    zero.epe_dynamic())
