"""Training: augmentation consistency, batches, and tiny training runs (loss down, resume)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from readers.transforms import from_xyz_yaw, invert, transform_points
from workbench.grid import GridConfig, curr_from_prev
from workbench.labels import LabelBoxes, rasterize_labels
from workbench.train.augment import SequenceSample, augment_sequence
from workbench.train.batch import choose_crop, make_batch

DT_S = 0.1
V_WORLD = np.array([4.0, -1.5, 0.0])  # the mover's velocity over the ground, world axes
MOVER_YAW_WORLD = math.atan2(V_WORLD[1], V_WORLD[0])


def _scene(T: int = 5, seed: int = 0) -> tuple[SequenceSample, list[np.ndarray], list[np.ndarray]]:
    """A turning ego, static world points and a rigid mover: (sample, static pts, mover pts) per
    sweep, all in each sweep's sensor frame."""
    rng = np.random.default_rng(seed)
    static_w = np.concatenate([rng.uniform(-20, 20, (300, 2)), rng.uniform(-1.5, 1, (300, 1))], 1)
    body = np.stack([rng.uniform(-2, 2, 60), rng.uniform(-0.9, 0.9, 60), rng.uniform(-1, 0.4, 60)], 1)
    poses = np.stack([from_xyz_yaw(3.0 * t * DT_S * 5, 0.4 * t, 0.1 * t, 0.15 * t) for t in range(T)])
    statics, movers, points = [], [], []
    for t in range(T):
        centre_w = np.array([6.0, 3.0, 0.0]) + V_WORLD * t * DT_S
        world_from_box = from_xyz_yaw(*centre_w, MOVER_YAW_WORLD)
        m = transform_points(invert(poses[t]) @ world_from_box, body)
        s = transform_points(invert(poses[t]), static_w)
        statics.append(s)
        movers.append(m)
        xyz = np.concatenate([s, m]).astype(np.float32)
        points.append(np.concatenate([xyz, np.full((len(xyz), 1), 7.0, np.float32)], 1))
    sensor_from_world = invert(poses[-1])
    centre_s = transform_points(sensor_from_world, (np.array([6.0, 3.0, 0.0]) + V_WORLD * (T - 1) * DT_S)[None])
    v_s = sensor_from_world[:3, :3] @ V_WORLD
    boxes = LabelBoxes(center=centre_s, size=np.array([[4.0, 1.8, 1.4]]),
                       yaw=np.array([MOVER_YAW_WORLD - 0.15 * (T - 1)]), velocity=v_s[None, :2],
                       yaw_rate=np.zeros(1))
    return SequenceSample(tuple(points), poses, boxes), statics, movers


@pytest.mark.parametrize("theta, scale", [(0.7, 1.0), (-2.5, 1.05), (math.pi, 0.95)])
def test_augmented_static_points_follow_curr_from_prev(theta: float, scale: float) -> None:
    """After augmentation, curr_from_prev of the new poses maps sweep t-1's static points onto
    sweep t's."""
    sample, statics, _ = _scene()
    aug = augment_sequence(sample, theta, scale)
    n_static = len(statics[0])
    for t in range(1, len(aug.points)):
        cfp = curr_from_prev(aug.world_from_sensor[t - 1], aug.world_from_sensor[t])
        prev = aug.points[t - 1][:n_static, :3].astype(np.float64)
        np.testing.assert_allclose(transform_points(cfp, prev), aug.points[t][:n_static, :3],
                                   atol=2e-4)
        r = aug.world_from_sensor[t][:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)  # poses stay rigid


