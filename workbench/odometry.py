"""Ego motion from the scans: each sweep registered to the previous one (no torch, no MCAP).

Real fleets' poses are late, biased or missing. On the KITTI sample the logged poses say the car
moves 0.86 m a frame while the scans say 0.68-0.74 m: compensated with the logged poses, the
static world seems to drive forward at ~1.4 m/s, and the network publishes it as moving. This
stage sits between the readers and every method (DESIGN.md section 6): it replaces each sweep's
`world_from_sensor` by one whose motion since the previous sweep is the scans' own.

Modes (`PoseMode`):
- `logged`: the log's poses, untouched.
- `refine` (default): the relative motion `curr_from_prev` of the logged poses is the initial
  guess of a registration of the sweep to the previous one; the registered motion replaces it.
- `lidar`: LiDAR-only odometry, for logs without any pose source: the initial guess is the
  previous registered motion (constant velocity), the first sweep sits at the world origin.

The refined poses are chained from the log's pose at the first sweep of each segment
(`EgoMotion.reset`), so they stay close to the logged trajectory; only the motion between
sweeps changes. The model's warp, the tracker's world frame and the published velocities all
read the chained pose.

Registration: GICP of `small_gicp` (Koide et al.; plane-to-plane, so the road's rings, which move
with the sensor, constrain only height, roll and pitch; point-to-point ICP pulls the Argoverse 2
pair's 0.066 m ego motion back to 0.007 m). Each sweep is cropped to `min_range_m`..`max_range_m`
around the sensor, thinned to at most `max_points` by a stride, voxel-downsampled at `voxel_m`
and given its covariances once; the previous sweep's preprocessed cloud and KD-tree are kept.

Convention: `curr_from_prev` maps points of the previous sensor frame into the current one
(`workbench.grid.curr_from_prev`), 4x4 float64, metres.

A registration that cannot be trusted falls back to the initial guess, with a counted warning:
too few points after downsampling, no convergence, too few inliers, a result that jumps more
than `max_jump_m` / `max_jump_deg` from the guess, or a degenerate geometry (a corridor: the
smallest eigenvalue of the translational block of GICP's Hessian is below
`min_degeneracy_ratio` of the largest).
"""

from __future__ import annotations

import dataclasses
import enum
import warnings
from dataclasses import dataclass, field

import numpy as np

from workbench.errors import ConfigError

__all__ = ["EgoMotion", "EgoMotionConfig", "PoseHealth", "PoseMode"]


class PoseMode(str, enum.Enum):
    LOGGED = "logged"
    REFINE = "refine"
    LIDAR = "lidar"


