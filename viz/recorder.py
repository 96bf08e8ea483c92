"""`Recorder`: sweeps + frame results -> a rerun recording (an `.rrd` file or a live stream).

Time is set once per frame on two timelines: `frame` (sequence, `MotionFrame.index`) and
`log_time` (timestamp: the sweep's `log_time_ns`, or `t_ns` when the sweep has none). The
stream's automatic wall-clock `log_time`/`log_tick` injection is switched off, because it would
overwrite the log's own `log_time`.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from readers.sweep import Sweep
from readers.writer import atomic_path
from viz import log as vlog
from viz.bev import occupied_cells
from workbench.errors import InputError, OutputWriteError
from workbench.frame import MotionFrame

__all__ = ["Recorder", "VizConfig", "default_blueprint"]


@dataclass(frozen=True)
class VizConfig:
    """What is logged, and how much of it.

    `max_speed_mps`: the speed of full HSV saturation. `point_every`: keep every k-th point;
    `max_points`: then at most this many per frame (uniform stride; 0 = all). `frame_start`,
    `frame_end` (inclusive, None = to the end), `frame_every`: which `MotionFrame.index` values
    are logged. `ground_z_m`: height of the ground-plane texture in the sensor frame.
    `arrow_s`: arrows show the distance covered in this many seconds. `moving_speed_mps`: the
    plots count objects at least this fast (the paper's dynamic threshold 0.8 m/s).
    `ego_path_max_points`: the logged ego path is thinned to at most this many vertices.
    `occupied_clearance_m`: a BEV cell is drawn as occupied (grey) when it holds a point at
    least this high above the local ground. `label_max`, `label_footprint_m`: at most this many
    moving objects get a drawn label, nearest first, none covering another's
    (`viz.log.readable_objects`).
    """

    max_speed_mps: float = 10.0
    point_every: int = 1
    max_points: int = 0
    frame_start: int = 0
    frame_end: int | None = None
    frame_every: int = 1
    ground_z_m: float = -1.8
    ground_plane: bool = True
    arrow_s: float = 1.0
    moving_speed_mps: float = 0.8
    ego_path_max_points: int = 2000
    occupied_clearance_m: float = 0.3
    label_max: int = 6
    label_footprint_m: tuple[float, float] = (5.0, 18.0)

    def __post_init__(self) -> None:
        if not self.max_speed_mps > 0:
            raise InputError(f"max_speed_mps must be > 0, got {self.max_speed_mps}")
        for name in ("point_every", "frame_every", "ego_path_max_points"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_points < 0 or self.frame_start < 0 or self.label_max < 0:
            raise InputError(f"max_points, frame_start and label_max must be >= 0, got "
                             f"{self.max_points}, {self.frame_start} and {self.label_max}")
        if self.frame_end is not None and self.frame_end < self.frame_start:
            raise InputError(f"frame_end {self.frame_end} is before frame_start "
                             f"{self.frame_start}")

    def wants(self, index: int) -> bool:
        """Whether frame `index` is in the chosen range and on the `frame_every` stride."""
        if index < self.frame_start or (self.frame_end is not None and index > self.frame_end):
            return False
        return (index - self.frame_start) % self.frame_every == 0

    def point_indices(self, n: int) -> slice:
        """Which of `n` points are logged: every `point_every`-th, then at most `max_points`."""
        step = self.point_every
        kept = -(-n // step)
        if self.max_points and kept > self.max_points:
            step *= -(-kept // self.max_points)
        return slice(0, n, step)


# The 3D eye rides behind and above the sensor (`world/ego`, REP-103), looking ahead and down
# at the road, so that the ground fills the view rather than the sky.
_EYE_IN_EGO_M = (-22.0, 0.0, 20.0)
_LOOK_AT_IN_EGO_M = (16.0, 0.0, -2.0)


def default_blueprint(config: VizConfig = VizConfig()) -> rrb.Blueprint:
    """3D chase view, the BEV image with its objects, p(dynamic), legend, plots; no side panels.

    The same blueprint goes into every recording (`annotate --rrd` and `view X.motion.mcap`).
    """
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                name="3D (follows the sensor)", origin=vlog.EGO, contents="/world/**",
                eye_controls=rrb.EyeControls3D(position=_EYE_IN_EGO_M,
                                               look_target=_LOOK_AT_IN_EGO_M,
                                               eye_up=(0.0, 0.0, 1.0)),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(name="BEV (up = forward): grey static, colour moving",
                                  origin=vlog.BEV_VELOCITY),
                rrb.Horizontal(
                    rrb.Spatial2DView(name="p(dynamic)", origin=vlog.BEV_DYNAMIC),
                    rrb.Spatial2DView(name=f"direction; rim {config.max_speed_mps:g} m/s",
                                      origin="legend"),
                ),
                rrb.TimeSeriesView(name="moving objects, mean speed (m/s)", origin="plots"),
                row_shares=[5, 3, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


class Recorder:
    """Logs (sweep, frame) pairs into a rerun recording.

    `target` is a path (an `.rrd` written atomically: a temp file beside it, renamed on a clean
    `close()`, removed on error; refuses to replace an existing file unless `overwrite`) or an
    existing `rr.RecordingStream` (not closed by us). Use as a context manager or call `close()`.
    """

    def __init__(self, target: str | os.PathLike | rr.RecordingStream, *,
                 app_id: str = "motion_workbench", config: VizConfig = VizConfig(),
                 overwrite: bool = False, protect: tuple = ()) -> None:
        self.config = config
        self._atomic: atomic_path | None = None
        if isinstance(target, rr.RecordingStream):
            self.rec = target
            self.rec.send_blueprint(default_blueprint(config), make_active=False, make_default=True)
        else:
            self._atomic = atomic_path(target, overwrite=overwrite, protect=protect)
            tmp = self._atomic.__enter__()
            # A fresh recording id per file, so recordings made in one process stay distinct.
            self.rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
            self.rec.save(tmp, default_blueprint=default_blueprint(config))
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        vlog.log_legend(self.rec, max_speed_mps=config.max_speed_mps)
        self._path: list[np.ndarray] = []
        self.frames_logged = 0
        self._closed = False

    def wants(self, index: int) -> bool:
        return self.config.wants(index)

    def log_frame(self, sweep: Sweep, frame: MotionFrame) -> bool:
        """Log one sweep and its results at the frame's time; False when the range skips it."""
        assert not self._closed, "Recorder is closed"
        if not self.wants(frame.index):
            return False
        _check_frame(sweep, frame)
        cfg = self.config
        rec = self.rec
        rec.set_time("frame", sequence=int(frame.index))
        t_ns = int(sweep.log_time_ns or frame.t_ns)
        rec.set_time("log_time", timestamp=np.datetime64(t_ns, "ns"))

        world_from_sensor = np.asarray(frame.world_from_sensor, dtype=np.float64)
        vlog.log_pose(rec, world_from_sensor)
        keep = cfg.point_indices(len(sweep))
        vlog.log_points(rec, sweep.xyz[keep], frame.point_velocity[keep],
                        frame.point_dynamic[keep], max_speed_mps=cfg.max_speed_mps)
        occupied = occupied_cells(frame.grid, sweep.xyz, clearance_m=cfg.occupied_clearance_m)
        vlog.log_velocity_grid(rec, frame.grid, frame.velocity, max_speed_mps=cfg.max_speed_mps,
                               ground_z_m=cfg.ground_z_m, ground_plane=cfg.ground_plane,
                               occupied=occupied)
        vlog.log_dynamic_grid(rec, frame.dynamic_prob)
        labelled = vlog.readable_objects(frame.objects, moving_speed_mps=cfg.moving_speed_mps,
                                         max_labels=cfg.label_max,
                                         label_footprint_m=cfg.label_footprint_m)
        vlog.log_objects(rec, frame.grid, frame.objects, max_speed_mps=cfg.max_speed_mps,
                         arrow_s=cfg.arrow_s, labelled=labelled)
        vlog.log_object_stats(rec, frame.objects, moving_speed_mps=cfg.moving_speed_mps)
        self._path.append(world_from_sensor[:3, 3].copy())
        vlog.log_ego_path(rec, _thin(np.stack(self._path), cfg.ego_path_max_points))
        self.frames_logged += 1
        return True

    def close(self) -> None:
        """Flush; for a file target, finish the `.rrd` and move it into place."""
        if self._closed:
            return
        self._closed = True
        if self._atomic is None:
            self.rec.flush()
            return
        try:
            self.rec.flush()
            self.rec.disconnect()  # finishes the file sink (footer) before the rename
        except RuntimeError as e:  # rerun's file writer died (disk full, ...): no rename
            with contextlib.suppress(RuntimeError):
                self.rec.disconnect()
            self._atomic.__exit__(type(e), e, None)
            raise OutputWriteError(f"writing {self._atomic.final} failed: {e} (is the disk "
                                   "full?); the partial recording was removed") from e
        self._atomic.__exit__(None, None, None)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        self._closed = True
        if self._atomic is not None:
            with contextlib.suppress(RuntimeError):  # the error being raised says more
                self.rec.disconnect()
            self._atomic.__exit__(exc_type, exc, tb)


def _thin(path: np.ndarray, max_points: int) -> np.ndarray:
    """(P, 3) -> at most `max_points` rows, evenly strided, always keeping the newest."""
    if len(path) <= max_points:
        return path
    idx = np.linspace(0, len(path) - 1, max_points).round().astype(np.int64)
    return path[idx]


def _check_frame(sweep: Sweep, frame: MotionFrame) -> None:
    H, W = frame.grid.shape
    if frame.velocity.shape != (2, H, W) or frame.dynamic_prob.shape != (H, W):
        raise InputError(f"frame {frame.index}: expected velocity (2, {H}, {W}) and dynamic_prob "
                         f"({H}, {W}) for its grid, got {frame.velocity.shape} and "
                         f"{frame.dynamic_prob.shape}")
    N = len(sweep)
    if frame.point_velocity.shape != (N, 2) or frame.point_dynamic.shape != (N,):
        raise InputError(f"frame {frame.index}: expected point_velocity ({N}, 2) and "
                         f"point_dynamic ({N},) for a sweep of {N} points, got "
                         f"{frame.point_velocity.shape} and {frame.point_dynamic.shape}")
