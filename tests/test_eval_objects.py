"""Object and track metrics (`workbench.eval.objects`) on hand-made sweeps with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workbench.errors import ConfigError
from workbench.eval.objects import ObjectMetricsConfig, ObjectStats, SweepObjects, TruthBox


def mover(oid, x, y, v=(5.0, 0.0), points=50, cls="car", in_region=True):
    return TruthBox(oid, cls, (x, y), v, points, in_region)


def published(*objs):
    """(x, y, vx, vy, track id) tuples -> SweepObjects."""
    a = np.array(objs, np.float64).reshape(-1, 5)
    return SweepObjects(a[:, :2], a[:, 2:4], a[:, 4].astype(np.int64))


def test_perfect_tracks_score_one():
    s = ObjectStats()
    for k in range(3):
        s.add([mover(1, 10 + k * 0.5, 2), mover(2, 20, -3, (0.0, 1.5), cls="pedestrian")],
              published((10 + k * 0.5, 2, 5, 0, 7), (20, -3, 0, 1.5, 9)))
    o = s.summary()
    assert (o["tp"], o["fn"], o["fp"], o["id_switches"]) == (6, 0, 0, 0)
    assert o["precision"] == o["recall"] == o["mota"] == 1.0
    assert o["tracks_per_object"] == 1.0 and o["mostly_tracked"] == 1.0 and o["mostly_lost"] == 0.0
    assert o["center_error_m"] == 0.0 and o["velocity_error_mps"] == 0.0
    assert o["objects"] == 2 and o["per_class"]["pedestrian"]["recall"] == 1.0


def test_errors_of_a_hit_are_centre_distance_and_velocity_difference():
    s = ObjectStats()
    s.add([mover(1, 10, 0, (3.0, 4.0))], published((11.2, 0.9, 0.0, 0.0, 1)))
    o = s.summary()
    assert o["tp"] == 1
    assert o["center_error_m"] == pytest.approx(1.5)  # hypot(1.2, 0.9)
    assert o["velocity_error_mps"] == pytest.approx(5.0)


def test_an_object_beyond_the_gate_is_a_miss_and_a_false_positive():
    s = ObjectStats(ObjectMetricsConfig(match_distance_m=2.0))
    s.add([mover(1, 10, 0)], published((12.5, 0, 5, 0, 1)))
    o = s.summary()
    assert (o["tp"], o["fn"], o["fp"]) == (0, 1, 1)
    assert o["mota"] == pytest.approx(1 - 2 / 1)
    assert math.isnan(o["center_error_m"]) and math.isnan(o["tracks_per_object"])


def test_a_new_track_on_the_same_mover_is_an_identity_switch():
    s = ObjectStats()
    s.add([mover(1, 10, 0)], published((10, 0, 5, 0, 1)))
    s.add([mover(1, 10.5, 0)], published((10.5, 0, 5, 0, 1)))
    s.add([mover(1, 11, 0)], published((11, 0, 5, 0, 2)))
    s.add([mover(1, 11.5, 0)], published())  # missed: no switch by itself
    s.add([mover(1, 12, 0)], published((12, 0, 5, 0, 2)))
    o = s.summary()
    assert (o["tp"], o["fn"], o["fp"], o["id_switches"]) == (4, 1, 0, 1)
    assert o["mota"] == pytest.approx(1 - (1 + 0 + 1) / 5)
    assert o["tracks_per_object"] == 2.0
    assert o["mostly_tracked"] == 1.0  # matched in 4 of 5 sweeps = 0.8


def test_last_correspondence_is_kept_while_it_holds():
    """Two movers 1 m apart, the tracks drift so that the Hungarian matching alone would swap
    them in the second sweep; CLEAR-MOT keeps last sweep's pairs (both within the gate)."""
    s = ObjectStats()
    s.add([mover(1, 10, 0), mover(2, 10, 1)], published((10, 0, 5, 0, 1), (10, 1, 5, 0, 2)))
    s.add([mover(1, 10, 0), mover(2, 10, 1)], published((10, 0.9, 5, 0, 1), (10, 0.1, 5, 0, 2)))
    o = s.summary()
    assert (o["tp"], o["id_switches"]) == (4, 0)
    assert o["center_error_m"] == pytest.approx((0 + 0 + 0.9 + 0.9) / 4)


def test_identities_do_not_carry_over_between_logs():
    s = ObjectStats()
    s.add([mover(1, 10, 0)], published((10, 0, 5, 0, 1)))
    s.new_log()
    s.add([mover(1, 10, 0)], published((10, 0, 5, 0, 2)))
    o = s.summary()
    assert o["id_switches"] == 0 and o["objects"] == 2 and o["tracks_per_object"] == 1.0


def test_dont_care_boxes_count_neither_way_but_static_ones_are_false_positives():
    cfg = ObjectMetricsConfig(min_speed_mps=0.5, min_points=5, dont_care_mps=0.1)
    s = ObjectStats(cfg)
    truth = [
        mover(1, 10, 0),  # a mover to find
        mover(2, 20, 0, (0.3, 0.0), cls="pedestrian"),  # too slow to count: don't care
        mover(3, 25, 5, points=2),  # hardly seen: don't care
        mover(4, 30, 0, in_region=False),  # centre outside the region: don't care
        mover(5, 15, 8, (0.0, 0.0), cls="parked_car"),  # static: an object there is wrong
        TruthBox(6, "car", (35.0, -5.0), None, 80, True),  # velocity unknown: don't care
    ]
    assert [b.object_id for b in s.movers(truth)[0]] == [1]
    assert [b.object_id for b in s.movers(truth)[1]] == [2, 3, 4, 6]
    s.add(truth, published((10, 0, 5, 0, 1), (20, 0, 1, 0, 2), (25, 5, 5, 0, 3), (30, 0, 5, 0, 4),
                           (15, 8, 2, 0, 5), (35, -5, 2, 0, 6), (5, -20, 3, 0, 7)))
    o = s.summary()  # the parked car's object and the one on nothing are false
    assert (o["tp"], o["fn"], o["fp"], o["dont_care"]) == (1, 0, 2, 4)
    assert o["precision"] == pytest.approx(1 / 3) and o["movers"] == 1


def test_mostly_lost():
    s = ObjectStats()
    for k in range(10):
        objs = published((10, 0, 5, 0, 1)) if k == 0 else published()
        s.add([mover(1, 10, 0), mover(2, 20, 0)], objs)
    o = s.summary()
    assert o["objects"] == 2 and o["mostly_lost"] == 1.0 and o["mostly_tracked"] == 0.0
    assert o["recall"] == pytest.approx(1 / 20)


def test_no_movers_leaves_the_ratios_undefined():
    s = ObjectStats()
    s.add([], published((10, 0, 5, 0, 1)))
    o = s.summary()
    assert o["fp"] == 1 and o["precision"] == 0.0
    assert math.isnan(o["recall"]) and math.isnan(o["mota"])


@pytest.mark.parametrize("kw", [{"match_distance_m": 0}, {"dont_care_mps": 1.0},
                                {"min_points": -1}])
def test_bad_config_is_refused(kw):
    with pytest.raises(ConfigError):
        ObjectMetricsConfig(**kw)
