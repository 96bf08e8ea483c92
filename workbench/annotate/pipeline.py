"""`workbench annotate`: a log in, the same log plus motion channels out.

The log is read once (`Log.records()`): every input record is copied byte for byte (schemas,
channels, messages with their log_time, publish_time, sequence and data, attachments,
metadata), and each LiDAR sweep also goes through the streaming model, object extraction and
the tracker, whose results are written as new channels (`workbench.annotate.outputs`).

The pass runs in three concurrent stages (`workbench.annotate._pass`): reading ahead of the
model, the model, and everything after it behind it. With torch on one thread
(`torch_threads=1`, the CLI's default on a 2-core machine: the one that holds up when other
processes want a core, see `default_torch_threads`) the model has a core to itself and the rest of the pipeline runs on
the other: when `torch_threads` leaves CPUs free, the threads are pinned that way for the
call, and when it takes them all the pipeline threads yield to the model
(`workbench.annotate._placement`).

Reset rule (the model's hidden state and the tracker start afresh): a time gap above
`max_gap_ns`, time going backwards or repeating, and a sweep without a pose (skipped sweeps
leave a gap). The output is written atomically beside its final path and never over the input.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from readers import MissingPose, Sweep, open_log
from readers.bags import open_source
from readers.mcap_io import McapSource
from readers.writer import Compression, LogWriter
from workbench import __version__
from workbench.annotate._pass import AfterModel, Copier, annotate_records
from workbench.annotate._placement import ThreadPlacement
from workbench.annotate._write_behind import WriteBehind
from workbench.errors import ConfigError, OutputExistsError, OutputWriteError
from workbench.frame import MotionFrame
from workbench.grid import GridConfig
from workbench.inputs import InputAdapter
from workbench.methods import Method, MotionCheck, StaticStream, published_tracker
from workbench.model.config import Runtime
from workbench.objects import ObjectConfig
from workbench.odometry import EgoMotion, EgoMotionConfig, PoseMode
from workbench.methods.rigid import RigidConfig
from workbench.annotate.outputs import Encoding, MotionChannelWriter, OutputTopics
from workbench.objects.tracking import Tracker, TrackerConfig

__all__ = ["AnnotateConfig", "AnnotateSummary", "annotate_log", "default_output_path",
           "default_torch_threads"]

_LARGE_MESSAGE_BYTES = 64 * 1024


@dataclass(frozen=True)
class AnnotateConfig:
    lidar_topic: str | None = None
    pose_source: str | None = None
    start_s: float | None = None  # seconds after the log's first message
    end_s: float | None = None
    untwist: bool = True
    no_ego_motion: bool = False
    encoding: Encoding = Encoding.FOXGLOVE
    topics: OutputTopics = OutputTopics()
    compression: Compression | None = None  # None: follow the input's chunks
    # zstd outputs only. Level 1 compresses ~1.8x faster than zstd's default 3 (~20 ms less a
    # 130k-point frame) for a ~6 % larger file; None: zstd's default.
    zstd_level: int | None = 1
    chunk_size_bytes: int = 4 * 1024 * 1024
    pipelined: bool = True  # False: read, model and write one after the other, in one thread
    torch_threads: int | None = None  # set for the call (then restored); None: leave torch's
    max_gap_ns: int = 300_000_000
    device: str = "cpu"
    runtime: Runtime = Runtime.TORCH  # the network's engine (`workbench.model.runtime`)
    onnx_graph: Path | None = None  # onnxruntime: run this file (`workbench export --int8`)
    grid: GridConfig | None = None  # None: the model's own grid
    objects: ObjectConfig = ObjectConfig()
    tracker: TrackerConfig = TrackerConfig()
    # What decides that something moves (`workbench.methods`) and which poses it uses
    # (`workbench.odometry`: the log's, refined by registering the scans, or LiDAR-only).
    method: Method = Method.HYBRID
    ego_motion: EgoMotionConfig = EgoMotionConfig()
    rigid: RigidConfig = RigidConfig()


@dataclass
class AnnotateSummary:
    input: str
    output: str
    sweeps: int = 0
    seconds: float = 0.0
    model_seconds: float = 0.0
    moving_objects: int = 0  # summed over frames
    tracks: int = 0  # distinct confirmed track ids
    resets: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    skipped_examples: list[str] = field(default_factory=list)
    copied_messages: int = 0
    copied_attachments: int = 0
    copied_metadata: int = 0
    method: str = ""
    network: str = ""  # the checkpoint's file name ("" for rigid: no network)
    pose_health: dict = field(default_factory=dict)
    pose_health_text: str = ""
    health_ok: bool = True
    health: str = ""
    rrd: str | None = None

    @property
    def fps(self) -> float:
        return self.sweeps / self.seconds if self.seconds > 0 else 0.0

    def to_json(self) -> str:
        return json.dumps({**asdict(self), "fps": self.fps}, indent=2)


def default_torch_threads(cores: int | None = None) -> int:
    """torch threads for annotate on a machine with `cores` (default: this one's): the rest go to
    the stages around the model (reading and decoding, objects and encoding, compression and
    writing: three busy threads, pinned to the CPUs torch leaves; see
    `workbench.annotate._placement`).
    One core for them up to 7 cores, then a quarter of the cores, at most 3 (the three threads
    could not use more). So 1 on a 2-core machine: there torch on 2 threads is ~10-15 % faster end
    to end on an idle CPU, but collapses when any other process wants a core, while 1 thread
    holds up (bench/bench_annotate.py). The split on large machines is not measured yet."""
    cores = cores or os.cpu_count() or 1
    return max(1, cores - min(3, max(1, cores // 4)))


def default_output_path(input_path: str | Path) -> Path:
    p = Path(input_path)
    return p.with_name(p.stem + ".motion.mcap")


def _input_compression(source: McapSource) -> Compression:
    for chunk in source.chunks:
        if chunk.compression in ("zstd", "lz4"):
            return Compression(chunk.compression)
    return Compression.NONE


def _load_model(weights: str | Path | None, device: str, model=None):
    from workbench.model import checkpoint_sha256, load_checkpoint, weights_path

    path = weights_path(weights)
    if model is None:  # batch workers pass the model they loaded once from `weights`
        model, meta = load_checkpoint(path, device=device)
    return model, path, checkpoint_sha256(path)


def annotate_log(
    input_path: str | Path,
    output_path: str | Path | None = None,
    *,
    config: AnnotateConfig = AnnotateConfig(),
    weights: str | Path | None = None,
    overwrite: bool = False,
    rrd_path: str | Path | None = None,
    viz_config=None,
    progress: Callable[[int, int | None], None] | None = None,
    model=None,
    on_frame: Callable[[Sweep, MotionFrame], None] | None = None,
) -> AnnotateSummary:
    """Annotate one log; see the module docstring. Returns what happened.

    `progress(done_sweeps, total_sweeps_or_None)` is called after each sweep's model step,
    `on_frame(sweep, frame)` with each sweep's results, in log order, from the writer thread
    when `config.pipelined` (once its channels are written). `model`: an AMDNet
    already loaded from `weights` (batch workers load it once for many logs).
    Raises typed `WorkbenchError`s for bad input (not MCAP, no LiDAR, no poses without
    `no_ego_motion`, an output that exists without `overwrite`, ...), before any work where it
    can. A damaged input is no error: it is annotated as far as it can be read, and
    `summary.health_ok` is False.
    """
    t_start = time.perf_counter()
    input_path = Path(input_path)
    output_path = Path(output_path) if output_path is not None else default_output_path(input_path)
    if output_path.exists() and input_path.exists() and output_path.resolve() == input_path.resolve():
        raise OutputExistsError(f"refusing to write over the input {input_path}")
    if config.no_ego_motion and config.pose_source not in (None, "none"):
        raise ConfigError("--no-ego-motion and --pose-source contradict each other")
    if (config.start_s is not None and config.end_s is not None
            and config.end_s <= config.start_s):
        raise ConfigError(f"--end ({config.end_s} s) must be after --start ({config.start_s} s)")
    # `rigid` runs no network: no torch to set (nor to import).
    threads = _TorchThreads(config.torch_threads if Method(config.method).uses_network else None)
    placement = ThreadPlacement(config.torch_threads if config.pipelined else None)
    # Not a log, missing: fail before loading the model. A bag becomes a temporary MCAP beside
    # the output (`readers.bags`), removed by `source.close()` below or when `source` is dropped.
    source = open_source(input_path, temp_dir=output_path.parent)
    compression = config.compression or _input_compression(source)
    # Checks the output path and the compression level; the file is opened by `with` below.
    writer = LogWriter(output_path, compression=compression, chunk_size=config.chunk_size_bytes,
                       compression_level=config.zstd_level if compression is Compression.ZSTD
                       else None,
                       profile=source.header.profile if source.header else "",
                       overwrite=overwrite, protect=(input_path,),
                       separate_large_bytes=_LARGE_MESSAGE_BYTES,
                       background=config.pipelined)  # compression beside the writer thread
    _check_window(config, source)

    method = Method(config.method)
    if method.uses_network:  # `rigid` runs without torch
        from workbench.model import MotionStream, Variant

        model, checkpoint, sha = _load_model(weights, config.device, model)
    if method.uses_network and config.no_ego_motion and model.config.variant is not Variant.NO_ODO:
        warnings.warn(f"--no-ego-motion with a {model.config.variant.value} model: every sweep "
                      f"gets an identity pose, so the model sees the ego's own motion as motion "
                      f"(use a no-odo checkpoint for such logs)", stacklevel=2)
    t0 = source.start_ns or 0
    log, ego = _open_with_poses(source, config, t0)
    if method.uses_network:
        grid = config.grid or model.config.grid
        stream = MotionStream(model, device=config.device, grid=grid, max_gap_ns=config.max_gap_ns,
                              runtime=config.runtime, onnx_graph=config.onnx_graph,
                              graph_cache=True)
        adapter = InputAdapter(model.config.point_features)
    else:
        grid = config.grid or GridConfig()
        stream = StaticStream(grid, max_gap_ns=config.max_gap_ns)
        adapter = _no_model_input
    egomotion = EgoMotion(ego, max_gap_ns=config.max_gap_ns)
    check = MotionCheck(method, grid, config.rigid)
    counts = source.channel_message_counts if source.statistics is not None else {}
    total = sum(n for cid, n in counts.items()
                if source.channels.get(cid) is not None
                and source.channels[cid].topic == log.lidar_topic) if counts else None

    summary = AnnotateSummary(str(input_path), str(output_path))
    recorder = None
    if rrd_path is not None:
        from viz.recorder import Recorder, VizConfig

        recorder = Recorder(rrd_path, app_id="motion_workbench", config=viz_config or VizConfig(),
                            overwrite=overwrite, protect=(input_path,))
        recorder.__enter__()
    ok = False
    try:
        with threads, placement, writer as w:
            # Input chunks are copied whole where the output's compression is the input's.
            copier = Copier(source, w, compression=None if config.compression is None
                            else config.compression.value)
            after = AfterModel(MotionChannelWriter(w, config.encoding, config.topics),
                               Tracker(published_tracker(method, config.tracker)), grid, config.objects, summary, recorder,
                               on_frame, check)
            on_start = placement.pipeline_thread if placement.active else None
            behind = WriteBehind(enabled=config.pipelined, depth=3, name="annotate-writer",
                                 on_start=on_start)
            try:
                try:
                    annotate_records(log, behind, copier, after, stream, adapter,
                                     config.pipelined, summary, total, progress,
                                     on_start=on_start, egomotion=egomotion)
                except BaseException:
                    behind.close(abort=True)
                    raise
                behind.close()
            finally:
                copier.close()  # after the writer thread's last job
            if summary.sweeps == 0 and (config.start_s is not None or config.end_s is not None):
                raise ConfigError(_empty_window(config, source))  # and no output is left
            problems = len(source.health.problems)
            for att in source.iter_attachments():
                w.add_attachment(att.name, att.media_type, att.data, att.log_time, att.create_time)
                summary.copied_attachments += 1
            for md in source.iter_metadata():
                w.add_metadata(md.name, md.metadata)
                summary.copied_metadata += 1
            w.add_metadata("motion_workbench", {
                "tool_version": __version__,
                "method": method.value,
                "model": model.config.variant.value if method.uses_network else "",
                "checkpoint": str(checkpoint.name) if method.uses_network else "",
                "checkpoint_sha256": sha if method.uses_network else "",
                "model_config": json.dumps(model.config.to_dict()) if method.uses_network else "",
                "pose_health": json.dumps(egomotion.health.to_dict()),
                "annotate_config": json.dumps(_config_json(config)),
                "lidar_topic": log.lidar_topic,
                "pose_source": log.pose_source.describe(),
                "input": input_path.name,
                **_output_encoding_note(source, config.encoding),
            })
            summary.copied_messages = copier.messages
            lost_records = len(source.health.problems) > problems  # attachments/metadata
        ok = True
    finally:
        source.close()
        if recorder is not None:
            _close_recorder(recorder, ok, output_path)
    summary.tracks = len(after.track_ids)
    summary.method = method.value
    summary.network = checkpoint.name if method.uses_network else ""
    summary.pose_health = egomotion.health.to_dict()
    summary.pose_health_text = egomotion.health.describe()
    sk = log.skipped
    summary.skipped = {k: v for k, v in (("missing_pose", sk.missing_pose), ("empty", sk.empty),
                                         ("undecodable", sk.undecodable)) if v}
    summary.skipped_examples = list(sk.examples[:5])
    summary.health_ok = log.health.ok and not lost_records
    summary.health = "" if summary.health_ok else "; ".join(log.health.describe())
    summary.rrd = str(rrd_path) if rrd_path is not None else None
    summary.seconds = time.perf_counter() - t_start
    return summary


def _no_model_input(sweep: Sweep) -> None:
    return None  # the rigid method has no network input


def _open_with_poses(source: McapSource, config: AnnotateConfig, t0: int):
    """The log opened with its pose source, and the ego-motion settings that go with it. A log
    without any pose source is annotated with LiDAR-only odometry (with a warning) unless the
    poses were asked for (`--pose-source`, `--ego-motion logged`); `--no-ego-motion` keeps the
    identity poses as they are."""
    from workbench.errors import SourceNotFoundError

    ego = config.ego_motion
    kw = dict(lidar_topic=config.lidar_topic,
              start_ns=None if config.start_s is None else t0 + round(config.start_s * 1e9),
              end_ns=None if config.end_s is None else t0 + round(config.end_s * 1e9),
              on_missing_pose=MissingPose.SKIP)
    if config.no_ego_motion:
        return (open_log(source, pose_source="none", untwist=config.untwist, **kw),
                replace(ego, mode=PoseMode.LOGGED))
    # LiDAR-only odometry has no poses to untwist with (until the sweep is registered).
    if ego.mode is PoseMode.LIDAR:
        return open_log(source, pose_source="none", **kw), ego
    try:
        return open_log(source, pose_source=config.pose_source, untwist=config.untwist, **kw), ego
    except SourceNotFoundError:
        if config.pose_source is not None or ego.mode is PoseMode.LOGGED:
            raise
        log = open_log(source, pose_source="none", **kw)
        warnings.warn("the log has no pose source: its ego motion comes from LiDAR odometry "
                      "(registration of each sweep to the previous one)", stacklevel=3)
        return log, replace(ego, mode=PoseMode.LIDAR)


def _empty_window(config: AnnotateConfig, source: McapSource) -> str:
    end = "the end" if config.end_s is None else f"{config.end_s:g} s"
    if source.start_ns is None or source.end_ns is None:
        span = "the log has no messages"
    else:
        span = f"the log spans 0 to {(source.end_ns - source.start_ns) / 1e9:.3f} s"
    return (f"no LiDAR sweep from {config.start_s or 0:g} s to {end} (--start/--end, seconds "
            f"after the log's first message): {span}")


def _check_window(config: AnnotateConfig, source: McapSource) -> None:
    """A --start/--end window that misses the log entirely is refused before any work; one that
    overlaps it but holds no sweep is found by the pass (`_empty_window` there too)."""
    if source.start_ns is None or source.end_ns is None:
        return
    duration_ns = source.end_ns - source.start_ns
    if ((config.start_s is not None and round(config.start_s * 1e9) > duration_ns)
            or (config.end_s is not None and config.end_s <= 0)):
        raise ConfigError(_empty_window(config, source))


def _close_recorder(recorder, ok: bool, output_path: Path) -> None:
    """Finish (or, after a failure, drop) the `.rrd`. When only the `.rrd` fails, the annotated
    log is already complete and stays: the error says so, so nobody re-runs a night's work for
    a lost recording (`workbench view` can render one from the `.mcap`)."""
    try:
        recorder.__exit__(None if ok else RuntimeError, None, None)
    except OutputWriteError as e:
        if not ok:
            raise
        raise OutputWriteError(f"{e}; the annotated log {output_path} was written in full and "
                               "kept") from e


class _TorchThreads:
    """Sets torch's intra-op thread count for a block (None: leaves it), then restores it."""

    def __init__(self, n: int | None) -> None:
        if n is not None and (not isinstance(n, int) or n < 1):
            raise ConfigError(f"torch_threads must be a positive integer or None, got {n!r}")
        self.n, self._before = n, None

    def __enter__(self) -> None:
        if self.n is not None:
            import torch

            self._before = torch.get_num_threads()
            torch.set_num_threads(self.n)

    def __exit__(self, *exc) -> None:
        if self._before is not None:
            import torch

            torch.set_num_threads(self._before)


def _output_encoding_note(source: McapSource, encoding: Encoding) -> dict:
    """For a ROS 1 input, why the motion channels are not ROS 1 (metadata key
    `output_encoding_note`); nothing for other inputs."""
    if not any(ch.message_encoding == "ros1" for ch in source.channels.values()):
        return {}
    why = ("no ROS 1 encoding is written: ROS 1 has no message for a float grid, and one MCAP may "
           "mix encodings")
    if encoding is Encoding.FOXGLOVE:
        what = ("the input is ROS 1 (ros1); the motion channels are foxglove protobuf "
                "(--encoding foxglove), which Foxglove and rerun read without plugins")
    else:
        what = ("the input is ROS 1 (ros1); the motion channels are ROS 2 (cdr, --encoding ros2), "
                "which ROS 1 tools cannot replay")
    return {"output_encoding_note": f"{what}; {why}"}


def _config_json(config: AnnotateConfig) -> dict:
    def plain(v):
        if hasattr(v, "value") and not isinstance(v, (int, float, str)):
            return v.value
        if hasattr(v, "__dataclass_fields__"):
            return {k: plain(x) for k, x in asdict(v).items()}
        if isinstance(v, os.PathLike):
            return os.fspath(v)
        return v

    return {k: plain(getattr(config, k)) for k in config.__dataclass_fields__}
