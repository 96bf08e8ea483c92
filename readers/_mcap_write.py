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
Differences: a compression level; chunk CRCs with ISA-L when installed (~5x zlib); a message's
data may be given as parts (e.g. a serialised protobuf head and a numpy array's buffer), which
are copied once, into the chunk, and not joined before; one copy of a chunk's content instead
of three, its large parts copied by numpy, which releases the GIL (bytes.join holds it), so a
writer thread does not stall the threads beside it.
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
    Not thread-safe: one writer thread at a time (the compressor is reused).
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int = 1024 * 1024, codec: str = "zstd",
                 level: int | None = None) -> None:
        if codec not in ("", *CODECS):
            raise ValueError(f"codec must be '', 'lz4' or 'zstd', got {codec!r}")
        self._stream = stream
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

    def _content(self) -> np.ndarray:
        """The chunk's records one after the other, in the reused buffer (a view of it). Runs of
        small parts are joined (fast per part), large parts copied by numpy (GIL released)."""
        if len(self._buffer) < self._size:
            self._buffer = np.empty(max(self._size, 2 * len(self._buffer)), np.uint8)
        content, at, small = self._buffer[:self._size], 0, []

        def put(part) -> None:
            nonlocal at
            view = _u8(part)
            content[at:at + len(view)] = view
            at += len(view)

        for part in self._parts:
            if nbytes(part) < _LARGE_PART:
                small.append(part)
                continue
            if small:
                put(b"".join(small))
                small = []
            put(part)
        if small:
            put(b"".join(small))
        assert at == self._size, (at, self._size)
        return content

    def _finish_chunk(self) -> None:
        if self._messages == 0:  # as mcap: schema/channel records wait for a message
            return
        content = self._content()
        data = content if self._compress is None else self._compress(content)
        codec = self._codec.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(codec) + 8 + len(data)
        head = (_CHUNK_HEAD.pack(Opcode.CHUNK, length, self._start, self._end, len(content),
                                 crc32(content))
                + struct.pack("<I", len(codec)) + codec + struct.pack("<Q", len(data)))
        chunk_start = self._pos
        self._write(head)
        self._write(data)
        b = RecordBuilder()
        offsets = {}
        for channel_id, records in self._index.items():
            offsets[channel_id] = self._pos + b.count
            MessageIndex(channel_id=channel_id, records=records).write(b)
        index_length = b.count
        self._write(b.end())
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._start, message_end_time=self._end,
            chunk_start_offset=chunk_start, chunk_length=9 + length,
            message_index_offsets=offsets, message_index_length=index_length,
            compression=self._codec, compressed_size=len(data), uncompressed_size=len(content)))
        self._stats.chunk_count += 1
        self._new_chunk()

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

    # -- the mcap.writer.Writer API ----------------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = schema
        self._stats.schema_count += 1
        self._add_to_chunk(self._record_bytes(schema))
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel_id = len(self._channels) + 1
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

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        att = Attachment(create_time=create_time, log_time=log_time, name=name,
                         media_type=media_type, data=data)
        offset, length = self._write_record(att)
        self._stats.attachment_count += 1
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self._stats.metadata_count += 1
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def flush(self) -> None:
        """Ends the chunk in progress (if it holds a message) and flushes the stream."""
        self._finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Writes the data end, the summary and the footer; the stream stays open."""
        self._finish_chunk()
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
