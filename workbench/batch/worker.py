"""The one per-log function both engines call: `run_job(job) -> JobOutcome`.

A worker (a local process or a Ray actor) calls `init_worker` once: it sets torch's thread
count and loads the model, which then serves every log the worker gets. `run_job` fetches the
input (S3: the planner's download in the spool when the job names one, else a local copy
checked against the planned digest), annotates it into a staging
file, hashes it, publishes it under its final name and then writes the done-sidecar. Errors
come back as outcomes, classified: DeterministicError -> quarantine; TransientError, other
WorkbenchErrors and OSError (I/O) -> retry; anything else is a bug, returned with its
traceback. A worker that dies returns nothing: the engine reports the crash.

Test-only fault injection: the driver passes `faults` read from the environment variables
WORKBENCH_BATCH_TEST_CRASH / _TRANSIENT / _HANG (each a glob over input file names): matching
logs make the worker `os._exit`, raise a TransientError, or sleep for an hour (a hung worker).
WORKBENCH_BATCH_TEST_GATE=<dir> holds every job at a gate: the worker writes
`<dir>/<input name>.<pid>.started`, then waits until `<dir>/open` exists (so a test can act
while jobs are known to be in flight). Unset, they do nothing; nothing in production sets them.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import fnmatch
import multiprocessing
import multiprocessing.connection
import os
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
import warnings
from pathlib import Path, PurePosixPath

from workbench.batch.jobs import ErrorKind, Job, JobOutcome, sidecar_name
from workbench.batch.sources import is_s3, local_copy, stamp_of
from workbench.batch.store import file_sha256, open_store
from workbench.errors import (CheckpointError, DeterministicError, InputChangedError,
                              TransientError, WorkbenchError)

__all__ = ["init_worker", "run_job", "fault_env", "staging_dir", "CRASH_ENV", "TRANSIENT_ENV",
           "HANG_ENV", "GATE_ENV"]

CRASH_ENV = "WORKBENCH_BATCH_TEST_CRASH"
TRANSIENT_ENV = "WORKBENCH_BATCH_TEST_TRANSIENT"
HANG_ENV = "WORKBENCH_BATCH_TEST_HANG"
GATE_ENV = "WORKBENCH_BATCH_TEST_GATE"
_FAULT_ENVS = (("crash", CRASH_ENV), ("transient", TRANSIENT_ENV), ("hang", HANG_ENV),
               ("gate", GATE_ENV))
_HANG_S = 3600.0
_CRASH_EXIT_CODE = 86
_ORPHAN_EXIT_CODE = 87
_PR_SET_PDEATHSIG = 1

_STATE: dict = {}  # this process's model, device and faults (set by init_worker)


def fault_env() -> dict[str, str]:
    """The test-only fault globs from the driver's environment (empty when unset)."""
    return {k: os.environ[env] for k, env in _FAULT_ENVS if os.environ.get(env)}


def _die_with_parent() -> None:
    """End this worker as soon as the driver dies, so a driver killed with -9 leaves no orphan
    that could publish after a new driver has taken over (nor an idle one holding memory).

    A pool worker does not notice on its own: it blocks on a queue whose write end it holds
    itself. multiprocessing gives each child a sentinel of its parent (for forkserver
    children, of the driver, not of the server), readable once the driver is gone.
    """
    parent = multiprocessing.parent_process()
    if parent is not None:
        def watch() -> None:
            multiprocessing.connection.wait([parent.sentinel])
            os._exit(_ORPHAN_EXIT_CODE)

        threading.Thread(target=watch, name="workbench-orphan-watch", daemon=True).start()
    try:  # Linux, spawn children (their parent is the driver): the kernel's way too
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass


def init_worker(weights: str, device: str, threads: int, faults: dict[str, str],
                die_with_parent: bool = True, environ: dict[str, str] | None = None) -> None:
    """`environ`: the driver's environment now (a forkserver child would otherwise see the
    environment of when the server started: S3 endpoint and credentials, for one)."""
    if environ is not None:
        os.environ.clear()
        os.environ.update(environ)
    import torch

    from workbench.model import checkpoint_sha256, load_checkpoint

    if die_with_parent:
        _die_with_parent()
    torch.set_num_threads(max(1, int(threads)))
    model, _ = load_checkpoint(weights, device=device)
    _STATE.update(model=model, weights=weights, device=device, faults=dict(faults),
                  checkpoint_sha256=checkpoint_sha256(weights))


