"""Seconds per training step of the lean AMDNet-RNN on this CPU (batch 4 x 5 sweeps, 32 m crops).

    .venv/bin/python bench/bench_train_step.py [--threads 2] [--steps 8] [--batch 4] [--crop-m 32]
        [--log SIM_OR_USER_LOG.mcap [--loss-sweeps K]]

Input: with `--log`, real training batches (log cache, augmentation, crops, labels) from that
log; else the KITTI odometry sweeps in ../shared/data (about 124k points each; poses: a straight
1 m/sweep drive, with one moving box as the label), cropped and augmented the same way. The
printed ratio is data preparation (numpy: augment, crop, labels) over the optimiser step (torch:
forward, backward, Adam), measured side by side on the same batches: it shows whether the data
pipeline can keep up. Figures are medians over the timed steps after two warm-up steps.
`--loss-sweeps K` (with `--log`): the loss on the last K sweeps of each sequence, as
`TrainConfig.loss_sweeps` trains (K labelled sweeps to build, K steps through the heads).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from workbench.labels import LabelBoxes
from workbench.model import AMDNet, ModelConfig
from workbench.model.loss import amdnet_loss
from workbench.train import TrainConfig
from workbench.train.augment import SequenceSample, augment_sequence, random_augmentation
from workbench.train.batch import choose_crop, make_batch
from workbench.train.loop import _forward

KITTI = (Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-odometry-00" / "sequences"
         / "00" / "velodyne")


def _kitti_samples(T: int) -> list[SequenceSample]:
    files = sorted(KITTI.glob("*.bin"))
    if not files:
        raise SystemExit(f"no KITTI sweeps under {KITTI}; pass --log")
    clouds = [np.fromfile(f, np.float32).reshape(-1, 4) for f in files]
    poses = np.tile(np.eye(4), (len(clouds), 1, 1))
    poses[:, 0, 3] = np.arange(len(clouds)) * 1.0
    box = LabelBoxes(np.array([[8.0, 3.0, -1.0]]), np.array([[4.0, 1.8, 1.5]]), np.zeros(1),
                     np.array([[6.0, 0.0]]), np.zeros(1))
    return [SequenceSample(tuple(clouds[s:s + T]), poses[s:s + T], box)
            for s in range(len(clouds) - T + 1)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop-m", type=float, default=32.0)
    ap.add_argument("--log", type=Path, default=None)
    ap.add_argument("--loss-sweeps", type=int, default=1)
    args = ap.parse_args()
    if args.loss_sweeps != 1 and args.log is None:
        raise SystemExit("--loss-sweeps needs --log (the KITTI sweeps carry one label)")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = TrainConfig(batch_size=args.batch, crop_m=args.crop_m, loss_sweeps=args.loss_sweeps)
    model_cfg = ModelConfig(intensity_scale=1.0)
    model = AMDNet(model_cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(0)

    if args.log is not None:
        from workbench.train.loop import _batch, _load_data

        data = _load_data(cfg, model_cfg, [args.log], Path(tempfile.mkdtemp()))
        make = lambda i: _batch(data, model_cfg.grid, cfg, i)  # noqa: E731  the loop's own path
        source = f"log {args.log.name}"
    else:
        pool = _kitti_samples(cfg.num_sweeps)

        def make(i: int):
            samples = [augment_sequence(pool[k], *random_augmentation(
                rng, cfg.rotation_max_rad, (cfg.scale_min, cfg.scale_max)))
                for k in rng.integers(len(pool), size=args.batch)]
            crop = choose_crop(rng, model_cfg.grid, cfg.crop_m, [s.boxes for s in samples],
                               mover_prob=cfg.mover_crop_prob)
            return make_batch(samples, crop)
        source = "KITTI sweeps"

    prep, step, cpu, n_pts = [], [], [], []
    for i in range(args.steps + 2):
        t0, c0 = time.perf_counter(), time.process_time()
        batch = make(i + 1)
        t1 = time.perf_counter()
        loss = amdnet_loss(_forward(model, batch), batch.labels).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        t2, c2 = time.perf_counter(), time.process_time()
        if i >= 2:
            prep.append(t1 - t0)
            step.append(t2 - t1)
            cpu.append(c2 - c0)
            n_pts.append(sum(len(p) for p in batch.points) / (args.batch * len(batch.points)))
    p, s = statistics.median(prep), statistics.median(step)
    print(f"{source}, batch {args.batch} x {cfg.num_sweeps} sweeps (loss on the last "
          f"{cfg.loss_sweeps}), {cfg.crop_m:g} m crops "
          f"({batch.grid.H}x{batch.grid.W} cells), {statistics.mean(n_pts):.0f} points/sweep in the crop, "
          f"{args.threads} threads")
    print(f"data prep {p:.3f} s   optimiser step {s:.3f} s   total {p + s:.3f} s/step")
    print(f"process CPU time {statistics.median(cpu):.3f} s/step (a lower bound on the wall time "
          f"of a {args.threads}-thread step: CPU / {args.threads} when the cores are free)")
    print(f"ratio data prep / optimiser step: {p / s:.3f}")


if __name__ == "__main__":
    main()
