"""Pipeline stages in background threads, around the compute that sits between them.

annotate runs in three stages: reading and decoding a sweep (`read_ahead`), the model (the
caller's thread), and everything after it (`WriteBehind`: objects, tracker, encoding, MCAP
chunking, CRCs, compression, file I/O). The model (torch), numpy's large array operations,
zstd/lz4 and file I/O release the GIL, so on a machine with a core beside the model's the stages
run at the same time instead of one after the other. Every queue is bounded, so memory stays
flat whatever the log's length: a fast stage waits for a slow one. Where the stage threads
run (CPUs, priority) is `workbench.annotate._placement`'s business: both take an `on_start` that
their
thread calls first.
"""

from __future__ import annotations

from typing import Callable, Iterable, Iterator, TypeVar

from readers._io_thread import JobThread
from readers._prefetch import prefetch

__all__ = ["WriteBehind", "read_ahead"]

T = TypeVar("T")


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


# The readers' job thread (the MCAP writer's background I/O uses it too): one implementation.
WriteBehind = JobThread
