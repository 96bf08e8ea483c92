"""FlowNet3D checkpoints: safetensors (never pickles) with the `FlowNet3DConfig` inside, written
and read as AMDNet's are (`workbench.model.checkpoint`), under their own format and config key so
that neither loader accepts the other's file."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from workbench.errors import ConfigError
from workbench.flownet3d.model import FlowNet3D, FlowNet3DConfig
from workbench.model.checkpoint import _read_network, _rebuild, _write

__all__ = ["FLOWNET3D_FORMAT", "default_flownet3d_path", "is_flownet3d_checkpoint",
           "load_flownet3d", "save_flownet3d"]

FLOWNET3D_FORMAT = "flownet3d-safetensors/1"
_CONFIG_KEY = "flownet3d_config"
_RESERVED = (_CONFIG_KEY, "format", "config_type")


def save_flownet3d(path: str | Path, model: FlowNet3D, *,
                   metadata: dict[str, str] | None = None) -> Path:
    """Write the weights and the config (JSON in the safetensors metadata) to `path`, through a
    temporary file renamed into place."""
    path = Path(path)
    meta = dict(metadata or {})
    reserved = sorted(set(_RESERVED) & set(meta))
    if reserved:
        raise ConfigError(f"metadata keys {reserved} are reserved by the checkpoint format")
    meta.update({_CONFIG_KEY: json.dumps(model.config.to_dict(), sort_keys=True),
                 "format": FLOWNET3D_FORMAT, "config_type": "FlowNet3DConfig"})
    return _write(path, {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
                  meta)


def is_flownet3d_checkpoint(path: str | Path) -> bool:
    """Whether the safetensors file at `path` says it is a FlowNet3D checkpoint (reads the header)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return (f.metadata() or {}).get("format") == FLOWNET3D_FORMAT


def load_flownet3d(path: str | Path, *, device: str | torch.device = "cpu"
                   ) -> tuple[FlowNet3D, dict[str, str]]:
    """Rebuild the FlowNet3D stored in `path` (in eval mode) with its metadata. Strict: an
    AMDNet checkpoint, or keys that differ from the network's, raise CheckpointError."""
    path = Path(path)
    meta, tensors = _read_network(path, _CONFIG_KEY, "a FlowNet3D", "FlowNet3DConfig",
                                  FLOWNET3D_FORMAT)
    model = _rebuild(path, meta[_CONFIG_KEY], tensors, FlowNet3DConfig.from_dict, FlowNet3D,
                     lambda c: "FlowNet3D")
    return model.to(device).eval(), meta


def default_flownet3d_path() -> Path:
    """The shipped FlowNet3D weights: `workbench/weights/flownet3d.safetensors`."""
    return Path(__file__).resolve().parents[1] / "weights" / "flownet3d.safetensors"
