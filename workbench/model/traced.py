"""The torch runtime's recurrent step as TorchScript graphs: the same operators, one call.

`MotionStream` on the torch runtime runs AMDNet-RNN's step (VFE, columns, BEV convs, the cell
with its ego-motion warp, backbone and heads) as a traced, frozen TorchScript graph of its own
eager code: the same ATen operators on the same tensors, run by TorchScript's plain interpreter
(no profiling runs, no fusion), so the outputs are the eager step's bit for bit
(tests/test_model_traced.py). What changes is that Python enters the step once instead of once per
operator. That matters where annotate runs the model beside its other stages in one process:
each eager operator gives the GIL up and must win it back from the reader and writer threads
(the registration library holds it through its calls), which cost the model 7-14 ms of a
~21 ms step on 2 cores (docs/NOTES.md); a graph gives it up once.

Two graphs per network and grid: a sequence's first step (no state: zeros, nothing warped) and
every later one, each traced on the first sweep that needs it (~0.15 s) and kept for the
process and on disk beside the exported ONNX graphs (`workbench.model.runtime.cache_dir`'s
parent, `torchscript/`, keyed by the weights, config, grid and torch version: loading one takes
~10 ms). A cache that cannot be written is skipped, a file that cannot be read is traced again.
The sizes that vary from sweep to sweep (points, voxels, columns) are traced as sizes; an empty
sweep runs eagerly.
"""

from __future__ import annotations

import os
import threading
import warnings
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn

from workbench.grid import GridConfig
from workbench.model.voxelize import Voxels

__all__ = ["TracedStep", "traced_cache_dir"]

# This process's graphs by (key, first), the most recently used last; a few networks' worth (a
# training run evaluates a new checkpoint now and then: the old ones' graphs are let go).
_GRAPHS: OrderedDict[tuple[str, bool], torch.jit.ScriptModule] = OrderedDict()
_KEEP = 8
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


class TracedStep:
    """`step(voxels, hidden_prev, curr_from_prev)` -> (hidden, velocity, seg_logit) as
    `AMDNet.encode`, `cell_step` and `decode` of `net` give them (module docstring). `net` is the
    eval-mode copy that runs (e.g. `MotionStream.model`), `model` the network it was made from
    (its weights and config name the cached graphs), `grid` the outputs' grid. `folder`: the
    on-disk cache (default `traced_cache_dir()`; None with `cache=False`)."""

    def __init__(self, model: nn.Module, net: nn.Module, grid: GridConfig, *,
                 folder: Path | None = None, cache: bool = True) -> None:
        from workbench.model.runtime import _graph_key

        self.net, self.grid = net, grid
        self.key = _graph_key(model, grid)
        self.folder = (folder or traced_cache_dir()) if cache else None
        self._graphs: dict[bool, torch.jit.ScriptModule] = {}

    def step(self, voxels: Voxels, hidden_prev: torch.Tensor | None,
             curr_from_prev: torch.Tensor | None):
        assert voxels.num_voxels > 0, "an empty sweep runs eagerly"
        first = hidden_prev is None
        if first:  # the graph's inputs are tensors: these stand in, unused
            hidden_prev = curr_from_prev = torch.zeros(0)
        inputs = (*voxels, hidden_prev, curr_from_prev)
        graph = self._graphs.get(first)
        if graph is None:
            graph = self._graphs[first] = self._graph(first, inputs)
        with torch.jit.optimized_execution(False):  # the plain interpreter: the eager numerics
            return graph(*inputs)

    def path(self, first: bool) -> Path | None:
        if self.folder is None:
            return None
        return self.folder / f"amdnet-{self.key[:24]}-{'first' if first else 'next'}.pt"

    def _graph(self, first: bool, inputs: tuple) -> torch.jit.ScriptModule:
        with _LOCK:
            graph = _GRAPHS.get((self.key, first))
            if graph is not None:
                _GRAPHS.move_to_end((self.key, first))
                return graph
        path = self.path(first)
        if path is not None and path.is_file():
            try:
                graph = torch.jit.load(str(path))
            except Exception:  # a damaged or foreign file: traced again below
                graph = None
        if graph is None:
            graph = self._trace(first, inputs)
            if path is not None:
                _save(graph, path)
        with _LOCK:
            graph = _GRAPHS.setdefault((self.key, first), graph)
            while len(_GRAPHS) > _KEEP:
                _GRAPHS.popitem(last=False)
            return graph

    def _trace(self, first: bool, inputs: tuple) -> torch.jit.ScriptModule:
        with warnings.catch_warnings():
            # Shape checks (Python booleans of sizes that never change: the grid's, a 4x4
            # matrix's) are traced as the constants they are; `torch.jit.trace` is deprecated
            # in favour of torch.export, whose graphs run through Python again.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            traced = torch.jit.trace(_Step(self.net, self.grid, first).eval(), inputs,
                                     check_trace=False)
            return torch.jit.freeze(traced.eval(), optimize_numerics=False)


def _save(graph: torch.jit.ScriptModule, path: Path) -> None:
    """Atomically, or not at all (a read-only cache costs a trace per process, nothing else)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.jit.save(graph, str(tmp))
        tmp.replace(path)  # concurrent workers each write their own temp, one wins
    except (OSError, RuntimeError):  # torch.jit.save reports a failed write as RuntimeError
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
