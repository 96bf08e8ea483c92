"""Object-step settings compared on the same model outputs: run a checkpoint once over labelled
logs, keep its grids, then replay annotate's object step (`objects.published_objects`: clusters,
boxes, body test, tracker) with each setting and score it as `workbench eval` does.

    .venv/bin/python bench/objects_replay.py runs/val/benchmark_00{3,4}.mcap \
        --weights workbench/weights/amdnet_rnn.safetensors \
        --variant before:object.velocity_scale_s=0.5,object.min_body_points=0 \
        --variant shipped: --variant hits2:tracker.min_hits=2

A variant is NAME:FIELD=VALUE,... with `object.` (`ObjectConfig`) or `tracker.`
(`TrackerConfig`) fields; `NAME:` alone is the defaults. The model pass (the slow part, ~0.2-1 s
a sweep) is cached in `--cache` (pickle, ~200 MB per 60-sweep HDL-64E log) and reused when the
same logs, weights and sweep counts are asked for again. Scored as eval scores them: sweeps after
`--warmup`, objects in the eval region, `workbench.eval.objects` with its defaults.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import pickle
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from readers import open_log  # noqa: E402
from workbench.annotate import AnnotateConfig  # noqa: E402
from workbench.eval.baselines import EvalFrame  # noqa: E402
from workbench.eval.metrics import MetricsConfig  # noqa: E402
from workbench.eval.objects import ObjectStats  # noqa: E402
from workbench.eval.runner import EvalConfig, ModelMethod, _GtStream, _in_region, _truth_boxes  # noqa: E402
from workbench.objects import ObjectConfig, point_cell_index, published_objects  # noqa: E402
from workbench.objects.tracking import Tracker, TrackerConfig  # noqa: E402

class _Sweep(NamedTuple):
    """The part of a `readers.Sweep` the object step reads (a Sweep's record does not pickle)."""

    t_ns: int
    xyz: object
    world_from_sensor: object


COLUMNS = ("precision", "recall", "mota", "id_switches", "tracks_per_object", "fp", "fn",
           "center_error_m", "velocity_error_mps")


def model_pass(logs: list[str], weights: str, max_sweeps: int, warmup: int):
    """(grid, per log per sweep what the object step needs: the model step, the sweep, the
    truth)."""
    cfg = EvalConfig()
    method = ModelMethod.from_checkpoint("model", weights)
    out = []
    for path in logs:
        method.reset()
        gts = _GtStream(Path(path), cfg)
        rows = []
        for k, sweep in enumerate(open_log(path, untwist=cfg.untwist).sweeps()):
            if k >= max_sweeps:
                break
            gt = gts.get(sweep.t_ns, sweep.xyz)
            method.predict(EvalFrame(sweep, None, gt))
            _, step = method._last
            method._last = None
            boxes = gts.boxes(sweep.t_ns)
            truth = None if boxes is None or gt is None else _truth_boxes(boxes, gt, cfg.metrics)
            rows.append({"sweep": _Sweep(sweep.t_ns, sweep.xyz.copy(), sweep.world_from_sensor),
                         "step": step, "truth": truth, "scored": k >= warmup})
        out.append(rows)
        print(f"model pass: {path}, {len(rows)} sweeps", flush=True)
    return method.grid, out


def parse_variant(text: str) -> tuple[str, ObjectConfig, TrackerConfig]:
    name, _, fields = text.partition(":")
    changes: dict[str, dict] = {"object": {}, "tracker": {}}
    for item in filter(None, fields.split(",")):
        key, _, value = item.partition("=")
        part, _, field = key.partition(".")
        if part not in changes or not field:
            raise SystemExit(f"--variant {text!r}: {key!r} is not object.FIELD or tracker.FIELD")
        changes[part][field] = float(value) if "." in value or "e" in value else int(value)
    base = AnnotateConfig()
    return (name, dataclasses.replace(base.objects, **changes["object"]),
            dataclasses.replace(base.tracker, **changes["tracker"]))


def replay(grid, data: list[list[dict]], objects: ObjectConfig, tracker: TrackerConfig,
           metrics: MetricsConfig) -> dict:
    stats = ObjectStats()
    for rows in data:
        stats.new_log()
        track = Tracker(tracker)
        for r in rows:
            sweep, step = r["sweep"], r["step"]
            cells = point_cell_index(grid, sweep.xyz)
            found = published_objects(step, sweep, grid, objects, track, cells)
            if r["scored"] and r["truth"] is not None:
                stats.add(r["truth"], _in_region(found, metrics))
    return stats.summary()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("logs", nargs="+")
    ap.add_argument("--weights", required=True)
    ap.add_argument("--variant", action="append", default=[], help="NAME:FIELD=VALUE,...")
    ap.add_argument("--max-sweeps", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=4)
    ap.add_argument("--cache", type=Path,
                    default=Path(tempfile.gettempdir()) / "objects_replay.pkl")
    args = ap.parse_args()
    variants = [parse_variant(v) for v in (args.variant or ["defaults:"])]

    # "v2": steps carry `history` (since 7325289); caches of older steps are not read.
    key = hashlib.sha256(repr(("v2", sorted(map(str, args.logs)), str(args.weights),
                               Path(args.weights).stat().st_mtime_ns, args.max_sweeps,
                               args.warmup)).encode()).hexdigest()
    cached = None
    if args.cache.is_file():
        cached_key, *cached = pickle.loads(args.cache.read_bytes())
        cached = cached if cached_key == key else None
    if cached is None:
        cached = model_pass(args.logs, args.weights, args.max_sweeps, args.warmup)
        tmp = args.cache.with_suffix(".tmp")
        tmp.write_bytes(pickle.dumps((key, *cached)))
        tmp.replace(args.cache)
    grid, data = cached
    print(f"{'variant':>14} " + " ".join(f"{c:>18}" for c in COLUMNS))
    metrics = EvalConfig().metrics
    for name, objects, tracker in variants:
        t = time.perf_counter()
        o = replay(grid, data, objects, tracker, metrics)
        cells = [f"{o[c]:18.3f}" if isinstance(o[c], float) else f"{o[c]:18d}" for c in COLUMNS]
        print(f"{name:>14} " + " ".join(cells) + f"   ({time.perf_counter() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
