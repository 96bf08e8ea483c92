"""Simulator physics: static GT is exactly still, movers carry their points, walls occlude,
untwisting with the true poses removes the rotating-scan skew."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from readers import open_log
from readers.groundtruth import BOXES_TOPIC, POINTS_TOPIC, boxes_from_json
from readers.mcap_io import McapSource
from readers.pointcloud2 import parse_pointcloud2, structured_view
from readers.transforms import transform_points
from tests import _sim_scenes as S
from workbench.sim.lidar import make_scan, simulate_sweep
from workbench.sim.log import write_log
from workbench.sim.presets import preset_config, sensor_preset
from workbench.sim.scene import build_scene


def _read_gt(path):
    """{stamp: gt structured rows}, {stamp: [Box]} from the /gt channels."""
    points, boxes = {}, {}
    for _, channel, msg in McapSource(path).iter_messages([POINTS_TOPIC, BOXES_TOPIC]):
        if channel.topic == POINTS_TOPIC:
            h = parse_pointcloud2(msg.data)
            points[h.stamp_ns] = structured_view(msg.data, h).reshape(-1).copy()
        else:
            t, _, b = boxes_from_json(msg.data)
            boxes[t] = b
    return points, boxes


def _world_points(path, untwist: bool):
    """[(sweep, world xyz (N, 3))] of a log read back through the readers."""
    return [(s, transform_points(s.world_from_sensor, s.xyz.astype(np.float64)))
            for s in open_log(path, untwist=untwist).sweeps()]


def _wall_log(tmp_path, yaw_rate: float, speed: float = 12.0):
    wall_x = 15.0
    sc = S.scene(S.arc(speed, yaw_rate), S.wall_rows(wall_x), duration_s=0.3)
    path = tmp_path / "wall.mcap"
    write_log(sc, path)
    return path, wall_x


def _wall_mask(xyz, wall_x):
    return (xyz[:, 0] > wall_x - 1.5) & (xyz[:, 2] > 0.3)


def test_static_points_have_exactly_zero_velocity():
    """Background and parked-car points carry exactly zero GT velocity; movers do not."""
    cfg = preset_config("train", seed=2, duration_s=0.3,
                        sensor=sensor_preset("vlp32c", columns=360))
    scene = build_scene(cfg)
    sp = simulate_sweep(scene, make_scan(cfg.sensor, cfg.time_slices), 0.1,
                        np.random.default_rng(0))
    static = sp.owner < scene.movers.owner_offset  # background (-1) and parked cars
    assert static.sum() > 1000 and (sp.owner >= 0).any()
    assert np.all(sp.velocity[static] == 0.0)
    moving = np.linalg.norm(sp.velocity[~static], axis=1)
    assert len(moving) and moving.max() > 0.3


def test_static_world_points_coincide_across_sweeps(tmp_path):
    """A static wall seen in consecutive sweeps maps, with the true poses, onto one surface."""
    path, wall_x = _wall_log(tmp_path, yaw_rate=0.5)
    sweeps = _world_points(path, untwist=True)
    walls = [w[_wall_mask(w, wall_x)] for _, w in sweeps]
    assert all(len(w) > 500 for w in walls)
    for a, b in zip(walls, walls[1:]):
        assert np.abs(b[:, 0] - wall_x).max() < 0.01
        gap, _ = cKDTree(a).query(b)
        # Samples differ between sweeps: a gap is at most half the beam spacing on the wall.
        rows_m = 20.0 * np.radians(S.FOV_DEG / (S.BEAMS - 1))  # the wall is within 20 m
        assert np.percentile(gap, 95) < rows_m / 2 + 0.02
    ground = [w[(w[:, 2] < 0.3) & (w[:, 0] < wall_x - 0.5)] for _, w in sweeps]
    assert all(np.abs(g[:, 2]).max() < 0.01 for g in ground)


def test_untwisting_with_true_poses_removes_skew(tmp_path):
    """Driving and turning fast, raw points smear off the wall; untwisted ones lie on it."""
    path, wall_x = _wall_log(tmp_path, yaw_rate=1.0, speed=15.0)
    for untwist, ok in ((False, False), (True, True)):
        for _, w in _world_points(path, untwist):
            dev = np.abs(w[_wall_mask(w, wall_x), 0] - wall_x)
            assert (dev.max() < 0.01) == ok, (untwist, dev.max())


def test_points_on_a_mover_move_with_its_box(tmp_path):
    """Points with instance id k lie in box k and carry box k's rigid velocity."""
    omega = 0.4
    car = S.arc(8.0, omega, heading0=np.pi / 2, start=(14.0, -6.0))
    bike = S.arc(5.0, 0.0, heading0=np.pi, start=(16.0, 5.0))
    sc = S.scene(S.arc(5.0, 0.0), movers=[("car", car), ("cyclist", bike)], duration_s=0.4)
    path = tmp_path / "movers.mcap"
    write_log(sc, path)
    gt_points, gt_boxes = _read_gt(path)
    checked = 0
    for sweep in open_log(path, untwist=True).sweeps():
        gt = gt_points[sweep.t_ns]
        assert len(gt) == len(sweep)
        dt = sweep.field("time_offset_ns").astype(np.float64) / 1e9
        for box in gt_boxes[sweep.t_ns]:
            k = gt["instance_id"] == box.id
            assert k.sum() > 20, box.cls
            v = np.stack([gt["vx"][k], gt["vy"][k], gt["vz"][k]], axis=1).astype(np.float64)
            # Back to the stamp along each point's own velocity, then into the box frame.
            p = sweep.xyz[k].astype(np.float64) - v * dt[k, None]
            q = p - box.center
            c, s = np.cos(box.yaw), np.sin(box.yaw)
            local = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)
            assert np.all(np.abs(local) <= box.size / 2 + 0.06), box.cls
            w = omega if box.cls == "car" else 0.0
            rigid = box.velocity + w * np.stack([-q[:, 1], q[:, 0], 0 * q[:, 0]], axis=1)
            tol = abs(w) * np.linalg.norm(box.velocity) * dt[k] + 1e-3
            assert np.all(np.linalg.norm(v - rigid, axis=1) <= tol + 0.02 * w), box.cls
            checked += 1
    assert checked >= 6


def test_fully_occluded_object_gets_no_points():
    """A car right behind a wall gets no points; without the wall it gets many."""
    parked = S.arc(0.0, 0.0, start=(20.0, 0.0))
    counts = []
    for rows in (S.wall_rows(10.0, width_m=30.0), []):
        sc = S.scene(S.arc(0.0, 0.0), rows, movers=[("car", parked)])
        sp = simulate_sweep(sc, make_scan(sc.config.sensor, sc.config.time_slices), 0.0,
                            np.random.default_rng(0))
        counts.append(int((sp.owner == 0).sum()))
    assert counts[0] == 0 and counts[1] > 50
