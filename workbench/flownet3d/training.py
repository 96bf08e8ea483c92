"""Training FlowNet3D on labelled logs: pairs of consecutive sweeps with their point-flow ground
truth cached once per log, then a resumable loop (checkpoints in the layout of
`workbench.train.state`).

The pairs are read through eval's own loop (`workbench.eval.evaluate` with a method that only
records its frames), so the training input is made by the same reader, ground truth, untwisting
and `inputs.pair_input` as the evaluated one. Per pair the cache keeps at most `cache_points`
random kept points of each cloud. The target is the backward flow `-v dt` of the current points
(NaN where the ground truth is unknown; those points are left out of the loss).

Loss: the authors' L2, the mean over labelled points of |flow - target|^2 (without their
cycle-consistency term). Adam; the learning rate halves at the `lr_drops` fractions of the run.
Augmentation: the random subsample of every step and a mirror of y (points and flow) with
probability one half. The sampling of step k depends on (seed, k) alone, so a resumed run draws
what an uninterrupted one would have.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from workbench.errors import InputError
from workbench.flownet3d.checkpoint import load_flownet3d, save_flownet3d
from workbench.flownet3d.inputs import backward_flow, pair_input, subsample
from workbench.flownet3d.model import FlowNet3D, FlowNet3DConfig

__all__ = ["FlowTrainConfig", "PairSet", "cache_pairs", "flow_loss", "train_flownet3d"]

_CACHE_VERSION = 1


@dataclass(frozen=True)
class FlowTrainConfig:
    steps: int = 3000
    batch_size: int = 2
    train_points: int = 4096  # per cloud; the eval input is `FlowNet3DConfig.num_points`
    lr: float = 1e-3
    lr_drops: tuple[float, ...] = (0.5, 0.75)  # fractions of `steps`; the LR halves at each
    checkpoint_every: int = 100
    keep_checkpoints: int = 2
    seed: int = 0


class _PairRecorder:
    """An eval method that keeps each frame's pair (kept points, backward-flow target)."""

    name = "pairs"

    def __init__(self, config: FlowNet3DConfig, cache_points: int, seed: int) -> None:
        self.config, self.cache_points = config, cache_points
        self.rng = np.random.default_rng(seed)
        self.pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def reset(self) -> None:
        pass

    def predict(self, frame) -> np.ndarray:
        if frame.previous is not None and frame.gt is not None:
            pair = pair_input(frame.sweep, frame.previous, self.config)
            if len(pair.curr_xyz) and len(pair.prev_xyz):
                gt = frame.gt
                target = backward_flow(gt.velocity[pair.curr_rows], pair.dt_s)
                target[~gt.valid[pair.curr_rows]] = np.nan
                a = self._few(len(pair.curr_xyz))
                b = self._few(len(pair.prev_xyz))
                self.pairs.append((pair.curr_xyz[a], target[a], pair.prev_xyz[b]))
        return np.zeros((len(frame.sweep), 2), np.float32)

    def _few(self, n: int) -> np.ndarray:
        return np.sort(self.rng.choice(n, min(n, self.cache_points), replace=False))


def cache_pairs(log: str | os.PathLike, out: str | os.PathLike, config: FlowNet3DConfig, *,
                cache_points: int = 16384, seed: int = 0) -> Path:
    """Write the training pairs of one labelled log to `out` (.npz, no pickles); kept if there."""
    from workbench.eval import EvalConfig, evaluate

    out = Path(out)
    if out.is_file():
        return out
    recorder = _PairRecorder(config, cache_points, seed)
    evaluate([log], [recorder], EvalConfig(objects=None, warmup_sweeps=0))
    if not recorder.pairs:
        raise InputError(f"{log}: no pair of consecutive sweeps with /gt/points ground truth")
    curr, target, prev = zip(*recorder.pairs)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.npz")
    np.savez(tmp, version=_CACHE_VERSION, curr=np.concatenate(curr), target=np.concatenate(target),
             prev=np.concatenate(prev), curr_end=np.cumsum([len(c) for c in curr]),
             prev_end=np.cumsum([len(p) for p in prev]))
    tmp.replace(out)
    return out


