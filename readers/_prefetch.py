"""Read ahead of the consumer in a background thread.

Reading a log is file I/O, decompression and CRC checks (C code that releases the GIL); turning
a cloud into points is numpy copies (which release it too). Running the first in a thread while
the caller does the second overlaps them. `fn` moves more per-item work into the thread (the
log reader decodes its pose messages there, to balance the two threads). The queue is bounded
(`depth` items), so memory stays flat; closing the generator stops the thread.
"""

from __future__ import annotations

import queue
import threading
from typing import Callable, Iterator, TypeVar

__all__ = ["prefetch"]

T = TypeVar("T")
U = TypeVar("U")
_END = object()


class _Raised:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def prefetch(it: Iterator[T], depth: int = 4, fn: Callable[[T], U] | None = None
             ) -> Iterator[T] | Iterator[U]:
    """Yield the items of `it` (or `fn(item)` for each, computed in the thread), produced
    `depth` ahead in a daemon thread; exceptions (of `it` or `fn`) are re-raised here, in order.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for item in it:
                if not put(item if fn is None else fn(item)):
                    return
            put(_END)
        except BaseException as e:  # handed to the consumer, which raises it
            put(_Raised(e))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=run, name="readers-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, _Raised):
                raise item.exc
            yield item
    finally:
        stop.set()
        thread.join()