@pytest.mark.parametrize("theta, scale", [(0.7, 1.0), (-2.5, 1.05), (math.pi, 0.95)])
def test_augmented_mover_stays_in_its_box_with_consistent_velocity(theta: float, scale: float) -> None:
    """The mover's points stay inside the augmented box, and its displacement between the last
    two sweeps (through the augmented poses) equals the augmented box velocity x dt."""
    sample, statics, movers = _scene()
    aug = augment_sequence(sample, theta, scale)
    b = aug.boxes
    n_static = len(statics[0])
    last = aug.points[-1][n_static:, :3].astype(np.float64)
    d = last[:, :2] - b.center[0, :2]
    c, s = math.cos(b.yaw[0]), math.sin(b.yaw[0])
    along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    assert (np.abs(along) <= b.size[0, 0] / 2 + 1e-4).all()
    assert (np.abs(across) <= b.size[0, 1] / 2 + 1e-4).all()
    np.testing.assert_allclose(b.size[0], np.array([4.0, 1.8, 1.4]) * scale)
    # Displacement of the same body point over one sweep, in the last sensor frame's axes.
    prev = aug.points[-2][n_static:, :3].astype(np.float64)
    world_prev = transform_points(aug.world_from_sensor[-2], prev)
    world_last = transform_points(aug.world_from_sensor[-1], last)
    disp = aug.world_from_sensor[-1][:3, :3].T @ (world_last - world_prev).mean(0)
    np.testing.assert_allclose(disp[:2] / DT_S, b.velocity[0], atol=2e-3)
    np.testing.assert_allclose(np.hypot(*b.velocity[0]), scale * np.hypot(*V_WORLD[:2]), rtol=1e-9)


def test_augmented_labels_light_the_mover_cells() -> None:
    """Labels rasterised after augmentation mark the mover's occupied cells dynamic with s R v."""
    sample, statics, _ = _scene()
    theta, scale = 1.1, 1.04
    aug = augment_sequence(sample, theta, scale)
    grid = GridConfig.square(16.0)
    lab = rasterize_labels(grid, aug.boxes, aug.points[-1][:, :3])
    assert lab.known.sum() > 10 and lab.dynamic.sum() == lab.known.sum()
    c, s = math.cos(theta), math.sin(theta)
    v = scale * np.array([[c, -s], [s, c]]) @ sample.boxes.velocity[0]
    np.testing.assert_allclose(lab.velocity[:, lab.known].T, np.tile(v, (int(lab.known.sum()), 1)),
                               rtol=1e-5)


def test_make_batch_crops_points_and_shapes() -> None:
    """A batch holds T point tensors inside the crop, (B, T, 4, 4) poses and (B, H, W) labels."""
    sample, _, _ = _scene()
    grid = GridConfig.square(40.0)
    crop = choose_crop(np.random.default_rng(3), grid, 16.0, [sample.boxes] * 2, mover_prob=1.0)
    assert (crop.H, crop.W) == (80, 80) and crop.cell_m == grid.cell_m and crop.Z == grid.Z
    batch = make_batch([sample, sample], crop)
    assert len(batch.points) == 5 and tuple(batch.world_from_sensor.shape) == (2, 5, 4, 4)
    assert tuple(batch.labels.known.shape) == (2, 80, 80)
    for p, b in zip(batch.points, batch.batch_index):
        assert p.shape[0] == b.shape[0] and p.shape[1] == 4
        assert (p[:, 0] >= crop.x_min_m).all() and (p[:, 0] < crop.x_max_m).all()
        assert set(b.tolist()) <= {0, 1}
    # The mover-centred crop contains the mover: its cells are labelled.
    assert batch.labels.known.sum() > 0


# -- tiny logs and tiny runs -----------------------------------------------------------------

PERIOD_NS = 100_000_000
T0_NS = 1_700_000_000_000_000_000


def _box_surface(rng, n, size):
    """n points on the sides and top of a box of `size` centred at the origin, bottom at z=0."""
    l, w, h = size
    u = rng.uniform(-0.5, 0.5, (n, 3)) * [l, w, h] + [0, 0, h / 2]
    face = rng.integers(0, 3, n)
    u[face == 0, 0] = np.sign(u[face == 0, 0]) * l / 2
    u[face == 1, 1] = np.sign(u[face == 1, 1]) * w / 2
    u[face == 2, 2] = h
    return u


