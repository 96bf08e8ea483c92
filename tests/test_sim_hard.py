"""The hard preset: each failure mode is present, and its ground truth stays exact."""

from __future__ import annotations

import numpy as np
import pytest

from readers.mcap_io import McapSource
from readers.pointcloud2 import parse_pointcloud2, structured_view
from workbench.eval.runner import _points_gt
from workbench.sim import preset_config, sensor_preset, simulate_log
from workbench.sim.config import config_to_json
from workbench.sim.lidar import make_scan, simulate_sweep
from workbench.sim.movers import rigid_velocity
from workbench.sim.raycast import BOX
from workbench.sim.scene import build_scene

# Noise-free and coarse in azimuth, so a sweep is quick and its geometry exact to 2 mm.
_SENSOR = sensor_preset("hdl64", columns=700, range_noise_m=0.0, dropout_prob=0.0)
_NEW_FIELDS = ("road_crown_m", "bump_m", "building_setback_m", "tree_overhang_m", "slow_prob",
               "wall_walk_prob", "moving_start_prob", "gt_ground_flag")


@pytest.fixture(scope="module")
def scene():
    return build_scene(preset_config("hard", seed=1, duration_s=2.0, sensor=_SENSOR))


@pytest.fixture(scope="module")
def sweep(scene):
    """One sweep at t = 1 s and each point in the world frame at its own fire time."""
    sp = simulate_sweep(scene, make_scan(_SENSOR, scene.config.time_slices), 1.0,
                        np.random.default_rng(0))
    t_s = 1.0 + sp.time_offset_ns / 1e9
    times, which = np.unique(t_s, return_inverse=True)
    wfs = scene.world_from_sensor(times)[which]  # (N, 4, 4)
    world = np.einsum("nij,nj->ni", wfs[:, :3, :3], sp.xyz.astype(np.float64)) + wfs[:, :3, 3]
    return sp, t_s, world


def test_hard_logs_are_deterministic_and_flag_the_ground(tmp_path):
    """A seed gives the same bytes twice, and /gt/points carries is_ground that eval reads."""
    small = sensor_preset("vlp32c", columns=300)
    cfg = preset_config("hard", seed=2, duration_s=0.3, sensor=small)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    simulate_log(cfg, a)
    simulate_log(cfg, b)
    assert a.read_bytes() == b.read_bytes()
    messages = [m for _, _, m in McapSource(a).iter_messages(["/gt/points"])]
    assert len(messages) == 3
    view = structured_view(messages[0].data, parse_pointcloud2(messages[0].data)).reshape(-1)
    _, gt = _points_gt(messages[0].data)
    assert gt.ground is not None and 0.2 < gt.ground.mean() < 0.9
    assert np.array_equal(gt.ground, view["is_ground"] == 1)
    assert np.all(gt.velocity[gt.ground] == 0) and np.all(gt.instance_id[gt.ground] == -1)


def test_older_presets_are_unchanged_by_the_new_options():
    """train, benchmark and demo configs name none of the hard preset's fields (same bytes)."""
    for name in ("train", "benchmark", "demo"):
        text = config_to_json(preset_config(name, seed=0))
        assert not [f for f in _NEW_FIELDS if f in text], name
    hard = config_to_json(preset_config("hard", seed=0))
    assert all(f in hard for f in _NEW_FIELDS)


def test_hard_seeds_are_held_out():
    """Seed 3 of the hard preset is neither train's nor benchmark's world."""
    hard = build_scene(preset_config("hard", seed=3, duration_s=1.0, sensor=_SENSOR))
    for other in ("train", "benchmark"):
        o = build_scene(preset_config(other, seed=3, duration_s=1.0, sensor=_SENSOR))
        assert hard.world.ground.phase != o.world.ground.phase
        assert hard.movers.classes != o.movers.classes


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_ego_drives_fast_and_turns(seed):
    """Every 20 s hard log drives faster than 15 m/s and takes a junction."""
    ego = build_scene(preset_config("hard", seed=seed, sensor=_SENSOR)).ego
    assert ego.speed_mps.max() >= 15.0
    assert np.abs(ego.yaw_rate_rps).max() >= 0.3  # a turn, not lane noise


def test_slow_movers_straddle_the_moving_split(scene):
    """Cars and pedestrians cruise at 0.3-1.5 m/s, on both sides of 0.5 m/s."""
    speed = scene.movers.traj.speed_mps
    cruise = speed.max(axis=1)
    classes = np.array(scene.movers.classes)
    slow = (cruise >= 0.3) & (cruise <= 1.5)
    assert slow[classes == "car"].any() and slow[classes == "pedestrian"].sum() >= 3
    assert (slow & (cruise < 0.5)).any() and (slow & (cruise > 0.6)).any()


