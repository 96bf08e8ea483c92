"""`run_batch`: plan, dispatch to an engine, apply the retry policy, record, report.

The driver is the only writer of the ledger. Retry policy per outcome:
- done: recorded done (the worker has already published output and sidecar).
- DeterministicError: quarantined, never retried.
- TransientError / I/O: retried after `backoff_s * 2**(attempt-1)` (capped at
  `backoff_max_s`) until `max_attempts` attempts, then failed.
- a worker crash: retried until `max_crashes` crashes, then quarantined.
- past `job_timeout_s`: the engine kills and replaces the worker; the job is retried with the
  transient backoff until `max_attempts` attempts, then quarantined (error kind "timeout":
  a log that hangs every time is as stuck as a deterministic error).
- a bug (any other exception): failed with its traceback; the batch goes on, and the
  report and exit status say so loudly.

Jobs are dispatched as they are planned (`PlanStream`): the workers start on the first logs
while the digests of later ones are still being computed. An input that cannot be read to
hash it gets no job; the report lists it under `unreadable` and the batch is not ok.

Killed with -9 at any point, the next run finds the jobs left `running`, puts them back to
pending, and the plan skips or adopts every job whose output and sidecar are published.
"""

from __future__ import annotations

import enum
import heapq
import json
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

from workbench.annotate import AnnotateConfig
from workbench.batch.jobs import ErrorKind, Job, JobOutcome, Status
from workbench.batch.ledger import LEDGER_NAME, Ledger, pose_health_of
from workbench.batch.plan import (Action, PlannedJob, PlanStream, resolve_graph,
                                  resolve_weights)
from workbench.batch.sources import is_s3, resolve_sources
from workbench.batch.spool import Spool
from workbench.batch.store import default_state_dir, open_store
from workbench.batch.worker import fault_env
from workbench.errors import ConfigError

__all__ = ["EngineKind", "BatchConfig", "BatchProgress", "BatchReport", "run_batch"]


class EngineKind(str, enum.Enum):
    LOCAL = "local"
    RAY = "ray"


@dataclass(frozen=True)
class BatchConfig:
    out: str  # output folder: a local path or s3://bucket/prefix
    workers: int | None = None  # local: the cores; ray: one actor per GPU or CPU
    engine: EngineKind = EngineKind.LOCAL
    address: str | None = None  # ray: None starts a local cluster, "auto", "ray://host:port"
    weights: str | None = None
    annotate: AnnotateConfig = AnnotateConfig()
    retry_failed: bool = False
    force: bool = False
    dry_run: bool = False
    max_attempts: int = 3  # transient errors
    max_crashes: int = 2
    backoff_s: float = 1.0
    backoff_max_s: float = 60.0
    state_dir: str | None = None  # ledger, lock, report (default: <out>/.batch or a cache)
    digest_threads: int = 4
    # Wall time one attempt may take on a worker before it is killed. None: no limit, since
    # a log takes anything from seconds (100 MB on a GPU) to hours (5 GB on a CPU).
    job_timeout_s: float | None = None


@dataclass
class BatchProgress:
    total: int
    done: int = 0
    failed: int = 0  # failed + quarantined
    running: int = 0
    skipped: int = 0  # already done before this run
    sweeps: int = 0
    elapsed_s: float = 0.0
    finished_this_run: int = 0

    @property
    def pending(self) -> int:
        return self.total - self.done - self.failed - self.running

    @property
    def sweeps_per_s(self) -> float:
        return self.sweeps / self.elapsed_s if self.elapsed_s > 0 else 0.0

    @property
    def eta_s(self) -> float | None:
        if self.finished_this_run == 0:
            return None
        rate = self.finished_this_run / self.elapsed_s
        return (self.pending + self.running) / rate


@dataclass
class BatchReport:
    out: str
    engine: str
    workers: int
    dry_run: bool
    started_at: float
    seconds: float = 0.0
    total: int = 0
    counts: dict[str, int] = field(default_factory=dict)  # status -> logs of this batch
    actions: dict[str, int] = field(default_factory=dict)  # plan action -> logs
    ran: int = 0  # attempts started this run
    engine_start_s: float = 0.0  # starting the workers and loading their models (one-off)
    sweeps: int = 0  # annotated this run
    jobs: list[dict] = field(default_factory=list)
    duplicates: int = 0  # inputs with the same bytes as an earlier one (one output serves both)
    unreadable: list[dict] = field(default_factory=list)  # {"input", "error"}: no job, not ok
    report_path: str = ""

    @property
    def sweeps_per_s(self) -> float:
        return self.sweeps / self.seconds if self.seconds > 0 else 0.0

    @property
    def ok(self) -> bool:
        return (all(j["status"] == Status.DONE.value for j in self.jobs) or self.dry_run) \
            and not self.unreadable

    def to_json(self) -> str:
        return json.dumps({**asdict(self), "sweeps_per_s": self.sweeps_per_s, "ok": self.ok},
                          indent=2)


