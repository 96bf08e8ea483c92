"""The shipped fast network (`--weights fast`): what it is, and that every command that takes
weights runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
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


def test_the_fast_network_on_onnx_runtime_publishes_what_torch_does(tmp_path) -> None:
    """The demo log's first 2 s, the network alone: the same sweeps, grids within 1e-4."""
    pytest.importorskip("onnxruntime")
    from workbench.annotate import AnnotateConfig, annotate_log
    from workbench.methods import Method
    from workbench.model import Runtime

    frames = {}
    for runtime in Runtime:
        got = []
        config = AnnotateConfig(method=Method.AMDNET, runtime=runtime, end_s=2.0, torch_threads=1)
        annotate_log(DEMO, tmp_path / f"{runtime.value}.motion.mcap", config=config,
                     weights="fast", on_frame=lambda s, f: got.append(f))
        frames[runtime] = got
    a, b = frames[Runtime.TORCH], frames[Runtime.ONNXRUNTIME]
    assert len(a) == len(b) >= 6
    assert max(float(np.abs(f.velocity).max()) for f in a) > 1.0  # something moves in it
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(fb.dynamic_prob, fa.dynamic_prob, atol=1e-4)
        sure = np.abs(fa.dynamic_prob - 0.5) > 1e-3
        np.testing.assert_allclose(fb.velocity[:, sure], fa.velocity[:, sure], atol=1e-4, rtol=1e-4)


def test_export_of_a_shipped_network_writes_here_not_into_the_package(tmp_path, monkeypatch) -> None:
    pytest.importorskip("onnxscript")
    monkeypatch.chdir(tmp_path)
    package = weights_path("fast").parent
    before = set(package.iterdir())
    done = CliRunner().invoke(app, ["export", "fast", "--format", "onnx"])
    assert done.exit_code == 0, done.output
    assert (tmp_path / "amdnet_rnn_fast.onnx").is_file()
    assert set(package.iterdir()) == before
