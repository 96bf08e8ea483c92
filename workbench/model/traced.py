"""The torch runtime's recurrent step as TorchScript graphs: the same operators, one call.

`MotionStream` on the torch runtime runs AMDNet-RNN's voxeliser and step (VFE, columns, BEV
convs, the cell with its ego-motion warp, backbone and heads) as traced, frozen TorchScript
graphs of its own eager code: the same ATen operators on the same tensors, run by TorchScript's
plain interpreter (no profiling runs, no fusion), so the outputs are the eager ones bit for bit
(tests/test_model_traced.py). What changes is that Python enters a sweep twice instead of once
per operator. That matters where annotate runs the model beside its other stages in one
process: each eager operator gives the GIL up and must win it back from the reader and writer
threads (the registration library holds it through its calls), which cost the model 7-14 ms
of a ~21 ms step on 2 cores (docs/NOTES.md).

Three graphs per network and grid: the voxeliser, a sequence's first step (no state: zeros,
nothing warped) and every later one, each traced on the first sweep that needs it (~0.15 s for
a step) and kept for the process and on disk beside the exported ONNX graphs
(`workbench.model.runtime.cache_dir`'s parent, `torchscript/`, keyed by the weights, config,
grid, torch version and the model's source code, `runtime._graph_key`: loading one takes
~10 ms). Each file holds its archive's sha256: one that cannot be read or does not match is
traced again; a cache that cannot be written is skipped. The sizes that vary from sweep to
sweep (points, voxels, columns) are traced as sizes, and a trace that would bake anything else
into a graph (a tracer warning outside `_BAKED`) fails; then, and under CPU autocast, the
eager step runs. A sweep with no point inside the grid runs the eager step.
"""

from __future__ import annotations

import functools
import hashlib
import io
import linecache
import os
import threading
import warnings
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn

from workbench.grid import GridConfig
from workbench.model.voxelize import Voxels

__all__ = ["TracedStep", "export_torchscript", "traced_cache_dir"]

# This process's graphs by (key, kind), the most recently used last; a few networks' worth (a
# training run evaluates a new checkpoint now and then: the old ones' graphs are let go).
_GRAPHS: OrderedDict[tuple[str, str], torch.jit.ScriptModule] = OrderedDict()
_KEEP = 12
_LOCK = threading.Lock()


def traced_cache_dir() -> Path:
    """Where traced step graphs are kept: beside the exported ONNX graphs."""
    from workbench.model.runtime import cache_dir

    return cache_dir().parent / "torchscript"


class _Step(nn.Module):
    """`MotionStream._run`'s eager RNN step on tensors: a `Voxels`' fields, the previous state
    and `curr_from_prev` -> (hidden, velocity, seg_logit). `first`: no previous state (the two
    last inputs are ignored)."""

    def __init__(self, net: nn.Module, grid: GridConfig, first: bool) -> None:
        super().__init__()
        self.net, self.grid, self.first = net, grid, first

    def forward(self, coords, keep, column, columns, features, sorted_voxel, counts, order,
                hidden_prev, curr_from_prev):
        voxels = Voxels(coords, keep, column, columns, features, sorted_voxel, counts, order)
        x = self.net.encode(voxels, 1, self.grid)
        hidden = self.net.cell_step(x, None if self.first else hidden_prev,
                                    None if self.first else curr_from_prev, self.grid)
        out = self.net.decode(hidden)
        return hidden, out.velocity, out.seg_logit


class _Voxelize(nn.Module):
    """`AMDNet.voxelize` of one sweep (batch 1): points -> a `Voxels`' fields."""

    def __init__(self, net: nn.Module, grid: GridConfig) -> None:
        super().__init__()
        self.net, self.grid = net, grid

    def forward(self, points):
        batch = torch.zeros(points.shape[0], dtype=torch.int64, device=points.device)
        return tuple(self.net.voxelize(points, batch, self.grid, 1))


