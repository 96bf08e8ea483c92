"""`workbench train --labels pseudo|mixed`: pseudo-label sidecars as training data, and the
confidence-weighted loss."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests._pseudo_logs import simulate
from tests.model_helpers import small_config
from workbench.errors import ConfigError
from workbench.grid import GridConfig
from workbench.labels import LabelBoxes, Labels
from workbench.model import AMDNet, save_checkpoint
from workbench.model.loss import amdnet_loss
from workbench.pseudo import pseudo_label_log
from workbench.train import LabelSet, TrainConfig, train
from workbench.train.confidence import box_weight_grid, confidence_weighted_loss

WORKBENCH = [sys.executable, "-c", "from workbench.cli import main; main()"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A simulated log, the sidecar of another one, and a tiny network's checkpoint."""
    folder = tmp_path_factory.mktemp("train-pseudo")
    sim_log, unlabelled = simulate(folder, seeds=(5, 6), duration_s=0.6)
    side = folder / "drive-6.pseudo.mcap"
    pseudo_label_log(unlabelled, side)
    torch.manual_seed(0)
    init = save_checkpoint(folder / "tiny.safetensors",
                           AMDNet(small_config(grid=GridConfig.square(8.0))))
    return sim_log, side, init


def _config(labels: str, steps: int = 2) -> TrainConfig:
    return TrainConfig(steps=steps, batch_size=1, num_sweeps=3, crop_m=8.0,
                       checkpoint_every_steps=1, labels=LabelSet(labels))


def test_labels_pseudo_trains_from_init_on_the_command_line(data, tmp_path):
    """`train SIDECAR --labels pseudo --init CKPT`: two steps, checkpoints, a finite loss."""
    _, side, init = data
    out = tmp_path / "run"
    r = subprocess.run([*WORKBENCH, "train", str(side), "--labels", "pseudo", "--init", str(init),
                        "-o", str(out), "--steps", "2", "--batch", "1", "--sweeps", "3",
                        "--crop-m", "8", "--checkpoint-every", "1", "--quiet"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    steps = [json.loads(line) for line in (out / "loss.jsonl").read_text().splitlines()]
    assert [s["step"] for s in steps] == [1, 2] and all(np.isfinite(s["loss"]) for s in steps)
    assert (out / "final.safetensors").is_file() and list((out / "checkpoints").iterdir())
    assert json.loads((out / "train_config.json").read_text())["labels"] == "pseudo"


def test_labels_mixed_trains_and_resumes(data, tmp_path):
    """A sidecar beside a simulated log: two steps, then a resume to the third."""
    sim_log, side, init = data
    out = tmp_path / "run"
    first = train(_config("mixed"), [side, sim_log], out, progress=False, init_weights=init)
    assert first.steps == 2 and all(np.isfinite(h["loss"]) for h in first.history)
    more = train(_config("mixed", steps=3), [side, sim_log], out, progress=False,
                 init_weights=init, resume=True)
    assert more.resumed_from == 2 and [h["step"] for h in more.history] == [3]


def test_labels_gt_refuses_a_sidecar_and_pseudo_a_labelled_log(data, tmp_path):
    """A log of the wrong kind for the label set is an error naming it; no run folder is made."""
    sim_log, side, init = data
    with pytest.raises(ConfigError, match=f"{side.name}.*--labels pseudo"):
        train(_config("gt"), [side], tmp_path / "a", progress=False, init_weights=init)
    with pytest.raises(ConfigError, match=f"{sim_log.name}.*pseudo-label"):
        train(_config("pseudo"), [sim_log], tmp_path / "b", progress=False, init_weights=init)
    with pytest.raises(ConfigError, match="mixed needs both"):
        train(_config("mixed"), [side], tmp_path / "c", progress=False, init_weights=init)
    assert not any((tmp_path / n).exists() for n in "abc")


def _labels(rng, B, H, W) -> Labels:
    known = torch.from_numpy(rng.random((B, H, W)) < 0.3)
    velocity = torch.from_numpy(rng.normal(size=(B, 2, H, W)).astype(np.float32)) * known
    dynamic = (known & torch.from_numpy(rng.random((B, H, W)) < 0.5)).float()
    return Labels(velocity=velocity, known=known, dynamic=dynamic,
                  ignore=torch.from_numpy(rng.random((B, H, W)) < 0.1),
                  background=~known)


class _Out:
    def __init__(self, rng, B, H, W):
        self.velocity = torch.from_numpy(rng.normal(size=(B, 2, H, W)).astype(np.float32))
        self.seg_logit = torch.from_numpy(rng.normal(size=(B, 1, H, W)).astype(np.float32))


def test_weights_of_one_give_the_paper_loss():
    """With every cell weighing 1 the weighted loss is `amdnet_loss`, background term included."""
    rng = np.random.default_rng(0)
    out, lab = _Out(rng, 2, 6, 7), _labels(rng, 2, 6, 7)
    ones = torch.ones(2, 6, 7)
    for bg in (0.0, 0.5):
        a = amdnet_loss(out, lab, background_weight=bg)
        b = confidence_weighted_loss(out, lab, ones, background_weight=bg)
        for x, y in zip(a, b):
            torch.testing.assert_close(x, y)


def test_a_doubtful_cell_teaches_less():
    """Halving a cell's weight halves its share of the loss; a zero weight removes it."""
    rng = np.random.default_rng(1)
    out, lab = _Out(rng, 1, 4, 4), _labels(rng, 1, 4, 4)
    w = torch.ones(1, 4, 4)
    full = confidence_weighted_loss(out, lab, w).total
    w0 = w.clone()
    w0[:] = 0
    assert confidence_weighted_loss(out, lab, w0).total.item() == 0.0
    half = confidence_weighted_loss(out, lab, w * 0.5).total
    torch.testing.assert_close(half, full * 0.5)


def test_box_weight_grid_paints_each_boxs_confidence_on_its_footprint():
    """Cells inside a box get its weight, every other cell 1."""
    grid = GridConfig.square(4.0)
    boxes = LabelBoxes(center=np.array([[1.0, 1.0, 0.0]]), size=np.array([[1.1, 0.7, 1.0]]),
                       yaw=np.array([0.0]), velocity=np.array([[3.0, 0.0]]),
                       yaw_rate=np.zeros(1))
    w = box_weight_grid(grid, boxes, np.array([0.25]))
    assert set(np.unique(w)) == {0.25, 1.0}
    assert (w == 0.25).sum() == 6 * 4  # the 0.2 m cells whose centres a 1.1 x 0.7 m box covers
