"""annotate's pipeline: the threaded stages change nothing in the output, the torch thread and
zstd level options, the read-ahead stage, the zero-copy protobuf encoding of large messages."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader

from readers.writer import Compression
from tests.test_annotate import _checkpoint, _drive_log, _records
from workbench._write_behind import read_ahead
from workbench.annotate import AnnotateConfig, annotate_log, default_torch_threads
from workbench.errors import ConfigError
from workbench.outputs import _with_data

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_pipelined_and_one_thread_annotate_write_the_same_records(tmp_path):
    """Every message, attachment and channel is the same whether the stages run in threads or not."""
    src = _drive_log(tmp_path / "in.mcap", extras=True)
    weights = _checkpoint(tmp_path, moving=True)
    outs = []
    for pipelined in (True, False):
        out = tmp_path / f"out_{pipelined}.mcap"
        summary = annotate_log(src, out, weights=weights,
                               config=AnnotateConfig(pipelined=pipelined))
        outs.append((summary.sweeps, summary.moving_objects, _records(out)))
    (n1, o1, (msgs1, atts1, _, ch1)), (n2, o2, (msgs2, atts2, _, ch2)) = outs
    assert (n1, o1) == (n2, o2) and n1 == 8 and o1 > 0
    assert msgs1 == msgs2 and atts1 == atts2 and ch1 == ch2


def test_torch_threads_is_set_for_the_call_and_then_restored(tmp_path):
    """torch_threads=1: the model runs on one thread, and the caller's setting comes back."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=2)
    before = torch.get_num_threads()
    seen = []
    annotate_log(src, weights=_checkpoint(tmp_path), config=AnnotateConfig(torch_threads=1),
                 progress=lambda done, total: seen.append(torch.get_num_threads()))
    assert seen == [1, 1] and torch.get_num_threads() == before


def test_bad_torch_threads_is_a_config_error(tmp_path):
    """torch_threads=0 is refused with a message naming the option."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=1)
    with pytest.raises(ConfigError, match="torch_threads"):
        annotate_log(src, weights=_checkpoint(tmp_path), config=AnnotateConfig(torch_threads=0))


def test_bad_zstd_level_is_a_config_error_and_writes_nothing(tmp_path):
    """zstd_level=30 on a zstd input is refused (the range is named) and no output appears."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=1, compression=Compression.ZSTD)
    weights = _checkpoint(tmp_path)
    with pytest.raises(ConfigError, match=r"zstd compression level.*-131072, 22"):
        annotate_log(src, weights=weights, config=AnnotateConfig(zstd_level=30))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap", "tiny.safetensors"]


def test_default_torch_threads_leaves_one_core_to_the_pipeline():
    """All cores but one, at least one."""
    assert [default_torch_threads(n) for n in (1, 2, 8)] == [1, 1, 7]


def test_zstd_level_applies_to_a_zstd_output(tmp_path):
    """A zstd input gives a zstd output at `zstd_level`: 19 and -5 hold the same messages, 19 is smaller."""
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=4, compression=Compression.ZSTD)
    weights = _checkpoint(tmp_path)
    sizes, messages = {}, {}
    for level in (19, -5):
        out = tmp_path / f"l{level}.mcap"
        annotate_log(src, out, weights=weights, config=AnnotateConfig(zstd_level=level))
        sizes[level] = out.stat().st_size
        messages[level] = _records(out)[0]
        with open(out, "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        assert {c.compression for c in chunks} == {"zstd"}
    assert messages[19] == messages[-5] and sizes[19] < sizes[-5]


def test_read_ahead_yields_in_order_from_another_thread():
    """Items come in order, produced by a thread other than the consumer's."""
    threads = []

    def items():
        for k in range(20):
            threads.append(threading.current_thread())
            yield k

    assert list(read_ahead(items(), depth=2)) == list(range(20))
    assert threading.current_thread() not in threads


def test_read_ahead_reraises_the_producers_error_after_the_items_before_it():
    """An exception in the producing iterator reaches the consumer, after the earlier items."""
    def items():
        yield 1
        yield 2
        raise ValueError("bad record")

    got = []
    with pytest.raises(ValueError, match="bad record"):
        for x in read_ahead(items()):
            got.append(x)
    assert got == [1, 2]


def test_closing_read_ahead_stops_and_closes_the_producer():
    """Closing the consumer early ends the thread and runs the producer's cleanup."""
    closed = threading.Event()

    def items():
        try:
            k = 0
            while True:
                yield k
                k += 1
        finally:
            closed.set()

    gen = read_ahead(items(), depth=2)
    assert next(gen) == 0
    gen.close()
    assert closed.is_set()


@pytest.mark.parametrize("message, n", [(Grid(frame_id="lidar", column_count=400), 640_000),
                                        (PointCloud(frame_id="lidar", point_stride=29), 127),
                                        (PointCloud(frame_id="lidar", point_stride=29), 0)])
def test_large_message_parts_are_its_protobuf_serialisation(message, n):
    """Head, data tag and the array's buffer join to SerializeToString() of the message with data."""
    data = np.arange(n, dtype=np.uint8)
    full = type(message)()
    full.CopyFrom(message)
    full.data = data.tobytes()
    parts = _with_data(message, data)
    assert b"".join(bytes(memoryview(p)) for p in parts) == full.SerializeToString()
