"""The indexed reading path: chunks found through the summary's chunk indexes, each read once,
decompressed and CRC-checked, their messages yielded in log-time order.

It stands in for the stock `SeekingReader.iter_messages()` with `validate_crcs=True` under
`McapSource`, with the same order and filters, because that one is slow in three ways:
- it checks CRCs with zlib (2-5 GB/s here); this path uses `_mcap_scan.crc32` (ISA-L, ~13 GB/s).
  With zlib, checking an uncompressed chunk took longer than reading it;
- it decompresses each chunk into fresh memory (`lz4.frame.decompress` twice over: a buffer, then
  a copy); here chunks are decompressed into reused buffers (`readers._chunk_memory`: fresh
  multi-MB buffers cost a page fault per 4 KiB, as much as the decompression itself);
- it copies each payload twice after reading it (chunk data, then the message). Here an
  uncompressed chunk is read record by record, so a payload goes from the file straight into its
  own `bytes`; a compressed chunk's payloads are one copy out of the decompressed buffer.

Views (`views`: channel ids whose payloads may stay where they lie; the sweep reader asks this
for its cloud topic, whose payloads are large and read once): such a payload is a read-only
`memoryview`, equal to the bytes, into the chunk's buffer (a pooled buffer the chunk was read or
decompressed into, reused only once no view of it lives), so it is never copied again. Nothing
is ever mapped: see `ChunkReader` for why (a file truncated while it is read).

Order (the stock reader's, and the recovery path's): (log_time, chunk offset, place in chunk),
with a heap over chunks and their messages, so memory holds only the chunks that overlap in time.
Damage (short read, a length past the chunk, a failed decompression or CRC, an unknown channel)
raises `ChunkError` before any message of that chunk is yielded, so the caller can resume on the
scan path without yielding anything twice.
"""

from __future__ import annotations

import heapq
import os
from typing import IO, Iterable, Iterator

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Message, Schema

from readers._chunk_memory import BufferPool, DecompressError, decompress_into
from readers._mcap_scan import MESSAGE_HEADER, RECORD_HEADER, crc32, parse_chunk_header
from readers._prefetch import prefetch

__all__: list[str] = []  # private to readers.mcap_io

_MSG_HEAD = 9 + MESSAGE_HEADER.size  # record header + channel_id, sequence, log_time, publish_time
_NO_VIEWS: frozenset[int] = frozenset()
_READ_AHEAD_CHUNKS = 2  # chunks read ahead of the merge (each up to the writer's chunk size)


class ChunkError(McapError):
    """A chunk that cannot be read as its chunk index describes it."""


def select_chunks(chunk_indexes: Iterable[ChunkIndex], channel_ids: set[int] | None,
                  start_ns: int | None, end_ns: int | None) -> list[ChunkIndex]:
    """The chunks that may hold wanted messages (the stock `_chunks_matching_topics` rule: a
    chunk without message indexes may hold anything)."""
    out = []
    for ci in chunk_indexes:
        if (start_ns is not None and ci.message_end_time < start_ns) or \
                (end_ns is not None and ci.message_start_time >= end_ns):
            continue
        if channel_ids is None or not ci.message_index_offsets or \
                not channel_ids.isdisjoint(ci.message_index_offsets):
            out.append(ci)
    return out


