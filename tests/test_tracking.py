"""Kalman tracking in the world frame from a moving ego, with Hungarian assignment."""

from __future__ import annotations

import numpy as np
import pytest

from readers.groundtruth import Box
from readers.transforms import from_xyz_yaw, invert
from workbench.errors import ConfigError, DecodeError
from workbench.frame import MotionObject
from workbench.objects.tracking import Detection, Tracker, TrackerConfig, track_boxes

DT_NS = 100_000_000  # 10 Hz
SIZE = np.array([4.5, 1.9, 1.6])


def _ego_pose(k: int) -> np.ndarray:
    """world_from_sensor of a car driving at 8 m/s on a left turn of 0.15 rad/s."""
    t = k * DT_NS * 1e-9
    yaw = 0.15 * t
    r = 8.0 / 0.15
    return from_xyz_yaw(r * np.sin(yaw), r * (1 - np.cos(yaw)), 1.8, yaw)


def _observe(pose: np.ndarray, xy_world: np.ndarray, v_world=None, rng=None, noise_m=0.0):
    """A detection of a world point (and optional world velocity) in the sensor frame `pose`."""
    sensor_from_world = invert(pose)
    p = sensor_from_world @ np.array([xy_world[0], xy_world[1], 0.0, 1.0])
    if rng is not None:
        p[:2] += rng.normal(0.0, noise_m, 2)
    v = None if v_world is None else (sensor_from_world[:3, :3] @ [v_world[0], v_world[1], 0.0])[:2]
    return Detection(p[:3], SIZE, 0.0, v)


def _true_sensor_velocity(pose: np.ndarray, v_world) -> np.ndarray:
    return (pose[:3, :3].T @ np.array([v_world[0], v_world[1], 0.0]))[:2]


def test_velocity_error_from_a_turning_ego_is_small():
    """CV targets seen with 0.2 m noise from a turning ego: velocity RMS < 0.3 m/s after 2 s.

    With the default 1.5 m/s^2 process noise, the steady-state filter's velocity error on a truly
    constant-velocity target at 10 Hz and 0.2 m noise is 0.24 m/s RMS (2D, from the discrete
    Lyapunov equation of the steady-state gain); 0.3 m/s leaves room for the sample's spread.
    """
    rng = np.random.default_rng(1)
    starts = np.array([[20.0, 5.0], [10.0, -8.0], [30.0, 20.0]])
    vels = np.array([[10.0, 0.0], [-3.0, 4.0], [0.0, -1.5]])
    tracker = Tracker()
    errors = []
    for k in range(80):
        pose = _ego_pose(k)
        t = k * DT_NS * 1e-9
        dets = [_observe(pose, s + v * t, rng=rng, noise_m=0.2) for s, v in zip(starts, vels)]
        tracks = tracker.update(k * DT_NS, dets, pose)
        if k >= 20:
            assert len(tracks) == 3
            for tr in tracks:
                truth = _true_sensor_velocity(pose, vels[tr.detection_index])
                errors.append(tr.velocity_mps - truth)
    rms = np.sqrt(np.mean(np.sum(np.square(errors), axis=1)))
    assert rms < 0.3


def test_parked_object_has_zero_velocity_over_ground():
    """A parked car seen from the moving, turning ego is tracked at ~0 m/s, not at minus the ego's speed."""
    rng = np.random.default_rng(2)
    tracker = Tracker()
    for k in range(40):
        pose = _ego_pose(k)
        (track,) = tracker.update(k * DT_NS, [_observe(pose, np.array([15.0, 6.0]), rng=rng, noise_m=0.05)], pose)
    assert track.speed_mps < 0.2


def test_tracks_come_back_in_the_current_sensor_frame():
    """Position and measured velocity: the first track equals its detection in sensor axes."""
    pose = _ego_pose(7)
    det = _observe(pose, np.array([12.0, -3.0]), v_world=np.array([2.0, 1.0]))
    (track,) = Tracker().update(0, [det], pose)
    np.testing.assert_allclose(track.center_m, det.center_m, atol=1e-9)
    np.testing.assert_allclose(track.velocity_mps, det.velocity_mps, atol=1e-9)
    np.testing.assert_allclose(track.velocity_mps, _true_sensor_velocity(pose, [2.0, 1.0]), atol=1e-9)


