"""`open_log(path) -> Log`, and `Log.sweeps()`: the stream of sweeps with their ego poses.

One pass over the log, in log-time order, reads the LiDAR topic and the pose topics together.
A cloud waits in a short queue until its pose is settled, i.e. until every dynamic transform on
its chain has a sample at or after the time it needs (the sweep time, or the last point's time
when untwisting), or until `lookahead_ns` of log time has passed since it (then it is resolved
with what has arrived: interpolation, else extrapolation within the tolerance, else an error).
Memory is flat in log length: only the queue's clouds and the (small) pose samples are held.
A dynamic edge published once (a one-shot map -> odom on /tf) never settles a sweep: such
sweeps wait the full `lookahead_ns` and the lone sample is then treated as static.

World frame: `world_frame` when given, else the root of the transform tree that holds the cloud's
frame, fixed at the first sweep (`Log.world_frame`). `Sweep.world_from_sensor` is
`world_from_<cloud frame_id>` (through static mounts), times the cloud's own pose for
foxglove.PointCloud (see `readers.foxglove_cloud`). Single-pose sources (Odometry without
child_frame_id, PoseStamped, PoseInFrame) describe the top of the cloud frame's static mount chain.

`Sweep.meta`: `record` = the original (schema, channel, message) of the cloud, for writers that
copy input records byte for byte; `frame_from_cloud` (4, 4) or None; `dropped` = invalid
returns removed; `stamp_ns` = the message's own stamp (0 when it had none: then `t_ns` is the
log time). Time range: clouds with log time in [start_ns, end_ns).
"""

from __future__ import annotations

import enum
import os
import warnings
from collections import deque
from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from readers.bags import open_source
from readers.cloud import CloudDecoder, DecodedCloud
from readers.decoders import DECODERS, find_decoder
from readers.discovery import (Candidates, find_candidates, list_channels, select_lidar,
                               select_pose_source)
from readers.framegraph import FrameGraph
from readers.mcap_io import LogHealth, McapSource
from readers.posetrack import DEFAULT_TOLERANCE_NS
from readers.poses import BODY, PoseKind, PoseMessageReader, PoseSource, clean_frame
from readers.sweep import TIME_FIELD, Sweep
from readers.untwist import untwist_points
from workbench.errors import DecodeError, PoseError, WorkbenchError

__all__ = ["Log", "MissingPose", "SkipReport", "open_log"]

_POSE_MARGIN_NS = 2_000_000_000  # poses read around a time range, for its first/last sweeps
_MAX_PENDING = 32  # clouds queued at most while their poses settle


class MissingPose(enum.Enum):
    """What to do with a sweep whose pose cannot be found."""

    RAISE = "raise"
    SKIP = "skip"  # warn, count in `Log.skipped`, go on


@dataclass
class SkipReport:
    """Sweeps left out by the last `Log.sweeps()` pass."""

    missing_pose: int = 0
    empty: int = 0
    undecodable: int = 0  # only counted by `Log.records()`; `sweeps()` raises instead
    examples: list[str] = field(default_factory=list)  # the first few reasons

    @property
    def total(self) -> int:
        return self.missing_pose + self.empty + self.undecodable

    def _add(self, kind: str, reason: str) -> None:
        setattr(self, kind, getattr(self, kind) + 1)
        if len(self.examples) < 10:
            self.examples.append(reason)


@dataclass
class _Pending:
    record: tuple
    cloud: DecodedCloud | None
    error: WorkbenchError | None
    needed_ns: int  # the latest time whose pose this sweep needs


def open_log(
    path: "str | os.PathLike | McapSource", *, lidar_topic: str | None = None, pose_source: str | None = None,
    world_frame: str | None = None, start_ns: int | None = None, end_ns: int | None = None,
    untwist: bool = False, extrapolation_tolerance_ns: int = DEFAULT_TOLERANCE_NS,
    on_missing_pose: MissingPose = MissingPose.RAISE,
    decoders: Sequence[CloudDecoder] = DECODERS, lookahead_ns: int = 1_000_000_000,
) -> "Log":
    """Open an MCAP log and pick its LiDAR topic and pose source.

    `pose_source` is "tf" (the transform tree) or a pose topic (Odometry, PoseStamped,
    PoseInFrame). Either is auto-detected when the log has exactly one candidate. Raises
    `NotMcapError`, `SourceNotFoundError`, `AmbiguousSourceError` or `UnknownSchemaError`.
    `path` may be an already opened `McapSource`, so a caller that inspected the log first does
    not open (or, for a log without a summary, scan) it again. A ROS bag (`readers.bags`) is
    converted into a temporary MCAP that lives as long as the returned `Log`.
    """
    source = path if isinstance(path, McapSource) else open_source(path)
    channels = list_channels(source)
    cands = find_candidates(channels, decoders)
    lidar = select_lidar(source.input_path, channels, cands, decoders, lidar_topic)
    if pose_source == "none":
        poses = PoseSource(PoseKind.NONE, "none", ())
    else:
        poses = select_pose_source(source.input_path, channels, cands, pose_source)
    decoder = find_decoder(lidar.schema_encoding, lidar.schema_name, decoders)
    assert decoder is not None
    return Log(source, lidar.topic, decoder, poses, cands, world_frame=world_frame,
               start_ns=start_ns, end_ns=end_ns, untwist=untwist,
               tolerance_ns=extrapolation_tolerance_ns, on_missing_pose=on_missing_pose,
               lookahead_ns=lookahead_ns)


