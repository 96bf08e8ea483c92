"""The recovery path: walk a (possibly damaged) MCAP log record by record, from the start.

Two passes, both streaming. `scan` reads every byte once: it validates CRCs, collects schemas and
channels, and cuts the log into units (a chunk, a cut-off chunk, or a run of messages outside
chunks) with their log-time span. `merge_messages` then yields the units' messages in log-time
order with a heap over the units, as the stock seeking reader does over chunk indexes: memory
holds the units that overlap in time, never the whole log.

Guarantee (what the truncation tests check): every message whose record lies wholly before the
damage is recovered if it sits outside a chunk or in an uncompressed chunk; a message in a
compressed chunk is recovered when the whole chunk lies before the damage, and otherwise when
the streaming decompressor could reach it. Nothing is invented and nothing is yielded twice.
"""

from __future__ import annotations

import heapq
import struct
import zlib
from dataclasses import dataclass, field
from typing import IO, Iterator

from mcap.opcode import Opcode
from mcap.records import Channel, Message, Schema, Statistics

from readers._mcap_scan import (
    MAGIC, PARSE_ERRORS, RECORD_HEADER, DecompressError, decompress, find_next_chunk,
    iter_inner, parse_chunk_header, parse_message, parse_record, read_at,
)
from readers.mcap_health import ChunkInfo, LogHealth

__all__: list[str] = []  # private to readers.mcap_io

RUN_BYTES = 4 << 20  # messages outside chunks are merged in runs of about this size
_MSG_KEY = struct.Struct("<H4xQ")  # channel_id, (sequence), log_time


@dataclass
class Rec:
    """A top-level record: [pos, pos + 9 + length), of which [pos, limit) is in the file."""

    pos: int
    opcode: int
    length: int
    limit: int

    @property
    def end(self) -> int:
        return self.pos + 9 + self.length

    @property
    def whole(self) -> bool:
        return self.limit == self.end


class Walker:
    """Top-level records in file order, resynchronising on the next chunk after damage."""

    def __init__(self, f: IO[bytes], size: int, health: LogHealth) -> None:
        self.f, self.size, self.health = f, size, health
        self.footer_end: int | None = None
        self.contiguous = True

    def records(self, pos: int = len(MAGIC)) -> Iterator[Rec]:
        f, size = self.f, self.size
        while pos < size:
            if pos + 9 > size:
                self._lose(pos, size, f"the file ends inside a record header at byte {pos}")
                return
            opcode, length = RECORD_HEADER.unpack(read_at(f, pos, 9))
            end = pos + 9 + length
            if end <= size and opcode != 0:
                yield Rec(pos, opcode, length, end)
                if opcode == Opcode.FOOTER:
                    self.footer_end = end
                    return
                pos = end
                continue
            # A length past the end of the file: the file was cut here, or the length is damaged.
            nxt = find_next_chunk(f, pos + 1, size)
            limit = size if nxt is None else nxt
            self.contiguous = False
            if opcode == Opcode.CHUNK:
                yield Rec(pos, opcode, length, limit)  # the caller salvages what it can
            else:
                what = "cut off" if nxt is None else "damaged (length or opcode)"
                self._lose(pos, limit, f"record at byte {pos} (opcode {opcode}, length "
                                       f"{length}) is {what}")
            if nxt is None:
                return
            pos = nxt

    def _lose(self, start: int, end: int, why: str) -> None:
        self.contiguous = False
        self.health.lost_byte_ranges.append((start, end))
        self.health.problem(why)


@dataclass
class Unit:
    """Messages that are read together: a chunk, a cut-off chunk, or a run outside chunks."""

    kind: str  # "chunk" | "partial" | "loose"
    offset: int
    end: int
    start_ns: int = 2**64
    end_ns: int = -1
    n_messages: int = 0
    channel_ids: set[int] = field(default_factory=set)


@dataclass
class ScanResult:
    header: object = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    units: list[Unit] = field(default_factory=list)
    chunks: list[ChunkInfo] = field(default_factory=list)
    attachments: list[int] = field(default_factory=list)  # record offsets
    metadata: list[int] = field(default_factory=list)
    statistics: Statistics | None = None
    counts: dict[int, int] = field(default_factory=dict)  # channel id -> messages read
    backwards: dict[int, int] = field(default_factory=dict)
    last_t: dict[int, int] = field(default_factory=dict)

    def note_message(self, unit: Unit, channel_id: int, log_time: int) -> None:
        self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
        last = self.last_t.get(channel_id)
        if last is not None and log_time < last:
            self.backwards[channel_id] = self.backwards.get(channel_id, 0) + 1
        self.last_t[channel_id] = log_time
        unit.n_messages += 1
        unit.channel_ids.add(channel_id)
        unit.start_ns = min(unit.start_ns, log_time)
        unit.end_ns = max(unit.end_ns, log_time)

    @property
    def salvaged_anything(self) -> bool:
        return bool(self.schemas or self.channels or self.attachments or self.metadata
                    or any(u.n_messages for u in self.units))


def _register(table: dict, record, health: LogHealth) -> None:
    old = table.setdefault(record.id, record)
    if old != record:
        health.problem(f"{type(record).__name__} id {record.id} is defined twice, differently; "
                       "the first definition is used")


