"""Checkpoints (model/checkpoint.py): safetensors with the config inside, strict loading."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from workbench.errors import CheckpointError
from workbench.model import checkpoint as ckpt
from workbench.model import Variant, load_checkpoint, load_extra_tensors, save_checkpoint

from tests.model_helpers import small_model


def test_round_trip_restores_config_weights_and_metadata(tmp_path):
    """A saved model loads back with the same config, identical weights and its metadata."""
    model = small_model(Variant.CONV3D)
    path = save_checkpoint(tmp_path / "m.safetensors", model, metadata={"steps": "12"})
    loaded, meta = load_checkpoint(path)
    assert loaded.config == model.config
    assert meta["steps"] == "12" and json.loads(meta["model_config"])["variant"] == "3dconv"
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    assert not loaded.training


def test_extra_tensors_round_trip(tmp_path):
    """extra_tensors are stored beside the weights and read back by name."""
    path = save_checkpoint(tmp_path / "m.safetensors", small_model(),
                           extra_tensors={"adam.step": torch.tensor([3.0])})
    assert torch.equal(load_extra_tensors(path)["adam.step"], torch.tensor([3.0]))
    load_checkpoint(path)  # extras do not count as unexpected keys


def test_mismatched_checkpoint_names_the_keys(tmp_path):
    """Missing, unexpected and shape-mismatched keys are all named in the error."""
    path = save_checkpoint(tmp_path / "m.safetensors", small_model())
    tensors = load_file(str(path))
    with safe_open(str(path), "pt") as f:  # keep the original metadata (the config)
        meta = f.metadata()
    del tensors["heads.velocity.skip.weight"]
    tensors["not.a.weight"] = torch.zeros(1)
    tensors["heads.segmentation.up.bias"] = torch.zeros(7)
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata=meta)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(bad)
    msg = str(err.value)
    assert "heads.velocity.skip.weight" in msg and "not.a.weight" in msg
    assert "heads.segmentation.up.bias" in msg and "(7,)" in msg


def test_file_without_config_is_rejected(tmp_path):
    """A safetensors file without model_config is not an AMDNet checkpoint."""
    path = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(path))
    with pytest.raises(CheckpointError, match="model_config"):
        load_checkpoint(path)


def test_garbage_file_is_a_checkpoint_error(tmp_path):
    """A file that is not safetensors raises CheckpointError, never unpickles."""
    path = tmp_path / "x.safetensors"
    path.write_bytes(b"\x80\x04not a safetensors file")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(path)


def test_sha256_changes_with_the_weights(tmp_path):
    """checkpoint_sha256 is the file's hash: equal for equal files, different otherwise."""
    a = save_checkpoint(tmp_path / "a.safetensors", small_model(seed=0))
    b = save_checkpoint(tmp_path / "b.safetensors", small_model(seed=0))
    c = save_checkpoint(tmp_path / "c.safetensors", small_model(seed=1))
    assert ckpt.checkpoint_sha256(a) == ckpt.checkpoint_sha256(b) != ckpt.checkpoint_sha256(c)
    assert len(ckpt.checkpoint_sha256(a)) == 64


def test_missing_default_weights_say_what_to_do(tmp_path, monkeypatch):
    """load_default_model without the shipped file raises CheckpointError naming the path."""
    monkeypatch.setattr(ckpt, "default_weights_path", lambda: tmp_path / "none.safetensors")
    with pytest.raises(CheckpointError, match="none.safetensors.*workbench train"):
        ckpt.load_default_model()


def test_reserved_metadata_keys_are_refused(tmp_path):
    """User metadata cannot overwrite the stored config."""
    with pytest.raises(Exception, match="reserved"):
        save_checkpoint(tmp_path / "m.safetensors", small_model(), metadata={"model_config": "{}"})