def test_measured_velocity_converges_faster_than_position_only():
    """With velocity measurements (model objects) the velocity is right within a few frames."""
    rng = np.random.default_rng(3)
    v_world = np.array([5.0, -2.0])
    with_v, without_v = Tracker(), Tracker()
    for k in range(4):
        pose = _ego_pose(k)
        xy = np.array([10.0, 0.0]) + v_world * k * 0.1
        (a,) = with_v.update(k * DT_NS, [_observe(pose, xy, v_world, rng, 0.2)], pose)
        (b,) = without_v.update(k * DT_NS, [_observe(pose, xy, None, rng, 0.2)], pose)
    truth = _true_sensor_velocity(pose, v_world)
    assert np.linalg.norm(a.velocity_mps - truth) < 0.3
    assert np.linalg.norm(a.velocity_mps - truth) < np.linalg.norm(b.velocity_mps - truth)


def test_update_objects_returns_confirmed_model_objects_with_ids():
    """update_objects gives each frame's confirmed objects a stable track_id and keeps num_cells."""
    tracker = Tracker(TrackerConfig(min_hits=2))
    pose = np.eye(4)
    out = []
    for k in range(4):
        obj = MotionObject(np.array([5.0 + 0.5 * k, 0.0, 0.0]), SIZE, 0.0, np.array([5.0, 0.0]), num_cells=40)
        out.append(tracker.update_objects(k * DT_NS, [obj], pose))
    assert [len(o) for o in out] == [0, 1, 1, 1]
    assert {o[0].track_id for o in out[1:]} == {0} and out[3][0].num_cells == 40
    np.testing.assert_allclose(out[3][0].velocity_mps, [5.0, 0.0], atol=1e-6)


def test_ids_are_stable_through_a_short_miss():
    """A confirmed track missed for two frames (max_age 3) keeps its id when seen again."""
    tracker = Tracker(TrackerConfig(max_age=3))
    pose = np.eye(4)
    ids = []
    for k in range(12):
        xy = np.array([5.0 + 0.8 * k, 1.0])  # 8 m/s
        dets = [] if k in (6, 7) else [_observe(pose, xy)]
        tracks = tracker.update(k * DT_NS, dets, pose)
        assert len(tracks) == 1
        ids.append(tracks[0].track_id)
        if k in (6, 7):
            assert tracks[0].misses == k - 5 and tracks[0].detection_index == -1
    assert len(set(ids)) == 1


def test_birth_is_tentative_until_min_hits_and_death_after_max_age():
    """A new track is tentative for min_hits - 1 updates; it ends after max_age + 1 misses."""
    tracker = Tracker(TrackerConfig(min_hits=3, max_age=2))
    pose = np.eye(4)
    seen = [tracker.update(k * DT_NS, [_observe(pose, np.array([5.0, 0.0]))], pose) for k in range(3)]
    assert [t[0].confirmed for t in seen] == [False, False, True]
    alive = [len(tracker.update((3 + k) * DT_NS, [], pose)) for k in range(3)]
    assert alive == [1, 1, 0]


def test_tentative_track_dies_at_its_first_miss():
    """A single spurious detection leaves no track behind."""
    tracker = Tracker()
    pose = np.eye(4)
    assert len(tracker.update(0, [_observe(pose, np.array([5.0, 0.0]))], pose)) == 1
    assert tracker.update(DT_NS, [], pose) == []


def test_crossing_targets_keep_their_ids():
    """Two targets whose paths cross at the same instant keep their ids through the crossing."""
    rng = np.random.default_rng(4)
    tracker = Tracker()
    a0, av = np.array([0.0, -10.0]), np.array([5.0, 5.0])
    b0, bv = np.array([0.0, 10.0]), np.array([5.0, -5.0])  # both reach (10, 0) at t = 2 s
    id_of = {}
    for k in range(40):
        pose = _ego_pose(k)
        t = k * 0.1
        dets = [_observe(pose, a0 + av * t, rng=rng, noise_m=0.2), _observe(pose, b0 + bv * t, rng=rng, noise_m=0.2)]
        tracks = tracker.update(k * DT_NS, dets, pose)
        assert len(tracks) == 2
        if abs(k - 20) > 1:  # at the crossing both detections coincide: any assignment is right
            for tr in tracks:
                id_of.setdefault(tr.detection_index, set()).add(tr.track_id)
    assert len(id_of[0]) == 1 and len(id_of[1]) == 1 and id_of[0] != id_of[1]


def test_time_going_backwards_resets_the_tracker():
    """An update older than the previous one ends all tracks; new ids follow the old ones."""
    tracker = Tracker(TrackerConfig(min_hits=1))
    pose = np.eye(4)
    (first,) = tracker.update(10 * DT_NS, [_observe(pose, np.array([5.0, 0.0]))], pose)
    (second,) = tracker.update(5 * DT_NS, [_observe(pose, np.array([5.0, 0.0]))], pose)
    assert second.track_id == first.track_id + 1 and second.hits == 1