def _write_log(path, n_sweeps: int = 12, seed: int = 0) -> None:
    """A tiny log in the documented form: PointCloud2 + /tf + /gt/boxes + /gt/points. The ego
    drives at 5 m/s; a car (labelled) and a dog (not labelled) move; walls and ground are static."""
    from readers.groundtruth import (BOXES_SCHEMA, BOXES_SCHEMA_NAME, CLASSES, Box,
                                     boxes_to_json, point_gt_dtype)
    from readers.ros2_encode import pointcloud2, transform_stamped
    from readers.writer import LogWriter

    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(-14, 20, 0.5), np.arange(-10, 10, 0.5))
    ground = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    walls = np.concatenate([np.stack([np.arange(-14, 20, 0.1), np.full(340, y), np.full(340, z)], 1)
                            for y in (-8.0, 8.0) for z in (0.5, 1.0, 1.5)])
    movers = [  # (id, class, start xy, velocity, size)
        (1, "car", np.array([12.0, 3.0]), np.array([-4.0, 0.0]), (4.0, 1.8, 1.5)),
        (2, "dog", np.array([2.0, -5.0]), np.array([0.0, 1.5]), (0.8, 0.4, 0.6)),
    ]
    with LogWriter(path) as w:
        for k in range(n_sweeps * 10 + 10):  # /tf at 100 Hz, over the whole log
            t_ns = T0_NS + k * PERIOD_NS // 10
            pose = from_xyz_yaw(0.5 * k / 10 * 1.0, 0.0, 1.8, 0.01 * k / 10)
            w.write_ros2("/tf", "tf2_msgs/msg/TFMessage",
                         {"transforms": [transform_stamped(t_ns, "map", "lidar", pose)]}, t_ns)
        for s in range(n_sweeps):
            t_ns = T0_NS + s * PERIOD_NS
            pose = from_xyz_yaw(0.5 * s, 0.0, 1.8, 0.01 * s)
            sensor_from_world = invert(pose)
            parts, gts, boxes = [], [], []
            for world_pts in (ground, walls):
                parts.append(world_pts + rng.normal(0, 0.01, world_pts.shape))
                gts.append(np.zeros(len(world_pts), [("v", "f4", 2), ("i", "i4"), ("c", "u2")]))
            for ident, cls, xy0, v, size in movers:
                xy = xy0 + v * s * PERIOD_NS * 1e-9
                yaw = math.atan2(v[1], v[0])
                body = _box_surface(rng, 150, size)
                parts.append(transform_points(from_xyz_yaw(*xy, 0.0, yaw), body))
                g = np.zeros(150, [("v", "f4", 2), ("i", "i4"), ("c", "u2")])
                v_s = sensor_from_world[:3, :3] @ np.array([*v, 0.0])
                g["v"], g["i"], g["c"] = v_s[:2], ident, CLASSES.index(cls)
                gts.append(g)
                centre = transform_points(sensor_from_world, np.array([[*xy, size[2] / 2]]))[0]
                boxes.append(Box(ident, cls, centre, np.array(size), yaw - 0.01 * s, v_s))
            xyz = transform_points(sensor_from_world, np.concatenate(parts))
            # Every point measured at the sweep time (offset 0): untwisting leaves it in place.
            cloud = np.zeros(len(xyz), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4"),
                                        ("time_offset_ns", "f4")])
            cloud["x"], cloud["y"], cloud["z"] = xyz.T
            cloud["intensity"] = rng.uniform(0, 255, len(xyz))
            g = np.concatenate(gts)
            gt = np.zeros(len(g), point_gt_dtype())
            gt["vx"], gt["vy"], gt["instance_id"] = g["v"][:, 0], g["v"][:, 1], g["i"] - (g["i"] == 0)
            gt["class_id"] = g["c"]
            w.write_ros2("/lidar/points", "sensor_msgs/msg/PointCloud2",
                         pointcloud2(t_ns, "lidar", cloud), t_ns)
            w.write_ros2("/gt/points", "sensor_msgs/msg/PointCloud2",
                         pointcloud2(t_ns, "lidar", gt), t_ns)
            w.write_json("/gt/boxes", BOXES_SCHEMA_NAME, BOXES_SCHEMA,
                         boxes_to_json(t_ns, "lidar", boxes), t_ns)
            # The "detector": labelled classes only, noisy centres, no velocity.
            dets = [Box(b.id + 100, b.cls, b.center + rng.normal(0, 0.05, 3), b.size, b.yaw, None,
                        0.9) for b in boxes if b.cls == "car"]
            w.write_json("/gt/detections", BOXES_SCHEMA_NAME, BOXES_SCHEMA,
                         boxes_to_json(t_ns, "lidar", dets), t_ns)


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "tiny.mcap"
    _write_log(path)
    return path


