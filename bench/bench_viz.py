"""Logging cost of `viz.Recorder`: ms per frame for 120k points + a 400x400 grid + 10 boxes.

Baseline, measured side by side in the same run: building that frame's numpy arrays (points,
per-point velocity, the grids). Reported: `log_frame` ms/frame, the whole run including the
final flush/close (rerun encodes and writes on background threads), the ratio to the baseline,
a per-stream breakdown, and the .rrd bytes per frame.

    .venv/bin/python bench/bench_viz.py [--frames 20] [--points 120000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from readers.sweep import Sweep
from readers.transforms import from_xyz_yaw
from viz import Recorder, VizConfig
from viz import log as vlog
from workbench.frame import MotionFrame, MotionObject
from workbench.grid import GridConfig


def build(index: int, n_points: int, grid: GridConfig, rng: np.random.Generator
          ) -> tuple[Sweep, MotionFrame]:
    H, W = grid.shape
    xyz = rng.uniform(-40, 40, (n_points, 3)).astype(np.float32)
    velocity = np.zeros((2, H, W), np.float32)
    velocity[:, 150:180, 220:260] = rng.normal(0, 5, (2, 30, 40))
    dyn = (np.hypot(velocity[0], velocity[1]) > 0.8).astype(np.float32)
    pv = np.zeros((n_points, 2), np.float32)
    pv[: n_points // 10] = rng.normal(0, 5, (n_points // 10, 2))
    pd = np.hypot(pv[:, 0], pv[:, 1]) > 0.8
    objects = [MotionObject(np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), 0.8]),
                            np.array([4.5, 1.9, 1.6]), float(rng.uniform(-3, 3)),
                            rng.normal(0, 5, 2), track_id=k) for k in range(10)]
    pose = from_xyz_yaw(index * 1.0, 0.0, 0.0, 0.01 * index)
    t = 1_700_000_000_000_000_000 + index * 100_000_000
    sweep = Sweep(t, np.concatenate([xyz, rng.uniform(0, 1, (n_points, 1)).astype(np.float32)], 1),
                  ("x", "y", "z", "intensity"), "lidar", pose, log_time_ns=t, index=index)
    frame = MotionFrame(t, index, grid, velocity, dyn, pv, pd, objects, pose, "lidar")
    return sweep, frame


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--points", type=int, default=120_000)
    args = ap.parse_args()
    grid = GridConfig()  # 400 x 400 at 0.2 m
    rng = np.random.default_rng(0)

    t0 = time.perf_counter()
    pairs = [build(i, args.points, grid, rng) for i in range(args.frames)]
    baseline_ms = (time.perf_counter() - t0) / args.frames * 1e3

    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "bench.rrd"
        t0 = time.perf_counter()
        rec = Recorder(out, config=VizConfig())
        t1 = time.perf_counter()
        for s, f in pairs:
            rec.log_frame(s, f)
        t2 = time.perf_counter()
        rec.close()
        t3 = time.perf_counter()
        size = out.stat().st_size

        # Per-stream breakdown into a throwaway recording (same calls as log_frame).
        parts = {"points": 0.0, "velocity grid (BEV + ground)": 0.0, "dynamic grid": 0.0,
                 "objects": 0.0}
        with Recorder(Path(d) / "parts.rrd") as r2:
            cfg = r2.config
            for s, f in pairs:
                r2.rec.set_time("frame", sequence=f.index)
                a = time.perf_counter()
                vlog.log_points(r2.rec, s.xyz, f.point_velocity, f.point_dynamic,
                                max_speed_mps=cfg.max_speed_mps)
                b = time.perf_counter()
                vlog.log_velocity_grid(r2.rec, f.grid, f.velocity, max_speed_mps=cfg.max_speed_mps,
                                       ground_z_m=cfg.ground_z_m)
                c = time.perf_counter()
                vlog.log_dynamic_grid(r2.rec, f.dynamic_prob)
                e = time.perf_counter()
                vlog.log_objects(r2.rec, f.grid, f.objects, max_speed_mps=cfg.max_speed_mps,
                                 arrow_s=cfg.arrow_s)
                g = time.perf_counter()
                for k, dt in zip(parts, (b - a, c - b, e - c, g - e)):
                    parts[k] += dt

    n = args.frames
    log_ms = (t2 - t1) / n * 1e3
    total_ms = (t3 - t0) / n * 1e3
    print(f"frames {n}, {args.points} points, grid {grid.H}x{grid.W}, 10 boxes")
    print(f"baseline (build numpy arrays): {baseline_ms:8.2f} ms/frame")
    print(f"log_frame:                     {log_ms:8.2f} ms/frame  ({log_ms / baseline_ms:.2f}x)")
    print(f"incl. open + flush/close:      {total_ms:8.2f} ms/frame  "
          f"({total_ms / baseline_ms:.2f}x)")
    for k, v in parts.items():
        print(f"  {k:30s} {v / n * 1e3:8.2f} ms/frame")
    print(f".rrd size: {size / n / 1e6:.2f} MB/frame")


if __name__ == "__main__":
    main()
