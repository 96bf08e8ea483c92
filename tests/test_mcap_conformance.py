"""The MCAP format's own conformance suite: every variant read by the path its features send it
to (`expected_mode`) and, forced, by the scan path too (and again with payload views and the
read-ahead thread).

Each JSON in ../shared/data/mcap-conformance lists the records of one .mcap variant in file order
(chunk and message-index records implied by the `ch`/`mx` features). The test builds the binary
as the official generator does (`pad`: `01 FF FF` appended to every record but Message, Chunk,
DataEnd and Footer; chunk contents unpadded), proves the build byte-exact by recomputing the
JSON's own data-section and summary CRCs, then reads it.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import pytest
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message,
    MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset,
)

from readers.mcap_io import McapSource

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "mcap-conformance"
FILES = sorted(DATA.glob("*/*.json")) if DATA.is_dir() else []
MAGIC = b"\x89MCAP0\r\n"
PAD = b"\x01\xff\xff"
CLASSES = {c.__name__: c for c in (Attachment, AttachmentIndex, Channel, ChunkIndex, DataEnd,
                                   Footer, Header, Message, Metadata, MetadataIndex, Schema,
                                   Statistics, SummaryOffset)}
UNPADDED = (Opcode.MESSAGE, Opcode.CHUNK, Opcode.DATA_END, Opcode.FOOTER)
INT_KEYED = ("channel_message_counts", "message_index_offsets")


def _record(entry: dict):
    fields = {}
    for name, value in entry["fields"]:
        if isinstance(value, list):
            value = bytes(int(b) for b in value)
        elif isinstance(value, dict):
            value = {int(k): int(v) for k, v in value.items()} if name in INT_KEYED else value
        elif name not in ("name", "encoding", "topic", "message_encoding", "media_type",
                          "compression", "library", "profile"):
            value = int(value)
        fields[name] = value
    return CLASSES[entry["type"]](**fields)


def _serialise(record, pad: bool) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    raw = builder.end()
    opcode = raw[0]
    if not pad or opcode in UNPADDED:
        return raw
    body = raw[9:] + PAD
    return struct.pack("<BQ", opcode, len(body)) + body


def build(spec: dict) -> tuple[bytes, list]:
    """The variant's bytes, and its parsed record list (summary included)."""
    features = set(spec["meta"]["variant"]["features"])
    pad, chunked = "pad" in features, "ch" in features
    records = [_record(e) for e in spec["records"]]
    out = bytearray(MAGIC)
    chunk = bytearray()
    indexes: dict[int, list[tuple[int, int]]] = {}
    times: list[int] = []
    in_data = True
    for rec in records:
        if isinstance(rec, DataEnd):
            in_data = False
            if chunked:
                chunk_start = len(out)
                out += _serialise(Chunk(compression="", data=bytes(chunk),
                                        message_start_time=min(times, default=0),
                                        message_end_time=max(times, default=0),
                                        uncompressed_crc=zlib.crc32(chunk),
                                        uncompressed_size=len(chunk)), pad)
                assert chunk_start > 0
                if "mx" in features:
                    for cid, entries in indexes.items():
                        out += _serialise(MessageIndex(cid, entries), pad)
            assert rec.data_section_crc == zlib.crc32(out), "builder does not match the suite"
        if isinstance(rec, Footer):
            summary = bytes(out[rec.summary_start or len(out):])
            footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, rec.summary_start,
                                      rec.summary_offset_start)
            assert rec.summary_crc == zlib.crc32(footer_head, zlib.crc32(summary)), \
                "builder does not match the suite (summary CRC)"
        if in_data and chunked and isinstance(rec, (Schema, Channel, Message)):
            if isinstance(rec, Message):
                indexes.setdefault(rec.channel_id, []).append((rec.log_time, len(chunk)))
                times.append(rec.log_time)
            chunk += _serialise(rec, False)
        else:
            out += _serialise(rec, pad)
    out += MAGIC
    return bytes(out), records


