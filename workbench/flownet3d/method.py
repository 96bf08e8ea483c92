"""FlowNet3D as an eval method (`workbench.eval.baselines.Method`): one pair of sweeps at a time.

Per sweep: the kept points of this sweep and of the previous one (`inputs.pair_input`: ego
compensation with the log's poses, ground and the outside of the region removed), each
subsampled to `num_points`; the network's backward flow of the sampled current points; every
kept point takes the flow of its nearest sampled point; ground points and points outside the
region are static. The first sweep of a log has no pair and is static.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from scipy.spatial import cKDTree

from workbench.flownet3d.inputs import pair_input, subsample
from workbench.flownet3d.model import FlowNet3D

__all__ = ["FlowNet3DMethod"]


class FlowNet3DMethod:
    def __init__(self, name: str, model: FlowNet3D, meta: dict | None = None,
                 device: str = "cpu", *, seed: int = 0) -> None:
        self.name = name
        self.model = model.to(device).eval()
        self.config = model.config
        self.device = device
        self.seed = seed
        self.meta = {**dict(meta or {}), "method": "flownet3d",
                     "num_points": self.config.num_points}
        self._rng = np.random.default_rng(seed)

    @classmethod
    def from_checkpoint(cls, name: str, path: str | os.PathLike, device: str = "cpu"
                        ) -> "FlowNet3DMethod":
        from workbench.flownet3d.checkpoint import load_flownet3d
        from workbench.model import checkpoint_sha256

        model, meta = load_flownet3d(path, device=device)
        return cls(name, model, {"checkpoint": str(path), "sha256": checkpoint_sha256(path),
                                 "step": meta.get("step")}, device)

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)  # the same samples on every run of a log

    def predict(self, frame) -> np.ndarray:
        """(N, 2) velocity m/s of the sweep's points, sensor axes, over the ground."""
        out = np.zeros((len(frame.sweep), 2), np.float32)
        if frame.previous is None:
            return out
        pair = pair_input(frame.sweep, frame.previous, self.config)
        if len(pair.curr_xyz) == 0 or len(pair.prev_xyz) == 0:
            return out
        n = self.config.num_points
        s1 = subsample(len(pair.curr_xyz), n, self._rng)
        s2 = subsample(len(pair.prev_xyz), n, self._rng)
        with torch.inference_mode():
            pc1 = torch.from_numpy(pair.curr_xyz[s1]).to(self.device)[None]  # (1, n, 3)
            pc2 = torch.from_numpy(pair.prev_xyz[s2]).to(self.device)[None]
            flow = self.model(pc1, pc2).flow[0].cpu().numpy()  # (n, 3) back in time
        _, nearest = cKDTree(pair.curr_xyz[s1]).query(pair.curr_xyz)
        out[pair.curr_rows] = -flow[nearest, :2] / pair.dt_s
        return out
