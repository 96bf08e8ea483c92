"""Batch inputs: files, folders (recursive *.mcap, *.bag, *.db3), globs, URI list files and
s3:// prefixes (*.mcap). A folder's ROS 1 bags and rosbag2 sqlite3 files are logs of their own
(`readers.bags`; a rosbag2 folder of one .db3 is read with its metadata.yaml). A rosbag2
folder split into several storage files (`ros2 bag record --max-bag-size`) is one log, named
by the folder: its digest covers every file's name, size and bytes (`sha256_of`), its stamp
every file's size and mtime.

A URI is an absolute local path or `s3://bucket/key`. S3 goes through fsspec + s3fs (the
`fleet` extra), imported only when an s3:// URI shows up; the endpoint and credentials come
from the usual AWS settings (`AWS_ENDPOINT_URL`, `AWS_ACCESS_KEY_ID`, ...). Workers read an
S3 log from a local copy, so the readers get a seekable file: the planner's own download where
the workers share its disk (`workbench.batch.spool`), else a temporary one of their own.
"""

from __future__ import annotations

import contextlib
import glob as _glob
import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

from workbench.errors import MissingDependencyError, SourceNotFoundError

__all__ = ["LogRef", "resolve_sources", "is_s3", "s3_filesystem", "stamp_of", "sha256_of",
           "local_copy", "download", "LIST_SUFFIXES"]

LIST_SUFFIXES = (".txt", ".list", ".lst", ".uris")  # a file with these names lists URIs
LOG_SUFFIXES = (".mcap", ".bag", ".db3")  # the logs found in a folder
_BLOCK = 8 << 20


@dataclass(frozen=True)
class LogRef:
    uri: str
    stamp: str  # "size:mtime_ns" or "size:etag": changes whenever the content may have


def is_s3(uri: str) -> bool:
    return uri.startswith("s3://")


def s3_filesystem():
    """The s3fs filesystem (cached by fsspec); MissingDependencyError without the extra."""
    try:
        import fsspec
        import s3fs  # noqa: F401  (fsspec needs it for the s3 protocol)
    except ImportError as e:
        raise MissingDependencyError(
            f"s3:// needs fsspec and s3fs ({e.name} is missing): "
            f"pip install 'motion-workbench[fleet]'") from None
    return fsspec.filesystem("s3")


def _s3_stamp(info: dict) -> str:
    return f"{info.get('size', 0)}:{str(info.get('ETag', '')).strip(chr(34))}"


def _local_stamp(path: str) -> str:
    if os.path.isdir(path):  # a split rosbag2 folder: every file's size and mtime
        listing = hashlib.sha256()
        total = 0
        for name in _bag_files(path):
            st = os.stat(os.path.join(path, name))
            total += st.st_size
            listing.update(f"{name}\0{st.st_size}\0{st.st_mtime_ns}\0".encode())
        return f"{total}:{listing.hexdigest()[:16]}"
    st = os.stat(path)
    return f"{st.st_size}:{st.st_mtime_ns}"


def _bag_files(folder: str) -> list[str]:
    """The regular files of a rosbag2 folder (metadata.yaml and the storage files), sorted."""
    return sorted(e.name for e in os.scandir(folder) if e.is_file())


def _split_bag(folder: str) -> bool:
    """A rosbag2 folder (metadata.yaml) of more than one storage file: one log of its own."""
    if not os.path.isfile(os.path.join(folder, "metadata.yaml")):
        return False
    return sum(n.endswith((".db3", ".mcap")) for n in _bag_files(folder)) > 1


def stamp_of(uri: str) -> str:
    if is_s3(uri):
        return _s3_stamp(s3_filesystem().info(uri))
    return _local_stamp(uri)


def sha256_of(uri: str) -> str:
    """Hex sha256 of the file's bytes, streamed in 8 MiB blocks. Of a split rosbag2 folder: of
    each of its files in name order, its name and size, then its bytes."""
    if not is_s3(uri) and os.path.isdir(uri):
        h = hashlib.sha256()
        for name in _bag_files(uri):
            path = os.path.join(uri, name)
            h.update(f"{name}\0{os.path.getsize(path)}\0".encode())
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(_BLOCK), b""):
                    h.update(block)
        return h.hexdigest()
    opener = s3_filesystem().open if is_s3(uri) else open
    with opener(uri, "rb") as f:
        return _hash_stream(f)


@contextlib.contextmanager
def local_copy(uri: str, tmp_dir: str | Path) -> Iterator[tuple[Path, str | None]]:
    """Yields (a seekable local path, its sha256 when it was computed while downloading).

    A local URI is yielded as it is (sha None); an S3 object is downloaded into `tmp_dir`
    and removed afterwards.
    """
    if not is_s3(uri):
        yield Path(uri), None
        return
    fd, name = tempfile.mkstemp(prefix=".in.", suffix=".mcap", dir=tmp_dir)
    try:
        with os.fdopen(fd, "wb") as out:
            sha = download(uri, out.write)
        yield Path(name), sha
    finally:
        Path(name).unlink(missing_ok=True)


