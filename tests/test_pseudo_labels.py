"""Pseudo-labels: the sidecar's form, read back by the trainer, and what is marked ignore."""

from __future__ import annotations

import json

import numpy as np
import pytest

from readers.groundtruth import (PSEUDO_BOXES_TOPIC, PSEUDO_EGO_TOPIC, PSEUDO_METADATA_NAME,
                                 PSEUDO_POINTS_TOPIC, pseudo_point_dtype)
from readers.mcap_io import McapSource
from readers.pointcloud2 import parse_pointcloud2, structured_view
from tests._pseudo_logs import simulate
from workbench.pseudo import LabelConfig, PseudoLabelConfig, pseudo_label_log, sweep_labels
from workbench.pseudo.sidecar import read_sidecar
from workbench.train.dataset import CacheSpec, LabelSource, LogCache, cache_log
from workbench.train.pseudo_labels import read_pseudo_labels


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """A simulated drive and its pseudo-label sidecar."""
    folder = tmp_path_factory.mktemp("pseudo")
    (log,) = simulate(folder, seeds=(3,))
    side = folder / "drive-3.pseudo.mcap"
    summary = pseudo_label_log(log, side)
    return log, side, summary


def _clouds(path, topic):
    out = {}
    for _, _, m in McapSource(path).iter_messages([topic]):
        h = parse_pointcloud2(m.data)
        out[h.stamp_ns] = structured_view(m.data, h).reshape(-1)
    return out


def test_sidecar_holds_only_pseudo_channels_and_names_its_source(labelled):
    """The sidecar has the pseudo topics and metadata, no /gt channel, and names its log."""
    log, side, summary = labelled
    topics = {c.topic for c in McapSource(side).channels.values()}
    assert topics == {PSEUDO_POINTS_TOPIC, PSEUDO_BOXES_TOPIC, PSEUDO_EGO_TOPIC}
    meta = read_sidecar(side).meta
    assert meta["source_name"] == log.name and int(meta["source_size"]) == log.stat().st_size
    assert meta["method"] == "rigid" and meta["ego_motion"] == "refine"
    assert read_sidecar(log) is None  # the labelled log itself is no sidecar
    assert {md.name for md in McapSource(side).iter_metadata()} == {PSEUDO_METADATA_NAME}
    assert summary.sweeps == 8 and summary.labelled_sweeps == 7


def test_points_are_row_for_row_with_the_sweeps_in_the_pseudo_dtype(labelled):
    """/pseudo/points has one row per point of the sweep the reader gives, in the pseudo dtype."""
    from readers import open_log

    log, side, _ = labelled
    clouds = _clouds(side, PSEUDO_POINTS_TOPIC)
    sweeps = list(open_log(log, untwist=True).sweeps())
    assert sorted(clouds) == [s.t_ns for s in sweeps]
    for s in sweeps:
        rows = clouds[s.t_ns]
        assert rows.dtype == pseudo_point_dtype() and len(rows) == len(s.points)


def test_the_first_sweep_is_ignored_and_unlabelled(labelled):
    """The first sweep has every point ignored and no boxes message."""
    _, side, _ = labelled
    clouds = _clouds(side, PSEUDO_POINTS_TOPIC)
    first = min(clouds)
    assert not clouds[first]["is_valid"].any()
    box_times = [m.log_time for _, _, m in McapSource(side).iter_messages([PSEUDO_BOXES_TOPIC])]
    assert first not in box_times and len(box_times) == len(clouds) - 1


