"""Evaluate methods over logs: stream the sweeps, read their row-aligned ground truth, run every
method on every sweep, accumulate per-point errors and time each method per sweep in the same run.

Ground truth, per sweep (`readers.groundtruth`):
- `/gt/points`, row-for-row with the LiDAR cloud of the same time (matched on the header stamp).
  The readers drop non-finite and all-zero rows; the simulator and importers write none, and a
  sweep whose row count differs from its ground truth's is a `DecodeError` (rows cannot be paired).
- else `/gt/boxes`: points inside a box (grown by the AV2 devkit's 0.2 m) get the box velocity
  (translation only), class and id; every other point is static; a box without velocity makes its
  points unknown (not scored).
"Road" (dropped by the without-road metrics) is the log's `is_ground` flag where it has one;
otherwise it is estimated per sweep: the ground height of a 1 m BEV cell is the lowest point
within the 3 x 3 cells around it (a min-z height map), and points less than `road_height_m`
above it are road. Sweeps before `warmup_sweeps` (no previous sweep for ICP, no history for the
model) and sweeps without ground truth are run but not scored.

Objects: on a log with `/gt/boxes` (and `EvalConfig.objects` set), a method that publishes
objects (`published_objects()`, the checkpoints: annotate's object step and tracker) is asked for
them after every sweep, and the scored sweeps' objects in the region are matched to the boxes
(`workbench.eval.objects`).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from readers.bags import open_source
from readers.groundtruth import BOXES_TOPIC, CLASSES, POINTS_TOPIC, boxes_from_json
from workbench.errors import DecodeError, InputError, SourceNotFoundError
from workbench.eval.baselines import EvalFrame, Method, PointGT
from workbench.eval.metrics import FlowStats, MetricsConfig, estimate_road, point_flow, region_mask
from workbench.eval.objects import ObjectMetricsConfig, ObjectStats, SweepObjects, TruthBox

__all__ = ["EvalConfig", "EvalResult", "LogReport", "MethodResult", "ModelMethod", "build_methods", "simulate_benchmark", "simulate_preset",
           "evaluate", "gt_from_boxes"]


@dataclass(frozen=True)
class EvalConfig:
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    warmup_sweeps: int = 1  # per log, run but not scored
    max_sweeps: int | None = None  # per log, for quick runs
    untwist: bool = True  # as the model is trained (DESIGN §1: sweeps are untwisted)
    lidar_topic: str | None = None
    points_topic: str = POINTS_TOPIC
    boxes_topic: str = BOXES_TOPIC
    ground_cell_m: float = 1.0  # estimated ground height map (logs without is_ground)
    objects: ObjectMetricsConfig | None = field(default_factory=ObjectMetricsConfig)  # None: off


@dataclass
class MethodResult:
    name: str
    all: FlowStats  # every valid point in the region
    no_road: FlowStats  # the same without road points
    ms_per_sweep: list[float] = field(default_factory=list)
    meta: dict = field(default_factory=dict)
    objects: ObjectStats | None = None  # methods that publish objects, on logs with /gt/boxes

    def timing(self) -> dict:
        ms = np.asarray(self.ms_per_sweep)
        if len(ms) == 0:
            return {"sweeps": 0, "mean_ms": float("nan"), "median_ms": float("nan")}
        return {"sweeps": int(len(ms)), "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms))}


@dataclass
class LogReport:
    path: str
    sweeps: int = 0
    scored: int = 0
    points: int = 0  # scored points in the region (all)
    gt_source: str = ""  # "points" or "boxes"
    ground_source: str = ""  # "is_ground" or "estimated"
    boxes: bool = False  # the log has /gt/boxes: objects and tracks are scored


@dataclass
class EvalResult:
    config: EvalConfig
    methods: dict[str, MethodResult]
    logs: list[LogReport]


# ---- ground truth ------------------------------------------------------------------------------
def _points_gt(data: bytes) -> tuple[int, PointGT]:
    from readers.pointcloud2 import parse_pointcloud2, structured_view

    h = parse_pointcloud2(data)
    view = structured_view(data, h).reshape(-1)
    names = view.dtype.names or ()
    missing = [n for n in ("vx", "vy", "vz", "instance_id", "class_id") if n not in names]
    if missing:
        raise DecodeError(f"/gt/points has no fields {missing}; it has {list(names)}")
    vel = np.stack([view["vx"], view["vy"], view["vz"]], axis=1).astype(np.float32)
    valid = np.isfinite(vel).all(axis=1)
    if "is_valid" in names:
        valid &= view["is_valid"] != 0
    cls = view["class_id"].astype(np.int64)
    if len(cls) and cls.max() >= len(CLASSES):
        raise DecodeError(f"/gt/points class_id {int(cls.max())} is not an index into CLASSES "
                          f"(0..{len(CLASSES) - 1})")
    ground = (view["is_ground"] != 0) if "is_ground" in names else None
    gt = PointGT(vel, view["instance_id"].astype(np.int32), cls, valid, ground)
    return h.stamp_ns, gt


def gt_from_boxes(xyz: np.ndarray, boxes) -> PointGT:
    """Per-point ground truth of a cloud (N, 3) from its `/gt/boxes` (`readers.groundtruth.Box`)."""
    from readers.transforms import from_xyz_yaw
    from workbench.importers.cuboid_gt import BOX_EXPANSION_M, Cuboids, points_in_boxes

    n = len(xyz)
    vel = np.zeros((n, 3), np.float32)
    inst = np.full(n, -1, np.int32)
    cls = np.zeros(n, np.int64)
    valid = np.ones(n, bool)
    if boxes:
        unknown = sorted({b.cls for b in boxes} - set(CLASSES))
        if unknown:
            raise DecodeError(f"/gt/boxes classes {unknown} are not in CLASSES")
        cuboids = Cuboids(
            ids=np.array([b.id for b in boxes], np.int64),
            ego_from_box=np.stack([from_xyz_yaw(*b.center, b.yaw) for b in boxes]),
            size_m=np.stack([b.size for b in boxes]),
            class_id=np.array([CLASSES.index(b.cls) for b in boxes], np.uint16))
        box_of = points_in_boxes(xyz.astype(np.float64), cuboids, expand_m=BOX_EXPANSION_M)
        inside = box_of >= 0
        box_vel = np.array([b.velocity if b.velocity is not None else [np.nan] * 3 for b in boxes])
        vel[inside] = box_vel[box_of[inside]]
        inst[inside] = cuboids.ids[box_of[inside]]
        cls[inside] = cuboids.class_id[box_of[inside]]
        valid = np.isfinite(vel).all(axis=1)
    return PointGT(vel, inst, cls, valid, None)


class _Lockstep:
    """Items of a time-ordered stream of (stamp, item), asked for at increasing times: `at(t)`
    skips the items stamped before t and returns the one stamped t, or None (a later one waits
    for its own time)."""

    def __init__(self, items: Iterator) -> None:
        self._items: Iterator | None = items
        self._head: tuple | None = None

    def at(self, t_ns: int):
        while self._items is not None:
            if self._head is None:
                self._head = next(self._items, None)
                if self._head is None:
                    self._items = None
                    return None
            stamp, item = self._head
            if stamp > t_ns:
                return None
            self._head = None
            if stamp == t_ns:
                return item
        return None


class _GtStream:
    """Ground truth of each sweep time from a log-time-ordered channel, read in lockstep."""

    def __init__(self, path: Path, config: EvalConfig) -> None:
        from readers.mcap_io import McapSource

        source = path if isinstance(path, McapSource) else McapSource(path)
        path = source.input_path
        topics = {c.topic for c in source.channels.values()}
        self.kind = "points"
        self._boxes: dict[int, list] = {}
        self._points = self._box_stream = _Lockstep(iter(()))
        self.has_boxes = config.boxes_topic in topics
        if config.points_topic in topics:
            self._points = _Lockstep(_points_gt(m.data) for _, _, m
                                     in source.iter_messages([config.points_topic]))
            if self.has_boxes and config.objects is not None:  # for the object metrics
                self._box_stream = _Lockstep((t, boxes) for t, _, boxes in (
                    boxes_from_json(m.data) for _, _, m in source.iter_messages([config.boxes_topic])))
            return
        for _, _, m in source.iter_messages([config.boxes_topic]):
            t_ns, _, boxes = boxes_from_json(m.data)
            self._boxes[t_ns] = boxes
        if not self._boxes:
            raise SourceNotFoundError(
                f"{path}: no ground truth: expected messages on {config.points_topic!r} (per-point "
                f"flow) or {config.boxes_topic!r} (boxes with velocity); the log has topics "
                f"{sorted(topics)}")
        self.kind = "boxes"

    def boxes(self, t_ns: int) -> list | None:
        """The `/gt/boxes` of the sweep at `t_ns` (sweeps come in time order), None if none."""
        if self.kind == "boxes":
            return self._boxes.get(t_ns)
        return self._box_stream.at(t_ns)

    def get(self, t_ns: int, xyz: np.ndarray) -> PointGT | None:
        if self.kind == "boxes":
            boxes = self._boxes.get(t_ns)
            return None if boxes is None else gt_from_boxes(xyz, boxes)
        return self._points.at(t_ns)


# ---- the model as a method ---------------------------------------------------------------------
class ModelMethod:
    """What annotate publishes, as an eval method: its ego motion (`workbench.odometry`,
    annotate's default `refine`), the network streamed with `MotionStream` (or no network, for
    `rigid`), and the method's published step (`workbench.methods.MotionCheck`: the ground gate
    and the history rule; the rigid check for `hybrid` and `rigid`), read back at the points.
    Every sweep of a log is fed, so the state is as in deployment."""

    def __init__(self, name: str, model, meta: dict | None = None, device: str = "cpu", *,
                 method=None, ego_motion=None, rigid=None) -> None:
        from workbench.annotate import AnnotateConfig
        from workbench.grid import GridConfig
        from workbench.methods import Method, MotionCheck, StaticStream
        from workbench.model import MotionStream

        self.name = name
        self._post = AnnotateConfig()  # annotate's object, tracker, ego-motion and rigid settings
        self.method = Method(method if method is not None else
                             (Method.AMDNET if model is not None else Method.RIGID))
        if self.method.uses_network and model is None:
            raise InputError(f"method {self.method.value} needs a network")
        self._ego_config = ego_motion if ego_motion is not None else self._post.ego_motion
        self.meta = {**dict(meta or {}), "method": self.method.value,
                     "ego_motion": self._ego_config.mode.value}
        if model is not None and self.method.uses_network:
            self._stream = MotionStream(model, device=device)
        else:
            self._stream = StaticStream(GridConfig())
        self._check = MotionCheck(self.method, self._stream.grid,
                                  rigid if rigid is not None else self._post.rigid)
        self._adapter = self._new_adapter()
        self._ego = self._new_ego()
        self._tracker = self._new_tracker()
        self._last = None  # (sweep, step, published) of the last predict
        self._cells = None  # its points' flat grid cells

    @classmethod
    def from_checkpoint(cls, name: str, path: str | os.PathLike, device: str = "cpu",
                        **kw) -> "ModelMethod":
        from workbench.model import checkpoint_sha256, load_checkpoint

        model, meta = load_checkpoint(path, device=device)
        return cls(name, model, {"checkpoint": str(path), "sha256": checkpoint_sha256(path),
                                 "variant": model.config.variant.value}, device, **kw)

    @property
    def grid(self):
        return self._stream.grid

    def reset(self) -> None:
        self._stream.reset()
        self._check.reset()
        self._adapter = self._new_adapter()
        self._ego = self._new_ego()
        self._tracker = self._new_tracker()
        self._last = None

    def _new_tracker(self):
        from workbench.methods import published_tracker
        from workbench.objects.tracking import Tracker

        return Tracker(published_tracker(self.method, self._post.tracker))

    def _new_ego(self):
        from workbench.odometry import EgoMotion

        return EgoMotion(self._ego_config)

    def _new_adapter(self):
        from workbench.inputs import InputAdapter

        if not self.method.uses_network:
            return lambda sweep: None
        # The same input conventions as annotate (intensity scale, road height), fixed per log.
        return InputAdapter(self._stream.config.point_features)

    def predict(self, frame: EvalFrame) -> np.ndarray:
        from workbench.grid import cell_values_at
        from workbench.objects import point_cell_index

        sw = self._ego.step(frame.sweep)
        grid = self._stream.grid
        result = self._stream.step(self._adapter(sw), sw.world_from_sensor, int(sw.t_ns))
        # One cell lookup per point, shared by the ground gate and the objects (as in annotate).
        self._cells = point_cell_index(grid, sw.xyz)
        published = self._check(sw, result, self._post.objects, self._cells)
        self._last = (sw, result, published)
        if published.point_velocity is not None:
            return published.point_velocity
        return cell_values_at(grid, published.velocity, sw.xyz[:, :2])

    def published_objects(self) -> list:
        """The objects annotate would publish for the last predicted sweep (its object
        extraction and tracker, with annotate's default settings). Call it once per sweep, after
        `predict`, for every sweep: the tracker needs them all."""
        from workbench.methods import Method
        from workbench.objects import published_objects

        if self._last is None:
            raise InputError("published_objects() before predict()")
        sweep, step, published = self._last
        self._last = None
        # As in annotate: the network alone clusters its own grids, the checked methods theirs.
        return published_objects(step if self.method is Method.AMDNET else published, sweep,
                                 self._stream.grid, self._post.objects, self._tracker,
                                 self._cells)


# ---- the loop ----------------------------------------------------------------------------------
def evaluate(logs: Sequence[str | os.PathLike], methods: Sequence[Method],
             config: EvalConfig = EvalConfig(),
             on_sweep: Callable[[str, int], None] | None = None) -> EvalResult:
    """Run every method over every log and return their accumulated statistics and timings."""
    from readers import open_log

    if not methods:
        raise InputError("evaluate needs at least one method")
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise InputError(f"method names must be unique, got {names}")
    if not logs:
        raise InputError("evaluate needs at least one log")
    results = {m.name: MethodResult(m.name, FlowStats(config.metrics), FlowStats(config.metrics),
                                    meta=dict(getattr(m, "meta", {}))) for m in methods}
    publishers = {m.name for m in methods if hasattr(m, "published_objects")}
    reports = []
    period = config.metrics.period_s
    for log_path in logs:
        log_path = Path(log_path)
        if not log_path.exists():
            raise SourceNotFoundError(f"log {log_path} does not exist")
        report = LogReport(str(log_path))
        source = open_source(log_path)  # a bag is converted once, for both reads below
        gt_stream = _GtStream(source, config)
        report.gt_source = gt_stream.kind
        report.boxes = gt_stream.has_boxes and config.objects is not None
        for name in publishers:
            if report.boxes:
                if results[name].objects is None:
                    results[name].objects = ObjectStats(config.objects)
                results[name].objects.new_log()
        for m in methods:
            m.reset()
        previous = None
        log = open_log(source, lidar_topic=config.lidar_topic, untwist=config.untwist)
        for sweep in log.sweeps():
            if config.max_sweeps is not None and report.sweeps >= config.max_sweeps:
                break
            gt = gt_stream.get(sweep.t_ns, sweep.xyz)
            if gt is not None and len(gt) != len(sweep):
                raise DecodeError(
                    f"{log_path}: {config.points_topic} at t={sweep.t_ns} ns has {len(gt)} rows but "
                    f"the LiDAR cloud has {len(sweep)} (the reader dropped "
                    f"{sweep.meta.get('dropped', 0)} non-finite or all-zero returns); ground truth "
                    "must be row-aligned with a cloud that has no such rows")
            scored = gt is not None and report.sweeps >= config.warmup_sweeps
            frame = EvalFrame(sweep, previous, gt)
            if scored:
                mask = gt.valid & region_mask(sweep.xyz, config.metrics)
                road = gt.ground
                if road is None:
                    road = estimate_road(sweep.xyz, config.metrics.road_height_m, config.ground_cell_m)
                    report.ground_source = "estimated"
                else:
                    report.ground_source = "is_ground"
                keep = mask & ~road
                gt_flow = point_flow(gt.velocity, period)
                truth = None
                if report.boxes:
                    boxes = gt_stream.boxes(sweep.t_ns)
                    truth = None if boxes is None else _truth_boxes(boxes, gt, config.metrics)
            for m in methods:
                t0 = time.perf_counter()
                v = m.predict(frame)
                ms = (time.perf_counter() - t0) * 1e3
                if report.boxes and m.name in publishers:  # every sweep: the tracker needs them all
                    published = m.published_objects()
                    if scored and truth is not None:
                        results[m.name].objects.add(truth, _in_region(published, config.metrics))
                if not scored:
                    continue
                v = np.asarray(v)
                if v.shape != (len(sweep), 2):
                    raise InputError(f"method {m.name!r} returned shape {v.shape}; expected "
                                     f"({len(sweep)}, 2)")
                res = results[m.name]
                res.ms_per_sweep.append(ms)
                pred_flow = point_flow(v, period)
                res.all.add(pred_flow[mask], gt_flow[mask], gt.class_id[mask], gt.instance_id[mask])
                res.no_road.add(pred_flow[keep], gt_flow[keep], gt.class_id[keep], gt.instance_id[keep])
            if scored:
                report.scored += 1
                report.points += int(mask.sum())
            report.sweeps += 1
            previous = sweep
            if on_sweep is not None:
                on_sweep(str(log_path), report.sweeps)
        reports.append(report)
    return EvalResult(config, results, reports)


def _truth_boxes(boxes, gt: PointGT, metrics: MetricsConfig) -> list[TruthBox]:
    """A sweep's `/gt/boxes` for the object metrics, each with its LiDAR point count (points
    whose ground-truth instance is the box's id) and whether its centre is in the region."""
    ids, counts = np.unique(gt.instance_id[gt.instance_id >= 0], return_counts=True)
    count_of = dict(zip(ids.tolist(), counts.tolist()))
    centres = np.array([b.center[:2] for b in boxes], np.float64).reshape(-1, 2)
    inside = region_mask(centres, metrics)
    return [TruthBox(b.id, b.cls, (float(b.center[0]), float(b.center[1])),
                     None if b.velocity is None else (float(b.velocity[0]), float(b.velocity[1])),
                     count_of.get(b.id, 0), bool(inside[k])) for k, b in enumerate(boxes)]


def _in_region(objects, metrics: MetricsConfig) -> SweepObjects:
    """The published objects whose centre lies in the eval region."""
    found = SweepObjects.from_motion_objects(objects)
    keep = region_mask(found.center_xy, metrics)
    return SweepObjects(found.center_xy[keep], found.velocity_xy[keep], found.track_id[keep])


def build_methods(weights: dict[str, str | os.PathLike] | None = None,
                  baselines: Sequence[str] = ("zero", "icp-global", "icp-pointwise", "oracle",
                                              "rigid"),
                  *, device: str = "cpu", oracle_grid=None, hybrid: bool = True) -> list[Method]:
    """Checkpoints (name -> path, in order; AMDNet or FlowNet3D, told apart by the file) then the
    named baselines, as `evaluate`'s methods. `hybrid`: also the first AMDNet checkpoint with the
    rigid check (annotate's default method), named "NAME + rigid check". The baseline "rigid" is
    the rigid-motion method alone, "flownet3d" the shipped FlowNet3D weights (`workbench.flownet3d`).

    The oracle uses `oracle_grid`, else the first AMDNet checkpoint's grid, else the default grid."""
    from workbench.eval.baselines import Baseline, make_baseline
    from workbench.flownet3d import FlowNet3DMethod, default_flownet3d_path, is_flownet3d_checkpoint
    from workbench.grid import GridConfig

    known = [b.value for b in Baseline] + ["rigid", "flownet3d"]
    unknown = [b for b in baselines if b not in known]
    if unknown:  # before any checkpoint is loaded
        raise InputError(f"unknown baseline(s) {unknown}; expected some of {known}")
    methods: list[Method] = []
    amdnet = {}
    for name, path in (weights or {}).items():
        if is_flownet3d_checkpoint(path):
            methods.append(FlowNet3DMethod.from_checkpoint(name, path, device))
        else:
            methods.append(ModelMethod.from_checkpoint(name, path, device))
            amdnet[name] = path
    if oracle_grid is None:
        grids = [m.grid for m in methods if isinstance(m, ModelMethod)]
        oracle_grid = grids[0] if grids else GridConfig()
    if hybrid and amdnet:  # annotate's default: the first checkpoint with the rigid check
        name, path = next(iter(amdnet.items()))
        methods.append(ModelMethod.from_checkpoint(f"{name} + rigid check", path, device,
                                                   method="hybrid"))
    for b in baselines:
        if b == "flownet3d":
            path = default_flownet3d_path()
            if not path.is_file():
                raise SourceNotFoundError(f"FlowNet3D weights not found at {path}; train them with "
                                          "bench/train_flownet3d.py or pass --weights FlowNet3D=PATH")
            methods.append(FlowNet3DMethod.from_checkpoint("FlowNet3D", path, device))
            continue
        # The rigid-motion method is a baseline of its own (ICP-Flow-style, no network).
        methods.append(ModelMethod("rigid", None) if b == "rigid"
                       else make_baseline(b, grid=oracle_grid))
    return methods


def simulate_benchmark(folder: str | os.PathLike, count: int, *, duration_s: float | None = None,
                       first_seed: int = 0) -> list[Path]:
    """`count` logs of the simulator's `benchmark` preset (held-out seed stream, unseen classes
    weighted up) in `folder`, seeds `first_seed`...; a log already there is reused."""
    from workbench.sim import preset_config, simulate_log

    if count < 1:
        raise InputError(f"the benchmark needs at least one log, got {count}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in range(first_seed, first_seed + count):
        tag = "" if duration_s is None else f"-{duration_s:g}s"
        path = folder / f"benchmark-{seed:03d}{tag}.mcap"
        if not path.is_file():
            simulate_log(preset_config("benchmark", seed=seed, duration_s=duration_s), path)
        paths.append(path)
    return paths


def simulate_preset(folder: str | os.PathLike, preset: str, count: int, *,
                    duration_s: float | None = None, first_seed: int = 0) -> list[Path]:
    """`count` logs of the simulator preset `preset` in `folder`, seeds `first_seed`...,
    named `<preset>-<seed>.mcap`; a log already there is reused.

    `simulate_preset(folder, "hard", 8)` gives validation logs of the hard preset (fast ego, slow
    movers, walkers along facades, canopy, rough ground; its own seed stream, so never a train
    or benchmark world) to choose thresholds on."""
    from workbench.sim import preset_config, simulate_log
    from workbench.sim.config import Preset, parse_enum

    which = parse_enum(Preset, preset, "preset")
    if count < 1:
        raise InputError(f"simulate_preset needs at least one log, got {count}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tag = "" if duration_s is None else f"-{duration_s:g}s"
    paths = []
    for seed in range(first_seed, first_seed + count):
        path = folder / f"{which.value}-{seed:03d}{tag}.mcap"
        if not path.is_file():
            simulate_log(preset_config(which, seed=seed, duration_s=duration_s), path)
        paths.append(path)
    return paths
