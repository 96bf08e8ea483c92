"""AMDNet checkpoints: safetensors (never pickles) with the model config inside; strict loading."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from workbench.errors import CheckpointError, ConfigError, OutputExistsError
from workbench.model.amdnet import AMDNet
from workbench.model.config import ModelConfig

__all__ = [
    "CHECKPOINT_FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "load_extra_tensors",
    "average_checkpoints",
    "checkpoint_sha256",
    "SHIPPED_WEIGHTS",
    "default_weights_path",
    "load_default_model",
    "weights_path",
]

CHECKPOINT_FORMAT = "amdnet-safetensors/1"
_CONFIG_KEY = "model_config"
_FORMAT_KEY = "format"
_EXTRA_PREFIX = "extra/"  # extra tensors (e.g. optimiser moments) live beside the weights


def save_checkpoint(path: str | Path, model: AMDNet, *, metadata: dict[str, str] | None = None,
                    extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write the model's weights and config (JSON in the safetensors metadata) to `path`.

    `metadata` strings are stored beside the config (keys `model_config` and `format` are
    reserved); `extra_tensors` are stored under `extra/<name>` and read back by
    `load_extra_tensors`. Written to a temporary file and renamed, so a crash leaves no half file.
    """
    path = Path(path)
    meta = dict(metadata or {})
    reserved = {_CONFIG_KEY, _FORMAT_KEY} & set(meta)
    if reserved:
        raise ConfigError(f"metadata keys {sorted(reserved)} are reserved by the checkpoint format")
    bad = [k for k, v in meta.items() if not (isinstance(k, str) and isinstance(v, str))]
    if bad:
        raise ConfigError(f"metadata must map str to str; bad entries for keys {bad}")
    meta[_CONFIG_KEY] = json.dumps(model.config.to_dict(), sort_keys=True)
    meta[_FORMAT_KEY] = CHECKPOINT_FORMAT
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for name, t in (extra_tensors or {}).items():
        tensors[_EXTRA_PREFIX + name] = t.detach().cpu().contiguous()
    return _write(path, tensors, meta)


def _write(path: Path, tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> Path:
    """safetensors at `path` with a canonical header, through a temporary file renamed into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    _canonicalise_header(tmp)
    tmp.replace(path)
    return path


def _canonicalise_header(path: Path) -> None:
    """Rewrite the safetensors JSON header with sorted keys: safetensors writes its metadata map in
    hash order, so without this the same weights would give files with different sha256."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        data = f.read()
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the format pads the header with spaces to 8-byte alignment
    with open(path, "wb") as f:
        f.write(len(text).to_bytes(8, "little") + text + data)


def _read(path: Path, device: str) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path} (a file, or a shipped network's "
                              f"name: {', '.join(SHIPPED_WEIGHTS)})")
    try:
        with safe_open(str(path), framework="pt", device=str(device)) as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path} is not a readable safetensors checkpoint: {e}") from e
    return meta, tensors


def load_checkpoint(path: str | Path, *, device: str | torch.device = "cpu") -> tuple[AMDNet, dict[str, str]]:
    """Rebuild the AMDNet stored in `path` (in eval mode) and return it with its metadata.

    Strict: any missing, unexpected or shape-mismatched key raises CheckpointError naming them.
    The returned metadata holds the user metadata plus `model_config` (JSON) and `format`.
    """
    path = Path(path)
    meta, tensors = _read_network(path, _CONFIG_KEY, "an AMDNet", "ModelConfig", CHECKPOINT_FORMAT)
    weights = {k: v for k, v in tensors.items() if not k.startswith(_EXTRA_PREFIX)}
    model = _rebuild(path, meta[_CONFIG_KEY], weights, ModelConfig.from_dict, AMDNet,
                     lambda c: f"AMDNet({c.variant.value})")
    return model.to(device).eval(), meta


def _read_network(path: Path, config_key: str, network: str, config_type: str, fmt: str
                  ) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    """`_read`, or CheckpointError naming the config the file holds and the one expected when
    it has no `config_key` (another network's checkpoint names its config in `config_type`)."""
    meta, tensors = _read(path, "cpu")
    if config_key not in meta:
        held = (f"a {meta['config_type']} (format {meta.get(_FORMAT_KEY)!r})" if "config_type" in meta
                else f"an AMDNet ModelConfig (format {CHECKPOINT_FORMAT!r})" if _CONFIG_KEY in meta
                else f"no '{config_key}' metadata")
        raise CheckpointError(f"{path} holds {held}: not {network} checkpoint (a {config_type} "
                              f"under '{config_key}', format {fmt!r})")
    return meta, tensors


