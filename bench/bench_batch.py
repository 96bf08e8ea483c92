"""`workbench batch` throughput: 2 local workers against 1, and the Ray engine against local.

    .venv/bin/python bench/bench_batch.py [--logs 4 --sweeps 30] [--ray-logs 2 --ray-sweeps 100]
        [--sensor vlp32c] [--grid-m 25.6] [--rounds 1] [--skip-ray] [--work DIR]

(a) The same `--logs` simulated logs run through `run_batch` (local engine, `force`) with 1
worker (torch on all cores) and with 2 workers (torch on cores // 2 each: the same thread
budget, printed with each figure), alternating over `--rounds`; wall time covers the whole
batch, worker start and model loads included (the forkserver, which imports torch once per
driver, is started by an untimed warm-up run). Target: 2 workers >= 1.6x the sweeps/s of 1
worker on this 2-core machine.
(b) `--ray-logs` logs of `--ray-sweeps` sweeps (>= 100) through the Ray engine (2 actors on a
local `ray.init(num_cpus=2)` on 127.0.0.1, started before the clock: a cluster exists before
a batch) and the
local engine (2 workers), alternating. Overhead per log = (ray - local) / local wall time with
each engine's one-off worker start (processes up, model loaded: `BatchReport.engine_start_s`)
taken out, since it is paid once per batch, not per log; the whole-batch figure with it is
printed too. Target < 5 %.

Input: the simulator's demo scene (VLP-32C by default). Model: the default `ModelConfig` on
a +-`--grid-m` m square grid, random init (weights do not change the cost). The load average
is printed with each figure: other jobs on a shared CPU skew wall times.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings
from pathlib import Path

TARGET_SPEEDUP = 1.6
TARGET_RAY_OVERHEAD = 0.05


def _logs(work: Path, n: int, sweeps: int, sensor: str) -> list[str]:
    from workbench.sim import preset_config, simulate_log

    paths = []
    for i in range(n):
        p = work / f"{sensor}_{sweeps}_{i}.mcap"
        if not p.exists():
            t = time.perf_counter()
            s = simulate_log(preset_config("demo", seed=100 + i, duration_s=sweeps / 10,
                                           sensor=sensor), p)
            print(f"simulated {p.name}: {s.sweeps} sweeps, {s.points / s.sweeps:.0f} points a "
                  f"sweep in {time.perf_counter() - t:.0f} s", flush=True)
        paths.append(str(p))
    return paths


def _weights(work: Path, grid_m: float) -> str:
    import torch

    from workbench.grid import GridConfig
    from workbench.model import AMDNet, ModelConfig, save_checkpoint

    path = work / f"default_{grid_m:g}m.safetensors"
    if not path.exists():
        torch.manual_seed(0)
        save_checkpoint(path, AMDNet(ModelConfig(grid=GridConfig.square(grid_m))).eval())
    return str(path)


def _run(logs: list[str], out: Path, weights: str, workers: int, engine: str
         ) -> tuple[float, int, float]:
    from workbench.batch import BatchConfig, EngineKind, run_batch

    cfg = BatchConfig(out=str(out), workers=workers, weights=weights, engine=EngineKind(engine),
                      force=True)
    t = time.perf_counter()
    report = run_batch(logs, cfg)
    wall = time.perf_counter() - t
    bad = [j for j in report.jobs if j["status"] != "done"]
    assert not bad, bad
    return wall, report.sweeps, report.engine_start_s


def _load() -> str:
    return f"load {os.getloadavg()[0]:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--sweeps", type=int, default=30)
    ap.add_argument("--ray-logs", type=int, default=2)
    ap.add_argument("--ray-sweeps", type=int, default=100)
    ap.add_argument("--sensor", default="vlp32c")
    ap.add_argument("--grid-m", type=float, default=25.6)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--skip-ray", action="store_true")
    ap.add_argument("--work", type=Path, default=None, help="keep logs here between runs")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    weights = _weights(work, args.grid_m)
    print(f"{os.cpu_count()} CPUs, {_load()} before the runs; grid +-{args.grid_m} m", flush=True)

    logs = _logs(work, args.logs, args.sweeps, args.sensor)
    # Untimed: starts the forkserver (it imports torch once for the life of the driver)
    _run(logs[:1], work / "out_warmup", weights, 1, "local")
    from workbench.batch.local import cpu_count

    one, two = [], []
    for r in range(args.rounds):
        for workers, acc in ((1, one), (2, two)):
            wall, sweeps, _ = _run(logs, work / f"out_{workers}", weights, workers, "local")
            acc.append(sweeps / wall)
            threads = max(1, cpu_count() // workers)  # what LocalEngine gives each worker
            print(f"round {r + 1}: local {workers} worker(s) x {threads} torch thread(s): "
                  f"{sweeps} sweeps in {wall:.1f} s = {sweeps / wall:.2f} sweeps/s ({_load()})",
                  flush=True)
    speedup = statistics.median(two) / statistics.median(one)
    print(f"2 workers / 1 worker throughput: {speedup:.2f}x (median of {args.rounds}); target "
          f">= {TARGET_SPEEDUP}: {'met' if speedup >= TARGET_SPEEDUP else 'MISSED'}", flush=True)

    if args.skip_ray:
        return
    # Loopback only: Ray turns 127.0.0.1 into the machine's outward address unless it sees a
    # single-node machine (tests/test_batch_ray.py says how); read when Ray is imported.
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    try:
        import ray
        from ray._private import ray_constants
    except ImportError:
        print("ray is not installed: Ray overhead not measured")
        return
    ray_constants.ENABLE_RAY_CLUSTER = False
    logs = _logs(work, args.ray_logs, args.ray_sweeps, args.sensor)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             _node_ip_address="127.0.0.1")
    nodes = {n["NodeManagerAddress"] for n in ray.nodes()}
    assert nodes == {"127.0.0.1"}, f"Ray is not on loopback: {nodes}"
    try:
        overheads, whole = [], []
        for r in range(args.rounds):
            t_local, n, s_local = _run(logs, work / "out_local2", weights, 2, "local")
            t_ray, _, s_ray = _run(logs, work / "out_ray2", weights, 2, "ray")
            whole.append((t_ray - t_local) / t_local)
            per_log = ((t_ray - s_ray) - (t_local - s_local)) / (t_local - s_local)
            overheads.append(per_log)
            print(f"round {r + 1}: {len(logs)} logs x {n // len(logs)} sweeps: local {t_local:.1f} s"
                  f" (workers started in {s_local:.1f} s), ray {t_ray:.1f} s (actors started in "
                  f"{s_ray:.1f} s); per log, start excluded: {100 * per_log:+.1f} %; whole batch, "
                  f"start included: {100 * whole[-1]:+.1f} % ({_load()})", flush=True)
        o = statistics.median(overheads)
        print(f"Ray overhead per log against the local engine (worker start excluded, reported "
              f"above): {100 * o:+.1f} % (median of {args.rounds}); whole batch "
              f"{100 * statistics.median(whole):+.1f} %; target < {100 * TARGET_RAY_OVERHEAD:.0f} %: "
              f"{'met' if o < TARGET_RAY_OVERHEAD else 'MISSED'}")
    finally:
        ray.shutdown()


if __name__ == "__main__":
    main()