def _make_engine(cfg: BatchConfig, weights: str, faults: dict[str, str]):
    if cfg.engine is EngineKind.RAY:
        from workbench.batch.ray_engine import RayEngine

        return RayEngine(cfg.workers, weights=weights, device=cfg.annotate.device, faults=faults,
                         address=cfg.address, job_timeout_s=cfg.job_timeout_s)
    from workbench.batch.local import LocalEngine, cpu_count

    return LocalEngine(cfg.workers or cpu_count(), weights=weights, device=cfg.annotate.device,
                       faults=faults, job_timeout_s=cfg.job_timeout_s)


def _clean_staging(out: str, state: Path) -> None:
    """Leftovers of killed workers and drivers (ours: the lock is held, so none is alive)."""
    shutil.rmtree(state / "spool", ignore_errors=True)
    if is_s3(out):
        return
    shutil.rmtree(Path(out) / ".batch" / "staging", ignore_errors=True)
    for tmp in Path(out).glob(".*.tmp"):
        tmp.unlink(missing_ok=True)


def run_batch(srcs: Sequence[str], config: BatchConfig,
              progress: Callable[[BatchProgress], None] | None = None) -> BatchReport:
    """Annotate every log of `srcs` into `config.out`; see the module docstring."""
    if config.max_attempts < 1 or config.max_crashes < 1:
        raise ConfigError(f"max_attempts and max_crashes must be >= 1, got "
                          f"{config.max_attempts} and {config.max_crashes}")
    if config.workers is not None and config.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {config.workers}")
    if config.job_timeout_s is not None and not config.job_timeout_s > 0:
        raise ConfigError(f"--job-timeout must be > 0 seconds, got {config.job_timeout_s}")
    t0 = time.time()
    state = Path(config.state_dir) if config.state_dir else default_state_dir(config.out)
    refs = resolve_sources(list(srcs), exclude=config.out)
    weights, ckpt_sha = resolve_weights(config.weights)
    graph_sha = resolve_graph(config.annotate)
    store = open_store(config.out, create=not config.dry_run)  # a dry run writes nothing
    if config.dry_run:
        ledger = (Ledger(state, lock=False, create=False)
                  if (state / LEDGER_NAME).exists() else None)
    else:
        ledger = Ledger(state)
    try:
        if not config.dry_run:
            ledger.requeue_interrupted()
            _clean_staging(config.out, state)
        stream = PlanStream(refs, store=store, ledger=ledger, weights=weights,
                            checkpoint_sha256=ckpt_sha, config=config.annotate,
                            force=config.force, retry_failed=config.retry_failed,
                            write=not config.dry_run, threads=config.digest_threads,
                            spool=_spool(config, state, refs), graph_sha256=graph_sha)
        report = BatchReport(out=store.uri_root, engine=config.engine.value,
                             workers=config.workers or 0, dry_run=config.dry_run,
                             started_at=t0, total=len(refs))
        try:
            if config.dry_run:
                plan = list(stream)
            else:
                plan = _dispatch(stream, config, ledger, weights, report, progress)
        finally:
            stream.close()
        report.total, report.duplicates = len(plan), stream.duplicates
        report.unreadable = [{"input": u.input_uri, "error": u.error} for u in stream.unreadable]
        for p in plan:
            report.actions[p.action.value] = report.actions.get(p.action.value, 0) + 1
        if config.dry_run:
            report.jobs = [{"input": p.job.input_uri, "key": p.job.key[:12],
                            "output": p.job.output_name, "action": p.action.value,
                            "status": p.previous or Status.PENDING.value} for p in plan]
        else:
            report.jobs = _job_rows(ledger, [p.job.key for p in plan])
            for j in report.jobs:
                report.counts[j["status"]] = report.counts.get(j["status"], 0) + 1
        report.seconds = time.time() - t0
        if not config.dry_run:
            path = state / "report.json"
            path.write_text(report.to_json())
            report.report_path = str(path)
        return report
    finally:
        if ledger is not None:
            ledger.close()


def _spool(cfg: BatchConfig, state: Path, refs) -> Spool | None:
    """The local engine's workers share this disk: S3 inputs hashed by the planner are kept
    for them (read once on a first run). Ray's may be on other hosts: they download."""
    if cfg.dry_run or cfg.engine is not EngineKind.LOCAL or not any(is_s3(r.uri) for r in refs):
        return None
    from workbench.batch.local import cpu_count

    return Spool(state / "spool", slots=(cfg.workers or cpu_count()) + 1)


def _job_rows(ledger: Ledger, keys: list[str]) -> list[dict]:
    rows = []
    for k in keys:
        r = ledger.get(k)
        rows.append({"input": r["input_uri"], "key": k[:12], "status": r["status"],
                     "attempts": r["attempts"], "crashes": r["crashes"],
                     "error_kind": r["error_kind"], "error_class": r["error_class"],
                     "error": r["error_message"], "output": r["output_uri"],
                     "output_sha256": r["output_sha256"], "sweeps": r["sweeps"],
                     "seconds": r["seconds"], "host": r["host"],
                     "pose_health": pose_health_of(r)})
    return rows


