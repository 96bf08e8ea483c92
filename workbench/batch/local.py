"""The local engine: N worker processes on this machine, each with its own model.

Workers come from a `ProcessPoolExecutor` on the "forkserver" context (Linux; "spawn"
elsewhere) whose server has already imported torch and the pipeline, so a new worker costs a
fork, not an import. Each worker loads the model once (the pool's initializer) and runs torch
on `cores // N` threads, so N workers do not oversubscribe the cores.

A worker that dies breaks the whole pool (`BrokenProcessPool`): every job in flight fails
with it, and only one of them is to blame. A lone job in flight is blamed directly; several
become suspects, and each suspect is then run alone in a one-worker pool, where a crash is
its own. The driver only ever sees crashes that belong to the job reported.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections import deque
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from workbench.batch.jobs import ErrorKind, Job, JobOutcome
from workbench.batch.worker import init_worker, run_job
from workbench.errors import WorkerStartError

__all__ = ["LocalEngine", "cpu_count"]

_PRELOAD = ["workbench.batch.worker", "workbench.annotate", "workbench.model"]


def _ping() -> int:
    return os.getpid()


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _context():
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        return ctx
    return mp.get_context("spawn")


def crash_outcome(job: Job, detail: str, crashes: int = 1) -> JobOutcome:
    return JobOutcome(job.key, error_kind=ErrorKind.CRASH, error_class="WorkerCrash",
                      error_message=detail, summary={"crashes": crashes})


class LocalEngine:
    """`submit` up to `free_slots()` jobs, then `poll` for (job, outcome) pairs."""

    name = "local"

    def __init__(self, workers: int, *, weights: str, device: str = "cpu",
                 faults: dict[str, str] | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self._init = (weights, device, faults or {})
        self._ctx = _context()
        self._pool: ProcessPoolExecutor | None = None
        self._pool_size = 0
        self._queue: deque[Job] = deque()  # accepted, not yet in the pool
        self._inflight: dict[Future, Job] = {}
        self._suspects: deque[Job] = deque()  # to be run alone after a pool broke
        self._ready: list[tuple[Job, JobOutcome]] = []
        self._ensure_pool(workers)  # start now: a pool that cannot start stops the batch here

    def _ensure_pool(self, size: int) -> ProcessPoolExecutor:
        if self._pool is not None and self._pool_size != size:
            assert not self._inflight
            self._pool.shutdown(wait=True)
            self._pool = None
        if self._pool is None:
            weights, device, faults = self._init
            threads = max(1, cpu_count() // size)
            self._pool = ProcessPoolExecutor(size, mp_context=self._ctx, initializer=init_worker,
                                             initargs=(weights, device, threads, faults,
                                                       True, dict(os.environ)))
            self._pool_size = size
            try:  # a pool that cannot start is not any log's fault: stop the batch
                self._pool.submit(_ping).result()
            except BrokenProcessPool:
                self._pool = None
                raise WorkerStartError(
                    "batch worker processes die while starting (loading the model or importing "
                    "the caller's main module: a script that calls run_batch needs an "
                    "`if __name__ == '__main__':` guard)") from None
        return self._pool

    def free_slots(self) -> int:
        if self._suspects or (self._inflight and self._pool_size != self.workers):
            return 0  # isolating crash suspects: nothing new meanwhile
        return self.workers - len(self._inflight) - len(self._queue)

    def in_flight(self) -> int:
        return len(self._queue) + len(self._inflight) + len(self._suspects) + len(self._ready)

    def submit(self, job: Job) -> None:
        assert self.free_slots() > 0
        self._queue.append(job)
        self._pump()

    def _pump(self) -> None:
        """Moves work into the pool: a lone suspect first, else the queue."""
        while True:
            if self._suspects:
                if self._inflight:
                    return
                source, size = self._suspects, 1
            elif self._queue and len(self._inflight) < self.workers:
                if self._inflight and self._pool_size != self.workers:
                    return
                source, size = self._queue, self.workers
            else:
                return
            try:
                fut = self._ensure_pool(size).submit(run_job, source[0])
            except BrokenProcessPool:  # broke since the last poll: its jobs are suspects
                self._on_broken()
                continue
            self._inflight[fut] = source.popleft()

    def _on_broken(self) -> None:
        crashed = list(self._inflight.values())
        self._inflight.clear()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None
        if len(crashed) == 1:
            self._ready.append((crashed[0], crash_outcome(
                crashed[0], "the worker process died (segfault, OOM kill or exit) while "
                            "annotating this log")))
        else:
            self._suspects.extend(crashed)

    def poll(self, timeout: float) -> list[tuple[Job, JobOutcome]]:
        self._pump()
        if self._inflight and not self._ready:
            done, _ = wait(list(self._inflight), timeout=timeout, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                try:
                    self._ready.append((self._inflight[fut], fut.result()))
                    del self._inflight[fut]
                except BrokenProcessPool:
                    broken = True  # this one stays in flight: blamed with the others
            if broken:
                self._on_broken()
        results, self._ready = self._ready, []
        self._pump()
        return results

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
