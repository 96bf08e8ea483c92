"""Low-level MCAP access: the one place that reads records off disk.

`McapSource(path)` opens a log and yields (schema, channel, message) in log-time order; its
`health` reports what could not be read. Two paths, chosen per file:

- indexed (healthy files): footer, summary (CRC-checked) and every chunk header look right, so
  chunks are read through the chunk indexes, each CRC-checked (`readers/_mcap_indexed.py`: the
  stock seeking reader's order and filters, with a faster CRC and fewer copies), streaming chunk
  by chunk.
- scan (recovery): no usable summary, a cut-off file, or damage met while iterating. Records
  are walked from the start (`readers/_mcap_recover.py`): chunks failing their CRC or their
  decompression are skipped and reported, a cut-off last chunk gives its complete messages,
  and messages outside chunks are read too. A switch in the middle of an iteration yields no
  message twice (see `_iter_indexed`). A file cut short by another process while it is read
  lands here too, scanned at its new size (`_shrank`); nothing is mapped, so no SIGBUS.

Time ranges are half-open, `[start_ns, end_ns)`, as in mcap's `starting_at`/`ending_before`.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import zstandard
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, ChunkIndex, Message, Metadata, Schema, Statistics

from readers._mcap_indexed import iter_indexed
from readers._mcap_recover import ScanResult, Walker, load_chunk, merge_messages, scan
from readers._mcap_scan import (
    FOOTER_SIZE, MAGIC, MAX_UNCOMPRESSED, PARSE_ERRORS, RECORD_HEADER, iter_inner,
    parse_chunk_header, parse_record, read_at,
)
from readers._prefetch import prefetch
from readers.mcap_health import ChunkInfo, LogHealth
from workbench.errors import CorruptLogError, DeterministicError, NotMcapError

__all__ = ["ChunkInfo", "LogHealth", "McapSource", "RawRecord"]

# What the indexed path raises on damage it meets mid-file (`ChunkError`, a McapError, for what
# it checks; the others for what it does not foresee); anything else is a bug or real I/O.
_STOCK_ERRORS = (McapError, ValueError, struct.error, KeyError, IndexError, EOFError,
                 MemoryError, OverflowError, RuntimeError, zstandard.ZstdError)
_BUFFER = 1 << 16  # the indexed path reads record headers one by one: serve them from memory


@dataclass(frozen=True)
class RawRecord:
    """One record of the data section, exactly as stored: `body` is what follows the 9-byte
    opcode + length header. `chunk_offset` is the file offset of the chunk it came out of."""

    offset: int  # in the file, or inside the chunk's uncompressed records
    opcode: int
    body: bytes
    chunk_offset: int | None = None

    @property
    def raw(self) -> bytes:
        return RECORD_HEADER.pack(self.opcode, len(self.body)) + self.body

    def parse(self) -> Schema | Channel | Message | Attachment | Metadata | object | None:
        return parse_record(self.opcode, self.body)


class _Position:
    """Where a stream of messages stands in the total order both reading paths share: the last
    log time yielded and how many messages at it (`passing` keeps it up to date, so it is right
    even after the stream raised)."""

    def __init__(self, last_t: int | None = None, n_at_t: int = 0) -> None:
        self.last_t, self.n_at_t = last_t, n_at_t

    def passing(self, items: Iterable) -> Iterator:
        for item in items:
            t = item[2].log_time
            if t == self.last_t:
                self.n_at_t += 1
            else:
                self.last_t, self.n_at_t = t, 1
            yield item


class McapSource:
    """An MCAP log on disk. Construction reads the footer, the summary and the chunk headers
    (or, on the scan path, the whole file once); it raises `NotMcapError` for a file that is not
    MCAP and `CorruptLogError` when nothing at all can be salvaged.

    `recover=True` forces the scan path even for a file that looks healthy.
    `input_path` and `input_format` name the log the user gave: this file, or the bag that a
    `readers.bags.ConvertedSource` converted into it.
    """

    input_format = "mcap"

    def __init__(self, path: str | os.PathLike, recover: bool = False) -> None:
        self.path = Path(path)
        self.input_path = self.path
        if not self.path.is_file():
            raise DeterministicError(f"{self.path} is not a file: expected an MCAP log")
        self.size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
        if self.size == 0:
            raise NotMcapError(f"{self.path} is empty (0 bytes): expected an MCAP log")
        if head != MAGIC:
            if MAGIC.startswith(head):
                raise CorruptLogError(f"{self.path} is cut off inside the MCAP magic "
                                      f"({self.size} bytes): nothing to read")
            raise NotMcapError(f"{self.path} is not an MCAP file: expected magic {MAGIC!r}, "
                               f"found {head!r}")
        self.health = LogHealth()
        self.header = None
        self.statistics: Statistics | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._scan: ScanResult | None = None
        with open(self.path, "rb") as f:
            self.header = self._read_header(f)
            indexed = self._open_summary(f)
        self.mode = "indexed" if indexed and not recover else "scan"
        if self.mode == "scan":
            self._run_scan()

    def close(self) -> None:
        """Nothing to release here (every read opens the file itself); a converted bag removes
        its temporary MCAP."""

    def __enter__(self) -> "McapSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- opening -----------------------------------------------------------------------------
    def _read_header(self, f):
        head = read_at(f, len(MAGIC), 9)
        if len(head) < 9:
            return None
        opcode, length = RECORD_HEADER.unpack(head)
        if opcode != Opcode.HEADER or len(MAGIC) + 9 + length > self.size or length > 1 << 20:
            return None
        try:
            return parse_record(opcode, read_at(f, len(MAGIC) + 9, length))
        except PARSE_ERRORS:
            return None

    def _open_summary(self, f) -> bool:
        """Read footer and summary; True when the indexed (stock) path can serve this file."""
        h, size = self.health, self.size
        if size < len(MAGIC) + FOOTER_SIZE + len(MAGIC) or \
                read_at(f, size - len(MAGIC), len(MAGIC)) != MAGIC:
            h.has_summary = False
            return False
        footer = read_at(f, size - len(MAGIC) - FOOTER_SIZE, FOOTER_SIZE)
        opcode, length = RECORD_HEADER.unpack_from(footer)
        summary_start, _, summary_crc = struct.unpack_from("<QQI", footer, 9)
        footer_pos = size - len(MAGIC) - FOOTER_SIZE
        if opcode != Opcode.FOOTER or length != 20:
            h.summary_ok = h.has_summary = False
            h.problem(f"expected a footer record at byte {footer_pos}, found opcode {opcode}")
            return False
        if summary_start == 0:
            h.has_summary = False  # legal: written without a summary
            return False
        if not len(MAGIC) <= summary_start <= footer_pos:
            h.summary_ok = h.has_summary = False
            h.problem(f"footer points its summary at byte {summary_start}, outside the file")
            return False
        summary = read_at(f, summary_start, footer_pos - summary_start)
        if summary_crc != 0:
            crc = zlib.crc32(footer[:9 + 16], zlib.crc32(summary))
            if crc != summary_crc:
                h.summary_ok = h.has_summary = False
                h.problem(f"summary CRC mismatch (stored {summary_crc:#010x}, computed "
                          f"{crc:#010x}); the summary is ignored")
                return False
        try:
            for _, op, body in iter_inner(summary):
                record = parse_record(op, body)
                if op == Opcode.SCHEMA:
                    self.schemas[record.id] = record
                elif op == Opcode.CHANNEL:
                    self.channels[record.id] = record
                elif op == Opcode.STATISTICS:
                    self.statistics = record
                elif op == Opcode.CHUNK_INDEX:
                    self._chunk_indexes.append(record)
        except PARSE_ERRORS as exc:
            h.summary_ok = h.has_summary = False
            h.problem(f"summary at byte {summary_start} is malformed ({exc!r}); it is ignored")
            self.schemas, self.channels, self.statistics = {}, {}, None
            self._chunk_indexes = []
            return False
        return bool(self._chunk_indexes) and self._indexes_usable(f, summary_start)

    def _indexes_usable(self, f, data_end: int) -> bool:
        """Do the chunk indexes and the chunk headers agree, and does the summary name every
        channel and schema? Anything else goes to the scan path, which needs none of this."""
        st = self.statistics
        if st is not None and (st.channel_count != len(self.channels)
                               or st.schema_count != len(self.schemas)):
            return False
        if not self.channels:
            return False
        for ch in self.channels.values():
            if ch.schema_id != 0 and ch.schema_id not in self.schemas:
                return False
        for ci in self._chunk_indexes:
            if not (len(MAGIC) <= ci.chunk_start_offset
                    and ci.chunk_start_offset + ci.chunk_length <= data_end
                    and ci.compressed_size < ci.chunk_length
                    and ci.uncompressed_size <= MAX_UNCOMPRESSED
                    and ci.compression in ("", "lz4", "zstd")
                    and all(cid in self.channels for cid in ci.message_index_offsets)):
                return False
            head = read_at(f, ci.chunk_start_offset, 9 + 36 + len(ci.compression) + 8)
            opcode, length = RECORD_HEADER.unpack_from(head)
            hdr = parse_chunk_header(head[9:])
            if opcode != Opcode.CHUNK or length != ci.chunk_length - 9 or hdr is None or \
                    (hdr.compression, hdr.data_length, hdr.uncompressed_size, hdr.record_length) \
                    != (ci.compression, ci.compressed_size, ci.uncompressed_size, length):
                return False
        return True

    def _run_scan(self) -> None:
        summary_schemas, summary_channels = self.schemas, self.channels
        while True:  # short reads of a file cut while it is scanned: scan what is left
            try:
                with open(self.path, "rb") as f:
                    self._scan = res = scan(f, self.size, self.health)
                break
            except _STOCK_ERRORS:
                if not self._shrank():
                    raise
        self.header = res.header or self.header
        self.schemas = {**summary_schemas, **res.schemas}
        self.channels = {**summary_channels, **res.channels}
        self.statistics = res.statistics if self.health.summary_ok else None
        if not self.health.ok and not res.salvaged_anything:
            raise CorruptLogError(f"{self.path}: nothing could be salvaged ("
                                  + "; ".join(self.health.problems) + ")")

    def check(self) -> LogHealth:
        """Read every byte once (CRCs, data-section CRC, time order) and return the health.

        Damage found here sends later iterations straight to the scan path."""
        if self._scan is None:
            self._run_scan()
        if not self.health.ok:
            self.mode = "scan"
        return self.health

    # -- messages ----------------------------------------------------------------------------
    def iter_messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None,
        end_ns: int | None = None, *, view_topics: Iterable[str] = (), read_ahead: bool = False,
    ) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """(schema, channel, message) in log-time order (ties: file order), [start_ns, end_ns).

        `message.data` is `bytes`, except on `view_topics` on the indexed path: there it may be
        a read-only `memoryview` equal to those bytes, over the decompressed chunk or a map of
        the file, so large payloads read once are never copied (see `readers._mcap_indexed`).
        `read_ahead` reads (decompresses, CRC-checks) in a background thread ahead of the
        caller, so the caller's own work on the messages overlaps with it.
        """
        topics = None if topics is None else list(topics)
        if self.mode == "indexed":
            names = frozenset(view_topics)
            views = frozenset(cid for cid, ch in self.channels.items() if ch.topic in names)
            yield from self._iter_indexed(topics, start_ns, end_ns, views, read_ahead)
        else:
            it = self._iter_scanned(topics, start_ns, end_ns, None)
            yield from prefetch(it) if read_ahead else it

    def _iter_indexed(self, topics, start_ns, end_ns, views, read_ahead):
        # Both paths yield in the same total order (log time, chunk offset, place in chunk), so
        # after a failure the scan path resumes exactly after the last (log_time, n-th at that
        # time) pair the indexed path yielded: the failing chunk had not been opened before.
        at = _Position()
        try:
            with open(self.path, "rb", buffering=_BUFFER) as f:
                yield from at.passing(iter_indexed(f, self._chunk_indexes, self.schemas,
                                                   self.channels, topics, start_ns, end_ns,
                                                   views, read_ahead))
            return
        except _STOCK_ERRORS as exc:
            self.health.problem(f"indexed reading failed ({exc}); switched to the recovery scan")
        self.mode = "scan"
        self._shrank()
        if self._scan is None:
            self._run_scan()
        it = self._iter_scanned(topics, start_ns, end_ns, (at.last_t, at.n_at_t))
        yield from prefetch(it) if read_ahead else it

    def _iter_scanned(self, topics, start_ns, end_ns, resume):
        """Scan-path messages after `resume` = (log time, messages yielded at it). A file cut
        while read is scanned again at its new size and read on (each retry needs a shorter
        file, so this ends); damage of any other kind propagates."""
        at = _Position(*resume) if resume is not None and resume[0] is not None else _Position()
        while True:
            try:
                yield from at.passing(self._scan_pass(topics, start_ns, end_ns, at.last_t,
                                                      at.n_at_t))
                self._shrank()  # a cut that merely hid the last chunks is reported too
                return
            except _STOCK_ERRORS:
                if not self._shrank():
                    raise
                self._run_scan()

    def _scan_pass(self, topics, start_ns, end_ns, last_t, skip):
        wanted = None if topics is None else \
            {cid for cid, ch in self.channels.items() if ch.topic in frozenset(topics)}
        with open(self.path, "rb") as f:
            it = merge_messages(f, self._scan.units, self.schemas, self.channels, wanted,
                                start_ns, end_ns)
            for item in it:
                t = item[2].log_time
                if last_t is not None and (t < last_t or (t == last_t and skip > 0)):
                    skip -= t == last_t
                    continue
                yield item

    def _shrank(self) -> bool:
        """Was the file cut since it was sized? Then say so in `health`, take the new size
        and drop the (stale) scan. (A path gone since tells nothing: open files read on.)"""
        try:
            size = self.path.stat().st_size
        except OSError:
            return False
        if size >= self.size:
            return False
        self.health.problem(f"the file shrank from {self.size} to {size} bytes while it was "
                            f"being read (cut short by another process?); read as far as it "
                            f"goes")
        self.size, self._scan = size, None
        return True

    # -- attachments, metadata, raw records --------------------------------------------------
    def iter_raw_records(self, expand_chunks: bool = True) -> Iterator[RawRecord]:
        """The data section's records in file order, bodies byte for byte (summary excluded).

        With `expand_chunks`, each chunk is replaced by the records it holds (message indexes,
        which point into chunks, are dropped); a chunk that fails its CRC is skipped (and
        reported in `health`), a cut-off one gives its complete records.
        """
        with open(self.path, "rb") as f:
            for rec in Walker(f, self.size, LogHealth()).records():
                if rec.opcode == Opcode.DATA_END:
                    return
                if rec.opcode == Opcode.CHUNK and expand_chunks:
                    content, _, why = load_chunk(f, rec)
                    failure = f"chunk at bytes [{rec.pos}, {rec.end}): {why}"
                    if content is None and failure not in self.health.crc_failures:
                        self.health.crc_failures.append(failure)
                    for ipos, op, body in iter_inner(content or b""):
                        yield RawRecord(ipos, op, bytes(body), rec.pos)
                    continue
                if rec.opcode == Opcode.MESSAGE_INDEX and expand_chunks:
                    continue
                if rec.whole:
                    yield RawRecord(rec.pos, rec.opcode, read_at(f, rec.pos + 9, rec.length))

    def iter_records(self) -> Iterator[Schema | Channel | Message | Attachment | Metadata]:
        """Schemas, channels, messages, attachments and metadata as parsed records, file order."""
        keep = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.ATTACHMENT, Opcode.METADATA)
        for raw in self.iter_raw_records(expand_chunks=True):
            if raw.opcode in keep:
                try:
                    yield raw.parse()
                except PARSE_ERRORS:
                    self.health.problem(f"record at byte {raw.offset} is malformed; skipped")

    def _iter_top(self, opcode: int) -> Iterator[RawRecord]:
        with open(self.path, "rb") as f:
            for rec in Walker(f, self.size, LogHealth()).records():
                if rec.opcode == Opcode.DATA_END:
                    return
                if rec.opcode == opcode and rec.whole:
                    yield RawRecord(rec.pos, opcode, read_at(f, rec.pos + 9, rec.length))

    def iter_attachments(self) -> Iterator[Attachment]:
        """Attachments in file order; one failing its CRC is reported and skipped."""
        for raw in self._iter_top(Opcode.ATTACHMENT):
            try:
                att = raw.parse()
            except PARSE_ERRORS:
                self.health.problem(f"attachment at byte {raw.offset} is malformed; skipped")
                continue
            crc_end = 8 + 8 + 4 + len(att.name.encode()) + 4 + len(att.media_type.encode()) \
                + 8 + len(att.data)
            (stored,) = struct.unpack_from("<I", raw.body, crc_end)
            if stored != 0 and stored != zlib.crc32(raw.body[:crc_end]):
                self.health.problem(f"attachment {att.name!r} at byte {raw.offset} fails its "
                                    "CRC; skipped")
                continue
            yield att

    def iter_metadata(self) -> Iterator[Metadata]:
        """Metadata records in file order."""
        for raw in self._iter_top(Opcode.METADATA):
            try:
                yield raw.parse()
            except PARSE_ERRORS:
                self.health.problem(f"metadata at byte {raw.offset} is malformed; skipped")

    # -- what `workbench info` shows ---------------------------------------------------------
    @property
    def chunks(self) -> list[ChunkInfo]:
        if self._scan is not None:
            return list(self._scan.chunks)
        return [ChunkInfo(ci.chunk_start_offset, ci.chunk_length, ci.compression,
                          ci.compressed_size, ci.uncompressed_size, ci.message_start_time,
                          ci.message_end_time) for ci in self._chunk_indexes]

    @property
    def channel_message_counts(self) -> dict[int, int]:
        """Messages per channel id: from the statistics record, else from a full scan."""
        if self._scan is None and self.statistics is not None:
            return dict(self.statistics.channel_message_counts)
        self.check()
        return dict(self._scan.counts)

    @property
    def message_count(self) -> int:
        return sum(self.channel_message_counts.values())

    @property
    def start_ns(self) -> int | None:
        """Log time of the first message (None for a log without messages)."""
        return self._time_span()[0]

    @property
    def end_ns(self) -> int | None:
        """Log time of the last message (inclusive)."""
        return self._time_span()[1]

    def _time_span(self) -> tuple[int | None, int | None]:
        if self._scan is not None:
            spans = [(u.start_ns, u.end_ns) for u in self._scan.units if u.n_messages]
        elif self.statistics is not None and self.statistics.message_count:
            spans = [(self.statistics.message_start_time, self.statistics.message_end_time)]
        else:
            spans = [(ci.message_start_time, ci.message_end_time) for ci in self._chunk_indexes]
        if not spans:
            return None, None
        return min(s for s, _ in spans), max(e for _, e in spans)
