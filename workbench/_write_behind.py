"""Run an output's writes in order in one background thread, behind the compute that feeds it.

annotate's writes are protobuf/CDR encoding, MCAP chunking, CRCs, zstd/lz4 compression and file
I/O: mostly C code and large numpy copies that release the GIL. Queued to a thread, they overlap
the model's forward pass instead of adding to it. The queue is bounded (`depth` jobs), so memory
stays flat: the producer waits when the writer falls behind.
"""

from __future__ import annotations

import queue
import threading
from typing import Callable

__all__ = ["WriteBehind"]

_STOP = None


class WriteBehind:
    """`submit(fn, *args)` runs `fn(*args)` in a writer thread, in submission order.

    A job's exception is re-raised in the caller at its next `submit` or at `close`; later jobs
    are then dropped. `close()` waits for every job; `close(abort=True)` drops the queued ones.
    With `enabled=False` jobs run at once, in the caller's thread.
    """

    def __init__(self, *, depth: int = 16, enabled: bool = True, name: str = "write-behind") -> None:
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
        while True:
            job = self._queue.get()
            if job is _STOP:
                return
            if self._error is not None or self._abort:
                continue  # drain, so that a blocked submit() returns
            fn, args = job
            try:
                fn(*args)
            except BaseException as e:  # handed to the producer
                self._error = e

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error
