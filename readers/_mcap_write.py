"""A chunked MCAP writer with a compression level (what `readers.writer.LogWriter` writes with).

Why not mcap's own `Writer`: mcap 1.6 (the latest release) compresses every zstd chunk with
`zstandard.compress(data)`, i.e. at level 3, with no option and no hook; at level 3 zstd costs
~42 ms per annotated 130k-point frame (12 MB), level 1 ~23 ms for a 6 % larger file. Its
chunk path also copies each chunk three times (BytesIO, getvalue, the chunk record) and checks
CRCs with zlib.

This class writes the same file that `mcap.writer.Writer(index_types=IndexType.ALL,
enable_crcs=True)` writes, record for record: the same API subset (`start`, `register_schema`,
`register_channel`, `add_message`, `add_attachment`, `add_metadata`, `flush`, `finish`), the
same chunking rule (a chunk ends once it holds more than `chunk_size` bytes, schemas and
channels go into the chunk being built), message indexes after each chunk, and a summary with
schemas, channels, statistics, chunk/attachment/metadata indexes and summary offsets. Records
are built with mcap's own record classes (`mcap.records`: the specification's layouts), except
the two hot ones, Message and Chunk, whose fixed headers are packed here (same layout).
Additions: `add_chunk` writes a finished chunk (e.g. one copied from the input, compressed
bytes and message indexes as they are) with its index and statistics; schemas and channels may
be given their ids (a copy keeps its input's); `background` compresses and writes chunks in a
thread of their own. Differences: a compression level; chunk CRCs with ISA-L when installed
(~5x zlib); a message's data may be given as parts (e.g. a serialised protobuf head and a numpy
array's buffer), which are copied once, into the chunk, and not joined before; one copy of a
chunk's content instead of three, its large parts copied by numpy, which releases the GIL
(bytes.join holds it), so a writer thread does not stall the threads beside it.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import IO

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    MessageIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from readers._io_thread import JobThread

try:
    from isal.isal_zlib import crc32  # same signature as zlib.crc32
except ImportError:  # pragma: no cover - isal is a dependency of readers
    from zlib import crc32

__all__ = ["CODECS", "ChunkedMcapWriter", "nbytes"]

MAGIC = b"\x89MCAP0\r\n"
# Message: opcode u8, length u64, channel_id u16, sequence u32, log_time u64, publish_time u64.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 2 + 4 + 8 + 8
# Chunk: opcode u8, length u64, start u64, end u64, uncompressed size u64, uncompressed crc u32.
_CHUNK_HEAD = struct.Struct("<BQQQQI")

# codec -> (default level, lowest, highest). zstd accepts negative ("fast") levels; an lz4
# frame level of 0-2 is its fast mode, 3-16 the slower high-compression mode.
CODECS = {"zstd": (3, -(1 << 17), 22), "lz4": (0, 0, 16)}


_LARGE_PART = 64 * 1024  # parts at least this large are copied by numpy, smaller ones joined


def nbytes(data) -> int:
    """Size of a message's data: bytes-like, or a list / tuple of bytes-like parts."""
    if isinstance(data, (list, tuple)):
        return sum(nbytes(p) for p in data)
    if isinstance(data, bytes):
        return len(data)
    return data.nbytes if isinstance(data, np.ndarray) else memoryview(data).nbytes


def _u8(part) -> np.ndarray:
    """A part's bytes as a flat uint8 array (a view: no copy)."""
    if isinstance(part, np.ndarray):
        assert part.flags.c_contiguous, "message parts must be C-contiguous"
        return part.reshape(-1).view(np.uint8)
    return np.frombuffer(part, np.uint8)


def _new_id(taken: dict, wanted: int | None, what: str) -> int:
    """`wanted` if free (an id of a copied file), else a ValueError; None: one above the largest
    so far (1, 2, 3... as mcap's Writer when no id is given)."""
    if wanted is None:
        return max(taken, default=0) + 1
    if not isinstance(wanted, int) or not 1 <= wanted <= 0xFFFF or wanted in taken:
        raise ValueError(f"{what} id {wanted!r} is taken or outside 1..65535")
    return wanted


def _compressor(codec: str, level: int | None):
    if codec == "":
        return None
    default, lo, hi = CODECS[codec]
    level = default if level is None else level
    if not lo <= level <= hi:
        raise ValueError(f"{codec} compression level must be in [{lo}, {hi}], got {level}")
    if codec == "zstd":
        return zstandard.ZstdCompressor(level=level).compress  # reused: no context per chunk
    return lambda data: lz4.frame.compress(data, compression_level=level)


