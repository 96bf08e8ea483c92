"""The HSV velocity coding, the one place that turns velocities into colours.

Convention (every stream and the legend use it):
- Hue is the direction of (vx, vy) in the sensor frame, counter-clockwise from +x, in degrees:
  +x (forward) 0 deg = red, +y (left) 90 deg = chartreuse (128, 255, 0), -x 180 deg = cyan,
  -y 270 deg = violet (128, 0, 255).
- Saturation is the speed: `s = clip(|v| / max_speed_mps, 0, 1)`; value is always 1. So zero
  velocity is white and any speed at or above `max_speed_mps` is fully saturated.
- Grids (`velocity_rgb`): white where the velocity is zero (the paper's figures). The ground-plane
  texture (`velocity_rgba`) makes zero-velocity cells fully transparent instead, so that the
  static world does not paint the 3D view white.
- The BEV image (`bev_rgb`) tells three kinds of cell apart: empty (no point, or road only)
  is near-black `EMPTY_CELL_RGB`, occupied but static is grey `STATIC_CELL_RGB`, and only a cell
  with a non-zero velocity is HSV-coded (its lightest, a slow mover, is near-white, which
  neither of the other two is).
- Points (`point_rgb`): points flagged static are mid grey `STATIC_POINT_RGB`; dynamic points use
  the grid's colour of their own velocity.
- Non-finite velocities count as zero.
Colours are uint8 RGB(A).
"""

from __future__ import annotations

import numpy as np

from workbench.errors import InputError

__all__ = [
    "EMPTY_CELL_RGB",
    "STATIC_CELL_RGB",
    "STATIC_POINT_RGB",
    "bev_rgb",
    "hsv_to_rgb",
    "hsv_wheel",
    "point_rgb",
    "velocity_hsv",
    "velocity_rgb",
    "velocity_rgba",
]

STATIC_POINT_RGB = (128, 128, 128)
EMPTY_CELL_RGB = (20, 22, 26)
STATIC_CELL_RGB = (105, 105, 105)


