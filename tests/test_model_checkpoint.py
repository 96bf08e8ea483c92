"""Checkpoints (model/checkpoint.py): safetensors with the config inside, strict loading."""

from __future__ import annotations

import json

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
