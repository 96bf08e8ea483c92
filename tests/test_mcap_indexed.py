"""McapSource's indexed path yields what the stock seeking reader yields, in the same order."""

from __future__ import annotations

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
