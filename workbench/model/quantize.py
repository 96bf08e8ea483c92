"""int8 copies of the exported streaming step: ONNX Runtime's post-training static quantisation.

`quantize_step(model, out, calibration_log)` writes the step's graph (`workbench.model.export`)
with the convolutions of the ResNet18-FPN backbone in int8 (QDQ: per-channel int8 weights,
uint8 activations with `reduce_range`, as AVX2 without VNNI needs; MinMax calibration); the VFE,
the column encoder, the warp, the recurrent cell and the heads stay fp32. The activation ranges
come from the first `sweeps` sweeps of `calibration_log`, streamed through the fp32 graph with
their own state and ego motion, as annotate feeds them.

Why the backbone only (`bench/int8_study.py`, docs/NOTES.md): every convolution in int8 is
0.76x the fp32 graph's time but calls 16 % more static points moving on the validation logs;
the backbone alone is 0.84-0.87x and costs less, but how much depends on the weights (within
1.4 % of the torch path for those of 2026-12-17, +9 % static points called moving for those of
2026-12-24): score a graph with `bench/int8_study.py` before relying on it. The
graph has the fp32 graph's inputs and outputs, so `MotionStream(..., runtime="onnxruntime",
onnx_graph=FILE)` and `annotate --runtime onnxruntime --onnx-graph FILE` run it. Needs the
`[onnx]` extra (onnx and onnxruntime).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

from workbench.errors import InputError, OutputExistsError

__all__ = ["backbone_convs", "calibration_feeds", "quantize_step"]


def calibration_feeds(step, model, log: str | Path, count: int) -> list[dict]:
    """The graph inputs of the first `count` sweeps of `log` (a `readers.open_log` source), with
    the state the fp32 graph `step` (`OnnxStep`) carries from sweep to sweep and the logged ego
    motion between them. Raises `InputError` naming the log when it has fewer than 2 sweeps."""
    from readers import open_log
    from workbench.grid import curr_from_prev
    from workbench.inputs import InputAdapter
    from workbench.model.stream import MotionStream

    adapter, grid = InputAdapter(model.config.point_features), step.grid
    net = MotionStream(model).model  # the inference copy: voxelisation as the stream does it
    feeds, hidden, last = [], None, None
    for sweep in open_log(log).sweeps():
        pts = torch.from_numpy(adapter(sweep))
        voxels = net.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64), grid, 1)
        motion = None
        if last is not None and sweep.world_from_sensor is not None:
            motion = torch.from_numpy(curr_from_prev(last, sweep.world_from_sensor)[None])
        feeds.append(step.feeds(voxels, hidden if motion is not None else None, motion))
        hidden = torch.from_numpy(step.session.run(["hidden"], feeds[-1])[0])
        last = sweep.world_from_sensor
        if len(feeds) == count:
            break
    if len(feeds) < 2:
        raise InputError(f"{log}: {len(feeds)} LiDAR sweep(s); calibration needs at least 2")
    return feeds


def backbone_convs(graph: str | Path) -> list[str]:
    """The names of the graph's Conv nodes inside the ResNet18-FPN (the exporter's name scopes)."""
    import onnx

    nodes = onnx.load(str(graph), load_external_data=False).graph.node
    return [n.name for n in nodes if n.op_type == "Conv"
            and any("net.backbone" in p.value for p in n.metadata_props)]


def quantize_step(model, out: str | Path, calibration_log: str | Path, *, sweeps: int = 24,
                  scope: str = "backbone", threads: int = 1, force: bool = False) -> Path:
    """Write the int8 graph of `model`'s step to `out` (a temporary file renamed into place; an
    existing `out` is refused unless `force`), calibrated on `calibration_log`. `scope`:
    "backbone" (the shipped choice) or "all" (every convolution, for the study)."""
    from workbench.model.runtime import OnnxStep, require_onnxruntime

    require_onnxruntime()
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                          QuantType, quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    out = Path(out)
    if out.exists() and not force:
        raise OutputExistsError(f"{out} exists; pass force=True (--force) to replace it")
    if sweeps < 2:
        raise InputError(f"calibration needs at least 2 sweeps, got {sweeps}")
    if scope not in ("backbone", "all"):
        raise InputError(f"scope must be backbone or all, got {scope!r}")
    fp32 = OnnxStep(model, threads=threads)
    feeds = calibration_feeds(fp32, model, calibration_log, sweeps)

    class _Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(feeds)

        def get_next(self):
            return next(self._it, None)

    with tempfile.TemporaryDirectory(prefix=".int8-", dir=out.parent or ".") as work:
        pre = Path(work) / "pre.onnx"
        quant_pre_process(str(fp32.path), str(pre), skip_symbolic_shape=True)
        tmp = Path(work) / "int8.onnx"
        quantize_static(str(pre), str(tmp), _Reader(), quant_format=QuantFormat.QDQ,
                        per_channel=True, op_types_to_quantize=["Conv"],
                        nodes_to_quantize=backbone_convs(fp32.path) if scope == "backbone" else None,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        reduce_range=True, calibrate_method=CalibrationMethod.MinMax)
        os.replace(tmp, out)
    return out
