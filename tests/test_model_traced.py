"""The torch runtime's RNN step as TorchScript graphs (`workbench.model.traced`): the eager
step's outputs bit for bit, traced once and cached on disk."""

from __future__ import annotations

import warnings
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

import workbench.model.traced as traced
from tests.model_helpers import poses, small_model, sweep
from workbench.model import MotionStream, load_checkpoint, weights_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _fresh_graphs(monkeypatch):
    """Each test starts without this process's traced graphs."""
    monkeypatch.setattr(traced, "_GRAPHS", OrderedDict())


def _sequence(T: int = 10):
    """(points, pose, t_ns) of a drive with every case the stream knows: clouds of different
    sizes, a pose missing (a reset), a time gap (a reset), an empty sweep and one with no point
    inside the grid (both run eagerly), then a sweep stepped from the state they left."""
    world = poses(T)
    out = []
    for t in range(T):
        pts = sweep(300 + 40 * t, seed=t)
        pose, t_ns = world[t], t * 100_000_000
        if t == 3:
            pose = None
        if t >= 6:
            t_ns += 1_000_000_000
        if t == 7:
            pts = pts[:0]
        if t == 8:
            pts = pts + np.float32([50.0, 0.0, 0.0, 0.0])
        out.append((pts, pose, t_ns))
    return out


def _same(a, b) -> bool:
    return (np.array_equal(a.velocity, b.velocity) and np.array_equal(a.dynamic_prob, b.dynamic_prob)
            and a.reset == b.reset and a.reset_reason == b.reset_reason and a.history == b.history)


@pytest.mark.parametrize("kw", [{}, {"state_stride": 2}], ids=["stride1", "stride2"])
def test_the_traced_step_equals_the_eager_one_bit_for_bit(kw):
    model = small_model(**kw)
    graphs, eager = MotionStream(model), MotionStream(model, traced=False)
    assert graphs._traced is not None and eager._traced is None
    for pts, pose, t_ns in _sequence():
        a, b = graphs.step(pts, pose, t_ns), eager.step(pts, pose, t_ns)
        assert _same(a, b)
        assert (graphs._hidden is None) == (eager._hidden is None)
        if eager._hidden is not None:
            assert torch.equal(graphs._hidden, eager._hidden)
    # The voxeliser, a sequence's first steps and the later ones.
    assert set(graphs._traced._graphs) == {"voxels", "first", "next"}


def test_the_fast_network_on_the_demo_log_traced_equals_eager():
    from readers import open_log
    from workbench.inputs import InputAdapter

    model, _ = load_checkpoint(weights_path("fast"))
    adapter = InputAdapter(model.config.point_features)
    graphs, eager = MotionStream(model), MotionStream(model, traced=False)
    for _, s in zip(range(5), open_log(ROOT / "examples" / "demo.mcap").sweeps()):
        pts = adapter(s)
        assert _same(graphs.step(pts, s.world_from_sensor, s.t_ns),
                     eager.step(pts, s.world_from_sensor, s.t_ns))


def test_graphs_are_cached_on_disk_and_loaded_without_tracing(tmp_path, monkeypatch):
    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(tmp_path))
    model, seq = small_model(), _sequence(3)
    first = MotionStream(model, graph_cache=True)
    want = [first.step(*s) for s in seq]
    files = sorted(p.name.rsplit("-", 1)[1] for p in (tmp_path / "torchscript").iterdir())
    assert files == ["first.pt", "next.pt", "voxels.pt"]

    monkeypatch.setattr(traced, "_GRAPHS", OrderedDict())  # a new process: only the disk has them

    def no_trace(*a, **k):
        raise AssertionError("traced again")

    monkeypatch.setattr(traced.TracedStep, "_trace", no_trace)
    second = MotionStream(model, graph_cache=True)
    assert all(_same(second.step(*s), w) for s, w in zip(seq, want))
    # Other weights are other graphs.
    other = MotionStream(small_model(seed=1), graph_cache=True)
    assert other._traced.key != second._traced.key


def test_a_damaged_cache_file_is_traced_again_and_an_unwritable_cache_is_skipped(tmp_path,
                                                                                 monkeypatch):
    model, seq = small_model(), _sequence(3)
    eager = MotionStream(model, traced=False)
    want = [eager.step(*x) for x in seq]
    assert [w.history for w in want] == [0, 1, 2]
    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(tmp_path))
    stream = MotionStream(model, graph_cache=True)
    for kind in ("voxels", "first", "next"):
        path = stream._traced.path(kind)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"not a TorchScript archive")
    assert all(_same(stream.step(*s), w) for s, w in zip(seq, want))
    assert traced._load(stream._traced.path("first")) is not None  # rewritten whole

    monkeypatch.setattr(traced, "_GRAPHS", OrderedDict())
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(blocker / "cache"))  # cannot be created
    stream = MotionStream(model, graph_cache=True)
    assert all(_same(stream.step(*s), w) for s, w in zip(seq, want))
    assert not list(tmp_path.glob("**/.*.tmp"))


