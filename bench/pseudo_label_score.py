"""Teacher against students: the rigid method and networks, side by side, on simulated test logs
and on the real samples (the pseudo-label study of docs/RESULTS.md).

    .venv/bin/python bench/pseudo_label_score.py --logs test/*.mcap \
        --weights shipped=workbench/weights/amdnet_rnn.safetensors \
        --weights pseudo=runs/pseudo/final.safetensors [--real] [--max-sweeps N] [--json OUT]
        [--teacher FIELD=VALUE]

Simulated logs (`workbench.eval.evaluate`, one run over every method, so ms/sweep is side by
side): EPE-dyn without road, and the moving/static split at 0.5 m/s (static points called
moving, recall and precision of the moving points). Every method gets the refined ego motion
(annotate's default); the networks are scored alone (`amdnet`), the teacher is `rigid`, with
the `RigidConfig` fields given by `--teacher` (the configuration the pseudo-labels were made
with, from a sidecar's metadata, where it differs from today's defaults).
`--real`: the Argoverse 2 pair and the KITTI sample, imported and annotated as
`bench/real_logs.py` does: the teacher, and each network as annotate publishes it (`hybrid`,
the network proposing and the rigid check disposing: the network alone publishes nothing on
the pair's second sweep, before 2 sweeps of history) and alone on KITTI (`amdnet`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def score_sim(logs: list[Path], weights: dict[str, Path], max_sweeps: int | None,
              warmup: int = 2, device: str = "cpu", teacher=None) -> dict[str, dict]:
    from workbench.eval.runner import EvalConfig, ModelMethod, evaluate

    methods = [ModelMethod("rigid (teacher)", None, rigid=teacher)]
    methods += [ModelMethod.from_checkpoint(name, path, device) for name, path in weights.items()]
    config = EvalConfig(max_sweeps=max_sweeps, warmup_sweeps=warmup, objects=None)
    result = evaluate(logs, methods, config)
    out = {}
    for name, r in result.methods.items():
        split = r.no_road.moving_static()
        out[name] = {"epe_dyn": r.no_road.epe_dynamic(), **split,
                     "ms_per_sweep": r.timing()["mean_ms"], "sweeps": r.timing()["sweeps"]}
    return out


def score_real(weights: dict[str, Path], av2_dir: Path, kitti_dir: Path, teacher=None
               ) -> dict[str, dict]:
    import real_logs
    from workbench.annotate import AnnotateConfig, annotate_log
    from workbench.importers import import_av2, import_kitti
    from workbench.methods import Method
    from viz.motion_mcap import read_motion_frames

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        av2, kitti = tmp / "av2.mcap", tmp / "kitti.mcap"
        import_av2(av2_dir, av2)
        import_kitti(kitti_dir, kitti)
        runs = [("rigid (teacher)", Method.RIGID, None)]
        runs += [(name, Method.HYBRID, path) for name, path in weights.items()]
        runs += [(f"{name} alone", Method.AMDNET, path) for name, path in weights.items()]
        for name, method, path in runs:
            config = AnnotateConfig(method=method, torch_threads=1,
                                    **({"rigid": teacher} if teacher is not None
                                       and method is Method.RIGID else {}))
            row = {}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if method is not Method.AMDNET:
                    annotate_log(av2, tmp / "a.motion.mcap", config=config, weights=path,
                                 overwrite=True)
                    row["av2"] = real_logs.score_av2(
                        av2, list(read_motion_frames(tmp / "a.motion.mcap")))
                annotate_log(kitti, tmp / "k.motion.mcap", config=config, weights=path,
                             overwrite=True)
            rows = real_logs.score_kitti(list(read_motion_frames(tmp / "k.motion.mcap")))
            row["kitti"] = {"mean_moving_share_2_on": round(float(np.mean(
                                [r["moving_share"] for r in rows[1:]])), 4),
                            "mover_found": sum(r["mover_found"] for r in rows[1:]),
                            "sweeps": len(rows) - 1}
            out[name] = row
    return out


def table(sim: dict, real: dict | None) -> str:
    head = ("| Method | EPE-dyn (no road) | static called moving | moving recall | moving precision"
            " | ms/sweep |")
    lines = [head, "|---|---:|---:|---:|---:|---:|"]
    for name, s in sim.items():
        lines.append(f"| {name} | {s['epe_dyn']:.3f} | {s['static_called_moving']:.4f} | "
                     f"{s['moving_recall']:.3f} | {s['moving_precision']:.3f} | "
                     f"{s['ms_per_sweep']:.0f} |")
    if real:
        lines += ["", "| Method | AV2 static called moving | AV2 recall | AV2 EPE-dyn | "
                      "KITTI moving share |", "|---|---:|---:|---:|---:|"]
        for name, r in real.items():
            a, k = r.get("av2"), r["kitti"]
            av2 = (f"{a['static_called_moving_share']:.4f} | {a['recall']:.3f} | "
                   f"{a['epe_dyn']:.3f}" if a else "- | - | -")
            lines.append(f"| {name} | {av2} | {k['mean_moving_share_2_on']:.4f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=Path, nargs="+", required=True)
    ap.add_argument("--weights", action="append", default=[], metavar="NAME=PATH")
    ap.add_argument("--max-sweeps", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--real", action="store_true")
    ap.add_argument("--av2", type=Path, default=ROOT.parent / "shared/data/av2-sample/7fab2350")
    ap.add_argument("--kitti", type=Path, default=ROOT.parent / "shared/data/kitti-odometry-00")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--teacher", action="append", default=[], metavar="FIELD=VALUE",
                    help="a RigidConfig field of the teacher (repeat)")
    args = ap.parse_args()
    from workbench.methods.rigid import RigidConfig

    defaults = RigidConfig()
    fields = dict(item.split("=", 1) for item in args.teacher)
    teacher = RigidConfig(**{k: (v.lower() in ("1", "true", "yes"))
                             if isinstance(getattr(defaults, k), bool)
                             else type(getattr(defaults, k))(v) for k, v in fields.items()})
    weights = {k: Path(v) for k, _, v in (w.partition("=") for w in args.weights)}
    sim = score_sim(args.logs, weights, args.max_sweeps, device=args.device, teacher=teacher)
    real = score_real(weights, args.av2, args.kitti, teacher) if args.real else None
    if args.json is not None:
        args.json.write_text(json.dumps({"sim": sim, "real": real}, indent=1))
    print(table(sim, real))


if __name__ == "__main__":
    main()
