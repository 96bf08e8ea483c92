"""The command line as a new user meets it: exit codes, messages, help, and what is left on disk
and in the process table after a run that was stopped."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from typer.main import get_command
from typer.testing import CliRunner

from readers.writer import atomic_path
from tests._batch import write_checkpoint
from tests._readers import cloud_dtype, write_drive
from workbench import __version__
from workbench.cli import app
from workbench.errors import ConfigError, NotMcapError

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "demo.mcap"
AV2 = ROOT.parent / "shared" / "data" / "av2-sample"
WIDE = {"COLUMNS": "200"}


def _workbench(*args, cwd=None) -> subprocess.CompletedProcess:
    """`workbench ARGS` as the console script runs it (`cli.main`), in a child process."""
    return subprocess.run([sys.executable, "-m", "workbench.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, **WIDE})


def _start(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "workbench.cli", *map(str, args)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def _wait_for_temp(folder: Path, proc: subprocess.Popen) -> list[str]:
    """Blocks until the child has opened its output's temp file (a guard, not a timing check)."""
    deadline = time.monotonic() + 240
    while not _temps(folder):
        assert proc.poll() is None, f"the run ended first: {proc.stderr.read()}"
        assert time.monotonic() < deadline, "no temp file appeared"
        time.sleep(0.05)
    return _temps(folder)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> str:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt"))


@pytest.fixture
def drive(tmp_path) -> Path:
    """5 sweeps, 0.6 s of log: sweeps at 0.033 + 0.1 k s, no per-point time."""
    path = tmp_path / "drive.mcap"
    write_drive(path, n_sweeps=5)
    return path


# -- version, signals and temp files ------------------------------------------------------
def test_version_prints_the_version_and_exits_0():
    """`workbench --version` prints the version alone and exits 0."""
    r = _workbench("--version")
    assert (r.returncode, r.stdout.strip(), r.stderr) == (0, __version__, "")


