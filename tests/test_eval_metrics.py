"""Eval metrics on hand-made points, each expected number worked out by hand in the test."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.metrics import average_precision_score

from readers.groundtruth import CLASSES
from workbench.errors import InputError
from workbench.eval.metrics import (FlowStats, MetricsConfig, class_group, estimate_road,
                                    point_flow, region_mask)

CAR, PED, DOG = CLASSES.index("car"), CLASSES.index("pedestrian"), CLASSES.index("dog")


def _stats(pred_v, gt_v, cls=None, inst=None, config=MetricsConfig()) -> FlowStats:
    """Velocities in m/s (pred (N, 2), gt (N, 3)); classes default to car, instances to 1."""
    n = len(gt_v)
    s = FlowStats(config)
    s.add(point_flow(np.asarray(pred_v, float), config.period_s),
          point_flow(np.asarray(gt_v, float), config.period_s),
          np.full(n, CAR) if cls is None else np.asarray(cls),
          np.ones(n, int) if inst is None else np.asarray(inst))
    return s


def test_flow_is_velocity_times_period_with_zero_z_for_2d_predictions():
    """(1, 2) m/s over 0.1 s is (0.1, 0.2, 0) m."""
    np.testing.assert_allclose(point_flow(np.array([[1.0, 2.0]]), 0.1), [[0.1, 0.2, 0.0]])


def test_epe_is_the_mean_3d_endpoint_error():
    """Errors 0.1 (1 m/s too fast), 0.5 (missed 3-4-0 m/s) and 0.1 (missed vz 1 m/s): mean 0.7/3."""
    s = _stats([[1, 0], [0, 0], [0, 0]], [[0, 0, 0], [3, 4, 0], [0, 0, 1]])
    assert s.epe() == pytest.approx(0.7 / 3)


def test_epe_dynamic_counts_only_points_whose_flow_exceeds_8cm():
    """gt 0.05 m and 0.079 m (static), 0.1 m (dynamic): EPE-dyn is the last one's."""
    s = _stats([[0, 0], [0, 0], [2, 0]], [[0.5, 0, 0], [0.79, 0, 0], [1.0, 0, 0]])
    assert s.epe_dynamic() == pytest.approx(0.1)  # |0.2 - 0.1|
    assert s.epe_static() == pytest.approx((0.05 + 0.079) / 2)


def test_ap_ranks_points_by_predicted_speed():
    """Speeds 4, 3, 2, 1 m/s on dynamic, static, dynamic, static points: AP = 0.5*1 + 0.5*2/3."""
    s = _stats([[4, 0], [3, 0], [2, 0], [1, 0]], [[2, 0, 0], [0, 0, 0], [2, 0, 0], [0, 0, 0]])
    assert s.average_precision() == pytest.approx(0.5 + 0.5 * 2 / 3)


def test_ap_matches_sklearn_with_ties():
    """Random float16-representable speeds with many ties give sklearn's AP exactly."""
    rng = np.random.default_rng(3)
    speed = rng.integers(0, 20, 500) / 4.0  # quarter m/s: exact in float16, with ties
    dyn = rng.random(500) < 0.3
    gt = np.c_[np.where(dyn, 2.0, 0.0), np.zeros((500, 2))]
    s = _stats(np.c_[speed * 10, np.zeros(500)], gt)  # x10: flow = speed * 10 * 0.1 = speed
    assert s.average_precision() == pytest.approx(average_precision_score(dyn, speed), abs=1e-12)


def test_ap_is_nan_without_dynamic_points():
    """No dynamic point, no AP."""
    assert np.isnan(_stats([[1, 0]], [[0, 0, 0]]).average_precision())


def test_threeway_is_the_mean_of_fg_dynamic_fg_static_and_bg_static():
    """FD 0.3, FS 0.1, BS 0.2 (a moving background point is in none): threeway 0.2."""
    pred = [[0, 0], [1, 0], [2, 0], [0, 0]]
    gt = [[3, 0, 0], [0, 0, 0], [0, 0, 0], [5, 0, 0]]
    s = _stats(pred, gt, cls=[CAR, CAR, 0, 0], inst=[4, 4, -1, -1])
    tw = s.threeway()
    assert (tw["fg_dynamic"], tw["fg_static"], tw["bg_static"]) == pytest.approx((0.3, 0.1, 0.2))
    assert tw["threeway"] == pytest.approx(0.2)


def test_threeway_dynamic_starts_at_half_a_metre_per_second():
    """A foreground point at exactly 0.5 m/s is foreground-dynamic; at 0.4 m/s foreground-static."""
    s = _stats([[0, 0], [0, 0]], [[0.5, 0, 0], [0.4, 0, 0]], inst=[1, 1])
    tw = s.threeway()
    assert tw["fg_dynamic"] == pytest.approx(0.05) and tw["fg_static"] == pytest.approx(0.04)


