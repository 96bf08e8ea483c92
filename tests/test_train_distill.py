"""Distillation (`workbench.train.distill`, `train --teacher`): a student learns a teacher's grids
beside the labels, starts from the teacher's tensors where they fit, and a half-given setup is
refused."""

from __future__ import annotations

import json

import pytest
import torch

from workbench.errors import ConfigError
from workbench.grid import GridConfig
from workbench.model import AMDNet, AMDNetOutput, ModelConfig, load_checkpoint, save_checkpoint
from workbench.train import TrainConfig, train
from workbench.train.distill import distill_loss, init_from_teacher

from tests.test_train import _write_log

GRID = GridConfig.square(12.0)  # 120 cells a side: even, as the fast layout needs
WIDTHS = dict(grid=GRID, vfe_channels=(8, 8), bev_channels=8, hidden_channels=8,
              head_channels=8)


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "tiny.mcap"
    _write_log(path)
    return path


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    torch.manual_seed(0)
    model = AMDNet(ModelConfig(backbone_width=16, fpn_channels=16, **WIDTHS))
    return save_checkpoint(tmp_path_factory.mktemp("teacher") / "teacher.safetensors", model)


def _student_config() -> ModelConfig:
    return ModelConfig(state_stride=2, backbone_width=8, fpn_channels=8, **WIDTHS)


def test_the_loss_is_least_at_the_teacher() -> None:
    """With the teacher's own grids the velocity term is 0 and neither term pulls the student;
    moved off them, both grow and pull back."""
    g = torch.Generator().manual_seed(0)
    velocity = torch.randn(2, 2, 16, 16, generator=g)
    logit = torch.randn(2, 1, 16, 16, generator=g)
    keep = torch.ones(2, 16, 16, dtype=torch.bool)
    teacher = AMDNetOutput(velocity, logit)
    v, s = velocity.clone().requires_grad_(), logit.clone().requires_grad_()
    at = distill_loss(AMDNetOutput(v, s), teacher, keep)
    at.total.backward()
    assert at.vel.item() == 0.0
    assert v.grad.abs().max() < 1e-6 and s.grad.abs().max() < 1e-6
    off = distill_loss(AMDNetOutput(velocity + 0.5, logit - 1.0), teacher, keep)
    assert off.vel > 0.1 and off.seg > at.seg
    with pytest.raises(ValueError, match="differ"):
        distill_loss(AMDNetOutput(velocity[:, :, :8], logit[:, :, :8]), teacher, keep)


def test_a_student_starts_from_the_teacher_where_the_shapes_match(teacher) -> None:
    big, _ = load_checkpoint(teacher)
    student = AMDNet(_student_config())
    copied = init_from_teacher(student, big)
    ours, theirs = student.state_dict(), big.state_dict()
    assert any(k.startswith("encoder.vfe.") for k in copied)
    assert any(k.startswith("cell.") for k in copied)
    assert "backbone.layer1.0.conv1.weight" not in copied  # 8 wide against the teacher's 16
    for k in copied:
        assert torch.equal(ours[k], theirs[k])
    assert not torch.equal(ours["backbone.layer1.0.conv1.weight"][:, :, 0, 0],
                           theirs["backbone.layer1.0.conv1.weight"][:8, :8, 0, 0])


def test_training_with_a_teacher(tiny_log, teacher, tmp_path) -> None:
    """Two steps of a fast student on batches of 2: the loss log has the distillation terms, the
    checkpoint names its teacher and which tensors began as the teacher's; at step 0 those are
    the teacher's own."""
    kw = dict(batch_size=2, crop_m=8.0, checkpoint_every_steps=100, seed=1, num_threads=1,
              loss_sweeps=2, distill_weight=1.0, cache_dir=str(tmp_path / "cache"))
    r = train(TrainConfig(steps=2, **kw), [tiny_log], tmp_path / "run",
              model_config=_student_config(), progress=False, teacher_weights=teacher)
    assert all({"kd_vel", "kd_seg"} <= set(h) for h in r.history)
    assert all(h["kd_seg"] > 0 for h in r.history)
    model, meta = load_checkpoint(r.final_checkpoint)
    assert model.config.state_stride == 2 and meta["teacher_weights"] == teacher.name
    assert json.loads(meta["train_config"])["distill_weight"] == 1.0
    record = json.loads(meta["from_teacher"])
    assert "backbone.layer1.0.conv1.weight" in record["fresh"] and record["copied"] > 10
    start = train(TrainConfig(steps=0, **kw), [tiny_log], tmp_path / "start",
                  model_config=_student_config(), progress=False, teacher_weights=teacher)
    at_start, theirs = load_checkpoint(start.final_checkpoint)[0], load_checkpoint(teacher)[0]
    for k, v in at_start.state_dict().items():
        if k.startswith(("encoder.vfe.", "cell.")):
            assert torch.equal(v, theirs.state_dict()[k]), k


