"""`readers._mcap_write.ChunkedMcapWriter` (what `LogWriter` writes with): the same file as mcap's
own Writer, a compression level that takes effect, message data given as parts, the background
I/O thread, given ids and chunks copied whole from another file."""

from __future__ import annotations

import io
import random
import struct

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from readers._mcap_write import ChunkedMcapWriter
from readers.writer import Compression, LogWriter
from workbench.errors import ConfigError

CODECS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "": CompressionType.NONE}


def _fill(w, seed: int = 0) -> None:
    """Schemas, channels (one registered after an attachment), out-of-order log times, an
    explicit flush, an attachment and metadata: every record kind the writers write."""
    rng = random.Random(seed)
    w.start(profile="ros2", library="test")
    s = w.register_schema("S", "jsonschema", b"{}")
    a = w.register_channel("/a", "json", s, {"k": "v"})
    w.add_attachment(create_time=5, log_time=6, name="calib", media_type="text/plain", data=b"x")
    b = w.register_channel("/b", "cdr", 0)
    for i in range(200):
        w.add_message(channel_id=a if i % 3 else b, log_time=1000 + (i if i % 7 else -i),
                      data=rng.randbytes(8 * (i % 50 + 1)), publish_time=i, sequence=i)
        if i == 120:
            w.flush()
    w.add_metadata("m", {"a": "b"})
    w.finish()


@pytest.mark.parametrize("codec", ["zstd", "lz4", ""])
def test_default_level_writes_mcaps_own_file_byte_for_byte(codec):
    """At the codec's default level the file equals mcap.writer.Writer's (all indexes, CRCs)."""
    theirs, ours = io.BytesIO(), io.BytesIO()
    _fill(Writer(theirs, chunk_size=1000, compression=CODECS[codec], index_types=IndexType.ALL,
                 enable_crcs=True))
    _fill(ChunkedMcapWriter(ours, chunk_size=1000, codec=codec))
    assert ours.getvalue() == theirs.getvalue()


def _messages(path) -> list[tuple]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in reader.iter_messages(log_time_order=False)]


def _write_log(path, level: int | None, payload: bytes) -> None:
    with LogWriter(path, compression=Compression.ZSTD, compression_level=level,
                   chunk_size=64 * 1024) as w:
        cid = w.json_channel("/data", "Data", {"type": "object"})
        for k in range(40):
            w.write_raw(cid, payload + bytes([k]), 1_000 + k)


def test_compression_level_takes_effect_and_the_stock_reader_reads_it(tmp_path):
    """zstd level 19 and -5 files hold the same messages (stock reader, CRCs checked); 19 is smaller."""
    rng = np.random.default_rng(0)
    payload = np.repeat(rng.integers(0, 8, 4000, dtype=np.uint8), 3).tobytes()  # compressible
    sizes = {}
    for level in (19, -5):
        path = tmp_path / f"l{level}.mcap"
        _write_log(path, level, payload)
        sizes[level] = path.stat().st_size
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    assert _messages(tmp_path / "l19.mcap") == _messages(tmp_path / "l-5.mcap")
    assert len(_messages(tmp_path / "l19.mcap")) == 40
    assert sizes[19] < 0.8 * sizes[-5]


@pytest.mark.parametrize("compression, level", [(Compression.ZSTD, 23), (Compression.LZ4, -1),
                                                (Compression.NONE, 1), (Compression.ZSTD, 1.5)])
def test_bad_compression_level_is_a_config_error(tmp_path, compression, level):
    """A level outside the codec's range (or any level without compression) names the range."""
    with pytest.raises(ConfigError, match="level"):
        LogWriter(tmp_path / "x.mcap", compression=compression, compression_level=level)
    assert not (tmp_path / "x.mcap").exists()


def test_message_parts_are_written_as_their_concatenation(tmp_path):
    """write_raw with [bytes, numpy array, bytes] parts writes the same file as the joined bytes."""
    big = np.arange(100_000, dtype=np.float32)  # a large part: copied by numpy, not joined
    parts = [b"head", big, b"tail"]
    for name, data in (("parts", parts), ("joined", b"head" + big.tobytes() + b"tail")):
        with LogWriter(tmp_path / f"{name}.mcap", compression=Compression.LZ4,
                       separate_large_bytes=64 * 1024) as w:
            cid = w.json_channel("/x", "X", {})
            small = w.json_channel("/small", "Small", {})
            for k in range(3):
                w.write_raw(cid, data, 10 + k)
                w.write_raw(small, b"{}", 10 + k)
    assert (tmp_path / "parts.mcap").read_bytes() == (tmp_path / "joined.mcap").read_bytes()
    assert _messages(tmp_path / "parts.mcap")[0][4] == b"head" + big.tobytes() + b"tail"


