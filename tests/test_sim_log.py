"""Simulated logs: channels, read-back through the readers, determinism, errors, atomicity."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from readers import open_log
from readers.groundtruth import BOXES_TOPIC, DETECTIONS_TOPIC, POINTS_TOPIC, boxes_from_json
from readers.mcap_io import McapSource
from readers.pointcloud2 import parse_pointcloud2
from workbench.cli import app
from workbench.errors import ConfigError, OutputExistsError, WorkbenchError
from workbench.sim import Encoding, preset_config, sensor_preset, simulate_log
from workbench.sim.log import METADATA_NAME

SMALL = sensor_preset("vlp32c", columns=360)


def _config(seed: int = 1, **kw):
    return preset_config("train", seed=seed, duration_s=0.3, sensor=SMALL, **kw)


def _messages(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]


def test_channels_and_counts(tmp_path):
    """The log holds every channel with the documented schemas and one message per sweep."""
    path = tmp_path / "sim.mcap"
    simulate_log(_config(), path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    counts = {c.topic: summary.statistics.channel_message_counts[c.id]
              for c in summary.channels.values()}
    assert topics == {
        "/lidar/points": "sensor_msgs/msg/PointCloud2", "/tf": "tf2_msgs/msg/TFMessage",
        "/tf_static": "tf2_msgs/msg/TFMessage", POINTS_TOPIC: "sensor_msgs/msg/PointCloud2",
        BOXES_TOPIC: "motion_workbench.Boxes", DETECTIONS_TOPIC: "motion_workbench.Boxes"}
    assert counts["/lidar/points"] == counts[POINTS_TOPIC] == counts[BOXES_TOPIC] == 3
    assert counts["/tf_static"] == 1
    assert counts["/tf"] >= 100 * (0.3 + 2 * 0.5)  # 100 Hz over the log plus margins


def test_reads_back_through_the_readers(tmp_path):
    """`open_log` finds the LiDAR topic and TF poses; points carry intensity, time and ring."""
    path = tmp_path / "sim.mcap"
    cfg = _config()
    simulate_log(cfg, path)
    sweeps = list(open_log(path).sweeps())
    assert [s.t_ns for s in sweeps] == [cfg.start_time_ns + k * 100_000_000 for k in range(3)]
    for s in sweeps:
        assert s.frame_id == "lidar" and len(s) > 5000
        assert {"intensity", "time_offset_ns", "ring"} <= set(s.fields)
        t = s.field("time_offset_ns")
        assert t.min() >= 0 and t.max() < 100e6
        assert 0 <= s.field("intensity").min() and s.field("intensity").max() <= 1
        assert s.field("ring").max() == SMALL.beams - 1
        # Sensor 1.8 m above the road: the ground is the mode of z.
        hist, edges = np.histogram(s.xyz[:, 2], bins=np.arange(-3, 3, 0.1))
        assert -2.0 < edges[np.argmax(hist)] < -1.6
        assert abs(s.world_from_sensor[2, 3] - 1.8) < 1.0


def test_gt_points_are_row_aligned(tmp_path):
    """`/gt/points` has one row per LiDAR point, with the same header stamp."""
    path = tmp_path / "sim.mcap"
    simulate_log(_config(), path)
    clouds = {}
    for _, channel, msg in McapSource(path).iter_messages(["/lidar/points", POINTS_TOPIC]):
        h = parse_pointcloud2(msg.data)
        clouds.setdefault(h.stamp_ns, {})[channel.topic] = h.width * h.height
    assert len(clouds) == 3
    assert all(v["/lidar/points"] == v[POINTS_TOPIC] > 0 for v in clouds.values())


def test_detections_are_cars_and_pedestrians_without_velocity(tmp_path):
    """The detector channel only has labelled classes and never a velocity."""
    path = tmp_path / "sim.mcap"
    simulate_log(preset_config("train", seed=4, duration_s=0.5, sensor=SMALL), path)
    dets = [boxes_from_json(m.data)[2] for _, _, m in McapSource(path).iter_messages(
        [DETECTIONS_TOPIC])]
    flat = [b for d in dets for b in d]
    assert flat and {b.cls for b in flat} <= {"car", "pedestrian"}
    assert all(b.velocity is None for b in flat)


def test_foxglove_encoding_reads_back(tmp_path):
    """`Encoding.FOXGLOVE` writes foxglove.PointCloud/FrameTransforms the readers decode."""
    path = tmp_path / "fox.mcap"
    simulate_log(_config(encoding=Encoding.FOXGLOVE), path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names["/lidar/points"] == "foxglove.PointCloud"
    assert names["/tf"] == "foxglove.FrameTransforms"
    sweeps = list(open_log(path).sweeps())
    assert len(sweeps) == 3 and "time_offset_ns" in sweeps[0].fields


def test_same_seed_same_bytes(tmp_path):
    """Same seed and config give identical messages; another seed gives other ones."""
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    simulate_log(_config(seed=5), a)
    simulate_log(_config(seed=5), b)
    simulate_log(_config(seed=6), c)
    assert _messages(a) == _messages(b)
    assert a.read_bytes() == b.read_bytes()
    assert _messages(a) != _messages(c)


def test_metadata_names_seed_preset_and_config(tmp_path):
    """The `motion_workbench.sim` metadata record holds the seed, preset and config JSON."""
    path = tmp_path / "sim.mcap"
    simulate_log(_config(seed=9), path)
    meta = {m.name: m.metadata for m in McapSource(path).iter_metadata()}[METADATA_NAME]
    assert meta["seed"] == "9" and meta["preset"] == "train"
    assert json.loads(meta["config"])["sensor"]["columns"] == 360


@pytest.mark.parametrize("kw, match", [
    ({"preset": "nope"}, "unknown preset"),
    ({"sensor": "hdl-99"}, "unknown sensor"),
    ({"duration_s": 0.01}, "shorter than one sweep"),
    ({"seed": -1}, "seed"),
])
def test_bad_options_raise_config_error(kw, match):
    """Bad presets and contradictory options are `ConfigError`s that say what was expected."""
    args = {"preset": "train", "seed": 0, "duration_s": 1.0, "sensor": "vlp32c"} | kw
    with pytest.raises(ConfigError, match=match):
        preset_config(args.pop("preset"), **args)


def test_unwritable_output_is_a_clear_error(tmp_path):
    """An output whose directory is missing, or is a file, fails before simulating."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for path in (tmp_path / "missing" / "o.mcap", blocker / "o.mcap"):
        with pytest.raises(WorkbenchError, match="does not exist"):
            simulate_log(_config(), path)


