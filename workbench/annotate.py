"""`workbench annotate`: a log in, the same log plus motion channels out.

The log is read once (`Log.records()`): every input record is copied byte for byte (schemas,
channels, messages with their log_time, publish_time, sequence and data, attachments,
metadata), and each LiDAR sweep also goes through the streaming model, object extraction and
the tracker, whose results are written as new channels (`workbench.outputs`).

Reset rule (the model's hidden state and the tracker start afresh): a time gap above
`max_gap_ns`, time going backwards or repeating, and a sweep without a pose (skipped sweeps
leave a gap). The output is written atomically beside its final path and never over the input.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from readers import MissingPose, Sweep, open_log
from readers.mcap_io import McapSource
from readers.writer import Compression, LogWriter, atomic_path
from workbench import __version__
from workbench._write_behind import WriteBehind
from workbench.errors import ConfigError, OutputExistsError
from workbench.frame import MotionFrame
from workbench.grid import GridConfig, cell_values_at
from workbench.inputs import InputAdapter
from workbench.objects import ObjectConfig, extract_objects
from workbench.outputs import Encoding, MotionChannelWriter, OutputTopics
from workbench.tracking import Tracker, TrackerConfig

__all__ = ["AnnotateConfig", "AnnotateSummary", "annotate_log", "default_output_path"]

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
    chunk_size_bytes: int = 4 * 1024 * 1024
    write_behind: bool = True  # encode, compress and write in a second thread (see _write_behind)
    max_gap_ns: int = 300_000_000
    device: str = "cpu"
    grid: GridConfig | None = None  # None: the model's own grid
    objects: ObjectConfig = ObjectConfig()
    tracker: TrackerConfig = TrackerConfig()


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
    health_ok: bool = True
    health: str = ""
    rrd: str | None = None

    @property
    def fps(self) -> float:
        return self.sweeps / self.seconds if self.seconds > 0 else 0.0

    def to_json(self) -> str:
        return json.dumps({**asdict(self), "fps": self.fps}, indent=2)


def default_output_path(input_path: str | Path) -> Path:
    p = Path(input_path)
    return p.with_name(p.stem + ".motion.mcap")


def _input_compression(source: McapSource) -> Compression:
    for chunk in source.chunks:
        if chunk.compression in ("zstd", "lz4"):
            return Compression(chunk.compression)
    return Compression.NONE


def _load_model(weights: str | Path | None, device: str, model=None):
    from workbench.model import checkpoint_sha256, default_weights_path, load_checkpoint

    path = Path(weights) if weights is not None else default_weights_path()
    if model is None:  # batch workers pass the model they loaded once from `weights`
        model, meta = load_checkpoint(path, device=device)
    return model, path, checkpoint_sha256(path)


class _Copier:
    """Registers the input's schemas and channels in the output and copies records verbatim."""

    def __init__(self, source: McapSource, w: LogWriter) -> None:
        self.w = w
        self._schema_ids: dict[int, int] = {0: 0}
        for sid, s in sorted(source.schemas.items()):
            self._schema_ids[sid] = w.mcap.register_schema(s.name, s.encoding, s.data)
        self._channel_ids: dict[int, int] = {}
        for cid, c in sorted(source.channels.items()):
            self._add_channel(c)
        self.messages = 0

    def _add_channel(self, c) -> int:
        if c.schema_id not in self._schema_ids:  # a channel whose schema the summary lacked
            self._schema_ids[c.schema_id] = 0
        new = self.w.mcap.register_channel(c.topic, c.message_encoding,
                                           self._schema_ids[c.schema_id], dict(c.metadata))
        self._channel_ids[c.id] = new
        return new

    def message(self, schema, channel, message) -> None:
        cid = self._channel_ids.get(channel.id)
        if cid is None:
            if schema is not None and channel.schema_id not in self._schema_ids:
                self._schema_ids[channel.schema_id] = self.w.mcap.register_schema(
                    schema.name, schema.encoding, schema.data)
            cid = self._add_channel(channel)
        self.w.write_raw(cid, message.data, message.log_time, message.publish_time,
                         sequence=message.sequence)
        self.messages += 1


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

    `progress(done_sweeps, total_sweeps_or_None)` is called after each sweep, `on_frame(sweep,
    frame)` with each sweep's results once they are queued for writing. `model`: an AMDNet
    already loaded from `weights` (batch workers load it once for many logs).
    Raises typed `WorkbenchError`s for bad input (not MCAP, no LiDAR, no poses without
    `no_ego_motion`, an output that exists without `overwrite`, ...), before any work where it
    can. A damaged input is no error: it is annotated as far as it can be read, and
    `summary.health_ok` is False.
    """
    from workbench.model import MotionStream, Variant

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
    source = McapSource(input_path)  # not MCAP, missing: fail before loading the model
    atomic_path(output_path, overwrite=overwrite, protect=(input_path,))  # checks only

    model, weights_path, sha = _load_model(weights, config.device, model)
    if config.no_ego_motion and model.config.variant is not Variant.NO_ODO:
        warnings.warn(f"--no-ego-motion with a {model.config.variant.value} model: every sweep "
                      f"gets an identity pose, so the model sees the ego's own motion as motion "
                      f"(use a no-odo checkpoint for such logs)", stacklevel=2)
    t0 = source.start_ns or 0
    log = open_log(source, lidar_topic=config.lidar_topic,
                   pose_source="none" if config.no_ego_motion else config.pose_source,
                   start_ns=None if config.start_s is None else t0 + round(config.start_s * 1e9),
                   end_ns=None if config.end_s is None else t0 + round(config.end_s * 1e9),
                   untwist=config.untwist, on_missing_pose=MissingPose.SKIP)
    grid = config.grid or model.config.grid
    stream = MotionStream(model, device=config.device, grid=grid, max_gap_ns=config.max_gap_ns)
    tracker = Tracker(config.tracker)
    adapter = InputAdapter(model.config.point_features)
    compression = config.compression or _input_compression(source)
    counts = source.channel_message_counts if source.statistics is not None else {}
    total = sum(n for cid, n in counts.items()
                if source.channels.get(cid) is not None
                and source.channels[cid].topic == log.lidar_topic) if counts else None

    summary = AnnotateSummary(str(input_path), str(output_path))
    track_ids: set[int] = set()
    recorder = None
    if rrd_path is not None:
        from viz.recorder import Recorder, VizConfig

        recorder = Recorder(rrd_path, app_id="motion_workbench", config=viz_config or VizConfig(),
                            overwrite=overwrite, protect=(input_path,))
        recorder.__enter__()
    ok = False
    try:
        with LogWriter(output_path, compression=compression, chunk_size=config.chunk_size_bytes,
                       profile=source.header.profile if source.header else "",
                       overwrite=overwrite, protect=(input_path,),
                       separate_large_bytes=_LARGE_MESSAGE_BYTES) as w:
            copier = _Copier(source, w)
            motion = MotionChannelWriter(w, config.encoding, config.topics)
            behind = WriteBehind(enabled=config.write_behind, name="annotate-writer")
            try:
                _annotate_records(log, behind, copier, motion, stream, tracker, adapter, grid,
                                  config, summary, track_ids, total, recorder, progress, on_frame)
            except BaseException:
                behind.close(abort=True)
                raise
            behind.close()
            problems = len(source.health.problems)
            for att in source.iter_attachments():
                w.add_attachment(att.name, att.media_type, att.data, att.log_time, att.create_time)
                summary.copied_attachments += 1
            for md in source.iter_metadata():
                w.add_metadata(md.name, md.metadata)
                summary.copied_metadata += 1
            w.add_metadata("motion_workbench", {
                "tool_version": __version__,
                "model": model.config.variant.value,
                "checkpoint": str(weights_path.name),
                "checkpoint_sha256": sha,
                "model_config": json.dumps(model.config.to_dict()),
                "annotate_config": json.dumps(_config_json(config)),
                "lidar_topic": log.lidar_topic,
                "pose_source": log.pose_source.describe(),
                "input": input_path.name,
            })
            summary.copied_messages = copier.messages
            lost_records = len(source.health.problems) > problems  # attachments/metadata
        ok = True
    finally:
        if recorder is not None:
            recorder.__exit__(None if ok else RuntimeError, None, None)
    summary.tracks = len(track_ids)
    sk = log.skipped
    summary.skipped = {k: v for k, v in (("missing_pose", sk.missing_pose), ("empty", sk.empty),
                                         ("undecodable", sk.undecodable)) if v}
    summary.skipped_examples = list(sk.examples[:5])
    summary.health_ok = log.health.ok and not lost_records
    summary.health = "" if summary.health_ok else "; ".join(log.health.describe())
    summary.rrd = str(rrd_path) if rrd_path is not None else None
    summary.seconds = time.perf_counter() - t_start
    return summary


def _annotate_records(log, behind: WriteBehind, copier: _Copier, motion: MotionChannelWriter,
                      stream, tracker: Tracker, adapter: InputAdapter, grid: GridConfig,
                      config: AnnotateConfig, summary: AnnotateSummary, track_ids: set[int],
                      total: int | None, recorder, progress, on_frame) -> None:
    """The one pass: copy every record and run each sweep through the model, objects and the
    tracker. The writes go to `behind`'s thread, in log order, and overlap the model."""
    for item in log.records():
        if not isinstance(item, Sweep):
            behind.submit(copier.message, *item)
            continue
        behind.submit(copier.message, *item.meta["record"])
        t0 = time.perf_counter()
        frame, reset = _process(item, stream, tracker, adapter, grid, config)
        summary.model_seconds += time.perf_counter() - t0
        if reset is not None:
            summary.resets[reset] = summary.resets.get(reset, 0) + 1
        behind.submit(motion.write, item, frame)
        if recorder is not None:
            recorder.log_frame(item, frame)
        if on_frame is not None:
            on_frame(item, frame)
        summary.sweeps += 1
        summary.moving_objects += len(frame.objects)
        track_ids.update(o.track_id for o in frame.objects)
        if progress is not None:
            progress(summary.sweeps, total)