def download(uri: str, write, stop=None) -> str:
    """Streams the S3 object `uri` into `write(block)`; returns its sha256 (one GET, hashed as
    it streams). `stop()`, called before each block, may raise to abandon the download."""
    with s3_filesystem().open(uri, "rb") as f:
        return _hash_stream(f, write, stop)


def _hash_stream(f, write=None, stop=None) -> str:
    """sha256 of what `f` reads, in _BLOCK pieces, each handed to `write` (see `download`)."""
    h = hashlib.sha256()
    for block in iter(lambda: f.read(_BLOCK), b""):
        if stop is not None:
            stop()
        h.update(block)
        if write is not None:
            write(block)
    return h.hexdigest()


def _under(path: str, folder: str | None) -> bool:
    return folder is not None and (path == folder or path.startswith(folder.rstrip("/") + "/"))


def _visible(path: str, root: str) -> bool:
    """Skips hidden files and folders below `root` (our own staging and state live there)."""
    rel = os.path.relpath(path, root)
    return not any(part.startswith(".") for part in Path(rel).parts)


def _expand_local(src: str, exclude: str | None, origin: str) -> list[LogRef]:
    if any(c in src for c in "*?["):
        hits = sorted(_glob.glob(src, recursive=True))
        if not hits:
            raise SourceNotFoundError(f"{origin}: the glob {src!r} matches nothing")
        out: list[LogRef] = []
        for h in hits:
            h = os.path.abspath(h)
            if (os.path.isfile(h) or _split_bag(h)) and not _under(h, exclude):
                out.append(LogRef(h, _local_stamp(h)))
        return out
    p = os.path.abspath(src)
    if os.path.isdir(p):
        if _split_bag(p):
            return [LogRef(p, _local_stamp(p))]
        splits = {os.path.dirname(m) for m in _glob.glob(os.path.join(p, "**", "metadata.yaml"),
                                                         recursive=True)
                  if _split_bag(os.path.dirname(m))}
        # A rosbag2 folder is flat: its storage files are its own, named by it instead.
        hits = sorted([h for suffix in LOG_SUFFIXES
                       for h in _glob.glob(os.path.join(p, "**", "*" + suffix), recursive=True)
                       if os.path.isfile(h)  # a folder named *.mcap is not a log
                       and os.path.dirname(h) not in splits] + list(splits))
        return [LogRef(h, _local_stamp(h)) for h in hits
                if _visible(h, p) and not _under(h, exclude)]
    if os.path.isfile(p):
        if p.endswith(LIST_SUFFIXES):
            return _expand_list(p, exclude)
        return [LogRef(p, _local_stamp(p))]
    raise SourceNotFoundError(f"{origin}: {src} is not a file, folder, glob or s3:// URI")


def _expand_s3(src: str, exclude: str | None, origin: str) -> list[LogRef]:
    fs = s3_filesystem()
    fs.invalidate_cache()
    if any(c in src for c in "*?["):
        found = fs.glob(src, detail=True)
    elif fs.isfile(src):
        found = {src: fs.info(src)}
    else:
        found = fs.find(src, detail=True)
        found = {k: v for k, v in found.items() if k.endswith(".mcap")}
    refs = []
    for key, info in sorted(found.items()):
        uri = key if key.startswith("s3://") else "s3://" + key
        if info.get("type", "file") == "file" and not _under(uri, exclude) \
                and "/." not in uri[len("s3://"):]:
            refs.append(LogRef(uri, _s3_stamp(info)))
    if not refs:
        raise SourceNotFoundError(f"{origin}: no .mcap objects under {src}")
    return refs


def _expand_list(list_file: str, exclude: str | None) -> list[LogRef]:
    base = os.path.dirname(list_file)
    refs: list[LogRef] = []
    with open(list_file, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            entry = line.strip()
            if not entry or entry.startswith("#"):
                continue
            origin = f"{list_file}:{n}"
            if is_s3(entry):
                refs += _expand_s3(entry, exclude, origin)
            else:
                refs += _expand_local(os.path.join(base, entry), exclude, origin)
    return refs


def resolve_sources(srcs: Sequence[str], *, exclude: str | None = None) -> list[LogRef]:
    """Every log named by `srcs`, in order, each once; files under `exclude` (the output
    folder) are left out. A missing source is a SourceNotFoundError before any work starts."""
    if not srcs:
        raise SourceNotFoundError("no sources given: expected files, folders, globs, "
                                  "a URI list file or s3:// prefixes")
    if exclude is not None and not is_s3(exclude):
        exclude = os.path.abspath(exclude)
    seen: dict[str, LogRef] = {}
    for src in srcs:
        src = str(src)
        refs = (_expand_s3(src, exclude, "source") if is_s3(src)
                else _expand_local(src, exclude, "source"))
        for r in refs:
            seen.setdefault(r.uri, r)
    return list(seen.values())