def test_the_process_keeps_a_few_networks_graphs(monkeypatch):
    monkeypatch.setattr(traced, "_KEEP", 4)
    pts = sweep(300)
    for seed in range(3):
        stream = MotionStream(small_model(seed=seed))
        for t in range(2):
            stream.step(pts, np.eye(4), t * 100_000_000)
    kept = list(traced._GRAPHS)
    assert len(kept) == 4 and [k for k, _ in kept].count(stream._traced.key) == 3


def test_a_graph_of_other_code_or_an_unfolded_model_is_not_used(monkeypatch):
    """The cache key holds the model's source: graphs traced by another version of the code are
    not loaded. `optimize=False` (the model as it is, BatchNorm unfolded) runs eagerly."""
    model = small_model()
    key = MotionStream(model)._traced.key
    read = Path.read_bytes

    def edited(path):  # the same files, one of them changed
        data = read(path)
        return data + b"\n# edited" if path.name == "voxelize.py" else data

    traced.code_digest.cache_clear()
    monkeypatch.setattr(Path, "read_bytes", edited)
    try:
        assert MotionStream(model)._traced.key != key
    finally:
        monkeypatch.undo()
        traced.code_digest.cache_clear()
    assert MotionStream(model)._traced.key == key
    assert MotionStream(model, optimize=False)._traced is None


def test_the_torchscript_export_runs_the_stream_s_step_bit_for_bit(tmp_path):
    """`export_torchscript`: one archive whose `forward` voxelises and whose `first` / `next` step,
    as a LibTorch user calls them, gives the eager stream's outputs; config, grid and metadata
    ride along as extra files."""
    import json

    from workbench.errors import ConfigError, OutputExistsError
    from workbench.grid import curr_from_prev
    from workbench.model import AMDNetOutput, Variant, export_torchscript

    model = small_model(state_stride=2)
    path = export_torchscript(model, tmp_path / "m.pt", metadata={"checkpoint": "x"})
    extra = {"model_config.json": "", "grid.json": "", "metadata.json": ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        graph = torch.jit.load(str(path), _extra_files=extra)
    assert json.loads(extra["model_config.json"])["state_stride"] == 2
    assert json.loads(extra["metadata.json"]) == {"checkpoint": "x"}
    eager = MotionStream(model, traced=False)
    hidden, last = None, None
    with torch.inference_mode():
        for pts, pose, t_ns in _sequence(6)[:3] + [(sweep(500, seed=9), poses(5)[4], 500_000_000)]:
            want = eager.step(pts, pose, t_ns)
            fields = graph(torch.from_numpy(pts))
            if hidden is None:
                hidden, velocity, seg = graph.first(*fields, torch.zeros(0), torch.zeros(0))
            else:
                cfp = torch.from_numpy(curr_from_prev(last, pose)[None])
                hidden, velocity, seg = graph.next(*fields, hidden, cfp)
            last = pose
            out = AMDNetOutput(velocity, seg)
            assert np.array_equal(out.masked_velocity(model.config.seg_threshold)[0].numpy(),
                                  want.velocity)
            assert torch.equal(hidden, eager._hidden)
    with pytest.raises(OutputExistsError):
        export_torchscript(model, path)
    with pytest.raises(ConfigError, match="rnn"):
        export_torchscript(small_model(Variant.CONV3D), tmp_path / "c.pt")


def test_cli_exports_torchscript_beside_the_checkpoint_and_refuses_int8(tmp_path, capsys):
    """`workbench export CKPT --format torchscript` writes CKPT.pt naming its checkpoint;
    `--int8` is an ONNX option and says so."""
    import json

    from workbench import cli
    from workbench.model import save_checkpoint

    ckpt = save_checkpoint(tmp_path / "small.safetensors", small_model(seed=1))
    with pytest.raises(SystemExit) as done:
        cli.app(["export", str(ckpt), "--format", "torchscript"], prog_name="workbench")
    assert done.value.code == 0
    assert capsys.readouterr().out.startswith(f"wrote {tmp_path / 'small.pt'}")
    extra = {"metadata.json": ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.load(str(tmp_path / "small.pt"), _extra_files=extra)
    assert json.loads(extra["metadata.json"])["checkpoint"] == "small.safetensors"
    with pytest.raises(SystemExit) as done:
        cli.app(["export", str(ckpt), "--format", "torchscript", "--int8"], prog_name="workbench")
    assert done.value.code == 2 and "ONNX" in capsys.readouterr().err


def test_a_cache_file_damaged_inside_is_not_run(tmp_path, monkeypatch):
    """A cached graph whose bytes no longer match their digest (here: one byte inside changed,
    the archive may still load) is traced again, not run."""
    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(tmp_path))
    model, seq = small_model(), _sequence(3)
    eager = MotionStream(model, traced=False)
    want = [eager.step(*x) for x in seq]
    first = MotionStream(model, graph_cache=True)
    [first.step(*x) for x in seq]
    path = first._traced.path("first")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))
    assert traced._load(path) is None
    monkeypatch.setattr(traced, "_GRAPHS", OrderedDict())
    again = MotionStream(model, graph_cache=True)
    assert all(_same(again.step(*x), w) for x, w in zip(seq, want))
    assert traced._load(path) is not None  # written again whole


