"""Resumable training state on disk, without pickles.

Layout under a run folder:
- `checkpoints/step_00000500.safetensors`: the model (`save_checkpoint`: weights + model config,
  metadata `step` and `train_config`);
- `checkpoints/step_00000500.optim.safetensors`: the optimiser's tensors (Adam moments and step
  counts as `state/<param index>/<name>`), with its param groups and the LR scheduler's state as
  JSON metadata;
- `latest.json`: `{"step": 500, "model": ..., "optim": ...}`, replaced atomically after both files
  exist, so a crash mid-save resumes from the previous checkpoint.
The data sampling and torch seeds are derived from (seed, step), so no RNG state is needed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from workbench.errors import CheckpointError

__all__ = ["TrainState", "latest_state", "prune_checkpoints", "save_train_state",
           "load_optimizer_state"]

LATEST = "latest.json"


@dataclass(frozen=True)
class TrainState:
    step: int
    model: Path
    optim: Path


def save_train_state(run_dir: Path, step: int, model, optimizer: torch.optim.Optimizer,
                     scheduler, metadata: dict[str, str], *, save_model=None) -> TrainState:
    """`save_model(path, model, metadata=...)` writes the model (AMDNet's `save_checkpoint`
    unless given: another network passes its own)."""
    from workbench.model import save_checkpoint

    ckpt = run_dir / "checkpoints"
    model_path = ckpt / f"step_{step:08d}.safetensors"
    optim_path = ckpt / f"step_{step:08d}.optim.safetensors"
    (save_model or save_checkpoint)(model_path, model, metadata={**metadata, "step": str(step)})

    sd = optimizer.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for name, value in st.items():
            t = value if torch.is_tensor(value) else torch.tensor(value)
            tensors[f"state/{idx}/{name}"] = t.detach().cpu().contiguous()
    meta = {"param_groups": json.dumps(sd["param_groups"]),
            "scheduler": json.dumps(scheduler.state_dict()), "step": str(step)}
    tmp = optim_path.with_name(optim_path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, optim_path)

    state = TrainState(step, model_path, optim_path)
    latest_tmp = run_dir / (LATEST + ".tmp")
    latest_tmp.write_text(json.dumps({"step": step, "model": str(model_path.relative_to(run_dir)),
                                      "optim": str(optim_path.relative_to(run_dir))}))
    os.replace(latest_tmp, run_dir / LATEST)
    return state


def latest_state(run_dir: Path) -> TrainState | None:
    """The last complete checkpoint of a run, or None when it has none."""
    path = run_dir / LATEST
    if not path.is_file():
        return None
    try:
        d = json.loads(path.read_text())
        state = TrainState(int(d["step"]), run_dir / d["model"], run_dir / d["optim"])
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{path} is not a valid training state index: {e}") from e
    for p in (state.model, state.optim):
        if not p.is_file():
            raise CheckpointError(f"{path} names {p}, which does not exist")
    return state


def load_optimizer_state(path: Path, optimizer: torch.optim.Optimizer, scheduler) -> int:
    """Restore optimiser and scheduler from `path`; returns the stored step."""
    with safe_open(str(path), framework="pt", device="cpu") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    try:
        groups = json.loads(meta["param_groups"])
        sched = json.loads(meta["scheduler"])
        step = int(meta["step"])
    except (KeyError, ValueError) as e:
        raise CheckpointError(f"{path} is not an optimiser state file: {e}") from e
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, t in tensors.items():
        _, idx, name = key.split("/", 2)
        state.setdefault(int(idx), {})[name] = t
    n_params = sum(len(g["params"]) for g in optimizer.param_groups)
    n_saved = sum(len(g["params"]) for g in groups)
    if n_params != n_saved:
        raise CheckpointError(f"{path} holds optimiser state for {n_saved} parameters; the model "
                              f"has {n_params}")
    optimizer.load_state_dict({"state": state, "param_groups": groups})
    scheduler.load_state_dict(sched)
    return step


def prune_checkpoints(run_dir: Path, keep: int) -> None:
    """Delete all but the newest `keep` step checkpoints (the latest is always kept)."""
    ckpt = run_dir / "checkpoints"
    models = sorted(p for p in ckpt.glob("step_*.safetensors") if ".optim." not in p.name)
    for p in models[:-keep] if keep > 0 else []:
        p.unlink(missing_ok=True)
        p.with_name(p.name.replace(".safetensors", ".optim.safetensors")).unlink(missing_ok=True)
