"""`workbench eval` end to end: tiny synthetic logs written here, the Argoverse 2 sample, a tiny
random AMDNet checkpoint and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from readers.groundtruth import (BOXES_SCHEMA, BOXES_SCHEMA_NAME, BOXES_TOPIC, CLASSES, POINTS_TOPIC,
                                 Box, boxes_to_json, point_gt_dtype)
from readers.ros2_encode import pointcloud2, transform_stamped
from readers.transforms import from_xyz_yaw, invert, transform_points
from readers.writer import LogWriter
from workbench.errors import DecodeError, OutputExistsError, SourceNotFoundError
from workbench.eval import EvalConfig, build_methods, evaluate, make_baseline, write_report
from workbench.eval.runner import ModelMethod

AV2_LOG = Path(__file__).resolve().parents[2] / "shared" / "data" / "av2-sample" / "7fab2350"
T0 = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
EGO_YAW = 0.1  # the sensor axes are not the world axes: GT must be in the sensor's
# (id, class, centre xyz, size lwh, world velocity) of the objects; the dog is never labelled.
OBJECTS = ((1, "car", (12.0, 3.0, 0.75), (4.0, 2.0, 1.5), (6.0, 0.0, 0.0)),
           (2, "dog", (20.0, -4.0, 0.3), (0.8, 0.3, 0.6), (0.0, 1.5, 0.0)),
           (3, "parked_car", (25.0, 6.0, 0.75), (4.0, 2.0, 1.5), (0.0, 0.0, 0.0)))
QUIET = EvalConfig(untwist=False)  # the synthetic clouds carry no per-point time


def _pose(t_s: float) -> np.ndarray:
    return from_xyz_yaw(2.0 * t_s, 0.0, 1.8, EGO_YAW)  # world_from_sensor, 2 m/s along world x


def _scene(rng):
    """World points of the static scene and, per object, points in its own box frame."""
    ground = np.c_[rng.uniform(-5, 45, (5000, 2)) * [1, 0.8], np.zeros(5000)]
    walls = np.c_[rng.uniform(-5, 45, 3000), np.repeat([-15.0, 15.0], 1500), rng.uniform(0, 3, 3000)]
    objects = []
    for _, _, _, size, _ in OBJECTS:
        local = rng.uniform(-0.5, 0.5, (300, 3)) * size
        face = rng.integers(0, 3, 300)
        local[np.arange(300), face] = np.sign(local[np.arange(300), face]) * np.array(size)[face] / 2
        objects.append(local)
    return ground, walls, objects


def write_log(path: Path, *, n_sweeps: int = 3, gt: str = "points", ground_flags: bool = True,
              drop_gt_row: bool = False) -> list[dict]:
    """A tiny drive past a moving car, a moving dog and a parked car; returns per sweep the
    sensor-frame points and their GT (for expected values)."""
    rng = np.random.default_rng(0)
    ground, walls, objects = _scene(rng)
    truth = []
    with LogWriter(path) as w:
        for k in range(-2, 2 * n_sweeps + 3):  # poses every 50 ms around the sweeps
            t = T0 + k * PERIOD_NS // 2
            w.write_ros2("/tf", "tf2_msgs/msg/TFMessage", {"transforms": [
                transform_stamped(t, "map", "lidar", _pose((t - T0) * 1e-9))]}, t)
        for i in range(n_sweeps):
            t_ns, t_s = T0 + i * PERIOD_NS, i * PERIOD_NS * 1e-9
            pose = _pose(t_s)
            parts, vel, inst, cls, is_ground, boxes = [ground, walls], [], [], [], [], []
            for (oid, name, c, size, v), local in zip(OBJECTS, objects):
                centre = np.add(c, np.multiply(v, t_s))
                parts.append(local + centre)
                sensor_centre = transform_points(invert(pose), centre[None])[0]
                v_sensor = pose[:3, :3].T @ np.asarray(v)
                boxes.append(Box(oid, name, sensor_centre, np.array(size), -EGO_YAW, v_sensor))
            world = np.concatenate(parts)
            xyz = transform_points(invert(pose), world).astype(np.float32)
            n_static = len(ground) + len(walls)
            g = np.zeros(len(xyz), point_gt_dtype().descr + [("is_ground", "u1")])
            g["instance_id"][:n_static] = -1
            g["is_ground"][:len(ground)] = 1
            for j, (b, local) in enumerate(zip(boxes, objects)):
                rows = slice(n_static + j * len(local), n_static + (j + 1) * len(local))
                g["vx"][rows], g["vy"][rows], g["vz"][rows] = b.velocity
                g["instance_id"][rows], g["class_id"][rows] = b.id, CLASSES.index(b.cls)
            cloud = np.zeros(len(xyz), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
            cloud["x"], cloud["y"], cloud["z"] = xyz.T
            cloud["intensity"] = 100.0
            w.write_ros2("/lidar", "sensor_msgs/msg/PointCloud2", pointcloud2(t_ns, "lidar", cloud), t_ns)
            if gt in ("points", "both"):
                out = g if ground_flags else g[list(point_gt_dtype().names)]
                out = out[:-1] if drop_gt_row else out
                w.write_ros2(POINTS_TOPIC, "sensor_msgs/msg/PointCloud2",
                             pointcloud2(t_ns, "lidar", np.ascontiguousarray(out)), t_ns)
            if gt in ("boxes", "both"):
                w.write_json(BOXES_TOPIC, BOXES_SCHEMA_NAME, BOXES_SCHEMA,
                             boxes_to_json(t_ns, "lidar", boxes), t_ns)
            truth.append({"xyz": xyz, "gt": g})
    return truth


def _run(log, names=("zero", "oracle"), config=QUIET):
    return evaluate([log], [make_baseline(n) for n in names], config)


def test_oracle_gives_a_small_epe_and_beats_zero_motion(tmp_path):
    """Through the 0.2 m grid the ground truth loses little: oracle EPE < 1 cm, and its
    EPE-dynamic is far below zero motion's."""
    write_log(tmp_path / "a.mcap")
    result = _run(tmp_path / "a.mcap")
    oracle, zero = result.methods["oracle"].all, result.methods["zero"].all
    assert oracle.epe() < 0.01
    assert oracle.epe_dynamic() < 0.2 * zero.epe_dynamic()
    assert oracle.average_precision() > 0.9


