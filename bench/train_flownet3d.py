"""Train the FlowNet3D row of Table 1 on simulated `train`-preset logs (point-flow ground truth).

Simulates K logs (seeds 0..K-1, kept when already there), caches their sweep pairs once
(`workbench.flownet3d.training.cache_pairs`), trains into the run folder (checkpoints,
`loss.jsonl`; run it again with the same arguments to resume) and copies the final weights to
`workbench/weights/flownet3d.safetensors`. On a CUDA machine it trains there, with the longer
GPU defaults. Safe under nohup:

    nohup nice -n 19 .venv/bin/python bench/train_flownet3d.py > runs/flownet3d.out 2>&1 &
    tail -f runs/flownet3d/loss.jsonl
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# (steps, batch) when not given: a small CPU run, and a longer one where a GPU is present.
_DEFAULTS = {"cpu": (3000, 2), "cuda": (40000, 8)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--logs", type=int, default=12, help="simulated train logs (seeds 0..K-1)")
    parser.add_argument("--duration-s", type=float, default=10.0, help="seconds per log")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (CPU 3000, GPU 40000)")
    parser.add_argument("--batch", type=int, default=None, help="pairs per step (CPU 2, GPU 8)")
    parser.add_argument("--train-points", type=int, default=4096, help="points per cloud in training")
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--device", default="auto", help="auto (cuda when present), cpu, cuda")
    parser.add_argument("--run", type=Path, default=ROOT / "runs" / "flownet3d")
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--no-install", action="store_true",
                        help="do not copy the final weights into workbench/weights/")
    args = parser.parse_args()

    import torch

    from workbench.flownet3d.checkpoint import default_flownet3d_path
    from workbench.flownet3d.model import FlowNet3DConfig
    from workbench.flownet3d.training import (FlowTrainConfig, PairSet, cache_pairs,
                                              train_flownet3d)
    from workbench.sim import preset_config, simulate_log

    torch.set_num_threads(args.threads)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    steps, batch = _DEFAULTS["cuda" if device.startswith("cuda") else "cpu"]
    model_config = FlowNet3DConfig()
    files = []
    for seed in range(args.logs):
        log = args.run / "logs" / f"train_{seed:03d}-{args.duration_s:g}s.mcap"
        if not log.is_file():
            t0 = time.perf_counter()
            simulate_log(preset_config("train", seed=seed, duration_s=args.duration_s), log)
            print(f"simulated {log.name} in {time.perf_counter() - t0:.0f} s", flush=True)
        t0 = time.perf_counter()
        pairs = args.run / "pairs" / (log.stem + ".npz")
        fresh = not pairs.is_file()
        files.append(cache_pairs(log, pairs, model_config, seed=seed))
        if fresh:
            print(f"cached {pairs.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    pairs = PairSet(files)
    config = FlowTrainConfig(steps=args.steps or steps, batch_size=args.batch or batch,
                             train_points=args.train_points, lr=args.lr,
                             checkpoint_every=args.checkpoint_every)
    print(f"{len(pairs)} pairs; training {config} on {device}", flush=True)
    t0 = time.perf_counter()
    final = train_flownet3d(args.run, pairs, model_config=model_config, config=config,
                            device=device, log=lambda s: print(s, flush=True))
    print(f"wrote {final} ({time.perf_counter() - t0:.0f} s in this call)", flush=True)
    if not args.no_install:
        dest = default_flownet3d_path()
        tmp = dest.with_name(dest.name + ".tmp")
        shutil.copyfile(final, tmp)
        os.replace(tmp, dest)
        print(f"installed {dest}", flush=True)


if __name__ == "__main__":
    main()
