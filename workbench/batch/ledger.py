"""The batch ledger: SQLite in WAL mode, written by the driver only, one row per job key.

Rows move pending -> running -> done | failed | quarantined (or back to pending for a retry).
A row becomes done only after the worker has published the output and its done-sidecar, so a
done row always names a complete output. The ledger is a record, not the only truth: the
sidecars in the output folder rebuild it (`rebuild`).

A second table caches input digests by (uri, stamp), so a re-run does not re-hash unchanged
inputs.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sqlite3
import time
from pathlib import Path

from workbench.batch.jobs import Job, JobOutcome, Status
from workbench.errors import BatchLockedError

__all__ = ["Ledger", "LEDGER_NAME", "pose_health_of"]

LEDGER_NAME = "ledger.sqlite"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    key TEXT PRIMARY KEY,
    input_uri TEXT NOT NULL,
    input_sha256 TEXT NOT NULL,
    output_name TEXT NOT NULL,
    output_uri TEXT NOT NULL DEFAULT '',
    output_sha256 TEXT NOT NULL DEFAULT '',
    output_stamp TEXT NOT NULL DEFAULT '',
    checkpoint_sha256 TEXT NOT NULL DEFAULT '',
    tool_version TEXT NOT NULL DEFAULT '',
    status TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    crashes INTEGER NOT NULL DEFAULT 0,
    error_kind TEXT NOT NULL DEFAULT '',
    error_class TEXT NOT NULL DEFAULT '',
    error_message TEXT NOT NULL DEFAULT '',
    sweeps INTEGER NOT NULL DEFAULT 0,
    seconds REAL NOT NULL DEFAULT 0,
    host TEXT NOT NULL DEFAULT '',
    pose_health TEXT NOT NULL DEFAULT '',
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL
);
CREATE TABLE IF NOT EXISTS digests (
    uri TEXT PRIMARY KEY,
    stamp TEXT NOT NULL,
    sha256 TEXT NOT NULL
);
"""


