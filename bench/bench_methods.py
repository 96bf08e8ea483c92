"""Speed of the methods, side by side: annotate frames/s with `amdnet` on the logged poses (the
pipeline before the ego-motion refinement and the rigid check), `amdnet`, `hybrid` and `rigid`
on refined poses, and the ego-motion refinement's time a sweep.

    .venv/bin/python bench/bench_methods.py [--log LOG] [--seconds 2] [--reps 2]

The log defaults to a simulated `train`-preset log (HDL-64E, ~130k points a sweep), written once
into a temporary folder. Each rep annotates the first `--seconds` of the log with each method in
turn (torch on 1 thread, annotate's default on 2 cores; the same shipped weights), so the
methods share the machine's state; the medians and the ratios to `amdnet` are printed. The
refinement is timed alone on the same sweeps (`workbench.odometry.EgoMotion.step`, the sweeps
decoded beforehand).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from readers import open_log  # noqa: E402
from workbench.annotate import AnnotateConfig, annotate_log  # noqa: E402
from workbench.methods import Method  # noqa: E402
from workbench.odometry import EgoMotion, EgoMotionConfig, PoseMode  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", type=Path)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log = args.log
        if log is None:
            from workbench.sim import preset_config, simulate_log

            log = tmp / "train.mcap"
            simulate_log(preset_config("train", seed=3, duration_s=args.seconds + 0.5), log)
        runs = {"amdnet, logged poses (before the check)": (Method.AMDNET, PoseMode.LOGGED),
                "amdnet, refined": (Method.AMDNET, PoseMode.REFINE),
                "hybrid, refined (default)": (Method.HYBRID, PoseMode.REFINE),
                "rigid, refined": (Method.RIGID, PoseMode.REFINE)}
        fps: dict[str, list[float]] = {name: [] for name in runs}
        for _ in range(args.reps):
            for name, (m, mode) in runs.items():
                s = annotate_log(log, tmp / "out.mcap", overwrite=True, config=AnnotateConfig(
                    method=m, ego_motion=EgoMotionConfig(mode=mode), end_s=args.seconds,
                    torch_threads=1))
                fps[name].append(s.fps)
        sweeps = [s for s, _ in zip(open_log(log).sweeps(), range(int(args.seconds * 10)))]
        points = statistics.mean(len(s.points) for s in sweeps)
        em = EgoMotion()
        t = []
        for s in sweeps:
            t0 = time.perf_counter()
            em.step(s)
            t.append(time.perf_counter() - t0)
    base_name = next(iter(fps))
    base = statistics.median(fps[base_name])
    print(f"{len(sweeps)} sweeps of {points:.0f} points, {args.reps} reps")
    for name, v in fps.items():
        med = statistics.median(v)
        print(f"annotate {name:40s} {med:5.2f} sweeps/s  ({med / base:.2f}x the first)  "
              f"runs: {', '.join(f'{x:.2f}' for x in v)}")
    print(f"ego-motion refinement: median {1e3 * statistics.median(t[1:]):.1f} ms a sweep "
          f"(first sweep, preprocessing only: {1e3 * t[0]:.1f} ms)")


if __name__ == "__main__":
    main()