def load_chunk(f: IO[bytes], rec: Rec) -> tuple[bytes | None, object, str]:
    """(content, header, problem) for a chunk record; content None when nothing is usable.

    A whole chunk must decompress and match its CRC; a cut-off one gives the complete records
    its available prefix holds (problem then says how much was there).
    """
    body = read_at(f, rec.pos + 9, rec.limit - rec.pos - 9)
    hdr = parse_chunk_header(body)
    if hdr is None:
        return None, None, "its header is cut off or malformed"
    data = memoryview(body)[hdr.data_offset:hdr.data_offset + hdr.data_length]
    if not rec.whole:
        content = decompress(hdr.compression, data, hdr.uncompressed_size, partial=True) \
            if hdr.compression in ("", "lz4", "zstd") else b""
        how = "cut off" if rec.limit >= _file_end(f) else "damaged (its length overruns the " \
            "next chunk)"
        return content, hdr, f"{how} after {rec.limit - rec.pos} of {9 + rec.length} bytes"
    if hdr.record_length > len(body):
        return None, hdr, f"its data length {hdr.data_length} overruns the record"
    try:
        content = decompress(hdr.compression, data, hdr.uncompressed_size)
    except DecompressError as exc:
        return None, hdr, str(exc)
    if hdr.uncompressed_crc != 0:
        crc = zlib.crc32(content)
        if crc != hdr.uncompressed_crc:
            return None, hdr, f"CRC mismatch (stored {hdr.uncompressed_crc:#010x}, " \
                              f"computed {crc:#010x})"
    return content, hdr, ""


def _file_end(f: IO[bytes]) -> int:
    f.seek(0, 2)
    return f.tell()


def scan(f: IO[bytes], size: int, health: LogHealth) -> ScanResult:
    """Pass 1: read every record once, fill `health`, and return what can be read."""
    res = ScanResult()
    walker = Walker(f, size, health)
    crc, in_data = zlib.crc32(MAGIC), True
    loose: Unit | None = None
    lost_chunk: list | None = None  # [record, messages counted from its message indexes]

    def close_lost_chunk() -> None:
        if lost_chunk is not None and lost_chunk[1] == 0:
            health.messages_lost_exact = False  # no message index survives to count them

    for rec in walker.records():
        op = rec.opcode
        if op != Opcode.MESSAGE_INDEX:
            close_lost_chunk()
            lost_chunk = None
        if op not in (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL):
            loose = None
        if op == Opcode.CHUNK:
            content, hdr, why = load_chunk(f, rec)
            unit = Unit("chunk" if rec.whole else "partial", rec.pos, rec.limit)
            if content is not None:
                _scan_content(res, content, unit, health)
                if unit.n_messages or not rec.whole:
                    res.units.append(unit)
            if hdr is not None:
                res.chunks.append(ChunkInfo(rec.pos, 9 + rec.length, hdr.compression,
                                            hdr.data_length, hdr.uncompressed_size,
                                            hdr.start_ns, hdr.end_ns,
                                            unit.n_messages if content is not None else None))
            if not rec.whole:
                health.lost_byte_ranges.append((rec.pos, rec.limit))
                health.salvaged_messages += unit.n_messages
                health.messages_lost_exact = False
                health.problem(f"chunk at byte {rec.pos} is {why}: salvaged "
                               f"{unit.n_messages} message(s) from it")
                continue
            if content is None:
                health.crc_failures.append(f"chunk at bytes [{rec.pos}, {rec.end}): {why}")
                health.lost_byte_ranges.append((rec.pos, rec.end))
                health.problem(f"chunk at bytes [{rec.pos}, {rec.end}) skipped: {why}")
                lost_chunk = [rec, 0]
        elif op == Opcode.ATTACHMENT:
            res.attachments.append(rec.pos)
        body = b"" if op in (Opcode.ATTACHMENT, Opcode.CHUNK) else \
            read_at(f, rec.pos + 9, rec.length)
        if in_data and walker.contiguous and op != Opcode.DATA_END:
            crc = zlib.crc32(RECORD_HEADER.pack(op, rec.length), crc)
            if op == Opcode.CHUNK or op == Opcode.ATTACHMENT:
                crc = _crc_range(f, rec.pos + 9, rec.end, crc)
            else:
                crc = zlib.crc32(body, crc)
        if op == Opcode.MESSAGE:
            if len(body) < 22:
                health.problem(f"message record at byte {rec.pos} is too short ({len(body)} B)")
                continue
            if loose is None or loose.end - loose.offset > RUN_BYTES:
                loose = Unit("loose", rec.pos, rec.end)
                res.units.append(loose)
            loose.end = rec.end
            cid, t = _MSG_KEY.unpack_from(body)
            res.note_message(loose, cid, t)
            continue
        if op in (Opcode.CHUNK, Opcode.ATTACHMENT):
            continue
        try:
            record = parse_record(op, body)
        except PARSE_ERRORS as exc:
            health.problem(f"record at byte {rec.pos} (opcode {op}) is malformed: {exc!r}")
            continue
        if op in (Opcode.SCHEMA, Opcode.CHANNEL):
            _register(res.schemas if op == Opcode.SCHEMA else res.channels, record, health)
        elif op == Opcode.HEADER:
            res.header = record
        elif op == Opcode.METADATA:
            res.metadata.append(rec.pos)
        elif op == Opcode.MESSAGE_INDEX and lost_chunk is not None:
            lost_chunk[1] += len(record.records)
            health.messages_lost += len(record.records)
        elif op == Opcode.STATISTICS:
            res.statistics = record
        elif op == Opcode.DATA_END:
            in_data = False
            if record.data_section_crc != 0 and walker.contiguous:
                health.data_crc_ok = record.data_section_crc == crc
                if not health.data_crc_ok:
                    health.problem(f"data section CRC mismatch (stored "
                                   f"{record.data_section_crc:#010x}, computed {crc:#010x})")
    close_lost_chunk()

    footer_ok = walker.footer_end is not None and \
        read_at(f, walker.footer_end, len(MAGIC)) == MAGIC
    if not footer_ok:
        health.truncated = True
        health.messages_lost_exact = False
        health.problem(f"the file ends at byte {size} without its footer and closing magic")
    orphans = sum(n for cid, n in res.counts.items() if cid not in res.channels)
    if orphans:
        health.messages_lost += orphans
        health.problem(f"{orphans} message(s) refer to channels that are never defined")
    health.time_backwards = {
        res.channels[cid].topic if cid in res.channels else f"<channel {cid}>": n
        for cid, n in res.backwards.items()}
    health.checked = True
    return res


