"""One background thread that runs jobs in submission order: the MCAP writer's `background`
mode (chunk assembly, compression, CRC and the write, off the caller's thread) and annotate's
write-behind stage (`workbench.annotate._write_behind.WriteBehind` is this class)."""

from __future__ import annotations

import queue
import threading
from typing import Callable

__all__ = ["JobThread"]

_STOP = None


class JobThread:
    """`submit(fn, *args)` runs `fn(*args)` in a daemon thread, in submission order, at most
    `depth` jobs waiting (memory stays bounded).

    A job's exception is re-raised in the caller at its next `submit`, `drain` or `close`; later
    jobs are then dropped. `drain()` waits for every queued job; `close()` waits too and stops
    the thread; `close(abort=True)` drops the queued jobs and raises nothing. With
    `enabled=False` jobs run at once, in the caller's thread. `on_start()`: called first in the
    thread (its failure is handed over like a job's).
    """

    def __init__(self, *, depth: int = 2, enabled: bool = True, name: str = "job-thread",
                 on_start: Callable[[], None] | None = None) -> None:
        self._on_start = on_start
        self._error: BaseException | None = None
        self._abort = False
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True) if enabled else None
        if self._thread is not None:
            self._thread.start()

    def submit(self, fn: Callable, *args) -> None:
        if self._thread is None:
            fn(*args)
            return
        self._raise()
        self._queue.put((fn, args))

    def drain(self) -> None:
        if self._thread is not None:
            self._queue.join()
            self._raise()

    def close(self, *, abort: bool = False) -> None:
        if self._thread is None:
            return
        self._abort = abort
        self._queue.put(_STOP)
        self._thread.join()
        self._thread = None
        if not abort:
            self._raise()

    def _run(self) -> None:
        if self._on_start is not None:
            try:
                self._on_start()
            except BaseException as e:  # handed to the producer, like a job's
                self._error = e
        while True:
            job = self._queue.get()
            try:
                if job is _STOP:
                    return
                if self._error is not None or self._abort:
                    continue  # drain, so that a blocked submit() returns
                fn, args = job
                try:
                    fn(*args)
                except BaseException as e:  # handed to the producer
                    self._error = e
            finally:
                self._queue.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error
