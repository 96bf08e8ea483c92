"""What bf16 would buy on this CPU: the model step under torch's CPU autocast, and the backbone
alone with bf16 weights, each against fp32 side by side (alternating rounds), on the KITTI
sweeps (~124k points) with the shipped weights.

    .venv/bin/python bench/bench_bf16.py [--threads 2] [--reps 8] [--rounds 3]

A study, not a feature: nothing in annotate runs bf16. It pays only where the CPU has bf16
instructions (AVX-512 bf16 or AMX; `grep -o 'avx512_bf16\\|amx_bf16' /proc/cpuinfo`); elsewhere
torch emulates it and it is slower. The step's largest output differences against fp32 are
printed too (the velocity in m/s, the dynamic probability), over the same sweeps.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_model import _pose  # noqa: E402  (the same turning 10 m/s drive; bench/ is on the path)
from workbench.model import MotionStream, load_default_model  # noqa: E402

KITTI = ROOT.parent / "shared" / "data" / "kitti-odometry-00" / "sequences" / "00" / "velodyne"


def _steps(model, sweeps, reps: int, bf16: bool):
    """ms of each step after 3 warm-up steps, and the last step's grids."""
    stream = MotionStream(model)
    times, out = [], None
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for t in range(3 + reps):
            a = time.perf_counter()
            out = stream.step(sweeps[t % len(sweeps)], _pose(t), t * 100_000_000)
            if t >= 3:
                times.append((time.perf_counter() - a) * 1e3)
    return statistics.median(times), out


def _backbone(net, x, reps: int) -> float:
    with torch.inference_mode():
        for _ in range(2):
            net(x)
        times = []
        for _ in range(reps):
            a = time.perf_counter()
            net(x)
            times.append((time.perf_counter() - a) * 1e3)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    native = sorted({f for f in ("avx512_bf16", "amx_bf16") if f in flags.split()})
    print(f"torch {torch.__version__}, {args.threads} threads; CPU bf16 instructions: "
          f"{', '.join(native) or 'none (emulated: expect it slower)'}")
    model, _ = load_default_model()
    sweeps = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in sorted(KITTI.glob("*.bin"))]
    channels = model.config.hidden_channels
    x32 = torch.rand(1, channels, *model.config.grid.shape).contiguous(
        memory_format=torch.channels_last)
    bb32 = copy.deepcopy(model.backbone).to(memory_format=torch.channels_last)
    bb16 = copy.deepcopy(model.backbone).to(torch.bfloat16).to(memory_format=torch.channels_last)
    x16 = x32.to(torch.bfloat16)
    rows = {"step fp32": [], "step autocast bf16": [], "backbone fp32": [], "backbone bf16": []}
    diff = {}
    for _ in range(args.rounds):
        ms32, out32 = _steps(model, sweeps, args.reps, bf16=False)
        ms16, out16 = _steps(model, sweeps, args.reps, bf16=True)
        rows["step fp32"].append(ms32)
        rows["step autocast bf16"].append(ms16)
        rows["backbone fp32"].append(_backbone(bb32, x32, args.reps))
        rows["backbone bf16"].append(_backbone(bb16, x16, args.reps))
        diff = {"velocity m/s": float(np.abs(out32.velocity - out16.velocity).max()),
                "p_dynamic": float(np.abs(out32.dynamic_prob - out16.dynamic_prob).max())}
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"ms of wall time, median of {args.rounds} rounds x {args.reps} reps:")
    for k, v in med.items():
        base = med["step fp32"] if k.startswith("step") else med["backbone fp32"]
        print(f"  {k:20s} {v:7.1f}   {base / v:4.2f}x fp32")
    print("largest difference of the last step, bf16 against fp32: "
          + ", ".join(f"{k} {v:.3g}" for k, v in diff.items()))


if __name__ == "__main__":
    main()