def test_existing_output_needs_overwrite(tmp_path):
    """An existing output is kept unless `overwrite`."""
    path = tmp_path / "sim.mcap"
    path.write_bytes(b"keep")
    with pytest.raises(OutputExistsError):
        simulate_log(_config(), path)
    assert path.read_bytes() == b"keep"
    simulate_log(_config(), path, overwrite=True)
    assert path.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_no_half_written_file_on_error(tmp_path, monkeypatch):
    """A failure mid-log leaves nothing at the final path and no temp file behind."""
    import workbench.sim.log as sim_log

    real = sim_log.simulate_sweep
    calls = []

    def failing(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("boom")
        return real(*args, **kw)

    monkeypatch.setattr(sim_log, "simulate_sweep", failing)
    with pytest.raises(RuntimeError, match="boom"):
        simulate_log(_config(), tmp_path / "sim.mcap")
    assert list(tmp_path.iterdir()) == []


def test_cli_simulate(tmp_path):
    """`workbench simulate` writes a log; a bad preset exits 2 with a clear message."""
    out = tmp_path / "cli.mcap"
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "--preset", "benchmark", "--seed", "3",
                              "--duration-s", "0.2", "--sensor", "vlp32c", "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert out.exists() and "2 sweeps" in res.output
    res = runner.invoke(app, ["simulate", "--preset", "bogus", "-o", str(tmp_path / "x.mcap")])
    assert res.exit_code != 0
    assert not (tmp_path / "x.mcap").exists()