def staging_dir(out_uri: str) -> Path:
    """Where outputs are written before publication: on the output's file system if local."""
    if is_s3(out_uri):
        d = Path(tempfile.gettempdir()) / "workbench-batch-staging"
    else:
        d = Path(out_uri) / ".batch" / "staging"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _inject_faults(job: Job) -> None:
    name = PurePosixPath(job.input_uri).name
    faults = _STATE.get("faults", {})
    if "crash" in faults and fnmatch.fnmatch(name, faults["crash"]):
        os._exit(_CRASH_EXIT_CODE)
    if "transient" in faults and fnmatch.fnmatch(name, faults["transient"]):
        raise TransientError(f"injected transient fault for {name} (test hook {TRANSIENT_ENV})")
    if "gate" in faults:
        gate = Path(faults["gate"])
        (gate / f"{name}.{os.getpid()}.started").touch()
        while not (gate / "open").exists():
            time.sleep(0.02)
    if "hang" in faults and fnmatch.fnmatch(name, faults["hang"]):
        time.sleep(_HANG_S)


def run_job(job: Job) -> JobOutcome:
    host = socket.gethostname()
    t0 = time.perf_counter()
    name = job.input_uri.rsplit("/", 1)[-1]

    def one_line(message, category, filename, lineno, file=None, line=None) -> None:
        # As the CLI shows warnings, with the log it is about: a worker's output is shared.
        print(f"warning: {name}: {message}", file=sys.stderr, flush=True)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = one_line
            out = _run(job)
    except DeterministicError as e:
        return _error(job, ErrorKind.DETERMINISTIC, e, host, t0)
    except (TransientError, WorkbenchError, OSError) as e:
        return _error(job, ErrorKind.TRANSIENT, e, host, t0)
    except Exception as e:  # a bug: keep the traceback; the batch goes on
        return _error(job, ErrorKind.BUG, e, host, t0, tb=traceback.format_exc())
    out.host, out.seconds = host, time.perf_counter() - t0
    return out


def _error(job: Job, kind: ErrorKind, e: Exception, host: str, t0: float,
           tb: str = "") -> JobOutcome:
    return JobOutcome(job.key, error_kind=kind, error_class=type(e).__name__,
                      error_message=tb or str(e), host=host, seconds=time.perf_counter() - t0)


def _run(job: Job) -> JobOutcome:
    from workbench.annotate import annotate_log

    if "model" not in _STATE:
        raise RuntimeError("run_job called in a process without init_worker")
    if _STATE["checkpoint_sha256"] != job.checkpoint_sha256:
        raise CheckpointError(f"{job.weights} changed since the batch was planned "
                              f"(sha256 {_STATE['checkpoint_sha256'][:12]}, planned "
                              f"{job.checkpoint_sha256[:12]})")
    graph = job.config.onnx_graph
    if job.graph_sha256 and (not os.path.isfile(graph) or file_sha256(graph) != job.graph_sha256):
        raise CheckpointError(f"{graph} changed since the batch was planned (planned sha256 "
                              f"{job.graph_sha256[:12]}); run the batch again to plan it afresh")
    staging = staging_dir(job.out_uri)
    if not is_s3(job.input_uri) and stamp_of(job.input_uri) != job.input_stamp:
        raise InputChangedError(f"{job.input_uri} changed since the batch was planned; "
                                f"run the batch again to plan it afresh")
    store = open_store(job.out_uri)
    tmp = staging / f"{job.key}.{os.getpid()}.mcap"
    try:
        spooled = bool(job.input_spool) and os.path.isfile(job.input_spool)
        source = contextlib.nullcontext((Path(job.input_spool), None)) if spooled \
            else local_copy(job.input_uri, staging)
        with source as (path, sha):
            _inject_faults(job)  # with the input in hand, where real annotate errors happen
            if sha is not None and sha != job.input_sha256:
                raise InputChangedError(f"{job.input_uri} changed since the batch was planned "
                                        f"(sha256 {sha[:12]}, planned {job.input_sha256[:12]})")
            config = dataclasses.replace(job.config, device=_STATE["device"])
            summary = annotate_log(path, tmp, config=config, weights=_STATE["weights"],
                                   overwrite=True, model=_STATE["model"])
        out_sha = file_sha256(tmp)
        out_stamp = store.publish(tmp, job.output_name)
    finally:
        tmp.unlink(missing_ok=True)
    sidecar = {
        "key": job.key, "input_uri": job.input_uri, "input_sha256": job.input_sha256,
        "output_name": job.output_name, "output_sha256": out_sha,
        "checkpoint_sha256": job.checkpoint_sha256, "tool_version": job.tool_version,
        "sweeps": summary.sweeps, "seconds": summary.seconds, "host": socket.gethostname(),
        "finished_at": time.time(), "health_ok": summary.health_ok,
        "pose_health": summary.pose_health,
    }
    store.write_json(sidecar_name(job.output_name), sidecar)  # after the output: see store.py
    return JobOutcome(job.key, output_uri=store.uri(job.output_name), output_sha256=out_sha,
                      output_stamp=out_stamp, sweeps=summary.sweeps,
                      summary={"health_ok": summary.health_ok, "health": summary.health,
                               "tracks": summary.tracks, "resets": summary.resets,
                               "skipped": summary.skipped, "pose_health": summary.pose_health})