def test_zero_motion_error_on_a_mover_is_its_flow(tmp_path):
    """Zero motion misses all of each mover's flow: 6 m/s car -> 0.6 m, 1.5 m/s dog -> 0.15 m."""
    write_log(tmp_path / "a.mcap")
    per = _run(tmp_path / "a.mcap").methods["zero"].all.per_class()
    assert per["car"]["epe_dynamic"] == pytest.approx(0.6, abs=1e-4)
    assert per["dog"]["epe_dynamic"] == pytest.approx(0.15, abs=1e-4)
    assert per["dog"]["group"] == "unseen" and per["car"]["group"] == "seen"


def test_first_sweep_is_run_but_not_scored(tmp_path):
    """Three sweeps, one warm-up: two scored, each method timed on those two."""
    write_log(tmp_path / "a.mcap", n_sweeps=3)
    result = _run(tmp_path / "a.mcap")
    assert (result.logs[0].sweeps, result.logs[0].scored) == (3, 2)
    assert len(result.methods["zero"].ms_per_sweep) == 2


def test_without_road_drops_exactly_the_ground_flagged_points(tmp_path):
    """The no-road set is the region's points minus those with is_ground = 1."""
    truth = write_log(tmp_path / "a.mcap")
    res = _run(tmp_path / "a.mcap").methods["zero"]
    in_region = [(s["xyz"][:, 0] > 0) & (s["xyz"][:, 0] < 40) & (np.abs(s["xyz"][:, 1]) < 40)
                 for s in truth[1:]]
    n_ground = sum(int((m & (s["gt"]["is_ground"] == 1)).sum()) for m, s in zip(in_region, truth[1:]))
    assert res.all.num_points - res.no_road.num_points == n_ground > 0


def test_ground_is_estimated_when_the_log_has_no_flags(tmp_path):
    """Without is_ground the road comes from the height map and still removes the ground."""
    write_log(tmp_path / "a.mcap", ground_flags=False)
    result = _run(tmp_path / "a.mcap")
    assert result.logs[0].ground_source == "estimated"
    per = result.methods["zero"].no_road.per_class()
    assert per["background"]["points"] < 0.7 * result.methods["zero"].all.per_class()["background"]["points"]


def test_boxes_alone_are_enough_ground_truth(tmp_path):
    """A log with /gt/boxes but no /gt/points is scored from the boxes."""
    write_log(tmp_path / "b.mcap", gt="boxes")
    result = _run(tmp_path / "b.mcap")
    assert result.logs[0].gt_source == "boxes"
    assert result.methods["zero"].all.per_class()["car"]["epe_dynamic"] == pytest.approx(0.6, abs=1e-4)
    assert result.methods["oracle"].all.epe_dynamic() < 0.2 * result.methods["zero"].all.epe_dynamic()


def test_ground_truth_rows_must_line_up_with_the_cloud(tmp_path):
    """One GT row short is a DecodeError that names both counts."""
    write_log(tmp_path / "a.mcap", drop_gt_row=True)
    with pytest.raises(DecodeError, match="rows but the LiDAR cloud has"):
        _run(tmp_path / "a.mcap")


