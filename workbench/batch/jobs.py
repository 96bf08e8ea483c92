"""What one unit of batch work is: its key, its deterministic output name, and its outcome.

The job key is sha256 over (input sha256, checkpoint sha256, annotate config JSON, tool
version), so the same log under the same model and config always maps to the same output
name, and any change of those gives a new one (the old output is not taken for the new job).
An `--onnx-graph` file enters the config JSON by its sha256, not its path: a graph exported
again to the same path gives new jobs, the same graph moved elsewhere does not.
"""

from __future__ import annotations

import enum
import hashlib
import json
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import PurePosixPath

from workbench.annotate import AnnotateConfig

__all__ = ["Status", "ErrorKind", "Job", "JobOutcome", "job_key", "output_name", "config_json",
           "sidecar_name", "SIDECAR_SUFFIX", "OUTPUT_SUFFIX"]

OUTPUT_SUFFIX = ".motion.mcap"
SIDECAR_SUFFIX = ".done.json"
# Fields that choose where the work runs, not what it computes (the runtimes agree within 1e-4).
_NOT_IN_KEY = ("device", "runtime")


class Status(str, enum.Enum):
    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"  # transient errors past the retry budget, or a bug: `--retry-failed`
    QUARANTINED = "quarantined"  # deterministic errors and repeated worker crashes


class ErrorKind(str, enum.Enum):
    DETERMINISTIC = "deterministic"
    TRANSIENT = "transient"
    BUG = "bug"  # not a WorkbenchError: recorded with its traceback, the batch goes on
    CRASH = "crash"  # the worker process died (segfault, OOM kill, os._exit)
    TIMEOUT = "timeout"  # past --job-timeout: the worker was killed and replaced


def _plain(v):
    if isinstance(v, enum.Enum):
        return v.value
    if hasattr(v, "__dataclass_fields__"):
        return {f.name: _plain(getattr(v, f.name)) for f in fields(v)}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, os.PathLike):
        return os.fspath(v)
    return v


def config_json(config: AnnotateConfig, graph_sha256: str = "") -> str:
    """Canonical JSON of the config fields that change the output (sorted keys, no device);
    `graph_sha256`, the digest of `config.onnx_graph`, stands for its path."""
    d = {k: v for k, v in _plain(config).items() if k not in _NOT_IN_KEY}
    if d.get("onnx_graph") is not None and graph_sha256:
        d["onnx_graph"] = f"sha256:{graph_sha256}"
    return json.dumps(d, sort_keys=True, separators=(",", ":"))


def job_key(input_sha256: str, checkpoint_sha256: str, config: AnnotateConfig,
            tool_version: str, graph_sha256: str = "") -> str:
    h = hashlib.sha256()
    for part in (input_sha256, checkpoint_sha256, config_json(config, graph_sha256),
                 tool_version):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def output_name(input_uri: str, key: str) -> str:
    """`<stem>.<key12>.motion.mcap`: readable, and unique per job key."""
    stem = PurePosixPath(input_uri.rstrip("/")).name
    stem = stem[:-len(".mcap")] if stem.endswith(".mcap") else stem
    return f"{stem}.{key[:12]}{OUTPUT_SUFFIX}"


def sidecar_name(output: str) -> str:
    return output + SIDECAR_SUFFIX


@dataclass(frozen=True)
class Job:
    """Everything a worker needs for one log (picklable; sent to processes and Ray actors)."""

    key: str
    input_uri: str
    input_sha256: str
    input_stamp: str  # "size:mtime_ns" (local) or "size:etag" (s3): detects a changed input
    output_name: str
    out_uri: str  # the output folder (local path or s3://...)
    weights: str
    checkpoint_sha256: str
    config: AnnotateConfig
    tool_version: str
    attempt: int = 1
    # The planner's download of an S3 input, for a worker on the driver's host (spool.py): the
    # bytes that were hashed. "" where the worker reads the input itself.
    input_spool: str = ""
    graph_sha256: str = ""  # of config.onnx_graph, when set: the worker checks it is unchanged


@dataclass
class JobOutcome:
    """What came back from one attempt. `error_kind` None means done."""

    key: str
    error_kind: ErrorKind | None = None
    error_class: str = ""
    error_message: str = ""
    output_uri: str = ""
    output_sha256: str = ""
    output_stamp: str = ""
    sweeps: int = 0
    seconds: float = 0.0
    host: str = ""
    summary: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.error_kind is None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["error_kind"] = self.error_kind.value if self.error_kind else None
        return d
