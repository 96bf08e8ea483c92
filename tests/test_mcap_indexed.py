"""McapSource's indexed path yields what the stock seeking reader yields, in the same order."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader

from readers.mcap_io import McapSource
from readers.writer import Compression, LogWriter

SCHEMA = {"type": "object"}


def _write_log(path, compression: Compression) -> None:
    """Small chunks; pairs of messages share a log time, and /c runs backwards in time, so
    chunks overlap and ties cross chunk borders."""
    with LogWriter(path, compression=compression, chunk_size=300) as w:
        for i in range(120):
            w.write_json("/a" if i % 2 == 0 else "/b", "T", SCHEMA, {"i": i}, 1_000 + (i // 2) * 10)
            if i % 10 == 0:
                w.write_json("/c", "T", SCHEMA, {"i": i, "pad": "y" * 900}, 1_600 - i * 5)


def _key(item) -> tuple:
    _, channel, m = item
    return channel.topic, m.log_time, m.sequence, m.publish_time, m.data


@pytest.mark.parametrize("compression", list(Compression), ids=lambda c: c.name.lower())
@pytest.mark.parametrize("topics,start,end", [
    (None, None, None), (["/b"], None, None), (["/a", "/c"], 1_100, 1_400), (None, 1_250, 1_250),
    ([], None, None),
])
def test_indexed_path_matches_the_stock_reader(tmp_path, compression, topics, start, end):
    """Same messages, same order, for topic filters and half-open time ranges."""
    path = tmp_path / "log.mcap"
    _write_log(path, compression)
    src = McapSource(path)
    assert src.mode == "indexed"
    got = [_key(x) for x in src.iter_messages(topics, start, end)]
    with open(path, "rb") as f:
        want = [_key(x) for x in make_reader(f, validate_crcs=True).iter_messages(
            topics=topics, starting_at=start, ending_before=end, log_time_order=True)]
    assert got == want
    assert src.health.ok


@pytest.mark.parametrize("compression", list(Compression), ids=lambda c: c.name.lower())
@pytest.mark.parametrize("read_ahead", [False, True], ids=["inline", "read_ahead"])
def test_views_and_read_ahead_yield_the_same_messages(tmp_path, compression, read_ahead):
    """view_topics and read_ahead change where payloads lie and who reads, not what comes out."""
    path = tmp_path / "log.mcap"
    _write_log(path, compression)
    src = McapSource(path)
    plain = [_key(x) for x in src.iter_messages()]
    got = list(src.iter_messages(view_topics=["/c"], read_ahead=read_ahead))
    assert [(c, t, s, p, bytes(d)) for c, t, s, p, d in map(_key, got)] == plain
    kinds = {ch.topic: type(m.data) for _, ch, m in got}
    assert kinds["/a"] is bytes and kinds["/b"] is bytes
    assert kinds["/c"] is memoryview and all(
        m.data.readonly for _, ch, m in got if ch.topic == "/c")


@pytest.mark.parametrize("compression", list(Compression), ids=lambda c: c.name.lower())
def test_kept_views_are_never_overwritten(tmp_path, compression):
    """Views kept past their chunk (20 chunks of ~1.2 MB, more than the buffer pool holds)
    still equal their bytes after the iteration ended and the file was closed."""
    path = tmp_path / "log.mcap"
    rng = np.random.default_rng(0)
    with LogWriter(path, compression=compression, chunk_size=1 << 20) as w:
        cid = w.ros2_channel("/big", "sensor_msgs/msg/PointCloud2")
        for i in range(20):
            w.write_raw(cid, rng.integers(0, 8, 1_200_000, dtype=np.uint8).tobytes(), 1_000 + i)
            w.write_json("/small", "T", SCHEMA, {"i": i}, 1_000 + i)
    want = [m.data for _, _, m in McapSource(path).iter_messages()]
    got = [m.data for _, _, m in McapSource(path).iter_messages(
        view_topics=["/big"], read_ahead=True)]
    assert sum(isinstance(d, memoryview) for d in got) == 20
    assert [bytes(d) for d in got] == want


def test_read_ahead_raises_a_damaged_chunk_in_order(tmp_path):
    """With read_ahead, a chunk failing its CRC switches to the recovery scan after the
    messages before it, exactly as without: nothing lost twice, nothing yielded twice."""
    path = tmp_path / "log.mcap"
    _write_log(path, Compression.NONE)
    src = McapSource(path)
    ci = src._chunk_indexes[len(src._chunk_indexes) // 2]
    raw = bytearray(path.read_bytes())
    raw[ci.chunk_start_offset + ci.chunk_length - 3] ^= 0xFF  # inside its records: CRC fails
    path.write_bytes(bytes(raw))
    want = [_key(x) for x in McapSource(path).iter_messages()]
    damaged = McapSource(path)
    got = [_key(x) for x in damaged.iter_messages(read_ahead=True)]
    assert got == want and damaged.mode == "scan" and damaged.health.crc_failures


@pytest.mark.parametrize("compression", list(Compression), ids=lambda c: c.name.lower())
def test_views_from_a_file_object_without_a_descriptor_read_the_same(tmp_path, compression):
    """A file object with no OS descriptor (here BytesIO) is read with seek + readinto and
    gives the same messages, views included."""
    import io

    from readers._mcap_indexed import iter_indexed

    path = tmp_path / "log.mcap"
    _write_log(path, compression)
    src = McapSource(path)
    views = frozenset(cid for cid, ch in src.channels.items() if ch.topic in ("/a", "/c"))
    got = [_key(x) for x in iter_indexed(io.BytesIO(path.read_bytes()), src._chunk_indexes,
                                         src.schemas, src.channels, None, None, None, views)]
    assert [(c, t, s, p, bytes(d)) for c, t, s, p, d in got] == \
        [_key(x) for x in src.iter_messages()]
