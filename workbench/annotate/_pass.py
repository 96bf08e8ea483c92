"""The one pass of `workbench.annotate` over a log: copy every record, run each sweep through
the model, and everything after the model (projection, objects, tracker, the motion channels).

Three stages run at once (`workbench.annotate._write_behind`, bounded queues, so memory stays flat):
reading + decoding + untwisting ahead of the model (`read_ahead`), the model in the caller's
thread, and behind it everything else, in log order (`WriteBehind`). Each queue entry is one
sweep with the records before it: with one entry per record, a sweep's dozens of pose messages
would fill the queues, and the stages would wait on each other instead of overlapping.
"""

from __future__ import annotations

import time

import numpy as np

from readers import Sweep
from readers.mcap_io import McapSource
from readers.writer import LogWriter
from workbench.annotate._chunk_copy import ChunkCopier
from workbench.annotate._write_behind import WriteBehind, read_ahead
from workbench.frame import MotionFrame
from workbench.grid import GridConfig
from workbench.inputs import InputAdapter
from workbench.methods import Method, MotionCheck
from workbench.objects import ObjectConfig, point_cell_index, published_objects
from workbench.annotate.outputs import MotionChannelWriter
from workbench.objects.tracking import Tracker

__all__ = ["AfterModel", "Copier", "annotate_records"]


class Copier:
    """Registers the input's schemas and channels in the output and copies records verbatim.

    The output keeps the input's schema and channel ids, so that input chunks can be copied
    whole (`workbench.annotate._chunk_copy`); `compression`: the output's when given explicitly
    (input
    chunks compressed otherwise are not copied whole). A channel first met while reading
    (damaged inputs) keeps its id when that is still free."""

    def __init__(self, source: McapSource, w: LogWriter, *,
                 compression: str | None = None) -> None:
        self.w = w
        self._schema_ids: dict[int, int] = {0: 0}
        for sid, s in sorted(source.schemas.items()):
            self._schema_ids[sid] = w.mcap.register_schema(s.name, s.encoding, s.data,
                                                           schema_id=sid)
        self._channel_ids: dict[int, int] = {}
        for cid, c in sorted(source.channels.items()):
            self._add_channel(c)
        self.messages = 0
        self.chunks = ChunkCopier(source, w.mcap, compression)

    def _add_channel(self, c) -> int:
        if c.schema_id not in self._schema_ids:  # a channel whose schema the summary lacked
            self._schema_ids[c.schema_id] = 0
        free = c.id not in self.w.mcap.channel_ids
        new = self.w.mcap.register_channel(c.topic, c.message_encoding,
                                           self._schema_ids[c.schema_id], dict(c.metadata),
                                           channel_id=c.id if free else None)
        self._channel_ids[c.id] = new
        return new

    def message(self, schema, channel, message) -> None:
        self.messages += 1
        if self.chunks.take(channel.id, message.log_time):
            return  # its chunk went into the output whole
        cid = self._channel_ids.get(channel.id)
        if cid is None:
            if schema is not None and channel.schema_id not in self._schema_ids:
                free = channel.schema_id not in self.w.mcap.schema_ids
                self._schema_ids[channel.schema_id] = self.w.mcap.register_schema(
                    schema.name, schema.encoding, schema.data,
                    schema_id=channel.schema_id if free else None)
            cid = self._add_channel(channel)
        self.w.write_raw(cid, message.data, message.log_time, message.publish_time,
                         sequence=message.sequence)

    def close(self) -> None:
        self.chunks.close()


def annotate_records(log, behind: WriteBehind, copier: Copier, after: "AfterModel", stream,
                     adapter: InputAdapter, pipelined: bool, summary, total: int | None,
                     progress, on_start=None, egomotion=None) -> None:
    """Copy every record of `log` and run each sweep through `stream` (the model, in this
    thread) and `after`; the copies and `after` run in `behind`'s thread, in log order, and
    with `pipelined` the reading in a `read_ahead` thread. A stretch without sweeps is cut
    into groups of `_GROUP_BYTES`. `on_start`: called first in the reader thread
    (`workbench.annotate._placement`). `egomotion`: a `workbench.odometry.EgoMotion` that replaces
    each
    sweep's pose by the scans' own (in the reader thread, in log order)."""
    groups = _groups(log.records(), adapter, egomotion)
    if pipelined:
        groups = read_ahead(groups, depth=2, name="annotate-reader", on_start=on_start)

    def write(records: list, sweep: Sweep | None = None, step=None) -> None:
        for record in records:
            copier.message(*record)
        if sweep is not None:
            after(sweep, step)

    try:
        for records, sweep, points in groups:
            if sweep is None:
                behind.submit(write, records)
                continue
            t0 = time.perf_counter()
            # With no_ego_motion the log was opened with pose source "none": identity poses.
            step = stream.step(points, sweep.world_from_sensor, sweep.t_ns)
            summary.model_seconds += time.perf_counter() - t0
            if step.reset:
                reason = step.reset_reason.value
                summary.resets[reason] = summary.resets.get(reason, 0) + 1
            behind.submit(write, records, sweep, step)
            summary.sweeps += 1
            if progress is not None:
                progress(summary.sweeps, total)
    finally:
        groups.close()  # stops the reader thread now, not when the traceback is dropped


