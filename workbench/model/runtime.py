"""Which engine runs the network's streaming step: torch, or the exported graph in ONNX Runtime.

`OnnxStep` runs `export.StreamingStep` as an ONNX Runtime session. The graph is exported once
per network and grid and kept in a cache folder (`cache_dir()`), keyed by a hash of the weights,
the config, the grid and the exporter's versions, so a later run only loads it.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from pathlib import Path

import numpy as np
import torch

from workbench.errors import ConfigError
from workbench.grid import GridConfig
from workbench.model.config import Runtime
from workbench.model.amdnet import AMDNet, AMDNetOutput
from workbench.model.export import INPUT_NAMES, onnx_bytes, step_inputs
from workbench.model.voxelize import Voxels

__all__ = ["Runtime", "OnnxStep", "cache_dir", "require_onnxruntime"]

EXTRA_HINT = "pip install 'motion-workbench[onnx]'"
# Bump when the graph's inputs or outputs change (`_graph_key` hashes the code it comes from).
_FORMAT = "streaming-step/1"
_LOCK = threading.Lock()
_SESSIONS: dict[tuple[str, int], object] = {}  # (graph key, threads) -> session, per process


def require_onnxruntime():
    """The `onnxruntime` module, or a ConfigError that names the extra to install."""
    try:
        import onnxruntime
    except ImportError as e:
        raise ConfigError(f"--runtime onnxruntime needs the onnx extra: {EXTRA_HINT} ({e})") from e
    return onnxruntime


def cache_dir() -> Path:
    """Where exported graphs are kept: $WORKBENCH_CACHE_DIR, else $XDG_CACHE_HOME/motion-workbench
    (~/.cache/motion-workbench), in an `onnx` folder."""
    root = os.environ.get("WORKBENCH_CACHE_DIR")
    if root is None:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "motion-workbench"
    return Path(root) / "onnx"


def _graph_key(model: AMDNet, grid: GridConfig) -> str:
    """The cache name of `model`'s graphs on `grid`: its config and weights, the torch version
    and the source the graphs come from (an upgrade never runs a graph of older code)."""
    from workbench.model.traced import code_digest

    h = hashlib.sha256()
    versions = {"format": _FORMAT, "torch": torch.__version__, "code": code_digest()}
    h.update(json.dumps([model.config.to_dict(), grid.__dict__, versions], sort_keys=True).encode())
    for name, t in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _cached_graph(model: AMDNet, grid: GridConfig, key: str, folder: Path) -> Path:
    path = folder / f"amdnet-{key[:24]}.onnx"
    if not path.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp"
        tmp.write_bytes(onnx_bytes(model, grid=grid))
        tmp.replace(path)  # atomic: concurrent workers each write their own temp, one wins
    return path


class OnnxStep:
    """AMDNet-RNN's streaming step in ONNX Runtime (CPU), with the torch step's inputs and outputs.

    `step(voxels, hidden_prev, curr_from_prev)`: a batch-1 `Voxels`, the previous hidden state
    (1, C_h, h, w) on the state's cells (`ModelConfig.state_grid`) or None (a fresh state), the
    (1, 4, 4) float64 `curr_from_prev` or None -> (hidden (1, C_h, h, w), AMDNetOutput), torch
    tensors on the CPU.
    `threads`: ONNX Runtime's intra-op threads (default: torch's current thread count).
    `graph`: an ONNX file with the exported step's inputs and outputs (e.g. a quantised copy) to
    run instead of the cached export of `model`.
    """

    def __init__(self, model: AMDNet, grid: GridConfig | None = None, *, threads: int | None = None,
                 folder: Path | None = None, graph: str | Path | None = None):
        self._ort = require_onnxruntime()
        self.grid = grid if grid is not None else model.config.grid
        self.hidden_channels = model.config.hidden_channels
        self.state_grid = model.config.state_grid(self.grid)  # the hidden state's cells
        self.threads = threads
        if graph is None:
            self._key = _graph_key(model, self.grid)
            self.path = _cached_graph(model, self.grid, self._key, folder or cache_dir())
        else:
            self.path = Path(graph)
            self._key = f"file:{self.path.resolve()}"

    @property
    def session(self):
        """This graph's session for `threads` (default: torch's thread count when first asked,
        so a caller's `torch.set_num_threads` applies as it does to torch)."""
        threads = int(self.threads or torch.get_num_threads())
        with _LOCK:
            session = _SESSIONS.get((self._key, threads))
            if session is None:
                ort = self._ort
                options = ort.SessionOptions()
                options.intra_op_num_threads = threads
                options.inter_op_num_threads = 1
                options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
                session = ort.InferenceSession(str(self.path), options,
                                               providers=["CPUExecutionProvider"])
                _SESSIONS[(self._key, threads)] = session
        self.threads = threads
        return session

    def feeds(self, voxels: Voxels, hidden_prev: torch.Tensor | None,
              curr_from_prev: torch.Tensor | None) -> dict[str, np.ndarray]:
        """The graph's inputs by name for `step`'s arguments (also what a calibration set holds)."""
        g = self.grid
        if hidden_prev is None:  # a fresh state: zeros, warped by anything
            state = self.state_grid
            hidden_prev = torch.zeros(1, self.hidden_channels, state.H, state.W)
            curr_from_prev = None
        matrix = (np.eye(4)[None] if curr_from_prev is None
                  else curr_from_prev.detach().cpu().double().numpy())  # (1, 4, 4)
        feeds = [t.cpu().numpy() for t in step_inputs(voxels, g)]
        feeds += [np.ascontiguousarray(hidden_prev.detach().cpu().float().numpy()), matrix]
        return dict(zip(INPUT_NAMES, feeds))

    def step(self, voxels: Voxels, hidden_prev: torch.Tensor | None,
             curr_from_prev: torch.Tensor | None) -> tuple[torch.Tensor, AMDNetOutput]:
        feeds = self.feeds(voxels, hidden_prev, curr_from_prev)
        hidden, velocity, seg_logit = self.session.run(None, feeds)
        out = AMDNetOutput(torch.from_numpy(velocity), torch.from_numpy(seg_logit))
        return torch.from_numpy(hidden), out