def expected_mode(features: set[str], records: list) -> str:
    """The path `McapSource` must take for a variant it opens normally. The indexed path reads
    messages through the chunk indexes and needs everything else from the summary, without a
    scan: chunk indexes (`chx`, which implies chunks), every channel (`rch`: channels repeated
    in the summary) and the schema of every channel that has one (`rsh`). A variant with no
    channel at all has nothing to index. Every other variant is read by scanning."""
    channels = _data_records(records, Channel)
    schemas_known = "rsh" in features or all(c.schema_id == 0 for c in channels)
    indexed = bool(channels) and {"chx", "rch"} <= features and schemas_known
    return "indexed" if indexed else "scan"


def _data_records(records: list, kind) -> list:
    out = []
    for rec in records:
        if isinstance(rec, DataEnd):
            break
        if isinstance(rec, kind):
            out.append(rec)
    return out


@pytest.mark.skipif(not FILES, reason=f"conformance suite not found at {DATA}")
@pytest.mark.parametrize("recover", [False, True], ids=["normal", "recovery"])
@pytest.mark.parametrize("spec_path", FILES, ids=[p.stem for p in FILES])
def test_variant_reads_exactly_its_records(spec_path: Path, recover: bool, tmp_path):
    """Schemas, channels, messages (log-time order), attachments and metadata come out exactly."""
    spec = json.loads(spec_path.read_text())
    data, records = build(spec)
    path = tmp_path / "variant.mcap"
    path.write_bytes(data)
    src = McapSource(path, recover=recover)
    features = set(spec["meta"]["variant"]["features"])
    assert src.mode == ("scan" if recover else expected_mode(features, records))
    assert src.health.ok, src.health.problems
    assert src.schemas == {s.id: s for s in _data_records(records, Schema)}
    assert src.channels == {c.id: c for c in _data_records(records, Channel)}
    got = list(src.iter_messages())
    expected = sorted(_data_records(records, Message), key=lambda m: m.log_time)
    assert [m for _, _, m in got] == expected
    for schema, channel, message in got:
        assert channel == src.channels[message.channel_id]
        assert schema == (src.schemas[channel.schema_id] if channel.schema_id else None)
    assert list(src.iter_attachments()) == _data_records(records, Attachment)
    assert list(src.iter_metadata()) == _data_records(records, Metadata)


@pytest.mark.skipif(not FILES, reason=f"conformance suite not found at {DATA}")
@pytest.mark.parametrize("spec_path", FILES, ids=[p.stem for p in FILES])
def test_variant_reads_the_same_with_views_and_read_ahead(spec_path: Path, tmp_path):
    """Payload views (every topic) and the read-ahead thread give the same messages."""
    data, records = build(json.loads(spec_path.read_text()))
    path = tmp_path / "variant.mcap"
    path.write_bytes(data)
    src = McapSource(path)
    topics = [c.topic for c in src.channels.values()]
    got = [m for _, _, m in src.iter_messages(view_topics=topics, read_ahead=True)]
    expected = sorted(_data_records(records, Message), key=lambda m: m.log_time)
    assert [(m.channel_id, m.sequence, m.log_time, m.publish_time, bytes(m.data)) for m in got] \
        == [(m.channel_id, m.sequence, m.log_time, m.publish_time, m.data) for m in expected]
    assert src.health.ok, src.health.problems


def test_suite_has_every_variant():
    """All 416 variants are present when the shared folder is."""
    if not FILES:
        pytest.skip(f"conformance suite not found at {DATA}")
    assert len(FILES) == 416


def test_both_paths_serve_variants():
    """48 of the 416 variants go to the indexed path in the normal mode, the other 368 to the
    scan path: each path has variants of its own, so the mode assertion above can fail."""
    if not FILES:
        pytest.skip(f"conformance suite not found at {DATA}")
    modes = []
    for spec_path in FILES:
        spec = json.loads(spec_path.read_text())
        _, records = build(spec)
        modes.append(expected_mode(set(spec["meta"]["variant"]["features"]), records))
    assert (modes.count("indexed"), modes.count("scan")) == (48, 368)
