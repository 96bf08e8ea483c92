"""`workbench annotate` throughput against the model alone, and peak memory against log length.

    .venv/bin/python bench/bench_annotate.py [--sweeps 20] [--rounds 2] [--threads 1,2]
        [--model shipped|biased|static|random] [--dynamic-fraction 0.03] [--inline-too]
        [--rss-short 40 --rss-long 200 | --skip-rss] [--skip-throughput] [--keep DIR]

(a) End-to-end `annotate_log` frames/s (read, decode, untwist, copy every record, model,
objects, tracker, encode the four channels, compress, atomic write) divided by model-only
frames/s (`MotionStream.step` over the same sweeps, decoded beforehand), both at the same torch
thread count, measured side by side in this run, alternating, over `--rounds`. Target >= 0.85.
Every thread count in `--threads` is measured the same way, so the annotate frames/s at each
shows which default is fastest end to end. Wall and process CPU time are both given, and the
CPU that other processes used meanwhile (in cores; and the machine's niced CPU, this process's
niced threads included): on a shared CPU that is what skews wall time.
With the kernel's autogroup scheduling on (`/proc/sys/kernel/sched_autogroup_enabled`), a
process's nice value only ranks it within its own process session (setsid), so a nice-19 job
started from another terminal's process session still takes a full core beside the benchmark
(the "niced" figure shows it). `--boost` runs this benchmark in a process session of its own
whose autogroup has nice -10 (root only), so that such a job yields to it, as a nice 19 is
meant to.
(b) Peak RSS of `annotate_log` in a fresh subprocess on a short and a long log: it must not grow
with the log's length (the issue asks for a 2 GB log in < 1.5 GB; extrapolated from the slope).

Input: the simulator's benchmark scene with the HDL-64E preset (~130k points a sweep, zstd).
Models (`--model`):
- `shipped` (default): the shipped weights (`workbench.model.default_weights_path()`), so the
  segmentation, and with it the objects a frame, are what a real run on this scene produces.
- `biased`: the default (lean) `ModelConfig`, random init, its segmentation bias shifted until
  `--dynamic-fraction` of the first sweep's cells are dynamic and its vx bias set to 3 m/s, so
  that many clusters pass the speed floor (a stress test of DBSCAN, boxes and the tracker).
- `static`: random init with every cell static (no clustering: the pipeline's own cost).
- `random`: random init as it is (one cell in four dynamic everywhere: the worst case).
Weights do not change the model's own cost (same config), only what follows it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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
from workbench.model import (AMDNet, ModelConfig, MotionStream, default_weights_path,
                             load_checkpoint, save_checkpoint)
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


def _random_model(log: Path, kind: str, dynamic_fraction: float) -> AMDNet:
    torch.manual_seed(0)
    model = AMDNet(ModelConfig()).eval()
    if kind == "random":
        return model
    if kind == "static":  # DBSCAN never runs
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


def _weights(args, work: Path, log: Path | None) -> Path:
    if args.model == "shipped":
        return default_weights_path()
    path = work / f"lean_{args.model}.safetensors"
    if not path.exists():
        if log is None:
            raise SystemExit(f"--model {args.model} needs the throughput log; run without "
                             f"--skip-throughput or use --model shipped")
        save_checkpoint(path, _random_model(log, args.model, args.dynamic_fraction))
    return path


class _Others:
    """CPU time other processes used while this one ran a timed block (from /proc/stat): all
    of it, niced or not (`cores`), and the machine's niced CPU time (`nice_cores`), which
    includes this process's own threads when annotate lowers its pipeline threads' priority
    (torch on every core: `workbench.annotate._placement`)."""

    def __enter__(self) -> "_Others":
        self._t, self._busy = time.perf_counter(), self._stat()
        self._self = self._own()
        return self

    def __exit__(self, *exc) -> None:
        busy, nice = (b - a for b, a in zip(self._stat(), self._busy))
        wall = time.perf_counter() - self._t
        self.cores = max(busy + nice - (self._own() - self._self), 0.0) / wall
        self.nice_cores = nice / wall

    @staticmethod
    def _stat() -> tuple[float, float]:
        try:
            v = [int(x) for x in open("/proc/stat").readline().split()[1:]]
        except OSError:
            return 0.0, 0.0
        hz = os.sysconf("SC_CLK_TCK")
        return (v[0] + v[2] + v[5] + v[6]) / hz, v[1] / hz  # (user+system+irq+softirq, nice)

    @staticmethod
    def _own() -> float:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime

    def __str__(self) -> str:
        return f"others {self.cores:.2f} cores; niced {self.nice_cores:.2f} cores, own included"


def _model_only(model: AMDNet, inputs: list) -> tuple[float, float, _Others]:
    stream = MotionStream(model)
    with _Others() as others:
        wall, cpu = time.perf_counter(), time.process_time()
        for points, pose, t_ns in inputs:
            stream.step(points, pose, t_ns)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return wall, cpu, others


def _end_to_end(log: Path, out: Path, weights: Path, threads: int, pipelined: bool):
    config = AnnotateConfig(pipelined=pipelined, torch_threads=threads)
    with _Others() as others:
        wall, cpu = time.perf_counter(), time.process_time()
        summary = annotate_log(log, out, weights=weights, overwrite=True, config=config)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return wall, cpu, others, summary


def _throughput(args, work: Path) -> None:
    log = _simulate(work / f"hdl64_{args.sweeps}.mcap", args.sweeps)
    weights = _weights(args, work, log)
    model, _ = load_checkpoint(weights)
    adapter = InputAdapter(model.config.point_features)
    inputs = [(adapter(s), s.world_from_sensor, s.t_ns) for s in open_log(log).sweeps()]
    n = len(inputs)
    print(f"{n} sweeps, {np.mean([len(p) for p, _, _ in inputs]):.0f} points a sweep, grid "
          f"{model.config.grid.H}x{model.config.grid.W}, model {args.model} ({weights.name}), "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    modes = {"pipelined": True, **({"inline": False} if args.inline_too else {})}
    walls = {t: {"model": [], **{m: [] for m in modes}} for t in args.threads}
    cpus = {t: {"model": [], **{m: [] for m in modes}} for t in args.threads}
    for r in range(args.rounds):  # every setting in every round: drift in the load hits all
        for threads in args.threads:
            torch.set_num_threads(threads)
            m_wall, m_cpu, others = _model_only(model, inputs)
            walls[threads]["model"].append(m_wall)
            cpus[threads]["model"].append(m_cpu)
            print(f"round {r + 1}, torch {threads} thread(s): model only {n / m_wall:.2f} frames/s "
                  f"({m_cpu / n * 1e3:.0f} ms CPU a frame; {others})")
            for name, pipelined in modes.items():
                e_wall, e_cpu, others, s = _end_to_end(log, work / "out.motion.mcap", weights,
                                                       threads, pipelined)
                walls[threads][name].append(e_wall)
                cpus[threads][name].append(e_cpu)
                print(f"  annotate ({name}) {n / e_wall:.2f} frames/s ({e_cpu / n * 1e3:.0f} ms "
                      f"CPU a frame, model step {s.model_seconds / n * 1e3:.0f} ms; "
                      f"{s.moving_objects / n:.1f} objects a frame, {s.tracks} tracks; {others})"
                      f": ratio {m_wall / e_wall:.3f}")
    rows = {}
    for threads in args.threads:
        w, c = walls[threads], cpus[threads]
        for name in modes:
            rows[(threads, name)] = (n / min(w[name]), n / min(w["model"]),
                                     min(w["model"]) / min(w[name]),
                                     float(np.median(w["model"]) / np.median(w[name])),
                                     min(c["model"]) / min(c[name]))
    print(f"\nsummary (best of {args.rounds} rounds; on a shared CPU the least disturbed run is "
          f"the estimate):")
    for (threads, name), (fps, m_fps, best, med, cpu) in rows.items():
        print(f"  torch {threads} thread(s), annotate ({name}): {fps:.2f} frames/s, model only "
              f"{m_fps:.2f}; ratio {best:.3f} ({med:.3f} median), target >= {TARGET_RATIO}: "
              f"{'met' if best >= TARGET_RATIO else 'MISSED'}; CPU-time ratio {cpu:.3f}")
    (threads, name), (fps, *_) = max(rows.items(), key=lambda kv: kv[1][0])
    print(f"fastest end to end: annotate ({name}) with torch on {threads} thread(s), "
          f"{fps:.2f} frames/s")


_CHILD = """
import json, resource, sys, time, warnings
warnings.simplefilter("ignore")
from workbench.annotate import AnnotateConfig, annotate_log
t = time.perf_counter()
s = annotate_log(sys.argv[1], sys.argv[2], weights=sys.argv[3], overwrite=True,
                 config=AnnotateConfig(torch_threads=int(sys.argv[4])))