def _dispatch(stream: PlanStream, cfg: BatchConfig, ledger: Ledger, weights: str,
              report: BatchReport, progress) -> list[PlannedJob]:
    """Runs the jobs of `stream` as they are planned; returns the whole plan."""
    plan: list[PlannedJob] = []
    prog = BatchProgress(total=len(stream.refs))
    queue: list[tuple[float, int, Job]] = []  # (not before, order, job)
    engine = None
    t_start = time.monotonic()

    def start_engine():
        t = time.monotonic()
        e = _make_engine(cfg, weights, fault_env())
        report.workers = e.workers
        report.engine_start_s = time.monotonic() - t
        return e

    try:
        if stream.hashing:  # inputs new to the ledger: they will run, so start the workers
            engine = start_engine()  # (processes up, models loaded) while they are hashed
        while True:
            for p in stream.poll(timeout=0 if queue or engine is not None and engine.in_flight()
                                 else 0.5):
                plan.append(p)
                if p.action in (Action.SKIP_DONE, Action.ADOPT):
                    prog.done += 1
                    prog.skipped += 1
                elif p.action is Action.SKIP_FAILED:
                    prog.failed += 1
                else:
                    ledger.upsert_pending(p.job)
                    if p.previous in (Status.DONE.value, Status.FAILED.value,
                                      Status.QUARANTINED.value):
                        ledger.reset_attempts(p.job.key)  # a new run of it; an interrupted one goes on
                    heapq.heappush(queue, (0.0, len(plan), p.job))
            prog.total = len(stream.refs) - stream.duplicates - len(stream.unreadable)
            if not queue and (engine is None or not engine.in_flight()):
                if not stream.remaining:
                    break
                if progress:
                    progress(prog)
                continue  # only digests are left to wait for (the poll above waited)
            if engine is None:  # the first job to run: start the workers (model loads)
                engine = start_engine()
            now = time.monotonic()
            while queue and queue[0][0] <= now and engine.free_slots() > 0:
                _, _, job = heapq.heappop(queue)
                ledger.mark_running(job.key)
                engine.submit(replace(job, attempt=ledger.get(job.key)["attempts"]))
                report.ran += 1
                prog.running += 1
            # every slot busy: the poll returns as soon as one is free, so no need to spin;
            # while inputs are still being hashed, come back soon to plan them
            wait = (0.5 if not queue or engine.free_slots() == 0
                    else max(0.01, min(0.5, queue[0][0] - now)))
            if stream.remaining:
                wait = min(wait, 0.1)
            if not engine.in_flight():
                time.sleep(wait)  # only backed-off retries (or digests) are left
            for job, outcome in engine.poll(wait):
                prog.running -= 1
                retry_at = _record(job, outcome, cfg, ledger, prog)
                if retry_at is not None:
                    if stream.spool is not None and job.input_spool and \
                            retry_at > time.monotonic():  # no slot held through a backoff
                        stream.spool.release(job.input_spool)
                        job = replace(job, input_spool="")  # it downloads the input itself
                    heapq.heappush(queue, (retry_at, len(stream.refs) + report.ran, job))
                else:
                    prog.finished_this_run += 1
                    if stream.spool is not None:  # over: its download's slot is free
                        stream.spool.release(job.input_spool)
                if outcome.ok:
                    report.sweeps += outcome.sweeps
            prog.elapsed_s = time.monotonic() - t_start
            if progress:
                progress(prog)
    finally:
        if engine is not None:
            engine.close()
    prog.elapsed_s = time.monotonic() - t_start
    if progress:
        progress(prog)
    return plan


def _record(job: Job, o: JobOutcome, cfg: BatchConfig, ledger: Ledger,
            prog: BatchProgress) -> float | None:
    """Writes the outcome to the ledger; returns when to retry, or None when final."""
    if o.ok:
        ledger.mark_done(o)
        prog.done += 1
        prog.sweeps += o.sweeps
        return None
    row = ledger.get(job.key)
    if o.error_kind is ErrorKind.CRASH:
        crashes = int(o.summary.get("crashes", 1))
        final = row["crashes"] + crashes >= cfg.max_crashes
        ledger.mark_error(o, Status.QUARANTINED if final else Status.PENDING, crashes=crashes)
        if not final:
            return time.monotonic()
    elif (o.error_kind in (ErrorKind.TRANSIENT, ErrorKind.TIMEOUT)
          and row["attempts"] < cfg.max_attempts):
        ledger.mark_error(o, Status.PENDING)
        delay = min(cfg.backoff_max_s, cfg.backoff_s * 2 ** (row["attempts"] - 1))
        return time.monotonic() + delay
    else:
        status = (Status.QUARANTINED
                  if o.error_kind in (ErrorKind.DETERMINISTIC, ErrorKind.TIMEOUT)
                  else Status.FAILED)
        ledger.mark_error(o, status)
    prog.failed += 1
    return None
