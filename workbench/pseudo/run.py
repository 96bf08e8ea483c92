"""`pseudo_label(srcs, out)`: pseudo-label many logs into `out`, resumably, as `batch` annotates.

The batch engine's pieces are reused where they fit: `batch.sources` resolves the inputs
(files, folders, globs, list files), `batch.ledger.Ledger` records every job in
`<out>/.batch/ledger.sqlite` (so `workbench batch-status OUT` reads it too), and
`batch.store.LocalStore` publishes each output atomically, then its done-sidecar
(`<output>.done.json`). The per-log work is `pseudo_label_log`, not annotate, so the engines of
`batch` (which load a network into each worker) are not used: logs run in this process, or in
`workers` child processes that die with it.

A job's key is sha256 over (input sha256, the config's JSON, the tool version, "pseudo-label"),
its output `<stem>.<key12>.pseudo.mcap`. A rerun skips every job whose ledger row is done and
whose output and sidecar are there, adopts an output whose sidecar was published by a run
killed before it recorded it, and redoes only the rest. Killed with -9 at any point, nothing
done is redone and nothing published is lost: a job becomes done only after its output and
sidecar are published, and the temp files of a killed run are removed by the next.

Errors of one log (`WorkbenchError`, `OSError`) are recorded with the log's name and the others
go on: deterministic ones (no LiDAR, a truncated log, poses that cannot be refined) are
quarantined and not retried unless `retry_failed`; others fail, and so do bugs (any other
exception, with its traceback).
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import multiprocessing
import os
import shutil
import socket
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Callable, Sequence

from workbench.errors import ConfigError, DeterministicError, WorkbenchError
from workbench.pseudo.labeller import PseudoLabelConfig, pseudo_label_log

__all__ = ["PseudoReport", "pseudo_label", "OUTPUT_SUFFIX"]

OUTPUT_SUFFIX = ".pseudo.mcap"
_KIND = "pseudo-label"


@dataclass
class PseudoReport:
    out: str
    seconds: float = 0.0
    jobs: list[dict] = field(default_factory=list)  # input, status, action, output, sweeps, ...
    unreadable: list[dict] = field(default_factory=list)

    def count(self, key: str, value: str) -> int:
        return sum(1 for j in self.jobs if j[key] == value)

    @property
    def ok(self) -> bool:
        return all(j["status"] == "done" for j in self.jobs) and not self.unreadable

    def to_json(self) -> str:
        return json.dumps({"out": self.out, "seconds": self.seconds, "ok": self.ok,
                           "jobs": self.jobs, "unreadable": self.unreadable}, indent=2)


def _job_key(input_sha256: str, config: PseudoLabelConfig, version: str) -> str:
    h = hashlib.sha256()
    for part in (input_sha256, json.dumps(config.to_dict(), sort_keys=True), version, _KIND):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def _output_name(uri: str, key: str) -> str:
    stem = PurePosixPath(uri).name
    stem = stem[:-len(".mcap")] if stem.endswith(".mcap") else stem
    return f"{stem}.{key[:12]}{OUTPUT_SUFFIX}"


def pseudo_label(srcs: Sequence[str], out: str | os.PathLike,
                 config: PseudoLabelConfig = PseudoLabelConfig(), *, workers: int = 1,
                 force: bool = False, retry_failed: bool = False,
                 on_job: Callable[[dict], None] | None = None) -> PseudoReport:
    """Pseudo-label every log of `srcs` into the folder `out` (module docstring); `on_job` is
    called with each job's row as it finishes or is skipped."""
    from workbench import __version__
    from workbench.batch.jobs import ErrorKind, Job, Status, sidecar_name
    from workbench.batch.ledger import Ledger
    from workbench.batch.sources import is_s3, resolve_sources, sha256_of, stamp_of
    from workbench.batch.store import LocalStore

    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if is_s3(str(out)):
        raise ConfigError(f"pseudo-label writes to a local folder, got {out}")
    t0 = time.time()
    refs = resolve_sources([str(s) for s in srcs], exclude=str(out))
    store = LocalStore(out)
    state = store.root / ".batch"
    staging = state / "staging"
    report = PseudoReport(str(store.root))
    with Ledger(state) as ledger:
        ledger.requeue_interrupted()
        shutil.rmtree(staging, ignore_errors=True)  # a killed run's temp files (the lock is ours)
        staging.mkdir(parents=True)
        listing = store.listing()
        todo: list[tuple[Job, dict]] = []
        for ref in refs:
            try:
                stamp = stamp_of(ref.uri)
                sha = ledger.cached_digest(ref.uri, stamp)
                if sha is None:
                    sha = sha256_of(ref.uri)
                    ledger.cache_digest(ref.uri, stamp, sha)
            except OSError as e:
                report.unreadable.append({"input": ref.uri, "error": f"{ref.uri}: {e}"})
                continue
            key = _job_key(sha, config, __version__)
            name = _output_name(ref.uri, key)
            job = Job(key=key, input_uri=ref.uri, input_sha256=sha, input_stamp=stamp,
                      output_name=name, out_uri=str(store.root), weights="",
                      checkpoint_sha256="", config=None, tool_version=__version__)
            row = ledger.get(key)
            published = name in listing and sidecar_name(name) in listing
            if published and not force:
                if row is None or row["status"] != Status.DONE.value:
                    side = store.read_json(sidecar_name(name)) or {}
                    if side.get("key") == key:
                        ledger.adopt_done(side, store.uri(name), listing[name])
                        _emit(report, on_job, ledger, job, "adopted")
                        continue
                else:
                    _emit(report, on_job, ledger, job, "skipped")
                    continue
            if (row is not None and not force and not retry_failed
                    and row["status"] in (Status.QUARANTINED.value, Status.FAILED.value)):
                _emit(report, on_job, ledger, job, "skipped")
                continue
            ledger.upsert_pending(job)
            if row is not None and row["status"] != Status.PENDING.value:
                ledger.reset_attempts(key)
            todo.append((job, {"input": ref.uri}))
        run = _in_process if workers == 1 else _pool(workers)
        for job, outcome in run([j for j, _ in todo], staging, config, ledger):
            if outcome.ok:
                side = {"key": job.key, "input_uri": job.input_uri,
                        "input_sha256": job.input_sha256, "output_name": job.output_name,
                        "output_sha256": outcome.output_sha256, "tool_version": job.tool_version,
                        "sweeps": outcome.sweeps, "seconds": outcome.seconds,
                        "host": outcome.host, "finished_at": time.time(), "kind": _KIND,
                        "summary": outcome.summary}
                outcome.output_stamp = store.publish(Path(outcome.output_uri), job.output_name)
                outcome.output_uri = store.uri(job.output_name)
                store.write_json(sidecar_name(job.output_name), side)  # after the output
                ledger.mark_done(outcome)
            else:
                final = (Status.QUARANTINED if outcome.error_kind is ErrorKind.DETERMINISTIC
                         else Status.FAILED)
                ledger.mark_error(outcome, final)
            _emit(report, on_job, ledger, job, "ran")
    report.seconds = time.time() - t0
    (state / "pseudo_report.json").write_text(report.to_json())
    return report


