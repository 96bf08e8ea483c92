"""Moving objects from a BEV frame: DBSCAN over the dynamic cells, then a rotated box per cluster.

This is the paper's post-processing (DESIGN.md §1): binarise the segmentation, cluster the dynamic
cells over (x, y, vx, vy), fit a minimum-area rotated box in BEV, take the height from the highest
LiDAR point inside the box and the velocity as the cluster's mean.

Convention: everything is in the sensor frame of the sweep (x forward, y left, z up), metres and
m/s over the ground. The grid geometry (cell centres, metres <-> cells) comes from `workbench.grid`.

The clustering metric. DBSCAN sees each dynamic cell as (x, y, s*vx, s*vy), with `s` =
`velocity_scale_s` (metres of position per m/s of velocity: the distance two cells drift apart in
`s` seconds when their velocities differ by 1 m/s). Two neighbouring cells, 0.2 m apart, are still
neighbours when `0.2^2 + (s*dv)^2 <= eps^2`; with the defaults (eps 0.45 m = 2.25 cells, s = 0.5 s)
that is a velocity difference up to ~0.8 m/s, the paper's dynamic threshold. So one rigid object
whose cells agree within a few tenths of a m/s stays one cluster (a 0.5 rad/s turn changes the
velocity by only 0.1 m/s between neighbouring cells), while two objects that touch but move
differently by more than ~0.8 m/s are split. eps = 2.25 cells reaches the diagonal neighbour
(1.41 cells) and the next-but-one cell (2 cells), so a cluster survives single-cell holes in the
segmentation. `dbscan_min_samples` = 4 cells (the cell itself included) keeps a lone noisy cell
from seeding a cluster; `min_cells` drops clusters smaller than a small pedestrian's footprint.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from sklearn.cluster import DBSCAN

from workbench.errors import ConfigError
from workbench.frame import MotionObject
from workbench.grid import GridConfig, cell_centers, metric_to_cell

__all__ = [
    "ObjectConfig",
    "extract_objects",
    "min_area_rect",
    "points_in_box",
]


@dataclass(frozen=True)
class ObjectConfig:
    """Object extraction settings (see the module docstring for the clustering metric).

    `seg_threshold`: a cell is dynamic when its dynamic probability is >= this.
    `min_speed_mps`: a cluster whose mean speed is below this is dropped (the segmentation called
    it dynamic, the velocity head says it stands still); it also decides when a box's yaw is
    flipped to agree with its velocity.
    Heights: the box spans the LiDAR points inside it that lie within the grid's z range: the top
    is the highest one, the bottom the lowest one (normally the ground under the object). Without
    points (no `xyz`, or an empty box) the box is `default_height_m` tall, standing on
    `default_bottom_z_m` (the ground ~1.8 m below a roof-mounted sensor).
    """

    seg_threshold: float = 0.5
    dbscan_eps_m: float = 0.45
    dbscan_min_samples: int = 4
    velocity_scale_s: float = 0.5
    min_cells: int = 4
    min_speed_mps: float = 0.5
    default_height_m: float = 1.5
    default_bottom_z_m: float = -1.8
    min_height_m: float = 0.2

    def __post_init__(self) -> None:
        if not 0.0 <= self.seg_threshold <= 1.0:
            raise ConfigError(f"seg_threshold must be in [0, 1], got {self.seg_threshold}")
        for name in ("dbscan_eps_m", "velocity_scale_s", "default_height_m", "min_height_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.dbscan_min_samples < 1 or self.min_cells < 1:
            raise ConfigError(f"dbscan_min_samples and min_cells must be >= 1, got "
                              f"{self.dbscan_min_samples} and {self.min_cells}")
        if self.min_speed_mps < 0:
            raise ConfigError(f"min_speed_mps must be >= 0, got {self.min_speed_mps}")


def min_area_rect(xy: np.ndarray, min_side_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, float]:
    """The minimum-area rectangle around (N, 2) points: (centre (2,), (length, width), yaw rad).

    Rotating calipers: the best rectangle has one side along a convex-hull edge, so every edge
    direction is tried at once (vectorised over edges). `yaw` is the direction of the long side,
    in [-pi/2, pi/2). Degenerate inputs (one point, collinear points) give a zero side, which
    `min_side_m` then raises; both sides are at least `min_side_m`.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] == 0:
        raise ValueError(f"expected (N>=1, 2) points, got shape {xy.shape}")
    hull = _hull(xy)
    if hull.shape[0] == 1:
        dirs = np.array([[1.0, 0.0]])
    else:
        edges = np.roll(hull, -1, axis=0) - hull  # (E, 2)
        norm = np.linalg.norm(edges, axis=1)
        dirs = edges[norm > 0] / norm[norm > 0, None]  # (E, 2) unit edge directions
    normals = np.stack([-dirs[:, 1], dirs[:, 0]], axis=1)  # (E, 2)
    pu = dirs @ hull.T  # (E, K) coordinate along each edge
    pn = normals @ hull.T  # (E, K) coordinate across it
    ext_u = pu.max(1) - pu.min(1)
    ext_n = pn.max(1) - pn.min(1)
    # Ties (e.g. a square's four edges) go to the first edge, deterministic.
    best = int(np.argmin(ext_u * ext_n + 1e-12 * np.arange(len(ext_u))))
    u, n = dirs[best], normals[best]
    mid_u = 0.5 * (pu[best].max() + pu[best].min())
    mid_n = 0.5 * (pn[best].max() + pn[best].min())
    centre = mid_u * u + mid_n * n
    length, width, axis = ext_u[best], ext_n[best], u
    if width > length:
        length, width, axis = width, length, n
    yaw = _wrap_half(float(np.arctan2(axis[1], axis[0])))
    size = np.maximum(np.array([length, width]), min_side_m)
    return centre, size, yaw