def _process(sweep: Sweep, stream, tracker: Tracker, adapter: InputAdapter, grid: GridConfig,
             config: AnnotateConfig) -> tuple[MotionFrame, str | None]:
    # With no_ego_motion the log was opened with pose source "none": every pose is identity.
    step = stream.step(adapter(sweep), sweep.world_from_sensor, sweep.t_ns)
    reset = step.reset_reason.value if step.reset else None
    if step.reset:
        tracker.reset()
    xyz = np.ascontiguousarray(sweep.xyz)
    dyn_mask = step.dynamic_prob >= config.objects.seg_threshold
    point_values = cell_values_at(
        grid, np.concatenate([step.velocity, dyn_mask[None].astype(np.float32)], 0), xyz[:, :2])
    objects = extract_objects(step.velocity, step.dynamic_prob, grid, xyz, config.objects)
    tracks = tracker.update_objects(sweep.t_ns, objects, sweep.world_from_sensor)
    frame = MotionFrame(
        t_ns=sweep.t_ns, index=sweep.index, grid=grid, velocity=step.velocity,
        dynamic_prob=step.dynamic_prob, point_velocity=point_values[:, :2],
        point_dynamic=point_values[:, 2] > 0.5, objects=tracks,
        world_from_sensor=sweep.world_from_sensor, frame_id=sweep.frame_id,
    )
    return frame, reset


def _config_json(config: AnnotateConfig) -> dict:
    def plain(v):
        if hasattr(v, "value") and not isinstance(v, (int, float, str)):
            return v.value
        if hasattr(v, "__dataclass_fields__"):
            return {k: plain(x) for k, x in asdict(v).items()}
        return v

    return {k: plain(getattr(config, k)) for k in config.__dataclass_fields__}
