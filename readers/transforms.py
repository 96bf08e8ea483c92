"""Rigid transforms as 4x4 float64 matrices (`a_from_b`), pure numpy/scipy.

Convention: quaternions are xyzw everywhere (scipy's and ROS's order). A pose is
`world_from_sensor`, so `world_xyz = (pose @ [sensor_xyz, 1])[:3]`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from workbench.errors import PoseError

__all__ = [
    "from_quat_xyzw",
    "to_quat_xyzw",
    "from_rt",
    "from_xyz_yaw",
    "invert",
    "transform_points",
    "validate_rotation",
    "yaw_of",
]


def validate_rotation(rotation: np.ndarray, *, tol: float = 1e-3, what: str = "rotation") -> None:
    """Raise `PoseError` unless `rotation` (3, 3) is orthonormal with determinant +1."""
    err = np.abs(rotation @ rotation.T - np.eye(3)).max()
    det = np.linalg.det(rotation)
    if not np.isfinite(err) or err > tol or abs(det - 1.0) > tol:
        raise PoseError(f"{what} is not a rotation: |R R^T - I|max={err:.3g}, det={det:.6g}")


def from_quat_xyzw(q_xyzw, t_xyz, *, what: str = "transform") -> np.ndarray:
    """4x4 float64 from a quaternion (xyzw) and a translation; the quaternion must be ~unit."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    t = np.asarray(t_xyz, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or not np.all(np.isfinite(t)):
        raise PoseError(f"{what} has non-finite values: q={q.tolist()}, t={t.tolist()}")
    if abs(norm - 1.0) > 1e-2:
        raise PoseError(f"{what} quaternion is not unit length: |q|={norm:.6g}")
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat(q).as_matrix()  # scipy takes xyzw
    out[:3, 3] = t
    return out


def to_quat_xyzw(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q_xyzw, t_xyz) of a 4x4 transform."""
    return Rotation.from_matrix(pose[:3, :3]).as_quat(), pose[:3, 3].copy()


def from_rt(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def from_xyz_yaw(x: float, y: float, z: float, yaw_rad: float) -> np.ndarray:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    out[:3, 3] = (x, y, z)
    return out


def yaw_of(pose: np.ndarray) -> float:
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


def invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (`b_from_a` from `a_from_b`)."""
    out = np.eye(4)
    rt = pose[:3, :3].T
    out[:3, :3] = rt
    out[:3, 3] = -rt @ pose[:3, 3]
    return out


def transform_points(a_from_b: np.ndarray, xyz_b: np.ndarray) -> np.ndarray:
    """(N, 3) points in frame b -> frame a, in the dtype of `xyz_b`.

    Written out column by column rather than as `xyz_b @ r.T + t`: the (N, 3) @ (3, 3) matmul
    goes to the BLAS threads, which spin when the cores are busy (130k float32 points on 2
    cores beside two busy processes: 23 ms against 1.5 ms; idle, 1.1 against 1.4 ms)."""
    xyz_b = np.asarray(xyz_b)
    r = a_from_b[:3, :3].astype(xyz_b.dtype, copy=False)
    t = a_from_b[:3, 3].astype(xyz_b.dtype, copy=False)
    out = np.empty(xyz_b.shape[:-1] + (3,), xyz_b.dtype)
    for i in range(3):
        np.multiply(xyz_b[..., 0], r[i, 0], out=out[..., i])
        out[..., i] += xyz_b[..., 1] * r[i, 1]
        out[..., i] += xyz_b[..., 2] * r[i, 2]
        out[..., i] += t[i]
    return out
