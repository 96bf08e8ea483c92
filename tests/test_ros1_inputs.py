"""ROS 1 MCAP, ROS 1 bags and rosbag2 (sqlite3, mcap, a lone .db3) as inputs: sweeps and poses,
`info`, `annotate` (every input message kept), the view's rendering, bad input and batch."""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from readers import open_log
from readers.bags import open_source
from tests._bags import FORMATS, PERIOD_NS, POSE_KINDS, T0, split_bag, write_log
from tests._readers import ring_cloud
from tests.model_helpers import small_model
from workbench import cli
from workbench.annotate import annotate_log
from workbench.batch.sources import resolve_sources
from workbench.errors import CorruptLogError, NotMcapError
from workbench.info import log_info
from workbench.model import save_checkpoint

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
N_SWEEPS = 4
MOTION = ("/motion/velocity_grid", "/motion/dynamic_grid", "/motion/points", "/motion/objects")


def _cloud() -> np.ndarray:
    cloud = ring_cloud(400, 2.0, with_time_ns=50_000_000)
    cloud["z"][1::2] = 1.5
    return cloud


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "tiny.safetensors"
    save_checkpoint(path, small_model())
    return path


def _input_messages(path: Path, fmt: str) -> Counter:
    """(topic, log time, data) of every message, read by the library that wrote the log."""
    if fmt == "ros1-mcap":
        with open(path, "rb") as f:
            return Counter((c.topic, m.log_time, m.data)
                           for _, c, m in make_reader(f).iter_messages())
    if fmt == "ros1-bag":
        from rosbags.rosbag1 import Reader
    else:
        from rosbags.rosbag2 import Reader
    with Reader(path) as r:
        return Counter((c.topic, t, bytes(d)) for c, t, d in r.messages())


def _output(path: Path):
    """(messages as in `_input_messages` without /motion, {topic: (schema, encoding)}, metadata)."""
    with open(path, "rb") as f:
        r = make_reader(f)
        msgs = Counter((c.topic, m.log_time, m.data) for s, c, m in r.iter_messages()
                       if c.topic not in MOTION)
        summary = r.get_summary()
        types = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding)
                 for c in summary.channels.values() if c.topic not in MOTION}
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return msgs, types, meta


def _cli(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["workbench", *map(str, args)])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    out = capsys.readouterr()
    return exit_info.value.code or 0, out.out, out.err


@pytest.mark.parametrize("pose_kind", POSE_KINDS)
@pytest.mark.parametrize("fmt", FORMATS)
def test_sweeps_carry_the_logged_poses(tmp_path, fmt, pose_kind):
    """Each storage and pose source gives every sweep, its fields and its logged pose."""
    path, truth = write_log(tmp_path, fmt, pose_kind=pose_kind, cloud=_cloud(), n_sweeps=N_SWEEPS)
    sweeps = list(open_log(path).sweeps())
    assert len(sweeps) == N_SWEEPS
    assert sweeps[0].fields == ("x", "y", "z", "intensity", "time_offset_ns")
    assert all(len(s) == 400 and s.frame_id == "lidar" for s in sweeps)
    for s, want in zip(sweeps, truth):
        np.testing.assert_allclose(s.world_from_sensor, want, atol=1e-6)


@pytest.mark.parametrize("fmt", FORMATS)
def test_info_lists_lidar_and_pose_source(tmp_path, fmt):
    """`info` finds the LiDAR topic (decoded, 10 Hz) and the TF pose source of every storage."""
    path, _ = write_log(tmp_path, fmt, cloud=_cloud(), n_sweeps=N_SWEEPS)
    info = log_info(path)
    assert [(s.topic, s.sampled, s.points_max, s.frame_id) for s in info.lidar] == [
        ("/lidar", N_SWEEPS, 400, "lidar")]
    assert info.lidar[0].rate_hz == pytest.approx(10.0)
    assert info.pose_sources == ("tf: transform tree from /tf, /tf_static",)
    assert info.input_format == {"ros1-bag": "ros1 bag", "rosbag2-sqlite3": "rosbag2",
                                 "rosbag2-db3": "rosbag2"}.get(fmt, "mcap")
    assert info.profile == ("ros1" if fmt.startswith("ros1") else "ros2")


