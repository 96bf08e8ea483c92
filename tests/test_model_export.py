"""The exported streaming step (model/export.py) and the ONNX Runtime engine (model/runtime.py):
one graph from the voxelised sweep, the previous state and the ego motion to the new state and
both grids, equal to the torch step within 1e-4 (warp included), in any point order."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from readers.transforms import from_xyz_yaw
from workbench import cli
from workbench.errors import ConfigError, OutputExistsError
from workbench.grid import curr_from_prev
from workbench.model import MotionStream, Runtime, Variant, export_onnx, save_checkpoint
from workbench.model.export import INPUT_NAMES, OUTPUT_NAMES, StreamingStep, step_inputs
from workbench.model.runtime import OnnxStep, _graph_key

from tests.model_helpers import SMALL_GRID, small_model, sweep

ort = pytest.importorskip("onnxruntime")

TOLERANCE = dict(atol=1e-4, rtol=1e-4)  # float32 sums in another order; the documented bound


def _pose(t: int) -> np.ndarray:
    """0.35 m and 4 degrees a sweep: sub-cell shifts and a rotation, so the warp is exercised."""
    return from_xyz_yaw(5.0 + 0.35 * t, -2.0 + 0.1 * t, 1.7, math.radians(30.0 + 4.0 * t))


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    """A small RNN model and its exported graph, which is also the engine cache's only entry."""
    model = small_model(Variant.RNN, seed=3)
    cache = tmp_path_factory.getbasetemp() / "onnx-cache"  # shared with test_annotate_runtime.py
    previous = os.environ.get("WORKBENCH_CACHE_DIR")
    os.environ["WORKBENCH_CACHE_DIR"] = str(cache)
    try:
        OnnxStep(model, SMALL_GRID, threads=1)
        (path,) = (cache / "onnx").glob("*.onnx")
        yield model, path
    finally:
        if previous is None:
            os.environ.pop("WORKBENCH_CACHE_DIR")
        else:
            os.environ["WORKBENCH_CACHE_DIR"] = previous


def _session(path):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def _inputs(model, points: np.ndarray):
    step = StreamingStep(model)
    pts = torch.from_numpy(points)
    voxels = step.net.voxelize(pts, torch.zeros(len(pts), dtype=torch.int64), SMALL_GRID, 1)
    return step, step_inputs(voxels, SMALL_GRID)


def test_the_graph_has_the_documented_inputs_and_outputs(graph):
    """Inputs, outputs, their element types and the config in the metadata, as docs say."""
    model, path = graph
    s = _session(path)
    assert tuple(i.name for i in s.get_inputs()) == INPUT_NAMES
    assert tuple(o.name for o in s.get_outputs()) == OUTPUT_NAMES
    types = {i.name: i.type for i in s.get_inputs()}
    assert types == {"point_features": "tensor(float)", "point_voxel": "tensor(int64)",
                     "voxel_slot": "tensor(int64)", "column_cell": "tensor(int64)",
                     "hidden_prev": "tensor(float)", "curr_from_prev": "tensor(double)"}
    c = model.config
    shapes = {o.name: o.shape for o in s.get_outputs()}
    assert shapes["hidden"] == [1, c.hidden_channels, SMALL_GRID.H, SMALL_GRID.W]
    assert shapes["velocity"] == [1, 2, SMALL_GRID.H, SMALL_GRID.W]
    assert shapes["seg_logit"] == [1, 1, SMALL_GRID.H, SMALL_GRID.W]
    assert '"variant": "rnn"' in s.get_modelmeta().custom_metadata_map["model_config"]


def test_the_graph_equals_the_torch_step_over_a_driving_sequence(graph):
    """Four sweeps with a moving, turning ego: state, velocity and logit equal the torch step's."""
    model, path = graph
    s = _session(path)
    step, _ = _inputs(model, sweep(10))
    hidden_t = hidden_o = torch.zeros(1, model.config.hidden_channels, SMALL_GRID.H, SMALL_GRID.W)
    with torch.no_grad():
        for t in range(4):
            _, inputs = _inputs(model, sweep(600, seed=t))
            matrix = torch.eye(4).double()[None]
            if t:
                matrix = torch.from_numpy(curr_from_prev(_pose(t - 1), _pose(t))[None])
            ref = step(*inputs, hidden_t, matrix)
            feeds = [x.numpy() for x in inputs] + [hidden_o.numpy(), matrix.numpy()]
            got = s.run(None, dict(zip(INPUT_NAMES, feeds)))
            for name, g, r in zip(OUTPUT_NAMES, got, ref):
                torch.testing.assert_close(torch.from_numpy(g), r, **TOLERANCE,
                                           msg=f"{name} at sweep {t}")
            hidden_t, hidden_o = ref[0], torch.from_numpy(got[0])
    assert float(hidden_t.abs().max()) > 0.1  # a state that carries something


