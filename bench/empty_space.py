"""Empty space: how much of the BEV grid holds points, and what skipping the rest could buy.

    .venv/bin/python bench/empty_space.py [--data ../shared/data] [--tile 16]

Per sweep of the KITTI sample, the AV2 pair and the demo log (shipped weights' default grid,
400 x 400 cells of 0.2 m): the share of cells with points, of cells within 2 cells of one (the
receptive field of the BEV encoder's two 3x3 convs), and of `--tile`-cell tiles that hold such a
cell. Then the convolution FLOPs of one step by layer (forward hooks on the inference copy), split
into the encoder's two 3x3 convs, the RNN cell, the backbone and the heads.

Which skips are exact: the encoder's input is 0 at empty columns, so its 3x3 convs give one
constant vector wherever no occupied cell lies within 2 cells; those cells can be filled with it
(an exact skip). The RNN cell, the backbone and the heads see the hidden state, which carries
earlier sweeps and the warp, and is not constant in empty space: skipping them there changes
the outputs (a retraining question, not a rewrite).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from readers import open_log
from workbench.inputs import InputAdapter
from workbench.model import MotionStream, load_default_model

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
ROOT = Path(__file__).resolve().parents[1]


def _occupancy(model, grid, points: np.ndarray, tile: int) -> tuple[float, float, float]:
    pts = torch.from_numpy(points)
    v = model.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64), grid, 1)
    occ = torch.zeros(grid.H * grid.W)
    occ[v.columns[:, 1] * grid.W + v.columns[:, 2]] = 1.0
    occ = occ.view(1, 1, grid.H, grid.W)
    halo = F.max_pool2d(occ, 5, stride=1, padding=2)  # within 2 cells: two 3x3 convs
    tiles = F.max_pool2d(halo, tile, stride=tile, ceil_mode=True)
    return float(occ.mean()), float(halo.mean()), float(tiles.mean())


def _conv_flops(stream: MotionStream, points: np.ndarray) -> dict[str, float]:
    """GFLOP (2 x MACs) of every conv of one step, grouped by stage."""
    flops: dict[str, float] = {}
    hooks = []
    for name, m in stream.model.named_modules():
        if isinstance(m, torch.nn.Conv2d):
            def hook(mod, inp, out, name=name):
                k = mod.weight[0].numel()  # C_in / groups * kh * kw
                group = name.split(".")[0] if not name.startswith("encoder") else "encoder 3x3"
                flops[group] = flops.get(group, 0.0) + 2 * k * out.numel() / 1e9
            hooks.append(m.register_forward_hook(hook))
    stream.step(points, np.eye(4), 0)
    stream.step(points, np.eye(4), 100_000_000)  # a second step: the cell warps a real state
    for h in hooks:
        h.remove()
    return {k: v / 2 for k, v in flops.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--tile", type=int, default=16)
    args = ap.parse_args()
    model, _ = load_default_model()
    stream = MotionStream(model, traced=False)  # its conv hooks must see every layer
    net, grid = stream.model, stream.grid
    clouds: dict[str, list[np.ndarray]] = {}
    kitti = args.data / "kitti-odometry-00" / "sequences" / "00" / "velodyne"
    if kitti.is_dir():
        clouds["KITTI 00"] = [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in sorted(kitti.glob("*.bin"))]
    for name, log in (("demo (simulated)", ROOT / "examples" / "demo.mcap"),):
        adapter = InputAdapter(model.config.point_features, ground_z_m=None)
        clouds[name] = [adapter(s) for s in open_log(log).sweeps()][::10]
    av2 = args.data / "av2-sample" / "7fab2350" / "sensors" / "lidar"
    if av2.is_dir():
        import pyarrow.feather as feather

        clouds["AV2 7fab2350"] = []
        for f in sorted(av2.glob("*.feather")):
            t = feather.read_table(f)
            xyz = np.stack([t[c].to_numpy() for c in ("x", "y", "z")], 1)
            xyz[:, 2] -= 1.65  # the road to the trained height, as annotate's input adapter does
            clouds["AV2 7fab2350"].append(np.c_[xyz, t["intensity"].to_numpy() / 255.0].astype(np.float32))
    print(f"grid {grid.H} x {grid.W} cells of {grid.cell_m} m; tiles of {args.tile} x {args.tile} cells")
    print(f"{'log':18s} {'sweeps':>6s} {'cells with points':>18s} {'within 2 cells':>15s} {'tiles':>7s}")
    with torch.inference_mode():
        for name, cs in clouds.items():
            occ = np.array([_occupancy(net, grid, c, args.tile) for c in cs])
            print(f"{name:18s} {len(cs):6d} {occ[:, 0].mean():17.1%} {occ[:, 1].mean():15.1%} {occ[:, 2].mean():7.1%}")
        first = next(iter(clouds.values()))[0]
        flops = _conv_flops(stream, first)
    total = sum(flops.values())
    print(f"\nconvolutions of one step: {total:.2f} GFLOP")
    for k, v in sorted(flops.items(), key=lambda kv: -kv[1]):
        print(f"  {k:12s} {v:5.2f} GFLOP ({v / total:5.1%})")
    enc = flops.get("encoder 3x3", 0.0)
    for name, cs in clouds.items():
        halo = np.mean([_occupancy(net, grid, c, args.tile)[2] for c in cs])
        print(f"{name:18s} exact skip (encoder 3x3 on empty tiles): {enc * (1 - halo):.2f} GFLOP = "
              f"{enc * (1 - halo) / total:.1%} of the step; every stage on occupied tiles only (not exact): "
              f"{total * (1 - halo) / total:.1%}")


if __name__ == "__main__":
    main()
