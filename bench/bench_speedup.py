"""Side by side against a checkout of an earlier commit: the model step at 120k points, its
voxelise and VFE stages, and the whole `workbench annotate` process on the demo log, as ratios.

    git worktree add ../base COMMIT            # the code to compare against
    .venv/bin/python bench/bench_speedup.py --baseline ../base [--threads 2] [--reps 8]
        [--rounds 3] [--annotate-rounds 3] [--skip-model] [--skip-annotate] [--fast CKPT|none]
        [--network-alone] [--int8 FILE]

Every figure comes from a fresh child interpreter run in one tree (its own `workbench` first
on the path), and the children alternate round by round (baseline, torch, onnxruntime, fast,
fast on ONNX Runtime), so a CPU shared with other jobs slows all alike; figures are medians over
rounds of each child's median. `fast` is the shipped fast network (`--weights fast`; `--fast
CKPT` another checkpoint). `--network-alone` adds annotate children with `--method amdnet`,
the work the baseline's default did (today's default, hybrid, adds the rigid check).
Model step: `MotionStream.step` with the shipped weights on the KITTI sweeps (~124k
points; a 10 m/s, turning pose each step) at `--threads` torch / ONNX Runtime threads, after 3
warm-up steps. Stages (torch paths): `voxelise` is `AMDNet.voxelize`, `VFE` is `AMDNet.encode`
as bench/bench_model.py times them (it includes the two 3x3 convs, timed alone too, so the
points-to-BEV part is `VFE - 3x3 convs`). Annotate: wall time of the whole
`workbench annotate examples/demo.mcap` process (start-up, imports and model load included) at
the CLI's defaults; sweeps/s = sweeps / wall, and sweeps per core-hour from the process's CPU
time (user + sys, all threads). The graph caches (the ONNX export, the torch runtime's traced
step) are warmed once before timing: a first run on a machine traces for ~0.3 s more. `--int8 FILE` adds
the int8 graph of `workbench export --int8` (onnxruntime) as a fourth child. `--cpu-clock`
times the model step in thread CPU time at `--threads 1`, which other jobs do not inflate.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
KITTI = ROOT.parent / "shared" / "data" / "kitti-odometry-00" / "sequences" / "00" / "velodyne"
DEMO = ROOT / "examples" / "demo.mcap"

_STEP_CHILD = r"""
import json, sys, time
import numpy as np, torch
from pathlib import Path
threads, reps, runtime, folder = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
clock = time.thread_time if sys.argv[5] == "cpu" else time.perf_counter
torch.set_num_threads(threads)
from workbench.model import MotionStream, load_checkpoint, load_default_model
model, _ = load_default_model() if sys.argv[6] == "default" else load_checkpoint(sys.argv[6])
if runtime == "baseline":
    stream = MotionStream(model)
elif runtime.startswith("int8="):  # the int8 graph of `workbench export --int8`
    stream = MotionStream(model, runtime="onnxruntime", onnx_graph=runtime[len("int8="):])
else:
    stream = MotionStream(model, runtime=runtime)
sweeps = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in sorted(Path(folder).glob("*.bin"))]
def pose(t):
    yaw = 0.02 * t
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:2, 3] = [1.0 * t, 0.05 * t]
    return m
net, grid = stream.model, stream.grid
enc = net.encoder
dense = torch.rand(1, enc.out_channels, grid.H, grid.W).contiguous(memory_format=torch.channels_last)
out = {"step": [], "voxelise": [], "vfe": [], "convs": []}
with torch.inference_mode():
    for t in range(3 + reps):
        pts = sweeps[t % len(sweeps)]
        a = clock(); stream.step(pts, pose(t), t * 100_000_000); b = clock()
        x = torch.from_numpy(pts)
        c = clock(); v = net.voxelize(x, torch.zeros(len(x), dtype=torch.int64), grid, 1)
        d = clock(); net.encode(v, 1, grid); e = clock()
        enc.convs(dense); f = clock()
        if t >= 3:
            for k, dt in zip(out, (b - a, d - c, e - d, f - e)):
                out[k].append(dt * 1e3)