def test_onnxruntime_stream_equals_the_torch_stream(graph):
    """MotionStream(runtime=onnxruntime) publishes the torch stream's grids, resets included."""
    model, _ = graph
    torch_stream = MotionStream(model)
    onnx_stream = MotionStream(model, runtime=Runtime.ONNXRUNTIME)
    times = [0, 1, 2, 3, 9, 10]  # a gap after the fourth sweep: both streams reset
    for t in times:
        pts = sweep(500, seed=t)
        a = torch_stream.step(pts, _pose(t), t * 100_000_000)
        b = onnx_stream.step(pts, _pose(t), t * 100_000_000)
        assert (a.reset_reason, a.history) == (b.reset_reason, b.history)
        np.testing.assert_allclose(b.dynamic_prob, a.dynamic_prob, atol=1e-4)
        sure = np.abs(a.dynamic_prob - 0.5) > 1e-3  # the mask may flip only at p = 0.5
        np.testing.assert_allclose(b.velocity[:, sure], a.velocity[:, sure], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(onnx_stream._hidden, torch_stream._hidden.contiguous(), **TOLERANCE)


def test_point_order_does_not_matter(graph):
    """The graph takes the points in any order (the voxel max-pool is order-free)."""
    model, path = graph
    s = _session(path)
    _, inputs = _inputs(model, sweep(600, seed=5))
    perm = torch.randperm(len(inputs.point_voxel), generator=torch.Generator().manual_seed(0))
    shuffled = inputs._replace(point_features=inputs.point_features[perm],
                               point_voxel=inputs.point_voxel[perm])
    hidden = np.zeros((1, model.config.hidden_channels, SMALL_GRID.H, SMALL_GRID.W), np.float32)
    state = [hidden, np.eye(4)[None]]
    a = s.run(None, dict(zip(INPUT_NAMES, [x.numpy() for x in inputs] + state)))
    b = s.run(None, dict(zip(INPUT_NAMES, [x.numpy() for x in shuffled] + state)))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-6)


def test_an_empty_sweep_runs_in_the_graph(graph):
    """A sweep with no point in the grid runs through ONNX Runtime as through torch."""
    model, _ = graph
    far = np.full((3, 4), 100.0, np.float32)
    a = MotionStream(model).step(far, _pose(0), 0)
    b = MotionStream(model, runtime="onnxruntime").step(far, _pose(0), 0)
    np.testing.assert_allclose(b.dynamic_prob, a.dynamic_prob, atol=1e-4)


def test_the_export_is_cached_per_network(graph):
    """A second engine for the same network loads the cached graph; another network gets its own."""
    model, path = graph
    stamp = path.stat().st_mtime_ns
    OnnxStep(model, SMALL_GRID, threads=2)
    assert path.stat().st_mtime_ns == stamp and len(list(path.parent.glob("*.onnx"))) == 1
    other = small_model(Variant.RNN, seed=4)
    assert _graph_key(other, SMALL_GRID) != _graph_key(model, SMALL_GRID)
    assert _graph_key(model, SMALL_GRID.__class__.square(4.0)) != _graph_key(model, SMALL_GRID)


def test_only_the_rnn_variant_exports():
    """3Dconv, PCT and no-odo have no single-state step to export: a ConfigError says so."""
    for variant in (Variant.CONV3D, Variant.PCT, Variant.NO_ODO):
        with pytest.raises(ConfigError, match="only the rnn variant"):
            StreamingStep(small_model(variant))
        with pytest.raises(ConfigError, match="rnn variant"):
            MotionStream(small_model(variant), runtime="onnxruntime")


def test_cli_export_writes_the_graph_with_the_checkpoint_named(tmp_path, capsys):
    """`workbench export CKPT --format onnx -o OUT` writes a graph that names its checkpoint."""
    ckpt = save_checkpoint(tmp_path / "small.safetensors", small_model(seed=1))
    out = tmp_path / "small.onnx"
    with pytest.raises(SystemExit) as done:
        cli.app(["export", str(ckpt), "--format", "onnx", "-o", str(out)], prog_name="workbench")
    assert done.value.code == 0
    printed = capsys.readouterr()
    assert printed.err == "" and printed.out.startswith(f"wrote {out}")
    meta = _session(out).get_modelmeta().custom_metadata_map
    assert meta["checkpoint"] == "small.safetensors" and len(meta["checkpoint_sha256"]) == 64