def test_walkers_pass_within_a_metre_of_facades(scene):
    """Some pedestrian's footprint comes within 1 m of a building's or wall's face."""
    st = scene.world.static
    tall = np.flatnonzero((st.kind == BOX) & (st.owner < 0) & (st.half[:, 2] > 0.5) &
                          (st.half[:, 1] > 0.1))  # buildings and walls, not sign plates
    t = np.arange(0.0, 2.0, 0.25)
    ms = scene.movers.states(scene.world.ground, t)
    peds = np.flatnonzero(np.array(scene.movers.classes) == "pedestrian")
    px, py = ms["x"][peds].reshape(-1), ms["y"][peds].reshape(-1)
    radius = np.repeat(scene.movers.sizes_m[peds, :2].max(axis=1) / 2, len(t))
    # Distance from each walker's centre to each facade's footprint rectangle.
    qx, qy = px[:, None] - st.center[tall, 0], py[:, None] - st.center[tall, 1]
    c, s = np.cos(st.yaw[tall]), np.sin(st.yaw[tall])
    lx, ly = np.abs(c * qx + s * qy), np.abs(-s * qx + c * qy)
    gap = np.hypot(np.maximum(lx - st.half[tall, 0], 0), np.maximum(ly - st.half[tall, 1], 0))
    assert ((gap.min(axis=1) - radius) < 1.0).sum() >= 2


def test_canopy_hangs_over_the_road(scene, sweep):
    """Static foliage returns come from 3-5.5 m above the road surface (not from the kerb side)."""
    sp, _, world = sweep
    ground = scene.world.ground
    over_road = ~ground.in_block(world[:, 0], world[:, 1])
    height = world[:, 2] - ground.height(world[:, 0], world[:, 1])
    canopy = (sp.owner < 0) & ~sp.ground & over_road & (height > 3.0) & (height < 5.5)
    assert canopy.sum() >= 50
    assert np.all(sp.velocity[canopy] == 0)


def test_ground_is_not_flat_and_its_returns_lie_on_it(scene, sweep):
    """The road rises and falls by >= 0.1 m about its plane; ground returns sit on the surface."""
    sp, _, world = sweep
    ground = scene.world.ground
    g = world[sp.ground]
    assert ground.rough and ground.kerb_m >= 0.15
    near = np.hypot(*(g[:, :2] - scene.world_from_base(1.0)[0, :2, 3]).T) < 20.0
    x, y, z = g[near].T
    plane = np.linalg.lstsq(np.stack([x, y, np.ones_like(x)], axis=1), z, rcond=None)[0]
    resid = z - (plane[0] * x + plane[1] * y + plane[2])
    assert np.percentile(resid, 99) - np.percentile(resid, 1) >= 0.1
    off = np.abs(g[:, 2] - ground.height(g[:, 0], g[:, 1]))
    base = g[:, 2] - ground.base(g[:, 0], g[:, 1])
    kerb_face = (base > -0.005) & (base < ground.kerb_m + 0.005)
    assert np.all((off < 0.005) | kerb_face)
    assert np.mean(off < 0.005) > 0.95


def test_ground_truth_is_exact(scene, sweep):
    """Static points have zero velocity; a mover's points lie in its box and move with it."""
    sp, t_s, world = sweep
    static = sp.owner < 0
    assert np.all(sp.velocity[static] == 0)
    n_parked = len(scene.world.objects)
    parked = (sp.owner >= 0) & (sp.owner < n_parked)
    assert parked.any() and np.all(sp.velocity[parked] == 0)
    mine = np.flatnonzero(sp.owner >= n_parked)
    assert len(mine) > 100
    m = sp.owner[mine] - n_parked
    st = scene.movers.states(scene.world.ground, t_s[mine])
    cols = np.arange(len(mine))
    pick = {k: v[m, cols] for k, v in st.items()}
    centre = np.stack([pick["x"], pick["y"], pick["z"]], axis=1)
    # Inside its own box at the point's fire time (movers are posed 36 times a sweep: <= 3 cm).
    q = world[mine] - centre
    c, s = np.cos(pick["yaw"]), np.sin(pick["yaw"])
    local = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], axis=1)
    assert np.all(np.abs(local) <= scene.movers.sizes_m[m] / 2 + 0.05)
    # Its velocity is the box's rigid velocity there (sensor axes at the stamp -> world).
    v_box = rigid_velocity(np.stack([pick["vx"], pick["vy"], pick["vz"]], axis=1),
                           pick["yaw_rate"], centre, world[mine])
    v_world = sp.velocity[mine].astype(np.float64) @ sp.world_from_sensor[:3, :3].T
    assert np.abs(v_world - v_box).max() < 0.05
