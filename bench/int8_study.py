"""int8 study: post-training static quantization of the exported step, its speed and its cost.

    .venv/bin/python bench/int8_study.py [--logs DIR] [--calib-seed 5] [--calib-sweeps 24]
        [--threads 1] [--reps 12] [--keep DIR]

The exported graph (`workbench export`) is quantized with ONNX Runtime's `quantize_static`
(QDQ, per-channel int8 weights, uint8 activations with `reduce_range` for AVX2 without VNNI,
MinMax calibration; convolutions only: the VFE, scatters, warp and heads' upsampling stay fp32),
calibrated on sweeps of a simulated log (benchmark preset, seed `--calib-seed`, never a
validation log). Then, on the validation logs (benchmark seeds 3-4, 60 sweeps, 4 warm-up, as in
docs/RESULTS.md), with the network alone (method amdnet, annotate's published-grid rules), the
torch runtime, the fp32 graph and the int8 graph are scored: EPE-dyn, AP and the share of static
points called moving, with and without the road; and each graph's ms per step at 120k points
(KITTI sweeps when present), in this thread's CPU time at `--threads` 1 so that other jobs on a
shared CPU do not skew it. The issue's rule: ship int8 only if each figure is within 5 %.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from workbench.eval import EvalConfig, ModelMethod, evaluate, simulate_benchmark
from workbench.model import MotionStream, default_weights_path, load_checkpoint
from workbench.model.quantize import quantize_step
from workbench.model.runtime import OnnxStep

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-odometry-00" / "sequences" / "00" / "velodyne"


def _timing(graphs: dict[str, OnnxStep], model, reps: int) -> dict[str, float]:
    """Median ms (thread CPU time) of one step, fp32 and int8 interleaved, on 120k-point sweeps."""
    files = sorted(KITTI.glob("*.bin")) if KITTI.is_dir() else []
    if files:
        sweeps = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]
    else:
        rng = np.random.default_rng(0)
        r, a = rng.uniform(2, 45, 120_000), rng.uniform(-np.pi, np.pi, 120_000)
        sweeps = [np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-2, 1.5, 120_000),
                        rng.uniform(0, 1, 120_000)].astype(np.float32)]
    net = MotionStream(model).model
    times = {k: [] for k in graphs}
    for t in range(reps + 2):
        pts = torch.from_numpy(sweeps[t % len(sweeps)])
        voxels = net.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64), net.config.grid, 1)
        for name, g in graphs.items():
            feeds = g.feeds(voxels, None, None)
            start = time.thread_time()
            g.session.run(None, feeds)
            if t >= 2:
                times[name].append((time.thread_time() - start) * 1e3)
    return {k: float(np.median(v)) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=Path, default=None, help="folder for the simulated logs (kept)")
    ap.add_argument("--calib-seed", type=int, default=5)
    ap.add_argument("--calib-sweeps", type=int, default=24)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=12)
    ap.add_argument("--keep", type=Path, default=None, help="folder for the graphs (default: a temp folder)")
    ap.add_argument("--scope", choices=("all", "backbone"), default="all",
                    help="quantize every conv, or the backbone's only (heads, cell, encoder in fp32)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    work = Path(args.keep or tempfile.mkdtemp(prefix="int8-"))
    work.mkdir(parents=True, exist_ok=True)
    logs_dir = args.logs or work / "logs"
    validation = simulate_benchmark(logs_dir, 2, first_seed=3)
    (calib_log,) = simulate_benchmark(logs_dir, 1, first_seed=args.calib_seed)
    model, meta = load_checkpoint(default_weights_path())
    fp32 = OnnxStep(model, threads=args.threads)
    t = time.perf_counter()
    int8_path = quantize_step(model, work / f"amdnet_int8_{args.scope}.onnx", calib_log,
                              sweeps=args.calib_sweeps, scope=args.scope, threads=args.threads,
                              force=True)
    print(f"calibrated on {args.calib_sweeps} sweeps of {calib_log.name}, quantized "
          f"({args.scope}) in {time.perf_counter() - t:.0f} s")
    int8 = OnnxStep(model, threads=args.threads, graph=int8_path)
    speed = _timing({"fp32 graph": fp32, "int8 graph": int8}, model, args.reps)
    print("ms per step at 120k points (thread CPU time, median): "
          + ", ".join(f"{k} {v:.1f}" for k, v in speed.items())
          + f"; int8 / fp32 = {speed['int8 graph'] / speed['fp32 graph']:.2f}")

    methods = []
    for name, runtime, graph in (("torch", "torch", None), ("onnxruntime", "onnxruntime", None),
                                 ("int8", "onnxruntime", int8_path)):
        m = ModelMethod(name, model, meta, method="amdnet")
        # The eval method streams with its own MotionStream; give it the runtime under study.
        m._stream = MotionStream(model, runtime=runtime, onnx_graph=graph)
        methods.append(m)
    result = evaluate(validation, methods, EvalConfig(warmup_sweeps=4, objects=None))
    rows = {}
    for name, r in result.methods.items():
        rows[name] = {f"{part}_{k}": getattr(r, part).summary()[k] for part in ("all", "no_road")
                      for k in ("epe_dynamic", "ap", "static_called_moving")}
    base = rows["torch"]
    print("\nvalidation (benchmark seeds 3-4, warm-up 4), network alone:")
    print(f"{'':12s}" + "".join(f"{k:>28s}" for k in base))
    for name, row in rows.items():
        print(f"{name:12s}" + "".join(f"{v:12.4f} ({(v / base[k] - 1) * 100:+6.1f} %)" for k, v in row.items()))
    worst = max(abs(v / base[k] - 1) for k, v in rows["int8"].items())
    verdict = "within" if worst <= 0.05 else "NOT within"
    print(f"\nint8's largest relative change {worst * 100:.1f} %: {verdict} the 5 % rule")
    report = work / f"int8_study_{args.scope}.json"
    report.write_text(json.dumps({"scope": args.scope, "speed_ms": speed, "validation": rows}, indent=2))
    print(f"figures in {report}")


if __name__ == "__main__":
    main()
