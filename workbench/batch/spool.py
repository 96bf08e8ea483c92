"""The planner's downloads of S3 inputs, kept for the local workers: a first run reads each once.

The job key needs the input's sha256 before the job exists, so the planner reads every new S3
input once to hash it; without a spool the worker then downloads it again. With the local
engine the workers share the driver's disk, so the planner writes what it hashes into this
folder (under the batch's state dir) and the job carries the path: the worker annotates that
file, which holds exactly the bytes that were hashed.

The spool holds at most `slots` downloads (the workers plus one: the next log downloads while
every worker is busy), or the digests, which run at network speed, would copy the whole fleet
onto the disk ahead of the workers. Slots are granted in source order (a ticket per input):
the plan releases jobs in that order, so an earlier input waiting for a slot held by a later
one would wait for ever. The driver releases a slot when its job is over (done, failed,
quarantined) or needs no run (skipped, adopted, the same bytes as another input), and empties
the folder when a batch starts (the ledger's lock is held: no other driver uses it) and ends.
"""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

from workbench.batch.sources import download

__all__ = ["Spool", "SpoolClosed"]


class SpoolClosed(Exception):
    """The batch ended while this download waited for a slot."""


class Spool:
    def __init__(self, folder: str | Path, slots: int) -> None:
        if slots < 1:
            raise ValueError(f"a spool needs at least one slot, got {slots}")
        self.folder = Path(folder)
        shutil.rmtree(self.folder, ignore_errors=True)  # a killed driver's leftovers
        self.folder.mkdir(parents=True)
        self.slots = slots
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

    def fetch(self, uri: str, ticket: int) -> tuple[str, str]:
        """Waits for `ticket`'s turn and a free slot, downloads `uri` into the spool; returns
        (sha256, local path). Raises `SpoolClosed` once the spool is closed, and whatever the
        download raises (the slot is then free again)."""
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
            with open(path, "wb") as out:
                sha = download(uri, out)
        except BaseException:
            self.release(path)
            raise
        return sha, path

    def release(self, path: str) -> None:
        """Deletes a download and frees its slot (a path not held, or "", is ignored)."""
        with self._cond:
            if path not in self._held:
                return
            self._held.discard(path)
            self._free += 1
            self._cond.notify_all()
        Path(path).unlink(missing_ok=True)

    def close(self) -> None:
        """Wakes every waiting download (they raise `SpoolClosed`) and deletes the folder."""
        with self._cond:
            self._closed = True
            self._held.clear()
            self._cond.notify_all()
        shutil.rmtree(self.folder, ignore_errors=True)