def test_sigterm_during_annotate_cleans_up_as_ctrl_c_does(tmp_path):
    """SIGTERM mid-run ends annotate with 128 + 15 and leaves neither output nor temp file."""
    out = tmp_path / "demo.motion.mcap"
    proc = _start("annotate", DEMO, "-o", out, "--quiet")
    _wait_for_temp(tmp_path, proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    assert "Traceback" not in proc.stderr.read()
    assert sorted(os.listdir(tmp_path)) == []


def test_the_next_run_removes_the_temp_file_of_a_killed_run(tmp_path, drive, ckpt):
    """A run killed with SIGKILL leaves its temp file; the next run of that output removes it."""
    out = tmp_path / "out.motion.mcap"
    proc = _start("annotate", DEMO, "-o", out, "--quiet")
    left = _wait_for_temp(tmp_path, proc)
    proc.kill()
    proc.wait(timeout=60)
    proc.stderr.close()
    assert _temps(tmp_path) == left  # SIGKILL runs no cleanup
    r = _workbench("annotate", drive, "-o", out, "--weights", ckpt, "--quiet")
    assert r.returncode == 0, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["drive.mcap", "out.motion.mcap"]


def test_temp_files_of_live_owners_other_hosts_and_other_outputs_are_kept(tmp_path):
    """Only the dead owner's temp of this very output goes; the rest stay where they are."""
    host = socket.gethostname()
    dead = subprocess.Popen(["true"])  # a pid that has exited
    dead.wait()
    live = subprocess.Popen(["sleep", "60"])
    try:
        names = {
            "stale": f".log.mcap.{host}-{dead.pid}.abc123.tmp",
            "live": f".log.mcap.{host}-{live.pid}.abc123.tmp",
            "other host": f".log.mcap.elsewhere-{dead.pid}.abc123.tmp",
            "other output": f".log2.mcap.{host}-{dead.pid}.abc123.tmp",
            "not a temp": f".log.mcap.{host}-{dead.pid}.abc123.txt",
        }
        for name in names.values():
            (tmp_path / name).write_bytes(b"partial")
        with atomic_path(tmp_path / "log.mcap") as tmp:
            tmp.write_bytes(b"whole")
    finally:
        live.kill()
        live.wait()
    assert sorted(os.listdir(tmp_path)) == sorted(
        ["log.mcap", *(n for k, n in names.items() if k != "stale")])


# -- annotate's time window ---------------------------------------------------------------
def test_a_start_past_the_end_of_the_log_is_an_error_naming_its_span(drive, ckpt):
    """`--start 100` on a 0.6 s log is a ConfigError with the log's span; nothing is written."""
    r = CliRunner().invoke(app, ["annotate", str(drive), "--start", "100", "--weights", ckpt,
                                 "--quiet"])
    assert isinstance(r.exception, ConfigError)
    assert "no LiDAR sweep from 100 s to the end" in str(r.exception)
    assert "the log spans 0 to 0.600 s" in str(r.exception)
    assert sorted(os.listdir(drive.parent)) == ["drive.mcap"]


def test_a_window_between_two_sweeps_is_an_error_and_leaves_no_output(drive, ckpt):
    """A window inside the log that holds no sweep is the same error, after the pass."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the drive has no per-point time: untwist warns
        r = CliRunner().invoke(app, ["annotate", str(drive), "--start", "0.05", "--end", "0.1",
                                     "--weights", ckpt, "--quiet"])
    assert isinstance(r.exception, ConfigError)
    assert "no LiDAR sweep from 0.05 s to 0.1 s" in str(r.exception)
    assert "0.600 s" in str(r.exception)
    assert sorted(os.listdir(drive.parent)) == ["drive.mcap"]


# -- warnings -----------------------------------------------------------------------------
def test_warnings_are_one_line_each_in_the_cli_style(drive, ckpt):
    """No UserWarning, source path or code line: each warning is one `warning: ...` line, and
    the untwist one says why sweeps are used as measured, not that an untwist was asked."""
    r = _workbench("annotate", drive, "--weights", ckpt, "--quiet", "--json")
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert lines and all(line.startswith("warning: ") for line in lines), lines
    assert "UserWarning" not in r.stderr and ".py:" not in r.stderr
    untwist = [line for line in lines if "de-skewed" in line]
    assert len(untwist) == 1 and "no per-point time field" in untwist[0]
    assert "asked" not in untwist[0]


def test_info_calls_a_column_that_is_no_per_point_time_plain(tmp_path):
    """An Argoverse 2 style `offset_ns` column is listed as a plain column, not as a time."""
    fields = [("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 12),
              ("offset_ns", "<u4", 16)]
    cloud = np.zeros(64, cloud_dtype(fields, 20))
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    cloud["x"], cloud["y"], cloud["offset_ns"] = 10 * np.cos(ang), 10 * np.sin(ang), 1000
    write_drive(tmp_path / "av2like.mcap", n_sweeps=2, cloud=cloud)
    r = CliRunner().invoke(app, ["info", str(tmp_path / "av2like.mcap"), "--quick"], env=WIDE)
    assert r.exit_code == 0, r.output
    row = next(line for line in r.output.splitlines() if "per-point time" in line)
    assert "none: sweeps are used as measured" in row and "offset_ns: plain columns" in row


# -- batch --------------------------------------------------------------------------------
@pytest.fixture
def same_named_logs(tmp_path) -> list[Path]:
    """Two different logs, both `log.mcap`, deep in folders that differ only near the end."""
    deep = tmp_path / "fleet" / "vehicle-0042" / "2024-05-17" / "recordings"
    paths = [deep / side / "lidar" / "log.mcap" for side in ("north", "south")]
    for speed, p in zip((4.0, 6.0), paths):
        p.parent.mkdir(parents=True)
        write_drive(p, n_sweeps=2, speed=speed)
    return paths


def test_batch_dry_run_creates_no_out_folder(tmp_path, same_named_logs, ckpt):
    """`batch --dry-run` lists the plan and leaves --out uncreated."""
    r = CliRunner().invoke(app, ["batch", str(tmp_path / "fleet"), "--out", str(tmp_path / "out"),
                                 "--weights", ckpt, "--dry-run"], env=WIDE)
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "out").exists()


def test_batch_table_tells_same_named_logs_apart_and_json_keeps_full_paths(
        tmp_path, same_named_logs, ckpt):
    """The table shows each file name with the folders that set it apart (not the deep path
    they share); the JSON report has every input's full path."""
    args = ["batch", str(tmp_path / "fleet"), "--out", str(tmp_path / "out"), "--weights", ckpt,
            "--dry-run"]
    table = CliRunner().invoke(app, args, env={"COLUMNS": "120"})
    assert table.exit_code == 0, table.output
    cells = [line.split("│")[1].strip() for line in table.output.splitlines()
             if line.startswith("│")]
    assert cells == ["north/lidar/log.mcap", "south/lidar/log.mcap"]
    report = CliRunner().invoke(app, args + ["--json"], env=WIDE)
    assert sorted(j["input"] for j in json.loads(report.output)["jobs"]) == \
        [str(p) for p in same_named_logs]


def test_batch_without_out_is_a_one_line_error(drive):
    """A missing --out is one `error:` line and exit 2, like every other error (no panel)."""
    r = _workbench("batch", drive)
    assert r.returncode == 2
    assert r.stderr.splitlines() == ["error: missing option --out DIR: the output folder "
                                     "(local or s3://)"]
    assert r.stdout == ""


def test_usage_errors_are_one_line(drive):
    """A usage error (here a missing argument) is one `error:` line naming the help to read."""
    r = _workbench("annotate")
    assert r.returncode == 2
    [line] = r.stderr.splitlines()
    assert line.startswith("error: Missing argument 'log'. (see `") and "annotate --help`)" in line


# -- help ---------------------------------------------------------------------------------
def _help(*command) -> str:
    r = CliRunner().invoke(app, [*command, "--help"], env=WIDE)
    assert r.exit_code == 0, r.output
    return r.output


def _option_row(text: str, option: str) -> str:
    return next(line for line in text.splitlines()
                if line.startswith("│") and line[1:].lstrip().startswith(f"{option} "))


def _commands() -> list[tuple[str, ...]]:
    group = get_command(app)
    out = []
    for name, cmd in group.commands.items():
        sub = getattr(cmd, "commands", None)
        out += [(name, s) for s in sub] if sub else [(name,)]
    return out


def test_flags_show_no_value_type_in_help():
    """`--force` and `--help` are flags: no `<bool>` after them, as if they took a value."""
    text = _help("annotate")
    for flag in ("--force", "--quiet", "--no-untwist", "--help"):
        row = _option_row(text, flag)
        assert "<bool>" not in row, row
    assert "<float>" in _option_row(text, "--start")  # an option that takes a value keeps it


@pytest.mark.parametrize("command", _commands(), ids=" ".join)
def test_every_command_help_has_an_example(command):
    """Each command's help ends with an example of its use."""
    text = _help(*command)
    assert "Example" in text and f"workbench {' '.join(command)} " in text


def test_view_names_frame_indices_apart_from_annotates_seconds():
    """`view` takes --first-frame/--last-frame (indices); `--start` is annotate's, in seconds."""
    view = _help("view")
    assert "--first-frame" in view and "--last-frame" in view and "--start" not in view
    assert "Seconds after the log start" in _help("annotate")


def test_batch_help_marks_out_required():
    """`batch --help` says that --out is required."""
    assert "(required)" in _option_row(_help("batch"), "--out")


# -- view, import -------------------------------------------------------------------------
def test_view_of_a_text_file_says_it_is_not_mcap_and_nothing_else(tmp_path):
    """The not-MCAP error comes alone: no warning about ego poses before it."""
    (tmp_path / "text.mcap").write_text("hello, not a log\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = CliRunner().invoke(app, ["view", str(tmp_path / "text.mcap")])
    assert isinstance(r.exception, NotMcapError)
    assert [str(w.message) for w in caught] == []
    assert sorted(os.listdir(tmp_path)) == ["text.mcap"]


@pytest.mark.skipif(not AV2.is_dir(), reason=f"Argoverse 2 sample absent ({AV2})")
def test_import_av2_reports_the_sweeps_span_with_plurals(tmp_path):
    """Two sweeps 0.1 s apart read "over 0.10 s" (not the 16 s of poses); one reads "1 sweep"."""
    two = CliRunner().invoke(app, ["import", "av2", str(AV2 / "7fab2350"), "-o",
                                   str(tmp_path / "a.mcap")])
    assert two.exit_code == 0, two.output
    assert "2 sweeps, 198695 points over 0.10 s, ground truth for 2 sweeps" in two.output
    one = CliRunner().invoke(app, ["import", "av2", str(AV2 / "adcf7d18"), "-o",
                                   str(tmp_path / "b.mcap")])
    assert one.exit_code == 0, one.output
    assert ": 1 sweep, " in one.output and "ground truth for 1 sweep\n" in one.output