def test_a_log_without_ground_truth_is_refused(tmp_path):
    """No /gt/points and no /gt/boxes: SourceNotFoundError naming both topics."""
    write_log(tmp_path / "n.mcap", gt="none")
    with pytest.raises(SourceNotFoundError, match="/gt/boxes"):
        _run(tmp_path / "n.mcap")


def test_a_checkpoint_is_streamed_and_timed(tmp_path):
    """A tiny random AMDNet checkpoint runs over the log beside the baselines, timed per sweep."""
    from tests.model_helpers import small_model
    from workbench.model import save_checkpoint

    write_log(tmp_path / "a.mcap")
    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", small_model())
    methods = build_methods({"tiny": ckpt}, ["zero"])
    assert isinstance(methods[0], ModelMethod)
    result = evaluate([tmp_path / "a.mcap"], methods, QUIET)
    tiny = result.methods["tiny"]
    assert len(tiny.ms_per_sweep) == 2 and np.isfinite(tiny.all.epe())
    assert tiny.meta["variant"] == "rnn" and len(tiny.meta["sha256"]) == 64


def test_report_files_are_written_and_not_overwritten(tmp_path):
    """results.md (Table 1 layout), strict JSON and both plots; a second write needs overwrite."""
    write_log(tmp_path / "a.mcap")
    result = _run(tmp_path / "a.mcap")
    files = write_report(result, tmp_path / "out")
    assert sorted(f.name for f in files) == sorted(
        ["results.md", "results.json", "pr_dynamic.png", "epe_by_speed.png"])
    md = (tmp_path / "out" / "results.md").read_text()
    assert md.startswith("| Method | EPE | EPE-dyn | AP |") and "| oracle |" in md and "| dog | unseen |" in md
    data = json.loads((tmp_path / "out" / "results.json").read_text())
    assert data["methods"]["zero"]["all"]["per_class"]["car"]["epe_dynamic"] == pytest.approx(0.6, abs=1e-4)
    with pytest.raises(OutputExistsError):
        write_report(result, tmp_path / "out")


def test_cli_eval_writes_the_report(tmp_path):
    """`workbench eval LOG --weights tiny=CKPT --baselines zero,oracle --out DIR`."""
    from typer.testing import CliRunner

    from tests.model_helpers import small_model
    from workbench.cli import app
    from workbench.model import save_checkpoint

    write_log(tmp_path / "a.mcap")
    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", small_model())
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["eval", str(tmp_path / "a.mcap"), "--weights", f"tiny={ckpt}",
                                 "--baselines", "zero,oracle", "--out", str(out), "--no-untwist"])
    assert r.exit_code == 0, r.output
    md = (out / "results.md").read_text()
    assert "| tiny |" in md and "| zero |" in md and "| oracle |" in md


