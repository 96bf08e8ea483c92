"""Train the paper's AMDNet variants on the same data with the same budget (issue 7's variant study).

Every variant (RNN, no-odo, PCT, 3Dconv) trains from the same seed for the same number of steps on
the same simulated `train` logs as the shipped weights (`runs/default/logs`, shared log cache),
each into `runs/variants/<variant>/`. Resumable: run it again with the same arguments and each
variant continues from its last checkpoint (finished ones are skipped). Safe under nohup:

    nohup .venv/bin/python examples/train_variants.py --steps 1000 > runs/variants.out 2>&1 &

Evaluate them side by side afterwards (see docs/RESULTS.md):

    bash bench/variants_eval.sh
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("rnn", "no-odo", "pct", "3dconv")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=1000, help="optimiser steps per variant")
    parser.add_argument("--lr-step", type=int, default=None,
                        help="steps between LR drops (default: 0.4 * steps, the shipped run's ratio)")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated list")
    parser.add_argument("--logs", type=int, default=10, help="train logs (seeds 0..K-1)")
    parser.add_argument("--data", type=Path, default=ROOT / "runs" / "default",
                        help="run folder whose logs/ and cache/ are reused")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "variants")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--checkpoint-every", type=int, default=50)
    args = parser.parse_args()

    from train_default import simulate_logs  # this folder is on sys.path when run as a script
    from workbench.model import ModelConfig, Variant
    from workbench.train import TrainConfig, train

    logs = simulate_logs(args.data / "logs", args.logs)
    lr_step = args.lr_step or max(1, round(args.steps * 0.4))
    for name in args.variants.split(","):
        variant = Variant(name.strip())
        run = args.out / variant.value
        final = run / "final.safetensors"
        if final.is_file() and json.loads((run / "latest.json").read_text())["step"] >= args.steps:
            print(f"{variant.value}: done already ({final})", flush=True)
            continue
        config = TrainConfig(steps=args.steps, lr_step_steps=lr_step, device=args.device,
                             checkpoint_every_steps=args.checkpoint_every,
                             cache_dir=str(args.data / "cache"))
        t0 = time.perf_counter()
        result = train(config, logs, run, model_config=ModelConfig(variant=variant, intensity_scale=1.0),
                       resume=True, progress=False)
        print(f"{variant.value}: step {result.steps}, last loss {result.last_loss:.4f}, "
              f"{result.seconds_per_step:.2f} s/step, {time.perf_counter() - t0:.0f} s -> "
              f"{result.final_checkpoint}", flush=True)


if __name__ == "__main__":
    main()
