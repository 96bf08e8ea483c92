"""Pipeline stages in background threads, around the compute that sits between them.

annotate runs in three stages: reading and decoding a sweep (`read_ahead`), the model (the
caller's thread), and everything after it (`WriteBehind`: objects, tracker, encoding, MCAP
chunking, CRCs, compression, file I/O). The model (torch), numpy's large array operations,
zstd/lz4 and file I/O release the GIL, so on a machine with a core beside the model's the stages
run at the same time instead of one after the other. Every queue is bounded, so memory stays
flat whatever the log's length: a fast stage waits for a slow one. Where the stage threads
run (CPUs, priority) is `workbench._placement`'s business: both take an `on_start` that their
thread calls first.
"""

from __future__ import annotations

import queue
import threading
from typing import Callable, Iterable, Iterator, TypeVar

from readers._prefetch import prefetch

__all__ = ["WriteBehind", "read_ahead"]

T = TypeVar("T")
_STOP = None


def read_ahead(items: Iterable[T], *, depth: int = 2, name: str = "read-ahead",
               on_start: Callable[[], None] | None = None) -> Iterator[T]:
    """Yield `items`, iterated in a daemon thread up to `depth` ahead of the consumer (so give
    it coarse items: a small record each would keep it only `depth` records ahead). An
    exception of the iteration is re-raised here, in order; closing this generator stops the
    thread and closes `items`' iterator. (The readers' chunk prefetch, with annotate's defaults.)
    `on_start()` is called in the thread before the first item (so what it sets for the
    thread, such as CPUs, holds for the threads `items` starts too).
    """
    if on_start is None:
        return prefetch(items, depth, name=name)

    def started():  # iterated in the prefetch thread
        it = iter(items)
        try:
            on_start()
            yield from it
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    return prefetch(started(), depth, name=name)


class WriteBehind:
    """`submit(fn, *args)` runs `fn(*args)` in a writer thread, in submission order.

    A job's exception is re-raised in the caller at its next `submit` or at `close`; later jobs
    are then dropped. `close()` waits for every job; `close(abort=True)` drops the queued ones.
    With `enabled=False` jobs run at once, in the caller's thread. `on_start()`: called first
    in the writer thread.
    """

    def __init__(self, *, depth: int = 16, enabled: bool = True, name: str = "write-behind",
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
