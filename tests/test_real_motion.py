"""What annotate publishes on the real KITTI sample (no labels; static scene parts must come out
static, and the one clear mover must be found), with its logged poses and without any."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from readers.writer import copy_without_topics
from workbench.annotate import AnnotateConfig, annotate_log
from workbench.importers import import_kitti

KITTI = Path(__file__).resolve().parents[2] / "shared/data/kitti-odometry-00"

pytestmark = pytest.mark.skipif(not KITTI.is_dir(), reason=f"no KITTI sample at {KITTI}")


@pytest.fixture(scope="module")
def kitti(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("kitti") / "kitti.mcap"
    import_kitti(KITTI, path)
    return path


def _without_tf(src: Path, out: Path) -> Path:
    """The log with /tf and /tf_static dropped: no pose source left."""
    return copy_without_topics(src, out, ("/tf", "/tf_static"))


def _annotated(log: Path, out: Path, weights: str | None = None):
    frames = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = annotate_log(log, out, config=AnnotateConfig(torch_threads=1), weights=weights,
                               on_frame=lambda s, f: frames.append((s, f)))
    return summary, frames, [str(w.message) for w in caught]


def _check_published(frames) -> None:
    """At most 2 % of the points within 40 m moving from the second sweep on; the car 24-27 m
    ahead published moving at sweeps 4-6, and at most one other object a sweep on average."""
    others = []
    for sweep, frame in frames[1:]:
        near = np.hypot(sweep.xyz[:, 0], sweep.xyz[:, 1]) < 40.0
        speed = np.hypot(*frame.point_velocity.T)
        assert (speed[near] >= 0.5).mean() <= 0.02, frame.index
    for sweep, frame in frames[3:6]:
        mover = [o for o in frame.objects if 22 <= o.center_m[0] <= 28 and abs(o.center_m[1]) < 4]
        assert mover, f"the car ahead is not published at sweep {frame.index + 1}"
        others.append(len(frame.objects) - 1)
    assert np.mean(others) <= 1.0, others


def test_kitti_with_its_logged_poses_publishes_the_mover_and_little_else(kitti, tmp_path):
    """The logged poses disagree with the scans (~1.1 m/s): flagged, refined, and the street static."""
    summary, frames, _ = _annotated(kitti, tmp_path / "out.mcap")
    assert summary.pose_health["mode"] == "refine" and summary.pose_health["suspect"]
    assert len(frames) == 6
    _check_published(frames)


def test_the_fast_network_publishes_the_kitti_mover_and_little_else(kitti, tmp_path):
    """The shipped fast network (`--weights fast`) under the same limits as the default one."""
    summary, frames, _ = _annotated(kitti, tmp_path / "out.mcap", weights="fast")
    assert len(frames) == 6
    _check_published(frames)


def test_kitti_without_any_pose_source_annotates_with_lidar_odometry(kitti, tmp_path):
    """/tf dropped: LiDAR-only odometry, with a warning, and the same published motion limits."""
    log = _without_tf(kitti, tmp_path / "no_tf.mcap")
    summary, frames, caught = _annotated(log, tmp_path / "out.mcap")
    assert summary.pose_health["mode"] == "lidar" and summary.pose_health["registered"] == 5
    assert any("LiDAR odometry" in m for m in caught)
    _check_published(frames)


def test_a_batch_names_the_logs_whose_poses_disagree_with_their_scans(kitti, tmp_path, capsys):
    """`batch`: KITTI's logged poses (~1.1 m/s off the scans) are flagged in the report, in
    `batch status` and in the sidecar (a rebuilt ledger keeps it); a drive whose poses fit its
    scans is not."""
    import shutil

    from tests._batch import by_name, make_logs, quiet, write_checkpoint
    from workbench.batch import BatchConfig, batch_status, rebuild_ledger, run_batch
    from workbench.batch.display import print_report, print_status

    logs = tmp_path / "logs"
    make_logs(logs, 1)
    shutil.copyfile(kitti, logs / "kitti.mcap")
    cfg = BatchConfig(out=str(tmp_path / "out"), workers=1,
                      weights=write_checkpoint(tmp_path))
    report = quiet(run_batch, [str(logs)], cfg)
    jobs = by_name(report)
    assert jobs["kitti.mcap"]["status"] == jobs["drive0.mcap"]["status"] == "done"
    assert jobs["kitti.mcap"]["pose_health"]["suspect"]
    assert jobs["kitti.mcap"]["pose_health"]["median_disagreement_mps"] > 0.5
    assert not jobs["drive0.mcap"]["pose_health"]["suspect"]
    print_report(report)
    assert "1 logs have poses that disagree with their scans" in capsys.readouterr().out
    for rebuilt in (False, True):
        if rebuilt:
            shutil.rmtree(tmp_path / "out" / ".batch")
            assert rebuild_ledger(cfg.out) == 2
        status = batch_status(cfg.out)
        assert [p["input"] for p in status.pose_suspect] == [str(logs / "kitti.mcap")]
        print_status(status)
        assert "disagree" in capsys.readouterr().out
