"""McapSource on damaged logs: cut-off files, corrupted chunks, hostile sizes, non-MCAP input.

What a cut at byte `c` guarantees (and what these tests check exactly): a message is recovered
when its chunk lies wholly before `c` (any compression), or, in an uncompressed chunk or outside
chunks, when its own record does. Recovered messages are a subset of the written ones, each
yielded once, in log-time order; a hopeless file raises `CorruptLogError` and nothing else.
"""

from __future__ import annotations

import struct
from io import BytesIO

import pytest
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Chunk, Message
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import Writer

from readers.mcap_io import McapSource
from readers.writer import Compression, LogWriter
from workbench.errors import CorruptLogError, NotMcapError

SCHEMA = {"type": "object"}


def _write_log(path, compression: Compression) -> None:
    """~40 small chunks; pairs of messages share a log time so ties cross chunk borders."""
    with LogWriter(path, compression=compression, chunk_size=400) as w:
        for i in range(240):
            topic = "/a" if i % 2 == 0 else "/b"
            w.write_json(topic, "T", SCHEMA, {"i": i, "pad": "x" * (i % 37)},
                         1_000 + (i // 2) * 10)
        w.add_metadata("meta", {"k": "v"})


def _key(channel, message: Message) -> tuple:
    return channel.topic, message.log_time, message.sequence, message.publish_time, message.data


def _read(path, **kw) -> tuple[McapSource, list[tuple]]:
    src = McapSource(path, **kw)
    return src, [_key(c, m) for _, c, m in src.iter_messages()]


def _chunks(data: bytes) -> list[tuple[int, int, str, list[tuple[int, Message]]]]:
    """(start, end, compression, [(file offset where the message record ends, message)])."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == Opcode.FOOTER:
            break
        if opcode == Opcode.CHUNK:
            chunk = Chunk.read(ReadDataStream(BytesIO(data[pos + 9:pos + 9 + length])))
            stream, n = get_chunk_data_stream(chunk)
            content = stream.read(n)
            data_start = pos + 9 + 8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8
            msgs, ipos = [], 0
            while ipos < len(content):
                op, ilen = struct.unpack_from("<BQ", content, ipos)
                if op == Opcode.MESSAGE:
                    body = ReadDataStream(BytesIO(content[ipos + 9:ipos + 9 + ilen]))
                    msgs.append((data_start + ipos + 9 + ilen, Message.read(body, ilen)))
                ipos += 9 + ilen
            out.append((pos, pos + 9 + length, chunk.compression, msgs))
        pos += 9 + length
    return out


def _guaranteed(chunks, cut: int, topics: dict[int, str]) -> set[tuple]:
    keep = set()
    for start, end, compression, msgs in chunks:
        for msg_end, m in msgs:
            if end <= cut or (compression == "" and msg_end <= cut):
                keep.add((topics[m.channel_id], m.log_time, m.sequence, m.publish_time, m.data))
    return keep


def _cuts(data: bytes, chunks) -> list[int]:
    size = len(data)
    even = [8 + (size - 9) * k // 39 for k in range(40)]
    first_start, first_end = chunks[0][0], chunks[0][1]
    mid = chunks[len(chunks) // 2]
    special = [8, 9, first_start, first_start + 20, first_start + 60, (first_start + first_end) // 2,
               first_end, first_end + 5, mid[0] + 3, mid[3][0][0] - 1, mid[3][0][0], mid[1],
               chunks[-1][1] + 2, size - 40, size - 29, size - 8, size - 1]
    return sorted(set(even + special))


@pytest.fixture(params=list(Compression), ids=lambda c: c.name.lower())
def log(request, tmp_path):
    path = tmp_path / f"log_{request.param.name}.mcap"
    _write_log(path, request.param)
    return path


def test_healthy_log_takes_the_indexed_path_and_matches_the_scan(log):
    """A healthy file is served by the stock seeking reader, and the scan gives the same."""
    src, indexed = _read(log)
    assert src.mode == "indexed" and src.health.ok
    scan_src, scanned = _read(log, recover=True)
    assert scanned == indexed and len(indexed) == 240
    assert scan_src.health.ok and scan_src.health.data_crc_ok is not False
    assert [t for _, t, *_ in indexed] == sorted(t for _, t, *_ in indexed)


def test_every_complete_message_before_a_cut_is_recovered(log, tmp_path):
    """At ~55 cut offsets: guaranteed messages all come back, none invented or repeated."""
    data = log.read_bytes()
    chunks = _chunks(data)
    assert len(chunks) > 20
    full_src, full = _read(log)
    topics = {cid: ch.topic for cid, ch in full_src.channels.items()}
    written = set(full)
    cut_path = tmp_path / "cut.mcap"
    for cut in _cuts(data, chunks):
        cut_path.write_bytes(data[:cut])
        must = _guaranteed(chunks, cut, topics)
        try:
            src, got = _read(cut_path)
        except CorruptLogError:
            assert not must, f"cut at {cut}: raised although {len(must)} messages were complete"
            continue
        assert src.health.truncated and not src.health.ok, f"cut at {cut}"
        assert len(got) == len(set(got)), f"cut at {cut}: a message came twice"
        assert set(got) <= written, f"cut at {cut}: a message was invented"
        assert must <= set(got), f"cut at {cut}: {len(must - set(got))} complete messages lost"
        assert [k[1] for k in got] == sorted(k[1] for k in got)


def test_cut_log_reports_the_lost_range(log, tmp_path):
    """A cut inside a chunk names the cut-off chunk's byte range and a lower bound on losses."""
    data = log.read_bytes()
    start, end, _, _ = _chunks(data)[5]
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:(start + end) // 2])
    src = McapSource(path)
    assert src.mode == "scan" and not src.health.has_summary
    assert (start, (start + end) // 2) in src.health.lost_byte_ranges
    assert src.health.messages_lost_exact is False


@pytest.mark.parametrize("recover", [False, True], ids=["switch-midway", "recovery"])
def test_corrupted_chunk_is_skipped_and_reported(log, tmp_path, recover):
    """A flipped byte in one chunk: it is skipped and reported; every other chunk is read."""
    data = bytearray(log.read_bytes())
    chunks = _chunks(bytes(data))
    bad_start, bad_end, _, bad_msgs = chunks[3]
    data[bad_end - 12] ^= 0xFF  # inside the chunk's (compressed) records
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    _, full = _read(log)
    src, got = _read(path, recover=recover)
    lost = {(m.log_time, m.sequence, m.data) for _, m in bad_msgs}
    assert sorted(got) == sorted(k for k in full if (k[1], k[2], k[4]) not in lost)
    assert len(got) == len(set(got))
    assert len(src.health.crc_failures) == 1 and str(bad_start) in src.health.crc_failures[0]
    assert src.health.messages_lost == len(bad_msgs) and src.health.messages_lost_exact
    assert (bad_start, bad_end) in src.health.lost_byte_ranges


def test_hostile_record_length_does_not_allocate_and_resyncs(log, tmp_path):
    """A chunk whose length field claims 2**62 bytes: no huge allocation, later chunks read."""
    data = bytearray(log.read_bytes())
    chunks = _chunks(bytes(data))
    start = chunks[4][0]
    data[start + 1:start + 9] = struct.pack("<Q", 2**62)
    path = tmp_path / "hostile.mcap"
    path.write_bytes(bytes(data))
    src, got = _read(path)
    _, full = _read(log)
    assert src.mode == "scan" and not src.health.ok
    assert set(got) <= set(full) and len(got) == len(set(got))
    later = {k for k in full if k[1] > chunks[5][3][0][1].log_time}
    assert later <= set(got)


def test_hostile_uncompressed_size_skips_only_that_chunk(tmp_path):
    """A zstd chunk claiming 2**60 uncompressed bytes is reported, not decompressed into RAM."""
    path = tmp_path / "log.mcap"
    _write_log(path, Compression.ZSTD)
    data = bytearray(path.read_bytes())
    chunks = _chunks(bytes(data))
    start = chunks[2][0]
    data[start + 9 + 16:start + 9 + 24] = struct.pack("<Q", 2**60)
    path.write_bytes(bytes(data))
    src, got = _read(path)
    assert len(src.health.crc_failures) == 1 and "claims" in src.health.crc_failures[0]
    assert len(got) == 240 - len(chunks[2][3])


def test_unchunked_log_cut_keeps_every_whole_message_record(tmp_path):
    """Outside chunks, every message record wholly before the cut is recovered."""
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        sid = w.register_schema("T", "jsonschema", b"{}")
        cid = w.register_channel("/a", "json", sid)
        for i in range(50):
            w.add_message(cid, log_time=i, data=b"%d" % i, publish_time=i, sequence=i)
        w.finish()
    data = path.read_bytes()
    ends, pos = [], 8  # end offset of every message record
    while pos < len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        pos += 9 + length
        if opcode == Opcode.MESSAGE:
            ends.append(pos)
    cut = (ends[20] + ends[21]) // 2
    path.write_bytes(data[:cut])
    src, got = _read(path)
    assert [k[1] for k in got] == list(range(21)) and src.health.truncated


def test_time_going_backwards_is_counted_per_topic(tmp_path):
    """check() counts per-topic log-time reversals in file order; iteration stays sorted."""
    path = tmp_path / "back.mcap"
    with LogWriter(path, compression=Compression.NONE, chunk_size=300) as w:
        for t in (10, 20, 15, 30, 25, 40):
            w.write_json("/a", "T", SCHEMA, {"t": t}, t)
        w.write_json("/b", "T", SCHEMA, {}, 5)
    src = McapSource(path)
    assert src.check().time_backwards == {"/a": 2}
    assert [m.log_time for _, _, m in src.iter_messages()] == [5, 10, 15, 20, 25, 30, 40]


def test_not_mcap_raises_not_mcap_error(tmp_path):
    """A file without the MCAP magic raises NotMcapError naming what it found."""
    path = tmp_path / "x.mcap"
    path.write_bytes(b"PK\x03\x04 definitely a zip file")
    with pytest.raises(NotMcapError, match="expected magic"):
        McapSource(path)


def test_empty_file_raises_not_mcap_error(tmp_path):
    """A zero-length file raises NotMcapError saying it is empty."""
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    with pytest.raises(NotMcapError, match="empty"):
        McapSource(path)


def test_magic_only_raises_corrupt_log_error(tmp_path):
    """A file holding nothing but the magic is hopeless: CorruptLogError says what was found."""
    path = tmp_path / "magic.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(CorruptLogError, match="without its footer"):
        McapSource(path)


def test_info_facts_come_from_the_summary(log):
    """Counts, time span and chunk list for `workbench info` without reading the chunks."""
    src = McapSource(log)
    assert src.message_count == 240
    assert src.channel_message_counts == {cid: 120 for cid in src.channels}
    assert (src.start_ns, src.end_ns) == (1_000, 1_000 + 119 * 10)
    assert len(src.chunks) > 20 and not src.health.checked
    assert [m.name for m in src.iter_metadata()] == ["meta"]


@pytest.mark.parametrize("compression", [Compression.LZ4, Compression.ZSTD], ids=["lz4", "zstd"])
def test_cut_off_compressed_chunk_gives_its_decodable_prefix(tmp_path, compression):
    """A 1 MiB compressed chunk cut in half still yields the messages its whole blocks hold."""
    path = tmp_path / "big.mcap"
    with LogWriter(path, compression=compression, chunk_size=1 << 20) as w:
        cid = w.json_channel("/a", "T", SCHEMA)
        for i in range(80):
            w.write_raw(cid, bytes((i * 7 + k) % 13 for k in range(20_000)), i)
    data = path.read_bytes()
    first = _chunks(data)[0]
    path.write_bytes(data[:(first[0] + first[1]) // 2])
    src, got = _read(path)
    assert src.health.salvaged_messages > 0
    assert [k[1] for k in got] == list(range(len(got)))  # a prefix, in order, nothing invented


def test_check_finds_a_corrupt_chunk_before_iteration(log, tmp_path):
    """check() on a file whose summary looks fine reports the bad chunk and picks the scan path."""
    data = bytearray(log.read_bytes())
    bad_start, bad_end, _, _ = _chunks(bytes(data))[7]
    data[bad_end - 12] ^= 0xFF
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    src = McapSource(path)
    assert src.mode == "indexed" and src.health.ok  # only the structure was looked at
    assert not src.check().ok and src.mode == "scan"
    assert src.header is not None and src.header.library.startswith("motion-workbench")


def test_missing_file_raises_a_typed_error(tmp_path):
    """A path that is not a file raises a WorkbenchError, not an OSError."""
    from workbench.errors import WorkbenchError
    with pytest.raises(WorkbenchError, match="not a file"):
        McapSource(tmp_path / "nope.mcap")


def test_describe_never_says_at_least_zero():
    """A loss that could not be counted reads "unknown", not "at least 0"."""
    from readers.mcap_health import LogHealth

    uncounted = LogHealth(truncated=True, messages_lost=0, messages_lost_exact=False)
    counted = LogHealth(truncated=True, messages_lost=3, messages_lost_exact=False)
    assert "messages lost: unknown (no index left to count them)" in uncounted.describe()
    assert "messages lost: at least 3" in counted.describe()
    assert not any("lost" in line for line in LogHealth(truncated=True).describe())
