"""`workbench batch` on a first run: planning while dispatching against planning first.

    .venv/bin/python bench/bench_batch_plan.py [--logs 4 --sweeps 100] [--workers 2]
        [--baseline REV] [--rounds 2] [--cold] [--work DIR]

A first run over logs it has never seen must hash every input for its job key. Until cf0e53d
(2026-12-17) the driver hashed all of them before it started a worker; now (`PlanStream`) jobs
are released as their digests come in, in source order, and the workers start on the first
logs while the later ones are hashed. This runs the same batch (`--logs` simulated demo logs of `--sweeps`
VLP-32C sweeps, a fresh output folder and ledger each time, so every input is hashed) with this
tree's code and with git revision `--baseline` (default fc8f5a1, the last commit before the
change, checked out into a temporary worktree), alternating over `--rounds`, each in its own
interpreter, and prints per run the time until the first job was running (the progress
callback's first `running > 0`) and the whole batch's wall time, then the medians and the
ratios baseline / this tree. `--cold` drops the page cache before each run (root only), as on
a first pass over logs nobody has read since they were copied in.

The digests are a small part of the work here (sha256 ~0.28 GB/s a core on this VM, against
~15-30 MB/s a worker of annotation), so the whole-batch figure moves little on local files:
the first-job latency is the figure this change is for, and it grows with the inputs' size
and with how slowly they are read (S3, network file systems).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHILD = r"""
import json, sys, time, warnings
warnings.simplefilter("ignore")
from workbench.batch import BatchConfig, run_batch
logs, out, state, weights, workers = json.loads(sys.argv[1])
first = []
t0 = time.perf_counter()
def progress(p):
    if p.running > 0 and not first:
        first.append(time.perf_counter() - t0)
report = run_batch(logs, BatchConfig(out=out, state_dir=state, weights=weights, workers=workers),
                   progress=progress)
wall = time.perf_counter() - t0
bad = [j for j in report.jobs if j["status"] != "done"]
assert not bad, bad
print(json.dumps({"first_s": first[0] if first else None, "wall_s": wall,
                  "sweeps": report.sweeps}))
"""


def _logs(work: Path, n: int, sweeps: int) -> list[str]:
    from workbench.sim import preset_config, simulate_log

    paths = []
    for i in range(n):
        p = work / f"log_{sweeps}_{i}.mcap"
        if not p.exists():
            simulate_log(preset_config("demo", seed=200 + i, duration_s=sweeps / 10,
                                       sensor="vlp32c"), p)
        paths.append(str(p))
    return paths


def _weights(work: Path) -> str:
    import torch

    from workbench.grid import GridConfig
    from workbench.model import AMDNet, ModelConfig, save_checkpoint

    path = work / "default_25.6m.safetensors"
    if not path.exists():
        torch.manual_seed(0)
        save_checkpoint(path, AMDNet(ModelConfig(grid=GridConfig.square(25.6))).eval())
    return str(path)


def _run(code_root: Path, logs: list[str], work: Path, weights: str, workers: int,
         cold: bool) -> dict:
    run_dir = Path(tempfile.mkdtemp(prefix="run_", dir=work))
    if cold:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
    env = {**os.environ, "PYTHONPATH": str(code_root)}
    args = json.dumps([logs, str(run_dir / "out"), str(run_dir / "state"), weights, workers])
    res = subprocess.run([sys.executable, "-c", CHILD, args], cwd=code_root, env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--sweeps", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--baseline", default="fc8f5a1")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cold", action="store_true")
    ap.add_argument("--work", type=Path, default=None, help="keep logs here between runs")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_batch_plan_"))
    work.mkdir(parents=True, exist_ok=True)
    logs = _logs(work, args.logs, args.sweeps)
    weights = _weights(work)
    size = sum(os.path.getsize(p) for p in logs) / 1e6
    old = Path(tempfile.mkdtemp(prefix="baseline_")) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(old),
                    args.baseline], check=True, capture_output=True)
    print(f"{args.logs} logs, {size:.0f} MB, {args.workers} workers; baseline {args.baseline}; "
          f"load {os.getloadavg()[0]:.1f}{'; cold page cache' if args.cold else ''}", flush=True)
    try:
        runs: dict[str, list[dict]] = {"baseline": [], "this tree": []}
        for r in range(args.rounds):
            for name, tree in (("baseline", old), ("this tree", ROOT)):
                res = _run(tree, logs, work, weights, args.workers, args.cold)
                runs[name].append(res)
                print(f"round {r + 1} {name:>9}: first job running after {res['first_s']:.2f} s, "
                      f"batch {res['wall_s']:.1f} s ({res['sweeps']} sweeps), load "
                      f"{os.getloadavg()[0]:.1f}", flush=True)
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(old)],
                       check=False, capture_output=True)
    med = {k: {m: statistics.median(x[m] for x in v) for m in ("first_s", "wall_s")}
           for k, v in runs.items()}
    b, t = med["baseline"], med["this tree"]
    print(f"medians: first job {b['first_s']:.2f} s -> {t['first_s']:.2f} s "
          f"({b['first_s'] / t['first_s']:.2f}x sooner); batch {b['wall_s']:.1f} s -> "
          f"{t['wall_s']:.1f} s (baseline / this tree {b['wall_s'] / t['wall_s']:.3f})")


if __name__ == "__main__":
    main()
