"""`PoseTrack`: time-sorted rigid poses with vectorised interpolation.

Convention: a track holds `parent_from_child` poses at int64 ns times. Interpolation is linear in
translation and SLERP in rotation (shortest arc). Quaternions are xyzw (scipy/ROS order).
Queries within `tolerance_ns` outside the covered span are extrapolated from the end segment
(linearly, SLERP with the fraction beyond [0, 1]); beyond that they raise `ExtrapolationError`.
"""

from __future__ import annotations

import bisect
import math
import warnings

import numpy as np

from workbench.errors import ExtrapolationError, PoseError

__all__ = [
    "DEFAULT_TOLERANCE_NS",
    "PoseTrack",
    "interpolate",
    "matrices_from_quat",
    "matrix_from_quat",
    "normalise_quat",
    "normalise_quats",
    "pose_at",
    "quat_from_matrices",
    "slerp",
]

DEFAULT_TOLERANCE_NS = 50_000_000  # 50 ms: half a sweep at 10 Hz


def matrices_from_quat(quat_xyzw: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(M, 4) xyzw unit quaternions + (M, 3) translations -> (M, 4, 4) float64 transforms."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.zeros(x.shape + (4, 4))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def matrix_from_quat(q_xyzw, translation) -> np.ndarray:
    """One xyzw unit quaternion + translation -> (4, 4) float64: `matrices_from_quat` for a
    single pose in scalar arithmetic (a few microseconds instead of a dozen numpy calls)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    tx, ty, tz = (float(v) for v in translation)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), tx],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), ty],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), tz],
        [0.0, 0.0, 0.0, 1.0]])


def quat_from_matrices(poses: np.ndarray, *, what: str = "pose") -> np.ndarray:
    """(M, 4, 4) -> (M, 4) xyzw; raises `PoseError` on a non-orthonormal rotation."""
    from scipy.spatial.transform import Rotation

    rot = np.asarray(poses, dtype=np.float64)[..., :3, :3]
    err = np.abs(rot @ np.swapaxes(rot, -1, -2) - np.eye(3)).max(axis=(-1, -2))
    det = np.linalg.det(rot)
    bad = ~(np.isfinite(err) & (err <= 1e-3) & (np.abs(det - 1.0) <= 1e-3))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PoseError(f"{what} #{i} is not a rotation: |R R^T - I|max={err[i]:.3g}, "
                        f"det={det[i]:.6g} (expected an orthonormal matrix with det +1)")
    return Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat().reshape(rot.shape[:-2] + (4,))


def normalise_quats(quat_xyzw: np.ndarray, *, what: str = "pose") -> np.ndarray:
    """(M, 4) -> unit quaternions; raises `PoseError` when one is far from unit or non-finite."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1)
    bad = ~(np.isfinite(norm) & (np.abs(norm - 1.0) <= 1e-2))
    if np.any(bad):
        i = int(np.flatnonzero(np.atleast_1d(bad))[0])
        raise PoseError(f"{what} #{i}: quaternion {np.atleast_2d(q)[i].tolist()} is not unit "
                        f"length (|q|={np.atleast_1d(norm)[i]:.6g}); expected |q|=1")
    return q / norm[..., None]


def normalise_quat(q_xyzw, *, what: str = "pose") -> tuple[float, float, float, float]:
    """`normalise_quats` for one quaternion, in scalar arithmetic (same checks, same error)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not (math.isfinite(norm) and abs(norm - 1.0) <= 1e-2):
        raise PoseError(f"{what} #0: quaternion {[x, y, z, w]} is not unit length "
                        f"(|q|={norm:.6g}); expected |q|=1")
    return x / norm, y / norm, z / norm, w / norm


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Shortest-arc SLERP of (K, 4) unit quaternions at fractions alpha (K,); alpha may be
    outside [0, 1] (extrapolation)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where((dot < 0)[..., None], -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    small = sin_t < 1e-9  # nearly equal rotations: the lerp limit is exact to first order
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def interpolate(
    t_ns: np.ndarray, quat_xyzw: np.ndarray, translation: np.ndarray, query_ns,
    *, tolerance_ns: int = DEFAULT_TOLERANCE_NS, what: str = "pose",
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate sorted, unique samples at `query_ns` (scalar or (K,) int64).

    Returns (quat (K, 4), translation (K, 3)). Raises `ExtrapolationError` naming the requested
    time, the covered span and the gap when a query is beyond `tolerance_ns` of the span.
    """
    q_ns = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
    m = t_ns.shape[0]
    if m == 0:
        raise PoseError(f"{what}: no samples to interpolate")
    first, last = int(t_ns[0]), int(t_ns[-1])
    lo, hi = int(q_ns.min()), int(q_ns.max())
    if lo < first - tolerance_ns or hi > last + tolerance_ns:
        bad = lo if lo < first - tolerance_ns else hi
        gap = first - bad if bad < first else bad - last
        raise ExtrapolationError(
            f"{what}: pose requested at t={bad} ns, outside the covered span [{first}, {last}] ns "
            f"by {gap / 1e6:.3f} ms (extrapolation tolerance {tolerance_ns / 1e6:.3f} ms)")
    if m == 1:
        return (np.repeat(quat_xyzw[:1], q_ns.size, axis=0),
                np.repeat(translation[:1], q_ns.size, axis=0))
    i = np.clip(np.searchsorted(t_ns, q_ns, side="right") - 1, 0, m - 2)
    t0 = t_ns[i]
    alpha = (q_ns - t0).astype(np.float64) / (t_ns[i + 1] - t0).astype(np.float64)  # (K,)
    trans = translation[i] + alpha[:, None] * (translation[i + 1] - translation[i])
    return slerp(quat_xyzw[i], quat_xyzw[i + 1], alpha), trans


def pose_at(t_ns: np.ndarray, quat_xyzw: np.ndarray, translation: np.ndarray, query_ns: int,
            *, tolerance_ns: int = DEFAULT_TOLERANCE_NS, what: str = "pose") -> np.ndarray:
    """`interpolate` at one time, as a (4, 4) pose: the same rule and errors, in scalar
    arithmetic, for the one lookup per sweep of a streaming reader."""
    m = t_ns.shape[0]
    if m == 0:
        raise PoseError(f"{what}: no samples to interpolate")
    first, last, q_ns = int(t_ns[0]), int(t_ns[m - 1]), int(query_ns)
    if q_ns < first - tolerance_ns or q_ns > last + tolerance_ns:
        gap = first - q_ns if q_ns < first else q_ns - last
        raise ExtrapolationError(
            f"{what}: pose requested at t={q_ns} ns, outside the covered span [{first}, {last}] "
            f"ns by {gap / 1e6:.3f} ms (extrapolation tolerance {tolerance_ns / 1e6:.3f} ms)")
    if m == 1:
        return matrix_from_quat(quat_xyzw[0], translation[0])
    # bisect, not np.searchsorted: that one releases the GIL, and taking it back can wait on
    # the read-ahead thread for longer than the whole lookup takes.
    i = min(max(bisect.bisect_right(t_ns, q_ns) - 1, 0), m - 2)
    t0, t1 = int(t_ns[i]), int(t_ns[i + 1])
    alpha = (q_ns - t0) / (t1 - t0)
    a, b = quat_xyzw[i].tolist(), quat_xyzw[i + 1].tolist()
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if dot < 0:  # shortest arc, as `slerp`
        b, dot = [-v for v in b], -dot
    theta = math.acos(min(dot, 1.0))
    sin_t = math.sin(theta)
    if sin_t < 1e-9:
        w0, w1 = 1.0 - alpha, alpha
    else:
        w0, w1 = math.sin((1.0 - alpha) * theta) / sin_t, math.sin(alpha * theta) / sin_t
    q = [w0 * u + w1 * v for u, v in zip(a, b)]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    p0, p1 = translation[i].tolist(), translation[i + 1].tolist()
    return matrix_from_quat([v / norm for v in q],
                            [u + alpha * (v - u) for u, v in zip(p0, p1)])


class PoseTrack:
    """Time-sorted `parent_from_child` poses: `t_ns` (M,) int64, `poses` (M, 4, 4) float64.

    Construction sorts by time, drops duplicate timestamps (keeping the last sample given) and
    warns when it had to do either; a non-orthonormal rotation raises `PoseError`.
    """

    def __init__(self, t_ns, poses, *, tolerance_ns: int = DEFAULT_TOLERANCE_NS,
                 name: str = "pose track") -> None:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise PoseError(f"{name}: poses must be (M, 4, 4); got {poses.shape}")
        quat = quat_from_matrices(poses, what=name)
        self._init(t_ns, quat, poses[:, :3, 3], tolerance_ns, name)

    @classmethod
    def from_quat(cls, t_ns, quat_xyzw, translation, *,
                  tolerance_ns: int = DEFAULT_TOLERANCE_NS, name: str = "pose track") -> "PoseTrack":
        """From (M,) times, (M, 4) xyzw quaternions and (M, 3) translations."""
        self = cls.__new__(cls)
        quat = normalise_quats(np.asarray(quat_xyzw, dtype=np.float64).reshape(-1, 4), what=name)
        self._init(t_ns, quat, np.asarray(translation, dtype=np.float64).reshape(-1, 3),
                   tolerance_ns, name)
        return self

    def _init(self, t_ns, quat, trans, tolerance_ns, name) -> None:
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if not (t.shape[0] == quat.shape[0] == trans.shape[0]):
            raise PoseError(f"{name}: {t.shape[0]} times for {quat.shape[0]} poses")
        if not np.all(np.isfinite(trans)):
            raise PoseError(f"{name}: non-finite translation")
        if t.size > 1 and not np.all(np.diff(t) > 0):
            order = np.argsort(t, kind="stable")
            t, quat, trans = t[order], quat[order], trans[order]
            # keep the last sample of each run of equal times
            keep = np.append(t[1:] != t[:-1], True)
            warnings.warn(f"{name}: timestamps not strictly increasing; sorted and dropped "
                          f"{int((~keep).sum())} duplicate(s)", stacklevel=3)
            t, quat, trans = t[keep], quat[keep], trans[keep]
        self.t_ns = t
        self.quat_xyzw = quat
        self.translation = trans
        self.tolerance_ns = int(tolerance_ns)
        self.name = name

    def __len__(self) -> int:
        return self.t_ns.shape[0]

    @property
    def poses(self) -> np.ndarray:
        """(M, 4, 4) float64."""
        return matrices_from_quat(self.quat_xyzw, self.translation)

    @property
    def span_ns(self) -> tuple[int, int]:
        return int(self.t_ns[0]), int(self.t_ns[-1])

    def at(self, t_ns) -> np.ndarray:
        """Pose (4, 4) at a scalar time, or (K, 4, 4) at a (K,) array of times."""
        if np.ndim(t_ns) == 0:
            return pose_at(self.t_ns, self.quat_xyzw, self.translation, t_ns,
                           tolerance_ns=self.tolerance_ns, what=self.name)
        quat, trans = interpolate(self.t_ns, self.quat_xyzw, self.translation, t_ns,
                                  tolerance_ns=self.tolerance_ns, what=self.name)
        out = matrices_from_quat(quat, trans)
        return out[0] if np.ndim(t_ns) == 0 else out