@dataclass(frozen=True)
class EgoMotionConfig:
    mode: PoseMode = PoseMode.REFINE
    voxel_m: float = 1.0
    min_range_m: float = 3.0  # the ego's own body and the returns closest to it
    max_range_m: float = 50.0
    max_points: int = 60_000  # thinned by a stride before the voxel grid
    max_correspondence_m: float = 1.0
    max_iterations: int = 20
    min_points: int = 200  # voxels of either cloud below this: not registered
    min_inlier_fraction: float = 0.3
    max_jump_m: float = 1.5  # between the guess and the result, per sweep
    max_jump_deg: float = 5.0
    min_degeneracy_ratio: float = 0.01  # a street gives ~0.05, an endless corridor ~0.0025
    health_warn_mps: float = 0.5  # the median disagreement above which the log's poses are suspect
    threads: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.mode, PoseMode):
            object.__setattr__(self, "mode", PoseMode(self.mode))
        for name in ("voxel_m", "max_range_m", "max_correspondence_m", "max_jump_m",
                     "max_jump_deg", "health_warn_mps"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ConfigError(f"need 0 <= min_range_m < max_range_m, got {self.min_range_m} and "
                              f"{self.max_range_m}")


@dataclass
class PoseHealth:
    """How far the log's poses are from the scans' (over the registered pairs).

    `disagreement_mps`: per registered pair, |logged - registered| translation over the pair's
    time step, m/s. `fallbacks`: pairs whose registration was not trusted, by reason."""

    mode: str = PoseMode.REFINE.value
    registered: int = 0
    disagreement_mps: list[float] = field(default_factory=list)
    fallbacks: dict[str, int] = field(default_factory=dict)
    warn_mps: float = 0.5

    @property
    def median_disagreement_mps(self) -> float | None:
        d = self.disagreement_mps
        return float(np.median(d)) if d else None

    @property
    def suspect(self) -> bool:
        m = self.median_disagreement_mps
        return m is not None and m > self.warn_mps

    def describe(self) -> str:
        m = self.median_disagreement_mps
        parts = [f"ego motion {self.mode}"]
        if m is not None:
            n = len(self.disagreement_mps)
            parts.append(f"logged vs scans median {m:.2f} m/s over {n} pair{'s' if n != 1 else ''}"
                         + (" (the log's poses disagree with its scans)" if self.suspect else ""))
        if self.fallbacks:
            parts.append("fell back to the " + ("logged pose" if self.mode != "lidar" else
                                                "constant-velocity guess")
                         + ": " + ", ".join(f"{k} {v}" for k, v in sorted(self.fallbacks.items())))
        return "; ".join(parts)

    def to_dict(self) -> dict:
        m = self.median_disagreement_mps
        return {"mode": self.mode, "registered": self.registered,
                "median_disagreement_mps": None if m is None else round(m, 4),
                "warn_mps": self.warn_mps, "suspect": self.suspect,
                "fallbacks": dict(self.fallbacks)}


class _Cloud:
    """One sweep's preprocessed cloud for registration (small_gicp PointCloud + KdTree)."""

    def __init__(self, xyz: np.ndarray, config: EgoMotionConfig) -> None:
        import small_gicp

        xyz = np.asarray(xyz)[:, :3]
        r2 = np.einsum("ij,ij->i", xyz[:, :2], xyz[:, :2])
        keep = (r2 >= config.min_range_m ** 2) & (r2 <= config.max_range_m ** 2)
        pts = xyz[keep]
        if len(pts) > config.max_points:
            pts = pts[:: -(-len(pts) // config.max_points)]
        self.cloud, self.tree = small_gicp.preprocess_points(
            np.ascontiguousarray(pts, np.float64), downsampling_resolution=config.voxel_m,
            num_neighbors=10, num_threads=config.threads)
        self.size = self.cloud.size()


class EgoMotion:
    """Feed sweeps in log order; `step` returns each with its refined `world_from_sensor`.

    `step(sweep)` -> the same `readers.Sweep` with the pose replaced (a copy; points shared), or
    the sweep unchanged in `logged` mode. A sweep with `world_from_sensor` None in `refine` mode
    passes through (the stream resets on it). `reset()` starts a new segment (after a gap)."""

    def __init__(self, config: EgoMotionConfig = EgoMotionConfig(), *,
                 max_gap_ns: int = 300_000_000) -> None:
        self.config = config
        self.max_gap_ns = int(max_gap_ns)
        self.health = PoseHealth(mode=config.mode.value, warn_mps=config.health_warn_mps)
        self._warned: set[str] = set()
        self.reset()

    def reset(self) -> None:
        self._prev: _Cloud | None = None
        self._prev_logged: np.ndarray | None = None
        self._prev_pose: np.ndarray | None = None
        self._prev_t: int | None = None
        self._last_motion: np.ndarray | None = None  # curr_from_prev of the last pair

    def step(self, sweep):
        mode = self.config.mode
        if mode is PoseMode.LOGGED:
            return sweep
        logged = sweep.world_from_sensor if mode is PoseMode.REFINE else None
        if mode is PoseMode.REFINE and logged is None:
            self.reset()
            return sweep
        t = int(sweep.t_ns)
        if self._prev_t is not None and not (0 < t - self._prev_t <= self.max_gap_ns):
            self.reset()
        cloud = _Cloud(sweep.xyz, self.config)
        if self._prev is None:  # a segment starts at the log's pose (lidar: the origin)
            pose = logged if logged is not None else np.eye(4)
        else:
            guess = self._guess(logged)
            motion = self._register(cloud, guess, t - self._prev_t, logged is not None)
            self._last_motion = motion
            pose = self._prev_pose @ np.linalg.inv(motion)
        self._prev, self._prev_logged, self._prev_pose, self._prev_t = cloud, logged, pose, t
        return dataclasses.replace(sweep, world_from_sensor=pose)

    # ---- internals ----------------------------------------------------------------------------
    def _guess(self, logged: np.ndarray | None) -> np.ndarray:
        if logged is not None and self._prev_logged is not None:
            return np.linalg.inv(logged) @ self._prev_logged
        if self._last_motion is not None:
            return self._last_motion  # constant velocity
        return np.eye(4)

    def _register(self, cloud: _Cloud, guess: np.ndarray, dt_ns: int, has_log: bool) -> np.ndarray:
        import small_gicp

        c = self.config
        if min(cloud.size, self._prev.size) < c.min_points:
            return self._fallback("too_few_points", guess)
        res = small_gicp.align(cloud.cloud, self._prev.cloud, cloud.tree, guess,
                               registration_type="GICP",
                               max_correspondence_distance=c.max_correspondence_m,
                               num_threads=c.threads, max_iterations=c.max_iterations)
        motion = np.asarray(res.T_target_source)
        if not res.converged:
            return self._fallback("not_converged", guess)
        if res.num_inliers < c.min_inlier_fraction * self._prev.size:
            return self._fallback("too_few_inliers", guess)
        delta = np.linalg.inv(guess) @ motion
        jump_deg = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
        if np.linalg.norm(delta[:3, 3]) > c.max_jump_m or jump_deg > c.max_jump_deg:
            return self._fallback("jump", guess)
        h = np.asarray(res.H)[3:, 3:]  # small_gicp's Hessian: rotation block first, then translation
        ev = np.linalg.eigvalsh(0.5 * (h + h.T))
        if not ev[-1] > 0 or ev[0] < c.min_degeneracy_ratio * ev[-1]:
            return self._fallback("degenerate", guess)
        self.health.registered += 1
        if has_log and dt_ns > 0:
            self.health.disagreement_mps.append(
                float(np.linalg.norm(motion[:3, 3] - guess[:3, 3]) / (dt_ns * 1e-9)))
        return motion

    def _fallback(self, reason: str, guess: np.ndarray) -> np.ndarray:
        self.health.fallbacks[reason] = self.health.fallbacks.get(reason, 0) + 1
        if reason not in self._warned:
            self._warned.add(reason)
            what = "the logged pose" if self.config.mode is PoseMode.REFINE else \
                "a constant-velocity guess"
            warnings.warn(f"a sweep could not be registered to the previous one ({reason.replace('_', ' ')}); "
                          f"using {what} (counted in the pose health)", stacklevel=3)
        return guess
