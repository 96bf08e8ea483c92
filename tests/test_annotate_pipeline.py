"""annotate's pipeline: the threaded stages change nothing in the output, the torch thread and
zstd level options, the read-ahead stage, the zero-copy protobuf encoding of large messages,
where the stage threads run (CPUs, priority)."""

from __future__ import annotations

import os
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader

from readers.writer import Compression
from tests.test_annotate import _checkpoint, _drive_log, _records
from workbench.annotate._placement import ThreadPlacement
from workbench.annotate._write_behind import WriteBehind, read_ahead
from workbench.annotate import AnnotateConfig, annotate_log, default_torch_threads
from workbench.errors import ConfigError
from workbench.methods import Method
from workbench.annotate.outputs import _point_records, _with_data

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_pipelined_and_one_thread_annotate_write_the_same_records(tmp_path):
    """Every message, attachment and channel is the same whether the stages run in threads or not."""
    src = _drive_log(tmp_path / "in.mcap", extras=True)
    weights = _checkpoint(tmp_path, moving=True)
    outs = []
    for pipelined in (True, False):
        out = tmp_path / f"out_{pipelined}.mcap"
        # The network alone, so that the synthetic log has objects to compare.
        summary = annotate_log(src, out, weights=weights,
                               config=AnnotateConfig(pipelined=pipelined, method=Method.AMDNET))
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


def test_default_torch_threads_leaves_the_pipeline_its_cores():
    """One core for the pipeline up to 7 cores, then a quarter of them, at most 3; torch at least 1."""
    assert [default_torch_threads(n) for n in (1, 2, 4, 8, 16, 64)] == [1, 1, 3, 6, 13, 61]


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


def test_read_ahead_and_write_behind_run_on_start_in_their_own_thread():
    """`on_start` runs first in the producer thread (before any item) and in the writer thread."""
    seen = []

    def items():
        seen.append(("item", threading.current_thread()))
        yield 1

    def started():
        seen.append(("start", threading.current_thread()))

    assert list(read_ahead(items(), on_start=started)) == [1]
    assert [k for k, _ in seen] == ["start", "item"] and seen[0][1] is seen[1][1]
    assert seen[0][1] is not threading.current_thread()
    seen.clear()
    behind = WriteBehind(on_start=started)
    behind.submit(lambda: seen.append(("job", threading.current_thread())))
    behind.close()
    assert [k for k, _ in seen] == ["start", "job"] and seen[0][1] is seen[1][1]


def test_placement_splits_the_cpus_and_restores_the_callers():
    """With a CPU to spare the caller's thread runs on torch's share for the block, pipeline
    threads on the rest; afterwards the caller has its CPUs back."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("needs at least 2 CPUs to split")
    placement = ThreadPlacement(1)
    assert placement.model == {cpus[0]} and placement.pipeline == set(cpus[1:])
    seen = {}
    with placement:
        seen["caller"] = os.sched_getaffinity(0)
        worker = threading.Thread(target=lambda: (placement.pipeline_thread(),
                                                  seen.setdefault("pipe", os.sched_getaffinity(0))))
        worker.start()
        worker.join()
    assert seen == {"caller": {cpus[0]}, "pipe": set(cpus[1:])}
    assert os.sched_getaffinity(0) == set(cpus)


def test_placement_without_a_spare_cpu_lowers_the_pipelines_priority_only():
    """Torch on every CPU: nothing is pinned, pipeline threads get nice 19, the caller keeps
    its priority; torch_threads=None (a batch worker) changes nothing at all."""
    cpus = os.sched_getaffinity(0)
    if len(cpus) < 2:
        pytest.skip("a 1-CPU process is left alone")
    placement = ThreadPlacement(len(cpus))
    assert placement.model is None and placement.pipeline is None and placement.pipeline_nice == 19
    nice, before = {}, os.getpriority(os.PRIO_PROCESS, 0)
    behind = WriteBehind(on_start=placement.pipeline_thread)
    behind.submit(lambda: nice.setdefault("pipe", os.getpriority(os.PRIO_PROCESS, 0)))
    behind.close()
    assert nice["pipe"] == 19 and os.getpriority(os.PRIO_PROCESS, 0) == before
    untouched = ThreadPlacement(None)
    assert not untouched.active and untouched.model is None and untouched.pipeline_nice is None


def test_annotate_pins_its_threads_for_the_call_only(tmp_path):
    """torch_threads=1 on a multi-CPU process: on_frame (the writer thread) runs on the
    pipeline's CPUs, progress (the model's thread) on torch's; the caller's CPUs come back."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("needs at least 2 CPUs to split")
    src = _drive_log(tmp_path / "in.mcap", n_sweeps=2)
    writer, model = [], []
    annotate_log(src, weights=_checkpoint(tmp_path), config=AnnotateConfig(torch_threads=1),
                 on_frame=lambda s, f: writer.append(os.sched_getaffinity(0)),
                 progress=lambda done, total: model.append(os.sched_getaffinity(0)))
    assert writer == [set(cpus[1:])] * 2 and model == [{cpus[0]}] * 2
    assert os.sched_getaffinity(0) == set(cpus)


def test_point_records_are_the_same_from_any_memory_layout():
    """/motion/points records built by whole-row copies (C-contiguous float32 points) equal
    those built field by field (any other layout): input columns, vx, vy, dynamic."""
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 5)).astype(np.float32)
    frame = SimpleNamespace(point_velocity=rng.normal(size=(500, 2)).astype(np.float32),
                            point_dynamic=rng.random(500) < 0.3)

    class Sweep(SimpleNamespace):
        fields = ("x", "y", "z", "intensity", "t")

        def __len__(self):
            return len(self.points)

    fast = _point_records(Sweep(points=points), frame)
    slow = _point_records(Sweep(points=np.asfortranarray(points)), frame)
    assert fast.tobytes() == slow.tobytes()
    np.testing.assert_array_equal(fast["z"], points[:, 2])
    np.testing.assert_array_equal(fast["vy"], frame.point_velocity[:, 1])
    np.testing.assert_array_equal(fast["dynamic"], frame.point_dynamic)