@pytest.mark.parametrize("codec", ["zstd", "lz4", ""])
def test_background_writes_the_same_file(codec):
    """With `background` (chunks compressed and written in a thread) the bytes are the same."""
    fore, back = io.BytesIO(), io.BytesIO()
    _fill(ChunkedMcapWriter(fore, chunk_size=1000, codec=codec))
    _fill(ChunkedMcapWriter(back, chunk_size=1000, codec=codec, background=True))
    assert back.getvalue() == fore.getvalue()


def test_background_write_error_surfaces_in_the_caller():
    """An error of the stream in the I/O thread is raised by a later call, not lost."""
    class Failing(io.BytesIO):
        def write(self, data):
            if self.tell() > 2000:
                raise OSError("disk full")
            return super().write(data)

    w = ChunkedMcapWriter(Failing(), chunk_size=500, codec="", background=True)
    w.start()
    cid = w.register_channel("/a", "json", 0)
    with pytest.raises(OSError, match="disk full"):
        for k in range(1000):
            w.add_message(channel_id=cid, log_time=k, data=b"x" * 100, publish_time=k)
        w.finish()
    w.close()


def test_given_ids_are_kept_and_new_ones_come_above_them():
    """register_schema/channel with ids keep them; without, the next id is above the largest."""
    w = ChunkedMcapWriter(io.BytesIO(), codec="")
    w.start()
    assert w.register_schema("S", "jsonschema", b"{}", schema_id=7) == 7
    assert w.register_schema("T", "jsonschema", b"{}") == 8
    assert w.register_channel("/a", "json", 7, channel_id=5) == 5
    assert w.register_channel("/b", "json", 8) == 6
    with pytest.raises(ValueError, match="taken"):
        w.register_channel("/c", "json", 8, channel_id=5)


def _chunk_records(path) -> list[tuple]:
    """(chunk record bytes, message index bytes, ChunkIndex) of every chunk of a file."""
    data = open(path, "rb").read()
    with open(path, "rb") as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    return [(data[ci.chunk_start_offset:ci.chunk_start_offset + ci.chunk_length],
             data[ci.chunk_start_offset + ci.chunk_length:
                  ci.chunk_start_offset + ci.chunk_length + ci.message_index_length], ci)
            for ci in indexes]


def test_copied_chunks_read_back_with_their_messages_indexes_and_statistics(tmp_path):
    """Chunks copied with add_chunk into a new file (same channel ids, plus a new channel):
    the stock reader finds every message through the indexes, and the statistics add up."""
    src = tmp_path / "in.mcap"
    with LogWriter(src, compression=Compression.ZSTD, chunk_size=2000) as w:
        a, b = w.json_channel("/a", "A", {}), w.json_channel("/b", "B", {})
        for k in range(60):
            w.write_raw(a if k % 3 else b, b'{"k": %d}' % k, 1000 + k, sequence=k)
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    out = io.BytesIO()
    w = ChunkedMcapWriter(out, chunk_size=2000, codec="zstd", background=True)
    w.start()
    for s in summary.schemas.values():
        w.register_schema(s.name, s.encoding, s.data, schema_id=s.id)
    for c in summary.channels.values():
        w.register_channel(c.topic, c.message_encoding, c.schema_id, c.metadata, channel_id=c.id)
    new = w.register_channel("/new", "json", 0)
    w.add_message(channel_id=new, log_time=999, data=b"{}", publish_time=999)
    for record, indexes, ci in _chunk_records(src):
        at = {cid: off - ci.chunk_start_offset - ci.chunk_length
              for cid, off in ci.message_index_offsets.items()}
        counts = {cid: (struct.unpack_from("<I", indexes, o + 9 + 2)[0]) // 16
                  for cid, o in at.items()}
        w.add_chunk(record, indexes, start=ci.message_start_time, end=ci.message_end_time,
                    compression=ci.compression, compressed_size=ci.compressed_size,
                    uncompressed_size=ci.uncompressed_size, index_offsets=at, counts=counts)
    w.finish()
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(out.getvalue())
    got = _messages(copy)
    assert sorted(got) == sorted([("/new", 999, 999, 0, b"{}")] + _messages(src))
    with open(copy, "rb") as f:
        reader = make_reader(f)
        st = reader.get_summary().statistics
        by_time = [m.log_time for _, _, m in reader.iter_messages(log_time_order=True)]
    assert st.message_count == 61 and sum(st.channel_message_counts.values()) == 61
    assert (st.message_start_time, st.message_end_time) == (999, 1059)
    assert by_time == sorted(by_time) and len(by_time) == 61
    originals = {r for r, _, _ in _chunk_records(src)}
    assert originals <= {r for r, _, _ in _chunk_records(copy)}