def test_export_refuses_to_replace_a_file_without_force(graph, tmp_path):
    """export_onnx keeps an existing file unless force=True."""
    model, _ = graph
    target = tmp_path / "m.onnx"
    target.write_bytes(b"keep")
    with pytest.raises(OutputExistsError):
        export_onnx(model, target)
    assert target.read_bytes() == b"keep"


def test_a_missing_onnxruntime_names_the_extra(tmp_path):
    """Without onnxruntime installed, asking for it is a ConfigError naming the onnx extra."""
    code = (
        "import sys; sys.modules['onnxruntime'] = None\n"
        "from tests.model_helpers import small_model\n"
        "from workbench.errors import ConfigError\n"
        "from workbench.model import MotionStream\n"
        "try:\n"
        "    MotionStream(small_model(), runtime='onnxruntime')\n"
        "except ConfigError as e:\n"
        "    print(e)\n")
    env = {**os.environ, "WORKBENCH_CACHE_DIR": str(tmp_path)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env=env, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert "motion-workbench[onnx]" in done.stdout, done.stderr


@pytest.fixture(scope="module")
def int8_graph(graph, tmp_path_factory):
    """The small network's step with its backbone in int8, calibrated on a short simulated drive."""
    from workbench.model.quantize import quantize_step
    from workbench.sim import preset_config, simulate_log

    model, _ = graph
    work = tmp_path_factory.mktemp("int8")
    log = work / "calibration.mcap"
    simulate_log(preset_config("demo", seed=2, duration_s=0.4), log)
    return model, log, quantize_step(model, work / "int8.onnx", log, sweeps=3)


def test_the_int8_graph_quantizes_the_backbone_only(graph, int8_graph):
    """Same inputs and outputs as the fp32 graph; every backbone conv, and no other, reads int8
    weights; outputs close to the fp32 graph's on the calibration drive."""
    import onnx

    from workbench.model.quantize import backbone_convs

    model, fp32 = graph
    _, log, path = int8_graph
    s, ref = _session(path), _session(fp32)
    assert [i.name for i in s.get_inputs()] == [i.name for i in ref.get_inputs()]
    assert [o.name for o in s.get_outputs()] == [o.name for o in ref.get_outputs()]
    g = onnx.load(str(path)).graph
    quantized = {n.name for n in g.node if n.op_type == "Conv"
                 and any(x.endswith("_DequantizeLinear_Output") for x in n.input[1:2])}
    convs = [n.name for n in g.node if n.op_type == "Conv"]
    wanted = set(backbone_convs(fp32))
    assert wanted and quantized == wanted, (len(quantized), len(wanted), len(convs))
    assert len(convs) > len(wanted)  # the encoder, cell and heads stay fp32
    step = OnnxStep(model, SMALL_GRID, threads=1)
    from workbench.model.quantize import calibration_feeds

    for feeds in calibration_feeds(step, model, log, 3):
        a, b = ref.run(None, feeds), s.run(None, feeds)
        for x, y in zip(a, b):
            assert np.abs(x - y).max() <= 0.1 * max(1.0, np.abs(x).max())


def test_int8_calibration_names_a_log_without_lidar(graph, tmp_path):
    """A calibration log without LiDAR is an error naming it; nothing is written."""
    from readers.writer import copy_without_topics
    from workbench.errors import SourceNotFoundError
    from workbench.model.quantize import quantize_step
    from workbench.sim import preset_config, simulate_log

    model, _ = graph
    drive = simulate_log(preset_config("demo", seed=2, duration_s=0.3), tmp_path / "d.mcap").path
    bare = copy_without_topics(drive, tmp_path / "no-lidar.mcap", ["/lidar/points"])
    with pytest.raises(SourceNotFoundError, match="no-lidar.mcap: no LiDAR topic"):
        quantize_step(model, tmp_path / "int8.onnx", bare)
    assert not (tmp_path / "int8.onnx").exists()


def test_an_onnx_graph_needs_the_onnxruntime_runtime(int8_graph, tmp_path):
    """`--onnx-graph` with the torch runtime, or a missing file, is refused with the reason."""
    model, _, path = int8_graph
    with pytest.raises(ConfigError, match="onnxruntime"):
        MotionStream(model, grid=SMALL_GRID, onnx_graph=path)
    from workbench.errors import InputError

    with pytest.raises(InputError, match="no such ONNX graph"):
        MotionStream(model, grid=SMALL_GRID, runtime="onnxruntime", onnx_graph=tmp_path / "x.onnx")
    stream = MotionStream(model, grid=SMALL_GRID, runtime="onnxruntime", onnx_graph=path)
    assert stream._onnx.path == path


def test_cli_calibration_needs_int8(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.app(["export", "--calibration", str(tmp_path / "x.mcap")], prog_name="workbench")
    assert e.value.code == 2
    assert "--int8" in capsys.readouterr().err


def test_cli_annotates_with_the_int8_graph(int8_graph, tmp_path):
    """`annotate --runtime onnxruntime --onnx-graph FILE` runs the file: every sweep published,
    grids close to the fp32 graph's."""
    from workbench.annotate import AnnotateConfig, annotate_log
    from workbench.methods import Method
    from workbench.odometry import EgoMotionConfig, PoseMode

    model, log, path = int8_graph
    weights = save_checkpoint(tmp_path / "small.safetensors", model)
    cli.app(["annotate", str(log), "-o", str(tmp_path / "cli.motion.mcap"), "--weights",
             str(weights), "--runtime", "onnxruntime", "--onnx-graph", str(path), "--quiet"],
            prog_name="workbench", standalone_mode=False)
    assert (tmp_path / "cli.motion.mcap").is_file()
    frames = {}
    for name, graph_file in (("fp32", None), ("int8", path)):
        got = []
        config = AnnotateConfig(method=Method.AMDNET, runtime=Runtime.ONNXRUNTIME,
                                onnx_graph=graph_file,
                                ego_motion=EgoMotionConfig(mode=PoseMode.LOGGED))
        annotate_log(log, tmp_path / f"{name}.motion.mcap", config=config, weights=weights,
                     on_frame=lambda s, f: got.append(f))
        frames[name] = got
    assert len(frames["int8"]) == len(frames["fp32"]) >= 3
    for a, b in zip(frames["fp32"], frames["int8"]):
        assert np.abs(a.dynamic_prob - b.dynamic_prob).max() < 0.1


def test_cli_exports_an_int8_graph_and_refuses_to_replace_it(int8_graph, tmp_path, capsys):
    """`export WEIGHTS --int8 --calibration LOG` writes the graph; a second run without --force
    is refused and leaves the file."""
    model, log, _ = int8_graph
    weights = save_checkpoint(tmp_path / "small.safetensors", model)
    out = tmp_path / "q.onnx"
    args = ["export", str(weights), "--int8", "--calibration", str(log), "--calibration-sweeps",
            "3", "-o", str(out)]
    cli.app(args, prog_name="workbench", standalone_mode=False)
    assert "backbone int8" in capsys.readouterr().out
    assert _session(out).get_outputs()[0].name == "hidden"
    before = out.read_bytes()
    with pytest.raises(OutputExistsError):
        cli.app(args, prog_name="workbench", standalone_mode=False)
    assert out.read_bytes() == before


def test_a_batch_keys_its_onnx_graph_by_content(int8_graph, graph, tmp_path):
    """`batch --onnx-graph FILE`: a graph exported again to the same path redoes the logs, the
    same graph under another path does not, and a missing graph fails before any work."""
    import shutil

    from workbench.annotate import AnnotateConfig
    from workbench.batch import BatchConfig, run_batch
    from workbench.errors import InputError
    from tests._batch import by_name, make_logs, quiet

    model, _, int8_path = int8_graph
    weights = str(save_checkpoint(tmp_path / "small.safetensors", model))
    make_logs(tmp_path / "logs", 1)
    g = tmp_path / "g.onnx"
    shutil.copyfile(graph[1], g)

    def batch(path):
        annotate = AnnotateConfig(runtime=Runtime.ONNXRUNTIME, onnx_graph=path)
        cfg = BatchConfig(out=str(tmp_path / "out"), workers=1, weights=weights, annotate=annotate)
        return quiet(run_batch, [str(tmp_path / "logs")], cfg)

    first = batch(g)
    assert first.ran == 1 and by_name(first)["drive0.mcap"]["status"] == "done"
    shutil.copyfile(int8_path, g)  # exported again: other bytes at the same path
    second = batch(g)
    assert second.ran == 1
    assert by_name(second)["drive0.mcap"]["key"] != by_name(first)["drive0.mcap"]["key"]
    moved = tmp_path / "elsewhere.onnx"
    g.rename(moved)
    third = batch(moved)
    assert third.ran == 0 and third.actions == {"skip-done": 1}
    with pytest.raises(InputError, match="no such ONNX graph"):
        batch(g)
    assert len(list((tmp_path / "out").glob("*.motion.mcap"))) == 2
