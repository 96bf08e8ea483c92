"""Draw one simulated sweep in bird's-eye view with its ground-truth boxes -> docs/sim_sweep.png.

    .venv/bin/python examples/plot_sim_sweep.py [--preset demo] [--seed 0] [--sensor hdl64]

Points are coloured by class (static world grey, shaded by height); every box is outlined in
its class colour with a velocity arrow. matplotlib is only needed by this script.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from readers.groundtruth import CLASSES, LABELLED_CLASSES  # noqa: E402
from workbench.sim.labels import gt_boxes, object_classes  # noqa: E402
from workbench.sim.lidar import make_scan, simulate_sweep  # noqa: E402
from workbench.sim.presets import preset_config  # noqa: E402
from workbench.sim.scene import build_scene  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sensor", default="hdl64")
    ap.add_argument("--time-s", type=float, default=2.0)
    ap.add_argument("--extent-m", type=float, default=45.0)
    ap.add_argument("-o", "--out", default=str(Path(__file__).resolve().parents[1] / "docs" /
                                                 "sim_sweep.png"))
    args = ap.parse_args()
    cfg = preset_config(args.preset, seed=args.seed, sensor=args.sensor)
    scene = build_scene(cfg)
    scan = make_scan(cfg.sensor, cfg.time_slices)
    sp = simulate_sweep(scene, scan, args.time_s, np.random.default_rng(0))
    boxes = gt_boxes(scene, args.time_s, sp.world_from_sensor, args.extent_m * 1.5)
    classes = object_classes(scene)

    cmap = plt.get_cmap("tab20")
    colour = {c: cmap(i % 20) for i, c in enumerate(CLASSES[1:])}
    fig, ax = plt.subplots(figsize=(11, 11), dpi=110)
    e = args.extent_m
    xyz = sp.xyz
    inside = (np.abs(xyz[:, 0]) < e) & (np.abs(xyz[:, 1]) < e)
    static = inside & (sp.owner < 0)
    z = np.clip(xyz[static, 2] + 1.8, 0, 6)
    ax.scatter(xyz[static, 0], xyz[static, 1], s=0.2, c=z, cmap="Greys", vmin=-1.5, vmax=5,
               linewidths=0)
    for cls in sorted({classes[o] for o in np.unique(sp.owner[inside & (sp.owner >= 0)])}):
        sel = inside & (sp.owner >= 0)
        sel[sel] = np.array([classes[o] == cls for o in sp.owner[sel]])
        ax.scatter(xyz[sel, 0], xyz[sel, 1], s=2.0, color=colour[cls], linewidths=0)
    seen = set()
    for b in boxes:
        if abs(b.center[0]) > e or abs(b.center[1]) > e:
            continue
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        L, W = b.size[0] / 2, b.size[1] / 2
        corners = np.array([[L, W], [L, -W], [-L, -W], [-L, W], [L, W]])
        pts = corners @ np.array([[c, s], [-s, c]]) + b.center[:2]
        style = "-" if b.cls in LABELLED_CLASSES or b.cls == "parked_car" else "--"
        ax.plot(pts[:, 0], pts[:, 1], style, color=colour[b.cls], lw=1.2,
                label=None if b.cls in seen else b.cls)
        seen.add(b.cls)
        if np.hypot(*b.velocity[:2]) > 0.2:
            ax.arrow(b.center[0], b.center[1], b.velocity[0] * 0.5, b.velocity[1] * 0.5,
                     width=0.05, head_width=0.5, color=colour[b.cls], length_includes_head=True)
    ax.plot(0, 0, marker=">", color="red", ms=10)
    ax.set_xlim(-e, e)
    ax.set_ylim(-e, e)
    ax.set_aspect("equal")
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.legend(loc="upper right", fontsize=8, markerscale=3, title="GT boxes (dashed: unseen)")
    ax.set_title(f"simulated {cfg.sensor.name} sweep, preset {cfg.preset.value} seed {cfg.seed},"
                 f" t={args.time_s:.1f} s: {len(xyz)} points; arrows = velocity x 0.5 s")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