class ChunkedMcapWriter:
    """MCAP writer for `stream`, chunked, fully indexed, with CRCs; `codec` "", "lz4" or "zstd".

    `level`: the codec's compression level (`CODECS`; None: its default, zstd 3 as mcap's).
    `background`: finished chunks are assembled, compressed, CRC-checked and written in a
    thread of their own (`_run`), so the caller goes on building the next chunk meanwhile;
    `finish` waits for them, `close` stops that thread. Not thread-safe otherwise: one caller
    thread at a time (the compressor and the content buffer belong to the writing thread).
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = 1024 * 1024, codec: str = "zstd",
                 level: int | None = None, background: bool = False) -> None:
        if codec not in ("", *CODECS):
            raise ValueError(f"codec must be '', 'lz4' or 'zstd', got {codec!r}")
        self._stream = stream
        self._background = background
        self._io: JobThread | None = None
        self._pos = 0  # bytes written so far: record offsets for the indexes
        self._chunk_size = chunk_size
        self._codec = codec
        self._compress = _compressor(codec, level)
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._buffer = np.empty(0, np.uint8)  # a chunk's content, reused from chunk to chunk
        self._stats = Statistics(attachment_count=0, channel_count=0,
                                 channel_message_counts=defaultdict(int), chunk_count=0,
                                 message_count=0, metadata_count=0, message_start_time=0,
                                 message_end_time=0, schema_count=0)
        self._new_chunk()

    # -- the chunk being built ---------------------------------------------------------------
    def _new_chunk(self) -> None:
        self._parts: list = []  # record bytes (and message payloads), in order
        self._size = 0
        self._index: dict[int, list[tuple[int, int]]] = {}  # channel -> [(log_time, offset)]
        self._start = self._end = 0
        self._messages = 0

    def _add_to_chunk(self, *parts, size: int | None = None) -> None:
        self._parts.extend(parts)
        self._size += sum(map(len, parts)) if size is None else size
        if self._size > self._chunk_size:
            self._finish_chunk()

    def _content(self, parts: list, size: int) -> np.ndarray:
        """A chunk's records one after the other, in the reused buffer (a view of it). Runs of
        small parts are joined (fast per part), large parts copied by numpy (GIL released)."""
        if len(self._buffer) < size:
            self._buffer = np.empty(max(size, 2 * len(self._buffer)), np.uint8)
        content, at, small = self._buffer[:size], 0, []

        def put(part) -> None:
            nonlocal at
            view = _u8(part)
            content[at:at + len(view)] = view
            at += len(view)

        for part in parts:
            if nbytes(part) < _LARGE_PART:
                small.append(part)
                continue
            if small:
                put(b"".join(small))
                small = []
            put(part)
        if small:
            put(b"".join(small))
        assert at == size, (at, size)
        return content

    def _finish_chunk(self) -> None:
        if self._messages == 0:  # as mcap: schema/channel records wait for a message
            return
        chunk = (self._parts, self._size, self._index, self._start, self._end)
        self._new_chunk()
        self._run(self._write_chunk, *chunk)

    def _write_chunk(self, parts: list, size: int, index: dict, start: int, end: int) -> None:
        content = self._content(parts, size)
        data = content if self._compress is None else self._compress(content)
        codec = self._codec.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(codec) + 8 + len(data)
        head = (_CHUNK_HEAD.pack(Opcode.CHUNK, length, start, end, len(content), crc32(content))
                + struct.pack("<I", len(codec)) + codec + struct.pack("<Q", len(data)))
        chunk_start = self._pos
        self._write(head)
        self._write(data)
        b = RecordBuilder()
        offsets = {}
        for channel_id, records in index.items():
            offsets[channel_id] = self._pos + b.count
            MessageIndex(channel_id=channel_id, records=records).write(b)
        index_length = b.count
        self._write(b.end())
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end,
            chunk_start_offset=chunk_start, chunk_length=9 + length,
            message_index_offsets=offsets, message_index_length=index_length,
            compression=self._codec, compressed_size=len(data), uncompressed_size=len(content)))
        self._stats.chunk_count += 1

    # -- where the file is written -----------------------------------------------------------
    def _run(self, fn, *args) -> None:
        """`fn(*args)` (a write to the stream) now, or with `background` in the I/O thread, in
        order. That thread starts from the first thread that ends a chunk and inherits its CPUs
        and priority (annotate's writer thread: see `workbench.annotate._placement`)."""
        if not self._background:
            fn(*args)
            return
        if self._io is None:
            self._io = JobThread(name="mcap-writer-io")
        self._io.submit(fn, *args)

    def _sync(self) -> None:
        """Waits for the I/O thread's queued writes (raising their error, if any)."""
        if self._io is not None:
            self._io.drain()

    def close(self) -> None:
        """Stops the I/O thread, dropping the writes not yet done (`finish` first to keep them);
        idempotent. Call before closing the stream."""
        if self._io is not None:
            self._io.close(abort=True)
            self._io = None

    def _write(self, data) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def _write_record(self, record) -> tuple[int, int]:
        """Writes one record outside the chunks; returns its (offset, length)."""
        b = RecordBuilder()
        record.write(b)
        offset, data = self._pos, b.end()
        self._write(data)
        return offset, len(data)

    @staticmethod
    def _record_bytes(record) -> bytes:
        b = RecordBuilder()
        record.write(b)
        return b.end()

    @property
    def schema_ids(self) -> frozenset[int]:
        return frozenset(self._schemas)

    @property
    def channel_ids(self) -> frozenset[int]:
        return frozenset(self._channels)

    # -- the mcap.writer.Writer API ----------------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        self._sync()
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes,
                        schema_id: int | None = None) -> int:
        """`schema_id`: a given id (a copy keeping its input's ids); None: the next free one."""
        schema_id = _new_id(self._schemas, schema_id, "schema")
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = schema
        self._stats.schema_count += 1
        self._add_to_chunk(self._record_bytes(schema))
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None,
                         channel_id: int | None = None) -> int:
        """`channel_id`: a given id (as `register_schema`); None: the next free one."""
        channel_id = _new_id(self._channels, channel_id, "channel")
        channel = Channel(id=channel_id, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels[channel_id] = channel
        self._stats.channel_count += 1
        self._add_to_chunk(self._record_bytes(channel))
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data, publish_time: int,
                    sequence: int = 0) -> None:
        """`data`: bytes-like, or a list / tuple of bytes-like parts (C-contiguous buffers) that
        are the message's data one after the other; they must not change until the chunk ends."""
        parts = tuple(data) if isinstance(data, (list, tuple)) else (data,)
        size = nbytes(parts)
        s = self._stats
        s.message_start_time = log_time if s.message_count == 0 else min(log_time,
                                                                         s.message_start_time)
        s.message_end_time = max(log_time, s.message_end_time)
        s.channel_message_counts[channel_id] += 1
        s.message_count += 1
        self._start = log_time if self._messages == 0 else min(self._start, log_time)
        self._end = max(self._end, log_time)
        self._index.setdefault(channel_id, []).append((log_time, self._size))
        self._messages += 1
        head = _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + size, channel_id, sequence,
                                  log_time, publish_time)
        self._add_to_chunk(head, *parts, size=len(head) + size)

    def add_chunk(self, record, message_indexes, *, start: int, end: int, compression: str,
                  compressed_size: int, uncompressed_size: int,
                  index_offsets: dict[int, int], counts: dict[int, int]) -> None:
        """Writes a finished chunk record (opcode and length included) and its message index
        records as they are, e.g. copied from another file, with their chunk index and
        statistics. `index_offsets`: channel id -> offset of its message index record inside
        `message_indexes`; `counts`: messages per channel in the chunk; `start`/`end`: its
        message time range. The chunk's channels must be registered here; the chunk being
        built is not touched (it is written when it ends, as always)."""
        if not counts:
            raise ValueError("a copied chunk must hold messages (counts is empty)")
        unknown = set(counts) - set(self._channels)
        if unknown:
            raise ValueError(f"copied chunk uses unregistered channels {sorted(unknown)}")
        self._run(self._write_copied_chunk, record, message_indexes, start, end, compression,
                  compressed_size, uncompressed_size, dict(index_offsets))
        st = self._stats
        n = sum(counts.values())
        st.message_start_time = start if st.message_count == 0 else min(start,
                                                                         st.message_start_time)
        st.message_end_time = max(end, st.message_end_time)
        st.message_count += n
        for cid, k in counts.items():
            st.channel_message_counts[cid] += k

    def _write_copied_chunk(self, record, message_indexes, start, end, compression,
                            compressed_size, uncompressed_size, index_offsets) -> None:
        chunk_start = self._pos
        self._write(record)
        index_start = self._pos
        self._write(message_indexes)
        self._stats.chunk_count += 1
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_start,
            chunk_length=index_start - chunk_start,
            message_index_offsets={cid: index_start + at for cid, at in index_offsets.items()},
            message_index_length=self._pos - index_start, compression=compression,
            compressed_size=compressed_size, uncompressed_size=uncompressed_size))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        att = Attachment(create_time=create_time, log_time=log_time, name=name,
                         media_type=media_type, data=data)
        self._sync()
        offset, length = self._write_record(att)
        self._stats.attachment_count += 1
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._sync()
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self._stats.metadata_count += 1
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def flush(self) -> None:
        """Ends the chunk in progress (if it holds a message) and flushes the stream (with
        `background`: in order, in the I/O thread, without waiting for it)."""
        self._finish_chunk()
        self._run(self._stream.flush)

    def finish(self) -> None:
        """Writes the data end, the summary and the footer; the stream stays open."""
        self._finish_chunk()
        self._sync()
        self.close()
        self._write_record(DataEnd(data_section_crc=0))  # 0: not computed, as mcap's default
        summary_start = self._pos
        b = RecordBuilder()
        offsets = []
        groups = ((Opcode.SCHEMA, self._schemas.values()),
                  (Opcode.CHANNEL, self._channels.values()),
                  (Opcode.STATISTICS, [self._stats]),
                  (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes))
        for opcode, records in groups:
            start = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=b.count - start))
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                     summary_offset_start), crc)
        self._write(summary)
        self._write_record(Footer(summary_start=summary_start,
                                  summary_offset_start=summary_offset_start, summary_crc=crc))
        self._write(MAGIC)