def test_cli_info_on_a_ros1_bag(tmp_path, monkeypatch, capsys):
    """`workbench info drive.bag` prints the bag's LiDAR and pose source and exits 0."""
    path, _ = write_log(tmp_path, "ros1-bag", pose_kind="odometry", cloud=_cloud())
    code, out, _ = _cli(monkeypatch, capsys, "info", path, "--json")
    info = json.loads(out)
    assert code == 0
    assert [s["topic"] for s in info["lidar"]] == ["/lidar"]
    assert info["pose_sources"] == ["odometry: /odom (+ mounts from /tf_static)"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_annotate_keeps_every_input_message(tmp_path, fmt, weights):
    """The annotated MCAP holds every input message (topic, log time, data) with its type and
    encoding, plus the motion channels, and no temporary file is left."""
    path, _ = write_log(tmp_path, fmt, cloud=_cloud(), n_sweeps=N_SWEEPS)
    out = tmp_path / "out" / "drive.motion.mcap"
    out.parent.mkdir()
    summary = annotate_log(path, out, weights=weights)
    msgs, types, _ = _output(out)
    assert summary.sweeps == N_SWEEPS
    assert msgs == _input_messages(path, fmt)
    ros1 = fmt.startswith("ros1")
    assert types["/lidar"] == (("sensor_msgs/PointCloud2", "ros1") if ros1
                               else ("sensor_msgs/msg/PointCloud2", "cdr"))
    assert types["/tf"] == (("tf2_msgs/TFMessage", "ros1") if ros1
                            else ("tf2_msgs/msg/TFMessage", "cdr"))
    assert sorted(p.name for p in out.parent.iterdir()) == ["drive.motion.mcap"]


@pytest.mark.parametrize("fmt, noted", [("ros1-bag", True), ("ros1-mcap", True),
                                        ("rosbag2-sqlite3", False)])
def test_metadata_says_why_the_output_is_not_ros1(tmp_path, fmt, noted, weights):
    """A ROS 1 input's output metadata says why the motion channels are foxglove protobuf."""
    path, _ = write_log(tmp_path, fmt, cloud=_cloud(), n_sweeps=2)
    annotate_log(path, tmp_path / "out.mcap", weights=weights)
    meta = _output(tmp_path / "out.mcap")[2]["motion_workbench"]
    assert ("foxglove protobuf" in meta.get("output_encoding_note", "")) is noted


def test_annotated_ros1_bag_renders_with_its_poses(tmp_path, weights, recwarn):
    """The view's rendering of an annotated ROS 1 bag draws every sweep at its logged pose."""
    from viz.view import render_motion_mcap

    path, _ = write_log(tmp_path, "ros1-bag", cloud=_cloud(), n_sweeps=N_SWEEPS)
    annotate_log(path, tmp_path / "drive.motion.mcap", weights=weights)
    frames = render_motion_mcap(tmp_path / "drive.motion.mcap", tmp_path / "drive.rrd")
    assert frames == N_SWEEPS and (tmp_path / "drive.rrd").stat().st_size > 0
    assert not [w for w in recwarn if "no ego poses" in str(w.message)]


def _bad_inputs(tmp_path: Path) -> dict[str, tuple[Path, type]]:
    good, _ = write_log(tmp_path, "ros1-bag", cloud=_cloud(), n_sweeps=2)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[:200])
    text = tmp_path / "notes.bag"
    text.write_text("not a bag\n")
    db3 = tmp_path / "broken.db3"
    db3.write_bytes(b"SQLite format 3\x00" + b"\x07" * 2000)
    old = tmp_path / "old.bag"
    old.write_bytes(b"#ROSBAG V1.2\n" + b"\0" * 64)
    folder = tmp_path / "no_metadata"
    folder.mkdir()
    (folder / "x.db3").write_bytes(b"")
    return {"cut-off bag": (cut, CorruptLogError), "text named .bag": (text, NotMcapError),
            "corrupt .db3": (db3, CorruptLogError), "ROS 1 bag format 1.2": (old, NotMcapError),
            "folder without metadata.yaml": (folder, Exception)}


@pytest.mark.parametrize("case", ["cut-off bag", "text named .bag", "corrupt .db3",
                                  "ROS 1 bag format 1.2", "folder without metadata.yaml"])
def test_bad_input_is_a_one_line_error(tmp_path, monkeypatch, capsys, case, weights):
    """`info` and `annotate` on a damaged or wrong bag exit 2 with one `error:` line, and
    annotate leaves no temporary file."""
    path, error = _bad_inputs(tmp_path)[case]
    with pytest.raises(error):
        open_source(path)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    for args in (("info", path), ("annotate", path, "-o", out_dir / "x.mcap", "--weights",
                                  weights, "--quiet")):
        code, _, err = _cli(monkeypatch, capsys, *args)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
        assert "Traceback" not in err
    assert list(out_dir.iterdir()) == []


