"""Planning a batch: from sources to jobs, each with what to do about it.

Per log: its sha256 (cached in the ledger by uri + stamp, else hashed on a few threads; an S3
input hashed for a local engine is kept in the `Spool` for its worker), its job key and output
name. `PlanStream` hands the jobs over as their digests become known, in
the order of the sources, so that the engine starts on the first logs while later ones are
still being read (hashing a 2 GB log takes ~7 s of a core here, and an S3 object must be
downloaded for it). Then per job, in order:
- `--force`: run.
- a done ledger row whose output is there with the recorded stamp (size + mtime, or ETag),
  and its sidecar: skip.
- an output plus a sidecar naming this key whose recorded digest matches the output's:
  adopt it as done (the ledger was lost, or the driver died between publication and
  recording) and skip.
- a failed or quarantined row: skip, unless `--retry-failed`.
- otherwise run.
"""

from __future__ import annotations

import enum
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from workbench import __version__
from workbench.annotate import AnnotateConfig
from workbench.batch.jobs import Job, Status, job_key, output_name, sidecar_name
from workbench.batch.ledger import Ledger
from workbench.batch.sources import LogRef, is_s3, sha256_of
from workbench.batch.spool import Spool
from workbench.batch.store import OutputStore, file_sha256
from workbench.errors import InputError

__all__ = ["Action", "PlannedJob", "PlanStream", "Unreadable", "plan_jobs", "resolve_graph",
           "resolve_weights"]


class Action(str, enum.Enum):
    RUN = "run"
    RETRY = "retry"  # a failed/quarantined job run again (--retry-failed)
    SKIP_DONE = "skip-done"
    ADOPT = "adopt-done"  # found done from its sidecar, recorded now
    SKIP_FAILED = "skip-failed"


@dataclass(frozen=True)
class PlannedJob:
    job: Job
    action: Action
    previous: str = ""  # the ledger status before this batch


def resolve_weights(weights: str | Path | None) -> tuple[str, str]:
    """(checkpoint path, sha256); loads it once so that a bad checkpoint fails the batch
    up front, not every worker."""
    from workbench.model import checkpoint_sha256, load_checkpoint, weights_path
    from workbench.model.checkpoint import load_default_model

    path = weights_path(weights)
    if weights is None and not path.is_file():
        load_default_model()  # CheckpointError saying what to do when not installed
    load_checkpoint(path)
    return str(path.resolve()), checkpoint_sha256(path)


def resolve_graph(config: AnnotateConfig) -> str:
    """The sha256 of `config.onnx_graph` ("" without one): a missing file fails the batch up
    front, not every worker."""
    if config.onnx_graph is None:
        return ""
    path = Path(config.onnx_graph)
    if not path.is_file():
        raise InputError(f"{path}: no such ONNX graph (--onnx-graph)")
    return file_sha256(path)


@dataclass(frozen=True)
class Unreadable:
    """An input whose bytes could not be read to hash it (gone, no permission, S3 error): it
    gets no job and no ledger row; the report lists it and the batch is not ok."""
    input_uri: str
    error: str


