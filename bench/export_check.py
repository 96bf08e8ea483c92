"""The exported graph against the torch step on real sweeps: KITTI odometry 00 and Argoverse 2.

    .venv/bin/python bench/export_check.py [--data ../shared/data] [--keep DIR] [--threads 2]
        [--weights default|fast|CKPT]

Imports the two samples with `workbench import kitti` / `workbench import av2` (into a temp
folder, or `--keep`), then streams every sweep through `MotionStream` twice, with the shipped
weights (`--weights`: another shipped network or a checkpoint): the torch runtime and
`--runtime onnxruntime` (the exported graph, warp included; the log's poses, annotate's model
inputs). Prints, per log and sweep, the largest absolute
difference of the hidden state, the raw velocity (m/s) and the dynamic probability, with the
largest values for scale, and checks them against the documented tolerance (docs/export.md):
|a - b| <= 1e-4 + 1e-4 |b| elementwise. The first sweep of each log has no earlier state; the
others exercise the warp with the log's real ego motion.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from readers import open_log
from workbench.inputs import InputAdapter
from workbench.model import MotionStream, Runtime, load_checkpoint, weights_path

ATOL = RTOL = 1e-4
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _import(kind: str, source: Path, out: Path, extra: list[str]) -> Path:
    if not out.exists():
        cmd = [sys.executable, "-m", "workbench.cli", "import", kind, str(source), "-o", str(out), *extra]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def _excess(a: np.ndarray, b: np.ndarray) -> float:
    """max(|a - b| - RTOL |b|): <= ATOL passes."""
    return float(np.max(np.abs(a - b) - RTOL * np.abs(b))) if a.size else 0.0


def check(log: Path, model) -> bool:
    streams = {r: MotionStream(model, runtime=r) for r in (Runtime.TORCH, Runtime.ONNXRUNTIME)}
    adapter = InputAdapter(model.config.point_features)
    ok = True
    print(f"\n{log.name}:")
    print(f"{'sweep':>5s} {'points':>7s} {'hidden |d|':>11s} {'velocity |d|':>13s} {'p_dyn |d|':>10s} "
          f"{'max |v| m/s':>11s} {'max hidden':>10s}  within")
    for k, sweep in enumerate(open_log(log).sweeps()):
        pts = adapter(sweep)
        out = {r: s.step(pts, sweep.world_from_sensor, sweep.t_ns) for r, s in streams.items()}
        ref_h = streams[Runtime.TORCH]._hidden.contiguous().numpy()
        got_h = streams[Runtime.ONNXRUNTIME]._hidden.numpy()
        a, b = out[Runtime.ONNXRUNTIME], out[Runtime.TORCH]
        # The published velocity is masked at p > 0.5; compare where both runtimes agree on the mask.
        same_mask = (a.dynamic_prob > 0.5) == (b.dynamic_prob > 0.5)
        dh, dv, dp = (np.abs(got_h - ref_h).max(), np.abs(a.velocity - b.velocity)[:, same_mask].max(initial=0),
                      np.abs(a.dynamic_prob - b.dynamic_prob).max())
        within = max(_excess(got_h, ref_h), _excess(a.velocity[:, same_mask], b.velocity[:, same_mask]),
                     _excess(a.dynamic_prob, b.dynamic_prob)) <= ATOL
        ok &= within
        print(f"{k:5d} {len(pts):7d} {dh:11.2e} {dv:13.2e} {dp:10.2e} {np.abs(b.velocity).max():11.2f} "
              f"{np.abs(ref_h).max():10.2f}  {'yes' if within else 'NO'}"
              f"  (mask differs at {int((~same_mask).sum())} cells)")
    return ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--keep", type=Path, default=None, help="folder for the imported logs")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--weights", default="default", help="a shipped network or a checkpoint")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    work = args.keep or Path(tempfile.mkdtemp(prefix="export-check-"))
    work.mkdir(parents=True, exist_ok=True)
    logs = [_import("kitti", args.data / "kitti-odometry-00", work / "kitti00.mcap", ["-s", "00"]),
            _import("av2", args.data / "av2-sample" / "7fab2350", work / "av2-7fab2350.mcap", [])]
    model, _ = load_checkpoint(weights_path(args.weights))
    results = [check(log, model) for log in logs]
    print(f"\ntolerance |onnx - torch| <= {ATOL:g} + {RTOL:g} |torch|: "
          f"{'every sweep within' if all(results) else 'NOT within on some sweep'}")
    sys.exit(0 if all(results) else 1)


if __name__ == "__main__":
    main()
