"""What the teacher taught: pseudo-label sidecars (`workbench pseudo-label`) scored against the
ground truth their simulated logs carry and the trainer never reads (the pseudo-label study of
docs/RESULTS.md).

    .venv/bin/python bench/pseudo_label_quality.py pseudo/*.pseudo.mcap

Per sidecar, the `/pseudo/points` rows of each labelled sweep against the source log's
`/gt/points` of the same time (row for row), over the non-ground points (`is_ground` of the
simulator's `hard` preset): the share marked ignore (all points, and the true movers' points:
0.5 m/s or more), and on the rest the moving/static split at 0.5 m/s (precision, recall, static
points labelled moving) and the mean velocity error on the true movers labelled moving.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from readers.groundtruth import PSEUDO_POINTS_TOPIC, POINTS_TOPIC  # noqa: E402
from readers.mcap_io import McapSource  # noqa: E402
from readers.pointcloud2 import parse_pointcloud2, structured_view  # noqa: E402
from workbench.pseudo.sidecar import read_sidecar  # noqa: E402

MOVING_MPS = 0.5


def _rows(path: Path, topic: str) -> dict[int, np.ndarray]:
    """sweep time (the cloud's header stamp) -> the structured rows of each message of `topic`."""
    out = {}
    for _, _, m in McapSource(path).iter_messages([topic]):
        header = parse_pointcloud2(m.data)
        out[header.stamp_ns] = structured_view(m.data, header).reshape(-1)
    return out


def score(sidecar_path: Path) -> dict[str, float]:
    sidecar = read_sidecar(sidecar_path)
    if sidecar is None:
        raise SystemExit(f"{sidecar_path}: not a pseudo-label sidecar")
    source = sidecar.source_log()
    gt = _rows(source, POINTS_TOPIC)
    if not gt:
        raise SystemExit(f"{source}: no {POINTS_TOPIC}: nothing to score against")
    n = {k: 0 for k in ("points", "ignored", "movers", "movers_ignored", "tp", "fp", "fn",
                        "static")}
    err = []
    for t, p in _rows(sidecar_path, PSEUDO_POINTS_TOPIC).items():
        g = gt.get(t)
        if g is None or len(g) != len(p):
            raise SystemExit(f"{sidecar_path}: the sweep at {t} has {len(p)} pseudo rows and "
                             f"{None if g is None else len(g)} ground-truth rows")
        keep = g["is_ground"] == 0 if "is_ground" in (g.dtype.names or ()) else np.ones(len(g), bool)
        g, p = g[keep], p[keep]
        true_v = np.stack([g["vx"], g["vy"]], axis=1)
        true_moving = np.hypot(true_v[:, 0], true_v[:, 1]) >= MOVING_MPS
        valid = p["is_valid"] != 0
        labelled = np.hypot(p["vx"], p["vy"]) >= MOVING_MPS
        n["points"] += len(p)
        n["ignored"] += int((~valid).sum())
        n["movers"] += int(true_moving.sum())
        n["movers_ignored"] += int((true_moving & ~valid).sum())
        tv, tm, lm = true_v[valid], true_moving[valid], labelled[valid]
        n["tp"] += int((tm & lm).sum())
        n["fp"] += int((~tm & lm).sum())
        n["fn"] += int((tm & ~lm).sum())
        n["static"] += int((~tm).sum())
        found = tm & lm
        lv = np.stack([p["vx"][valid], p["vy"][valid]], axis=1)
        err.append(np.hypot(*(lv[found] - tv[found]).T))
    err = np.concatenate(err) if err else np.zeros(0)
    return {"points": n["points"], "ignored_share": n["ignored"] / max(1, n["points"]),
            "movers_ignored_share": n["movers_ignored"] / max(1, n["movers"]),
            "precision": n["tp"] / max(1, n["tp"] + n["fp"]),
            "recall": n["tp"] / max(1, n["tp"] + n["fn"]),
            "static_labelled_moving": n["fp"] / max(1, n["static"]),
            "velocity_error_mps": float(err.mean()) if len(err) else float("nan"),
            **{k: n[k] for k in ("tp", "fp", "fn", "static", "movers", "movers_ignored",
                                 "ignored")}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sidecars", nargs="+", type=Path)
    args = ap.parse_args()
    total: dict[str, float] = {}
    errors = []
    print("| sidecar | ignored | movers ignored | precision | recall | static labelled moving "
          "| velocity error m/s |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for path in args.sidecars:
        s = score(path)
        for k in ("points", "ignored", "movers", "movers_ignored", "tp", "fp", "fn", "static"):
            total[k] = total.get(k, 0) + s[k]
        errors.append((s["velocity_error_mps"], s["tp"]))
        print(f"| {path.name} | {s['ignored_share']:.3f} | {s['movers_ignored_share']:.3f} | "
              f"{s['precision']:.3f} | {s['recall']:.3f} | {s['static_labelled_moving']:.4f} | "
              f"{s['velocity_error_mps']:.2f} |")
    t = total
    mean_err = sum(e * w for e, w in errors if w) / max(1, sum(w for _, w in errors))
    print(f"| all | {t['ignored'] / max(1, t['points']):.3f} | "
          f"{t['movers_ignored'] / max(1, t['movers']):.3f} | "
          f"{t['tp'] / max(1, t['tp'] + t['fp']):.3f} | {t['tp'] / max(1, t['tp'] + t['fn']):.3f} | "
          f"{t['fp'] / max(1, t['static']):.4f} | {mean_err:.2f} |")


if __name__ == "__main__":
    main()