class TracedStep:
    """`voxelize(points)` -> `Voxels` as `AMDNet.voxelize` gives them for one sweep, and
    `step(voxels, hidden_prev, curr_from_prev)` -> (hidden, velocity, seg_logit) as
    `AMDNet.encode`, `cell_step` and `decode` of `net` give them (module docstring). `net` is the
    eval-mode copy that runs (e.g. `MotionStream.model`), `model` the network it was made from
    (its weights and config name the cached graphs), `grid` the outputs' grid. `folder`: the
    on-disk cache (default `traced_cache_dir()`; none with `cache=False`, or where no folder or
    no digest of the code can be had). Check `active()` before each sweep: under CPU autocast,
    or once a trace failed (warned once), the caller runs eagerly."""

    def __init__(self, model: nn.Module, net: nn.Module, grid: GridConfig, *,
                 folder: Path | None = None, cache: bool = True) -> None:
        from workbench.model.runtime import _graph_key

        self.net, self.grid = net, grid
        # The weights, config, grid, torch version and the model's code (`code_digest`).
        self.key = _graph_key(model, grid)
        self.folder = None
        if cache and code_digest() is not None:
            try:
                self.folder = folder or traced_cache_dir()
            except (OSError, RuntimeError):  # no home folder to keep a cache in
                self.folder = None
        self._graphs: dict[str, torch.jit.ScriptModule] = {}
        self.failed = False

    def active(self) -> bool:
        """Whether the graphs run this sweep: not under autocast (they are fp32 graphs, and a
        graph traced under autocast would be another network), not after a failed trace."""
        return not self.failed and not torch.is_autocast_enabled("cpu")

    def voxelize(self, points: torch.Tensor) -> Voxels | None:
        """`AMDNet.voxelize(points, zeros, grid, 1)` of `net` (None: the trace failed)."""
        out = self._run("voxels", (points,))
        return None if out is None else Voxels(*out)

    def step(self, voxels: Voxels, hidden_prev: torch.Tensor | None,
             curr_from_prev: torch.Tensor | None):
        """(hidden, velocity, seg_logit), or None: the trace failed (run the eager step)."""
        assert voxels.num_voxels > 0, "an empty sweep runs eagerly"
        first = hidden_prev is None
        if first:  # the graph's inputs are tensors: these stand in, unused
            hidden_prev = curr_from_prev = torch.zeros(0)
        return self._run("first" if first else "next", (*voxels, hidden_prev, curr_from_prev))

    def _run(self, kind: str, inputs: tuple):
        if self.failed:
            return None
        graph = self._graphs.get(kind)
        if graph is None:
            try:
                graph = self._graphs[kind] = self._graph(kind, inputs)
            except Exception as e:  # a network the tracer cannot follow: eager from now on
                self.failed = True
                warnings.warn(f"the torch step runs eagerly: tracing its {kind} graph failed "
                              f"({type(e).__name__}: {e})", stacklevel=4)
                return None
        with torch.jit.optimized_execution(False):  # the plain interpreter: the eager numerics
            return graph(*inputs)

    def path(self, kind: str) -> Path | None:
        """The cache file of a graph: `kind` "voxels", "first" or "next"."""
        if self.folder is None:
            return None
        return self.folder / f"amdnet-{self.key[:24]}-{kind}.pt"

    def _graph(self, kind: str, inputs: tuple) -> torch.jit.ScriptModule:
        with _LOCK:
            graph = _GRAPHS.get((self.key, kind))
            if graph is not None:
                _GRAPHS.move_to_end((self.key, kind))
                return graph
        path = self.path(kind)
        graph = _load(path) if path is not None else None
        if graph is None:
            graph = self._trace(kind, inputs)
            if path is not None:
                _save(graph, path)
        with _LOCK:
            graph = _GRAPHS.setdefault((self.key, kind), graph)
            while len(_GRAPHS) > _KEEP:
                _GRAPHS.popitem(last=False)
            return graph

    def _trace(self, kind: str, inputs: tuple) -> torch.jit.ScriptModule:
        module = (_Voxelize(self.net, self.grid) if kind == "voxels"
                  else _Step(self.net, self.grid, first=kind == "first"))
        return _trace_checked(module.eval(), inputs)


# What the tracer may bake into a graph as a constant (file -> source lines): shape checks of
# sizes that never change (a 4x4 matrix, the grid), and two data-dependent values the traced
# paths do not depend on: `N > 0` (an empty sweep runs the eager step) and `num_voxels` (used
# only by the training path's scatter). A tracer warning anywhere else means the trace may not
# generalise: the step then runs eagerly (`_trace_checked`; tests/test_model_traced.py pins
# this list).
_BAKED = {
    "grid.py": {"assert m.ndim == 3 and m.shape[1:] == (4, 4), m.shape"},
    "egomotion.py": {"if curr_from_prev.shape != (B, 4, 4):", "if (H, W) != grid.shape:"},
    "vfe.py": {"if counts is not None and N > 0:  # segment_reduce refuses empty input"},
    "voxelize.py": {
        "return int(self.coords.shape[0])",
        "assert C >= 3 and batch_index.shape == (N,), (points.shape, batch_index.shape)",
    },
}


def _baked_ok(message: warnings.WarningMessage) -> bool:
    path = Path(message.filename)
    if path.name == "functional.py" and "torch" in path.parts:  # affine_grid's size checks
        return True
    line = linecache.getline(message.filename, message.lineno).strip()
    return line in _BAKED.get(path.name, ())


