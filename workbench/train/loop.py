"""`train(config, logs, out_dir)`: AMDNet training as the paper describes it (DESIGN.md §1).

Adam (lr 3e-4, weight decay 0.002) with step drops (StepLR), batches of 4 sequences of 5 sweeps
on random BEV crops, random rotation and scaling of each whole sequence, loss
`L_vel + 5 L_seg` (beta 100). Every step's sampling and torch seed come from (seed, step), so a
resumed run draws exactly the batches the uninterrupted run would have drawn.

Run folder: `train_config.json`, `loss.jsonl` (one record per step: step, loss, vel, seg, lr,
time_s), `checkpoints/` + `latest.json` (see `workbench.train.state`), `final.safetensors`.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from readers.groundtruth import LABELLED_CLASSES
from workbench.errors import ConfigError, OutputExistsError
from workbench.labels import DYNAMIC_THRESHOLD_MPS
from workbench.train.augment import (augment_boxes, augment_sequence, random_augmentation,
                                     similarity)
from workbench.train.batch import Batch, choose_crop, make_batch
from workbench.train.stretch import StretchConfig, stretch_vehicles
from workbench.train.confidence import confidence_weighted_loss
from workbench.train.dataset import (CacheSpec, LabelSet, LabelSource, LogCache, TrainingSet,
                                     cache_log)
from workbench.train.state import (latest_state, load_optimizer_state, prune_checkpoints,
                                   save_train_state)

__all__ = ["TrainConfig", "TrainResult", "train"]


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters (paper values where it gives them).

    `lr_step_steps` / `lr_gamma`: StepLR drops (the paper drops every 70k of 400k steps; it does
    not give the factor, 0.5 is ours). `grad_clip_norm` (0 = off) is ours too: a guard against
    the large early gradients of the beta = 100 BCE. `fixed_batch` trains on the batch of step 0
    at every step (overfitting one batch: a debugging and test mode).
    `cache_dir`: where logs are preprocessed (default `<out_dir>/cache`).
    `loss_sweeps`: the loss covers the last k sweeps of each sequence (1: the last one only;
    `num_sweeps - 1`: every sweep with a history), each step against its own sweep's labels, so
    that the model also learns what it must say after 2, 3, ... sweeps (a log's start, and the
    Argoverse 2 pair). Only for recurrent variants when above 1.
    `stretch_prob`: the chance that each moving labelled vehicle of a sequence is made truck- or
    bus-sized (`workbench.train.stretch`; 0 = off, the paper has no such augmentation).
    `background_velocity_weight`: weight of a velocity loss towards 0 on the static world's cells
    (`workbench.model.loss`; 0 = off, the paper's loss).
    `labels`: which logs the run takes (`LabelSet`): `gt` labelled logs, `pseudo` pseudo-label
    sidecars (`workbench pseudo-label`), `mixed` both; windows are drawn uniformly over all logs'
    windows, and the loss on a pseudo-labelled box's cells is weighted by its confidence
    (`workbench.train.confidence`).
    `distill_weight`: with a teacher checkpoint (`train(..., teacher_weights=)`), the weight of
    the distillation loss added to the labels' (`workbench.train.distill`; 0 = off);
    `distill_seg_weight` weighs its segmentation term against its velocity term.
    """

    steps: int = 400_000
    batch_size: int = 4
    num_sweeps: int = 5
    crop_m: float = 32.0
    lr: float = 3e-4
    lr_step_steps: int = 70_000
    lr_gamma: float = 0.5
    weight_decay: float = 0.002
    alpha: float = 5.0
    beta: float = 100.0
    dynamic_threshold_mps: float = DYNAMIC_THRESHOLD_MPS
    rotation_max_rad: float = math.pi
    scale_min: float = 0.95
    scale_max: float = 1.05
    mover_crop_prob: float = 0.5
    grad_clip_norm: float = 10.0
    checkpoint_every_steps: int = 1000
    keep_checkpoints: int = 3
    seed: int = 0
    device: str = "cpu"
    label_source: LabelSource = LabelSource.GT
    label_classes: tuple[str, ...] = LABELLED_CLASSES
    ignore_unlabelled_movers: bool = True
    fixed_batch: bool = False
    cache_dir: str | None = None
    num_threads: int = 0  # 0 = torch's default
    loss_sweeps: int = 1
    stretch_prob: float = 0.0
    background_velocity_weight: float = 0.0
    labels: LabelSet = LabelSet.GT
    distill_weight: float = 0.0
    distill_seg_weight: float = 100.0

    def __post_init__(self) -> None:
        if self.steps < 0 or self.batch_size < 1 or self.num_sweeps < 1:
            raise ConfigError(f"need steps >= 0, batch_size >= 1, num_sweeps >= 1; got "
                              f"{self.steps}, {self.batch_size}, {self.num_sweeps}")
        if not self.crop_m > 0 or not 0 < self.scale_min <= self.scale_max:
            raise ConfigError(f"need crop_m > 0 and 0 < scale_min <= scale_max; got {self.crop_m}, "
                              f"{self.scale_min}, {self.scale_max}")
        if self.checkpoint_every_steps < 1 or self.lr_step_steps < 1:
            raise ConfigError("checkpoint_every_steps and lr_step_steps must be >= 1")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"device must be cpu, cuda or cuda:N, got {self.device!r}")
        if not 1 <= self.loss_sweeps <= self.num_sweeps:
            raise ConfigError(f"loss_sweeps must be in [1, num_sweeps={self.num_sweeps}], got "
                              f"{self.loss_sweeps}")
        StretchConfig(prob=self.stretch_prob)  # validates it
        if not self.background_velocity_weight >= 0:
            raise ConfigError(f"background_velocity_weight must be >= 0, got "
                              f"{self.background_velocity_weight}")
        if (not self.label_classes or len(set(self.label_classes)) != len(self.label_classes)
                or not all(isinstance(c, str) and c for c in self.label_classes)):
            raise ConfigError(f"label_classes must be distinct, non-empty class names, got "
                              f"{self.label_classes!r}")
        if not isinstance(self.label_source, LabelSource):
            raise ConfigError(f"label_source must be a LabelSource, got {self.label_source!r}")
        if self.label_source is LabelSource.PSEUDO:
            raise ConfigError("label_source is for labelled logs (gt or detections); train on "
                              "pseudo-labels with labels=LabelSet.PSEUDO or MIXED")
        if not isinstance(self.labels, LabelSet):
            raise ConfigError(f"labels must be a LabelSet, got {self.labels!r}")
        if not (self.distill_weight >= 0 and self.distill_seg_weight >= 0):
            raise ConfigError(f"distill_weight and distill_seg_weight must be >= 0, got "
                              f"{self.distill_weight}, {self.distill_seg_weight}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["label_source"] = self.label_source.value
        d["labels"] = self.labels.value
        d["label_classes"] = list(self.label_classes)
        return d


@dataclass(frozen=True)
class TrainResult:
    steps: int  # the step counter at the end (total, across resumes)
    final_checkpoint: Path
    loss_log: Path
    last_loss: float
    seconds: float  # wall time of this call's steps
    seconds_per_step: float
    resumed_from: int = 0
    history: list[dict] = field(default_factory=list, repr=False)  # this call's loss records


def _batch(data: TrainingSet, grid, config: TrainConfig, step: int) -> Batch:
    """Step `step`'s batch: windows, augmentations, a crop chosen on the augmented boxes, then only
    the points that can fall in the crop are read, augmented, cropped and labelled."""
    rng = np.random.default_rng([config.seed, 0 if config.fixed_batch else step])
    picks = data.pick(rng, config.batch_size)
    augs = [random_augmentation(rng, config.rotation_max_rad, (config.scale_min, config.scale_max))
            for _ in picks]
    boxes = [augment_boxes(cache.boxes(end), *aug) for (cache, end), aug in zip(picks, augs)]
    crop = choose_crop(rng, grid, config.crop_m, boxes, mover_prob=config.mover_crop_prob,
                       dynamic_threshold_mps=config.dynamic_threshold_mps)
    centre = np.array([(crop.x_min_m + crop.x_max_m) / 2, (crop.y_min_m + crop.y_max_m) / 2, 0.0])
    reach = math.hypot(crop.x_max_m - crop.x_min_m, crop.y_max_m - crop.y_min_m) / 2 + crop.cell_m
    samples = []
    for (cache, end), (theta, scale) in zip(picks, augs):
        # The crop's circumscribed disc, taken back through M^-1 into the unaugmented frame.
        c = similarity(-theta, 1.0 / scale)[:3, :3] @ centre
        raw = cache.sample(end, data.T, disc=(float(c[0]), float(c[1]), reach / scale),
                           label_sweeps=data.label_sweeps)
        if config.stretch_prob > 0:
            idx = range(end - data.T + 1, end + 1)
            raw = stretch_vehicles(raw, [cache.boxes(s) for s in idx],
                                   [cache.box_ids(s) for s in idx], rng,
                                   StretchConfig(prob=config.stretch_prob))
        samples.append(augment_sequence(raw, theta, scale))
    return make_batch(samples, crop, dynamic_threshold_mps=config.dynamic_threshold_mps)


def _load_data(config: TrainConfig, model_config, logs: list[Path], out_dir: Path) -> TrainingSet:
    g = model_config.grid
    reach = math.hypot(max(abs(g.x_min_m), abs(g.x_max_m)), max(abs(g.y_min_m), abs(g.y_max_m)))
    spec = CacheSpec(
        point_features=tuple(model_config.point_features), label_source=config.label_source,
        label_classes=tuple(config.label_classes),
        # Rotation moves points from the grid's corners into it; scaling moves them in further.
        max_radius_m=reach / config.scale_min + g.cell_m,
        z_min_m=g.z_min_m / config.scale_min - 0.5, z_max_m=g.z_max_m / config.scale_min + 0.5,
        ignore_unlabelled_movers=config.ignore_unlabelled_movers,
        mover_threshold_mps=config.dynamic_threshold_mps,
    )
    cache_dir = Path(config.cache_dir) if config.cache_dir else out_dir / "cache"
    specs = _log_specs(config, logs, spec)
    caches = [LogCache(cache_log(p, cache_dir, s)) for p, s in zip(logs, specs)]
    return TrainingSet(caches, config.num_sweeps, label_sweeps=config.loss_sweeps)


def _log_specs(config: TrainConfig, logs: list[Path], spec: CacheSpec) -> list[CacheSpec]:
    """Each log's cache spec: a pseudo-label sidecar's reads its pseudo-labels, a labelled
    log's its `label_source`."""
    import dataclasses

    as_pseudo = dataclasses.replace(spec, label_source=LabelSource.PSEUDO)
    return [as_pseudo if s else spec for s in _label_kinds(config, logs)]


def _label_kinds(config: TrainConfig, logs: list[Path]) -> list[bool]:
    """Which logs are pseudo-label sidecars; a log of a kind that `config.labels` does not take
    is an error naming it."""
    from workbench.pseudo.sidecar import is_sidecar

    pseudo = [is_sidecar(p) for p in logs]
    wrong = {LabelSet.GT: [p for p, s in zip(logs, pseudo) if s],
             LabelSet.PSEUDO: [p for p, s in zip(logs, pseudo) if not s]}.get(config.labels, [])
    if wrong:
        what = ("pseudo-label sidecars (train them with --labels pseudo or mixed)"
                if config.labels is LabelSet.GT else
                "no pseudo-label sidecars (make them with `workbench pseudo-label`)")
        raise ConfigError(f"--labels {config.labels.value}: {', '.join(map(str, wrong[:3]))}"
                          f"{' ...' if len(wrong) > 3 else ''} are {what}")
    if config.labels is LabelSet.MIXED and (all(pseudo) or not any(pseudo)):
        raise ConfigError(f"--labels mixed needs both labelled logs and pseudo-label sidecars; "
                          f"got {'only sidecars' if all(pseudo) else 'no sidecar'}")
    return pseudo


def _read_log(path: Path, upto_step: int) -> list[dict]:
    """The loss records up to `upto_step` (a resumed run rewrites what came after)."""
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            if rec["step"] <= upto_step:
                out.append(rec)
    return out


def train(config: TrainConfig, logs: list[str | os.PathLike], out_dir: str | os.PathLike, *,
          model_config=None, resume: bool = False, progress: bool = True,
          init_weights: str | os.PathLike | None = None,
          teacher_weights: str | os.PathLike | None = None) -> TrainResult:
    """Train AMDNet on `logs` (MCAP with label boxes) into `out_dir` and return the result.

    `model_config`: the network to build (default `ModelConfig()`); on `resume` the network comes
    from the latest checkpoint and a different `model_config` is an error. Without `resume` an
    `out_dir` that already holds a run raises `OutputExistsError`. `init_weights`: a checkpoint
    that a new run starts from (fine-tuning; its config is the network's; ignored once the run
    has a checkpoint of its own, so a resumed fine-tune continues where it stopped).
    `teacher_weights`: a checkpoint to distil from (`config.distill_weight` > 0; give it again on
    `resume`); a fresh run without `init_weights` starts from the teacher's tensors wherever
    the student has a tensor of the same name and shape (`workbench.train.distill`).
    """
    from workbench.model import AMDNet, ModelConfig, load_checkpoint, save_checkpoint
    from workbench.model.loss import amdnet_loss

    out_dir = Path(out_dir)
    logs = [Path(p) for p in logs]
    if not logs:
        raise ConfigError("train needs at least one log")
    _label_kinds(config, logs)  # before the run folder is made
    if (config.distill_weight > 0) != (teacher_weights is not None):
        raise ConfigError("distillation needs both a teacher checkpoint (--teacher) and "
                          f"distill_weight > 0; got teacher {teacher_weights}, weight "
                          f"{config.distill_weight}")
    if teacher_weights is not None and not Path(teacher_weights).is_file():
        raise ConfigError(f"{teacher_weights}: no such teacher checkpoint")
    if config.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' asked for, but torch sees no CUDA device")
    previous_threads = torch.get_num_threads()
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    try:
        return _train(config, logs, out_dir, model_config, resume, progress,
                      None if init_weights is None else Path(init_weights),
                      None if teacher_weights is None else Path(teacher_weights))
    finally:
        torch.set_num_threads(previous_threads)  # a library call leaves the process as it was


def _train(config: TrainConfig, logs: list[Path], out_dir: Path, model_config, resume: bool,
           progress: bool, init_weights: Path | None, teacher_weights: Path | None) -> TrainResult:
    from workbench.model import AMDNet, ModelConfig, load_checkpoint, save_checkpoint
    from workbench.model.loss import amdnet_loss

    device = torch.device(config.device)

    state = latest_state(out_dir) if out_dir.is_dir() else None
    if state is not None and not resume:
        raise OutputExistsError(f"{out_dir} already holds a run (step {state.step}); pass "
                                "resume=True (--resume) to continue it or choose another folder")
    if state is not None or init_weights is not None:
        model, start_meta = load_checkpoint(state.model if state is not None else init_weights)
        if state is not None:  # a resumed run distils from the teacher it began with, or none
            began = start_meta.get("teacher_weights")
            asked = None if teacher_weights is None else teacher_weights.name
            if began != asked:
                raise ConfigError(f"{out_dir} was trained with teacher {began or 'none'}; resume "
                                  f"it with {'--teacher ' + began if began else 'no --teacher'}"
                                  f", not {'--teacher ' + asked if asked else 'none'}")
        if model_config is not None and model_config != model.config:
            ours, theirs = model_config.to_dict(), model.config.to_dict()
            diff = {k: (theirs[k], ours[k]) for k in ours if ours[k] != theirs[k]}
            raise ConfigError(f"{out_dir} was trained with another model config (field: "
                              f"(checkpoint, asked)): {diff}; resume with the checkpoint's "
                              "config or start a new run")
    else:
        torch.manual_seed(config.seed)  # the initial weights are part of the run's seed
        model = AMDNet(model_config or ModelConfig())
    teacher, from_teacher = None, None
    if teacher_weights is not None:
        from workbench.model.inference import optimize_for_inference
        from workbench.train.distill import distill_loss, init_from_teacher, load_teacher

        teacher = load_teacher(teacher_weights, device)
        model.config.check_grid(teacher.config.grid)
        if teacher.config.point_features != model.config.point_features:
            raise ConfigError(f"the teacher reads {teacher.config.point_features}, the network "
                              f"{model.config.point_features}: a teacher needs the same inputs")
        if state is None and init_weights is None:
            copied = init_from_teacher(model, teacher)
            fresh = sorted(set(model.state_dict()) - set(copied))
            from_teacher = json.dumps({"copied": len(copied), "fresh": fresh})
        teacher = optimize_for_inference(teacher)  # the same outputs, folded and faster
    model_config = model.config
    _check_crop(config, model_config)
    if config.loss_sweeps > 1 and not model_config.variant.is_recurrent:
        raise ConfigError(f"loss_sweeps={config.loss_sweeps} needs a recurrent variant, got "
                          f"{model_config.variant.value}")
    model.to(device).train()

    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=config.lr_step_steps,
                                                gamma=config.lr_gamma)
    start = 0
    if state is not None:
        start = load_optimizer_state(state.optim, optimizer, scheduler)
        # The schedule follows this call's config (a resumed run may extend `steps` and its drops):
        # lr = lr0 * gamma ** (step // step_size), whatever the checkpoint's schedule was.
        scheduler.step_size, scheduler.gamma = config.lr_step_steps, config.lr_gamma
        scheduler.base_lrs = [config.lr for _ in optimizer.param_groups]
        for group in optimizer.param_groups:
            group["lr"] = config.lr * config.lr_gamma ** (start // config.lr_step_steps)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "train_config.json").write_text(json.dumps(config.to_dict(), indent=1))
    log_path = out_dir / "loss.jsonl"
    kept = _read_log(log_path, start)
    log_path.write_text("".join(json.dumps(r) + "\n" for r in kept))

    data = _load_data(config, model_config, logs, out_dir)
    meta = {"train_config": json.dumps(config.to_dict(), sort_keys=True),
            "logs": json.dumps([p.name for p in logs])}
    if init_weights is not None:
        meta["init_weights"] = init_weights.name
    if teacher_weights is not None:
        meta["teacher_weights"] = teacher_weights.name
    if from_teacher is not None:  # which tensors began as the teacher's, which from scratch
        meta["from_teacher"] = from_teacher
    history: list[dict] = []
    t0 = time.perf_counter()
    with _progress(progress, start, config.steps) as advance, open(log_path, "a") as log_file:
        for step in range(start + 1, config.steps + 1):
            torch.manual_seed(config.seed * 1_000_003 + step)
            batch = _batch(data, model_config.grid, config, step).to(device)
            out = _forward(model, batch)
            if batch.weight is None:
                parts = amdnet_loss(out, batch.labels, alpha=config.alpha, beta=config.beta,
                                    background_weight=config.background_velocity_weight)
            else:  # pseudo-labels in the batch: each box's cells weighted by its confidence
                parts = confidence_weighted_loss(
                    out, batch.labels, batch.weight, alpha=config.alpha, beta=config.beta,
                    background_weight=config.background_velocity_weight)
            rec_extra = {}
            if teacher is not None:
                with torch.no_grad():
                    teacher_out = _forward(teacher, batch)
                kd = distill_loss(out, teacher_out, ~batch.labels.ignore.bool(),
                                  seg_weight=config.distill_seg_weight)
                parts = parts._replace(total=parts.total + config.distill_weight * kd.total)
                rec_extra = {"kd_vel": kd.vel.item(), "kd_seg": kd.seg.item()}
            optimizer.zero_grad(set_to_none=True)
            parts.total.backward()
            if config.grad_clip_norm > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            scheduler.step()
            rec = {"step": step, "loss": parts.total.item(), "vel": parts.vel.item(),
                   "seg": parts.seg.item(), **rec_extra, "lr": lr,
                   "time_s": time.perf_counter() - t0}
            history.append(rec)
            log_file.write(json.dumps(rec) + "\n")
            log_file.flush()
            advance(rec)
            if step % config.checkpoint_every_steps == 0 or step == config.steps:
                save_train_state(out_dir, step, model, optimizer, scheduler, meta)
                prune_checkpoints(out_dir, config.keep_checkpoints)
    seconds = time.perf_counter() - t0
    final_step = max(start, config.steps)
    final = save_checkpoint(out_dir / "final.safetensors", model,
                            metadata={**meta, "step": str(final_step)})
    n = len(history)
    return TrainResult(
        steps=final_step, final_checkpoint=final, loss_log=log_path,
        last_loss=history[-1]["loss"] if history else float("nan"), seconds=seconds,
        seconds_per_step=seconds / n if n else float("nan"), resumed_from=start, history=history)


def _check_crop(config: TrainConfig, model_config) -> None:
    """A network whose state is on coarser cells needs crops of a multiple of its stride."""
    g, stride = model_config.grid, model_config.state_stride
    cropped = config.crop_m <= min(g.x_max_m - g.x_min_m, g.y_max_m - g.y_min_m)  # choose_crop
    cells = round(config.crop_m / g.cell_m)
    if cropped and cells % stride:
        raise ConfigError(f"crop_m {config.crop_m} m is {cells} cells; a network with "
                          f"state_stride {stride} needs a multiple of {stride} cells (e.g. "
                          f"{(cells + 1) * g.cell_m:g} m)")


def _forward(model, batch: Batch):
    """The model's grids for the batch's labelled sweeps, in `batch.labels`' order."""
    if batch.label_sweeps == 1:
        return model(batch.points, batch.batch_index, batch.world_from_sensor, batch.grid)
    out = model(batch.points, batch.batch_index, batch.world_from_sensor, batch.grid,
                steps=batch.label_sweeps)  # (B, k, ...)
    return type(out)(*(y.flatten(0, 1) for y in out))  # (B * k, ...)


class _progress:
    """A rich progress bar showing the loss, or nothing when disabled."""

    def __init__(self, enabled: bool, start: int, total: int) -> None:
        self.enabled, self.start, self.total = enabled, start, total

    def __enter__(self):
        if not self.enabled:
            return lambda rec: None
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        self._p = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("{task.description}"), TimeElapsedColumn(),
                           TimeRemainingColumn())
        self._p.__enter__()
        task = self._p.add_task("", total=self.total, completed=self.start)

        def advance(rec: dict) -> None:
            self._p.update(task, advance=1, description=(
                f"loss {rec['loss']:.3f} vel {rec['vel']:.3f} seg {rec['seg']:.3f} "
                f"lr {rec['lr']:.1e}"))
        return advance

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self._p.__exit__(*exc)
