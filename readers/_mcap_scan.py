"""Record-level MCAP parsing that survives damage: the machinery under `McapSource`'s recovery path.

Everything here reads bounded slices of the file: a length field is never trusted beyond the bytes
that are really there, and decompression grows its output piece by piece, so a hostile size cannot
trigger a huge allocation. Parsing reuses `mcap.records` (`Schema.read`, `Channel.read`, ...) on a
strict stream that refuses short reads, which the stock `ReadDataStream` silently accepts.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from io import BytesIO
from typing import IO, Iterator

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
try:  # ISA-L's CRC-32 (same polynomial as zlib's) runs at ~13 GB/s here, zlib's at ~2-5 GB/s
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib keeps a bare install working
    from zlib import crc32
from mcap.records import (
    Attachment, AttachmentIndex, Channel, ChunkIndex, DataEnd, Footer, Header, McapRecord,
    Message, MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset,
)

__all__: list[str] = []  # private to readers.mcap_io (`crc32` is zlib.crc32's signature)

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEADER = struct.Struct("<BQ")  # opcode, body length
MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed_size, crc, compression length
FOOTER_SIZE = 9 + 20
PIECE = 16 << 20  # decompression output granularity
MAX_UNCOMPRESSED = 1 << 34  # a chunk claiming more than 16 GiB is damage, not data
COMPRESSIONS = ("", "lz4", "zstd")

# A chunk record header: opcode 0x06, length, three u64 + crc, then a known compression string and
# the data length. Used to find the next chunk after damage; lengths are checked afterwards.
_CHUNK_SIG = re.compile(
    rb"\x06.{8}.{24}.{4}(\x00\x00\x00\x00|\x03\x00\x00\x00lz4|\x04\x00\x00\x00zstd).{8}",
    re.DOTALL,
)

_PARSERS = {
    Opcode.HEADER: Header.read, Opcode.FOOTER: Footer.read, Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read, Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read, Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read, Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read, Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read, Opcode.DATA_END: DataEnd.read,
}
PARSE_ERRORS = (McapError, struct.error, ValueError, KeyError, IndexError)


class _StrictStream(ReadDataStream):
    """A `ReadDataStream` over one record body that raises on a short read."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def parse_record(opcode: int, body: bytes | memoryview) -> McapRecord | None:
    """Parse one record body (trailing unknown bytes are ignored, as the spec asks).

    Returns None for opcodes we do not parse (Chunk, unknown); raises one of PARSE_ERRORS when
    the body is too short for the fields it declares.
    """
    if opcode == Opcode.MESSAGE:
        return parse_message(body)
    parser = _PARSERS.get(opcode)
    if parser is None:
        return None
    return parser(_StrictStream(BytesIO(body)))


def parse_message(body: bytes | memoryview) -> Message:
    channel_id, sequence, log_time, publish_time = MESSAGE_HEADER.unpack_from(body)
    return Message(channel_id=channel_id, log_time=log_time, data=bytes(body[22:]),
                   publish_time=publish_time, sequence=sequence)


def read_at(f: IO[bytes], offset: int, n: int) -> bytes:
    f.seek(offset)
    return f.read(n)


@dataclass
class ChunkHeader:
    start_ns: int
    end_ns: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data_offset: int  # from the start of the record body
    data_length: int

    @property
    def record_length(self) -> int:
        return self.data_offset + self.data_length


def parse_chunk_header(body: bytes | memoryview) -> ChunkHeader | None:
    """The chunk's fixed fields, or None when they are cut off or implausible."""
    if len(body) < CHUNK_FIXED.size:
        return None
    start, end, usize, crc, clen = CHUNK_FIXED.unpack_from(body)
    if clen > 16 or len(body) < CHUNK_FIXED.size + clen + 8:
        return None
    try:
        compression = bytes(body[CHUNK_FIXED.size:CHUNK_FIXED.size + clen]).decode()
    except UnicodeDecodeError:
        return None
    (dlen,) = struct.unpack_from("<Q", body, CHUNK_FIXED.size + clen)
    return ChunkHeader(start, end, usize, crc, compression, CHUNK_FIXED.size + clen + 8, dlen)


class DecompressError(Exception):
    """A chunk's data does not decompress (or claims an absurd size)."""


def decompress(compression: str, data: bytes | memoryview, uncompressed_size: int,
               partial: bool = False) -> bytes:
    """Decompress chunk data, growing the output PIECE by PIECE (never by a declared size).

    With `partial`, `data` is a cut-off prefix: return whatever the streaming decompressor could
    produce instead of raising at the end of the input.
    """
    if compression == "":
        return bytes(data)
    if compression not in COMPRESSIONS:
        raise DecompressError(f"unsupported compression {compression!r}")
    if uncompressed_size > MAX_UNCOMPRESSED:
        raise DecompressError(f"chunk claims {uncompressed_size} uncompressed bytes")
    limit = uncompressed_size if not partial else MAX_UNCOMPRESSED
    out = bytearray()
    try:
        if compression == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(
                BytesIO(bytes(data)), read_across_frames=True)
            while len(out) <= limit:
                try:
                    piece = reader.read(PIECE)
                except zstandard.ZstdError:
                    if partial:
                        break
                    raise
                if not piece:
                    break
                out += piece
        else:
            dec = lz4.frame.LZ4FrameDecompressor()
            pending = bytes(data)
            while len(out) <= limit:
                piece = dec.decompress(pending, max_length=PIECE)
                pending = b""
                out += piece
                if dec.eof or (dec.needs_input and not piece) or dec.needs_input:
                    break
    except (zstandard.ZstdError, RuntimeError, ValueError) as exc:
        if not partial:
            raise DecompressError(f"{compression} data does not decompress: {exc}") from None
    if not partial and len(out) != uncompressed_size:
        raise DecompressError(
            f"{compression} data gives {len(out)} bytes, header says {uncompressed_size}")
    return bytes(out)


def iter_inner(buf: bytes | memoryview) -> Iterator[tuple[int, int, memoryview]]:
    """(offset, opcode, body) of each complete record in `buf` (a chunk's uncompressed records).

    Stops silently at the first record that does not fit: the caller compares the last end
    offset with len(buf) to know whether the content was whole.
    """
    view = memoryview(buf)
    pos, n = 0, len(view)
    while pos + 9 <= n:
        opcode, length = RECORD_HEADER.unpack_from(view, pos)
        end = pos + 9 + length
        if end > n:
            return
        yield pos, opcode, view[pos + 9:end]
        pos = end


def inner_complete_end(buf: bytes | memoryview) -> int:
    """Offset just past the last complete record in `buf`."""
    end = 0
    for pos, _, body in iter_inner(buf):
        end = pos + 9 + len(body)
    return end


def find_next_chunk(f: IO[bytes], start: int, size: int) -> int | None:
    """Offset of the first plausible chunk record at or after `start`, for resynchronising."""
    window, overlap = 4 << 20, 64
    pos = start
    while pos < size:
        buf = read_at(f, pos, window + overlap)
        for m in _CHUNK_SIG.finditer(buf):
            off = pos + m.start()
            hdr_bytes = buf[m.start():m.end()]
            if len(hdr_bytes) < 9:
                continue
            _, length = RECORD_HEADER.unpack_from(hdr_bytes)
            header = parse_chunk_header(hdr_bytes[9:])
            # Chunks are never padded, so the record length is exactly the fields' length.
            if header is not None and header.record_length == length \
                    and header.start_ns <= header.end_ns:
                return off
        pos += window
    return None