def _trace_checked(module: nn.Module, inputs: tuple | None = None, *,
                   methods: dict[str, tuple] | None = None,
                   preserved: list[str] | None = None) -> torch.jit.ScriptModule:
    """`torch.jit.trace(module, inputs)` (or `trace_module(module, methods)`), then frozen
    keeping the `preserved` methods; raises when the tracer warns outside `_BAKED`."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", torch.jit.TracerWarning)
        # `torch.jit.trace` is deprecated in favour of torch.export, whose graphs run through
        # Python again.
        warnings.simplefilter("ignore", DeprecationWarning)
        with torch.autocast("cpu", enabled=False):
            if methods is not None:
                traced = torch.jit.trace_module(module, methods, check_trace=False)
            else:
                traced = torch.jit.trace(module, inputs, check_trace=False)
        frozen = torch.jit.freeze(traced.eval(), optimize_numerics=False,
                                  preserved_attrs=preserved)
    for w in seen:  # another thread's warning, caught while the filter was ours: passed on
        if not issubclass(w.category, torch.jit.TracerWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    unknown = [w for w in seen if issubclass(w.category, torch.jit.TracerWarning)
               and not _baked_ok(w)]
    if unknown:
        w = unknown[0]
        raise RuntimeError(f"the tracer would bake {Path(w.filename).name}:{w.lineno} into the "
                           f"graph: {w.message}")
    return frozen


def _load(path: Path) -> torch.jit.ScriptModule | None:
    """A cached graph whose bytes match the digest they were saved with, else None (missing,
    unreadable, damaged or foreign: traced again)."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    digest, body = data[:32], data[32:]
    if len(data) <= 32 or hashlib.sha256(body).digest() != digest:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # see `_trace_checked`
            return torch.jit.load(io.BytesIO(body))
    except Exception:
        return None


@functools.lru_cache(maxsize=1)
def code_digest() -> str | None:
    """sha256 of the source the graphs are traced from (`workbench/model/*.py`,
    `workbench/grid.py`); None where it cannot be read (then nothing is cached on disk)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    try:
        for path in sorted((root / "model").glob("*.py")) + [root / "grid.py"]:
            h.update(path.name.encode())
            h.update(path.read_bytes())
    except OSError:
        return None
    return h.hexdigest()


def _save(graph: torch.jit.ScriptModule, path: Path) -> None:
    """The archive's bytes after their sha256, atomically, or not at all (a read-only cache
    costs a trace per process, nothing else)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # see `_trace_checked`
            torch.jit.save(graph, buf)
        body = buf.getvalue()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(hashlib.sha256(body).digest() + body)
        tmp.replace(path)  # concurrent workers each write their own temp, one wins
    except (OSError, RuntimeError):
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass


class _Exported(nn.Module):
    """The three graphs as one module's methods: `forward` (the voxeliser), `first`, `next`."""

    def __init__(self, net: nn.Module, grid: GridConfig) -> None:
        super().__init__()
        self.voxels = _Voxelize(net, grid)
        self.first_step = _Step(net, grid, first=True)
        self.next_step = _Step(net, grid, first=False)

    def forward(self, points):
        return self.voxels(points)

    def first(self, coords, keep, column, columns, features, sorted_voxel, counts, order,
              hidden_prev, curr_from_prev):
        return self.first_step(coords, keep, column, columns, features, sorted_voxel, counts,
                               order, hidden_prev, curr_from_prev)

    def next(self, coords, keep, column, columns, features, sorted_voxel, counts, order,
             hidden_prev, curr_from_prev):
        return self.next_step(coords, keep, column, columns, features, sorted_voxel, counts,
                              order, hidden_prev, curr_from_prev)


def export_torchscript(model: nn.Module, path: str | Path, *, grid: GridConfig | None = None,
                       metadata: dict[str, str] | None = None, force: bool = False) -> Path:
    """Write the RNN model's voxeliser and step as one TorchScript archive (docs/export.md):
    `forward(points)` -> the `Voxels` fields, `first(*fields, empty, empty)` and
    `next(*fields, hidden_prev, curr_from_prev)` -> (hidden, velocity, seg_logit), the graphs
    `MotionStream` runs (the same outputs bit for bit). The archive's extra files hold the model
    config (`model_config.json`), the grid (`grid.json`) and any `metadata` strings
    (`metadata.json`). Written to a temporary file renamed into place; an existing `path` is
    refused unless `force`."""
    import json

    from workbench.errors import ConfigError, OutputExistsError
    from workbench.model.config import Variant
    from workbench.model.export import example_points
    from workbench.model.inference import optimize_for_inference

    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; pass force=True (--force) to replace it")
    if model.config.variant is not Variant.RNN:
        raise ConfigError(f"only the {Variant.RNN.value} variant exports as a streaming step, "
                          f"got {model.config.variant.value}")
    grid = grid if grid is not None else model.config.grid
    model.config.check_grid(grid)
    net = optimize_for_inference(model)
    points = example_points(grid, model.config)
    empty = torch.zeros(0)
    with torch.inference_mode():
        fields = _Voxelize(net, grid)(points)
        # `next` is traced with the state `first` returns (channels-last), as the stream's is.
        hidden = _Step(net, grid, first=True)(*fields, empty, empty)[0]
        eye = torch.eye(4, dtype=torch.float64)[None]
        frozen = _trace_checked(_Exported(net, grid).eval(), methods={
            "forward": (points,), "first": (*fields, empty, empty), "next": (*fields, hidden, eye)},
            preserved=["first", "next"])
        extra = {"model_config.json": json.dumps(model.config.to_dict(), sort_keys=True),
                 "grid.json": json.dumps(grid.__dict__, sort_keys=True),
                 "metadata.json": json.dumps(metadata or {}, sort_keys=True)}
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # see `_trace_checked`
                torch.jit.save(frozen, str(tmp), _extra_files=extra)
            tmp.replace(path)
        finally:
            tmp.unlink(missing_ok=True)
    return path
