"""Kinematics shared by the ego and the movers: smooth paths and speed profiles along them.

A `Path` is a polyline with circular fillets at its corners, sampled densely with exact arc
length, heading and curvature. Agents follow their path: an agent's speed is integrated along
arc length under acceleration limits, a time-varying target speed and a curvature limit
(lateral acceleration), so a car brakes into a turn and stops before the end of its path. This
is the kinematic bicycle model with the steering set by the path: yaw rate = curvature * speed.

Convention: time is float seconds relative to the log start inside this module; x, y in m in
the world (map) frame; heading in rad about z, unwrapped along the path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Path", "path_from_corners", "SpeedPlan", "Trajectories", "integrate"]


@dataclass(frozen=True)
class Path:
    s_m: np.ndarray  # (K,) arc length, increasing
    xy_m: np.ndarray  # (K, 2)
    heading_rad: np.ndarray  # (K,) unwrapped
    curvature_per_m: np.ndarray  # (K,) signed, left positive

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])


def path_from_corners(corners: np.ndarray, radius_m: float | np.ndarray,
                      step_m: float = 0.25) -> Path:
    """Polyline through `corners` (K, 2) with a fillet of `radius_m` at each interior corner.

    A fillet is shrunk where the neighbouring segments are too short to hold it.
    """
    p = np.asarray(corners, np.float64)
    k = len(p)
    radii = np.broadcast_to(np.asarray(radius_m, np.float64), (k,))
    seg = np.diff(p, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = np.concatenate([[True], seg_len > 1e-6])
    p, radii = p[keep], radii[keep]
    seg = np.diff(p, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    heads = np.arctan2(seg[:, 1], seg[:, 0])
    pieces_xy, pieces_h, pieces_k, pieces_s = [], [], [], []
    s0 = 0.0
    start = p[0]
    h_in = heads[0]
    for i in range(1, len(p)):
        last = i == len(p) - 1
        if not last:
            turn = float(np.angle(np.exp(1j * (heads[i] - heads[i - 1]))))
            tan_half = np.tan(abs(turn) / 2)
            a = min(radii[i] * tan_half, 0.45 * seg_len[i - 1], 0.45 * seg_len[i])
        else:
            turn, a = 0.0, 0.0
        u = np.array([np.cos(heads[i - 1]), np.sin(heads[i - 1])])
        t_in = p[i] - a * u
        length = float(np.linalg.norm(t_in - start))
        n = max(int(np.ceil(length / step_m)), 1)
        f = np.arange(n) / n if not last else np.linspace(0, 1, n + 1)
        pieces_xy.append(start + np.outer(f * length, u))
        pieces_h.append(np.full(len(f), h_in))
        pieces_k.append(np.zeros(len(f)))
        pieces_s.append(s0 + f * length)
        s0 += length
        if last or abs(turn) < 1e-6 or a < 1e-9:
            start = t_in
            if not last:
                h_in = h_in + turn
            continue
        radius = a / np.tan(abs(turn) / 2)
        sgn = np.sign(turn)
        center = t_in + sgn * radius * np.array([-np.sin(h_in), np.cos(h_in)])
        arc = radius * abs(turn)
        n = max(int(np.ceil(arc / step_m)), 2)
        f = np.arange(n) / n
        h = h_in + f * turn
        pieces_xy.append(center + sgn * radius * np.stack([np.sin(h), -np.cos(h)], axis=1))
        pieces_h.append(h)
        pieces_k.append(np.full(n, sgn / radius))
        pieces_s.append(s0 + f * arc)
        s0 += arc
        h_in = h_in + turn
        start = center + sgn * radius * np.array([np.sin(h_in), -np.cos(h_in)])
    return Path(np.concatenate(pieces_s), np.concatenate(pieces_xy), np.concatenate(pieces_h),
                np.concatenate(pieces_k))


@dataclass(frozen=True)
class SpeedPlan:
    """Target speed over time: `targets_mps[i]` holds from `times_s[i]` on (times increasing)."""

    times_s: tuple[float, ...]
    targets_mps: tuple[float, ...]
    initial_mps: float
    accel_mps2: float
    decel_mps2: float
    lateral_accel_mps2: float = 2.5
    s0_m: float = 0.0  # where on its path the agent starts


@dataclass(frozen=True)
class Trajectories:
    """States of A agents on a regular time grid `t0_s + k * dt_s`, each (A, K)."""

    t0_s: float
    dt_s: float
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_rps: np.ndarray

    def at(self, t_s: np.ndarray) -> dict[str, np.ndarray]:
        """States at times `t_s` (T,) by linear interpolation: each (A, T).

        Keys: x, y, yaw, vx, vy, yaw_rate (m, rad, m/s, rad/s; world frame).
        """
        f = (np.asarray(t_s, np.float64) - self.t0_s) / self.dt_s
        last = self.x_m.shape[1] - 1
        i = np.clip(np.floor(f).astype(np.int64), 0, last - 1)
        w = np.clip(f - i, 0.0, 1.0)

        def lerp(a: np.ndarray) -> np.ndarray:
            return a[:, i] * (1 - w) + a[:, i + 1] * w

        yaw, v = lerp(self.heading_rad), lerp(self.speed_mps)
        return {"x": lerp(self.x_m), "y": lerp(self.y_m), "yaw": yaw,
                "vx": v * np.cos(yaw), "vy": v * np.sin(yaw), "yaw_rate": lerp(self.yaw_rate_rps)}


def _speed_limits(paths: list[Path], plans: list[SpeedPlan], ds: float, n: int) -> np.ndarray:
    """(A, n) speed limit on an s grid of step ds: curvature limit, braking ahead, stop at end."""
    s = np.arange(n) * ds
    lim = np.empty((len(paths), n))
    for i, (path, plan) in enumerate(zip(paths, plans)):
        kappa = np.abs(np.interp(s, path.s_m, path.curvature_per_m))
        # The curvature limit holds over the whole fillet: use the max over +-1 grid step.
        kappa = np.maximum(kappa, np.maximum(np.roll(kappa, 1), np.roll(kappa, -1)))
        lim[i] = np.sqrt(plan.lateral_accel_mps2 / np.maximum(kappa, 1e-6))
        lim[i, s >= path.length_m - 1.0] = 0.0
    two_a_ds = 2 * ds * np.array([pl.decel_mps2 for pl in plans])
    for j in range(n - 2, -1, -1):  # backward pass over the s grid: brake in time
        lim[:, j] = np.minimum(lim[:, j], np.sqrt(lim[:, j + 1] ** 2 + two_a_ds))
    return lim


def integrate(paths: list[Path], plans: list[SpeedPlan], t_start_s: float, t_end_s: float,
              dt_s: float = 0.01, ds_m: float = 0.5) -> Trajectories:
    """Drive every agent along its path over [t_start_s, t_end_s]; vectorised over agents."""
    a = len(paths)
    k = int(np.ceil((t_end_s - t_start_s) / dt_s)) + 1
    times = t_start_s + np.arange(k) * dt_s
    if a == 0:
        z = np.zeros((0, k))
        return Trajectories(t_start_s, dt_s, z, z, z, z, z)
    n = int(max(p.length_m for p in paths) / ds_m) + 2
    limits = _speed_limits(paths, plans, ds_m, n)
    targets = np.empty((a, k))
    for i, pl in enumerate(plans):
        idx = np.searchsorted(np.asarray(pl.times_s), times, side="right") - 1
        vals = np.asarray((pl.initial_mps,) + tuple(pl.targets_mps))
        targets[i] = vals[idx + 1]
    acc = np.array([pl.accel_mps2 for pl in plans]) * dt_s
    dec = np.array([pl.decel_mps2 for pl in plans]) * dt_s
    s = np.array([pl.s0_m for pl in plans], np.float64)
    v = np.minimum(np.array([pl.initial_mps for pl in plans]),
                   limits[np.arange(a), np.minimum((s / ds_m).astype(int), n - 1)])
    s_hist, v_hist = np.empty((a, k)), np.empty((a, k))
    rows = np.arange(a)
    for j in range(k):  # time loop, vectorised over agents
        s_hist[:, j], v_hist[:, j] = s, v
        j0 = np.minimum((s / ds_m).astype(int), n - 2)
        lim = np.minimum(limits[rows, j0], limits[rows, j0 + 1])  # the next cell too: brake early
        goal = np.minimum(targets[:, j], lim)
        v_new = np.maximum(v + np.clip(goal - v, -dec, acc), 0.0)
        s = s + 0.5 * (v + v_new) * dt_s  # trapezoid: consistent with interpolating v linearly
        v = v_new
    xs, ys, hs, ks = (np.empty((a, k)) for _ in range(4))
    for i, p in enumerate(paths):
        sq = np.minimum(s_hist[i], p.length_m)
        xs[i] = np.interp(sq, p.s_m, p.xy_m[:, 0])
        ys[i] = np.interp(sq, p.s_m, p.xy_m[:, 1])
        hs[i] = np.interp(sq, p.s_m, p.heading_rad)
        ks[i] = np.interp(sq, p.s_m, p.curvature_per_m)
    return Trajectories(t_start_s, dt_s, xs, ys, hs, v_hist, ks * v_hist)
