"""Long-vehicle augmentation (`workbench.train.stretch`): the enlarged object is the same rigid
body in every sweep, its labels are the enlarged boxes, and nothing else moves."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.errors import ConfigError
from workbench.labels import LabelBoxes
from workbench.train.augment import SequenceSample
from workbench.train.stretch import StretchConfig, stretch_vehicles

DT_S = 0.1
V = np.array([8.0, 0.0])  # the car's velocity, sensor axes (the sensor stands still)
SIZE = np.array([4.4, 1.8, 1.5])
YAW = 0.3
FIXED = StretchConfig(prob=1.0, length_m=(10.0, 10.0), width_m=(2.4, 2.4), height_m=(3.0, 3.0))


def _local_to_sensor(local, centre, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(local)
    out[:, 0] = local[:, 0] * c - local[:, 1] * s + centre[0]
    out[:, 1] = local[:, 0] * s + local[:, 1] * c + centre[1]
    out[:, 2] = local[:, 2] + centre[2]
    return out


def _scene(T=3, with_ignore=True):
    """A static sensor, a ground grid, two poles and one car moving along its heading with the
    same body points (box frame) in every sweep. Box centre z = -1.05: bottom on the road (-1.8)."""
    rng = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.arange(-5, 25, 0.5), np.arange(-10, 10, 0.5))
    ground = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.8)], 1)
    heading = np.array([np.cos(YAW), np.sin(YAW), 0.0])
    start = np.array([8.0, 1.0, -1.05])
    # A pole 3.5 m ahead of the car's centre at the last sweep: inside the 10 m body, not the 4.4 m one.
    pole_in = np.stack([np.full(12, 0), np.full(12, 0), np.linspace(-0.5, 2.0, 12)], 1) \
        + start + heading * (np.linalg.norm(V) * (T - 1) * DT_S + 3.5) * [1, 1, 0]
    pole_out = pole_in + [0.0, 6.0, 0.0]
    u = rng.uniform(-0.5, 0.5, (400, 3)) * SIZE
    face = rng.integers(0, 3, 400)
    u[face == 0, 0] = np.sign(u[face == 0, 0]) * SIZE[0] / 2
    u[face == 1, 1] = np.sign(u[face == 1, 1]) * SIZE[1] / 2
    u[face == 2, 2] = SIZE[2] / 2
    body = u
    points, boxes = [], []
    speed = np.linalg.norm(V)
    for t in range(T):
        centre = start + heading * speed * t * DT_S * [1, 1, 0]
        car = _local_to_sensor(body, centre, YAW)
        xyz = np.concatenate([ground, pole_in, pole_out, car]).astype(np.float32)
        points.append(np.concatenate([xyz, np.full((len(xyz), 1), 0.25, np.float32)], 1))
        v = heading[:2] * speed
        boxes.append(LabelBoxes(center=centre[None], size=SIZE[None].copy(), yaw=np.array([YAW]),
                                velocity=v[None], yaw_rate=np.zeros(1)))
    n_static = len(ground) + 2 * len(pole_in)
    ignore = tuple(np.arange(len(p)) % 7 == 0 for p in points) if with_ignore else (None,) * T
    sample = SequenceSample(tuple(points), np.tile(np.eye(4), (T, 1, 1)), boxes[-1],
                            ignore_points=ignore[-1], earlier_boxes=tuple(boxes[1:-1]),
                            earlier_ignore=ignore[1:-1])
    return sample, boxes, [np.array([7])] * T, n_static, len(ground), len(pole_in)


def _in_box_frame(p, box, j=0):
    d = p[:, :3] - box.center[j]
    c, s = np.cos(box.yaw[j]), np.sin(box.yaw[j])
    return np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], 1)


def test_the_enlarged_car_has_the_drawn_size_in_every_labelled_sweep():
    sample, boxes, ids, *_ = _scene()
    out = stretch_vehicles(sample, boxes, ids, np.random.default_rng(0), FIXED)
    for before, after in zip((*sample.earlier_boxes, sample.boxes), (*out.earlier_boxes, out.boxes)):
        np.testing.assert_allclose(after.size, [[10.0, 2.4, 3.0]])
        # Re-centred along the length and width; the bottom stays on the road.
        np.testing.assert_allclose(after.center[:, :2], before.center[:, :2])
        np.testing.assert_allclose(after.center[:, 2] - after.size[:, 2] / 2,
                                   before.center[:, 2] - before.size[:, 2] / 2)
        np.testing.assert_array_equal(after.velocity, before.velocity)
        np.testing.assert_array_equal(after.yaw, before.yaw)
    local = _in_box_frame(out.points[-1], out.boxes)
    body = (np.abs(local[:, :2]) <= [5.2, 1.4]).all(1) & (local[:, 2] > -1.35)
    assert np.ptp(local[body, 0]) > 9.5 and np.ptp(local[body, 1]) > 2.3
    assert np.ptp(local[body, 2]) > 2.7  # from 0.15 m above the road (kept out) to the 3 m roof


def test_the_enlarged_car_is_one_rigid_body_moving_with_its_box():
    """The same body points in every sweep give the same enlarged body: sweep t+1's object points
    are sweep t's moved by the box velocity (row for row, new rows included)."""
    sample, boxes, ids, n_static, *_ = _scene()
    out = stretch_vehicles(sample, boxes, ids, np.random.default_rng(0), FIXED)
    v = np.array([*out.boxes.velocity[0], 0.0])
    n_body = len(sample.points[0]) - n_static
    objs = []
    for t in range(3):
        centre = boxes[t].center[0] + [0.0, 0.0, 0.75]  # the enlarged box of sweep t
        local = _in_box_frame(out.points[t], LabelBoxes(
            center=centre[None], size=np.array([[10.0, 2.4, 3.0]]), yaw=boxes[t].yaw,
            velocity=boxes[t].velocity, yaw_rate=boxes[t].yaw_rate))
        objs.append(out.points[t][(np.abs(local) <= [5.2, 1.4, 1.7]).all(1) & (local[:, 2] > -1.35)])
    for t in range(2):
        a, b = objs[t][:, :3], objs[t + 1][:, :3]
        assert len(a) == len(b) > 2 * n_body  # the body grew, alike in both sweeps
        np.testing.assert_allclose(b - v * DT_S, a, atol=1e-4)