def points_in_box(xy: np.ndarray, centre: np.ndarray, size_lw: np.ndarray, yaw: float) -> np.ndarray:
    """(N,) bool: which (N, 2) points lie inside the BEV box (centre (2,), (length, width), yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = xy - centre
    along = d[:, 0] * c + d[:, 1] * s  # box-frame coordinates: R(yaw)^T d
    across = -d[:, 0] * s + d[:, 1] * c
    return (np.abs(along) <= 0.5 * size_lw[0]) & (np.abs(across) <= 0.5 * size_lw[1])


def extract_objects(
    velocity: np.ndarray,
    dynamic_prob: np.ndarray,
    grid: GridConfig,
    xyz: np.ndarray | None,
    config: ObjectConfig = ObjectConfig(),
) -> list[MotionObject]:
    """Moving objects of one BEV frame, in the sensor frame of its sweep.

    `velocity` (2, H, W) m/s (vx, vy), masked by the segmentation (NaN cells are ignored);
    `dynamic_prob` (H, W) in [0, 1]; `xyz` (N, 3) the sweep's points (for box heights) or None.
    Returns one `MotionObject` per cluster, ordered by decreasing size (cells), `track_id` -1.
    """
    H, W = grid.shape
    velocity = np.asarray(velocity)
    dynamic_prob = np.asarray(dynamic_prob)
    if velocity.shape != (2, H, W):
        raise ConfigError(f"velocity must be (2, {H}, {W}) for this grid, got {velocity.shape}")
    if dynamic_prob.shape != (H, W):
        raise ConfigError(f"dynamic_prob must be ({H}, {W}) for this grid, got {dynamic_prob.shape}")
    if xyz is not None and (np.ndim(xyz) != 2 or np.shape(xyz)[1] < 3):
        raise ConfigError(f"xyz must be (N, 3) points, got shape {np.shape(xyz)}")

    dynamic = (dynamic_prob >= config.seg_threshold) & np.isfinite(velocity).all(axis=0)
    rows, cols = np.nonzero(dynamic)
    if rows.size < config.min_cells:
        return []
    xy = _cell_centers(grid)[rows, cols]  # (M, 2) metric x, y
    vel = velocity[:, rows, cols].T.astype(np.float64)  # (M, 2)
    features = np.concatenate([xy, config.velocity_scale_s * vel], axis=1)  # (M, 4)
    labels = DBSCAN(eps=config.dbscan_eps_m, min_samples=config.dbscan_min_samples).fit_predict(features)

    keep = labels >= 0
    if not keep.any():
        return []
    ids, counts = np.unique(labels[keep], return_counts=True)
    order = np.argsort(-counts, kind="stable")

    boxes = []  # (centre (2,), (length, width), yaw, mean velocity (2,), cells)
    for label, count in zip(ids[order], counts[order]):
        if count < config.min_cells:
            continue
        members = labels == label
        v_mean = vel[members].mean(axis=0)
        speed = float(np.hypot(*v_mean))
        if speed < config.min_speed_mps:
            continue
        centre, size_lw, yaw = _cluster_box(xy[members], grid.cell_m)
        if speed > 0 and np.cos(yaw) * v_mean[0] + np.sin(yaw) * v_mean[1] < 0:
            yaw = _wrap(yaw + np.pi)
        boxes.append((centre, size_lw, yaw, v_mean, int(count)))

    points = _points_near_boxes(grid, xyz, boxes)
    objects = []
    for centre, size_lw, yaw, v_mean, count in boxes:
        bottom, top = _height(points, centre, size_lw, yaw, config)
        objects.append(MotionObject(
            center_m=np.array([centre[0], centre[1], 0.5 * (bottom + top)]),
            size_m=np.array([size_lw[0], size_lw[1], top - bottom]),
            yaw_rad=yaw,
            velocity_mps=v_mean,
            num_cells=count,
        ))
    return objects


@functools.lru_cache(maxsize=4)
def _cell_centers(grid: GridConfig) -> np.ndarray:
    # Built once per grid (a 400 x 400 grid costs ~2.5 ms a frame otherwise); read-only.
    centers = cell_centers(grid)
    centers.flags.writeable = False
    return centers


def _cluster_box(xy: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    # The rectangle through the cell centres is one cell short of the cells' footprint (half a
    # cell at each end), so grow both sides by one cell; a single cell becomes a cell-sized box.
    centre, size_lw, yaw = min_area_rect(xy)
    return centre, size_lw + cell_m, yaw


def _height(points: np.ndarray | None, centre: np.ndarray, size_lw: np.ndarray, yaw: float,
            config: ObjectConfig) -> tuple[float, float]:
    if points is not None and len(points):
        z = points[points_in_box(points[:, :2], centre, size_lw, yaw), 2]
        if z.size:
            bottom, top = float(z.min()), float(z.max())
            return bottom, max(top, bottom + config.min_height_m)
    return config.default_bottom_z_m, config.default_bottom_z_m + config.default_height_m


def _points_near_boxes(grid: GridConfig, xyz: np.ndarray | None, boxes: list) -> np.ndarray | None:
    """(K, 3) float64 points in cells under the boxes' bounding rectangles, within the grid's z range.

    Only points the model saw count (inside the grid's extent and z range). Bucketing the points
    by cell first keeps the exact rotated-box tests to a few thousand candidates.
    """
    if xyz is None or not boxes:
        return None
    xyz = np.asarray(xyz)[:, :3]
    near = np.zeros(grid.shape, bool)
    for centre, size_lw, yaw, *_ in boxes:
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        half = 0.5 * np.array([c * size_lw[0] + s * size_lw[1], s * size_lw[0] + c * size_lw[1]])
        (i0, j0), (i1, j1) = _cell_index(grid, np.stack([centre - half, centre + half]))
        near[i0:i1 + 1, j0:j1 + 1] = True
    ij = metric_to_cell(grid, xyz[:, :2])
    inside = ij[:, 0] >= 0
    inside &= (xyz[:, 2] >= grid.z_min_m) & (xyz[:, 2] < grid.z_max_m)
    idx = np.flatnonzero(inside)
    idx = idx[near[ij[idx, 0], ij[idx, 1]]]
    return xyz[idx].astype(np.float64)


def _cell_index(grid: GridConfig, xy: np.ndarray) -> np.ndarray:
    """(N, 2) metric x, y -> (N, 2) (row i, col j) of the nearest cell inside the grid."""
    # metric_to_cell marks out-of-grid rows -1; clamp into the grid first so none is lost.
    lo = np.array([[grid.x_min_m, grid.y_min_m]]) + 0.5 * grid.cell_m
    hi = np.array([[grid.x_max_m, grid.y_max_m]]) - 0.5 * grid.cell_m
    return metric_to_cell(grid, np.clip(xy, lo, hi))


def _hull(xy: np.ndarray) -> np.ndarray:
    """(K, 2) convex-hull vertices in order; collinear input gives its two extreme points."""
    unique = np.unique(xy, axis=0)
    if unique.shape[0] == 1:
        return unique
    if unique.shape[0] >= 3:
        try:
            return unique[ConvexHull(unique).vertices]
        except QhullError:
            pass  # collinear (flat) input: Qhull cannot build a 2D hull
    centred = unique - unique.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    t = centred @ axis
    return unique[[int(np.argmin(t)), int(np.argmax(t))]]


def _wrap(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _wrap_half(angle: float) -> float:
    """Axis angle (defined modulo pi) in [-pi/2, pi/2)."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)