def test_cli_eval_preset_benchmark_simulates_held_out_logs_and_reuses_them(tmp_path):
    """`workbench eval --preset benchmark` end to end on a small config: one 0.3 s benchmark log
    is simulated into OUT/logs and scored; a second run reuses it (same bytes, same table)."""
    from typer.testing import CliRunner

    from tests.model_helpers import small_model
    from workbench.cli import app
    from workbench.model import save_checkpoint

    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", small_model())
    out = tmp_path / "out"
    args = ["eval", "--preset", "benchmark", "--sim-logs", "1", "--sim-duration", "0.3",
            "--weights", f"tiny={ckpt}", "--baselines", "zero,oracle", "--out", str(out),
            "--quiet", "--no-plots"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    logs = sorted((out / "logs").iterdir())
    assert [p.name for p in logs] == ["benchmark-000-0.3s.mcap"]
    data = json.loads((out / "results.json").read_text())
    assert [Path(x["path"]).name for x in data["logs"]] == ["benchmark-000-0.3s.mcap"]
    assert data["logs"][0]["scored"] == 2  # 3 sweeps, the first one warm-up
    first = (out / "results.md").read_text()
    stamp = logs[0].stat().st_mtime_ns
    r = CliRunner().invoke(app, args + ["--force"])
    assert r.exit_code == 0, r.output
    assert logs[0].stat().st_mtime_ns == stamp  # reused, not simulated again
    strip = lambda md: [line.rsplit("|", 2)[0] for line in md.splitlines()]  # ms/sweep varies
    assert strip((out / "results.md").read_text()) == strip(first)


def test_cli_eval_refuses_a_preset_that_is_not_held_out(tmp_path):
    from typer.testing import CliRunner

    from workbench.cli import app

    r = CliRunner().invoke(app, ["eval", "--preset", "train", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "takes 'benchmark'" in r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.skipif(not AV2_LOG.is_dir(), reason=f"Argoverse 2 sample absent ({AV2_LOG})")
def test_oracle_beats_zero_motion_on_the_argoverse2_pair(tmp_path):
    """On real ground truth (the imported AV2 pair) the oracle's EPE-dynamic is below zero motion's."""
    from workbench.importers import import_av2

    import_av2(AV2_LOG, tmp_path / "av2.mcap")
    result = _run(tmp_path / "av2.mcap", config=EvalConfig())
    zero, oracle = result.methods["zero"].all, result.methods["oracle"].all
    assert result.logs[0].scored == 1 and result.logs[0].ground_source == "is_ground"
    assert zero.split_count[:, 1].sum() > 100  # the pair has movers in front of the car
    assert oracle.epe_dynamic() < 0.5 * zero.epe_dynamic()


def test_oracle_beats_zero_motion_on_a_tiny_simulated_benchmark_log(tmp_path):
    """A half-second benchmark-preset log (sparse VLP-32C): the oracle wins on EPE-dynamic, and
    the road is estimated (the simulator writes no is_ground)."""
    sim = pytest.importorskip("workbench.sim", reason="simulator not importable")
    cfg = sim.preset_config("benchmark", seed=0, duration_s=0.5,
                            sensor=sim.sensor_preset("vlp32c", columns=600))
    sim.simulate_log(cfg, tmp_path / "bench.mcap")
    result = _run(tmp_path / "bench.mcap", config=EvalConfig())
    zero, oracle = result.methods["zero"].all, result.methods["oracle"].all
    assert result.logs[0].scored == 4 and result.logs[0].ground_source == "estimated"
    assert zero.split_count[:, 1].sum() > 100
    assert oracle.epe_dynamic() < 0.2 * zero.epe_dynamic()


class _GtObjects:
    """A method that publishes the ground-truth movers as objects (centroid of their points,
    their velocity, track id = instance id): the object metrics must call it perfect."""

    name = "gt-objects"
    meta: dict = {}

    def reset(self) -> None:
        self._frame = None

    def predict(self, frame):
        self._frame = frame
        return np.zeros((len(frame.sweep), 2), np.float32)

    def published_objects(self):
        from workbench.frame import MotionObject

        frame, self._frame = self._frame, None
        if frame.gt is None:
            return []
        out = []
        for oid in np.unique(frame.gt.instance_id[frame.gt.instance_id >= 0]):
            rows = frame.gt.instance_id == oid
            v = frame.gt.velocity[rows][0, :2]
            if np.hypot(*v) >= 0.5:
                c = frame.sweep.xyz[rows].mean(axis=0)
                out.append(MotionObject(c, np.ones(3), 0.0, v.astype(np.float64), int(oid)))
        return out


def test_published_objects_are_scored_against_the_boxes(tmp_path):
    """With /gt/points and /gt/boxes: the car and the dog are the movers of each scored sweep
    (the parked car is not); perfect objects give precision, recall and MOTA 1, and the report
    has the objects table."""
    both = tmp_path / "both.mcap"
    write_log(both, gt="both")
    result = evaluate([both], [_GtObjects(), make_baseline("zero")], QUIET)
    o = result.methods["gt-objects"].objects.summary()
    assert result.methods["zero"].objects is None  # baselines publish no objects
    assert (o["movers"], o["objects"], o["tp"], o["fp"], o["id_switches"]) == (4, 2, 4, 0, 0)
    assert o["mota"] == 1.0 and o["velocity_error_mps"] == pytest.approx(0.0, abs=1e-5)
    assert o["center_error_m"] < 0.5
    md = (write_report(result, tmp_path / "out", plots=False)[0].parent / "results.md").read_text()
    assert "| gt-objects | 2 (4) | 1.000 | 1.000 | 1.000 | 0 | 1.00 |" in md
    data = json.loads((tmp_path / "out" / "results.json").read_text())
    assert data["methods"]["gt-objects"]["objects"]["tp"] == 4
    off = evaluate([both], [_GtObjects()], EvalConfig(untwist=False, objects=None))
    assert off.methods["gt-objects"].objects is None


def test_a_checkpoint_publishes_objects_on_a_log_with_boxes(tmp_path):
    """The model method runs annotate's object extraction and tracker on every sweep; the
    ground-truth side counts the car and the dog in both scored sweeps, whatever it finds."""
    from tests.model_helpers import small_model
    from workbench.model import save_checkpoint

    write_log(tmp_path / "b.mcap", gt="boxes")
    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", small_model())
    result = evaluate([tmp_path / "b.mcap"], build_methods({"tiny": ckpt}, []), QUIET)
    o = result.methods["tiny"].objects.summary()
    assert o["movers"] == 4 and o["tp"] + o["fn"] == 4 and o["sweeps"] == 2