def test_bad_config_and_pose_are_rejected():
    """Invalid settings and a non-4x4 pose raise ConfigError."""
    with pytest.raises(ConfigError, match="pos_noise_m"):
        TrackerConfig(pos_noise_m=0.0)
    with pytest.raises(ConfigError, match="4x4"):
        Tracker().update(0, [], np.eye(3))


def test_non_finite_detection_is_rejected():
    """A detection with a NaN centre raises DecodeError naming the values."""
    bad = Detection(np.array([np.nan, 0.0, 0.0]), SIZE, 0.0)
    with pytest.raises(DecodeError, match="non-finite"):
        Tracker().update(0, [bad], np.eye(4))


def _detector_log(n_frames=50, seed=5):
    """Two cars seen by a noisy detector (0.2 m) from the turning ego; one missing detection."""
    rng = np.random.default_rng(seed)
    cars = [(np.array([15.0, 3.0]), np.array([6.0, 1.0])), (np.array([25.0, -6.0]), np.array([-4.0, 0.0]))]
    frames, truth = [], []
    for k in range(n_frames):
        pose = _ego_pose(k)
        boxes, vs = [], []
        for n, (p0, v) in enumerate(cars):
            if n == 1 and k == 20:
                continue
            d = _observe(pose, p0 + v * k * 0.1, rng=rng, noise_m=0.2)
            boxes.append(Box(id=100 + n, cls="car", center=d.center_m, size=SIZE, yaw=0.0, score=0.9))
            vs.append(_true_sensor_velocity(pose, v))
        frames.append((k * DT_NS, pose, boxes))
        truth.append(vs)
    return frames, truth


def _velocity_rms(out, truth, first_frame=0):
    errors = [box.velocity[:2] - v for boxes, vs in list(zip(out, truth))[first_frame:] for box, v in zip(boxes, vs)]
    return float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))


def test_track_boxes_gives_detector_boxes_velocities():
    """track_boxes returns each frame's boxes with track ids and (vx, vy, 0) close to the truth."""
    frames, truth = _detector_log()
    out = track_boxes(frames)
    assert [len(b) for b in out] == [len(f[2]) for f in frames]
    for boxes in out:
        for box in boxes:
            assert box.velocity.shape == (3,) and box.velocity[2] == 0.0
            assert box.cls == "car" and box.score == 0.9
    assert len({b.id for boxes in out for b in boxes}) == 2
    # Smoothed over every frame, the first ones included: well under the forward filter's
    # steady-state 0.24 m/s (see test_velocity_error_from_a_turning_ego_is_small).
    assert _velocity_rms(out, truth) < 0.2


def test_smoothing_beats_the_forward_filter():
    """The RTS-smoothed velocities are better than the forward filter's, most of all at a track's start."""
    frames, truth = _detector_log()
    every = dict(max_velocity_std_mps=np.inf)  # compare on every box, uncertain ones included
    smoothed, filtered = track_boxes(frames, **every), track_boxes(frames, smooth=False, **every)
    assert _velocity_rms(filtered, truth, first_frame=20) < 0.3
    assert _velocity_rms(smoothed, truth) < 0.5 * _velocity_rms(filtered, truth)


def test_track_boxes_drops_unconfirmed_boxes_or_keeps_them_without_velocity():
    """A one-frame false positive is dropped by default and kept with velocity None on request."""
    frames, _ = _detector_log(n_frames=10)
    ghost = Box(id=7, cls="car", center=np.array([-20.0, 20.0, 0.0]), size=SIZE, yaw=0.0)
    frames[4] = (frames[4][0], frames[4][1], frames[4][2] + [ghost])
    assert len(track_boxes(frames)[4]) == 2
    kept = track_boxes(frames, keep_unknown=True)[4]
    assert len(kept) == 3 and kept[2].velocity is None
    np.testing.assert_allclose(kept[2].center, ghost.center)


def test_track_boxes_leaves_short_tracks_without_velocity():
    """A car seen for only 4 frames is confirmed, but its velocity is too uncertain to label."""
    pose = np.eye(4)
    frames = [(k * DT_NS, pose, [Box(0, "car", np.array([10.0 + 0.5 * k, 0.0, 0.0]), SIZE, 0.0)])
              for k in range(4)]
    assert track_boxes(frames) == [[], [], [], []]
    kept = track_boxes(frames, keep_unknown=True)
    assert [len(b) for b in kept] == [1, 1, 1, 1] and all(b[0].velocity is None for b in kept)
    long = track_boxes(frames + [(k * DT_NS, pose, [Box(0, "car", np.array([10.0 + 0.5 * k, 0.0, 0.0]), SIZE, 0.0)])
                                 for k in range(4, 30)])
    assert all(len(b) == 1 for b in long)
    np.testing.assert_allclose(long[0][0].velocity, [5.0, 0.0, 0.0], atol=0.05)