def hsv_to_rgb(h_deg: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(...) hue in degrees (any range), saturation and value in [0, 1] -> (..., 3) uint8 RGB."""
    h6 = np.asarray(h_deg, dtype=np.float32) / 60.0
    h6 = h6 - 6.0 * np.floor(h6 / 6.0)  # [0, 6); floor is much cheaper than a float modulo
    s = np.asarray(s, dtype=np.float32)
    v = np.asarray(v, dtype=np.float32)
    # f(n) = v - v s max(0, min(k, 4 - k, 1)), k = (n + h/60) mod 6, n = 5, 3, 1 for R, G, B
    k = np.array([5.0, 3.0, 1.0], dtype=np.float32) + h6[..., None]  # (..., 3) in [1, 11)
    k -= 6.0 * (k >= 6.0)
    f = np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    rgb = v[..., None] - (v * s)[..., None] * f
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def velocity_hsv(vx: np.ndarray, vy: np.ndarray, *, max_speed_mps: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(...) vx, vy in m/s -> ((...) hue in degrees [0, 360), (...) saturation in [0, 1])."""
    if not max_speed_mps > 0:
        raise InputError(f"max_speed_mps must be > 0, got {max_speed_mps}")
    vx, vy = _finite(vx), _finite(vy)
    hue = np.degrees(np.arctan2(vy, vx))  # (-180, 180]
    hue += 360.0 * (hue < 0)
    sat = np.clip(np.hypot(vx, vy) / max_speed_mps, 0.0, 1.0)
    return hue, sat


def _finite(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    return np.where(np.isfinite(a), a, np.float32(0.0))


def _rgb_moving(vx: np.ndarray, vy: np.ndarray, max_speed_mps: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) uint8 colours and the (...) mask of non-zero velocities (only those are coded)."""
    vx, vy = _finite(vx), _finite(vy)
    moving = (vx != 0) | (vy != 0)
    rgb = np.full(vx.shape + (3,), 255, dtype=np.uint8)  # zero velocity: white
    if moving.any():
        hue, sat = velocity_hsv(vx[moving], vy[moving], max_speed_mps=max_speed_mps)
        rgb[moving] = hsv_to_rgb(hue, sat, np.ones_like(sat))
    return rgb, moving


def velocity_rgb(vx: np.ndarray, vy: np.ndarray, *, max_speed_mps: float) -> np.ndarray:
    """(...) vx, vy in m/s -> (..., 3) uint8; zero velocity is white."""
    if not max_speed_mps > 0:
        raise InputError(f"max_speed_mps must be > 0, got {max_speed_mps}")
    return _rgb_moving(vx, vy, max_speed_mps)[0]


def velocity_rgba(vx: np.ndarray, vy: np.ndarray, *, max_speed_mps: float) -> np.ndarray:
    """(...) vx, vy in m/s -> (..., 4) uint8; zero (or non-finite) velocity is fully transparent.

    Its RGB part equals `velocity_rgb`.
    """
    if not max_speed_mps > 0:
        raise InputError(f"max_speed_mps must be > 0, got {max_speed_mps}")
    rgb, moving = _rgb_moving(vx, vy, max_speed_mps)
    return np.concatenate([rgb, (moving * np.uint8(255)).astype(np.uint8)[..., None]], axis=-1)


def bev_rgb(vx: np.ndarray, vy: np.ndarray, occupied: np.ndarray, *, max_speed_mps: float
            ) -> np.ndarray:
    """(...) vx, vy in m/s, (...) bool occupied -> (..., 3) uint8: moving cells HSV-coded,
    static occupied cells `STATIC_CELL_RGB`, the rest `EMPTY_CELL_RGB`."""
    if not max_speed_mps > 0:
        raise InputError(f"max_speed_mps must be > 0, got {max_speed_mps}")
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.shape != np.shape(vx) or np.shape(vx) != np.shape(vy):
        raise InputError(f"expected vx, vy and occupied of one shape, got {np.shape(vx)}, "
                         f"{np.shape(vy)} and {occupied.shape}")
    rgb, moving = _rgb_moving(vx, vy, max_speed_mps)
    rgb[~moving] = EMPTY_CELL_RGB
    rgb[~moving & occupied] = STATIC_CELL_RGB
    return rgb


def point_rgb(velocity: np.ndarray, dynamic: np.ndarray, *, max_speed_mps: float) -> np.ndarray:
    """(N, 2) per-point velocity in m/s, (N,) bool dynamic flag -> (N, 3) uint8 colours."""
    velocity = np.asarray(velocity)
    dynamic = np.asarray(dynamic, dtype=bool)
    if velocity.ndim != 2 or velocity.shape[1] < 2 or dynamic.shape != velocity.shape[:1]:
        raise InputError(f"expected (N, 2) velocity and (N,) dynamic, got {velocity.shape} and "
                         f"{dynamic.shape}")
    rgb = np.empty((len(dynamic), 3), dtype=np.uint8)
    rgb[:] = STATIC_POINT_RGB
    # Only dynamic points are coded: typically a small fraction of a sweep.
    rgb[dynamic] = velocity_rgb(velocity[dynamic, 0], velocity[dynamic, 1],
                                max_speed_mps=max_speed_mps)
    return rgb


def hsv_wheel(size_px: int = 256, *, max_speed_mps: float) -> np.ndarray:
    """The legend: a (size_px, size_px, 4) uint8 colour wheel, transparent outside the disc.

    Drawn in the BEV image orientation (`viz.bev`): up is +x (forward), left is +y. The centre is
    zero speed (white) and the rim is `max_speed_mps`.
    """
    centre = size_px / 2.0
    rc = np.arange(size_px, dtype=np.float32) + 0.5 - centre  # pixel centres, from the middle
    r, c = np.meshgrid(rc, rc, indexing="ij")  # (S, S): row offset (down), column offset (right)
    radius = size_px / 2.0
    vx = -r / radius * max_speed_mps  # up the image is +x
    vy = -c / radius * max_speed_mps  # left in the image is +y
    rgb = velocity_rgb(vx, vy, max_speed_mps=max_speed_mps)
    inside = np.hypot(r, c) <= radius
    alpha = np.where(inside, 255, 0).astype(np.uint8)
    return np.concatenate([rgb, alpha[..., None]], axis=-1)
