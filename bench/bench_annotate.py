"""`workbench annotate` throughput against the model alone, and peak memory against log length.

    .venv/bin/python bench/bench_annotate.py [--sweeps 20] [--rounds 2] [--threads 2]
        [--rss-short 40 --rss-long 200 | --skip-rss] [--dynamic-fraction 0.03] [--keep DIR]

(a) End-to-end `annotate_log` frames/s (read, decode, untwist, copy every record, model,
objects, tracker, encode the four channels, compress, atomic write) divided by model-only
frames/s (`MotionStream.step` over the same sweeps, decoded beforehand), measured side by side
in this run, alternating, over `--rounds`. Target >= 0.85. Both wall time and process CPU time
are given: other jobs on a shared 2-core CPU skew wall time, CPU time counts the work done.
(b) Peak RSS of `annotate_log` in a fresh subprocess on a short and a long log: it must not grow
with the log's length (the issue asks for a 2 GB log in < 1.5 GB; extrapolated from the slope).

Input: the simulator's benchmark scene with the HDL-64E preset (~120k points a sweep, zstd).
Model: the default (lean) `ModelConfig`, random init (weights do not change its cost). A random
model's segmentation is not a street's: its head bias marks one cell in four dynamic everywhere,
and DBSCAN over 40k cells would dominate. So the segmentation bias is shifted until
`--dynamic-fraction` of the cells of the first sweep are dynamic (a busy street: 40 movers of
~100 cells each are ~3 % of a 400 x 400 grid) and the velocity bias is set to 3 m/s, so clusters
pass the speed floor and objects and tracks are built as in a real run (objects a frame are
printed). `--dynamic-fraction 0` makes every cell static (no clustering: the floor of the
pipeline's own cost); a negative value leaves the random init as it is (the worst case).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from readers import open_log
from workbench.annotate import AnnotateConfig, annotate_log
from workbench.inputs import InputAdapter
from workbench.model import AMDNet, ModelConfig, MotionStream, save_checkpoint
from workbench.sim import preset_config, simulate_log

TARGET_RATIO = 0.85


def _simulate(path: Path, sweeps: int) -> Path:
    if not path.exists():
        t = time.perf_counter()
        s = simulate_log(preset_config("benchmark", seed=7, duration_s=sweeps / 10, sensor="hdl64"),
                         path)
        print(f"simulated {path.name}: {s.sweeps} sweeps, {s.points / s.sweeps:.0f} points a "
              f"sweep, {path.stat().st_size / 1e6:.0f} MB in {time.perf_counter() - t:.0f} s")
    return path


def _model(log: Path, dynamic_fraction: float) -> AMDNet:
    torch.manual_seed(0)
    model = AMDNet(ModelConfig()).eval()
    if dynamic_fraction < 0:
        return model
    if dynamic_fraction == 0:  # all static: the pipeline's own cost, DBSCAN never runs
        with torch.no_grad():
            model.heads.segmentation.up.bias.fill_(-30.0)
        return model
    sweep = next(iter(open_log(log).sweeps()))
    points = InputAdapter(model.config.point_features)(sweep)
    stream = MotionStream(model, optimize=False)
    logit = torch.logit(torch.from_numpy(stream.step(points, sweep.world_from_sensor,
                                                     sweep.t_ns).dynamic_prob).double(), eps=1e-12)
    shift = -float(np.quantile(logit.numpy(), 1.0 - dynamic_fraction))
    with torch.no_grad():
        model.heads.segmentation.up.bias += shift
        model.heads.velocity.up.bias[:4] += 3.0  # vx of the 4 sub-cells (pixel shuffle)
    return model


def _model_only(model: AMDNet, inputs: list) -> tuple[float, float]:
    stream = MotionStream(model)
    wall, cpu = time.perf_counter(), time.process_time()
    for points, pose, t_ns in inputs:
        stream.step(points, pose, t_ns)
    return time.perf_counter() - wall, time.process_time() - cpu


def _end_to_end(log: Path, out: Path, weights: Path, write_behind: bool = True):
    wall, cpu = time.perf_counter(), time.process_time()
    summary = annotate_log(log, out, weights=weights, overwrite=True,
                           config=AnnotateConfig(write_behind=write_behind))
    return time.perf_counter() - wall, time.process_time() - cpu, summary


def _throughput(args, work: Path) -> None:
    log = _simulate(work / f"hdl64_{args.sweeps}.mcap", args.sweeps)
    model = _model(log, args.dynamic_fraction)
    weights = work / "lean_random.safetensors"
    save_checkpoint(weights, model)
    adapter = InputAdapter(model.config.point_features)
    inputs = [(adapter(s), s.world_from_sensor, s.t_ns) for s in open_log(log).sweeps()]
    n = len(inputs)
    print(f"{n} sweeps, {np.mean([len(p) for p, _, _ in inputs]):.0f} points a sweep, grid "
          f"{model.config.grid.H}x{model.config.grid.W}, torch {args.threads} threads, load "
          f"average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    modes = {"write-behind": True, **({"inline writes": False} if args.inline_too else {})}
    walls: dict[str, list[float]] = {"model": [], **{m: [] for m in modes}}
    cpus: dict[str, list[float]] = {"model": [], **{m: [] for m in modes}}
    for r in range(args.rounds):
        m_wall, m_cpu = _model_only(model, inputs)
        walls["model"].append(m_wall)
        cpus["model"].append(m_cpu)
        print(f"round {r + 1}: model only {n / m_wall:.2f} frames/s ({m_cpu / n:.2f} CPU s a frame)")
        for name, mode in modes.items():
            e_wall, e_cpu, summary = _end_to_end(log, work / "out.motion.mcap", weights, mode)
            walls[name].append(e_wall)
            cpus[name].append(e_cpu)
            print(f"  annotate ({name}) {n / e_wall:.2f} frames/s ({e_cpu / n:.2f} CPU s a frame, "
                  f"{summary.moving_objects / n:.1f} objects a frame, {summary.tracks} tracks): "
                  f"ratio {m_wall / e_wall:.3f}")
    # Best of rounds: on a CPU shared with other jobs the least disturbed run is the estimate.
    for name in modes:
        best = min(walls["model"]) / min(walls[name])
        med = float(np.median(walls["model"]) / np.median(walls[name]))
        cpu = min(cpus["model"]) / min(cpus[name])
        print(f"annotate ({name}) / model-only frames/s: {best:.3f} best of {args.rounds} "
              f"({med:.3f} median); target >= {TARGET_RATIO}: "
              f"{'met' if best >= TARGET_RATIO else 'MISSED'}. CPU-time ratio {cpu:.3f} (all "
              f"threads; with --threads 1 the contention-proof figure of the work added)")


_CHILD = """
import json, resource, sys, time, warnings
warnings.simplefilter("ignore")
import torch
torch.set_num_threads(int(sys.argv[4]))
from workbench.annotate import annotate_log
t = time.perf_counter()
s = annotate_log(sys.argv[1], sys.argv[2], weights=sys.argv[3], overwrite=True)
print(json.dumps({"sweeps": s.sweeps, "seconds": time.perf_counter() - t,
                  "max_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def _rss(args, work: Path) -> None:
    weights = work / "lean_random.safetensors"
    if not weights.exists():
        save_checkpoint(weights, AMDNet(ModelConfig()))
    rows = []
    for sweeps in (args.rss_short, args.rss_long):
        log = _simulate(work / f"hdl64_{sweeps}.mcap", sweeps)
        done = subprocess.run([sys.executable, "-c", _CHILD, str(log), str(work / "rss.mcap"),
                               str(weights), str(args.threads)],
                              capture_output=True, text=True, check=True)
        r = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append((log.stat().st_size, r))
        print(f"{sweeps} sweeps, {log.stat().st_size / 1e6:.0f} MB log: peak RSS "
              f"{r['max_rss_kib'] / 1024:.0f} MiB ({r['sweeps'] / r['seconds']:.2f} frames/s)")
    (b0, r0), (b1, r1) = rows
    slope = (r1["max_rss_kib"] - r0["max_rss_kib"]) * 1024 / (b1 - b0)  # bytes of RSS per log byte
    at_2gb = r1["max_rss_kib"] * 1024 + max(slope, 0.0) * (2e9 - b1)
    print(f"RSS growth {slope * 1e3:.2f} MB per GB of log; a 2 GB log extrapolates to "
          f"{at_2gb / 2**30:.2f} GiB peak RSS (target < 1.5 GB; not run here: disk and time)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sweeps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dynamic-fraction", type=float, default=0.03)
    ap.add_argument("--rss-short", type=int, default=40)
    ap.add_argument("--rss-long", type=int, default=200)
    ap.add_argument("--skip-rss", action="store_true")
    ap.add_argument("--inline-too", action="store_true",
                    help="also time annotate with write_behind=False (the writes in the loop)")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the logs here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore")  # untwist and intensity notices, once per log
    with tempfile.TemporaryDirectory() as tmp:
        work = args.keep or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if not args.skip_throughput:
            _throughput(args, work)
        if not args.skip_rss:
            _rss(args, work)


if __name__ == "__main__":
    main()