def _tiny_model():
    from workbench.model import ModelConfig

    return ModelConfig(grid=GridConfig.square(12.0), vfe_channels=(8, 8), bev_channels=8,
                       hidden_channels=8, backbone_width=8, fpn_channels=8, head_channels=8)


def test_cache_keeps_sweeps_boxes_and_movers(tiny_log, tmp_path) -> None:
    """The log cache holds every sweep, the labelled-class boxes only, and the dog's points as
    GT movers outside the label set."""
    from workbench.train.dataset import CacheSpec, LogCache, cache_log

    folder = cache_log(tiny_log, tmp_path, CacheSpec(max_radius_m=30.0))
    assert cache_log(tiny_log, tmp_path, CacheSpec(max_radius_m=30.0)) == folder  # reused
    c = LogCache(folder)
    assert len(c) == 12 and list(c.sequence_ends(5)) == list(range(4, 12))
    boxes = c.boxes(6)
    assert len(boxes) == 1  # the car; the dog is not a label class
    np.testing.assert_allclose(np.hypot(*boxes.velocity[0]), 4.0, rtol=1e-6)
    s = c.sample(6, 5)
    assert len(s.points) == 5 and s.points[-1].shape[1] == 4
    assert s.ignore_points is not None and s.ignore_points.sum() == 300  # car + dog points
    ground_z = np.median(s.points[-1][:, 2])
    assert ground_z == pytest.approx(-1.8, abs=0.02)


def test_detections_label_source_tracks_velocities(tiny_log, tmp_path) -> None:
    """With label source `detections`, the tracker gives the car's boxes velocities near 4 m/s."""
    from workbench.train.dataset import CacheSpec, LabelSource, LogCache, cache_log

    spec = CacheSpec(max_radius_m=30.0, label_source=LabelSource.DETECTIONS)
    c = LogCache(cache_log(tiny_log, tmp_path, spec))
    speeds = [np.hypot(*c.boxes(s).velocity[0]) for s in range(4, 12) if len(c.boxes(s))]
    assert len(speeds) >= 6
    np.testing.assert_allclose(speeds, 4.0, atol=0.5)


def test_tiny_training_overfits_one_batch(tiny_log, tmp_path) -> None:
    """On a fixed batch, the mean loss of the last 3 of 30 steps is well below the first 3's."""
    from workbench.train import TrainConfig, train

    cfg = TrainConfig(steps=30, batch_size=2, crop_m=8.0, lr=3e-3, fixed_batch=True,
                      checkpoint_every_steps=100, mover_crop_prob=1.0, seed=1, num_threads=1)
    r = train(cfg, [tiny_log], tmp_path / "run", model_config=_tiny_model(), progress=False)
    losses = [h["loss"] for h in r.history]
    assert len(losses) == 30 and all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3])
    assert r.final_checkpoint.is_file()