def _crc_range(f: IO[bytes], start: int, end: int, crc: int) -> int:
    pos = start
    while pos < end:
        block = read_at(f, pos, min(1 << 22, end - pos))
        crc = zlib.crc32(block, crc)
        pos += len(block)
    return crc


def _scan_content(res: ScanResult, content: bytes, unit: Unit, health: LogHealth) -> None:
    end = 0
    for ipos, op, body in iter_inner(content):
        end = ipos + 9 + len(body)
        if op == Opcode.MESSAGE:
            if len(body) >= 22:
                cid, t = _MSG_KEY.unpack_from(body)
                res.note_message(unit, cid, t)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            try:
                record = parse_record(op, body)
            except PARSE_ERRORS as exc:
                health.problem(f"record in chunk at byte {unit.offset} is malformed: {exc!r}")
                continue
            _register(res.schemas if op == Opcode.SCHEMA else res.channels, record, health)
    if unit.kind == "chunk" and end != len(content):
        health.problem(f"chunk at byte {unit.offset}: its records stop at byte {end} of "
                       f"{len(content)}")


def unit_messages(f: IO[bytes], unit: Unit) -> Iterator[tuple[int, int, Message]]:
    """(position, ordinal, message) of a unit's messages, in file order."""
    if unit.kind == "loose":
        pos = unit.offset
        while pos < unit.end:
            opcode, length = RECORD_HEADER.unpack(read_at(f, pos, 9))
            if opcode == Opcode.MESSAGE and length >= 22:
                yield pos, 0, parse_message(read_at(f, pos + 9, length))
            pos += 9 + length
        return
    end = unit.end if unit.kind == "partial" else None
    _, length = RECORD_HEADER.unpack(read_at(f, unit.offset, 9))
    rec = Rec(unit.offset, Opcode.CHUNK, length,
              end if end is not None else unit.offset + 9 + length)
    content, _, _ = load_chunk(f, rec)
    k = 0
    for _, op, body in iter_inner(content or b""):
        if op == Opcode.MESSAGE and len(body) >= 22:
            yield unit.offset, k, parse_message(body)
            k += 1


def merge_messages(
    f: IO[bytes], units: list[Unit], schemas: dict[int, Schema], channels: dict[int, Channel],
    channel_ids: set[int] | None, start_ns: int | None, end_ns: int | None,
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Pass 2: the units' messages in log-time order (ties: file position), filtered.

    `start_ns` is inclusive and `end_ns` exclusive, as in mcap's `starting_at`/`ending_before`.
    """
    heap: list = []
    for unit in units:
        if channel_ids is not None and not (unit.channel_ids & channel_ids):
            continue
        if (start_ns is not None and unit.end_ns < start_ns) or \
                (end_ns is not None and unit.start_ns >= end_ns):
            continue
        heap.append((unit.start_ns, unit.offset, -1, unit))
    heapq.heapify(heap)
    while heap:
        t, pos, k, item = heapq.heappop(heap)
        if k < 0:
            for mpos, mk, msg in unit_messages(f, item):
                if (channel_ids is not None and msg.channel_id not in channel_ids) or \
                        (start_ns is not None and msg.log_time < start_ns) or \
                        (end_ns is not None and msg.log_time >= end_ns):
                    continue
                heapq.heappush(heap, (msg.log_time, mpos, mk, msg))
            continue
        channel = channels.get(item.channel_id)
        if channel is None:
            continue  # counted as lost by the scan
        schema = schemas.get(channel.schema_id) if channel.schema_id != 0 else None
        yield schema, channel, item
