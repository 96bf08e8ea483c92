"""A log cut short by another process while it is being read: a clean recovery, never a signal.

Each scenario runs in a child interpreter: a reader that touches a page of a mapped file past
the file's new end dies of SIGBUS, which would take pytest down with it. Here the child must
exit normally and report what it read.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import from_xyz_yaw
from readers.writer import Compression, LogWriter

ROOT = Path(__file__).resolve().parents[1]
PC2, TF = "sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage"
N_SWEEPS, N_POINTS, T0, PERIOD = 24, 4000, 1_700_000_000_000_000_000, 100_000_000
DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"],
                  "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
                  "offsets": [0, 4, 8, 12, 16, 20], "itemsize": 24})


def _cloud(i: int) -> np.ndarray:
    """Sweep i's points: x encodes the sweep, so a point read from the wrong bytes shows."""
    a = np.zeros(N_POINTS, DTYPE)
    a["x"] = 5.0 + i
    a["y"] = np.linspace(-10, 10, N_POINTS)
    a["z"], a["intensity"], a["t"], a["ring"] = 0.5, 7.0, np.arange(N_POINTS) * 10, 3
    return a


def _write(path: Path, compression: Compression) -> None:
    """24 sweeps of 96 kB, one chunk each (chunks of ~100 kB), with /tf at 20 Hz."""
    with LogWriter(path, compression=compression, chunk_size=90_000) as w:
        w.write_ros2("/tf_static", TF, {"transforms": [transform_stamped(
            T0, "base_link", "lidar", from_xyz_yaw(1.0, 0, 1.8, 0))]}, T0)
        events = [(T0 + k * PERIOD // 2, "/tf", k) for k in range(2 * N_SWEEPS + 3)]
        events += [(T0 + i * PERIOD + 1, "/lidar", i) for i in range(N_SWEEPS)]
        for t, topic, k in sorted(events):
            if topic == "/tf":
                w.write_ros2("/tf", TF, {"transforms": [transform_stamped(
                    t, "odom", "base_link", from_xyz_yaw(0.5 * k, 0, 0, 0))]}, t)
            else:
                w.write_ros2("/lidar", PC2, pointcloud2(t, "lidar", _cloud(k)), t)


def _scenario(path: str, how: str, recover: bool) -> None:
    """In the child: read 3 sweeps, cut the file to half its size, read on; print a report."""
    from readers import open_log
    from readers.mcap_io import McapSource

    source = McapSource(path, recover=recover)
    log = open_log(source)
    items = log.sweeps() if how == "sweeps" else log.records()
    sweeps, early, cut = [], [], False
    for item in items:
        if not hasattr(item, "points"):
            continue  # a raw record (records() only)
        sweeps.append(item)
        if len(sweeps) <= 3:  # keep their payload views to read them after the cut
            early.append((item.meta["record"][2].data, bytes(item.meta["record"][2].data)))
        if len(sweeps) == 3 and not cut:
            os.truncate(path, os.path.getsize(path) // 2)
            cut = True
    print(json.dumps({
        "x_min": [float(s.points[:, 0].min()) for s in sweeps],
        "x_max": [float(s.points[:, 0].max()) for s in sweeps],
        "n_points": sorted({len(s) for s in sweeps}),
        "index": [s.index for s in sweeps],
        "views_intact": all(bytes(view) == copy for view, copy in early),
        "problems": source.health.problems,
    }))


@pytest.mark.parametrize("compression", [Compression.NONE, Compression.ZSTD],
                         ids=["none", "zstd"])
@pytest.mark.parametrize("how,recover", [("sweeps", False), ("records", False),
                                         ("sweeps", True)],
                         ids=["sweeps", "records", "scan-path"])
def test_a_log_cut_while_read_ends_the_stream_cleanly(tmp_path, compression, how, recover):
    """Truncating the file mid-read yields the sweeps before the cut, in order and intact, and
    reports the shrink in `health`; the reader's process survives (no SIGBUS)."""
    path = tmp_path / "log.mcap"
    _write(path, compression)
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); "
            f"from tests.test_readers_truncation import _scenario; "
            f"_scenario({str(path)!r}, {how!r}, {recover!r})")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert run.returncode == 0, f"child ended with {run.returncode}: {run.stderr[-2000:]}"
    report = json.loads(run.stdout.strip().splitlines()[-1])
    n = len(report["index"])
    assert 3 <= n < N_SWEEPS  # what lay past the cut is gone; nothing was invented
    assert report["index"] == list(range(n))  # in order, none twice
    assert report["x_min"] == report["x_max"] == [5.0 + i for i in range(n)]  # its own bytes
    assert report["n_points"] == [N_POINTS]
    assert report["views_intact"]  # payloads handed out before the cut still read
    assert any("shrank" in p for p in report["problems"]), report["problems"]


def test_a_cut_file_read_by_the_indexed_path_raises_no_chunk_error(tmp_path):
    """In process: McapSource over a file cut between opening and reading reads what is left
    through the recovery scan (typed problems in `health`, no exception)."""
    from readers.mcap_io import McapSource

    path = tmp_path / "log.mcap"
    _write(path, Compression.NONE)
    source = McapSource(path)
    assert source.mode == "indexed"
    os.truncate(path, os.path.getsize(path) // 3)
    got = [m for _, c, m in source.iter_messages(view_topics=["/lidar"], read_ahead=True)
           if c.topic == "/lidar"]
    assert 0 < len(got) < N_SWEEPS
    assert [m.log_time for m in got] == [T0 + i * PERIOD + 1 for i in range(len(got))]
    assert source.mode == "scan" and any("shrank" in p for p in source.health.problems)
