"""The shipped fast network (`--weights fast`): what it is, and that every command that takes
weights runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from workbench.cli import app
from workbench.model import checkpoint_sha256, load_checkpoint, weights_path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "demo.mcap"


def test_the_fast_network_is_the_distilled_stride_2_layout() -> None:
    fast, meta = load_checkpoint(weights_path("fast"))
    default, _ = load_checkpoint(weights_path("default"))
    c, d = fast.config, default.config
    assert c.state_stride == 2 and d.state_stride == 1
    assert c.backbone_width < d.backbone_width
    # The same inputs and outputs as the default network: a drop-in for annotate.
    assert (c.grid, c.point_features, c.intensity_scale, c.seg_threshold) == \
        (d.grid, d.point_features, d.intensity_scale, d.seg_threshold)
    assert meta["teacher_weights"] == weights_path("default").name
    assert sum(p.numel() for p in fast.parameters()) < sum(p.numel() for p in default.parameters()) / 2


def test_annotate_runs_the_fast_network_and_records_it(tmp_path) -> None:
    out = tmp_path / "demo.motion.mcap"
    done = CliRunner().invoke(app, ["annotate", str(DEMO), "-o", str(out), "--weights", "fast",
                                    "--end", "2.0", "--json", "--threads", "1"])
    assert done.exit_code == 0, done.output
    summary = json.loads(done.output[done.output.index("{"):])
    assert summary["sweeps"] >= 6 and summary["network"] == "amdnet_rnn_fast.safetensors"

    from mcap.reader import make_reader

    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    recorded = json.dumps(meta)
    assert checkpoint_sha256(weights_path("fast")) in recorded
    assert checkpoint_sha256(weights_path("default")) not in recorded


def test_a_missing_network_name_says_what_exists(tmp_path) -> None:
    done = subprocess.run([sys.executable, "-m", "workbench.cli", "annotate", str(DEMO), "-o",
                           str(tmp_path / "x.mcap"), "--weights", "fastest", "--end", "0.5"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "fastest" in done.stderr and "default, fast" in done.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_the_fast_network_runs_on_onnx_runtime(tmp_path) -> None:
    pytest.importorskip("onnxruntime")
    out = tmp_path / "demo.motion.mcap"
    done = CliRunner().invoke(app, ["annotate", str(DEMO), "-o", str(out), "--weights", "fast",
                                    "--runtime", "onnxruntime", "--end", "2.0", "--threads", "1"])
    assert done.exit_code == 0, done.output


def test_export_of_a_shipped_network_writes_here_not_into_the_package(tmp_path, monkeypatch) -> None:
    pytest.importorskip("onnxscript")
    monkeypatch.chdir(tmp_path)
    package = weights_path("fast").parent
    before = set(package.iterdir())
    done = CliRunner().invoke(app, ["export", "fast", "--format", "onnx"])
    assert done.exit_code == 0, done.output
    assert (tmp_path / "amdnet_rnn_fast.onnx").is_file()
    assert set(package.iterdir()) == before