def _rebuild(path: Path, config_json: str, weights: dict[str, torch.Tensor], parse, build,
             describe) -> torch.nn.Module:
    """`build(parse(config))` with `weights` loaded strictly: CheckpointError naming the keys
    that are missing, unexpected or of another shape (`describe(config)` names the network)."""
    try:
        config = parse(json.loads(config_json))
    except (json.JSONDecodeError, ConfigError, TypeError) as e:
        raise CheckpointError(f"{path}: invalid model config: {e}") from e
    model = build(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    mismatched = sorted(f"{k}: checkpoint {tuple(weights[k].shape)} vs model {tuple(v.shape)}"
                        for k, v in expected.items() if k in weights and weights[k].shape != v.shape)
    if missing or unexpected or mismatched:
        parts = [f"{name} keys {keys}" for name, keys in
                 (("missing", missing), ("unexpected", unexpected), ("shape-mismatched", mismatched)) if keys]
        raise CheckpointError(f"{path} does not match {describe(config)}: " + "; ".join(parts))
    model.load_state_dict(weights, strict=True)
    return model


def load_extra_tensors(path: str | Path, *, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The `extra_tensors` given to `save_checkpoint`, by their names."""
    _, tensors = _read(Path(path), str(device))
    n = len(_EXTRA_PREFIX)
    return {k[n:]: v for k, v in tensors.items() if k.startswith(_EXTRA_PREFIX)}


def average_checkpoints(paths: list[str | Path], out: str | Path, *,
                        overwrite: bool = False) -> Path:
    """Write to `out` the mean of the weights of several checkpoints of one network.

    Meant for checkpoints of one run a few hundred steps apart (weight averaging in the style of
    stochastic weight averaging): the mean of neighbouring checkpoints scores like the best of
    them on held-out logs, so a shipped file does not depend on which step happened to be lucky.
    Float tensors (BatchNorm running statistics included) are averaged in float64; integer ones
    (`num_batches_tracked`) come from the last checkpoint. All checkpoints must hold the same
    model config. The metadata is the last checkpoint's, plus `averaged_from` (JSON: file names
    and their `step` metadata). Extra tensors (optimiser moments) are not carried over.
    """
    paths = [Path(p) for p in paths]
    out = Path(out)
    if len(paths) < 2:
        raise ConfigError(f"averaging needs at least two checkpoints, got {len(paths)}")
    resolved = {p.resolve() for p in paths}
    if len(resolved) != len(paths):
        raise ConfigError("the same checkpoint is named twice: " + ", ".join(map(str, paths)))
    if out.resolve() in resolved:
        raise ConfigError(f"{out} is one of the inputs; write the average elsewhere")
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out} exists; pass overwrite=True (--force) to replace it")
    model, meta = load_checkpoint(paths[0])
    state = model.state_dict()
    dtypes = {k: v.dtype for k, v in state.items()}
    total = {k: v.double() if v.is_floating_point() else v.clone() for k, v in state.items()}
    sources = [{"file": paths[0].name, "step": meta.get("step")}]
    for p in paths[1:]:
        other, meta = load_checkpoint(p)
        if other.config != model.config:
            raise CheckpointError(f"{p} holds another network than {paths[0]}: averaging needs one "
                                  "model config")
        for k, v in other.state_dict().items():
            total[k] = total[k] + v.double() if v.is_floating_point() else v.clone()
        sources.append({"file": p.name, "step": meta.get("step")})
    model.load_state_dict({k: (v / len(paths)).to(dtypes[k]) if v.is_floating_point() else v
                           for k, v in total.items()})
    user_meta = {k: v for k, v in meta.items() if k not in (_CONFIG_KEY, _FORMAT_KEY)}
    user_meta["averaged_from"] = json.dumps(sources)
    return save_checkpoint(out, model, metadata=user_meta)


def checkpoint_sha256(path: str | Path) -> str:
    """Hex sha256 of the checkpoint file (recorded in annotated logs' metadata)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# The networks shipped in `workbench/weights/`, by the name `--weights` takes for them.
# default: the paper's layout (state on the 0.2 m cells); fast: its distilled student with the
# state on 0.4 m cells and a backbone half as wide (`ModelConfig.state_stride`): a quarter of
# the convolution work, a step 2.3x faster on a 2-core CPU (docs/RESULTS.md).
SHIPPED_WEIGHTS = {"default": "amdnet_rnn.safetensors", "fast": "amdnet_rnn_fast.safetensors"}


def default_weights_path() -> Path:
    """The shipped AMDNet-RNN weights: `workbench/weights/amdnet_rnn.safetensors`."""
    return _shipped("default")


def _shipped(name: str) -> Path:
    return Path(__file__).resolve().parents[1] / "weights" / SHIPPED_WEIGHTS[name]


def weights_path(weights: str | Path | None) -> Path:
    """The checkpoint that `weights` names: None the shipped default, a shipped network's name
    (`SHIPPED_WEIGHTS`: "default", "fast") unless a file of that name is here, else the path."""
    if weights is None:
        return default_weights_path()
    path = Path(weights)
    if str(weights) in SHIPPED_WEIGHTS and not path.is_file():
        return _shipped(str(weights))
    return path


def load_default_model(device: str | torch.device = "cpu") -> tuple[AMDNet, dict[str, str]]:
    """Load the shipped weights; CheckpointError with what to do when they are not installed."""
    path = default_weights_path()
    if not path.is_file():
        raise CheckpointError(f"default weights not found at {path}; train them with `workbench train` "
                              "or pass --weights PATH")
    return load_checkpoint(path, device=device)
