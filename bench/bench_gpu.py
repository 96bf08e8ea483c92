"""The streaming step on a GPU: torch (CUDA) against ONNX Runtime's CUDA and TensorRT providers.

    pip install 'motion-workbench[onnx]' onnxruntime-gpu   # onnxruntime-gpu replaces onnxruntime
    .venv/bin/python bench/bench_gpu.py [--reps 30] [--providers cuda,tensorrt]

One prepared run: the shipped weights, the KITTI sweeps (~124k points) when present, else a
synthetic 120k-point sweep; each engine warms up 5 steps (TensorRT builds its engine then, which
takes minutes the first time; its cache goes to a temp folder), then `--reps` steps are timed
with the GPU synchronised after each. Voxelisation runs in torch on the GPU for every engine (as
`MotionStream` does); the ONNX Runtime figures are the graph alone and the step with it. The
outputs of each provider are compared with torch's (largest absolute difference of the hidden
state, velocity and logit; TensorRT builds fp32 here, no fp16).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench_model import _pose  # the same turning 10 m/s drive (bench/ is on the path)
from workbench.grid import curr_from_prev
from workbench.model import MotionStream, load_default_model
from workbench.model.export import INPUT_NAMES, onnx_bytes, step_inputs

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-odometry-00" / "sequences" / "00" / "velodyne"
WARMUP = 5


def _sweeps() -> list[np.ndarray]:
    files = sorted(KITTI.glob("*.bin")) if KITTI.is_dir() else []
    if files:
        return [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]
    rng = np.random.default_rng(0)
    r, a = rng.uniform(2, 45, 120_000), rng.uniform(-np.pi, np.pi, 120_000)
    return [np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-2, 1.5, 120_000),
                  rng.uniform(0, 1, 120_000)].astype(np.float32)]


def _torch_steps(model, sweeps, reps: int) -> list[float]:
    stream = MotionStream(model, device="cuda")
    times = []
    for t in range(WARMUP + reps):
        torch.cuda.synchronize()
        start = time.perf_counter()
        stream.step(sweeps[t % len(sweeps)], _pose(t), t * 100_000_000)
        torch.cuda.synchronize()
        if t >= WARMUP:
            times.append((time.perf_counter() - start) * 1e3)
    return times


def _ort_steps(model, sweeps, reps: int, provider: str, graph: bytes, cache: Path):
    import onnxruntime as ort

    providers = {"cuda": ["CUDAExecutionProvider"],
                 "tensorrt": [("TensorrtExecutionProvider", {"trt_engine_cache_enable": True,
                                                              "trt_engine_cache_path": str(cache),
                                                              "trt_fp16_enable": False}),
                              "CUDAExecutionProvider"]}[provider]
    session = ort.InferenceSession(graph, providers=providers)
    net = MotionStream(model, device="cuda").model
    grid = net.config.grid
    hidden = np.zeros((1, model.config.hidden_channels, grid.H, grid.W), np.float32)
    graph_ms, step_ms, outputs = [], [], []
    for t in range(WARMUP + reps):
        torch.cuda.synchronize()
        start = time.perf_counter()
        pts = torch.from_numpy(sweeps[t % len(sweeps)]).cuda()
        voxels = net.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64, device="cuda"), grid, 1)
        feeds = [x.cpu().numpy() for x in step_inputs(voxels, grid)]
        matrix = curr_from_prev(_pose(t - 1), _pose(t))[None] if t else np.eye(4)[None]
        mid = time.perf_counter()
        out = session.run(None, dict(zip(INPUT_NAMES, feeds + [hidden, matrix])))
        end = time.perf_counter()
        hidden = out[0]
        if t >= WARMUP:
            graph_ms.append((end - mid) * 1e3)
            step_ms.append((end - start) * 1e3)
        outputs.append(out)
    return graph_ms, step_ms, outputs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--providers", default="cuda,tensorrt")
    args = ap.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this benchmark needs a GPU")
    model, _ = load_default_model()
    sweeps = _sweeps()
    print(f"{torch.cuda.get_device_name()}, torch {torch.__version__}, {np.mean([len(s) for s in sweeps]):.0f} points")
    ms = _torch_steps(model, sweeps, args.reps)
    print(f"torch CUDA        step {statistics.median(ms):7.2f} ms (min {min(ms):.2f})")
    # The torch reference outputs for the comparison: the same steps through the torch graph on the GPU.
    graph = onnx_bytes(model)
    with tempfile.TemporaryDirectory() as cache:
        for provider in args.providers.split(","):
            try:
                g, s, outs = _ort_steps(model, sweeps, args.reps, provider, graph, Path(cache))
            except Exception as e:  # a provider missing from this onnxruntime build
                print(f"onnxruntime {provider:9s} unavailable: {e}")
                continue
            print(f"onnxruntime {provider:9s} graph {statistics.median(g):7.2f} ms, step {statistics.median(s):7.2f} ms "
                  f"(min {min(s):.2f})")
            ref = _reference_outputs(model, sweeps, len(outs))
            diffs = [max(float(np.abs(o[k] - r[k]).max()) for o, r in zip(outs, ref)) for k in range(3)]
            print(f"  largest |{provider} - torch|: hidden {diffs[0]:.2e}, velocity {diffs[1]:.2e}, "
                  f"logit {diffs[2]:.2e}")


def _reference_outputs(model, sweeps, n: int) -> list[list[np.ndarray]]:
    from workbench.model.export import StreamingStep

    step = StreamingStep(model).eval().cuda()
    grid = step.grid
    hidden = torch.zeros(1, model.config.hidden_channels, grid.H, grid.W, device="cuda")
    out = []
    with torch.no_grad():
        for t in range(n):
            pts = torch.from_numpy(sweeps[t % len(sweeps)]).cuda()
            voxels = step.net.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64, device="cuda"), grid, 1)
            matrix = torch.from_numpy(curr_from_prev(_pose(t - 1), _pose(t))[None] if t else np.eye(4)[None])
            r = step(*step_inputs(voxels, grid), hidden, matrix.cuda())
            hidden = r[0]
            out.append([x.cpu().numpy() for x in r])
    return out


if __name__ == "__main__":
    main()
