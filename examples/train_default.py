"""Train the default AMDNet-RNN weights on simulated `train`-preset logs.

Simulates K logs (seeds 0..K-1, skipping those already written), trains the lean AMDNet-RNN
config into `runs/default/` (checkpoints, `loss.jsonl`, log cache) and copies the final model to
`workbench/weights/amdnet_rnn.safetensors`. Every stage is resumable: run it again with the same
arguments after an interruption and it picks up from the last log / checkpoint. Safe under nohup:

    nohup .venv/bin/python examples/train_default.py --logs 8 --steps 20000 \
        > runs/default.out 2>&1 &
    tail -f runs/default/loss.jsonl
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def simulate_logs(out_dir: Path, n_logs: int, first_seed: int = 0, sensor: str | None = None
                  ) -> list[Path]:
    """`train`-preset logs `train_<seed>.mcap` (`train_<sensor>_<seed>.mcap` with another
    sensor than the preset's HDL-64E); existing ones are kept (written atomically)."""
    from workbench.sim import preset_config, simulate_log

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in range(first_seed, first_seed + n_logs):
        path = out_dir / (f"train_{seed:03d}.mcap" if sensor is None
                          else f"train_{sensor}_{seed:03d}.mcap")
        if not path.is_file():
            t0 = time.perf_counter()
            simulate_log(preset_config("train", seed=seed, sensor=sensor), path)
            print(f"simulated {path.name} in {time.perf_counter() - t0:.0f} s", flush=True)
        paths.append(path)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--logs", type=int, default=8, help="simulated train logs (seeds 0..K-1)")
    parser.add_argument("--steps", type=int, default=20_000, help="total optimiser steps")
    parser.add_argument("--lr-step", type=int, default=None,
                        help="steps between LR drops (default: steps * 70k / 400k, the paper's ratio)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--run", type=Path, default=ROOT / "runs" / "default", help="run folder")
    parser.add_argument("--checkpoint-every", type=int, default=250)
    parser.add_argument("--keep-checkpoints", type=int, default=3,
                        help="how many of the newest checkpoints to keep (pick among them on validation)")
    parser.add_argument("--no-install", action="store_true",
                        help="do not copy the final model into workbench/weights/")
    parser.add_argument("--lr", type=float, default=3e-4, help="Adam learning rate")
    parser.add_argument("--loss-sweeps", type=int, default=1,
                        help="the loss covers the last K sweeps of each 5-sweep sequence")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--stretch-prob", type=float, default=0.0,
                        help="long-vehicle augmentation: chance per moving labelled vehicle")
    parser.add_argument("--background-velocity-weight", type=float, default=0.0,
                        help="weight of a velocity loss towards 0 on static-world cells (0: off)")
    parser.add_argument("--label-classes", default="car,pedestrian",
                        help="comma-separated /gt/boxes classes the labels hold (car,parked_car,"
                             "pedestrian: parked cars too, as a car detector would see them)")
    parser.add_argument("--extra-logs", type=int, default=0,
                        help="also train on this many logs of --extra-sensor (their seeds "
                             "follow the --logs ones)")
    parser.add_argument("--extra-sensor", default="vlp32c", choices=["vlp32c", "os128"],
                        help="sensor of the --extra-logs")
    parser.add_argument("--init", type=Path, default=None,
                        help="start a new run from this checkpoint (fine-tuning)")
    args = parser.parse_args()

    from workbench.model import ModelConfig, default_weights_path
    from workbench.train import TrainConfig, train

    logs = simulate_logs(args.run / "logs", args.logs)
    if args.extra_logs:
        logs += simulate_logs(args.run / "logs", args.extra_logs, first_seed=args.logs,
                              sensor=args.extra_sensor)
    lr_step = args.lr_step or max(1, round(args.steps * 70_000 / 400_000))
    config = TrainConfig(steps=args.steps, lr=args.lr, lr_step_steps=lr_step, device=args.device,
                         checkpoint_every_steps=args.checkpoint_every,
                         keep_checkpoints=args.keep_checkpoints,
                         loss_sweeps=args.loss_sweeps, stretch_prob=args.stretch_prob,
                         num_threads=args.threads,
                         label_classes=tuple(c.strip() for c in args.label_classes.split(",")),
                         background_velocity_weight=args.background_velocity_weight)
    # The simulator writes KITTI-like reflectance in [0, 1], hence intensity_scale 1.
    model_config = None if args.init else ModelConfig(intensity_scale=1.0)
    result = train(config, logs, args.run, model_config=model_config, resume=True,
                   progress=True, init_weights=args.init)
    print(f"step {result.steps}: last loss {result.last_loss:.4f}, "
          f"{result.seconds_per_step:.2f} s/step over this call", flush=True)
    if not args.no_install:
        dest = default_weights_path()
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".tmp")
        shutil.copyfile(result.final_checkpoint, tmp)
        os.replace(tmp, dest)
        print(f"installed {dest}", flush=True)


if __name__ == "__main__":
    main()
