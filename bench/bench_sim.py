"""Simulator throughput: sweeps per second of a whole HDL-64E log (scene, ray casting, GT,
encoding, zstd, atomic write), against the 5 sweeps/s target.

    .venv/bin/python bench/bench_sim.py [--duration-s 4] [--sensor hdl64] [--seed 0]

Also times the ray casting alone (`simulate_sweep`) side by side, so the share of the writing
is visible. Run it on a quiet machine: other jobs on the 2 cores skew the figure.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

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
    args = ap.parse_args()
    cfg = preset_config(args.preset, seed=args.seed, duration_s=args.duration_s,
                        sensor=args.sensor)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t = time.perf_counter()
        s = simulate_log(cfg, path)
        full_s = time.perf_counter() - t
        size_mb = path.stat().st_size / 1e6

    scene = build_scene(cfg)
    scan = make_scan(cfg.sensor, cfg.time_slices)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for k in range(s.sweeps):
        simulate_sweep(scene, scan, k * 0.1, rng)
    cast_s = time.perf_counter() - t

    rate = s.sweeps / full_s
    print(f"{cfg.sensor.name}, preset {args.preset}, {s.sweeps} sweeps, "
          f"{s.points / s.sweeps:.0f} points/sweep, {size_mb / s.sweeps:.2f} MB/sweep")
    print(f"whole pipeline (incl. writing): {rate:.2f} sweeps/s "
          f"({full_s:.2f} s for {args.duration_s:g} s of log)")
    print(f"ray casting only:               {s.sweeps / cast_s:.2f} sweeps/s")
    print(f"ratio vs the {TARGET_SWEEPS_PER_S:g} sweeps/s target: {rate / TARGET_SWEEPS_PER_S:.2f}x")


if __name__ == "__main__":
    main()
