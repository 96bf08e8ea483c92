"""Eval output: a Markdown table in the paper's Table 1 layout, JSON with every number, PNG plots.

Files written into the output folder: `results.md`, `results.json`, `pr_dynamic.png`
(precision-recall of the dynamic/static split, one curve per method) and `epe_by_speed.png`
(mean EPE per 0.4 m/s speed bucket, one panel per method, one line per class). JSON numbers that
are undefined (an empty point set) are `null`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from readers.groundtruth import CLASSES
from workbench.errors import MissingDependencyError, OutputExistsError
from workbench.eval.metrics import FlowStats, class_group
from workbench.eval.runner import EvalResult

__all__ = ["RESULT_FILES", "plot_results", "results_json", "results_markdown", "run_eval", "write_report"]

RESULT_FILES = ("results.md", "results.json", "pr_dynamic.png", "epe_by_speed.png")


def _f(v: float, digits: int = 3) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def results_markdown(result: EvalResult) -> str:
    """The Table 1 layout: one row per method, EPE in m, AP in [0, 1], time in ms per sweep."""
    cfg = result.config.metrics
    lines = [
        "| Method | EPE | EPE-dyn | AP | EPE (no road) | EPE-dyn (no road) | AP (no road) "
        "| Threeway EPE | Dyn-norm EPE | ms/sweep |",
        "|---|" + "---:|" * 9,
    ]
    for name, r in result.methods.items():
        a, n = r.all, r.no_road
        lines.append(
            f"| {name} | {_f(a.epe())} | {_f(a.epe_dynamic())} | {_f(a.average_precision())} "
            f"| {_f(n.epe())} | {_f(n.epe_dynamic())} | {_f(n.average_precision())} "
            f"| {_f(n.threeway()['threeway'])} | {_f(n.dynamic_normalized_epe())} "
            f"| {_f(r.timing()['mean_ms'], 1)} |")
    scored = sum(lg.scored for lg in result.logs)
    points = sum(lg.points for lg in result.logs)
    lines += [
        "",
        f"{len(result.logs)} log(s), {scored} scored sweeps, {points} points in X in "
        f"({cfg.x_range_m[0]:g}, {cfg.x_range_m[1]:g}) m, Y in ({cfg.y_range_m[0]:g}, "
        f"{cfg.y_range_m[1]:g}) m. Flow = velocity x {cfg.period_s:g} s. EPE-dyn and AP: "
        f"|flow_gt| > {cfg.dynamic_flow_m:g} m. No road: points < {cfg.road_height_m:g} m above "
        f"the ground removed ({_ground_sources(result)}). Threeway and dynamic normalised EPE are "
        f"computed without road (as the Argoverse 2 protocol drops ground points).",
        "",
        "Per class (without road): EPE-dyn m / dynamic normalised EPE. "
        "*seen* = in the training labels; *unseen* = never labelled.",
        "",
    ]
    per = {name: r.no_road.per_class() for name, r in result.methods.items()}
    groups = {name: r.no_road.per_group() for name, r in result.methods.items()}
    present = [c for c in CLASSES if any(c in p for p in per.values())]
    names = list(result.methods)
    lines.append("| Class | Group | Points (dyn) | " + " | ".join(names) + " |")
    lines.append("|---|---|---:|" + "---:|" * len(names))
    first = per[names[0]] if names else {}
    for c in present:
        row = first.get(c, {})
        cells = [f"{_f(per[m].get(c, {}).get('epe_dynamic'))} / "
                 f"{_f(per[m].get(c, {}).get('dynamic_normalized_epe'))}" for m in names]
        lines.append(f"| {c} | {class_group(c)} | {row.get('points', 0)} ({row.get('dynamic_points', 0)}) | "
                     + " | ".join(cells) + " |")
    for g in ("seen", "unseen"):
        g0 = groups[names[0]][g] if names else {}
        cells = [f"{_f(groups[m][g]['epe_dynamic'])} / {_f(groups[m][g]['dynamic_normalized_epe'])}"
                 for m in names]
        lines.append(f"| **all {g}** | {g} | {g0.get('points', 0)} ({g0.get('dynamic_points', 0)}) | "
                     + " | ".join(cells) + " |")
    lines += _moving_static_markdown(result)
    lines += _objects_markdown(result)
    return "\n".join(lines) + "\n"


def _moving_static_markdown(result: EvalResult) -> list[str]:
    """What a user sees as motion: the points published moving at the 0.5 m/s split."""
    mps = result.config.metrics.threeway_dynamic_mps
    lines = ["", f"Moving or static (without road; moving = {mps:g} m/s or more, labels and "
             f"predicted speed alike):", "",
             "| Method | Precision | Recall | Static points called moving |", "|---|---:|---:|---:|"]
    for name, r in result.methods.items():
        m = r.no_road.moving_static()
        lines.append(f"| {name} | {_f(m['moving_precision'])} | {_f(m['moving_recall'])} "
                     f"| {_f(100 * m['static_called_moving'], 2)} % |")
    return lines


def _objects_markdown(result: EvalResult) -> list[str]:
    """The published objects and tracks against /gt/boxes (`workbench.eval.objects`)."""
    scored = {name: r.objects.summary() for name, r in result.methods.items() if r.objects}
    if not scored:
        return []
    from workbench.objects import ObjectConfig
    from workbench.objects.tracking import TrackerConfig

    cfg = next(r.objects.config for r in result.methods.values() if r.objects)
    from workbench.methods import Method, published_tracker

    min_hits = TrackerConfig().min_hits  # annotate's (`AnnotateConfig.tracker`)
    checked_hits = published_tracker(Method.HYBRID, TrackerConfig()).min_hits
    # The network alone detects nothing in the first `min_history` sweeps (too little motion
    # seen), then a track needs `min_hits` detections; the checked methods detect from the
    # second sweep (one earlier sweep to fit against) and confirm at `checked_hits`.
    silent = ObjectConfig().min_history + min_hits - 1
    checked_silent = 1 + checked_hits - 1
    lines = [
        "",
        "Moving objects and tracks (what annotate publishes) against the ground-truth boxes:",
        "",
        "| Method | Movers (sweeps) | Precision | Recall | MOTA | ID switches | Tracks per mover "
        "| Mostly tracked / lost | Centre error m | Velocity error m/s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, o in scored.items():
        lines.append(
            f"| {name} | {o['objects']} ({o['movers']}) | {_f(o['precision'])} | {_f(o['recall'])} "
            f"| {_f(o['mota'])} | {o['id_switches']} | {_f(o['tracks_per_object'], 2)} "
            f"| {_f(o['mostly_tracked'], 2)} / {_f(o['mostly_lost'], 2)} "
            f"| {_f(o['center_error_m'], 2)} | {_f(o['velocity_error_mps'], 2)} |")
    lines += [
        "",
        f"Movers: boxes with |v| >= {cfg.min_speed_mps:g} m/s, centre in the region and >= "
        f"{cfg.min_points} LiDAR points; matched by BEV centre distance <= "
        f"{cfg.match_distance_m:g} m (CLEAR-MOT: last sweep's match kept while it holds). "
        f"Objects on other boxes moving >= {cfg.dont_care_mps:g} m/s (or of unknown velocity) "
        "count neither way. MOTA = "
        "1 - (misses + false positives + ID switches) / mover-sweeps; tracks per mover = distinct "
        f"track ids matched to one ground-truth object; mostly tracked / lost: matched in >= "
        f"{cfg.mostly_tracked:g} / < {cfg.mostly_lost:g} of its sweeps. With the network alone "
        f"annotate publishes a track once it has {min_hits} detections and detects nothing "
        f"before {ObjectConfig().min_history} earlier sweeps, so a log's first {silent} sweeps "
        f"have no objects; with the rigid check (hybrid, rigid) a track is published at "
        f"detection {checked_hits}, from sweep {checked_silent + 1} on.",
    ]
    return lines


def _ground_sources(result: EvalResult) -> str:
    kinds = sorted({lg.ground_source for lg in result.logs if lg.ground_source})
    text = {"is_ground": "the log's is_ground flags", "estimated": "ground estimated from a "
            "min-z height map"}
    return ", ".join(text.get(k, k) for k in kinds) or "no scored sweeps"


def _clean(obj):
    """NaN / inf -> None, numpy scalars and arrays -> Python (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _buckets(stats: FlowStats) -> dict:
    mean_epe, norm = stats.bucket_errors()
    rows = {}
    for c, name in enumerate(CLASSES):
        if stats.bucket_count[c].sum() == 0:
            continue
        rows[name] = {"count": stats.bucket_count[c], "mean_epe": mean_epe[c], "normalized": norm[c]}
    return {"edges_mps": stats.config.bucket_edges_mps(), "classes": rows}


def results_json(result: EvalResult) -> dict:
    """Every number: config, logs, and per method its timing, both point sets and the buckets."""
    methods = {}
    for name, r in result.methods.items():
        methods[name] = {
            "meta": r.meta, "timing": r.timing(),
            "all": r.all.summary(), "no_road": r.no_road.summary(),
            "buckets_no_road": _buckets(r.no_road),
        }
        if r.objects is not None:
            methods[name]["objects"] = r.objects.summary()
    cfg = asdict(result.config)
    return _clean({"config": cfg, "logs": [asdict(lg) for lg in result.logs], "methods": methods})


def plot_results(result: EvalResult, out_dir: Path) -> list[Path]:
    """Write the precision-recall and EPE-by-speed PNGs into `out_dir`."""
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only: no display on a headless box
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise MissingDependencyError(f"eval plots need matplotlib ({e}); pip install matplotlib") from e
    out_dir = Path(out_dir)
    fig, ax = plt.subplots(figsize=(6, 5))
    for name, r in result.methods.items():
        recall, precision = r.all.pr_curve()
        if len(recall):
            ax.step(recall, precision, where="post",
                    label=f"{name} (AP {_f(r.all.average_precision())})")
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
           title="Dynamic / static split, ranked by predicted speed")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    pr = out_dir / "pr_dynamic.png"
    fig.savefig(pr, dpi=110, bbox_inches="tight")
    plt.close(fig)

    n = max(1, len(result.methods))
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False, sharey=True)
    for ax, (name, r) in zip(axes.flat, result.methods.items()):
        stats = r.no_road
        mean_epe, _ = stats.bucket_errors()
        edges = stats.config.bucket_edges_mps()
        centre = np.append((edges[:-2] + edges[1:-1]) / 2, edges[-2] + stats.config.bucket_width_mps / 2)
        for c, cname in enumerate(CLASSES):
            ok = np.isfinite(mean_epe[c])
            if ok.any():
                ax.plot(centre[ok], mean_epe[c, ok], marker=".", lw=1,
                        ls="-" if class_group(cname) != "unseen" else "--", label=cname)
        ax.set(title=name, xlabel="ground-truth speed, m/s (0.4 m/s buckets)", ylabel="mean EPE, m")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    by_speed = out_dir / "epe_by_speed.png"
    fig.savefig(by_speed, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return [pr, by_speed]


def write_report(result: EvalResult, out_dir: str | Path, *, overwrite: bool = False,
                 plots: bool = True) -> list[Path]:
    """Write results.md, results.json (and the plots) into `out_dir`; returns the paths."""
    out_dir = Path(out_dir)
    existing = [f for f in RESULT_FILES if (out_dir / f).exists()]
    if existing and not overwrite:
        raise OutputExistsError(f"{out_dir} already holds eval results {existing}; pass --force "
                                "to replace them")
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / "results.md"
    md.write_text(results_markdown(result))
    js = out_dir / "results.json"
    js.write_text(json.dumps(results_json(result), indent=1, allow_nan=False) + "\n")
    written = [md, js]
    if plots:
        written += plot_results(result, out_dir)
    return written


def run_eval(logs, out_dir: str | Path, *, weights: dict | None = None,
             baselines=("zero", "icp-global", "icp-pointwise", "oracle"), config=None,
             device: str = "cpu", overwrite: bool = False, plots: bool = True,
             on_sweep=None) -> tuple[EvalResult, list[Path]]:
    """`workbench eval`: build the methods, evaluate them over `logs`, write the report."""
    from workbench.eval.runner import EvalConfig, build_methods, evaluate

    out_dir = Path(out_dir)
    existing = [f for f in RESULT_FILES if (out_dir / f).exists()]
    if existing and not overwrite:  # fail before a long run, not after it
        raise OutputExistsError(f"{out_dir} already holds eval results {existing}; pass --force "
                                "to replace them")
    methods = build_methods(weights, baselines, device=device)
    result = evaluate(logs, methods, config or EvalConfig(), on_sweep=on_sweep)
    return result, write_report(result, out_dir, overwrite=True, plots=plots)
