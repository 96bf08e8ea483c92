"""Read ahead of the consumer in a background thread.

Reading a log is file I/O, decompression and CRC checks (C code that releases the GIL); turning
a cloud into points is numpy copies (which release it too). Running the first in a thread while
the caller does the second overlaps them. The thread should hand over few, large items (whole
chunks: `readers._mcap_indexed`) and do little Python per item: every time both threads want
the GIL, one of them waits, and on this VM a wake-up costs tens of microseconds. The queue is
bounded (`depth` items), so memory stays flat; closing the generator stops the thread.
"""

from __future__ import annotations

import queue
import threading
from typing import Iterable, Iterator, TypeVar

__all__ = ["prefetch"]

T = TypeVar("T")
_END = object()


class _Raised:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


def prefetch(items: Iterable[T], depth: int = 4, *, name: str = "readers-prefetch") -> Iterator[T]:
    """Yield `items`, produced `depth` ahead in a daemon thread named `name`; an exception of the
    iteration is re-raised here, after the items before it. Closing this generator stops the
    thread and closes `items`' iterator."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    it = iter(items)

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
                if not put(item):
                    return
            put(_END)
        except BaseException as e:  # handed to the consumer, which raises it
            put(_Raised(e))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    try:
        while True:
            try:
                item = q.get(timeout=0.5)
            except queue.Empty:
                if thread.is_alive() or not q.empty():
                    continue
                # Only a thread killed outside `run` (its own errors are handed over) gets here.
                raise RuntimeError(f"the {name} thread stopped without handing over its items "
                                   "or an error") from None
            if item is _END:
                return
            if isinstance(item, _Raised):
                raise item.exc
            yield item
    finally:
        stop.set()
        thread.join()