def test_average_is_the_mean_of_the_weights(tmp_path):
    """Float tensors (BN statistics included) are the element-wise mean; integer counters come
    from the last checkpoint; the sources are recorded in the metadata."""
    from workbench.model import average_checkpoints

    models = [small_model(seed=s) for s in (0, 1, 2)]
    for i, m in enumerate(models):
        for mod in m.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.num_batches_tracked.fill_(10 * (i + 1))
    paths = [save_checkpoint(tmp_path / f"step_{i}.safetensors", m, metadata={"step": str(100 * i)})
             for i, m in enumerate(models)]
    out = average_checkpoints(paths, tmp_path / "avg.safetensors")
    avg, meta = load_checkpoint(out)
    states = [m.state_dict() for m in models]
    checked = 0
    for k, v in avg.state_dict().items():
        if v.is_floating_point():
            expected = sum(s[k].double() for s in states) / 3
            torch.testing.assert_close(v, expected.float(), rtol=0, atol=1e-6)
            assert not torch.equal(v, states[0][k]) or torch.equal(states[0][k], states[1][k])
            checked += 1
        else:
            assert torch.equal(v, states[2][k]) and int(v.max()) in (0, 30), k
    assert checked > 10 and any("running_var" in k for k in avg.state_dict())
    sources = json.loads(meta["averaged_from"])
    assert [s["file"] for s in sources] == [p.name for p in paths]
    assert [s["step"] for s in sources] == ["0", "100", "200"] and meta["step"] == "200"


def test_average_refuses_what_cannot_be_averaged(tmp_path):
    """Different networks, one checkpoint, the same file twice, an existing or input output."""
    from workbench.errors import ConfigError, OutputExistsError
    from workbench.model import average_checkpoints

    a = save_checkpoint(tmp_path / "a.safetensors", small_model(seed=0))
    b = save_checkpoint(tmp_path / "b.safetensors", small_model(seed=1))
    wide = save_checkpoint(tmp_path / "wide.safetensors", small_model(head_channels=16))
    with pytest.raises(CheckpointError, match="another network"):
        average_checkpoints([a, wide], tmp_path / "x.safetensors")
    with pytest.raises(ConfigError, match="at least two"):
        average_checkpoints([a], tmp_path / "x.safetensors")
    with pytest.raises(ConfigError, match="named twice"):
        average_checkpoints([a, tmp_path / "." / "a.safetensors"], tmp_path / "x.safetensors")
    with pytest.raises(ConfigError, match="one of the inputs"):
        average_checkpoints([a, b], b, overwrite=True)
    (tmp_path / "exists.safetensors").write_bytes(b"keep me")
    with pytest.raises(OutputExistsError):
        average_checkpoints([a, b], tmp_path / "exists.safetensors")
    assert (tmp_path / "exists.safetensors").read_bytes() == b"keep me"
    average_checkpoints([a, b], tmp_path / "exists.safetensors", overwrite=True)
    load_checkpoint(tmp_path / "exists.safetensors")


def test_average_weights_command(tmp_path):
    """`workbench average-weights A B -o OUT` writes a loadable average; a bad input exits 2
    with the reason and no traceback."""
    from typer.testing import CliRunner

    from workbench.cli import app

    a = save_checkpoint(tmp_path / "a.safetensors", small_model(seed=0))
    b = save_checkpoint(tmp_path / "b.safetensors", small_model(seed=1))
    r = CliRunner().invoke(app, ["average-weights", str(a), str(b), "-o", str(tmp_path / "m.safetensors")])
    assert r.exit_code == 0, r.output
    assert "mean of 2 checkpoints" in r.output
    load_checkpoint(tmp_path / "m.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "average-weights", str(a),
                        str(tmp_path / "junk.safetensors"), "-o", str(tmp_path / "n.safetensors")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "junk.safetensors" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "n.safetensors").exists()


def test_weights_name_a_shipped_network_or_a_file(tmp_path, monkeypatch):
    """`--weights` takes a path or a shipped network's name; a file of that name here wins."""
    from pathlib import Path

    from workbench.model import SHIPPED_WEIGHTS, default_weights_path, weights_path

    assert weights_path(None) == weights_path("default") == default_weights_path()
    fast = weights_path("fast")
    assert fast.parent == default_weights_path().parent and fast.name == SHIPPED_WEIGHTS["fast"]
    monkeypatch.chdir(tmp_path)
    assert weights_path("runs/a.safetensors") == Path("runs/a.safetensors")
    (tmp_path / "fast").write_bytes(b"")
    assert weights_path("fast") == Path("fast")
