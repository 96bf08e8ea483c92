"""`annotate --runtime onnxruntime` publishes what the torch runtime publishes, within the
exported graph's tolerance, and the runtime is no part of a batch job's key."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.model_helpers import small_model
from workbench import cli
from workbench.annotate import AnnotateConfig, annotate_log
from workbench.batch.jobs import config_json
from workbench.methods import Method
from workbench.model import Runtime, save_checkpoint
from workbench.odometry import EgoMotionConfig, PoseMode
from workbench.sim import preset_config, simulate_log

pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_onnxruntime_annotates_like_torch(tmp_path, tmp_path_factory, monkeypatch):
    """Same sweeps, same resets, grids within 1e-4 (masks compared where p is not at 0.5)."""
    # The graph cache and the network of test_model_export.py: one export for both files.
    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "onnx-cache"))
    log = simulate_log(preset_config("demo", seed=1, duration_s=0.5), tmp_path / "drive.mcap")
    assert log.sweeps >= 4
    weights = save_checkpoint(tmp_path / "small.safetensors", small_model(seed=3))
    frames = {}
    for runtime in Runtime:
        config = AnnotateConfig(method=Method.AMDNET, runtime=runtime,
                                ego_motion=EgoMotionConfig(mode=PoseMode.LOGGED))
        got = []
        annotate_log(tmp_path / "drive.mcap", tmp_path / f"{runtime.value}.motion.mcap",
                     config=config, weights=weights, on_frame=lambda s, f: got.append(f))
        frames[runtime] = got
    a, b = frames[Runtime.TORCH], frames[Runtime.ONNXRUNTIME]
    assert len(a) == len(b) == log.sweeps
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(fb.dynamic_prob, fa.dynamic_prob, atol=1e-4)
        sure = np.abs(fa.dynamic_prob - 0.5) > 1e-3
        np.testing.assert_allclose(fb.velocity[:, sure], fa.velocity[:, sure], atol=1e-4, rtol=1e-4)


def test_the_runtime_is_not_part_of_a_batch_jobs_key():
    """A batch resumed with the other runtime keeps its finished logs (outputs agree to 1e-4)."""
    config = AnnotateConfig()
    other = dataclasses.replace(config, runtime=Runtime.ONNXRUNTIME)
    assert config_json(config) == config_json(other)


def test_cli_refuses_an_unknown_runtime(tmp_path, capsys):
    """`--runtime` takes torch or onnxruntime; anything else is a usage error naming both."""
    with pytest.raises(SystemExit) as e:
        cli.app(["annotate", str(tmp_path / "x.mcap"), "--runtime", "tensorrt"],
                prog_name="workbench")
    assert e.value.code == 2
    assert "torch or onnxruntime" in capsys.readouterr().err


def test_an_onnx_graph_is_part_of_a_batch_jobs_key(tmp_path):
    """Another graph (an int8 copy) computes other outputs: a batch resumed with it redoes the
    logs. With its digest the key holds the graph's bytes, not its path."""
    config = dataclasses.replace(AnnotateConfig(), runtime=Runtime.ONNXRUNTIME)
    other = dataclasses.replace(config, onnx_graph=tmp_path / "int8.onnx")
    moved = dataclasses.replace(config, onnx_graph=tmp_path / "moved" / "int8.onnx")
    assert config_json(config) != config_json(other)
    assert str(tmp_path / "int8.onnx") in config_json(other)
    assert config_json(other, "a" * 64) == config_json(moved, "a" * 64)
    assert config_json(other, "a" * 64) != config_json(other, "b" * 64)
    assert "tmp" not in config_json(other, "a" * 64)
