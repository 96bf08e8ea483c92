"""Learn from unlabelled logs at scale: simulate a new domain, pseudo-label it with the rigid
method, fine-tune the shipped network on the pseudo-labels, score teacher against student.

    .venv/bin/python bench/pseudo_label_recipe.py --out runs/recipe            # a GPU machine
    .venv/bin/python bench/pseudo_label_recipe.py --out runs/recipe-smoke --smoke  # any CPU, ~1 min

The domain is the simulator's `hard` preset on a VLP-32C (the shipped weights were trained on
the `train` preset with an HDL-64E): `--train-logs` logs (seeds 100...) are pseudo-labelled
with their ground truth withheld, `--test-logs` (seeds 0...) are held out for the score. Sized
for about 10 minutes on one GPU and 16 cores: simulation and pseudo-labelling use every core
(`--workers`), training uses the GPU (`--device cuda`). Every stage is resumable: a log already
simulated is reused, `pseudo-label` skips the logs it has done, and training resumes its run.

`--smoke`: tiny sizes on the CPU (2 thin-sensor logs of 0.6 s, a tiny network, 2 steps) to
check that the recipe runs end to end; its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def _simulate(args: tuple) -> str:
    from workbench import sim

    path, seed, duration_s, columns = args
    if not Path(path).is_file():
        sensor = sim.sensor_preset("vlp32c", **({"columns": columns} if columns else {}))
        sim.simulate_log(sim.preset_config("hard", seed=seed, duration_s=duration_s,
                                           sensor=sensor), path)
    return path


def simulate(folder: Path, seeds: list[int], kind: str, duration_s: float, columns: int | None,
             workers: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    jobs = [(str(folder / f"hard-vlp32c-{kind}-{s:03d}.mcap"), s, duration_s, columns)
            for s in seeds]
    with concurrent.futures.ProcessPoolExecutor(workers) as pool:
        return [Path(p) for p in pool.map(_simulate, jobs)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes on the CPU")
    ap.add_argument("--train-logs", type=int, default=32)
    ap.add_argument("--test-logs", type=int, default=4)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()

    from workbench.grid import GridConfig
    from workbench.model import AMDNet, default_weights_path, save_checkpoint
    from workbench.pseudo import PseudoLabelConfig
    from workbench.pseudo.run import pseudo_label
    from workbench.train import LabelSet, TrainConfig, train
    from pseudo_label_score import score_sim, table

    columns, sweeps, crop_m, init = None, 5, 32.0, default_weights_path()
    if args.smoke:
        import torch

        from workbench.model import ModelConfig

        args.train_logs, args.test_logs, args.duration_s = 2, 1, 0.6
        args.steps, args.batch, args.device, args.workers = 2, 1, "cpu", min(args.workers, 2)
        columns, sweeps, crop_m = 360, 3, 8.0
        args.out.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(0)
        init = save_checkpoint(args.out / "tiny.safetensors", AMDNet(ModelConfig(
            grid=GridConfig.square(8.0), vfe_channels=(8, 8), bev_channels=8, hidden_channels=8,
            backbone_width=8, fpn_channels=8, head_channels=8, num_sweeps=3)))
    times = {}
    t = time.perf_counter()
    train_logs = simulate(args.out / "logs", list(range(100, 100 + args.train_logs)), "train",
                          args.duration_s, columns, args.workers)
    test_logs = simulate(args.out / "logs", list(range(args.test_logs)), "test",
                         args.duration_s, columns, args.workers)
    times["simulate_s"] = time.perf_counter() - t

    t = time.perf_counter()
    report = pseudo_label([str(p) for p in train_logs], args.out / "pseudo", PseudoLabelConfig(),
                          workers=args.workers)
    times["pseudo_label_s"] = time.perf_counter() - t
    sidecars = [Path(j["output"]) for j in report.jobs if j["status"] == "done"]
    print(f"pseudo-labelled {len(sidecars)} of {len(train_logs)} logs", flush=True)

    t = time.perf_counter()
    config = TrainConfig(steps=args.steps, batch_size=args.batch, num_sweeps=sweeps,
                         crop_m=crop_m, lr=args.lr, lr_step_steps=max(1, args.steps * 2 // 3),
                         loss_sweeps=min(4, sweeps - 1),
                         checkpoint_every_steps=max(1, args.steps // 10),
                         device=args.device, labels=LabelSet.PSEUDO,
                         cache_dir=str(args.out / "cache"))
    run = args.out / "run"
    result = train(config, sidecars, run, progress=False, init_weights=init,
                   resume=(run / "latest.json").is_file())
    times["train_s"] = time.perf_counter() - t

    t = time.perf_counter()
    sim = score_sim(test_logs, {"shipped": init, "student": result.final_checkpoint},
                    max_sweeps=None, device=args.device)
    times["score_s"] = time.perf_counter() - t
    (args.out / "recipe.json").write_text(json.dumps({"times": times, "sim": sim,
                                                      "steps": result.steps}, indent=1))
    print(table(sim, None))
    print(json.dumps({k: round(v, 1) for k, v in times.items()}))


if __name__ == "__main__":
    main()
