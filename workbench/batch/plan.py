"""Planning a batch: from sources to jobs, each with what to do about it.

Per log: its sha256 (cached in the ledger by uri + stamp, else hashed on a few threads), its
job key and output name. Then per job, in order:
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
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from workbench import __version__
from workbench.annotate import AnnotateConfig
from workbench.batch.jobs import Job, Status, job_key, output_name, sidecar_name
from workbench.batch.ledger import Ledger
from workbench.batch.sources import LogRef, sha256_of
from workbench.batch.store import OutputStore

__all__ = ["Action", "PlannedJob", "digest_inputs", "plan_jobs", "resolve_weights"]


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
    from workbench.model import checkpoint_sha256, default_weights_path, load_checkpoint
    from workbench.model.checkpoint import load_default_model

    if weights is None:
        load_default_model()  # CheckpointError saying what to do when not installed
        path = default_weights_path()
    else:
        path = Path(weights)
        load_checkpoint(path)
    return str(path.resolve()), checkpoint_sha256(path)


def digest_inputs(refs: list[LogRef], ledger: Ledger | None, *, threads: int = 4,
                  cache: bool = True) -> dict[str, str]:
    """uri -> sha256, from the ledger's cache where the stamp is unchanged."""
    out: dict[str, str] = {}
    todo = []
    for r in refs:
        hit = ledger.cached_digest(r.uri, r.stamp) if ledger is not None else None
        if hit:
            out[r.uri] = hit
        else:
            todo.append(r)
    # hashlib releases the GIL on large blocks: threads overlap reading and hashing
    with ThreadPoolExecutor(max(1, threads)) as ex:
        for r, sha in zip(todo, ex.map(lambda r: sha256_of(r.uri), todo)):
            out[r.uri] = sha
            if ledger is not None and cache:
                ledger.cache_digest(r.uri, r.stamp, sha)
    return out


def plan_jobs(refs: list[LogRef], *, store: OutputStore, ledger: Ledger | None,
              weights: str, checkpoint_sha256: str, config: AnnotateConfig,
              force: bool = False, retry_failed: bool = False, write: bool = True,
              digest_threads: int = 4) -> list[PlannedJob]:
    digests = digest_inputs(refs, ledger, threads=digest_threads, cache=write)
    listing = store.listing()
    planned: list[PlannedJob] = []
    seen: set[str] = set()
    for r in refs:
        key = job_key(digests[r.uri], checkpoint_sha256, config, __version__)
        if key in seen:  # the same bytes under another name: one output serves both
            continue
        seen.add(key)
        name = output_name(r.uri, key)
        job = Job(key=key, input_uri=r.uri, input_sha256=digests[r.uri], input_stamp=r.stamp,
                  output_name=name, out_uri=store.uri_root, weights=weights,
                  checkpoint_sha256=checkpoint_sha256, config=config, tool_version=__version__)
        row = ledger.get(key) if ledger is not None else None
        previous = row["status"] if row is not None else ""
        planned.append(PlannedJob(job, _decide(job, row, store, listing, ledger, force,
                                               retry_failed, write), previous))
    return planned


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
