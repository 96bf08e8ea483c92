"""ROS bags as inputs: rosbag2 (sqlite3 or mcap storage) and ROS 1 `.bag`, read with `rosbags`.

`open_source(path)` is how every command opens an input log. An MCAP file is opened as it is.
A bag is converted, message for message, into a temporary MCAP (`convert_bag`) that is then read
as any other log: discovery, decoding, annotate's byte-for-byte copy and its chunk copy all stay
what they are for MCAP. The price is one extra write of the log's size, in `temp_dir` (annotate
passes the output's folder, which must hold the output anyway) or the system's temp folder; the
file goes when the source is closed, collected or the interpreter exits, also after an error.

What the converted MCAP keeps of a bag:
- every message: its topic, type (the schema's name), log time (the bag's receive time, also
  used as publish time) and serialized data exactly as the bag holds it: `cdr` for rosbag2,
  `ros1` for ROS 1 (a rosbag2 bag compressed per message or per file is decompressed first);
  sequence numbers count per channel from 0 (bags have none);
- the message definitions the bag carries as schemas (`ros2msg` / `ros2idl`, `ros1msg`); a
  rosbag2 bag written without them gets those of rosbags' type store for known types, an empty
  schema otherwise (the data is copied all the same);
- channel metadata: rosbag2's `offered_qos_profiles` (as YAML, as rosbag2's own MCAP storage
  writes it); ROS 1's `md5sum`, `callerid` and `latching`. Connections of one topic and type
  (several publishers of /tf in a ROS 1 bag) become one channel;
- the profile: `ros2` or `ros1`.
Not kept: the bag's own chunking and compression, rosbag2's split into files and its
metadata.yaml custom data, ROS 1 connection headers beyond the fields above.

A rosbag2 folder whose one storage file is an `.mcap` is that MCAP, read directly (no copy).
"""

from __future__ import annotations

import enum
import os
import sqlite3
import tempfile
import weakref
from pathlib import Path

import zstandard

from readers.mcap_io import McapSource
from readers.writer import Compression, LogWriter, owned_temp
from workbench.errors import CorruptLogError, DeterministicError, NotMcapError

__all__ = ["BagKind", "ConvertedSource", "convert_bag", "input_kind", "open_source"]

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_LARGE_MESSAGE_BYTES = 64 * 1024  # clouds get chunks of their own, as annotate's output does
_EXPECTED = "expected an MCAP log, a ROS 1 .bag, a rosbag2 folder or a rosbag2 .db3 file"


class BagKind(enum.Enum):
    MCAP = "mcap"  # not a bag: read as it is
    ROSBAG2 = "rosbag2"
    ROS1 = "ros1 bag"