def _emit(report: PseudoReport, on_job, ledger, job, action: str) -> None:
    r = ledger.get(job.key)
    row = {"input": job.input_uri, "key": job.key[:12], "action": action,
           "status": r["status"], "output": r["output_uri"], "sweeps": r["sweeps"],
           "seconds": round(float(r["seconds"]), 2), "error": r["error_message"]}
    report.jobs.append(row)
    if on_job is not None:
        on_job(row)


def label_job(job, staging: str, config: PseudoLabelConfig):
    """One log into a staging file; returns a `JobOutcome` (its `output_uri` the staging file
    until the driver publishes it). Errors come back as outcomes, classified."""
    from workbench.batch.jobs import ErrorKind, JobOutcome
    from workbench.batch.store import file_sha256

    host, t0 = socket.gethostname(), time.perf_counter()
    tmp = Path(staging) / f"{job.key}.{os.getpid()}{OUTPUT_SUFFIX}"
    try:
        s = pseudo_label_log(job.input_uri, tmp, config, overwrite=True,
                             input_sha256=job.input_sha256)
    except (DeterministicError, WorkbenchError, OSError) as e:
        tmp.unlink(missing_ok=True)
        kind = ErrorKind.DETERMINISTIC if isinstance(e, DeterministicError) else \
            ErrorKind.TRANSIENT
        msg = str(e) if job.input_uri in str(e) or Path(job.input_uri).name in str(e) \
            else f"{job.input_uri}: {e}"
        return JobOutcome(job.key, error_kind=kind, error_class=type(e).__name__,
                          error_message=msg, host=host, seconds=time.perf_counter() - t0)
    except Exception as e:  # a bug: recorded with its traceback, the other logs go on
        tmp.unlink(missing_ok=True)
        return JobOutcome(job.key, error_kind=ErrorKind.BUG, error_class=type(e).__name__,
                          error_message=f"{job.input_uri}: {traceback.format_exc()}",
                          host=host, seconds=time.perf_counter() - t0)
    summary = {"labelled_sweeps": s.labelled_sweeps, "boxes": s.boxes,
               "ignored_share": round(s.ignored_share, 4), "pose_health": s.pose_health}
    return JobOutcome(job.key, output_uri=str(tmp), output_sha256=file_sha256(tmp),
                      sweeps=s.sweeps, seconds=time.perf_counter() - t0, host=host,
                      summary=summary)


def _in_process(jobs, staging: Path, config: PseudoLabelConfig, ledger):
    for job in jobs:
        ledger.mark_running(job.key)
        yield job, label_job(job, str(staging), config)


def _pool(workers: int):
    def run(jobs, staging: Path, config: PseudoLabelConfig, ledger):
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx,
                                                    initializer=_die_with_parent) as pool:
            futures = {}
            for job in jobs:
                ledger.mark_running(job.key)
                futures[pool.submit(label_job, job, str(staging), config)] = job
            for f in concurrent.futures.as_completed(futures):
                yield futures[f], f.result()
    return run


def _die_with_parent() -> None:
    """A worker ends when the driver dies (Linux), so a driver killed with -9 leaves no child
    that could publish after the next driver has taken over."""
    import ctypes
    import signal

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
