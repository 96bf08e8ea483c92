"""The local engine: N worker processes on this machine, each with its own model.

Each slot is one process from the "forkserver" context (Linux; "spawn" elsewhere) whose
server has already imported torch and the pipeline, so a new worker costs a fork, not an
import. A worker loads the model once, runs torch on `cores // N` threads (N workers do not
oversubscribe the cores), then serves one job at a time over its own pipe.

One process per slot, not a `ProcessPoolExecutor`: there, one dead worker breaks the whole
pool and every job in flight fails with it. Here a worker that dies is blamed for the one job
it had, a job past its deadline (`job_timeout_s`) is ended by killing its worker, and in both
cases only that slot is restarted while the other slots' jobs go on.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import multiprocessing.connection
import os
import time
from collections import deque
from dataclasses import dataclass

from workbench.batch.jobs import ErrorKind, Job, JobOutcome
from workbench.batch.worker import init_worker, run_job
from workbench.errors import WorkerStartError

__all__ = ["LocalEngine", "cpu_count", "crash_outcome", "timeout_outcome"]

_PRELOAD = ["workbench.batch.worker", "workbench.annotate", "workbench.model"]
_STOP_WAIT_S = 10.0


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


def timeout_outcome(job: Job, timeout_s: float, where: str) -> JobOutcome:
    return JobOutcome(job.key, error_kind=ErrorKind.TIMEOUT, error_class="JobTimeout",
                      error_message=f"not finished after the job timeout of {timeout_s:g} s; "
                                    f"{where} was killed and replaced",
                      seconds=timeout_s)


def _serve(conn, initargs: tuple) -> None:
    """Worker process: load the model, say so (its pid), then one job per message until the
    driver closes the pipe. An exception while loading ends the process before the ready
    message: the driver sees a worker that cannot start."""
    init_worker(*initargs)
    conn.send(os.getpid())
    while True:
        try:
            job = conn.recv()
        except EOFError:  # the driver closed its end: done
            return
        conn.send(run_job(job))


@dataclass
class _Slot:
    proc: mp.process.BaseProcess
    conn: multiprocessing.connection.Connection
    ready: bool = False  # the model is loaded
    job: Job | None = None
    deadline: float = math.inf  # monotonic time when the job is past its timeout


class LocalEngine:
    """`submit` up to `free_slots()` jobs, then `poll` for (job, outcome) pairs."""

    name = "local"

    def __init__(self, workers: int, *, weights: str, device: str = "cpu",
                 faults: dict[str, str] | None = None,
                 job_timeout_s: float | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self.job_timeout_s = job_timeout_s
        self._ctx = _context()
        # os.environ now: a forkserver child would otherwise see the environment of when the
        # server started (the S3 endpoint and credentials, for one)
        self._initargs = (weights, device, max(1, cpu_count() // workers), faults or {}, True,
                          dict(os.environ))
        self._queue: deque[Job] = deque()  # accepted, waiting for a ready slot
        self._ready: list[tuple[Job, JobOutcome]] = []
        self._slots: list[_Slot] = []
        try:  # start now, all of them: a pool that cannot start stops the batch here
            self._slots = [self._start() for _ in range(workers)]
            while not all(s.ready for s in self._slots):
                self._wait(self._slots, math.inf)
                for s in self._slots:
                    self._receive(s)
        except BaseException:
            self.close()
            raise

    def _start(self) -> _Slot:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_serve, args=(child, self._initargs),
                                 name="workbench-batch-worker")
        proc.start()
        child.close()  # the worker holds the only other end: its death is EOF here
        return _Slot(proc, parent)

    def free_slots(self) -> int:
        busy = sum(s.job is not None for s in self._slots)
        return self.workers - busy - len(self._queue)

    def in_flight(self) -> int:
        return len(self._queue) + sum(s.job is not None for s in self._slots) + len(self._ready)

    def submit(self, job: Job) -> None:
        assert self.free_slots() > 0
        self._queue.append(job)
        self._pump()

    def _pump(self) -> None:
        for s in self._slots:
            if not self._queue:
                return
            if s.ready and s.job is None:
                job = self._queue.popleft()
                try:
                    s.conn.send(job)
                except OSError:  # died while idle: the job never reached it
                    self._queue.appendleft(job)
                    continue  # the next poll finds the dead process and restarts the slot
                s.job = job
                s.deadline = (time.monotonic() + self.job_timeout_s
                              if self.job_timeout_s else math.inf)

    @staticmethod
    def _wait(slots: list[_Slot], timeout: float) -> None:
        things = [s.conn for s in slots] + [s.proc.sentinel for s in slots]
        multiprocessing.connection.wait(things, None if math.isinf(timeout) else timeout)

    def _receive(self, s: _Slot) -> None:
        """Takes what the worker has sent; a worker that died is dealt with by the caller."""
        try:
            while s.conn.poll():
                msg = s.conn.recv()
                if not s.ready:
                    s.ready = True  # msg is its pid
                elif s.job is not None:
                    self._ready.append((s.job, msg))
                    s.job, s.deadline = None, math.inf
        except (EOFError, OSError):
            pass
        if s.proc.exitcode is not None and not s.ready:
            raise WorkerStartError(
                f"a batch worker process died while starting (exit code {s.proc.exitcode}: "
                f"loading the model, or importing the caller's main module: a script that calls "
                f"run_batch needs an `if __name__ == '__main__':` guard)")

    def _replace(self, i: int) -> None:
        self._stop(self._slots[i], kill=True)
        self._slots[i] = self._start()

    def poll(self, timeout: float) -> list[tuple[Job, JobOutcome]]:
        self._pump()
        active = [s for s in self._slots if s.job is not None or not s.ready]
        if active and not self._ready:
            deadline = min(s.deadline for s in self._slots)
            self._wait(active, max(0.0, min(timeout, deadline - time.monotonic())))
        now = time.monotonic()
        for i, s in enumerate(self._slots):
            self._receive(s)
            if s.proc.exitcode is not None:
                if s.job is not None:
                    self._ready.append((s.job, crash_outcome(
                        s.job, f"the worker process died (exit code {s.proc.exitcode}: "
                               f"segfault, OOM kill or exit) while annotating this log")))
                self._replace(i)
            elif s.job is not None and now >= s.deadline:
                self._ready.append((s.job, timeout_outcome(s.job, self.job_timeout_s,
                                                           f"worker process {s.proc.pid}")))
                self._replace(i)
        results, self._ready = self._ready, []
        self._pump()
        return results

    @staticmethod
    def _stop(s: _Slot, kill: bool) -> None:
        if kill and s.proc.exitcode is None:
            s.proc.kill()
        s.conn.close()  # an idle worker reads EOF and returns
        s.proc.join(_STOP_WAIT_S)
        if s.proc.exitcode is None:
            s.proc.kill()
            s.proc.join()

    def close(self) -> None:
        for s in self._slots:
            self._stop(s, kill=s.job is not None or not s.ready)
        self._slots = []