print(json.dumps({k: float(np.median(v)) for k, v in out.items()}))
"""


def _child_env(tree: Path, cache: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(tree), "WORKBENCH_CACHE_DIR": str(cache)}


class Child(NamedTuple):
    """One side of the comparison: a tree, the network's engine and weights, annotate's method
    (None: each tree's default; the baseline's default ran the network alone)."""

    tree: Path
    runtime: str
    weights: str = "default"  # "default": the tree's shipped weights; else a checkpoint path
    method: str | None = None


def _step(child: Child, args, cache: Path) -> dict:
    done = subprocess.run([sys.executable, "-c", _STEP_CHILD, str(args.threads), str(args.reps),
                           child.runtime, str(KITTI), "cpu" if args.cpu_clock else "wall",
                           child.weights], cwd=child.tree, env=_child_env(child.tree, cache),
                          capture_output=True, text=True, timeout=900)
    tree, runtime = child.tree, child.runtime
    if done.returncode:
        raise SystemExit(f"{tree} {runtime}: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _annotate(child: Child, out: Path, cache: Path) -> tuple[float, float, int]:
    """(wall s, CPU s of the whole process, sweeps)."""
    tree, runtime = child.tree, child.runtime
    cmd = [sys.executable, "-m", "workbench.cli", "annotate", str(DEMO), "-o", str(out), "--force", "--json"]
    if runtime.startswith("int8="):
        cmd += ["--runtime", "onnxruntime", "--onnx-graph", runtime[len("int8="):]]
    elif runtime != "baseline":
        cmd += ["--runtime", runtime]
    if child.weights != "default":
        cmd += ["--weights", child.weights]
    if child.method is not None:
        cmd += ["--method", child.method]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=tree, env=_child_env(tree, cache), capture_output=True, text=True,
                          timeout=900)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode:
        raise SystemExit(f"{tree} annotate {runtime}: {done.stderr[-2000:]}")
    text = done.stdout
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, int(json.loads(text[text.index("{"):])["sweeps"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", type=Path, required=True, help="a checkout of the code to compare against")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--annotate-rounds", type=int, default=3)
    ap.add_argument("--skip-model", action="store_true")
    ap.add_argument("--skip-annotate", action="store_true")
    ap.add_argument("--int8", type=Path, default=None,
                    help="also an int8 graph (`workbench export --int8 -o FILE`) with onnxruntime")
    ap.add_argument("--cpu-clock", action="store_true",
                    help="model step in the child's thread CPU time (needs --threads 1): a figure that "
                         "other jobs on a shared CPU do not inflate")
    ap.add_argument("--fast", default="fast",
                    help="the fast network's checkpoint (default: the shipped one); 'none' to skip it")
    ap.add_argument("--network-alone", action="store_true",
                    help="annotate also with --method amdnet (the method the baseline's default ran)")
    args = ap.parse_args()
    if args.cpu_clock and args.threads != 1:
        ap.error("--cpu-clock needs --threads 1 (the clock sees one thread)")
    base = args.baseline.resolve()
    engines = {"baseline": Child(base, "baseline"), "torch": Child(ROOT, "torch"),
               "onnxruntime": Child(ROOT, "onnxruntime")}
    if args.int8 is not None:
        engines["int8"] = Child(ROOT, f"int8={args.int8.resolve()}")
    if args.fast != "none":
        sys.path.insert(0, str(ROOT))
        from workbench.model import weights_path

        fast = str(weights_path(args.fast).resolve())
        engines["fast"] = Child(ROOT, "torch", fast)
        engines["fast ORT"] = Child(ROOT, "onnxruntime", fast)
    annotate_engines = dict(engines)
    if args.network_alone:
        annotate_engines["torch alone"] = Child(ROOT, "torch", method="amdnet")
        if "fast" in engines:
            annotate_engines["fast alone"] = engines["fast"]._replace(method="amdnet")
    names = list(engines)
    print(f"baseline {base}, current {ROOT}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        for child in engines.values():  # the graph caches, warmed for every child of this tree
            if child.runtime == "onnxruntime":
                subprocess.run([sys.executable, "-c", "import sys; from workbench.model import "
                                "MotionStream, weights_path, load_checkpoint; MotionStream("
                                "load_checkpoint(weights_path(sys.argv[1]))[0], runtime='onnxruntime')",
                                child.weights], cwd=ROOT, env=_child_env(ROOT, cache), check=True,
                               capture_output=True)
            elif child.runtime == "torch":  # the traced step's graphs (workbench.model.traced)
                subprocess.run([sys.executable, "-m", "workbench.cli", "annotate", str(DEMO), "-o",
                                str(Path(tmp) / "warm.mcap"), "--force", "--end", "1.5",
                                "--weights", child.weights], cwd=ROOT,
                               env=_child_env(ROOT, cache), check=True, capture_output=True)
        if not args.skip_model:
            runs = {name: [] for name in names}
            for _ in range(args.rounds):
                for name in runs:
                    runs[name].append(_step(engines[name], args, cache))
            med = {n: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for n, rs in runs.items()}
            ref = med["baseline"]["step"]
            clock = "thread CPU time" if args.cpu_clock else "wall time"
            print(f"\nmodel step, KITTI sweeps (~124k points), {args.threads} threads, ms of {clock} "
                  f"(median of {args.rounds} rounds x {args.reps} steps):")
            print(f"{'':12s} {'step':>8s} {'ratio':>7s} {'voxelise':>9s} {'VFE':>7s} {'3x3 convs':>10s} "
                  f"{'voxelise+VFE':>13s} {'  without convs':>15s}")
            for n, m in med.items():
                both = m["voxelise"] + m["vfe"]
                stages = (f"{m['voxelise']:9.1f} {m['vfe']:7.1f} {m['convs']:10.1f} {both:13.1f} "
                          f"{both - m['convs']:15.1f}") if engines[n].runtime in ("baseline", "torch") \
                    else "  (inside the graph)"
                print(f"{n:12s} {m['step']:8.1f} {ref / m['step']:6.2f}x {stages}")
        if not args.skip_annotate:
            walls = {name: [] for name in annotate_engines}
            cpus = {k: [] for k in walls}
            sweeps = 0
            for _ in range(args.annotate_rounds):
                for name in walls:
                    out = Path(tmp) / f"{name.replace(' ', '-')}.motion.mcap"
                    wall, cpu, sweeps = _annotate(annotate_engines[name], out, cache)
                    walls[name].append(wall)
                    cpus[name].append(cpu)
            ref, ref_cpu = statistics.median(walls["baseline"]), statistics.median(cpus["baseline"])
            print(f"\nworkbench annotate {DEMO.name} ({sweeps} sweeps), whole process, CLI defaults "
                  f"(median of {args.annotate_rounds}; min in brackets); CPU = user + sys of the process:")
            for n, w in walls.items():
                m, c = statistics.median(w), statistics.median(cpus[n])
                print(f"{n:12s} wall {m:6.2f} s [{min(w):6.2f}]  {sweeps / m:5.2f} sweeps/s  {ref / m:5.2f}x   "
                      f"CPU {c:6.2f} s [{min(cpus[n]):6.2f}]  {sweeps / c * 3600:7.0f} sweeps/core-hour  "
                      f"{ref_cpu / c:5.2f}x")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
