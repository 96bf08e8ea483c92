"""Simulator throughput: sweeps per second of a whole HDL-64E log (scene, ray casting, GT,
encoding, zstd, atomic write), against the 5 sweeps/s target.

    .venv/bin/python bench/bench_sim.py [--duration-s 4] [--sensor hdl64] [--seed 0]

Also times the ray casting alone (`simulate_sweep`) side by side, so the share of the writing
is visible. Run it on a quiet machine: other jobs on the 2 cores skew the figure.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from readers.writer import Compression
from workbench.sim import preset_config, simulate_log
from workbench.sim.lidar import make_scan, simulate_sweep
from workbench.sim.scene import build_scene

TARGET_SWEEPS_PER_S = 5.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration-s", type=float, default=4.0)
    ap.add_argument("--sensor", default="hdl64")
    ap.add_argument("--preset", default="train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compression", default="zstd", choices=[c.value for c in Compression])
    args = ap.parse_args()
    cfg = preset_config(args.preset, seed=args.seed, duration_s=args.duration_s,
                        sensor=args.sensor, compression=Compression(args.compression))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t, cpu = time.perf_counter(), time.process_time()
        s = simulate_log(cfg, path)
        full_s, full_cpu = time.perf_counter() - t, time.process_time() - cpu
        size_mb = path.stat().st_size / 1e6

    scene = build_scene(cfg)
    scan = make_scan(cfg.sensor, cfg.time_slices)
    rng = np.random.default_rng(0)
    t, cpu = time.perf_counter(), time.process_time()
    for k in range(s.sweeps):
        simulate_sweep(scene, scan, k * 0.1, rng)
    cast_s, cast_cpu = time.perf_counter() - t, time.process_time() - cpu

    rate = s.sweeps / full_s
    print(f"{cfg.sensor.name}, preset {args.preset}, {args.compression}, {s.sweeps} sweeps, "
          f"{s.points / s.sweeps:.0f} points/sweep, {size_mb / s.sweeps:.2f} MB/sweep")
    print(f"whole pipeline (incl. writing): {rate:.2f} sweeps/s "
          f"({full_s:.2f} s for {args.duration_s:g} s of log)")
    print(f"ray casting only:               {s.sweeps / cast_s:.2f} sweeps/s")
    # CPU seconds (all threads) per sweep: what the figure would be on dedicated cores.
    print(f"CPU time per sweep: whole {full_cpu / s.sweeps * 1e3:.0f} ms, ray casting "
          f"{cast_cpu / s.sweeps * 1e3:.0f} ms (load average now {os.getloadavg()[0]:.1f})")
    print(f"ratio vs the {TARGET_SWEEPS_PER_S:g} sweeps/s target: "
          f"{rate / TARGET_SWEEPS_PER_S:.2f}x")


if __name__ == "__main__":
    main()
