"""Streaming AMDNet on this CPU: ms per sweep by stage, and the variants' cost against AMDNet-RNN.

    .venv/bin/python bench/bench_model.py [--threads 2] [--reps 15] [--sweeps PATH_TO_KITTI_VELODYNE]

Default grid (400 x 400 cells of 0.2 m, 80 m x 80 m, 10 z layers) and the default (lean) config.
Input: the KITTI odometry sweeps in ../shared/data (about 124k points each) when present, else a
synthetic ~120k-point sweep (ground plane + boxes). Each timed step feeds a new sweep with a new
pose, as a 10 Hz stream would. The RNN stage split re-runs `MotionStream`'s RNN path stage by stage
with a timer around each; the totals are `MotionStream.step` itself. The variants are timed
interleaved with the RNN (round robin), so a CPU shared with other jobs slows all alike;
figures are medians.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from workbench.grid import curr_from_prev
from workbench.model import AMDNet, ModelConfig, MotionStream, Variant

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-odometry-00" / "sequences" / "00" / "velodyne"
DT_NS = 100_000_000


def _synthetic_sweeps(n_sweeps: int, n_points: int = 120_000, seed: int = 0) -> list[np.ndarray]:
    """Ground plane with range-decaying density plus 40 boxes, x, y, z, intensity (0..255)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_sweeps):
        n_ground = int(n_points * 0.6)
        r = 3.0 + rng.exponential(12.0, n_ground)
        a = rng.uniform(-np.pi, np.pi, n_ground)
        ground = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(-1.7, 0.03, n_ground)]
        centres = rng.uniform(-35, 35, (40, 2))
        k = rng.integers(0, 40, n_points - n_ground)
        box = np.c_[centres[k] + rng.uniform(-2, 2, (len(k), 2)), rng.uniform(-1.7, 0.0, len(k))]
        xyz = np.r_[ground, box]
        out.append(np.c_[xyz, rng.uniform(0, 255, len(xyz))].astype(np.float32))
    return out


def _load_sweeps(folder: Path | None) -> tuple[list[np.ndarray], float, str]:
    if folder is not None and folder.is_dir() and sorted(folder.glob("*.bin")):
        files = sorted(folder.glob("*.bin"))
        sweeps = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]
        return sweeps, 1.0, f"KITTI {folder} ({len(files)} sweeps, reflectance in [0, 1])"
    return _synthetic_sweeps(6), 255.0, "synthetic ground + boxes"


def _pose(t: int) -> np.ndarray:
    """10 m/s with a slight yaw rate: every step needs a real (sub-cell, rotated) warp."""
    yaw = 0.02 * t
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:2, 3] = [1.0 * t, 0.05 * t]
    return m


def _rnn_stages(stream: MotionStream, points: np.ndarray, pose: np.ndarray, times: dict[str, list[float]],
                clock) -> None:
    """One RNN streaming step, stage by stage (the same calls `MotionStream` makes)."""
    model, grid = stream.model, stream.grid
    marks = [clock()]
    pts = torch.from_numpy(points)
    voxels = model.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64), grid, 1)
    marks.append(clock())
    x = model.encode(voxels, 1, grid)
    marks.append(clock())
    prev = stream._hidden
    cfp = None if prev is None else torch.from_numpy(curr_from_prev(stream._last_pose, pose)[None])
    stream._hidden = hidden = model.cell_step(x, prev, cfp, grid)
    stream._last_pose = pose
    marks.append(clock())
    features = model.backbone(hidden)
    marks.append(clock())
    velocity, seg = model.heads(features, hidden)
    _ = (velocity * (torch.sigmoid(seg) > 0.5)).numpy(), torch.sigmoid(seg).numpy()
    marks.append(clock())
    for name, a, b in zip(("voxelise", "VFE", "warp+cell", "backbone", "heads"), marks, marks[1:]):
        times[name].append((b - a) * 1e3)
    times["sum of stages"].append((marks[-1] - marks[0]) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--sweeps", type=Path, default=KITTI)
    ap.add_argument("--skip-variants", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a ModelConfig field (a lever to try), e.g. --set bev_channels=16")
    ap.add_argument("--cpu-clock", action="store_true",
                    help="time in this thread's CPU time, not wall time: with --threads 1 a figure of "
                         "the work that other jobs on a shared CPU do not inflate")
    args = ap.parse_args()
    clock = time.thread_time if args.cpu_clock else time.perf_counter
    torch.set_num_threads(args.threads)
    sweeps, intensity_scale, source = _load_sweeps(args.sweeps)
    overrides = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    base = ModelConfig(intensity_scale=intensity_scale, **overrides)
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs (other jobs share this CPU)")
    print(f"torch {torch.__version__}, {args.threads} threads, input: {source}, "
          f"{np.mean([len(s) for s in sweeps]):.0f} points/sweep, grid {base.grid.H}x{base.grid.W}")
    print(f"config: {base.to_dict()}")
    variants = [Variant.RNN] + ([] if args.skip_variants else [Variant.PCT, Variant.CONV3D])
    streams = {}
    for v in variants:
        torch.manual_seed(0)
        streams[v] = MotionStream(AMDNet(dataclasses.replace(base, variant=v)))
    staged = MotionStream(streams[Variant.RNN].model)
    totals: dict[Variant, list[float]] = {v: [] for v in variants}
    stages: dict[str, list[float]] = {k: [] for k in ("voxelise", "VFE", "warp+cell", "backbone", "heads",
                                                      "sum of stages")}
    warmup = base.num_sweeps  # fill the ring buffers, so each variant runs its steady state
    with torch.inference_mode():
        for t in range(warmup + args.reps):
            pts = sweeps[t % len(sweeps)]
            for v in variants:
                a = clock()
                streams[v].step(pts, _pose(t), t * DT_NS)
                if t >= warmup:
                    totals[v].append((clock() - a) * 1e3)
            times = stages if t >= warmup else {k: [] for k in stages}
            _rnn_stages(staged, pts, _pose(t), times, clock)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    med = {v: statistics.median(ts) for v, ts in totals.items()}
    kind = "thread CPU time" if args.cpu_clock else "wall time"
    print(f"\nAMDNet-RNN streaming, ms/sweep in {kind} (median of {args.reps}; min in brackets):")
    for name, ts in stages.items():
        print(f"  {name:14s} {statistics.median(ts):7.1f}  [{min(ts):6.1f}]")
    rnn = med[Variant.RNN]
    verdict = ("the 100 ms target is for wall time" if args.cpu_clock else
               f"target <= 100 ms {'met' if rnn <= 100 else f'missed by {rnn - 100:.0f} ms'}")
    print(f"  {'MotionStream.step':14s} {rnn:7.1f}  [{min(totals[Variant.RNN]):6.1f}]  {verdict}")
    for v in variants[1:]:
        print(f"AMDNet-{v.value}: {med[v]:7.1f} ms per new sweep [{min(totals[v]):6.1f}], "
              f"ratio to RNN streaming {med[v] / rnn:.2f}x (paper: {'220/72 = 3.06' if v is Variant.PCT else '180/72 = 2.5'})")


if __name__ == "__main__":
    main()
