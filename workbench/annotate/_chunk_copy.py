"""Copying the input's chunks as they are, compressed bytes and message indexes included.

annotate copies every input message byte for byte. Re-adding each one to a new chunk means
compressing all of them again: for a 130k-point sweep that is ~10 ms of zstd a frame (the
input cloud and its ground-truth twin), plus a copy and a CRC of 5 MB. A chunk of the input is
therefore written to the output as it is (`ChunkedMcapWriter.add_chunk`), with its message
indexes, and its messages, as the reader yields them, are not written again. This needs the
output to keep the input's schema and channel ids (the records inside the chunk name them), so
annotate's own channels get ids above the input's.

When a chunk is copied: on the indexed reading path only (`McapSource.mode == "indexed"` when its
first message is handed over), where the reader has checked the chunk's CRC before yielding any
of its messages; a message handed over after a switch to the recovery scan, or from a damaged
chunk, is written the ordinary way. And only when the input's message indexes account for every
message (their counts per channel equal the statistics record's): the indexes are how a message
is told to belong to a chunk, by (channel id, log time), with ties in the reader's own order
(chunk offset). Otherwise, or with an output compression other than the input's, nothing is
copied and every message is written the ordinary way. The input's chunks keep their own layout
(large and small messages may share them, as in the input); the chunks annotate builds itself
still keep large messages apart.
"""

from __future__ import annotations

import os
import struct
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["ChunkCopier"]

_CHUNK, _MESSAGE_INDEX = 0x06, 0x07
_RECORD = struct.Struct("<BQ")  # opcode, length
_INDEX_HEAD = struct.Struct("<HI")  # channel id, byte length of the (log_time, offset) pairs
_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
_READ = 64 * 1024


@dataclass
class _Chunk:
    offset: int  # of the chunk record in the input
    length: int  # the chunk record, header included
    info: object  # readers.mcap_health.ChunkInfo
    indexes: bytes  # the message index records that follow it
    index_at: dict[int, int]  # channel id -> offset of its record in `indexes`
    counts: dict[int, int]  # channel id -> messages
    remaining: int = 0
    state: str = "waiting"  # then "copied" or "written" (its messages written one by one)


class ChunkCopier:
    """`take(channel_id, log_time)` for each input message in the reader's order: True when
    the message lies in a chunk that is (now) copied whole into `mcap` (a `ChunkedMcapWriter`
    whose channel ids are the input's), so it must not be written again. `enabled` is False
    when nothing will be copied (see the module docstring for when)."""

    def __init__(self, source, mcap, compression: str | None) -> None:
        self._source, self._mcap = source, mcap
        self._chunks: list[_Chunk] = []
        self._owners: dict[tuple[int, int], deque] = {}
        self._next = 0
        self._fd: int | None = None
        self.copied = 0  # chunks
        st = source.statistics
        infos = sorted(source.chunks, key=lambda c: (c.start_ns, c.offset))
        if source.mode != "indexed" or st is None or not infos or \
                (compression is not None and any(c.compression != compression for c in infos)):
            return
        self._fd = os.open(source.path, os.O_RDONLY)
        counts: dict[int, int] = {}
        for info in infos:
            chunk = self._read_indexes(info)
            if chunk is None:
                return self.close()  # malformed indexes: the ordinary path for everything
            for cid, n in chunk.counts.items():
                counts[cid] = counts.get(cid, 0) + n
            self._chunks.append(chunk)
        wanted = {cid: n for cid, n in st.channel_message_counts.items() if n}
        if counts != wanted or sum(counts.values()) != st.message_count:
            self._chunks = []
            self.close()

    @property
    def enabled(self) -> bool:
        return bool(self._chunks)

    def take(self, channel_id: int, log_time: int) -> bool:
        if not self._chunks:
            return False
        while self._next < len(self._chunks) and self._chunks[self._next].info.start_ns <= log_time:
            self._load(self._chunks[self._next])  # before any of its messages can arrive
            self._next += 1
        owners = self._owners.get((channel_id, log_time))
        if not owners:
            return False  # in no chunk's index: written the ordinary way
        chunk = owners.popleft()
        if not owners:
            del self._owners[(channel_id, log_time)]
        if chunk.state == "waiting":
            # Copied only while the reader is on the indexed path: then it has checked this
            # chunk's CRC before yielding the message (the switch to the scan is for good).
            chunk.state = "copied" if self._source.mode == "indexed" and self._copy(chunk) \
                else "written"
        chunk.remaining -= 1
        copied = chunk.state == "copied"
        if chunk.remaining == 0:
            chunk.indexes = b""  # done with it
        return copied

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    # -- reading the input -------------------------------------------------------------------
    def _pread(self, n: int, at: int) -> bytes:
        return os.pread(self._fd, n, at)

    def _read_indexes(self, info) -> _Chunk | None:
        """The message index records right after a chunk (none: no messages are indexed)."""
        at = start = info.offset + info.length
        buf = self._pread(_READ, start)
        index_at, counts = {}, {}
        while len(buf) - (at - start) >= _RECORD.size:
            opcode, length = _RECORD.unpack_from(buf, at - start)
            if opcode != _MESSAGE_INDEX:
                break
            end = at + _RECORD.size + length
            if end - start > len(buf):
                buf += self._pread(end - start - len(buf) + _READ, start + len(buf))
                if end - start > len(buf):
                    return None  # cut off
            if length < _INDEX_HEAD.size:
                return None
            cid, n = _INDEX_HEAD.unpack_from(buf, at - start + _RECORD.size)
            if n != length - _INDEX_HEAD.size or n % _ENTRY.itemsize or cid in index_at:
                return None
            if n:
                index_at[cid] = at - start
                counts[cid] = n // _ENTRY.itemsize
            at = end
        return _Chunk(info.offset, info.length, info, buf[:at - start], index_at, counts,
                      remaining=sum(counts.values()))

    def _load(self, chunk: _Chunk) -> None:
        """Register the chunk as an owner of its (channel, log time) keys. Chunks load in start
        order but the reader hands equal keys over in chunk-offset order: keep owners so."""
        view = memoryview(chunk.indexes)
        for cid, at in chunk.index_at.items():
            head = at + _RECORD.size + _INDEX_HEAD.size
            times = np.frombuffer(view[head:head + chunk.counts[cid] * _ENTRY.itemsize],
                                  _ENTRY)["log_time"]
            for t in times.tolist():
                owners = self._owners.setdefault((cid, t), deque())
                if owners and owners[-1].offset > chunk.offset:
                    owners = self._owners[(cid, t)] = deque(
                        sorted([*owners, chunk], key=lambda c: c.offset))
                else:
                    owners.append(chunk)

    def _copy(self, chunk: _Chunk) -> bool:
        record = self._pread(chunk.length, chunk.offset)
        if len(record) != chunk.length or \
                _RECORD.unpack_from(record) != (_CHUNK, chunk.length - _RECORD.size):
            return False  # the file changed under us: the ordinary path
        info = chunk.info
        self._mcap.add_chunk(record, chunk.indexes, start=info.start_ns, end=info.end_ns,
                             compression=info.compression, compressed_size=info.compressed_size,
                             uncompressed_size=info.uncompressed_size, index_offsets=chunk.index_at,
                             counts=chunk.counts)
        self.copied += 1
        return True
