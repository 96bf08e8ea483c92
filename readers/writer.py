"""The one MCAP output path: simulator, importers and annotate all write through `LogWriter`.

Writes are atomic: records go to a hidden temp file in the destination's directory, which is
fsynced and renamed onto the final path only when the writer closes cleanly. On error the temp
file is removed, so a half-written log never sits at the final path.

The records are written by `readers._mcap_write.ChunkedMcapWriter` (the file mcap's own
`Writer` writes, plus a compression level, which mcap's lacks).

Writeback (`_WritebackFile`): the temp file is opened without truncation (mkstemp made it
empty) and the kernel is asked to start writing each 32 MB out as soon as it is written. With
`open(tmp, "wb")` ext4 flushed the whole file at `close()` (its auto_da_alloc rule for
truncated files: ~120 ms for a 250 MB output, in the writer's critical path); otherwise the
final `fsync` would wait for all of it. Now the final fsync waits for the last stretch only.
"""

from __future__ import annotations

import contextlib
import enum
import json
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType
from mcap_protobuf.schema import build_file_descriptor_set
from mcap_ros2._dynamic import serialize_dynamic

from readers._mcap_write import CODECS, ChunkedMcapWriter, nbytes
from readers.ros2_msgdefs import msgdef
from workbench.errors import ConfigError, OutputExistsError, OutputWriteError, WorkbenchError

__all__ = ["Compression", "LogWriter", "atomic_path", "copy_without_topics", "owned_temp",
           "remove_stale_temps"]

_WRITEBACK_BYTES = 32 * 1024 * 1024


class Compression(enum.Enum):
    NONE = ""
    LZ4 = "lz4"
    ZSTD = "zstd"

    def to_mcap(self) -> CompressionType:
        return {
            Compression.NONE: CompressionType.NONE,
            Compression.LZ4: CompressionType.LZ4,
            Compression.ZSTD: CompressionType.ZSTD,
        }[self]


class atomic_path:
    """Context manager yielding a temp path beside `final`; renamed onto `final` on success.

    Refuses to replace an existing `final` unless `overwrite`, and never replaces any of
    `protect` (the inputs). The temp file is `.<final name>.<host>-<pid>.<random>.tmp`: the
    owner is in the name, so the temp files of a run that was killed (SIGKILL, power cut) are
    recognised and removed by the next run of the same output (`remove_stale_temps`).
    """

    def __init__(self, final: str | os.PathLike, *, overwrite: bool = False, protect=()) -> None:
        self.final = Path(final)
        self.overwrite = overwrite
        for p in protect:
            if Path(p).exists() and self.final.exists() and os.path.samefile(p, self.final):
                raise OutputExistsError(f"refusing to write over the input {self.final}")
            if Path(p).resolve() == self.final.resolve():
                raise OutputExistsError(f"refusing to write over the input {self.final}")
        if self.final.exists() and not overwrite:
            raise OutputExistsError(f"{self.final} exists; pass --force to replace it")
        parent = self.final.parent if str(self.final.parent) else Path(".")
        if not parent.is_dir():
            raise WorkbenchError(f"output directory {parent} does not exist")
        if not os.access(parent, os.W_OK):
            raise WorkbenchError(f"output directory {parent} is not writable")
        self.tmp: Path | None = None

    def __enter__(self) -> Path:
        name = owned_temp(self.final)
        try:  # until `with` holds it, nothing else would remove the file (a SIGTERM lands here too)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(name, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual mode
            self.tmp = Path(name)
        except BaseException:
            Path(name).unlink(missing_ok=True)
            raise
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self.tmp is not None
        if exc_type is None:
            try:
                with open(self.tmp, "rb+") as f:
                    os.fsync(f.fileno())  # ENOSPC may only show here (delayed allocation)
                self._publish()
                return
            except FileExistsError:
                self.tmp.unlink(missing_ok=True)
                raise OutputExistsError(
                    f"{self.final} was created by someone else while this output was being "
                    "written; it was left alone and this output discarded (pass --force to "
                    "replace it)") from None
            except OSError as e:
                self.tmp.unlink(missing_ok=True)
                raise write_error(self.final, e) from e
        self.tmp.unlink(missing_ok=True)

    def _publish(self) -> None:
        """Rename the temp file onto `final`. Without `overwrite` the "does not exist" check of
        `__init__` may be stale by now (another process writing the same output), so the file
        is hard-linked into place, which fails when `final` exists, instead of renamed over it;
        where the filesystem has no hard links the check is repeated just before the rename."""
        if self.overwrite:
            os.replace(self.tmp, self.final)
            return
        try:
            os.link(self.tmp, self.final)
        except FileExistsError:
            raise
        except OSError:  # no hard links here (some network / FUSE filesystems)
            if self.final.exists():
                raise FileExistsError(self.final) from None
            os.replace(self.tmp, self.final)
            return
        self.tmp.unlink()


