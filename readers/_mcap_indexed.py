"""The indexed reading path: chunks found through the summary's chunk indexes, each read once,
decompressed and CRC-checked, their messages yielded in log-time order.

It stands in for the stock `SeekingReader.iter_messages()` with `validate_crcs=True` under
`McapSource`, with the same order and filters, because that one is slow in two ways:
- it checks CRCs with zlib (2-5 GB/s here); this path uses `_mcap_scan.crc32` (ISA-L, ~13 GB/s).
  With zlib, checking an uncompressed chunk took longer than reading it;
- it copies each payload twice after reading it (chunk data, then the message). Here an
  uncompressed chunk is read record by record, so a payload goes from the file straight into its
  own `bytes`; a compressed chunk's payloads are one copy out of the decompressed buffer.

Order (the stock reader's, and the recovery path's): (log_time, chunk offset, place in chunk),
with a heap over chunks and their messages, so memory holds only the chunks that overlap in time.
Damage (short read, a length past the chunk, a failed decompression or CRC, an unknown channel)
raises `ChunkError` before any message of that chunk is yielded, so the caller can resume on the
scan path without yielding anything twice.
"""

from __future__ import annotations

import heapq
from typing import IO, Iterable, Iterator

import lz4.frame
import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Message, Schema

from readers._mcap_scan import MESSAGE_HEADER, RECORD_HEADER, crc32, parse_chunk_header

__all__: list[str] = []  # private to readers.mcap_io

_MSG_HEAD = 9 + MESSAGE_HEADER.size  # record header + channel_id, sequence, log_time, publish_time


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
    end_ns: int | None,
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """(schema, channel, message) in log-time order, [start_ns, end_ns), from the summary's
    channels and schemas (those inside chunks are ignored, as the stock reader does)."""
    wanted = None if topics is None else \
        {cid for cid, ch in channels.items() if ch.topic in frozenset(topics)}
    heap: list = [(ci.message_start_time, ci.chunk_start_offset, -1, ci)
                  for ci in select_chunks(chunk_indexes, wanted, start_ns, end_ns)]
    heapq.heapify(heap)
    zstd = zstandard.ZstdDecompressor()
    while heap:
        _, offset, k, item = heapq.heappop(heap)
        if k >= 0:
            yield item
            continue
        for k, msg in enumerate(read_chunk_messages(f, item, zstd)):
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


def read_chunk_messages(f: IO[bytes], ci: ChunkIndex,
                        zstd: zstandard.ZstdDecompressor) -> list[Message]:
    """The messages of one chunk, in file order, after its CRC has been checked."""
    where = f"chunk at byte {ci.chunk_start_offset}"
    head_size = 9 + 32 + len(ci.compression.encode()) + 8
    f.seek(ci.chunk_start_offset)
    head = f.read(head_size)
    hdr = parse_chunk_header(memoryview(head)[9:])
    opcode, length = RECORD_HEADER.unpack_from(head) if len(head) >= 9 else (None, None)
    if hdr is None or opcode != Opcode.CHUNK or length != ci.chunk_length - 9 or \
            (hdr.compression, hdr.data_length, hdr.uncompressed_size) != \
            (ci.compression, ci.compressed_size, ci.uncompressed_size):
        raise ChunkError(f"{where}: its header disagrees with its chunk index")
    if hdr.compression == "":
        messages, crc = _read_plain(f, hdr.data_length, where)
    else:
        data = f.read(hdr.data_length)
        if len(data) != hdr.data_length:
            raise ChunkError(f"{where}: the file ends inside its data")
        content = _decompress(hdr.compression, data, hdr.uncompressed_size, zstd, where)
        crc = crc32(content) if hdr.uncompressed_crc != 0 else 0
        messages = _parse_messages(content, where)
    if hdr.uncompressed_crc != 0 and crc != hdr.uncompressed_crc:
        raise ChunkError(f"{where}: CRC mismatch (stored {hdr.uncompressed_crc:#010x}, "
                         f"computed {crc:#010x})")
    return messages


def _decompress(compression: str, data: bytes, size: int, zstd, where: str) -> bytes:
    # Both decompressors release the GIL, so this overlaps with the caller's decoding when the
    # iteration runs in a prefetch thread.
    try:
        if compression == "zstd":
            content = zstd.decompress(data, max_output_size=size)
        elif compression == "lz4":
            content = lz4.frame.decompress(data)
        else:
            raise ChunkError(f"{where}: unsupported compression {compression!r}")
    except (zstandard.ZstdError, RuntimeError, ValueError) as exc:
        raise ChunkError(f"{where}: {compression} data does not decompress: {exc}") from None
    if len(content) != size:
        raise ChunkError(f"{where}: {compression} data gives {len(content)} bytes, its header "
                         f"says {size}")
    return content


def _parse_messages(content: bytes, where: str) -> list[Message]:
    view, pos, n = memoryview(content), 0, len(content)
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
            out.append(_message(view[pos:pos + _MSG_HEAD], view[pos + _MSG_HEAD:end]))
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