@dataclass
class PlanStream:
    """The plan of a batch, job by job as the inputs' digests become known.

    Digests cached in the ledger are known at once; the others are hashed on `threads`
    threads. `poll(timeout)` returns the jobs planned since the last call, always in the order
    of `refs` (a job is released once every earlier input has its digest), so that the order
    of dispatch and which of two identical inputs names the output are what a whole plan gives.
    The ledger is written only by the thread that polls (the driver's).
    """

    refs: list[LogRef]
    store: OutputStore
    ledger: Ledger | None
    weights: str
    checkpoint_sha256: str
    config: AnnotateConfig
    force: bool = False
    retry_failed: bool = False
    write: bool = True
    threads: int = 4
    spool: Spool | None = None  # keeps the S3 inputs hashed here for the workers (spool.py)
    graph_sha256: str = ""  # of config.onnx_graph (`resolve_graph`)
    duplicates: int = 0  # inputs with the bytes of an earlier one: no job of their own
    unreadable: list[Unreadable] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._digests: list[str | None] = []
        self._spooled: dict[int, str] = {}  # input index -> its download in the spool
        self._next = 0  # the first input not planned yet
        self._seen: set[str] = set()
        self._futures: dict[Future, int] = {}
        self._pool = None
        try:
            self._start()
        except BaseException:  # Ctrl-C or a failed listing: no download may wait for ever
            self.close()
            raise

    def _start(self) -> None:
        self._listing = self.store.listing()
        for i, r in enumerate(self.refs):
            hit = self.ledger.cached_digest(r.uri, r.stamp) if self.ledger is not None else None
            self._digests.append(hit)
            if hit is None:
                if self._pool is None:
                    # hashlib releases the GIL on large blocks: threads overlap reading and hashing
                    self._pool = ThreadPoolExecutor(max(1, self.threads),
                                                    thread_name_prefix="batch-digest")
                if self.spool is not None and is_s3(r.uri):
                    fut = self._pool.submit(self.spool.fetch, r.uri, self.spool.ticket())
                else:
                    fut = self._pool.submit(sha256_of, r.uri)
                self._futures[fut] = i

    @property
    def hashing(self) -> int:
        """Inputs whose digests are still being computed (new to the ledger)."""
        return len(self._futures)

    @property
    def remaining(self) -> int:
        """Inputs not planned yet (hashing, or waiting for an earlier one)."""
        return len(self.refs) - self._next

    def poll(self, timeout: float = 0.0) -> list[PlannedJob]:
        """Jobs planned since the last call; waits up to `timeout` s for a digest when none is
        ready (0: never waits)."""
        if self._futures and (self._next >= len(self._digests)
                              or self._digests[self._next] is None):
            done, _ = wait(self._futures, timeout=timeout, return_when=FIRST_COMPLETED)
        else:
            done = [f for f in self._futures if f.done()]
        for f in done:
            i = self._futures.pop(f)
            r = self.refs[i]
            try:
                sha = f.result()
            except OSError as e:  # the job cannot exist without its digest: report, go on
                self.unreadable.append(Unreadable(r.uri, f"{type(e).__name__}: {e}"))
                self._digests[i] = ""
                continue
            if isinstance(sha, tuple):  # (sha256, spooled download); a str when not spooled
                sha, self._spooled[i] = sha
            self._digests[i] = sha
            if self.ledger is not None and self.write:
                self.ledger.cache_digest(r.uri, r.stamp, sha)
        out = []
        while self._next < len(self._digests) and self._digests[self._next] is not None:
            r, sha = self.refs[self._next], self._digests[self._next]
            spooled = self._spooled.pop(self._next, "")
            self._next += 1
            if sha:
                job = self._plan(r, sha, spooled)
                if job is not None:
                    out.append(job)
                if spooled and (job is None or job.action not in (Action.RUN, Action.RETRY)):
                    self.spool.release(spooled)  # no run needs it
        if not self._futures and self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        return out

    def close(self) -> None:
        """Stops hashing inputs not started yet (a batch that ends early) and empties the
        spool."""
        if self._pool is not None:  # no queued hash starts; then wake or stop the downloads
            self._pool.shutdown(wait=False, cancel_futures=True)
        if self.spool is not None:
            self.spool.close()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
            self._futures.clear()
        if self.spool is not None:  # its threads are done: nothing writes into it any more
            self.spool.remove()

    def __iter__(self):
        """Every job, waiting for the digests (a dry run, or a caller that needs the whole plan)."""
        try:
            while self.remaining:
                yield from self.poll(timeout=None)
        finally:
            self.close()

    def _plan(self, r: LogRef, sha: str, spooled: str = "") -> PlannedJob | None:
        key = job_key(sha, self.checkpoint_sha256, self.config, __version__, self.graph_sha256)
        if key in self._seen:  # the same bytes under another name: one output serves both
            self.duplicates += 1
            return None
        self._seen.add(key)
        name = output_name(r.uri, key)
        job = Job(key=key, input_uri=r.uri, input_sha256=sha, input_stamp=r.stamp,
                  output_name=name, out_uri=self.store.uri_root, weights=self.weights,
                  checkpoint_sha256=self.checkpoint_sha256, config=self.config,
                  tool_version=__version__, input_spool=spooled,
                  graph_sha256=self.graph_sha256)
        row = self.ledger.get(key) if self.ledger is not None else None
        previous = row["status"] if row is not None else ""
        return PlannedJob(job, _decide(job, row, self.store, self._listing, self.ledger,
                                       self.force, self.retry_failed, self.write), previous)


def plan_jobs(refs: list[LogRef], *, store: OutputStore, ledger: Ledger | None,
              weights: str, checkpoint_sha256: str, config: AnnotateConfig,
              force: bool = False, retry_failed: bool = False, write: bool = True,
              digest_threads: int = 4) -> list[PlannedJob]:
    """The whole plan at once (every digest first): `list(PlanStream(...))`."""
    return list(PlanStream(refs, store=store, ledger=ledger, weights=weights,
                           checkpoint_sha256=checkpoint_sha256, config=config, force=force,
                           retry_failed=retry_failed, write=write, threads=digest_threads))


def _decide(job: Job, row, store: OutputStore, listing: dict[str, str], ledger: Ledger | None,
            force: bool, retry_failed: bool, write: bool) -> Action:
    if force:
        return Action.RUN
    name, side = job.output_name, sidecar_name(job.output_name)
    have_output = name in listing and side in listing
    if (row is not None and row["status"] == Status.DONE.value and have_output
            and listing[name] == row["output_stamp"]):
        return Action.SKIP_DONE
    if have_output:
        sidecar = store.read_json(side)
        if (sidecar is not None and sidecar.get("key") == job.key
                and store.sha256(name) == sidecar.get("output_sha256")):
            if write and ledger is not None:
                ledger.adopt_done(sidecar, store.uri(name), listing[name])
            return Action.ADOPT
    if row is not None and row["status"] in (Status.FAILED.value, Status.QUARANTINED.value):
        return Action.RETRY if retry_failed else Action.SKIP_FAILED
    return Action.RUN
