"""Multi-object tracking: one constant-velocity Kalman filter per track, Hungarian assignment.

Used twice: by annotate, to give the model's objects stable ids and smoothed velocities, and by
the label pipeline (`track_boxes`), to turn a detector's boxes (no velocity) into boxes with
velocities.

Convention: detections come in the sensor frame of their sweep, which moves with the ego. Tracks
live in the world frame (`world_from_sensor` of each update), where a constant-velocity target
really moves at constant velocity; results go back to the current sensor frame, with velocities
over the ground expressed in sensor axes (DESIGN.md §2). The filter state is world (x, y, vx, vy)
in m and m/s; z, size and yaw are smoothed outside the filter (exponential moving averages).

Measurement models, chosen per detection: position only (a detector's box: H observes x, y) or
position and velocity (a model object: H observes x, y, vx, vy).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from readers.groundtruth import Box
from readers.transforms import invert
from workbench.errors import ConfigError, DecodeError
from workbench.frame import MotionObject

__all__ = ["Detection", "Track", "Tracker", "TrackerConfig", "track_boxes"]

_H_POS = np.eye(2, 4)  # observes (x, y)
_H_POS_VEL = np.eye(4)  # observes (x, y, vx, vy)
_FAR = 1e9  # cost of a gated-out pair: never chosen over a real one


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings.

    `accel_std_mps2`: process noise, the std of the white-noise acceleration of the
    constant-velocity model (cars and pedestrians manoeuvre at ~1-3 m/s^2).
    `pos_noise_m` / `vel_noise_mps`: measurement noise std of a detection's position / velocity.
    `init_vel_std_mps`: velocity std of a new track without a measured velocity (wide enough for
    ~30 m/s traffic to fall inside the gate on the second frame).
    `gate_chi2`: Mahalanobis gate on the position innovation (13.8 = chi^2 2 dof at 99.9 %).
    `min_hits`: a track is confirmed after this many associated detections.
    `max_age`: a confirmed track dies after this many consecutive missed updates; a tentative one
    dies at its first miss (it never showed it is real).
    `max_gap_s`: a longer time gap between updates, or time going backwards, resets the tracker
    (all tracks end; ids keep counting up).
    `shape_alpha`: EMA weight of a new measurement for z, size and yaw.
    `min_speed_mps`: above this a track's yaw is flipped to agree with its velocity.
    """

    accel_std_mps2: float = 1.5
    pos_noise_m: float = 0.2
    vel_noise_mps: float = 0.5
    init_vel_std_mps: float = 10.0
    gate_chi2: float = 13.8
    min_hits: int = 3
    max_age: int = 3
    max_gap_s: float = 1.0
    shape_alpha: float = 0.3
    min_speed_mps: float = 0.5

    def __post_init__(self) -> None:
        for name in ("accel_std_mps2", "pos_noise_m", "vel_noise_mps", "init_vel_std_mps",
                     "gate_chi2", "max_gap_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.min_hits < 1 or self.max_age < 0:
            raise ConfigError(f"need min_hits >= 1 and max_age >= 0, got {self.min_hits}, {self.max_age}")
        if not 0 < self.shape_alpha <= 1:
            raise ConfigError(f"shape_alpha must be in (0, 1], got {self.shape_alpha}")


@dataclass(frozen=True)
class Detection:
    """One detection in the sensor frame of its sweep: `center_m` (3,), `size_m` (3,) (l, w, h),
    `yaw_rad`, `velocity_mps` (2,) over the ground in sensor axes, or None when not measured."""

    center_m: np.ndarray
    size_m: np.ndarray
    yaw_rad: float
    velocity_mps: np.ndarray | None = None
    cls: str = ""
    score: float = 1.0

    @classmethod
    def from_box(cls, box: Box) -> "Detection":
        v = None if box.velocity is None else np.asarray(box.velocity, np.float64)[:2]
        return cls(np.asarray(box.center, np.float64), np.asarray(box.size, np.float64),
                   float(box.yaw), v, box.cls, box.score)

    @classmethod
    def from_object(cls, obj: MotionObject) -> "Detection":
        return cls(np.asarray(obj.center_m, np.float64), np.asarray(obj.size_m, np.float64),
                   float(obj.yaw_rad), np.asarray(obj.velocity_mps, np.float64)[:2])


@dataclass(frozen=True)
class Track:
    """A track in the sensor frame of the latest update (velocity over the ground, sensor axes).

    `detection_index`: which of this update's detections it was matched to, -1 when it coasted.
    `age`: updates since birth; `hits`: associated detections; `misses`: consecutive misses.
    """

    track_id: int
    center_m: np.ndarray
    size_m: np.ndarray
    yaw_rad: float
    velocity_mps: np.ndarray
    age: int
    hits: int
    misses: int
    confirmed: bool
    detection_index: int
    cls: str = ""

    @property
    def speed_mps(self) -> float:
        return float(np.hypot(*self.velocity_mps))

    def as_motion_object(self) -> MotionObject:
        return MotionObject(self.center_m, self.size_m, self.yaw_rad, self.velocity_mps,
                            track_id=self.track_id)


@dataclass
class _State:
    """One track's filter and smoothed shape, in the world frame."""

    track_id: int
    kf: KalmanFilter
    z_m: float
    size_m: np.ndarray
    yaw_rad: float
    cls: str
    age: int = 1
    hits: int = 1
    misses: int = 0
    confirmed: bool = False
    # (update index, detection index or -1, x_post (4,), P_post (4, 4), F, Q): for the smoother.
    history: list = field(default_factory=list)


class Tracker:
    """Multi-object tracker in the world frame; see the module docstring for the conventions.

    `update(t_ns, detections, world_from_sensor)` returns every live track (tentative and coasting
    ones included, filter on `confirmed` / `misses`) in the current sensor frame.
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(), *, keep_history: bool = False):
        self.config = config
        self._keep_history = keep_history
        self._tracks: list[_State] = []
        self._ended: list[_State] = []
        self._next_id = 0
        self._t_ns: int | None = None
        self._step = -1

    def reset(self) -> None:
        """End every track; the next update starts fresh (ids keep counting up)."""
        self._end(self._tracks)
        self._tracks = []
        self._t_ns = None

    def update(self, t_ns: int, detections: list[Detection], world_from_sensor: np.ndarray) -> list[Track]:
        world_from_sensor = np.asarray(world_from_sensor, dtype=np.float64)
        if world_from_sensor.shape != (4, 4):
            raise ConfigError(f"world_from_sensor must be 4x4, got {world_from_sensor.shape}")
        cfg = self.config
        self._step += 1
        dt = 0.0 if self._t_ns is None else (int(t_ns) - self._t_ns) * 1e-9
        if dt < 0 or dt > cfg.max_gap_s:
            self.reset()
            dt = 0.0
        self._t_ns = int(t_ns)

        F, Q = _transition(dt, cfg.accel_std_mps2)
        for tr in self._tracks:
            tr.kf.predict(F=F, Q=Q)
            tr.age += 1

        meas = [_to_world(d, world_from_sensor) for d in detections]
        det_of = dict(self._associate(meas))  # track index -> detection index

        for ti, di in det_of.items():
            self._correct(self._tracks[ti], meas[di])
        alive: list[tuple[_State, int]] = []  # (track, detection index or -1)
        for ti, tr in enumerate(self._tracks):
            di = det_of.get(ti, -1)
            if di < 0:
                tr.misses += 1
                if not tr.confirmed or tr.misses > cfg.max_age:
                    self._end([tr])
                    continue
            self._record(tr, di, F, Q)
            alive.append((tr, di))
        matched_dets = set(det_of.values())
        for di, m in enumerate(meas):
            if di not in matched_dets:
                tr = self._birth(m)
                self._record(tr, di, F, Q)
                alive.append((tr, di))
        self._tracks = [tr for tr, _ in alive]

        sensor_from_world = invert(world_from_sensor)
        return sorted((self._to_sensor(tr, di, sensor_from_world) for tr, di in alive),
                      key=lambda t: t.track_id)

    def update_objects(self, t_ns: int, objects: list[MotionObject],
                       world_from_sensor: np.ndarray) -> list[MotionObject]:
        """annotate's step: track one frame's objects (position + velocity measured) and return
        the confirmed tracks seen in this frame as `MotionObject`s with their `track_id`, smoothed
        centre, size, yaw and velocity, in the current sensor frame."""
        tracks = self.update(t_ns, [Detection.from_object(o) for o in objects], world_from_sensor)
        return [dataclasses.replace(t.as_motion_object(), num_cells=objects[t.detection_index].num_cells)
                for t in tracks if t.confirmed and t.detection_index >= 0]

    def _end(self, tracks: list[_State]) -> None:
        # Ended tracks are kept only for `track_boxes` (keep_history): a long annotate run
        # would otherwise hold every track it ever started.
        if self._keep_history:
            self._ended.extend(tracks)

    def _all_tracks(self) -> list[_State]:
        """Every track so far, ended ones included (internal states; used by `track_boxes`)."""
        return self._ended + self._tracks

    # -- internals -------------------------------------------------------------------------

    def _associate(self, meas: list["_Meas"]) -> list[tuple[int, int]]:
        """Hungarian matching on the gated squared Mahalanobis distance of the position."""
        if not self._tracks or not meas:
            return []
        x = np.stack([tr.kf.x[:2, 0] for tr in self._tracks])  # (T, 2)
        S = np.stack([tr.kf.P[:2, :2] for tr in self._tracks]) + np.eye(2) * self.config.pos_noise_m ** 2
        S_inv = np.linalg.inv(S)  # (T, 2, 2)
        z = np.stack([m.xy for m in meas])  # (D, 2)
        d = z[None, :, :] - x[:, None, :]  # (T, D, 2)
        cost = np.einsum("tdi,tij,tdj->td", d, S_inv, d)  # (T, D)
        cls_t = np.array([tr.cls for tr in self._tracks])[:, None]
        cls_d = np.array([m.cls for m in meas])[None, :]
        # An unknown class ("") matches anything; two known classes must agree.
        compatible = (cls_t == cls_d) | (cls_t == "") | (cls_d == "")
        cost = np.where((cost <= self.config.gate_chi2) & compatible, cost, _FAR)
        rows, cols = linear_sum_assignment(cost)
        return [(int(r), int(c)) for r, c in zip(rows, cols) if cost[r, c] < _FAR]

    def _correct(self, tr: _State, m: "_Meas") -> None:
        cfg = self.config
        if m.v is None:
            tr.kf.update(m.xy.reshape(2, 1), R=np.eye(2) * cfg.pos_noise_m ** 2, H=_H_POS)
        else:
            R = np.diag([cfg.pos_noise_m ** 2] * 2 + [cfg.vel_noise_mps ** 2] * 2)
            tr.kf.update(np.concatenate([m.xy, m.v]).reshape(4, 1), R=R, H=_H_POS_VEL)
        a = cfg.shape_alpha
        tr.z_m = (1 - a) * tr.z_m + a * m.z
        tr.size_m = (1 - a) * tr.size_m + a * m.size
        yaw = m.yaw
        if np.cos(yaw - tr.yaw_rad) < 0:  # a BEV box's heading is ambiguous by pi
            yaw += np.pi
        tr.yaw_rad = float(np.arctan2((1 - a) * np.sin(tr.yaw_rad) + a * np.sin(yaw),
                                      (1 - a) * np.cos(tr.yaw_rad) + a * np.cos(yaw)))
        tr.hits += 1
        tr.misses = 0
        if tr.cls == "":
            tr.cls = m.cls
        if tr.hits >= cfg.min_hits:
            tr.confirmed = True

    def _birth(self, m: "_Meas") -> _State:
        cfg = self.config
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.concatenate([m.xy, np.zeros(2) if m.v is None else m.v]).reshape(4, 1)
        v_std = cfg.init_vel_std_mps if m.v is None else cfg.vel_noise_mps
        kf.P = np.diag([cfg.pos_noise_m ** 2] * 2 + [v_std ** 2] * 2)
        tr = _State(self._next_id, kf, m.z, m.size.copy(), m.yaw, m.cls,
                    confirmed=cfg.min_hits <= 1)
        self._next_id += 1
        return tr

    def _record(self, tr: _State, det_index: int, F: np.ndarray, Q: np.ndarray) -> None:
        if self._keep_history:
            tr.history.append((self._step, det_index, tr.kf.x[:, 0].copy(), tr.kf.P.copy(), F, Q))

    def _to_sensor(self, tr: _State, det_index: int, sensor_from_world: np.ndarray) -> Track:
        cfg = self.config
        R = sensor_from_world[:3, :3]
        centre = sensor_from_world[:3, :3] @ np.array([*tr.kf.x[:2, 0], tr.z_m]) + sensor_from_world[:3, 3]
        v_world = np.array([tr.kf.x[2, 0], tr.kf.x[3, 0], 0.0])
        v = (R @ v_world)[:2]
        heading = R @ np.array([np.cos(tr.yaw_rad), np.sin(tr.yaw_rad), 0.0])
        yaw = float(np.arctan2(heading[1], heading[0]))
        if np.hypot(*v) > cfg.min_speed_mps and np.cos(yaw) * v[0] + np.sin(yaw) * v[1] < 0:
            yaw = float(np.arctan2(-heading[1], -heading[0]))
        return Track(tr.track_id, centre, tr.size_m.copy(), yaw, v, tr.age, tr.hits, tr.misses,
                     tr.confirmed, det_index, tr.cls)


@dataclass(frozen=True)
class _Meas:
    """A detection moved into the world frame."""

    xy: np.ndarray  # (2,)
    z: float
    v: np.ndarray | None  # (2,) or None
    size: np.ndarray  # (3,)
    yaw: float
    cls: str


def _to_world(d: Detection, world_from_sensor: np.ndarray) -> _Meas:
    values = [d.center_m, d.size_m, [d.yaw_rad]] + ([] if d.velocity_mps is None else [d.velocity_mps])
    if not all(np.all(np.isfinite(np.asarray(v, np.float64))) for v in values):
        raise DecodeError(f"detection has non-finite values: centre {d.center_m}, size {d.size_m}, "
                          f"yaw {d.yaw_rad}, velocity {d.velocity_mps}")
    R, t = world_from_sensor[:3, :3], world_from_sensor[:3, 3]
    p = R @ np.asarray(d.center_m, np.float64)[:3] + t
    # Velocities are over the ground already: only rotated, never shifted by the ego's motion.
    v = None if d.velocity_mps is None else (R @ np.array([d.velocity_mps[0], d.velocity_mps[1], 0.0]))[:2]
    heading = R @ np.array([np.cos(d.yaw_rad), np.sin(d.yaw_rad), 0.0])
    return _Meas(p[:2], float(p[2]), v, np.asarray(d.size_m, np.float64)[:3],
                 float(np.arctan2(heading[1], heading[0])), d.cls)


def _transition(dt: float, accel_std_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity F and white-noise-acceleration Q for state (x, y, vx, vy)."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    # order_by_dim=False keeps filterpy's block order (x, y, vx, vy), the state's order.
    Q = Q_discrete_white_noise(dim=2, dt=dt, var=accel_std_mps2 ** 2, block_size=2, order_by_dim=False)
    return F, Q


def track_boxes(
    frames: Iterable[tuple[int, np.ndarray, list[Box]]],
    config: TrackerConfig = TrackerConfig(),
    *,
    smooth: bool = True,
    max_velocity_std_mps: float = 0.5,
    keep_unknown: bool = False,
) -> list[list[Box]]:
    """Give a detector's boxes velocities: track them, then read each box's track state.

    `frames`: (t_ns, world_from_sensor 4x4, boxes in that sensor frame) in time order. Returns, per
    frame, boxes with `id` = the track id, `velocity` (vx, vy, 0) m/s over the ground in that
    frame's sensor axes, the centre's x, y from the track state, and z, size, class and score
    from the detection. The yaw is the detection's, turned by pi where it disagrees with the
    track's heading (a detector's heading flips would otherwise read as huge yaw rates).
    This is offline labelling, so by default the track states are Rauch-Tung-Striebel smoothed
    (forward filter + backward pass): a track's first frames get velocities as good as its middle
    ones instead of a two-frame difference.
    A box's velocity is unknown when its track never gets confirmed or when the (smoothed)
    velocity std exceeds `max_velocity_std_mps` on either axis (short tracks): such boxes are
    dropped, or kept with `velocity=None` when `keep_unknown`, so that a caller can ignore their
    cells rather than call them static.
    """
    tracker = Tracker(config, keep_history=True)
    poses, inputs = [], []
    for t_ns, world_from_sensor, boxes in frames:
        tracker.update(t_ns, [Detection.from_box(b) for b in boxes], world_from_sensor)
        poses.append(np.asarray(world_from_sensor, np.float64))
        inputs.append(list(boxes))

    out: list[dict[int, Box]] = [{} for _ in inputs]  # per frame: detection index -> output box
    smoother = KalmanFilter(dim_x=4, dim_z=2)
    for tr in tracker._all_tracks():
        steps, dets, xs, Ps, Fs, Qs = zip(*tr.history)
        x, P = np.stack(xs), np.stack(Ps)  # (n, 4) world (x, y, vx, vy), (n, 4, 4)
        if smooth and len(x) > 1:
            x, P = smoother.rts_smoother(x, P, Fs=list(Fs), Qs=list(Qs))[:2]
        known = tr.confirmed & (np.sqrt(np.maximum(P[:, 2, 2], P[:, 3, 3])) <= max_velocity_std_mps)
        heading = None
        for k, (step, di) in enumerate(zip(steps, dets)):
            if di < 0 or not (known[k] or keep_unknown):
                continue
            box = inputs[step][di]
            world_from_sensor = poses[step]
            sensor_from_world = invert(world_from_sensor)
            R = sensor_from_world[:3, :3]
            yaw_w = float(box.yaw) + _yaw_of_rotation(world_from_sensor)
            speed = float(np.hypot(x[k, 2], x[k, 3]))
            if speed > config.min_speed_mps:
                heading = float(np.arctan2(x[k, 3], x[k, 2]))
            if heading is not None and np.cos(yaw_w - heading) < 0:
                yaw_w += np.pi
            if speed <= config.min_speed_mps:
                heading = yaw_w  # standing still: keep the previous box's heading
            yaw = float(np.angle(np.exp(1j * (yaw_w - _yaw_of_rotation(world_from_sensor)))))
            if not known[k]:
                out[step][di] = _replace_box(box, tr.track_id, np.asarray(box.center, np.float64), yaw, None)
                continue
            centre_w = world_from_sensor[:3, :3] @ np.asarray(box.center, np.float64) + world_from_sensor[:3, 3]
            centre_w[:2] = x[k, :2]
            v = R @ np.array([x[k, 2], x[k, 3], 0.0])
            v[2] = 0.0  # vertical velocity is not estimated (DESIGN.md §1)
            out[step][di] = _replace_box(box, tr.track_id, R @ centre_w + sensor_from_world[:3, 3], yaw, v)
    return [[frame[di] for di in sorted(frame)] for frame in out]


def _yaw_of_rotation(pose: np.ndarray) -> float:
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def _replace_box(box: Box, track_id: int, centre: np.ndarray, yaw: float, velocity: np.ndarray | None) -> Box:
    return Box(id=track_id, cls=box.cls, center=centre, size=np.asarray(box.size, np.float64),
               yaw=yaw, velocity=velocity, score=box.score)