def test_resume_continues_step_and_optimizer(tiny_log, tmp_path) -> None:
    """5 steps, then a resumed run to 10, match an uninterrupted 10-step run (losses, weights,
    learning rates)."""
    import torch

    from workbench.model import load_checkpoint
    from workbench.train import TrainConfig, train
    from workbench.train.state import latest_state

    kw = dict(batch_size=2, crop_m=8.0, checkpoint_every_steps=5, seed=2, num_threads=1,
              lr_step_steps=3, lr_gamma=0.5, cache_dir=str(tmp_path / "cache"))
    train(TrainConfig(steps=5, **kw), [tiny_log], tmp_path / "a", model_config=_tiny_model(),
          progress=False)
    r = train(TrainConfig(steps=10, **kw), [tiny_log], tmp_path / "a", resume=True, progress=False)
    assert r.resumed_from == 5 and r.steps == 10 and [h["step"] for h in r.history] == list(range(6, 11))
    assert latest_state(tmp_path / "a").step == 10
    ref = train(TrainConfig(steps=10, **kw), [tiny_log], tmp_path / "b", model_config=_tiny_model(),
                progress=False)
    np.testing.assert_allclose([h["loss"] for h in r.history],
                               [h["loss"] for h in ref.history[5:]], rtol=1e-4)
    a, _ = load_checkpoint(r.final_checkpoint)
    b, _ = load_checkpoint(ref.final_checkpoint)
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(va, vb, rtol=1e-4, atol=1e-5, msg=k)
    lines = (tmp_path / "a" / "loss.jsonl").read_text().splitlines()
    assert len(lines) == 10
    # StepLR: the update of step k uses lr0 * gamma ** ((k - 1) // step_size), across the resume.
    lrs = [json.loads(line)["lr"] for line in lines]
    np.testing.assert_allclose(lrs, [3e-4 * 0.5 ** ((k - 1) // 3) for k in range(1, 11)])


def test_existing_run_needs_resume(tiny_log, tmp_path) -> None:
    """Training into a folder that holds a run, without resume, is refused."""
    from workbench.errors import OutputExistsError
    from workbench.train import TrainConfig, train

    cfg = TrainConfig(steps=1, batch_size=1, crop_m=8.0, num_threads=1)
    train(cfg, [tiny_log], tmp_path / "run", model_config=_tiny_model(), progress=False)
    with pytest.raises(OutputExistsError, match="resume"):
        train(cfg, [tiny_log], tmp_path / "run", model_config=_tiny_model(), progress=False)


def test_cli_train_runs_and_resumes(tiny_log, tmp_path) -> None:
    """`workbench train LOG --out DIR --steps N` trains; `--resume` continues to a larger N."""
    from typer.testing import CliRunner

    from workbench.cli import app

    args = ["train", str(tiny_log), "--out", str(tmp_path / "run"), "--batch", "1",
            "--sweeps", "2", "--crop-m", "8", "--checkpoint-every", "1", "--quiet"]
    first = CliRunner().invoke(app, args + ["--steps", "1"])
    assert first.exit_code == 0, first.output
    assert "step 1" in first.output
    again = CliRunner().invoke(app, args + ["--steps", "2", "--resume"])
    assert again.exit_code == 0, again.output
    assert "step 2" in again.output and (tmp_path / "run" / "final.safetensors").is_file()


def test_cli_train_fine_tunes_with_a_loss_on_several_sweeps(tiny_log, tmp_path) -> None:
    """`workbench train --init CKPT --loss-sweeps 2 --stretch-prob 0.5` starts from CKPT's network; asking for
    --intensity-scale with --init is a usage error (the checkpoint's value wins)."""
    from typer.testing import CliRunner

    from workbench.cli import app
    from workbench.model import load_checkpoint

    args = ["train", str(tiny_log), "--batch", "1", "--sweeps", "3", "--crop-m", "8",
            "--steps", "1", "--quiet", "--intensity-scale", "255"]
    base = CliRunner().invoke(app, args + ["--out", str(tmp_path / "base")])
    assert base.exit_code == 0, base.output
    ckpt = tmp_path / "base" / "final.safetensors"
    tuned = CliRunner().invoke(app, args[:-2] + ["--out", str(tmp_path / "tuned"), "--init",
                                                 str(ckpt), "--loss-sweeps", "2",
                                                 "--stretch-prob", "0.5",
                                                 "--background-velocity-weight", "0.5"])
    assert tuned.exit_code == 0, tuned.output
    model, meta = load_checkpoint(tmp_path / "tuned" / "final.safetensors")
    assert model.config.intensity_scale == 255 and meta["init_weights"] == ckpt.name
    assert json.loads(meta["train_config"])["loss_sweeps"] == 2
    assert json.loads(meta["train_config"])["stretch_prob"] == 0.5
    assert json.loads(meta["train_config"])["background_velocity_weight"] == 0.5
    clash = CliRunner().invoke(app, args + ["--out", str(tmp_path / "x"), "--init", str(ckpt)])
    assert clash.exit_code == 2 and "--intensity-scale" in clash.output


def test_training_on_a_simulated_log(tmp_path) -> None:
    """The simulator's `train` preset log (short, coarse sensor) caches, labels and trains."""
    from workbench.sim import preset_config, sensor_preset, simulate_log
    from workbench.train import TrainConfig, train
    from workbench.train.dataset import CacheSpec, LogCache, cache_log

    log = tmp_path / "sim.mcap"
    simulate_log(preset_config("train", seed=3, duration_s=0.7,
                               sensor=sensor_preset("hdl64", columns=600)), log)
    cache = LogCache(cache_log(log, tmp_path / "cache", CacheSpec()))
    assert len(cache) == 7 and len(cache.sequence_ends(5)) == 3
    s = cache.sample(6, 5)
    assert s.ignore_points is not None and s.ignore_points.any()  # the sim's GT movers
    assert len(s.boxes) > 0
    cfg = TrainConfig(steps=2, batch_size=1, num_sweeps=3, crop_m=8.0, num_threads=1,
                      cache_dir=str(tmp_path / "cache"))
    r = train(cfg, [log], tmp_path / "run", model_config=_tiny_model(), progress=False)
    assert r.steps == 2 and all(np.isfinite(h["loss"]) for h in r.history)
    # With parked_car among the label classes the parked cars become zero-velocity labels.
    parked = LogCache(cache_log(log, tmp_path / "cache", CacheSpec(
        label_classes=("car", "parked_car", "pedestrian"))))
    speeds = [np.hypot(*parked.boxes(s).velocity.T) for s in range(len(parked))]
    default = [np.hypot(*cache.boxes(s).velocity.T) for s in range(len(cache))]
    extra = sum(map(len, speeds)) - sum(map(len, default))
    extra_still = sum(int((v == 0).sum()) for v in speeds) - sum(int((v == 0).sum()) for v in default)
    assert extra > 0 and extra == extra_still  # the added boxes are the parked cars, all at rest


def test_reading_only_the_crop_disc_gives_the_same_batch(tiny_log, tmp_path) -> None:
    """Points read through the crop's disc (taken back through the augmentation) make exactly the
    batch that the whole sweeps make."""
    from workbench.train.augment import augment_boxes, similarity
    from workbench.train.dataset import CacheSpec, LogCache, cache_log

    cache = LogCache(cache_log(tiny_log, tmp_path, CacheSpec(max_radius_m=30.0)))
    theta, scale = 2.2, 1.03
    crop = choose_crop(np.random.default_rng(0), GridConfig.square(12.0), 8.0,
                       [augment_boxes(cache.boxes(8), theta, scale)], mover_prob=1.0)
    centre = np.array([(crop.x_min_m + crop.x_max_m) / 2, (crop.y_min_m + crop.y_max_m) / 2, 0.0])
    c = similarity(-theta, 1 / scale)[:3, :3] @ centre
    disc = (c[0], c[1], (8.0 * math.sqrt(2) / 2 + 0.2) / scale)
    full = make_batch([augment_sequence(cache.sample(8, 5), theta, scale)], crop)
    part = make_batch([augment_sequence(cache.sample(8, 5, disc=disc), theta, scale)], crop)
    assert len(cache.sample(8, 5, disc=disc).points[-1]) < len(cache.sample(8, 5).points[-1])
    for a, b in zip(full.points, part.points):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    for name in ("velocity", "known", "dynamic", "ignore"):
        np.testing.assert_array_equal(getattr(full.labels, name).numpy(),
                                      getattr(part.labels, name).numpy())
    assert full.labels.known.sum() > 0


def test_labels_of_several_sweeps_are_each_sweeps_own(tiny_log, tmp_path) -> None:
    """With label_sweeps=3 a sample carries the boxes and movers of its last 3 sweeps, and the
    batch holds each sweep's labels rasterised from that sweep's own boxes and points, in the
    order (sequence, sweep) of `AMDNet.forward(..., steps=3)` flattened."""
    from workbench.train.dataset import CacheSpec, LogCache, TrainingSet, cache_log

    cache = LogCache(cache_log(tiny_log, tmp_path, CacheSpec(max_radius_m=30.0)))
    s = cache.sample(8, 5, label_sweeps=3)
    assert s.label_sweeps == 3 and [t for t, _, _ in s.step_labels()] == [2, 3, 4]
    for (t, boxes, ignore), sweep in zip(s.step_labels(), (6, 7, 8)):
        np.testing.assert_array_equal(boxes.center, cache.boxes(sweep).center)
        assert ignore is not None and ignore.sum() == 300  # car + dog points of that sweep
    # The car moves 0.4 m a sweep towards the ego (which drives 0.5 m a sweep the other way).
    xs = [b.center[0, 0] for _, b, _ in s.step_labels()]
    np.testing.assert_allclose(np.diff(xs), -0.9, atol=0.05)

    grid = GridConfig.square(12.0)
    other = cache.sample(10, 5, label_sweeps=3)
    batch = make_batch([s, other], grid)
    assert batch.label_sweeps == 3 and tuple(batch.labels.known.shape) == (6, grid.H, grid.W)
    for b, sample in enumerate((s, other)):
        for i, (t, boxes, ignore) in enumerate(sample.step_labels()):
            ref = rasterize_labels(grid, boxes, sample.points[t][:, :3], ignore_points=ignore)
            np.testing.assert_array_equal(batch.labels.known[b * 3 + i].numpy(), ref.known)
            np.testing.assert_array_equal(batch.labels.velocity[b * 3 + i].numpy(), ref.velocity)
    # Consecutive sweeps' labels differ (the car moved): not one sweep's labels copied.
    assert not np.array_equal(batch.labels.known[0].numpy(), batch.labels.known[2].numpy())
    # Mixing label counts in one batch is refused.
    with pytest.raises(ValueError, match="labelled"):
        make_batch([s, cache.sample(10, 5)], grid)
    # Windows need every labelled sweep to have labels.
    assert len(TrainingSet([cache], 5, label_sweeps=4)) == len(cache.sequence_ends(5))


def test_unlabelled_sweeps_are_no_loss_windows() -> None:
    """sequence_ends with label_sweeps=k drops windows whose last k sweeps are not all labelled."""
    from workbench.train.dataset import LogCache

    cache = LogCache.__new__(LogCache)
    cache.t_ns = np.arange(10) * PERIOD_NS
    cache.labelled = np.ones(10, bool)
    cache.labelled[6] = False
    assert list(cache.sequence_ends(3)) == [2, 3, 4, 5, 7, 8, 9]
    assert list(cache.sequence_ends(3, label_sweeps=2)) == [2, 3, 4, 5, 8, 9]
    assert list(cache.sequence_ends(3, label_sweeps=3)) == [2, 3, 4, 5, 9]


def test_training_with_a_loss_on_several_sweeps(tiny_log, tmp_path) -> None:
    """loss_sweeps=3 trains (finite losses that fall on a fixed batch); a non-recurrent variant or
    loss_sweeps above num_sweeps is a config error."""
    from workbench.errors import ConfigError
    from workbench.model import Variant
    from workbench.train import TrainConfig, train

    cfg = TrainConfig(steps=30, batch_size=2, crop_m=8.0, lr=3e-3, fixed_batch=True,
                      checkpoint_every_steps=100, mover_crop_prob=1.0, seed=1, num_threads=1,
                      loss_sweeps=3, cache_dir=str(tmp_path / "cache"))
    r = train(cfg, [tiny_log], tmp_path / "run", model_config=_tiny_model(), progress=False)
    losses = [h["loss"] for h in r.history]
    assert all(np.isfinite(losses)) and np.mean(losses[-3:]) < 0.5 * np.mean(losses[:3])
    with pytest.raises(ConfigError, match="recurrent"):
        conv = dataclasses.replace(_tiny_model(), variant=Variant.CONV3D)
        train(TrainConfig(steps=1, batch_size=1, crop_m=8.0, loss_sweeps=2, num_threads=1),
              [tiny_log], tmp_path / "conv", model_config=conv, progress=False)
    with pytest.raises(ConfigError, match="loss_sweeps"):
        TrainConfig(num_sweeps=3, loss_sweeps=4)


def test_fine_tuning_starts_from_the_given_weights(tiny_log, tmp_path) -> None:
    """init_weights: a new run starts from that checkpoint (its first loss differs from a fresh
    run's on the same batch), keeps its config, trains on, and records where it came from."""
    import torch

    from workbench.model import load_checkpoint
    from workbench.train import TrainConfig, train

    kw = dict(batch_size=1, crop_m=8.0, checkpoint_every_steps=100, seed=4, num_threads=1,
              cache_dir=str(tmp_path / "cache"))
    base = train(TrainConfig(steps=3, **kw), [tiny_log], tmp_path / "base",
                 model_config=_tiny_model(), progress=False)
    tuned = train(TrainConfig(steps=2, **kw), [tiny_log], tmp_path / "tuned",
                  init_weights=base.final_checkpoint, progress=False)
    fresh = train(TrainConfig(steps=2, **kw), [tiny_log], tmp_path / "fresh",
                  model_config=_tiny_model(), progress=False)
    # Same sampling (seed, step), different starting weights: only the init explains the gap.
    assert tuned.history[0]["loss"] != pytest.approx(fresh.history[0]["loss"], rel=1e-3)
    model, meta = load_checkpoint(tuned.final_checkpoint)
    assert meta["init_weights"] == base.final_checkpoint.name
    assert model.config == load_checkpoint(base.final_checkpoint)[0].config
    start, _ = load_checkpoint(base.final_checkpoint)
    moved = any(not torch.equal(a, b) for a, b in zip(model.state_dict().values(),
                                                      start.state_dict().values()))
    assert moved  # and it trained from there


def test_label_classes_choose_which_boxes_are_labels(tiny_log, tmp_path) -> None:
    """`label_classes` with the dog: its boxes become labels (and its points are no longer
    ignored); an empty or repeated class list is refused; the CLI option reaches the run."""
    from typer.testing import CliRunner

    from workbench.cli import app
    from workbench.errors import ConfigError
    from workbench.train import TrainConfig
    from workbench.train.dataset import CacheSpec, LogCache, cache_log

    c = LogCache(cache_log(tiny_log, tmp_path, CacheSpec(max_radius_m=30.0,
                                                         label_classes=("car", "dog"))))
    speeds = sorted(np.hypot(*c.boxes(6).velocity.T))
    np.testing.assert_allclose(speeds, [1.5, 4.0], rtol=1e-6)
    for bad in ((), ("car", "car"), ("car", "")):
        with pytest.raises(ConfigError, match="label_classes"):
            TrainConfig(label_classes=bad)
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", str(tiny_log), "--out", str(out), "--steps", "1",
                                 "--batch", "1", "--sweeps", "3", "--crop-m", "8", "--quiet",
                                 "--label-classes", "car, dog"])
    assert r.exit_code == 0, r.output
    assert json.loads((out / "train_config.json").read_text())["label_classes"] == ["car", "dog"]
