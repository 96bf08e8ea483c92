"""`workbench info`: channels, counts, detection, sampled sweeps and health of a log."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import from_xyz_yaw
from readers.writer import Compression, LogWriter
from workbench.cli import app
from workbench.errors import NotMcapError
from workbench.info import info_to_json, log_info

T0 = 1_700_000_000_000_000_000
N_SWEEPS, N_POINTS = 10, 100
TF = "tf2_msgs/msg/TFMessage"


def _cloud(n: int) -> np.ndarray:
    pts = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    pts["x"] = np.linspace(1, 20, n)
    pts["z"] = 0.5
    return pts


def _write_log(path, *, compression=Compression.ZSTD, backwards_at: int | None = None):
    """10 sweeps at 10 Hz (100 points), /tf at 20 Hz, one /tf_static; small chunks."""
    with LogWriter(path, compression=compression, chunk_size=2048) as log:
        log.write_ros2("/tf_static", TF, {"transforms": [
            transform_stamped(T0, "base_link", "lidar", np.eye(4))]}, T0)
        for i in range(2 * N_SWEEPS):
            t = T0 + i * 50_000_000
            log.write_ros2("/tf", TF, {"transforms": [
                transform_stamped(t, "odom", "base_link", from_xyz_yaw(0.1 * i, 0, 0, 0))]}, t)
            if i % 2 == 0:
                ts = t - 200_000_000 if backwards_at == i // 2 else t
                log.write_ros2("/points", "sensor_msgs/msg/PointCloud2",
                               pointcloud2(ts, "lidar", _cloud(N_POINTS)), ts)
    return path


@pytest.fixture
def small_log(tmp_path):
    return _write_log(tmp_path / "small.mcap")


def test_counts_channels_schemas_and_duration(small_log):
    """Every channel with its schema, encoding and exact message count; the time span."""
    info = log_info(small_log)
    counts = {c.topic: (c.schema_name, c.message_encoding, c.message_count) for c in info.channels}
    assert counts == {
        "/points": ("sensor_msgs/msg/PointCloud2", "cdr", N_SWEEPS),
        "/tf": (TF, "cdr", 2 * N_SWEEPS),
        "/tf_static": (TF, "cdr", 1),
    }
    assert {s.name for s in info.schemas} == {"sensor_msgs/msg/PointCloud2", TF}
    assert info.message_count == 31
    assert info.duration_s == pytest.approx(0.95)
    assert info.health.ok and info.health.checked


def test_detects_lidar_and_pose_source_with_sampled_sweeps(small_log):
    """The one cloud topic at 10 Hz with 100 points, sampled from 3 sweeps only; tf poses."""
    info = log_info(small_log, sample_sweeps=3)
    (lidar,) = info.lidar
    assert (lidar.topic, lidar.frame_id, lidar.sampled) == ("/points", "lidar", 3)
    assert lidar.rate_hz == pytest.approx(10.0)
    assert (lidar.points_min, lidar.points_max) == (N_POINTS, N_POINTS)
    assert lidar.fields[:4] == ("x", "y", "z", "intensity")
    assert len(info.pose_sources) == 1 and info.pose_sources[0].startswith("tf")


def test_truncated_copy_is_reported_not_refused(small_log, tmp_path):
    """A copy cut at 60 % still gives channels and counts, and health says truncated."""
    data = small_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    info = log_info(cut)
    assert info.health.truncated and not info.health.ok
    assert info.read_mode == "scan"
    assert 0 < info.message_count < 31
    assert {c.topic for c in info.channels} >= {"/points", "/tf"}


def test_crc_failure_is_reported(tmp_path):
    """A flipped byte inside an uncompressed chunk shows up as a CRC failure."""
    path = _write_log(tmp_path / "raw.mcap", compression=Compression.NONE)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF
    path.write_bytes(bytes(data))
    info = log_info(path)
    assert info.health.crc_failures and not info.health.ok


def test_time_going_backwards_is_reported(tmp_path):
    """A sweep whose log time is earlier than the one before it is counted on its topic."""
    info = log_info(_write_log(tmp_path / "back.mcap", backwards_at=5))
    assert info.health.time_backwards.get("/points", 0) >= 1


def test_quick_mode_reads_structure_only(small_log):
    """--quick skips the full read: counts from the statistics, health not fully checked."""
    info = log_info(small_log, full_check=False)
    assert info.message_count == 31 and not info.health.checked


def test_not_mcap_raises(tmp_path):
    """A file that is not MCAP raises NotMcapError naming the magic it found."""
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello, not a log")
    with pytest.raises(NotMcapError, match="magic"):
        log_info(bad)


def test_json_output_is_complete(small_log):
    """`workbench info --json` prints JSON with channels, lidar, poses and health."""
    result = CliRunner().invoke(app, ["info", str(small_log), "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out == json.loads(json.dumps(info_to_json(log_info(small_log))))
    assert out["healthy"] is True and out["lidar"][0]["topic"] == "/points"


def test_table_output_names_topics_and_truncation(small_log, tmp_path):
    """The rich tables list every topic, and a truncated log still exits 0 and says so."""
    result = CliRunner().invoke(app, ["info", str(small_log)])
    assert result.exit_code == 0 and "/points" in result.output and "/tf_static" in result.output
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(small_log.read_bytes()[:3000])
    result = CliRunner().invoke(app, ["info", str(cut)])
    assert result.exit_code == 0, result.output
    assert "without its footer" in result.output


def test_cli_exits_2_on_a_non_mcap_file(tmp_path):
    """The installed entry point exits 2 with a one-line error, no traceback."""
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello, not a log")
    proc = subprocess.run([sys.executable, "-m", "workbench.cli", "info", str(bad)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "not an MCAP file" in proc.stderr and "Traceback" not in proc.stderr