class PairSet:
    """The cached pairs of several logs, sampled as training batches."""

    def __init__(self, files: list[str | os.PathLike]) -> None:
        self.curr, self.target, self.prev = [], [], []
        for f in files:
            with np.load(f, allow_pickle=False) as z:
                if int(z["version"]) != _CACHE_VERSION:
                    raise InputError(f"{f}: pair cache version {int(z['version'])}, expected "
                                     f"{_CACHE_VERSION}; delete it to rebuild")
                ce, pe = z["curr_end"], z["prev_end"]
                self.curr += np.split(z["curr"], ce[:-1])
                self.target += np.split(z["target"], ce[:-1])
                self.prev += np.split(z["prev"], pe[:-1])
        if not self.curr:
            raise InputError("no training pairs")

    def __len__(self) -> int:
        return len(self.curr)

    def batch(self, rng: np.random.Generator, size: int, points: int
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, points, 3) current clouds, (B, points, 3) targets, (B, points, 3) previous clouds."""
        pc1, flow, pc2 = [], [], []
        for k in rng.choice(len(self), size, replace=len(self) < size):
            a = subsample(len(self.curr[k]), points, rng)
            b = subsample(len(self.prev[k]), points, rng)
            c, t, p = self.curr[k][a], self.target[k][a], self.prev[k][b]
            if rng.random() < 0.5:  # mirror y: a left-right flipped street is a street
                flip = np.array([1, -1, 1], np.float32)
                c, t, p = c * flip, t * flip, p * flip
            pc1.append(c), flow.append(t), pc2.append(p)
        return tuple(torch.from_numpy(np.stack(x)) for x in (pc1, flow, pc2))


def flow_loss(flow: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 3) flow and target (NaN rows unknown) -> (L2 loss, EPE), both over known points."""
    known = torch.isfinite(target).all(-1)  # (B, N)
    diff = flow[known] - target[known]
    return diff.square().sum(-1).mean(), diff.norm(dim=-1).mean()


def train_flownet3d(run_dir: str | os.PathLike, pairs: PairSet, *,
                    model_config: FlowNet3DConfig = FlowNet3DConfig(),
                    config: FlowTrainConfig = FlowTrainConfig(), device: str = "cpu",
                    log: Callable[[str], None] = print) -> Path:
    """Train (or resume) the run in `run_dir`; returns `run_dir/final.safetensors`. Appends one
    JSON line per step to `run_dir/loss.jsonl`."""
    from workbench.train.state import (latest_state, load_optimizer_state, prune_checkpoints,
                                       save_train_state)

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    model = FlowNet3D(model_config).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    drops = sorted({max(1, round(f * config.steps)) for f in config.lr_drops})
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, drops, gamma=0.5)
    step = 0
    state = latest_state(run_dir)
    if state is not None:
        saved, _ = load_flownet3d(state.model, device=device)
        if saved.config != model_config:
            raise InputError(f"{run_dir} was trained with {saved.config}, not {model_config}")
        model.load_state_dict(saved.state_dict())
        step = load_optimizer_state(state.optim, opt, sched)
        log(f"resumed at step {step} from {state.model}")
    meta = {"train_config": json.dumps(asdict(config)), "pairs": str(len(pairs))}
    model.train()
    with open(run_dir / "loss.jsonl", "a") as losses:
        while step < config.steps:
            t0 = time.perf_counter()
            rng = np.random.default_rng([config.seed, step])
            pc1, target, pc2 = (x.to(device) for x in
                                pairs.batch(rng, config.batch_size, config.train_points))
            loss, epe = flow_loss(model(pc1, pc2).flow, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            losses.write(json.dumps({"step": step, "loss": round(loss.item(), 6),
                                     "epe_m": round(epe.item(), 5), "lr": opt.param_groups[0]["lr"],
                                     "s": round(time.perf_counter() - t0, 3)}) + "\n")
            losses.flush()
            if step % config.checkpoint_every == 0 or step == config.steps:
                model.eval()  # the saved BN statistics are the running ones either way
                save_train_state(run_dir, step, model, opt, sched, meta, save_model=save_flownet3d)
                prune_checkpoints(run_dir, config.keep_checkpoints)
                model.train()
                log(f"step {step}/{config.steps}: loss {loss.item():.4f}, EPE {epe.item():.3f} m")
    final = run_dir / "final.safetensors"
    save_flownet3d(final, model.eval(), metadata={**meta, "step": str(step)})
    return final