def input_kind(path: str | os.PathLike) -> tuple[BagKind, Path]:
    """(what `path` is, the file or folder to read). By content, not by name, for files."""
    path = Path(path)
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise DeterministicError(f"{path} is a folder without a metadata.yaml: {_EXPECTED}")
        storage = sorted(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
        if len(storage) == 1 and storage[0].suffix == ".mcap":
            return BagKind.MCAP, storage[0]
        return BagKind.ROSBAG2, path
    if not path.is_file():
        return BagKind.MCAP, path  # McapSource says what is missing
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(_ROS1_MAGIC):
        return BagKind.ROS1, path
    if head.startswith(b"#ROSBAG V"):
        version = head[len(b"#ROSBAG V"):].split(b"\n")[0].decode("ascii", "replace")
        raise NotMcapError(f"{path} is a ROS 1 bag of format {version}; only format 2.0 (ROS "
                           f"since 2010) can be read: migrate it with `rosbag fix`")
    if head.startswith(_SQLITE_MAGIC):
        if path.suffix != ".db3":
            raise NotMcapError(f"{path} is an SQLite file; a rosbag2 sqlite3 storage file must "
                               f"be named *.db3")
        folder = path.parent  # the bag's folder, when this is its one file: QoS, compression
        if (folder / "metadata.yaml").is_file() and list(folder.glob("*.db3")) == [path]:
            return BagKind.ROSBAG2, folder
        return BagKind.ROSBAG2, path
    if head.startswith(_MCAP_MAGIC[:len(head)]) or path.suffix not in (".bag", ".db3"):
        return BagKind.MCAP, path  # McapSource checks the magic and says what it found
    what = "a ROS 1 bag" if path.suffix == ".bag" else "a rosbag2 sqlite3 file"
    magic = _ROS1_MAGIC if path.suffix == ".bag" else _SQLITE_MAGIC
    found = f"found {head!r}" if head else "the file is empty"
    raise NotMcapError(f"{path} is not {what}: expected the magic {magic!r}, {found}")


def open_source(path: str | os.PathLike, *, temp_dir: str | os.PathLike | None = None
                ) -> McapSource:
    """An input log opened for reading: an MCAP as it is, a bag as a `ConvertedSource`.

    Raises `NotMcapError` for a file that is neither, `CorruptLogError` for a bag that cannot
    be read. Close the source when done (`with open_source(p) as source:`)."""
    kind, target = input_kind(path)
    if kind is BagKind.MCAP:
        return McapSource(target)
    return ConvertedSource(target, kind, temp_dir=temp_dir)


class ConvertedSource(McapSource):
    """A bag converted into a temporary MCAP, read as one. `input_path` is the bag, `path` the
    temporary MCAP; `close()` removes it (so do garbage collection and interpreter exit).
    `temp_dir`: where it is written; the system's temp folder when None or not a writable
    folder. The file is `.<bag name>.mcap.<host>-<pid>.<random>.tmp`."""

    def __init__(self, bag: Path, kind: BagKind, *, temp_dir=None) -> None:
        if temp_dir is not None and not (os.path.isdir(temp_dir) and os.access(temp_dir, os.W_OK)):
            temp_dir = None
        # Named for its owner (`readers.writer.owned_temp`): the copy a killed run left behind
        # (SIGKILL, OOM) is removed by the next conversion of the same bag into this folder.
        name = owned_temp(Path(temp_dir or tempfile.gettempdir()) / f"{bag.name}.mcap")
        self._remove = weakref.finalize(self, _unlink, name)
        try:
            self.converted = convert_bag(bag, name, kind)
            super().__init__(name)
        except BaseException:
            self._remove()
            raise
        self.input_path = bag
        self.input_format = kind.value

    def close(self) -> None:
        self._remove()


def _unlink(name: str) -> None:
    Path(name).unlink(missing_ok=True)


def convert_bag(bag: str | os.PathLike, out: str | os.PathLike, kind: BagKind) -> int:
    """Write the messages of `bag` into the MCAP `out` (replaced); returns how many.

    Raises `CorruptLogError` when rosbags cannot read the bag (the message says why)."""
    bag = Path(bag)
    if kind is BagKind.ROS1:
        from rosbags.rosbag1 import Reader, ReaderError
    else:
        from rosbags.rosbag2 import Reader, ReaderError
    try:
        with Reader(bag) as reader:
            with LogWriter(out, compression=_compression(reader, kind), overwrite=True,
                           profile="ros1" if kind is BagKind.ROS1 else "ros2",
                           separate_large_bytes=_LARGE_MESSAGE_BYTES) as w:
                return _copy(reader, w, kind)
    except (ReaderError, sqlite3.Error, _apsw_error(), zstandard.ZstdError, EOFError) as e:
        raise CorruptLogError(f"{bag}: cannot read the {kind.value}: {e}") from None


def _apsw_error() -> type[Exception]:
    try:  # rosbags reads sqlite3 storage through apsw, whose errors are its own
        import apsw
    except ImportError:  # pragma: no cover - a dependency of rosbags
        return sqlite3.Error
    return apsw.Error


def _compression(reader, kind: BagKind) -> Compression:
    """The bag's own: annotate's output follows its input's chunks (bz2 has no MCAP codec, so
    a bz2 bag gets zstd)."""
    if kind is BagKind.ROS1:
        from rosbags.rosbag1.reader import decompressors

        names = {fn: name for name, fn in decompressors.items()}
        used = {names.get(c.decompressor, "") for c in reader.chunks.values()}
        if "lz4" in used:
            return Compression.LZ4
        return Compression.ZSTD if "bz2" in used else Compression.NONE
    return Compression.ZSTD if reader.compression_format else Compression.NONE


def _copy(reader, w: LogWriter, kind: BagKind) -> int:
    channels: dict[tuple[str, str], int] = {}
    by_connection: dict[int, int] = {}
    for conn in reader.connections:
        key = (conn.topic, conn.msgtype)
        if key not in channels:
            channels[key] = _channel(w, conn, kind,
                                     [c for c in reader.connections
                                      if (c.topic, c.msgtype) == key])
        by_connection[conn.id] = channels[key]
    n = 0
    for conn, t_ns, data in reader.messages():
        w.write_raw(by_connection[conn.id], data, t_ns, t_ns)
        n += 1
    return n


def _channel(w: LogWriter, conn, kind: BagKind, same: list) -> int:
    from rosbags.interfaces import MessageDefinitionFormat

    if kind is BagKind.ROS1:
        # rosbags names ROS 1 types the ROS 2 way (sensor_msgs/msg/PointCloud2)
        name, encoding, data = conn.msgtype.replace("/msg/", "/"), "ros1msg", conn.msgdef.data
        meta = {"md5sum": conn.digest}
        callerids = [c.ext.callerid for c in same if c.ext.callerid]
        if callerids:
            meta["callerid"] = callerids[0]
        if any(c.ext.latching for c in same):
            meta["latching"] = "1"
        message_encoding = "ros1"
    else:
        name, message_encoding = conn.msgtype, conn.ext.serialization_format
        fmt, data = conn.msgdef.format, conn.msgdef.data
        if fmt is MessageDefinitionFormat.NONE:
            fmt, data = _known_definition(conn.msgtype)
        encoding = "ros2idl" if fmt is MessageDefinitionFormat.IDL else "ros2msg"
        meta = {}
        if conn.ext.offered_qos_profiles:
            from rosbags.rosbag2.metadata import dump_qos_v8

            meta["offered_qos_profiles"] = dump_qos_v8(conn.ext.offered_qos_profiles)
    sid = w.schema(name, encoding, data.encode())
    return w.mcap.register_channel(topic=conn.topic, message_encoding=message_encoding,
                                   schema_id=sid, metadata=meta)


def _known_definition(msgtype: str):
    """(format, text) of a ROS 2 type from rosbags' type store; MSG with empty text if unknown."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_typestore

    store = _STORE.get("ros2") or _STORE.setdefault("ros2", get_typestore(Stores.LATEST))
    try:
        text, _ = store.generate_msgdef(msgtype, ros_version=2)
    except Exception:  # rosbags raises its own errors, and KeyError, for a type it lacks
        text = ""
    return MessageDefinitionFormat.MSG, text


_STORE: dict = {}