def owned_temp(final: str | os.PathLike) -> str:
    """A new empty file beside `final`, named for its owner as `atomic_path`'s temp files are,
    once the stale ones of `final` (`remove_stale_temps`) are gone. Mode 0600."""
    final = Path(final)
    remove_stale_temps(final)
    fd, name = tempfile.mkstemp(prefix=f"{_temp_prefix(final)}{_owner()}.", suffix=".tmp",
                                dir=final.parent if str(final.parent) else ".")
    os.close(fd)
    return name


def _owner() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"  # at each call: forked workers differ


def _temp_prefix(final: Path) -> str:
    return f".{final.name}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_temps(final: str | os.PathLike) -> list[Path]:
    """Remove the temp files that a killed run of `final` left beside it; returns them.

    Only names of `atomic_path`'s own pattern for this very output, made on this host by a
    process that no longer exists. A live owner's file (another run writing the same output
    right now), another host's (a shared filesystem: its pids mean nothing here) and any other
    file are left alone."""
    final = Path(final)
    parent = final.parent if str(final.parent) else Path(".")
    prefix, host = _temp_prefix(final), socket.gethostname()
    removed = []
    try:
        names = os.listdir(parent)
    except OSError:
        return removed
    for name in names:
        if not (name.startswith(prefix) and name.endswith(".tmp")):
            continue
        owner, dot, _ = name[len(prefix):-len(".tmp")].rpartition(".")
        owner_host, dash, pid = owner.rpartition("-")
        if not (dot and dash and owner_host == host and pid.isdigit()):
            continue
        if int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        try:
            os.unlink(parent / name)
        except FileNotFoundError:  # another run of this output removed it first
            continue
        removed.append(parent / name)
    return removed


def write_error(final: Path, e: OSError) -> OutputWriteError:
    """The typed error for an OSError of writing the output `final` (disk full, quota, EFBIG)."""
    return OutputWriteError(f"writing {final} failed: {e.strerror or e}; the partial output was "
                            "removed, nothing was written there")


class _WritebackFile:
    """A binary file opened for writing that starts the kernel's writeback of every
    `_WRITEBACK_BYTES` written (`posix_fadvise(DONTNEED)`: asynchronous writeback of the dirty
    pages of a range; pages still dirty stay cached). Only `write`, `flush`, `close` and
    `fileno` are used by the MCAP writer."""

    def __init__(self, path: Path, final: Path) -> None:
        self._f = open(path, "r+b")  # mkstemp's empty file; "wb" would truncate (see above)
        self._final = final  # named in errors: the temp file is an implementation detail
        self._written = self._started = 0

    def write(self, data) -> int:
        with self._as_write_error():
            n = self._f.write(data)
            self._written += n
            if self._written - self._started >= _WRITEBACK_BYTES and hasattr(os, "posix_fadvise"):
                self._f.flush()
                os.posix_fadvise(self._f.fileno(), self._started, self._written - self._started,
                                 os.POSIX_FADV_DONTNEED)
                self._started = self._written
        return n

    def flush(self) -> None:
        with self._as_write_error():
            self._f.flush()

    def fileno(self) -> int:
        return self._f.fileno()

    def close(self) -> None:
        with self._as_write_error():
            self._f.close()

    @contextlib.contextmanager
    def _as_write_error(self):
        try:
            yield
        except OSError as e:
            raise write_error(self._final, e) from e