def test_an_unreadable_cache_or_a_failed_trace_runs_eagerly(tmp_path, monkeypatch):
    """A cache file that cannot be read costs nothing but the cache; a network the tracer
    cannot follow runs eagerly, with one warning."""
    model, seq = small_model(), _sequence(3)
    eager = MotionStream(model, traced=False)
    want = [eager.step(*x) for x in seq]
    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(tmp_path))
    MotionStream(model, graph_cache=True).step(*seq[0])  # the cache holds the graphs
    monkeypatch.setattr(traced, "_GRAPHS", OrderedDict())
    traced.code_digest()  # read before the files become unreadable
    read = Path.read_bytes

    def no_access(self):
        if self.suffix == ".pt":
            raise PermissionError(13, "Permission denied", str(self))
        return read(self)

    monkeypatch.setattr(Path, "read_bytes", no_access)
    stream = MotionStream(model, graph_cache=True)
    assert all(_same(stream.step(*x), w) for x, w in zip(seq, want))
    monkeypatch.setattr(Path, "read_bytes", read)

    monkeypatch.setattr(traced, "_GRAPHS", OrderedDict())

    def untraceable(*a, **k):
        raise RuntimeError("cannot follow this network")

    monkeypatch.setattr(traced, "_trace_checked", untraceable)
    stream = MotionStream(model)
    with pytest.warns(UserWarning, match="runs eagerly"):
        got = [stream.step(*x) for x in seq]
    assert stream._traced.failed and all(_same(g, w) for g, w in zip(got, want))


def test_under_cpu_autocast_the_stream_runs_eagerly():
    """The graphs are fp32: under autocast the eager step runs (as it would without graphs),
    before or after the graphs were traced."""
    model, seq = small_model(), _sequence(3)
    for order in ("graphs first", "autocast first"):
        graphs, eager = MotionStream(model), MotionStream(model, traced=False)
        if order == "graphs first":
            graphs.step(*seq[0]), eager.step(*seq[0])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            for x in seq[1:]:
                assert _same(graphs.step(*x), eager.step(*x))
        assert _same(graphs.step(*seq[0]), eager.step(*seq[0]))  # fp32 again (a reset)


def test_what_the_tracer_may_bake_in_is_the_listed_shape_checks():
    """Tracing warns only at the sites `_BAKED` lists (and affine_grid's checks); a warning
    elsewhere makes the trace fail, and the step run eagerly."""
    import unittest.mock as mock

    model, seq = small_model(state_stride=2), _sequence(3)
    seen = []
    check = traced._baked_ok

    def spy(message):
        seen.append((Path(message.filename).name, check(message)))
        return check(message)

    with mock.patch.object(traced, "_baked_ok", spy):
        stream = MotionStream(model)
        [stream.step(*x) for x in seq]
    assert not stream._traced.failed and seen and all(ok for _, ok in seen)
    assert {name for name, _ in seen} == set(traced._BAKED) | {"functional.py"}
    bad = warnings.WarningMessage("x", torch.jit.TracerWarning, traced.__file__, 1)
    assert not traced._baked_ok(bad)


def test_a_warning_raised_while_tracing_is_passed_on():
    """The tracer's warnings are caught while a graph is traced; any other warning of that
    moment (annotate's reader and writer run meanwhile) still reaches the user."""
    import unittest.mock as mock

    model, seq = small_model(), _sequence(2)
    step = traced._Step.forward

    def noisy(self, *a):
        warnings.warn("a pose could not be registered", UserWarning)
        return step(self, *a)

    with mock.patch.object(traced._Step, "forward", noisy):
        with pytest.warns(UserWarning, match="could not be registered"):
            MotionStream(model).step(*seq[0])


def test_annotate_writes_the_same_bytes_with_the_graphs_as_eagerly(tmp_path, monkeypatch):
    """End to end: the demo log annotated (hybrid, the fast network) with the traced step and
    with the eager one gives byte-identical files."""
    import workbench.model.stream as stream_module
    from workbench.annotate import AnnotateConfig, annotate_log

    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(tmp_path / "cache"))
    demo, config = ROOT / "examples" / "demo.mcap", AnnotateConfig(end_s=2.5)
    annotate_log(demo, tmp_path / "graphs.mcap", config=config, weights="fast")
    assert len(list((tmp_path / "cache" / "torchscript").glob("*.pt"))) == 3  # the graphs ran
    monkeypatch.setattr(stream_module, "TracedStep", lambda *a, **k: None)
    summary = annotate_log(demo, tmp_path / "eager.mcap", config=config, weights="fast")
    assert summary.sweeps >= 15
    assert (tmp_path / "graphs.mcap").read_bytes() == (tmp_path / "eager.mcap").read_bytes()