def iter_indexed(
    f: IO[bytes], chunk_indexes: list[ChunkIndex], schemas: dict[int, Schema],
    channels: dict[int, Channel], topics: Iterable[str] | None, start_ns: int | None,
    end_ns: int | None, views: frozenset[int] = _NO_VIEWS, read_ahead: bool = False,
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """(schema, channel, message) in log-time order, [start_ns, end_ns), from the summary's
    channels and schemas (those inside chunks are ignored, as the stock reader does).
    Payloads on the channel ids in `views` may be read-only memoryviews (module docstring).

    With `read_ahead`, chunks are read, decompressed and CRC-checked in a thread, a few ahead
    of the merge (which stays here): whole chunks cross between the threads, not messages,
    so the two meet a few times per chunk and the thread's work is long calls that release
    the GIL. A chunk's failure is raised here, where its messages would have come.
    """
    wanted = None if topics is None else \
        {cid for cid, ch in channels.items() if ch.topic in frozenset(topics)}
    # The heap pops chunk entries in (start time, offset) order: the order they are read in.
    chunks = sorted(select_chunks(chunk_indexes, wanted, start_ns, end_ns),
                    key=lambda ci: (ci.message_start_time, ci.chunk_start_offset))
    heap: list = [(ci.message_start_time, ci.chunk_start_offset, -1, ci) for ci in chunks]
    heapq.heapify(heap)
    reader = ChunkReader(f, views)
    loaded = (reader.messages(ci) for ci in chunks)
    if read_ahead:
        loaded = prefetch(loaded, depth=_READ_AHEAD_CHUNKS)
    try:
        while heap:
            _, offset, k, item = heapq.heappop(heap)
            if k >= 0:
                yield item
                continue
            for k, msg in enumerate(next(loaded)):
                if (wanted is not None and msg.channel_id not in wanted) or \
                        (start_ns is not None and msg.log_time < start_ns) or \
                        (end_ns is not None and msg.log_time >= end_ns):
                    continue
                channel = channels.get(msg.channel_id)
                if channel is None:
                    raise ChunkError(f"chunk at byte {offset}: a message on channel "
                                     f"{msg.channel_id}, which the summary does not define")
                schema = schemas.get(channel.schema_id) if channel.schema_id != 0 else None
                heapq.heappush(heap, (msg.log_time, offset, k, (schema, channel, msg)))
    finally:
        loaded.close()


class ChunkReader:
    """Reads the chunks of one open file, each after checking its CRC (`messages`).

    Every byte is read with `pread` into memory this reader owns (never a map of the file), so
    a file that another process truncates while it is read gives short reads, hence a
    `ChunkError`, and never a SIGBUS: touching a mapped page past a file's new end kills the
    process, and payload views live on in the caller long after the read.
    """

    def __init__(self, f: IO[bytes], views: frozenset[int] = _NO_VIEWS) -> None:
        self._f = f
        self._views = views
        self._zstd = zstandard.ZstdDecompressor()
        self._pool = BufferPool()
        self._input = np.empty(0, np.uint8)  # compressed zstd data, reused: dead once inflated
        try:
            self._fd: int | None = f.fileno()
        except (OSError, AttributeError, ValueError):  # not a real file: seek + read
            self._fd = None

    def messages(self, ci: ChunkIndex) -> list[Message]:
        """The messages of one chunk, in file order, after its CRC has been checked."""
        where = f"chunk at byte {ci.chunk_start_offset}"
        head_size = 9 + 32 + len(ci.compression.encode()) + 8
        head = self._read_bytes(ci.chunk_start_offset, head_size)
        hdr = parse_chunk_header(memoryview(head)[9:])
        opcode, length = RECORD_HEADER.unpack_from(head) if len(head) >= 9 else (None, None)
        if hdr is None or opcode != Opcode.CHUNK or length != ci.chunk_length - 9 or \
                (hdr.compression, hdr.data_length, hdr.uncompressed_size) != \
                (ci.compression, ci.compressed_size, ci.uncompressed_size):
            raise ChunkError(f"{where}: its header disagrees with its chunk index")
        start, size = ci.chunk_start_offset + head_size, hdr.data_length
        if hdr.compression == "":
            if not self._views:
                self._f.seek(start)
                messages, crc = _read_plain(self._f, size, where)
                self._check_crc(hdr.uncompressed_crc, crc, where)
                return messages
            content = self._pool.take(size)
            crc = self._read_into(content, start, where, crc=hdr.uncompressed_crc != 0)
            self._check_crc(hdr.uncompressed_crc, crc, where)
        else:
            if hdr.compression == "lz4":  # it copies input it cannot use yet: feed it pieces
                data = _FileRange(self, start, size)
            else:  # zstd: fastest from one buffer (measured against pieces of 128 kB..4 MB)
                if self._input.size < size:
                    self._input = np.empty(size, np.uint8)
                data = memoryview(self._input[:size])
                self._read_into(data, start, where, crc=False)
            content = self._pool.take(hdr.uncompressed_size)
            try:
                decompress_into(hdr.compression, data, content, self._zstd)
            except DecompressError as exc:
                raise ChunkError(f"{where}: {exc}") from None
            if hdr.uncompressed_crc != 0:
                self._check_crc(hdr.uncompressed_crc, crc32(content), where)
        return _parse_messages(content, where, self._views)

    def _read_bytes(self, offset: int, n: int) -> bytes:
        if self._fd is not None:
            return os.pread(self._fd, n, offset)
        self._f.seek(offset)
        return self._f.read(n)

    def _read_into(self, into, offset: int, where: str, crc: bool = True) -> int:
        """Fill `into` from the file at `offset`; returns the CRC-32 of its bytes (0 without
        `crc`). One read and one CRC call for the whole chunk, each releasing the GIL: every
        call is a point where this thread may wait for the GIL (a CRC checked piece by piece
        while in cache was measured slower, not faster)."""
        view, n = memoryview(into), 0
        size = len(view)
        while n < size:  # a regular file reads short only at its end (or on a signal)
            got = os.preadv(self._fd, [view[n:]], offset + n) if self._fd is not None else \
                self._seek_readinto(view[n:], offset + n)
            if not got:
                raise ChunkError(f"{where}: the file ends inside its data (byte {offset + n} "
                                 f"of a chunk ending at {offset + size}): was it cut short "
                                 f"while being read?")
            n += got
        return crc32(view) if crc else 0

    def _seek_readinto(self, piece: memoryview, offset: int) -> int:
        self._f.seek(offset)
        return self._f.readinto(piece) or 0

    @staticmethod
    def _check_crc(stored: int, crc: int, where: str) -> None:
        if stored != 0 and crc != stored:
            raise ChunkError(f"{where}: CRC mismatch (stored {stored:#010x}, computed "
                             f"{crc:#010x})")


class _FileRange:
    """`read(n)` over the bytes [start, start + size) of a chunk reader's file (what the
    decompressors pull compressed data from: a piece at a time, each inflated while in cache,
    instead of one copy of the whole compressed chunk first). Reads past the end give b""."""

    def __init__(self, reader: ChunkReader, start: int, size: int) -> None:
        self._reader, self._pos, self._end = reader, start, start + size

    def read(self, n: int = -1) -> bytes:
        n = self._end - self._pos if n < 0 else min(n, self._end - self._pos)
        data = self._reader._read_bytes(self._pos, n) if n > 0 else b""
        self._pos += len(data)
        return data


def _parse_messages(content, where: str, views: frozenset[int] = _NO_VIEWS) -> list[Message]:
    """Messages of a chunk's records; payloads on `views` channels stay read-only views."""
    view = memoryview(content).toreadonly()
    pos, n = 0, len(view)
    out = []
    while pos < n:
        if pos + 9 > n:
            raise ChunkError(f"{where}: a record header is cut off at byte {pos} of {n}")
        opcode, length = RECORD_HEADER.unpack_from(view, pos)
        end = pos + 9 + length
        if end > n:
            raise ChunkError(f"{where}: a record of {length} bytes at byte {pos} runs past its "
                             f"{n} bytes")
        if opcode == Opcode.MESSAGE:
            _check_message_length(length, where)
            channel_id, sequence, log_time, publish_time = MESSAGE_HEADER.unpack_from(view, pos + 9)
            data = view[pos + _MSG_HEAD:end]
            out.append(Message(channel_id=channel_id, log_time=log_time,
                               data=data if channel_id in views else bytes(data),
                               publish_time=publish_time, sequence=sequence))
        pos = end
    return out


def _read_plain(f: IO[bytes], size: int, where: str) -> tuple[list[Message], int]:
    """Messages of an uncompressed chunk whose records start at `f`'s position, and the CRC of
    its `size` bytes. Each payload is one `f.read`, so it is never copied again."""
    read = f.read
    out, crc, left = [], 0, size
    while left:
        head = read(9)
        if left < 9 or len(head) != 9:
            raise ChunkError(f"{where}: a record header is cut off")
        opcode, length = RECORD_HEADER.unpack(head)
        if length > left - 9:
            raise ChunkError(f"{where}: a record of {length} bytes runs past its data")
        crc = crc32(head, crc)
        if opcode == Opcode.MESSAGE:
            _check_message_length(length, where)
            mhead, data = read(MESSAGE_HEADER.size), read(length - MESSAGE_HEADER.size)
            if len(mhead) + len(data) != length:
                raise ChunkError(f"{where}: the file ends inside a message")
            crc = crc32(data, crc32(mhead, crc))
            out.append(_message(head + mhead, data))
        else:
            body = read(length)
            if len(body) != length:
                raise ChunkError(f"{where}: the file ends inside a record")
            crc = crc32(body, crc)
        left -= 9 + length
    return out, crc


def _check_message_length(length: int, where: str) -> None:
    if length < MESSAGE_HEADER.size:
        raise ChunkError(f"{where}: a message record of {length} bytes; expected at least "
                         f"{MESSAGE_HEADER.size} (the message header)")


def _message(head, data) -> Message:
    """A Message from its record header + message header (31 bytes) and its payload."""
    channel_id, sequence, log_time, publish_time = MESSAGE_HEADER.unpack_from(head, 9)
    return Message(channel_id=channel_id, log_time=log_time,
                   data=data if isinstance(data, bytes) else bytes(data),
                   publish_time=publish_time, sequence=sequence)