class LogWriter:
    """An MCAP writer with schema registration for ROS 2 (cdr), protobuf and JSON channels.

    Use as a context manager; the file appears at `path` only when the block exits cleanly.
    `flush_chunk()` ends the current chunk. With `separate_large_bytes` set, messages are
    buffered in lanes: each channel whose first message is at least that large gets a lane of its
    own, all other channels share one, and a lane is written out as its own chunk(s) when it holds
    `chunk_size` bytes. So large messages never share chunks with small ones, and reading one
    small topic does not decompress point clouds. Buffered memory is at most about
    `chunk_size` per lane.
    `compression_level`: the codec's level (zstd -131072..22, default 3: level 1 compresses
    ~1.8x faster for a ~6 % larger file; lz4 0..16, default 0, 3 and up is its slow HC mode);
    None is the codec's default. Not allowed with `Compression.NONE`.
    `background`: chunks are compressed and written in a thread of their own (see
    `ChunkedMcapWriter`); worth it where a core would otherwise wait for the compression.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        compression: Compression = Compression.ZSTD,
        chunk_size: int = 4 * 1024 * 1024,
        profile: str = "ros2",
        overwrite: bool = False,
        protect: tuple = (),
        library: str = "",
        separate_large_bytes: int | None = None,
        compression_level: int | None = None,
        background: bool = False,
    ) -> None:
        from workbench import __version__

        if compression_level is not None:
            if compression is Compression.NONE:
                raise ConfigError(f"compression_level {compression_level} given for an "
                                  f"uncompressed output; expected lz4 or zstd compression")
            _, lo, hi = CODECS[compression.value]
            if not isinstance(compression_level, int) or not lo <= compression_level <= hi:
                raise ConfigError(f"{compression.value} compression level must be an integer in "
                                  f"[{lo}, {hi}], got {compression_level!r}")

        self._atomic = atomic_path(path, overwrite=overwrite, protect=protect)
        self.path = Path(path)
        self._compression = compression
        self._level = compression_level
        self._background = background
        self._chunk_size = chunk_size
        self._profile = profile
        self._library = library or f"motion-workbench {__version__}"
        self._writer: ChunkedMcapWriter | None = None
        self._stream = None
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, int] = {}
        self._channel_schema: dict[str, tuple[str, str]] = {}
        self._encoders: dict[int, Any] = {}
        self._sequence: dict[int, int] = {}
        self._large = separate_large_bytes
        self._lane_of: dict[int, int] = {}  # channel id -> lane (0 = the shared small lane)
        self._lanes: dict[int, list] = {}
        self._lane_bytes: dict[int, int] = {}

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> "LogWriter":
        tmp = self._atomic.__enter__()
        self._stream = _WritebackFile(tmp, self.path)
        self._writer = ChunkedMcapWriter(self._stream, chunk_size=self._chunk_size,
                                         codec=self._compression.value, level=self._level,
                                         background=self._background)
        self._writer.start(profile=self._profile, library=self._library)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        failure = exc  # the first error decides: the file becomes the output only without one
        try:
            if exc_type is None:
                for lane in list(self._lanes):
                    self._flush_lane(lane)
                self.mcap.finish()  # the summary and footer: a full disk may show only here
        except BaseException as e:
            failure = e
            raise
        finally:
            try:
                self.mcap.close()  # its I/O thread, if any, before the file
                self._stream.close()  # the last buffered bytes reach the file here
            except BaseException as e:
                if failure is None:
                    failure = e
                    raise
            finally:
                self._atomic.__exit__(None if failure is None else type(failure), failure, None)

    @property
    def mcap(self) -> ChunkedMcapWriter:
        assert self._writer is not None, "use LogWriter as a context manager"
        return self._writer

    def flush_chunk(self) -> None:
        self.mcap.flush()

    # -- schemas and channels ----------------------------------------------------------------
    def schema(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding)
        if key not in self._schemas:
            self._schemas[key] = self.mcap.register_schema(name, encoding, data)
        return self._schemas[key]

    def channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None) -> int:
        if topic not in self._channels:
            self._channels[topic] = self.mcap.register_channel(
                topic=topic,
                message_encoding=message_encoding,
                schema_id=schema_id,
                metadata=metadata or {},
            )
        return self._channels[topic]

    def _topic_channel(self, topic: str, kind: tuple[str, str], make) -> int:
        if topic in self._channels:
            if self._channel_schema[topic] != kind:
                raise WorkbenchError(
                    f"topic {topic} has type {self._channel_schema[topic]}, cannot write {kind}"
                )
            return self._channels[topic]
        cid = make()
        self._channel_schema[topic] = kind
        return cid

    def ros2_channel(self, topic: str, datatype: str) -> int:
        """Channel of ROS 2 `datatype` (e.g. "sensor_msgs/msg/PointCloud2"), cdr-encoded."""

        def make() -> int:
            text = msgdef(datatype)
            sid = self.schema(datatype, "ros2msg", text.encode())
            if sid not in self._encoders:
                self._encoders[sid] = serialize_dynamic(datatype, text)[datatype]
            return self.channel(topic, "cdr", sid)

        return self._topic_channel(topic, ("ros2", datatype), make)

    def protobuf_channel(self, topic: str, message_class) -> int:
        name = message_class.DESCRIPTOR.full_name

        def make() -> int:
            fds = build_file_descriptor_set(message_class).SerializeToString()
            return self.channel(topic, "protobuf", self.schema(name, "protobuf", fds))

        return self._topic_channel(topic, ("protobuf", name), make)

    def json_channel(self, topic: str, schema_name: str, json_schema: dict) -> int:
        def make() -> int:
            data = json.dumps(json_schema).encode()
            return self.channel(topic, "json", self.schema(schema_name, "jsonschema", data))

        return self._topic_channel(topic, ("json", schema_name), make)

    # -- messages ----------------------------------------------------------------------------
    def write_raw(
        self, channel_id: int, data, log_time_ns: int, publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """`data`: the message's bytes, or a list / tuple of bytes-like parts (C-contiguous
        buffers such as numpy arrays) whose concatenation they are: written into the chunk
        without being joined first, so they must not change until the writer closes."""
        if sequence is None:
            sequence = self._sequence.get(channel_id, 0)
            self._sequence[channel_id] = sequence + 1
        if self._large is not None:
            size = nbytes(data)
            lane = self._lane_of.setdefault(channel_id, channel_id if size >= self._large else 0)
            self._lanes.setdefault(lane, []).append(
                (channel_id, int(log_time_ns), data,
                 int(log_time_ns if publish_time_ns is None else publish_time_ns), sequence))
            self._lane_bytes[lane] = self._lane_bytes.get(lane, 0) + size
            if self._lane_bytes[lane] >= self._chunk_size:
                self._flush_lane(lane)
            return
        self.mcap.add_message(
            channel_id=channel_id,
            log_time=int(log_time_ns),
            data=data,
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=sequence,
        )

    def _flush_lane(self, lane: int) -> None:
        msgs = self._lanes.pop(lane, [])
        self._lane_bytes.pop(lane, None)
        if not msgs:
            return
        self.mcap.flush()  # whatever the builder holds is not this lane's
        for channel_id, log_time, data, publish_time, sequence in msgs:
            self.mcap.add_message(channel_id=channel_id, log_time=log_time, data=data,
                                  publish_time=publish_time, sequence=sequence)
        self.mcap.flush()

    def write_ros2(self, topic: str, datatype: str, message: dict, log_time_ns: int, **kw) -> None:
        cid = self.ros2_channel(topic, datatype)
        sid = self._schemas[(datatype, "ros2msg")]
        self.write_raw(cid, self._encoders[sid](message), log_time_ns, **kw)

    def write_protobuf(self, topic: str, message, log_time_ns: int, **kw) -> None:
        cid = self.protobuf_channel(topic, type(message))
        self.write_raw(cid, message.SerializeToString(), log_time_ns, **kw)

    def write_json(self, topic: str, schema_name: str, json_schema: dict, obj, log_time_ns: int,
                   **kw) -> None:
        cid = self.json_channel(topic, schema_name, json_schema)
        self.write_raw(cid, json.dumps(obj, separators=(",", ":")).encode(), log_time_ns, **kw)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0,
                       create_time_ns: int | None = None) -> None:
        self.mcap.add_attachment(
            create_time=time.time_ns() if create_time_ns is None else create_time_ns,
            log_time=log_time_ns, name=name, media_type=media_type, data=data,
        )


def copy_without_topics(src: str | os.PathLike, out: str | os.PathLike, topics, *,
                        overwrite: bool = False) -> Path:
    """`src`'s messages, byte for byte with their times and sequence numbers, written to `out`
    without those on `topics` (e.g. ``("/tf", "/tf_static")``: the log without a pose source)."""
    from readers.mcap_io import McapSource

    drop = set(topics)
    with LogWriter(out, overwrite=overwrite) as w:
        ids: dict[int, int] = {}  # input channel id -> output channel id, one for one
        for schema, channel, message in McapSource(src).iter_messages():
            if channel.topic in drop:
                continue
            if channel.id not in ids:
                sid = w.schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.mcap.register_channel(channel.topic, channel.message_encoding,
                                                          sid, dict(channel.metadata))
            w.write_raw(ids[channel.id], message.data, message.log_time, message.publish_time,
                        sequence=message.sequence)
    return Path(out)

