"""One background thread that runs a writer's file writes in order (`ChunkedMcapWriter`'s
`background` mode: chunk assembly, compression, CRC and the write, off the caller's thread)."""

from __future__ import annotations

import queue
import threading

__all__ = ["IoThread"]


class IoThread:
    """One daemon thread running jobs in submission order, at most `depth` waiting (so memory
    stays bounded: each holds a chunk's parts). A job's error is raised by the next `submit`
    or `drain`; later jobs are skipped."""

    def __init__(self, depth: int = 2) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="mcap-writer-io", daemon=True)
        self._thread.start()

    def submit(self, fn, *args) -> None:
        self._raise()
        self._queue.put((fn, args))

    def drain(self) -> None:
        self._queue.join()
        self._raise()

    def stop(self) -> None:
        self._error = self._error or _Stopped()  # queued jobs are skipped from here on
        self._queue.put(None)
        self._thread.join()

    def _loop(self) -> None:
        while True:
            job = self._queue.get()
            try:
                if job is None:
                    return
                if self._error is None:
                    job[0](*job[1])
            except BaseException as e:  # raised in the caller
                self._error = e
            finally:
                self._queue.task_done()

    def _raise(self) -> None:
        if self._error is not None and not isinstance(self._error, _Stopped):
            raise self._error


class _Stopped(Exception):
    pass