class Log:
    """An opened log. Build it with `open_log`."""

    def __init__(self, source: McapSource, lidar_topic: str, decoder: CloudDecoder,
                 pose_source: PoseSource, candidates: Candidates, *, world_frame, start_ns,
                 end_ns, untwist, tolerance_ns, on_missing_pose, lookahead_ns) -> None:
        self.path = source.input_path
        self.lidar_topic = lidar_topic
        self.pose_source = pose_source
        self.world_frame: str | None = world_frame
        self.skipped = SkipReport()
        self._source = source
        self._decoder = decoder
        self._candidates = candidates
        self._start, self._end = start_ns, end_ns
        self._untwist = untwist
        self._tolerance = int(tolerance_ns)
        self._on_missing = on_missing_pose
        self._lookahead = int(lookahead_ns)

    @property
    def source(self) -> McapSource:
        """The log's low-level reader (schemas, channels, attachments, metadata, chunks)."""
        return self._source

    @property
    def health(self) -> LogHealth:
        return self._source.health

    def candidates(self) -> Candidates:
        """Every LiDAR topic and pose source found in the log (for `workbench info`)."""
        return self._candidates

    # -- the stream --------------------------------------------------------------------------
    def sweeps(self) -> Iterator[Sweep]:
        """Sweeps in log-time order, each with `world_from_sensor` at its `t_ns`."""
        for item in self._stream(everything=False):
            if isinstance(item, Sweep):
                yield item

    def records(self) -> Iterator[Sweep | tuple]:
        """Every message of the log, once: a `Sweep` for each LiDAR cloud that became one (its
        original record in `sweep.meta["record"]`), and the raw `(schema, channel, message)` for
        everything else, including clouds outside the time range or skipped (missing pose, empty,
        undecodable: counted in `skipped`). Roughly log-time order: a cloud is yielded once its
        pose has settled, so it may come after later pose messages. For annotate, which copies
        every input record and reads the log once.
        """
        yield from self._stream(everything=True)

    def _stream(self, everything: bool) -> Iterator[Sweep | tuple]:
        self.skipped = SkipReport()
        graph = FrameGraph(self._tolerance)
        reader = PoseMessageReader()
        pose_topics = set(self.pose_source.topics)
        static_topics = {t for t in pose_topics if t.rstrip("/").endswith("tf_static")}
        self._seen_static: set[str] = set()
        self._static_topics = static_topics
        self._last_t: int | None = None
        self._index = 0
        start, end = self._start, self._end
        if start is not None and static_topics:  # mounts are often published once, at the start
            for schema, channel, message in self._source.iter_messages(
                    sorted(static_topics), end_ns=start - _POSE_MARGIN_NS):
                reader.add(graph, schema, channel, message)
                self._seen_static.add(channel.topic)
        pending: deque[_Pending] = deque()
        # Chunks are read ahead in a thread (file, decompression, CRC: long calls that release
        # the GIL) while this one decodes; cloud payloads stay where they lie (views into the
        # chunk or the file's map), so each is read once, by the copy into the points array.
        kw = dict(view_topics=(self.lidar_topic,), read_ahead=True)
        if everything:
            records = self._source.iter_messages(**kw)
        else:
            records = self._source.iter_messages(
                sorted(pose_topics | {self.lidar_topic}),
                start_ns=None if start is None else start - _POSE_MARGIN_NS,
                end_ns=None if end is None else end + _POSE_MARGIN_NS, **kw)
        for record in records:
            schema, channel, message = record
            now = message.log_time
            if channel.topic == self.lidar_topic:
                if (start is None or now >= start) and (end is None or now < end):
                    pending.append(self._decode(record))
                elif everything:
                    yield record
            elif channel.topic in pose_topics:
                reader.add(graph, schema, channel, message)
                self._seen_static.add(channel.topic)
                if everything:
                    yield record
            elif everything:
                yield record
            while pending:
                head = pending[0]
                forced = (now - head.record[2].log_time > self._lookahead
                          or len(pending) > _MAX_PENDING)
                if not (forced or self._settled(head, graph)):
                    break
                pending.popleft()
                yield from self._emit(head, graph, forced, everything)
        while pending:
            yield from self._emit(pending.popleft(), graph, True, everything)

    def _emit(self, item: _Pending, graph: FrameGraph, forced: bool,
              everything: bool) -> Iterator[Sweep | tuple]:
        if everything and item.error is not None:
            warnings.warn(f"skipping undecodable sweep: {item.error}", stacklevel=3)
            self.skipped._add("undecodable", str(item.error))
            yield item.record
            return
        sweep = self._resolve(item, graph, forced)
        if sweep is not None:
            yield sweep
        elif everything:
            yield item.record

    def _decode(self, record) -> _Pending:
        schema, channel, message = record
        try:
            cloud = self._decoder.decode(message.data)
        except DecodeError as e:
            err = DecodeError(f"{channel.topic} message at log time {message.log_time} ns: {e}")
            return _Pending(record, None, err, 0)
        t = cloud.t_ns if cloud.t_ns > 0 else int(message.log_time)
        needed = t
        if self._untwist and TIME_FIELD in cloud.fields and len(cloud.points):
            needed = t + max(0, int(np.nanmax(cloud.points[:, cloud.fields.index(TIME_FIELD)])))
        return _Pending(record, cloud, None, needed)

    def _tie_body(self, graph: FrameGraph, frame: str, forced: bool) -> None:
        """Tie a single-pose source's unnamed body to the top of `frame`'s static mounts, once
        the static topics have spoken (or the wait is over)."""
        if BODY not in graph.frames() or graph.connected(BODY, frame):
            return
        if not (forced or self._static_topics <= self._seen_static):
            return
        top = graph.static_top(frame)
        if graph.parent(top) is None and top != graph.root_of(BODY):
            graph.add(BODY, top, 0, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), static=True)

    def _world(self, graph: FrameGraph, frame: str) -> str:
        if self.world_frame is None:
            if frame not in graph.frames():
                raise PoseError(f"frame {frame!r} is in no transform of the pose source "
                                f"({self.pose_source.describe()}); its frames are "
                                f"{sorted(graph.frames()) or 'none'}")
            self.world_frame = graph.root_of(frame)
        return self.world_frame

    def _settled(self, item: _Pending, graph: FrameGraph) -> bool:
        if item.cloud is None or self.pose_source.kind is PoseKind.NONE:
            return True
        frame = clean_frame(item.cloud.frame_id)
        self._tie_body(graph, frame, False)
        if frame not in graph.frames() and frame != self.world_frame:
            return False
        world = self.world_frame or graph.root_of(frame)
        return graph.covers(world, frame, item.needed_ns)

    def _resolve(self, item: _Pending, graph: FrameGraph, forced: bool) -> Sweep | None:
        schema, channel, message = item.record
        if item.error is not None:
            raise item.error
        cloud = item.cloud
        t = cloud.t_ns if cloud.t_ns > 0 else int(message.log_time)
        where = f"{channel.topic} sweep at t={t} ns"
        if len(cloud.points) == 0:
            reason = f"{where}: no valid points ({cloud.dropped} invalid returns dropped)"
            warnings.warn(f"skipping empty sweep: {reason}", stacklevel=3)
            self.skipped._add("empty", reason)
            return None
        frame = clean_frame(cloud.frame_id)
        try:
            if not frame:
                raise PoseError("the cloud has an empty frame_id")
            points, untwisted = cloud.points, False
            if self.pose_source.kind is PoseKind.NONE:
                world_from_sensor = np.eye(4)
            else:
                self._tie_body(graph, frame, forced)
                world = self._world(graph, frame)
                extra = cloud.frame_from_cloud if cloud.frame_from_cloud is not None else np.eye(4)
                world_from_sensor = graph.lookup(world, frame, t, forced=forced) @ extra
            if self._untwist and TIME_FIELD in cloud.fields and self.pose_source.kind is not PoseKind.NONE:
                points = untwist_points(
                    points, cloud.fields, t,
                    lambda times: graph.lookup(world, frame, times, forced=forced) @ extra)
                untwisted = True
        except PoseError as e:
            reason = f"{where} (frame {frame!r}): {e}"
            if self._on_missing is MissingPose.RAISE:
                raise type(e)(reason) from None
            warnings.warn(f"skipping sweep without pose: {reason}", stacklevel=3)
            self.skipped._add("missing_pose", reason)
            return None
        if self._untwist and not untwisted and self._index == 0:
            why = ("its clouds have no per-point time field" if TIME_FIELD not in cloud.fields
                   else "there are no poses to untwist them with")
            warnings.warn(f"{channel.topic}: sweeps are used as measured, not de-skewed "
                          f"(untwisted): {why}; right for clouds the source compensated "
                          f"already (e.g. Argoverse 2 imports)", stacklevel=3)
        if self._last_t is not None and t <= self._last_t:
            counts = self.health.time_backwards
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if counts[channel.topic] == 1:
                warnings.warn(f"{where}: timestamp {'repeats' if t == self._last_t else 'goes back'}"
                              f" (previous {self._last_t} ns); counted in health.time_backwards",
                              stacklevel=3)
        self._last_t = t
        sweep = Sweep(
            t_ns=t, points=points, fields=cloud.fields, frame_id=frame,
            world_from_sensor=world_from_sensor, topic=channel.topic,
            log_time_ns=int(message.log_time), untwisted=untwisted, index=self._index,
            meta={"record": item.record, "frame_from_cloud": cloud.frame_from_cloud,
                  "dropped": cloud.dropped, "stamp_ns": cloud.t_ns},
        )
        self._index += 1
        return sweep