def test_dynamic_normalized_epe_averages_buckets_then_classes():
    """Car: bucket [0.8, 1.2) has EPEs 0.1, 0.05 over flows 0.1, 0.1 -> 0.75; bucket [4.8, 5.2)
    EPE 0.1 over 0.5 -> 0.2; car = 0.475. Pedestrian at 2 m/s missed -> 1.0. Mean 0.7375. The
    static car point (bucket 0) and the static background are not in it."""
    pred = [[0, 0], [1.5, 0], [4, 0], [0, 0], [0.3, 0], [0, 0]]
    gt = [[1, 0, 0], [1, 0, 0], [5, 0, 0], [2, 0, 0], [0, 0, 0], [0, 0, 0]]
    cls = [CAR, CAR, CAR, PED, CAR, 0]
    s = _stats(pred, gt, cls=cls, inst=[1, 1, 1, 2, 1, -1])
    per = s.class_dynamic_normalized()
    assert per[CAR] == pytest.approx(0.475) and per[PED] == pytest.approx(1.0)
    assert np.isnan(per[0])
    assert s.dynamic_normalized_epe() == pytest.approx(0.7375)
    # static-bucket EPE: car 0.03, background 0: mean 0.015
    assert s.static_normalized_epe() == pytest.approx(0.015)


def test_speeds_beyond_20mps_share_the_last_bucket():
    """30 and 40 m/s land in one overflow bucket: (0.3 + 0.4) / (3 + 4) = 0.1 normalised."""
    cfg = MetricsConfig()
    s = _stats([[27, 0], [36, 0]], [[30, 0, 0], [40, 0, 0]], config=cfg)
    _, norm = s.bucket_errors()
    assert cfg.num_buckets == 51
    assert norm[CAR, -1] == pytest.approx(0.1)
    assert np.isfinite(norm[CAR]).sum() == 1


def test_unseen_classes_are_reported_on_their_own():
    """A dog (never labelled) is 'unseen', cars 'seen'; the groups pool their own points only."""
    s = _stats([[0, 0], [0, 0]], [[2, 0, 0], [1, 0, 0]], cls=[CAR, DOG], inst=[1, 2])
    groups = s.per_group()
    assert class_group("dog") == "unseen" and class_group("car") == "seen"
    assert groups["seen"]["epe_dynamic"] == pytest.approx(0.2)
    assert groups["unseen"]["epe_dynamic"] == pytest.approx(0.1)
    assert groups["unseen"]["classes"] == ["dog"]
    assert s.per_class()["dog"]["group"] == "unseen"


def test_region_is_the_open_box_in_front_of_the_sensor():
    """x in (0, 40), y in (-40, 40): the edges are out."""
    xy = np.array([[0.0, 0.0], [40.0, 0.0], [20.0, -40.0], [20.0, 39.9], [0.1, 0.0], [-5.0, 0.0]])
    assert region_mask(xy, MetricsConfig()).tolist() == [False, False, False, True, True, False]


def test_merge_equals_one_accumulator_over_both_sweeps():
    """Two sweeps added to two accumulators then merged give the same numbers as one."""
    a = _stats([[1, 0], [0, 0]], [[2, 0, 0], [0, 0, 0]])
    b = _stats([[3, 0]], [[1, 0, 0]])
    both = _stats([[1, 0], [0, 0], [3, 0]], [[2, 0, 0], [0, 0, 0], [1, 0, 0]])
    a.merge(b)
    assert json.dumps(a.summary()) == json.dumps(both.summary())  # NaN-safe comparison


def test_class_ids_outside_classes_are_rejected():
    """A class id past the table is an InputError naming the range."""
    with pytest.raises(InputError, match="class_id"):
        _stats([[0, 0]], [[0, 0, 0]], cls=[len(CLASSES)])


def test_road_is_estimated_from_a_min_z_height_map():
    """Ground at z = -1.7 with a 1.5 m box on it: ground points and one 5 cm above are road; the
    box (even its cells that saw no ground) is not."""
    gx, gy = np.meshgrid(np.arange(0, 10, 0.25), np.arange(-5, 5, 0.25))
    ground = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -1.7)]
    ground = ground[~((np.abs(ground[:, 0] - 5) < 1) & (np.abs(ground[:, 1]) < 0.5))]  # occluded
    bx, by = np.meshgrid(np.arange(4.1, 6.0, 0.2), np.arange(-0.4, 0.5, 0.2))
    box = np.c_[bx.ravel(), by.ravel(), np.full(bx.size, -0.2)]
    near = np.array([[2.0, 2.0, -1.65]])
    road = estimate_road(np.r_[ground, box, near], 0.1)
    assert road[:len(ground)].all()
    assert not road[len(ground):len(ground) + len(box)].any()
    assert road[-1]