def test_track_boxes_undoes_heading_flips():
    """A detection whose yaw flipped by pi comes back with the track's heading."""
    pose = _ego_pose(3)
    frames = []
    for k in range(20):
        yaw = np.pi / 2 + (np.pi if k == 10 else 0.0)  # driving towards +y in sensor axes
        frames.append((k * DT_NS, pose, [Box(0, "car", np.array([10.0, 0.6 * k, 0.0]), SIZE, yaw)]))
    yaws = np.array([b[0].yaw for b in track_boxes(frames)])
    np.testing.assert_allclose(np.cos(yaws - np.pi / 2), 1.0, atol=1e-9)


def _read_gt(path):
    """{t_ns: world_from_sensor}, {t_ns: detections}, {t_ns: true boxes} of a simulated log."""
    from readers import open_log
    from readers.groundtruth import BOXES_TOPIC, DETECTIONS_TOPIC, boxes_from_json
    from readers.mcap_io import McapSource

    poses = {s.t_ns: s.world_from_sensor for s in open_log(path).sweeps()}
    by_topic = {DETECTIONS_TOPIC: {}, BOXES_TOPIC: {}}
    for _, channel, message in McapSource(path).iter_messages(list(by_topic)):
        t_ns, _, boxes = boxes_from_json(message.data)
        by_topic[channel.topic][t_ns] = boxes
    return poses, by_topic[DETECTIONS_TOPIC], by_topic[BOXES_TOPIC]


def test_track_boxes_on_a_simulated_log(tmp_path):
    """Tracking a simulated log's /gt/detections recovers the true /gt/boxes velocities.

    The simulated detector has 0.1 m + 0.003 m/m position noise (~0.25 m at 50 m), misses 10 % of
    objects and heading-flips some; its cars brake at up to ~4 m/s^2, which a constant-velocity
    model lags. Compared inside the default 80 m x 80 m label grid (what training uses), 8 s demo
    logs (seeds 3 and 4) measured 0.29 / 0.24 m/s RMS on movers, 0.15 / 0.11 m/s on parked cars
    and pedestrians standing still, 0.09 m/s median; the bounds leave room for that spread.
    """
    sim = pytest.importorskip("workbench.sim", reason="the simulator (workbench/sim/) is not importable")
    if not hasattr(sim, "simulate_log"):
        pytest.skip("workbench.sim has no simulate_log")
    path = tmp_path / "sim.mcap"
    sim.simulate_log(sim.preset_config("demo", seed=3, duration_s=8.0,
                                       sensor=sim.sensor_preset("vlp32c", columns=360)), path)
    poses, dets, gts = _read_gt(path)
    ts = sorted(poses)
    out = track_boxes([(t, poses[t], dets.get(t, [])) for t in ts])

    errors, speeds, gt_of_track = [], [], {}
    for t, boxes in zip(ts, out):
        gt = [b for b in gts[t] if b.cls in ("car", "parked_car", "pedestrian")]
        centres = np.array([g.center[:2] for g in gt]).reshape(-1, 2)
        for box in boxes:
            if np.abs(box.center[:2]).max() >= 40.0:  # outside the default label grid
                continue
            dist = np.hypot(*(centres - box.center[:2]).T)
            i = int(np.argmin(dist))
            assert dist[i] < 1.5, "a confirmed track with a velocity is a real object"
            errors.append(np.linalg.norm(box.velocity[:2] - gt[i].velocity[:2]))
            speeds.append(np.hypot(*gt[i].velocity[:2]))
            gt_of_track.setdefault(box.id, []).append(gt[i].id)
    errors, speeds = np.array(errors), np.array(speeds)
    moving = speeds > 0.5
    assert moving.sum() > 100 and (~moving).sum() > 100
    assert np.sqrt(np.mean(errors[moving] ** 2)) < 0.45
    assert np.sqrt(np.mean(errors[~moving] ** 2)) < 0.3
    assert np.median(errors) < 0.15
    # Nearly every in-grid detection of a real object gets a velocity (the rest: short tracks).
    n_real = 0
    for t in ts:
        centres = np.array([g.center[:2] for g in gts[t]]).reshape(-1, 2)
        for d in dets.get(t, []):
            if np.abs(d.center[:2]).max() < 40.0 and np.hypot(*(centres - d.center[:2]).T).min() < 1.5:
                n_real += 1
    assert len(errors) > 0.9 * n_real
    # Each track follows one object (a swap would mix ground-truth ids).
    pure = sum(max(np.bincount(ids)) for ids in gt_of_track.values()) / len(errors)
    assert pure > 0.97
