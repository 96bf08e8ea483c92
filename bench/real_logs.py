"""What annotate publishes on the real samples, scored as a user would see it.

    .venv/bin/python bench/real_logs.py [--method hybrid --method amdnet --method rigid]
        [--ego-motion refine] [--no-tf] [--rigid FIELD=VALUE] [--weights CKPT] [--av2 DIR]
        [--kitti DIR]

Each sample is imported (`workbench import av2|kitti`) into a temporary folder and annotated with
the shipped weights (or `--weights`) and annotate's defaults (`--method`, `--ego-motion` as given); then the
output's own channels are read back (`viz.motion_mcap.read_motion_frames`):

- Argoverse 2 pair (`/motion/points` of the second sweep against the dataset's flow labels in
  `/gt/points`, non-ground points (the map's `is_ground`) within 50 m of the sensor; moving means
  0.5 m/s or more): the share of static points published moving, precision and recall of the
  moving points, EPE-dyn (points whose labelled flow is above 0.08 m) and dynamic normalised EPE
  (`workbench.eval.metrics.FlowStats`, the Argoverse 2 2024 protocol).
- KITTI sample (no labels): per sweep, the published moving objects, whether the one clear mover
  (a car 24-26 m ahead, |y| < 4 m in the sensor frame) is among them, and the share of points
  published moving. `--no-tf` drops /tf from the import first (a log without a pose source:
  annotate falls back to LiDAR odometry).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from readers.mcap_io import McapSource  # noqa: E402
from readers.writer import copy_without_topics  # noqa: E402
from workbench.annotate import AnnotateConfig, annotate_log  # noqa: E402
from workbench.eval.metrics import FlowStats, MetricsConfig  # noqa: E402
from workbench.eval.runner import _points_gt  # noqa: E402
from workbench.importers import import_av2, import_kitti  # noqa: E402
from workbench.methods import Method  # noqa: E402
from workbench.odometry import EgoMotionConfig, PoseMode  # noqa: E402
from workbench.methods.rigid import RigidConfig  # noqa: E402
from viz.motion_mcap import read_motion_frames  # noqa: E402

MOVING_MPS = 0.5
RANGE_M = 50.0


def annotate(log: Path, out: Path, method: Method, mode: PoseMode,
             rigid: RigidConfig = RigidConfig(), weights: Path | None = None) -> tuple[list, dict]:
    config = AnnotateConfig(method=method, ego_motion=EgoMotionConfig(mode=mode), torch_threads=1,
                            rigid=rigid)
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = annotate_log(log, out, config=config, weights=weights, overwrite=True)
    wall = time.perf_counter() - t
    frames = list(read_motion_frames(out))
    return frames, {"wall_s": round(wall, 2), "sweeps": summary.sweeps,
                    "pose_health": summary.pose_health_text,
                    "warnings": sorted({str(w.message)[:100] for w in caught})}


def score_av2(log: Path, frames: list) -> dict:
    source = McapSource(log)
    gts = {m.log_time: m.data for s, c, m in source.iter_messages(["/gt/points"])}
    sweep, frame = frames[1]
    _, gt = _points_gt(bytes(gts[sweep.log_time_ns]))
    assert len(gt) == len(sweep.points), (len(gt), len(sweep.points))
    xyz = sweep.xyz
    keep = gt.valid & (np.hypot(xyz[:, 0], xyz[:, 1]) < RANGE_M) & np.isfinite(gt.velocity).all(1)
    if gt.ground is not None:
        keep &= ~gt.ground
    v_pred = frame.point_velocity[keep].astype(np.float64)
    v_gt = gt.velocity[keep].astype(np.float64)
    moving_gt = np.hypot(v_gt[:, 0], v_gt[:, 1]) >= MOVING_MPS
    moving_pred = np.hypot(v_pred[:, 0], v_pred[:, 1]) >= MOVING_MPS
    tp = int((moving_gt & moving_pred).sum())
    stats = FlowStats(MetricsConfig(x_range_m=(-RANGE_M, RANGE_M), y_range_m=(-RANGE_M, RANGE_M)))
    pred_flow = np.concatenate([v_pred * 0.1, np.zeros((len(v_pred), 1))], axis=1)
    stats.add(pred_flow, v_gt * 0.1, gt.class_id[keep], gt.instance_id[keep])
    return {
        "static_points": int((~moving_gt).sum()),
        "static_called_moving": int((~moving_gt & moving_pred).sum()),
        "static_called_moving_share": round(float((~moving_gt & moving_pred).sum()
                                                  / max(1, (~moving_gt).sum())), 4),
        "precision": round(tp / max(1, int(moving_pred.sum())), 3),
        "recall": round(tp / max(1, int(moving_gt.sum())), 3),
        "epe_dyn": round(stats.epe_dynamic(), 3),
        "dyn_norm_epe": round(stats.dynamic_normalized_epe(), 3),
    }


def score_kitti(frames: list) -> list[dict]:
    rows = []
    for sweep, frame in frames:
        xyz = sweep.xyz
        near = np.hypot(xyz[:, 0], xyz[:, 1]) < 40.0
        speed = np.hypot(*frame.point_velocity.T)
        mover = [o for o in frame.objects if 22.0 <= o.center_m[0] <= 28.0
                 and abs(o.center_m[1]) < 4.0]
        rows.append({"sweep": frame.index + 1, "objects": len(frame.objects),
                     "mover_found": bool(mover), "others": len(frame.objects) - min(1, len(mover)),
                     "moving_share": round(float((speed[near] >= MOVING_MPS).mean()), 4)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", action="append", choices=[m.value for m in Method])
    ap.add_argument("--ego-motion", default="refine", choices=[m.value for m in PoseMode])
    ap.add_argument("--av2", type=Path, default=ROOT.parent / "shared/data/av2-sample/7fab2350")
    ap.add_argument("--kitti", type=Path, default=ROOT.parent / "shared/data/kitti-odometry-00")
    ap.add_argument("--no-tf", action="store_true", help="KITTI without /tf (LiDAR odometry)")
    ap.add_argument("--skip-av2", action="store_true")
    ap.add_argument("--skip-kitti", action="store_true")
    ap.add_argument("--rigid", action="append", default=[], metavar="FIELD=VALUE",
                    help="a RigidConfig field for this run (repeat)")
    ap.add_argument("--weights", type=Path, default=None, help="a checkpoint (default: shipped)")
    args = ap.parse_args()
    defaults = RigidConfig()
    rigid = RigidConfig(**{k: type(getattr(defaults, k))(v) for k, v in
                           (item.split("=", 1) for item in args.rigid)})
    methods = [Method(m) for m in (args.method or ["hybrid"])]
    mode = PoseMode(args.ego_motion)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not args.skip_av2:
            av2 = tmp / "av2.mcap"
            import_av2(args.av2, av2)
        if not args.skip_kitti:
            kitti = tmp / "kitti.mcap"
            import_kitti(args.kitti, kitti)
            if args.no_tf:
                copy_without_topics(kitti, tmp / "kitti_no_tf.mcap", ("/tf", "/tf_static"))
                kitti = tmp / "kitti_no_tf.mcap"
        for method in methods:
            report = {"method": method.value, "ego_motion": mode.value, "rigid": args.rigid,
                      "weights": str(args.weights or "shipped")}
            if not args.skip_av2:
                frames, info = annotate(av2, tmp / "av2.motion.mcap", method, mode, rigid,
                                        args.weights)
                report["av2"] = {**score_av2(av2, frames), **info}
            if not args.skip_kitti:
                frames, info = annotate(kitti, tmp / "kitti.motion.mcap", method, mode, rigid,
                                        args.weights)
                rows = score_kitti(frames)
                report["kitti"] = {"per_sweep": rows, **info,
                                   "others_mean_4_6": round(float(np.mean(
                                       [r["others"] for r in rows[3:6]])), 2),
                                   "mover_found_4_6": all(r["mover_found"] for r in rows[3:6]),
                                   "max_moving_share_2_on": max(r["moving_share"]
                                                                for r in rows[1:])}
            print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