def test_a_resumed_run_keeps_its_teacher(tiny_log, teacher, tmp_path) -> None:
    """Resuming a distillation without its teacher, or a plain run with one, is refused."""
    kw = dict(batch_size=1, crop_m=8.0, checkpoint_every_steps=1, seed=1, num_threads=1,
              cache_dir=str(tmp_path / "cache"))
    train(TrainConfig(steps=1, distill_weight=1.0, **kw), [tiny_log], tmp_path / "kd",
          model_config=_student_config(), progress=False, teacher_weights=teacher)
    with pytest.raises(ConfigError, match="trained with teacher teacher.safetensors"):
        train(TrainConfig(steps=2, **kw), [tiny_log], tmp_path / "kd", resume=True,
              model_config=_student_config(), progress=False)
    r = train(TrainConfig(steps=2, distill_weight=1.0, **kw), [tiny_log], tmp_path / "kd",
              resume=True, model_config=_student_config(), progress=False,
              teacher_weights=teacher)
    assert r.steps == 2 and r.resumed_from == 1
    train(TrainConfig(steps=1, **kw), [tiny_log], tmp_path / "plain",
          model_config=_student_config(), progress=False)
    with pytest.raises(ConfigError, match="trained with teacher none"):
        train(TrainConfig(steps=2, distill_weight=1.0, **kw), [tiny_log], tmp_path / "plain",
              resume=True, model_config=_student_config(), progress=False,
              teacher_weights=teacher)


def test_a_teacher_must_read_the_students_inputs(tiny_log, teacher, tmp_path) -> None:
    cfg = TrainConfig(steps=1, batch_size=1, crop_m=8.0, distill_weight=1.0)
    other = ModelConfig(state_stride=2, point_features=("x", "y", "z"), **WIDTHS)
    with pytest.raises(ConfigError, match="same inputs"):
        train(cfg, [tiny_log], tmp_path / "run", model_config=other, progress=False,
              teacher_weights=teacher)


def test_half_a_distillation_setup_is_refused(tiny_log, teacher, tmp_path) -> None:
    cfg = TrainConfig(steps=1, batch_size=1, crop_m=8.0, distill_weight=1.0)
    with pytest.raises(ConfigError, match="teacher"):
        train(cfg, [tiny_log], tmp_path / "a", model_config=_student_config(), progress=False)
    with pytest.raises(ConfigError, match="no such teacher"):
        train(cfg, [tiny_log], tmp_path / "b", model_config=_student_config(), progress=False,
              teacher_weights=tmp_path / "missing.safetensors")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_cli_trains_a_student_of_a_given_layout(tiny_log, teacher, tmp_path) -> None:
    from typer.testing import CliRunner

    from workbench.cli import app

    args = ["train", str(tiny_log), "--batch", "1", "--sweeps", "2", "--crop-m", "8", "--steps",
            "1", "--quiet", "--set", "state_stride=2", "--set", "backbone_width=8",
            "--set", "fpn_channels=8", "--set", "vfe_channels=[8, 8]", "--set", "bev_channels=8",
            "--set", "hidden_channels=8", "--set", "head_channels=8"]
    ok = CliRunner().invoke(app, args + ["--out", str(tmp_path / "run"), "--teacher", str(teacher)])
    assert ok.exit_code == 0, ok.output
    model, _ = load_checkpoint(tmp_path / "run" / "final.safetensors")
    assert model.config.state_stride == 2 and model.config.vfe_channels == (8, 8)
    bad = CliRunner().invoke(app, args[:-14] + ["--out", str(tmp_path / "x"), "--set",
                                                "state_stride=3"])
    assert bad.exit_code == 2 and "state_stride must be 1 or 2" in bad.output
    typo = CliRunner().invoke(app, args[:-14] + ["--out", str(tmp_path / "y"), "--set", "widht=3"])
    assert typo.exit_code == 2 and "unknown ModelConfig keys" in typo.output
    for bad_value, said in (("state_stride=2.0", "state_stride must be 1 or 2"),
                            ("vfe_channels=8", "vfe_channels must be a list"),
                            ("point_features=x,y,z", "point_features must be a list"),
                            ("bev_channels=[8]", "invalid ModelConfig")):
        wrong = CliRunner().invoke(app, args[:-14] + ["--out", str(tmp_path / "z"), "--set",
                                                      bad_value])
        assert wrong.exit_code == 2 and said in wrong.output, (bad_value, wrong.output)


def test_a_student_keeps_its_teachers_inputs(tiny_log, tmp_path) -> None:
    """`--teacher` without --set for them: the student reads its teacher's inputs (here 8-bit
    intensities and a smaller grid), with only the --set fields changed."""
    from typer.testing import CliRunner

    from workbench.cli import app

    torch.manual_seed(1)
    teacher = save_checkpoint(tmp_path / "t.safetensors", AMDNet(ModelConfig(
        intensity_scale=255.0, backbone_width=16, fpn_channels=16, **WIDTHS)))
    done = CliRunner().invoke(app, ["train", str(tiny_log), "--batch", "1", "--sweeps", "2",
                                    "--crop-m", "8", "--steps", "1", "--quiet", "--out",
                                    str(tmp_path / "run"), "--teacher", str(teacher),
                                    "--set", "state_stride=2", "--set", "backbone_width=8"])
    assert done.exit_code == 0, done.output
    student, _ = load_checkpoint(tmp_path / "run" / "final.safetensors")
    c = student.config
    assert (c.intensity_scale, c.grid, c.vfe_channels) == (255.0, GRID, (8, 8))
    assert (c.state_stride, c.backbone_width, c.fpn_channels) == (2, 8, 16)


def test_a_crop_the_fast_layout_cannot_halve_is_refused_up_front(tiny_log, tmp_path) -> None:
    cfg = TrainConfig(steps=1, batch_size=1, crop_m=8.2)  # 41 cells
    with pytest.raises(ConfigError, match="41 cells.*multiple of 2"):
        train(cfg, [tiny_log], tmp_path / "run", model_config=_student_config(), progress=False)
    assert not (tmp_path / "run").exists()
