"""The planner's downloads of S3 inputs, kept for the local workers: a first run reads each once.

The job key needs the input's sha256 before the job exists, so the planner reads every new S3
input once to hash it; without a spool the worker then downloads it again. With the local
engine the workers share the driver's disk, so the planner writes what it hashes into this
folder (under the batch's state dir) and the job carries the path: the worker annotates that
file, which holds exactly the bytes that were hashed.

A download the spool cannot write (disk full, no permission) is hashed again by streaming,
with a warning: that input is then read twice, but it is not reported unreadable. A job that
waits out a retry backoff gives its download back (the driver) so that it holds no slot while
the workers are idle; its next attempt downloads the input itself.

The spool holds at most `slots` downloads (the workers plus one: the next log downloads while
every worker is busy), or the digests, which run at network speed, would copy the whole fleet
onto the disk ahead of the workers. Slots are granted in source order (a ticket per input):
the plan releases jobs in that order, so an earlier input waiting for a slot held by a later
one would wait for ever. The driver releases a slot when its job is over (done, failed,
quarantined) or needs no run (skipped, adopted, the same bytes as another input), and empties
the folder when a batch starts (the ledger's lock is held: no other driver uses it) and ends.
"""

from __future__ import annotations

import contextlib
import shutil
import threading
import warnings
from pathlib import Path

from workbench.batch.sources import download, sha256_of

__all__ = ["Spool", "SpoolClosed"]


class SpoolClosed(Exception):
    """The batch ended while this download waited for a slot or ran."""


class _LocalWriteError(Exception):
    """Writing the spool failed (the local disk, not the S3 object)."""


class Spool:
    def __init__(self, folder: str | Path, slots: int) -> None:
        if slots < 1:
            raise ValueError(f"a spool needs at least one slot, got {slots}")
        self.folder = Path(folder)
        shutil.rmtree(self.folder, ignore_errors=True)  # a killed driver's leftovers
        self.folder.mkdir(parents=True)
        self.peak = 0  # the most downloads held at once
        self._cond = threading.Condition()
        self._free = slots
        self._tickets = 0  # handed out, in source order
        self._serving = 0  # the ticket whose turn it is
        self._held: set[str] = set()
        self._closed = False

    def ticket(self) -> int:
        """The next place in the queue for a slot: take them in the order of the sources."""
        with self._cond:
            self._tickets += 1
            return self._tickets - 1

    def fetch(self, uri: str, ticket: int) -> tuple[str, str] | str:
        """Waits for `ticket`'s turn and a free slot, downloads `uri` into the spool; returns
        (sha256, local path), or the sha256 alone when the spool could not be written. Raises
        `SpoolClosed` once the spool is closed, and whatever reading `uri` raises (the slot is
        then free again)."""
        with self._cond:
            self._cond.wait_for(lambda: self._closed or
                                (self._serving == ticket and self._free > 0))
            if self._closed:
                raise SpoolClosed(uri)
            self._free -= 1
            self._serving += 1
            path = str(self.folder / f"{ticket:08d}.mcap")
            self._held.add(path)
            self.peak = max(self.peak, len(self._held))
            self._cond.notify_all()
        try:
            try:  # unbuffered: a full disk fails in `write` (8 MiB blocks), not at close
                out = open(path, "wb", buffering=0)
            except OSError as e:
                raise _LocalWriteError(e) from e
            with out:
                sha = download(uri, _writer(out), stop=self._check_open)
        except _LocalWriteError as e:
            self.release(path)
            warnings.warn(f"batch spool {self.folder}: {e.__cause__}; {uri} is hashed by "
                          f"streaming instead, and its worker downloads it again", stacklevel=2)
            return sha256_of(uri)
        except BaseException:
            self.release(path)
            raise
        return sha, path

    def _check_open(self) -> None:
        if self._closed:
            raise SpoolClosed(str(self.folder))

    def release(self, path: str) -> None:
        """Deletes a download and frees its slot (a path not held, or "", is ignored)."""
        with self._cond:
            if path not in self._held:
                return
            self._held.discard(path)
            self._free += 1
            self._cond.notify_all()
        with contextlib.suppress(OSError):  # a spool whose disk failed: nothing to delete
            Path(path).unlink(missing_ok=True)

    def close(self) -> None:
        """Wakes every waiting download and stops the running ones (they raise `SpoolClosed`).
        Call `remove` once their threads are done."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def remove(self) -> None:
        """Closes the spool and deletes its folder with every download in it."""
        self.close()
        with self._cond:
            self._held.clear()
        shutil.rmtree(self.folder, ignore_errors=True)


def _writer(out):
    def write(block) -> None:
        try:
            out.write(block)
        except OSError as e:
            raise _LocalWriteError(e) from e
    return write