def test_nothing_else_moves_and_what_the_new_body_covers_is_dropped():
    """Ground rows and the pole outside keep their values and order; the pole inside the 10 m
    body is dropped; the ignore flags follow their rows, and the new rows are not ignored."""
    sample, boxes, ids, n_static, n_ground, n_pole = _scene()
    out = stretch_vehicles(sample, boxes, ids, np.random.default_rng(0), FIXED)
    for t in range(3):
        before, after = sample.points[t], out.points[t]
        np.testing.assert_array_equal(after[:n_ground], before[:n_ground])
    last, before = out.points[-1], sample.points[-1]
    pole_in = before[n_ground:n_ground + n_pole]
    pole_out = before[n_ground + n_pole:n_static]
    assert not any((last[:, :3] == p[:3]).all(1).any() for p in pole_in)
    np.testing.assert_array_equal(last[n_ground:n_ground + n_pole], pole_out)
    for ign, pts, src_ign in zip((*out.earlier_ignore, out.ignore_points), out.points[1:],
                                 (*sample.earlier_ignore, sample.ignore_points)):
        assert ign.shape == (len(pts),)
        np.testing.assert_array_equal(ign[:n_ground], src_ign[:n_ground])
        n_new = len(pts) - len(src_ign) + n_pole
        assert n_new > 0 and not ign[-n_new:].any()


def test_features_of_new_points_are_copied_from_the_points_they_repeat():
    sample, boxes, ids, *_ = _scene()
    out = stretch_vehicles(sample, boxes, ids, np.random.default_rng(0), FIXED)
    assert np.unique(out.points[-1][:, 3]).tolist() == [np.float32(0.25)]


def test_off_static_and_intermittent_boxes_are_left_alone():
    sample, boxes, ids, *_ = _scene()
    assert stretch_vehicles(sample, boxes, ids, np.random.default_rng(0),
                            StretchConfig(prob=0.0)) is sample
    slow = [LabelBoxes(b.center, b.size, b.yaw, b.velocity * 0.05, b.yaw_rate) for b in boxes]
    assert stretch_vehicles(sample, slow, ids, np.random.default_rng(0), FIXED) is sample
    gone = [ids[0], np.array([8]), ids[2]]  # the track is missing from one sweep
    assert stretch_vehicles(sample, boxes, gone, np.random.default_rng(0), FIXED) is sample


@pytest.mark.parametrize("bad", [dict(prob=1.5), dict(length_m=(8.0, 6.0)), dict(slice_m=0.0)])
def test_bad_stretch_settings_are_config_errors(bad):
    with pytest.raises(ConfigError):
        StretchConfig(**bad)


def test_training_with_stretched_vehicles_runs_and_labels_the_larger_boxes(tmp_path):
    """A tiny training run with every moving car stretched (a real cached log), and its batch:
    the known-velocity cells of the car grow with its box."""
    from tests.test_train import _tiny_model, _write_log
    from workbench.train import TrainConfig, train
    from workbench.train.dataset import TrainingSet, CacheSpec, LogCache, cache_log
    from workbench.train.loop import _batch

    log = tmp_path / "tiny.mcap"
    _write_log(log)
    kw = dict(steps=2, batch_size=1, crop_m=8.0, num_threads=1, mover_crop_prob=1.0,
              rotation_max_rad=0.0, scale_min=1.0, scale_max=1.0)
    r = train(TrainConfig(stretch_prob=1.0, **kw), [log], tmp_path / "run",
              model_config=_tiny_model(), progress=False)
    assert r.steps == 2 and np.isfinite(r.last_loss)
    with pytest.raises(ConfigError):
        TrainConfig(stretch_prob=-0.1)
    with pytest.raises(ConfigError):
        TrainConfig(background_velocity_weight=-1.0)

    data = TrainingSet([LogCache(cache_log(log, tmp_path / "c", CacheSpec(max_radius_m=30.0)))], 5)
    grid = _tiny_model().grid
    plain = _batch(data, grid, TrainConfig(**kw), step=1)
    longer = _batch(data, grid, TrainConfig(stretch_prob=1.0, **kw), step=1)
    assert longer.labels.known.sum() > plain.labels.known.sum() > 0  # (the 8 m crop cuts the body)
