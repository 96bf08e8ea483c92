"""`workbench pseudo-label` over many logs: killed with -9 and rerun, and bad inputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests._pseudo_logs import simulate
from tests._readers import write_drive

WORKBENCH = [sys.executable, "-c", "from workbench.cli import main; main()"]


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> list[Path]:
    return simulate(tmp_path_factory.mktemp("drives"), seeds=(0, 1, 2), duration_s=0.6)


def _run(args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([*WORKBENCH, "pseudo-label", *map(str, args)], capture_output=True,
                          text=True, timeout=120, **kw)


def _outputs(out: Path) -> dict[str, tuple[int, int]]:
    """Published sidecars: name -> (inode, mtime_ns)."""
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in out.glob("*.pseudo.mcap")}


def test_killed_halfway_and_rerun_redoes_nothing_done_and_loses_nothing(drives, tmp_path):
    """SIGKILL after the first log is published; the rerun skips it and finishes the others."""
    out = tmp_path / "out"
    child = subprocess.Popen([*WORKBENCH, "pseudo-label", *map(str, drives), "--out", str(out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not list(out.glob("*.done.json")) and time.monotonic() < deadline:
            assert child.poll() is None, "finished before it could be killed"
            time.sleep(0.01)
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait()
    assert child.returncode == -signal.SIGKILL
    before = _outputs(out)
    assert 1 <= len(before) < 3

    r = _run([*drives, "--out", out, "--json"])
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    after = _outputs(out)
    assert len(after) == 3 and len(list(out.glob("*.done.json"))) == 3
    for name, stamp in before.items():  # published before the kill: untouched
        assert after[name] == stamp
    actions = {Path(j["input"]).name: j["action"] for j in report["jobs"]}
    done_before = {n.split(".")[0] + ".mcap" for n in before}
    assert all(actions[n] == "skipped" for n in done_before)
    assert sum(a == "ran" for a in actions.values()) == 3 - len(before)
    assert not list((out / ".batch" / "staging").iterdir())  # the killed run's temp file is gone
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]

    again = json.loads(_run([*drives, "--out", out, "--json"]).stdout)
    assert [j["action"] for j in again["jobs"]] == ["skipped"] * 3
    assert _outputs(out) == after


def _no_lidar(path: Path) -> Path:
    from readers.ros2_encode import transform_stamped
    from readers.writer import LogWriter

    with LogWriter(path) as w:
        for k in range(5):
            t = 1_700_000_000_000_000_000 + k * 100_000_000
            w.write_ros2("/tf", "tf2_msgs/msg/TFMessage", {"transforms": [
                transform_stamped(t, "map", "base_link", np.eye(4))]}, t)
    return path


def _truncated(src: Path, path: Path) -> Path:
    data = src.read_bytes()
    path.write_bytes(data[: len(data) * 6 // 10])
    return path


def test_bad_inputs_are_named_and_the_other_logs_go_on(drives, tmp_path):
    """Bad logs (no LiDAR, truncated, unrefinable poses) are named; the good one is done."""
    bad = tmp_path / "bad"
    bad.mkdir()
    no_lidar = _no_lidar(bad / "no-lidar.mcap")
    truncated = _truncated(drives[0], bad / "truncated.mcap")
    featureless = bad / "featureless.mcap"
    write_drive(featureless, n_sweeps=6)  # 64 points a sweep: nothing to register
    out = tmp_path / "out"
    r = _run([no_lidar, truncated, featureless, drives[1], "--out", out, "--json"])
    assert r.returncode == 3
    jobs = {Path(j["input"]).name: j for j in json.loads(r.stdout)["jobs"]}
    assert jobs[drives[1].name]["status"] == "done"
    for name, words in (("no-lidar.mcap", "lidar"), ("truncated.mcap", "truncated"),
                        ("featureless.mcap", "cannot be refined")):
        job = jobs[name]
        assert job["status"] == "quarantined", job
        assert name in job["error"] and words in job["error"].lower(), job["error"]
    assert len(list(out.glob("*.pseudo.mcap"))) == 1

    text = _run([no_lidar, drives[1], "--out", out])
    assert text.returncode == 3
    assert "no-lidar.mcap: quarantined before" in text.stderr
    assert f"{drives[1].name}: skipped: done before" in text.stdout
