"""The batch output folder, local or `s3://`: atomic publication of outputs and done-sidecars.

An output appears under its final name only whole: locally by `os.replace` from a staging file
on the same file system; on S3 by one PUT (or a completed multipart upload), which S3 makes
visible all at once. The done-sidecar (`<output>.done.json`: job key, input and output
digests) is published after its output, so a sidecar always names a complete output.

The driver's own state (ledger, lock, staging, reports) lives in `<out>/.batch/` for a local
folder and in a local cache folder for an S3 one (`default_state_dir`).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

from workbench.batch.jobs import SIDECAR_SUFFIX
from workbench.batch.sources import _local_stamp, _s3_stamp, is_s3, s3_filesystem, sha256_of

__all__ = ["OutputStore", "LocalStore", "S3Store", "open_store", "default_state_dir",
           "file_sha256"]


def file_sha256(path: str | Path) -> str:
    return sha256_of(str(path))


def default_state_dir(out_uri: str) -> Path:
    if not is_s3(out_uri):
        return Path(out_uri).resolve() / ".batch"
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return cache / "workbench" / "batch" / hashlib.sha256(out_uri.rstrip("/").encode()).hexdigest()[:16]


class OutputStore:
    """Protocol of both stores; `uri(name)` is where `name` lives."""

    uri_root: str

    def uri(self, name: str) -> str:
        return f"{self.uri_root.rstrip('/')}/{name}"

    def listing(self) -> dict[str, str]:
        """name -> stamp of every file directly in the folder."""
        raise NotImplementedError

    def publish(self, local: Path, name: str) -> str:
        """Move/upload a finished local file to `name` atomically; returns its stamp."""
        raise NotImplementedError

    def write_json(self, name: str, obj: dict) -> None:
        raise NotImplementedError

    def read_json(self, name: str) -> dict | None:
        raise NotImplementedError

    def sha256(self, name: str) -> str:
        return sha256_of(self.uri(name))

    def sidecars(self) -> list[str]:
        return sorted(n for n in self.listing() if n.endswith(SIDECAR_SUFFIX))


class LocalStore(OutputStore):
    """`create=False` (a dry run) leaves a missing folder missing: it lists as empty."""

    def __init__(self, out: str | Path, *, create: bool = True) -> None:
        self.root = Path(out).resolve()
        if create:
            self.root.mkdir(parents=True, exist_ok=True)
        self.uri_root = str(self.root)

    def listing(self) -> dict[str, str]:
        if not self.root.is_dir():
            return {}
        return {e.name: _local_stamp(e.path) for e in os.scandir(self.root)
                if e.is_file() and not e.name.startswith(".")}

    def publish(self, local: Path, name: str) -> str:
        final = self.root / name
        os.replace(local, final)  # staging is in <out>/.batch: same file system
        _fsync_dir(self.root)
        return _local_stamp(str(final))

    def write_json(self, name: str, obj: dict) -> None:
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=self.root)
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; sidecars get the usual mode
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.root / name)
        _fsync_dir(self.root)

    def read_json(self, name: str) -> dict | None:
        try:
            return json.loads((self.root / name).read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None


class S3Store(OutputStore):
    def __init__(self, out_uri: str) -> None:
        self.fs = s3_filesystem()
        self.uri_root = out_uri.rstrip("/")

    def listing(self) -> dict[str, str]:
        self.fs.invalidate_cache()
        try:
            entries = self.fs.ls(self.uri_root, detail=True, refresh=True)
        except FileNotFoundError:
            return {}
        return {e["name"].rsplit("/", 1)[-1]: _s3_stamp(e) for e in entries
                if e.get("type") == "file" and not e["name"].rsplit("/", 1)[-1].startswith(".")}

    def publish(self, local: Path, name: str) -> str:
        self.fs.put_file(str(local), self.uri(name))  # one PUT / multipart: visible whole
        Path(local).unlink(missing_ok=True)
        self.fs.invalidate_cache()
        return _s3_stamp(self.fs.info(self.uri(name)))

    def write_json(self, name: str, obj: dict) -> None:
        self.fs.pipe_file(self.uri(name), json.dumps(obj, indent=2, sort_keys=True).encode())

    def read_json(self, name: str) -> dict | None:
        try:
            return json.loads(self.fs.cat_file(self.uri(name)))
        except (FileNotFoundError, json.JSONDecodeError):
            return None


def open_store(out_uri: str, *, create: bool = True) -> OutputStore:
    """The store of `out_uri`; a local folder is created unless `create` is False."""
    return S3Store(out_uri) if is_s3(out_uri) else LocalStore(out_uri, create=create)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