print(json.dumps({"sweeps": s.sweeps, "seconds": time.perf_counter() - t,
                  "max_rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def _rss(args, work: Path) -> None:
    rows = []
    for sweeps in (args.rss_short, args.rss_long):
        log = _simulate(work / f"hdl64_{sweeps}.mcap", sweeps)
        weights = _weights(args, work, log)
        done = subprocess.run([sys.executable, "-c", _CHILD, str(log), str(work / "rss.mcap"),
                               str(weights), str(args.threads[0])],
                              capture_output=True, text=True, check=True)
        r = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append((log.stat().st_size, r))
        print(f"{sweeps} sweeps, {log.stat().st_size / 1e6:.0f} MB log: peak RSS "
              f"{r['max_rss_kib'] / 1024:.0f} MiB ({r['sweeps'] / r['seconds']:.2f} frames/s, "
              f"torch {args.threads[0]} thread(s))")
    (b0, r0), (b1, r1) = rows
    slope = (r1["max_rss_kib"] - r0["max_rss_kib"]) * 1024 / (b1 - b0)  # bytes of RSS per log byte
    at_2gb = r1["max_rss_kib"] * 1024 + max(slope, 0.0) * (2e9 - b1)
    if b1 >= 2e9:
        print(f"RSS growth {slope * 1e3:.2f} MB per GB of log; the {b1 / 1e9:.2f} GB log peaked at "
              f"{r1['max_rss_kib'] * 1024 / 2**30:.2f} GiB RSS (target < 1.5 GB for 2 GB, measured)")
    else:
        print(f"RSS growth {slope * 1e3:.2f} MB per GB of log; a 2 GB log extrapolates to "
              f"{at_2gb / 2**30:.2f} GiB peak RSS (target < 1.5 GB; extrapolated: pass "
              f"--rss-long 1400 for a 2 GB log)")


def _scheduling(boost: bool) -> None:
    try:
        autogroup = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        autogroup = False
    if boost:
        try:
            os.setsid()  # a new session is a new autogroup
        except OSError:
            pass  # already a session leader: its own group
        try:
            Path("/proc/self/autogroup").write_text("-10")
        except OSError as e:
            raise SystemExit(f"--boost: cannot set this session's autogroup nice: {e}")
    if autogroup:
        group = Path("/proc/self/autogroup").read_text().strip()
        print(f"autogroup scheduling on; this benchmark runs in {group}"
              + ("" if boost else " (niced jobs of other process sessions still get their share: "
                                  "see --boost)"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sweeps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=lambda s: [int(x) for x in s.split(",")], default=[1, 2],
                    help="torch thread counts to measure, comma-separated (default 1,2)")
    ap.add_argument("--model", choices=("shipped", "biased", "static", "random"),
                    default="shipped")
    ap.add_argument("--dynamic-fraction", type=float, default=0.03,
                    help="--model biased: fraction of dynamic cells (3 %%: a busy street)")
    ap.add_argument("--rss-short", type=int, default=40)
    ap.add_argument("--rss-long", type=int, default=200)
    ap.add_argument("--skip-rss", action="store_true")
    ap.add_argument("--inline-too", action="store_true",
                    help="also time annotate with pipelined=False (every stage in one thread)")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="keep (and reuse) the logs here")
    ap.add_argument("--boost", action="store_true",
                    help="own process session, autogroup nice -10 (see above; root only)")
    args = ap.parse_args()
    _scheduling(args.boost)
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