_GROUP_BYTES = 8 * 1024 * 1024


def _groups(records, adapter: InputAdapter, egomotion=None):
    """`Log.records()` -> (records to copy, sweep or None, the sweep's model input), in order:
    the records up to and including each sweep's own (decoded and untwisted by the reader),
    each sweep with its refined pose when `egomotion` is given."""
    group, size = [], 0
    for item in records:
        if isinstance(item, Sweep):
            group.append(item.meta["record"])
            if egomotion is not None:
                item = egomotion.step(item)
            yield group, item, adapter(item)
            group, size = [], 0
            continue
        group.append(item)
        size += len(item[2].data)
        if size >= _GROUP_BYTES:
            yield group, None, None
            group, size = [], 0
    if group:
        yield group, None, None


class AfterModel:
    """Everything after the model for one sweep, in order: the per-point projection, objects,
    the tracker, the four motion channels, the rrd and `on_frame` (in the writer thread)."""

    def __init__(self, motion: MotionChannelWriter, tracker: Tracker, grid: GridConfig,
                 objects: ObjectConfig, summary, recorder, on_frame,
                 check: MotionCheck | None = None) -> None:
        self.motion, self.tracker, self.grid, self.objects = motion, tracker, grid, objects
        self.summary, self.recorder, self.on_frame = summary, recorder, on_frame
        self.check = check if check is not None else MotionCheck(Method.AMDNET, grid)
        self.track_ids: set[int] = set()

    def __call__(self, sweep: Sweep, step) -> None:
        frame = self.frame(sweep, step)
        self.motion.write(sweep, frame)
        if self.recorder is not None:
            self.recorder.log_frame(sweep, frame)
        if self.on_frame is not None:
            self.on_frame(sweep, frame)
        self.summary.moving_objects += len(frame.objects)
        self.track_ids.update(o.track_id for o in frame.objects)

    def frame(self, sweep: Sweep, step) -> MotionFrame:
        grid = self.grid
        xyz = sweep.xyz
        # One cell lookup per point, shared by the projection and the objects' box heights.
        cells = point_cell_index(grid, xyz)
        gated = self.check(sweep, step, self.objects, cells)
        # With the network alone the objects see its own grids: they have their own body test,
        # and the gated grids split clusters (workbench.objects, the ground gate). With the
        # rigid check they see what it accepted, so a rejected cluster gives no object.
        tracks = published_objects(step if self.check.method is Method.AMDNET else gated,
                                   sweep, grid, self.objects, self.tracker, cells)
        if gated.point_velocity is not None:
            point_velocity, point_dynamic = gated.point_velocity, gated.point_dynamic
        else:
            dynamic = gated.dynamic_prob >= self.objects.seg_threshold
            point_velocity, point_dynamic = _project(gated.velocity, dynamic, cells)
        return MotionFrame(
            t_ns=sweep.t_ns, index=sweep.index, grid=grid, velocity=gated.velocity,
            dynamic_prob=gated.dynamic_prob, point_velocity=point_velocity,
            point_dynamic=point_dynamic, objects=tracks,
            world_from_sensor=sweep.world_from_sensor, frame_id=sweep.frame_id,
        )


def _project(velocity: np.ndarray, dynamic: np.ndarray, cells: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """The paper's per-point velocity: velocity (2, H, W) (already masked by the binarised
    segmentation) and dynamic (H, W) bool read at each point's cell, (N,) flat indices, -1
    outside the grid -> ((N, 2) float32 m/s, (N,) bool), zero / False outside."""
    inside = cells >= 0
    at = np.where(inside, cells, 0)
    flat = velocity.reshape(2, -1)
    point_velocity = np.empty((len(cells), 2), np.float32)
    np.take(flat[0], at, out=point_velocity[:, 0])
    np.take(flat[1], at, out=point_velocity[:, 1])
    point_velocity[~inside] = 0.0
    return point_velocity, dynamic.ravel().take(at) & inside