def test_converted_source_removes_its_temporary_mcap(tmp_path):
    """A bag's temporary MCAP is in the folder asked for, and gone once the source is closed."""
    path, _ = write_log(tmp_path, "rosbag2-sqlite3", cloud=_cloud(), n_sweeps=2)
    temp = tmp_path / "temp"
    temp.mkdir()
    with open_source(path, temp_dir=temp) as source:
        assert source.path.parent == temp and source.input_path == path
        assert source.message_count > 0
    assert list(temp.iterdir()) == []


def test_a_killed_conversions_temporary_mcap_goes_with_the_next_run(tmp_path):
    """SIGKILL while a bag is open leaves its temporary MCAP; the next conversion of that bag
    into the folder removes it. A live run's copy is left alone."""
    import signal
    import subprocess

    path, _ = write_log(tmp_path, "rosbag2-sqlite3", cloud=_cloud(), n_sweeps=2)
    temp = tmp_path / "temp"
    temp.mkdir()
    code = ("import sys, time\n"
            "from readers.bags import open_source\n"
            f"s = open_source({str(path)!r}, temp_dir={str(temp)!r})\n"
            "print('open', flush=True)\n"
            "time.sleep(60)\n")
    root = Path(__file__).resolve().parents[1]
    runs = [subprocess.Popen([sys.executable, "-c", code], cwd=root, stdout=subprocess.PIPE,
                             text=True) for _ in range(2)]
    try:
        for run in runs:
            assert run.stdout.readline().strip() == "open"
        left = sorted(temp.iterdir())
        assert len(left) == 2
        runs[0].send_signal(signal.SIGKILL)
        runs[0].wait(timeout=30)
        with open_source(path, temp_dir=temp) as source:
            assert source.message_count > 0
            assert len(list(temp.iterdir())) == 2  # the live run's copy and this one
        (kept,) = temp.iterdir()
        assert f"-{runs[1].pid}." in kept.name
    finally:
        for run in runs:
            run.kill()
            run.wait(timeout=30)


def test_batch_finds_bags_in_a_folder(tmp_path):
    """A batch folder source lists its MCAP logs, ROS 1 bags and rosbag2 .db3 files."""
    write_log(tmp_path, "ros1-bag", cloud=_cloud(), n_sweeps=1)
    (tmp_path / "r2").mkdir()
    write_log(tmp_path / "r2", "rosbag2-sqlite3", cloud=_cloud(), n_sweeps=1)
    (tmp_path / "m").mkdir()
    write_log(tmp_path / "m", "ros1-mcap", cloud=_cloud(), n_sweeps=1)
    found = [Path(r.uri).relative_to(tmp_path).as_posix() for r in resolve_sources([tmp_path])]
    assert sorted(found) == ["drive.bag", "m/drive.mcap", "r2/drive/drive.db3"]


def test_a_split_rosbag2_folder_is_one_batch_log(tmp_path, weights):
    """A rosbag2 recording split into two .db3 files is one log of a batch: listed once by its
    folder, annotated whole (every sweep of both files, every message copied), its output
    named by the folder; a re-run does nothing, and a changed file redoes it."""
    from workbench.batch import BatchConfig, run_batch

    (tmp_path / "drives").mkdir()
    bag, _ = write_log(tmp_path / "drives", "rosbag2-sqlite3", cloud=_cloud(), n_sweeps=N_SWEEPS)
    parts = split_bag(bag, T0 + 2 * PERIOD_NS)
    (tmp_path / "drives" / "one").mkdir()
    write_log(tmp_path / "drives" / "one", "rosbag2-sqlite3", cloud=_cloud(), n_sweeps=2)
    found = [Path(r.uri).relative_to(tmp_path).as_posix()
             for r in resolve_sources([tmp_path / "drives"])]
    assert found == ["drives/drive", "drives/one/drive/drive.db3"]
    assert [r.uri for r in resolve_sources([str(tmp_path / "drives" / "*")])] == [str(bag)]

    cfg = BatchConfig(out=str(tmp_path / "out"), workers=1, weights=str(weights))
    report = run_batch([str(bag)], cfg)
    (job,) = report.jobs
    assert job["status"] == "done" and job["sweeps"] == N_SWEEPS
    out = Path(job["output"])
    assert out.name.startswith("drive.") and out.name.endswith(".motion.mcap")
    with open_source(bag) as source:
        expected = source.message_count
    with open(out, "rb") as f:
        copied = sum(1 for _, ch, _ in make_reader(f).iter_messages()
                     if not ch.topic.startswith("/motion/"))
    assert copied == expected
    assert run_batch([str(bag)], cfg).ran == 0
    with open(parts[1], "ab") as f:  # other bytes in the second file: another log
        f.write(b"\0" * 512)
    again = run_batch([str(bag)], cfg)
    assert again.ran == 1 and again.jobs[0]["key"] != job["key"]