class Ledger:
    """`Ledger(state_dir)`; `lock=True` takes the folder's exclusive driver lock."""

    def __init__(self, state_dir: str | Path, *, lock: bool = True, create: bool = True) -> None:
        self.dir = Path(state_dir)
        self._lock_fd = None
        if create:
            self.dir.mkdir(parents=True, exist_ok=True)
        if lock:
            self._take_lock()
        self.db = sqlite3.connect(self.dir / LEDGER_NAME, isolation_level=None, timeout=30)
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")  # a done mark survives a power cut too
        self.db.executescript(_SCHEMA)
        columns = {r["name"] for r in self.db.execute("PRAGMA table_info(jobs)")}
        if "pose_health" not in columns:  # a ledger of an earlier version
            self.db.execute("ALTER TABLE jobs ADD COLUMN pose_health TEXT NOT NULL DEFAULT ''")

    def _take_lock(self) -> None:
        fd = os.open(self.dir / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise BatchLockedError(f"another batch driver ({holder or 'unknown'}) is running on "
                                   f"{self.dir.parent}; wait for it or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}".encode(), 0)
        self._lock_fd = fd

    def close(self) -> None:
        self.db.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def __enter__(self) -> "Ledger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- digests ---------------------------------------------------------------------------
    def cached_digest(self, uri: str, stamp: str) -> str | None:
        row = self.db.execute("SELECT sha256 FROM digests WHERE uri=? AND stamp=?",
                              (uri, stamp)).fetchone()
        return row["sha256"] if row else None

    def cache_digest(self, uri: str, stamp: str, sha: str) -> None:
        self.db.execute("INSERT OR REPLACE INTO digests VALUES (?, ?, ?)", (uri, stamp, sha))

    # -- jobs --------------------------------------------------------------------------------
    def get(self, key: str) -> sqlite3.Row | None:
        return self.db.execute("SELECT * FROM jobs WHERE key=?", (key,)).fetchone()

    def rows(self) -> list[sqlite3.Row]:
        return self.db.execute("SELECT * FROM jobs ORDER BY input_uri, key").fetchall()

    def counts(self) -> dict[str, int]:
        return {r[0]: r[1] for r in
                self.db.execute("SELECT status, COUNT(*) FROM jobs GROUP BY status")}

    def upsert_pending(self, job: Job) -> None:
        """Registers a job (or re-opens a finished one for a rerun), keeping its history."""
        self.db.execute(
            "INSERT INTO jobs (key, input_uri, input_sha256, output_name, checkpoint_sha256, "
            "tool_version, status, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(key) DO UPDATE SET status=excluded.status, input_uri=excluded.input_uri",
            (job.key, job.input_uri, job.input_sha256, job.output_name, job.checkpoint_sha256,
             job.tool_version, Status.PENDING.value, time.time()))

    def reset_attempts(self, key: str) -> None:
        self.db.execute("UPDATE jobs SET attempts=0, crashes=0 WHERE key=?", (key,))

    def mark_running(self, key: str) -> None:
        self.db.execute("UPDATE jobs SET status=?, attempts=attempts+1, started_at=?, "
                        "finished_at=NULL WHERE key=?", (Status.RUNNING.value, time.time(), key))

    def mark_done(self, o: JobOutcome) -> None:
        self.db.execute(
            "UPDATE jobs SET status=?, output_uri=?, output_sha256=?, output_stamp=?, sweeps=?, "
            "seconds=?, host=?, pose_health=?, error_kind='', error_class='', error_message='', "
            "finished_at=? WHERE key=?",
            (Status.DONE.value, o.output_uri, o.output_sha256, o.output_stamp, o.sweeps,
             o.seconds, o.host, _json(o.summary.get("pose_health")), time.time(), o.key))

    def mark_error(self, o: JobOutcome, status: Status, *, crashes: int = 0) -> None:
        self.db.execute(
            "UPDATE jobs SET status=?, error_kind=?, error_class=?, error_message=?, host=?, "
            "crashes=crashes+?, finished_at=? WHERE key=?",
            (status.value, o.error_kind.value if o.error_kind else "", o.error_class,
             o.error_message[-4000:], o.host, crashes, time.time(), o.key))

    def requeue_interrupted(self) -> int:
        """Rows left `running` by a driver that died: back to pending (not the log's fault)."""
        cur = self.db.execute("UPDATE jobs SET status=?, attempts=MAX(attempts-1, 0) "
                              "WHERE status=?", (Status.PENDING.value, Status.RUNNING.value))
        return cur.rowcount

    def adopt_done(self, sidecar: dict, output_uri: str, output_stamp: str) -> None:
        """A done row from a sidecar (a lost ledger, or a driver killed before it recorded)."""
        self.db.execute(
            "INSERT INTO jobs (key, input_uri, input_sha256, output_name, output_uri, "
            "output_sha256, output_stamp, checkpoint_sha256, tool_version, status, attempts, "
            "sweeps, seconds, host, pose_health, created_at, finished_at) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 1, ?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(key) DO UPDATE SET status=excluded.status, "
            "output_uri=excluded.output_uri, output_sha256=excluded.output_sha256, "
            "output_stamp=excluded.output_stamp, sweeps=excluded.sweeps, "
            "pose_health=excluded.pose_health, error_kind='', error_class='', error_message=''",
            (sidecar["key"], sidecar["input_uri"], sidecar["input_sha256"],
             sidecar["output_name"], output_uri, sidecar["output_sha256"], output_stamp,
             sidecar.get("checkpoint_sha256", ""), sidecar.get("tool_version", ""),
             Status.DONE.value, int(sidecar.get("sweeps", 0)),
             float(sidecar.get("seconds", 0.0)), sidecar.get("host", ""),
             _json(sidecar.get("pose_health")), time.time(),
             float(sidecar.get("finished_at", time.time()))))


def _json(value) -> str:
    """A dict column's text ("" for none)."""
    return json.dumps(value, sort_keys=True) if value else ""


def pose_health_of(row: sqlite3.Row) -> dict:
    """The pose health (`workbench.odometry.PoseHealth.to_dict`) a done row recorded, or {}."""
    text = row["pose_health"]
    return json.loads(text) if text else {}
