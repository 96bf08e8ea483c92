"""Regenerate the bundled demo log `examples/demo.mcap`.

    .venv/bin/python examples/make_demo.py [--seed 0] [--out examples/demo.mcap]

The demo preset (a busy street, every class, the ego driving) with a VLP-32C whose azimuth
step is coarsened to 1.2 deg and whose range is cut to 100 m, so that the file stays a few MB.
Deterministic: the same seed gives the same bytes. Prints which classes got LiDAR points.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from readers.groundtruth import CLASSES, POINTS_TOPIC
from readers.mcap_io import McapSource
from readers.pointcloud2 import parse_pointcloud2, structured_view
from workbench.sim import preset_config, sensor_preset, simulate_log


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration-s", type=float, default=6.0)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "demo.mcap"))
    args = ap.parse_args()
    sensor = sensor_preset("vlp32c", columns=300, max_range_m=100.0)
    cfg = preset_config("demo", seed=args.seed, duration_s=args.duration_s, sensor=sensor)
    s = simulate_log(cfg, args.out, overwrite=True)
    size_mb = Path(args.out).stat().st_size / 1e6
    print(f"wrote {s.path}: {s.sweeps} sweeps, {s.points} points, {s.movers} movers, "
          f"{size_mb:.1f} MB in {s.elapsed_s:.1f} s")
    seen: Counter = Counter()
    for _, _, message in McapSource(args.out).iter_messages([POINTS_TOPIC]):
        gt = structured_view(message.data, parse_pointcloud2(message.data))
        cls = gt["class_id"].reshape(-1).astype(np.int64)
        seen.update({CLASSES[c]: int(n) for c, n in zip(*np.unique(cls, return_counts=True))})
    print("points per class over the log:", dict(sorted(seen.items())))


if __name__ == "__main__":
    main()