def test_trainer_reads_back_boxes_ignore_and_refined_poses(labelled, tmp_path):
    """The trainer's cache of a sidecar has its boxes, confidences, ignore rows and poses."""
    log, side, _ = labelled
    pl = read_pseudo_labels(side)
    assert pl.source == log.resolve() or pl.source == log
    cache = LogCache(cache_log(side, tmp_path, CacheSpec(label_source=LabelSource.PSEUDO,
                                                         max_radius_m=200.0, z_min_m=-50,
                                                         z_max_m=50)))
    ego = {json.loads(m.data)["t_ns"]: np.reshape(json.loads(m.data)["world_from_sensor"], (4, 4))
           for _, _, m in McapSource(side).iter_messages([PSEUDO_EGO_TOPIC])}
    assert len(cache) == len(ego)
    n_boxes = 0
    for s, t in enumerate(cache.t_ns):
        np.testing.assert_allclose(cache.world_from_sensor[s], ego[int(t)])
        boxes = pl.boxes.get(int(t), [])
        assert cache.labelled[s] == (int(t) in pl.boxes)
        assert len(cache.boxes(s)) == len(boxes)
        np.testing.assert_allclose(cache.box_weights(s), [b.score for b in boxes])
        np.testing.assert_allclose(cache.boxes(s).velocity, [b.velocity[:2] for b in boxes]
                                   if boxes else np.zeros((0, 2)))
        np.testing.assert_allclose(cache.boxes(s).yaw_rate, pl.yaw_rate.get(int(t), []))
        mover = np.asarray(cache._mover[cache.offsets[s]:cache.offsets[s + 1]]).astype(bool)
        np.testing.assert_array_equal(mover, pl.ignore[int(t)])
        n_boxes += len(boxes)
    assert n_boxes > 0
    assert all(0 < b.score <= 1 for bx in pl.boxes.values() for b in bx)


def test_beyond_the_range_and_ambiguous_clusters_are_ignored():
    """Far points and clusters only the looser check moves are ignored; an accepted one is not."""
    rng = np.random.default_rng(0)
    near = np.c_[rng.uniform(5, 6, (50, 2)), rng.uniform(0, 1.5, 50)]  # a mover at ~5.5 m
    amb = np.c_[rng.uniform(10, 11, (50, 2)), rng.uniform(0, 1.5, 50)]  # ambiguous at ~10.5 m
    far = np.c_[rng.uniform(45, 46, (50, 2)), rng.uniform(0, 1.5, 50)]  # static beyond 40 m
    xyz = np.r_[near, amb, far].astype(np.float32)
    v = np.zeros((150, 2), np.float32)
    v[:50] = (5.0, 0.0)
    moving = np.r_[np.ones(50, bool), np.zeros(100, bool)]
    loose = np.r_[np.ones(100, bool), np.zeros(50, bool)]
    prev = xyz[:50] - np.float32([0.5, 0.0, 0.0])  # the mover 0.1 s ago
    lab = sweep_labels(xyz, v, moving, loose, np.r_[prev, xyz[50:]], 0.1,
                       LabelConfig(max_range_m=40.0))
    assert lab.valid[:50].all() and not lab.valid[50:].any()
    assert len(lab.boxes) == 1 and (lab.instance_id[:50] == lab.boxes[0].id).all()
    np.testing.assert_allclose(lab.boxes[0].velocity[:2], (5.0, 0.0), atol=1e-5)
    assert lab.boxes[0].score == pytest.approx(1.0)  # explained by its motion, not by zero
    assert (lab.confidence[50:] == 0).all()


def test_a_turning_object_gets_its_yaw_rate():
    """The yaw rate of a box is the rotation of its points' velocity field."""
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, (200, 2)) * (2.0, 1.0) + (10.0, 0.0)
    xyz = np.c_[xy, rng.uniform(0, 1.5, 200)].astype(np.float32)
    omega, v0 = 0.5, np.array([6.0, 1.0])
    d = xy - xy.mean(axis=0)
    v = (v0 + omega * np.c_[-d[:, 1], d[:, 0]]).astype(np.float32)
    lab = sweep_labels(xyz, v, np.ones(200, bool), np.ones(200, bool), xyz, 0.1)
    assert len(lab.boxes) == 1
    assert lab.yaw_rate[0] == pytest.approx(omega, abs=0.02)


def test_config_changes_the_ignore_range(labelled, tmp_path):
    """A shorter labelled range ignores more points."""
    log, side, summary = labelled
    short = pseudo_label_log(log, tmp_path / "short.pseudo.mcap",
                             PseudoLabelConfig(labels=LabelConfig(max_range_m=10.0)))
    assert short.ignored_points > summary.ignored_points
