"""Moving objects from a BEV frame: DBSCAN over the dynamic cells, then a rotated box per cluster.

This is the paper's post-processing (DESIGN.md §1): binarise the segmentation, cluster the dynamic
cells over (x, y, vx, vy), fit a minimum-area rotated box in BEV, take the height from the highest
LiDAR point inside the box and the velocity as the cluster's mean.

Convention: everything is in the sensor frame of the sweep (x forward, y left, z up), metres and
m/s over the ground. The grid geometry (cell centres, metres <-> cells) comes from `workbench.grid`.

The clustering metric. DBSCAN sees each dynamic cell as (x, y, s*vx, s*vy), with `s` =
`velocity_scale_s` (metres of position per m/s of velocity: the distance two cells drift apart in
`s` seconds when their velocities differ by 1 m/s). Two neighbouring cells, 0.2 m apart, are still
neighbours when `0.2^2 + (s*dv)^2 <= eps^2`; with the defaults (eps 0.45 m = 2.25 cells, s = 0.25 s)
that is a velocity difference up to ~1.6 m/s. The model's cells on one object scatter by about
that much (its matched objects are 1.5-2.5 m/s off on the validation logs), and s = 0.5 s (a
0.8 m/s limit, the paper's dynamic threshold) split one mover into 2.8 tracks on average there;
0.25 s gives 1.9 (`docs/NOTES.md`, Objects). A rigid turn changes the velocity by only 0.1 m/s
between neighbouring cells; two objects that touch but move differently by more than ~1.6 m/s
are split. eps = 2.25 cells reaches the diagonal neighbour (1.41 cells) and the next-but-one cell
(2 cells), so a cluster survives single-cell holes in the segmentation. `dbscan_min_samples` = 4
cells (the cell itself included) keeps a lone noisy cell from seeding a cluster; `min_cells`
drops clusters smaller than a small pedestrian's footprint.

The body test. A moving thing stands above the road: a cluster whose box holds fewer than
`min_body_points` LiDAR points at least `body_clearance_m` above the box's bottom (its lowest
point, the ground under it) is dropped. The segmentation's false positives on the road surface,
and clusters over cells without points, have no such points; on the validation logs this test
removed 73 % of the false objects and 15 % of the found movers (`docs/NOTES.md`, Objects). It
needs the sweep's points: without `xyz` nothing is dropped by it.

The ground gate (`published_grids`, `workbench.objects.ground`) is for the published grids and
points: a
cell whose points all lie less than `ground_gate_m` above the local ground is made static, so the
road beside a mover is not published as moving. The clustering here sees the model's own grids
(the gate splits clusters where it cuts road cells out of them; the body test above already drops
the road-level clusters).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from sklearn.cluster import DBSCAN

from workbench.errors import ConfigError
from workbench.frame import MotionObject
from workbench.grid import GridConfig, cell_centers, metric_to_cell
from workbench.objects.ground import gate_grids, road_only_cells

if TYPE_CHECKING:
    from workbench.objects.tracking import Tracker

__all__ = [
    "ObjectConfig",
    "extract_objects",
    "min_area_rect",
    "point_cell_index",
    "points_in_box",
    "published_grids",
    "published_objects",
]


@dataclass(frozen=True)
class ObjectConfig:
    """What follows the model: the published grids and points, and object extraction (see the
    module docstring for the clustering metric).

    `seg_threshold`: a cell is dynamic when its dynamic probability is >= this.
    `min_speed_mps`: a cluster whose mean speed is below this is dropped (the segmentation called
    it dynamic, the velocity head says it stands still); it also decides when a box's yaw is
    flipped to agree with its velocity.
    `min_body_points` / `body_clearance_m`: the body test (module docstring); 0 points turns it off.
    `ground_gate_m`: the ground gate of the published grids and points
    (`workbench.objects.ground`): a
    cell holding only points less than this above the local ground is static; 0 turns it off.
    The clustering sees the ungated grids.
    `min_history`: a sweep that the model saw with fewer earlier sweeps in its state is published
    static and gives no objects (`published_grids`); 0 publishes every sweep as the model made it.
    Heights: the box spans the LiDAR points inside it that lie within the grid's z range: the top
    is the highest one, the bottom the lowest one (normally the ground under the object). Without
    points (no `xyz`, or an empty box) the box is `default_height_m` tall, standing on
    `default_bottom_z_m` (the ground ~1.8 m below a roof-mounted sensor).
    """

    seg_threshold: float = 0.5
    dbscan_eps_m: float = 0.45
    dbscan_min_samples: int = 4
    velocity_scale_s: float = 0.25
    min_cells: int = 4
    min_speed_mps: float = 0.5
    min_body_points: int = 3
    body_clearance_m: float = 0.2
    ground_gate_m: float = 0.1
    min_history: int = 2  # the second sweep too: 14-26 % of its points were called moving on real logs
    default_height_m: float = 1.5
    default_bottom_z_m: float = -1.8
    min_height_m: float = 0.2

    def __post_init__(self) -> None:
        if not 0.0 <= self.seg_threshold <= 1.0:
            raise ConfigError(f"seg_threshold must be in [0, 1], got {self.seg_threshold}")
        for name in ("dbscan_eps_m", "velocity_scale_s", "default_height_m", "min_height_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.ground_gate_m >= 0:
            raise ConfigError(f"ground_gate_m must be >= 0, got {self.ground_gate_m}")
        if self.min_history < 0:
            raise ConfigError(f"min_history must be >= 0, got {self.min_history}")
        if self.min_body_points < 0 or not self.body_clearance_m >= 0:
            raise ConfigError(f"min_body_points and body_clearance_m must be >= 0, got "
                              f"{self.min_body_points} and {self.body_clearance_m}")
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
    centre, size, yaw = _min_area_rects([_hull(xy)])
    return centre[0], np.maximum(size[0], min_side_m), float(yaw[0])


def _min_area_rects(hulls: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`min_area_rect` of B convex hulls ((K_b, 2) vertices in order) at once: (B, 2) centres,
    (B, 2) (length, width), (B,) yaw. Every hull edge e is tried against every vertex of its own
    hull, as (edge, vertex) pairs grouped by edge; ties go to a hull's first edge."""
    B = len(hulls)
    k = np.array([len(h) for h in hulls])  # (B,) vertices per hull
    pts = np.concatenate(hulls)  # (V, 2)
    first = np.cumsum(k) - k  # (B,) each hull's first vertex
    hull_of = np.repeat(np.arange(B), k)  # (V,)
    nxt = np.arange(len(pts)) + 1
    nxt[first + k - 1] = first  # the closing edge: np.roll within each hull
    edges = pts[nxt] - pts  # (V, 2)
    norm = np.sqrt((edges * edges).sum(axis=1))
    keep = norm > 0
    single = np.flatnonzero(k == 1)  # a one-point hull has no edge: try the x axis
    e_hull = np.concatenate([hull_of[keep], single])  # (E,)
    e_dir = np.concatenate([edges[keep] / norm[keep, None], np.tile([1.0, 0.0], (len(single), 1))])
    order = np.argsort(e_hull, kind="stable")  # edges grouped by hull, in hull order
    e_hull, e_dir = e_hull[order], e_dir[order]  # (E,), (E, 2) unit edge directions
    e_nrm = np.stack([-e_dir[:, 1], e_dir[:, 0]], axis=1)  # (E, 2)
    reps = k[e_hull]  # (E,) vertices each edge is tested against
    start = np.cumsum(reps) - reps  # (E,) each edge's first pair
    pair_e = np.repeat(np.arange(len(e_hull)), reps)  # (P,)
    pair_v = np.repeat(first[e_hull] - start, reps) + np.arange(reps.sum())  # (P,)
    px, py = pts[pair_v, 0], pts[pair_v, 1]
    pu = e_dir[pair_e, 0] * px + e_dir[pair_e, 1] * py  # coordinate along the edge
    pn = e_nrm[pair_e, 0] * px + e_nrm[pair_e, 1] * py  # coordinate across it
    u_lo, u_hi = np.minimum.reduceat(pu, start), np.maximum.reduceat(pu, start)
    n_lo, n_hi = np.minimum.reduceat(pn, start), np.maximum.reduceat(pn, start)
    ext_u, ext_n = u_hi - u_lo, n_hi - n_lo
    first_edge = np.searchsorted(e_hull, np.arange(B))  # (B,)
    area = ext_u * ext_n + 1e-12 * (np.arange(len(e_hull)) - first_edge[e_hull])
    ranked = np.lexsort((area, e_hull))  # by hull, then area (stable)
    best = ranked[np.searchsorted(e_hull[ranked], np.arange(B))]  # (B,) least area per hull
    u, n = e_dir[best], e_nrm[best]
    centre = (0.5 * (u_hi[best] + u_lo[best]))[:, None] * u + (0.5 * (n_hi[best] + n_lo[best]))[:, None] * n
    length, width = ext_u[best], ext_n[best]
    swap = width > length
    axis = np.where(swap[:, None], n, u)
    size = np.stack([np.where(swap, width, length), np.where(swap, length, width)], axis=1)
    yaw = (np.arctan2(axis[:, 1], axis[:, 0]) + np.pi / 2) % np.pi - np.pi / 2  # axis: mod pi
    return centre, size, yaw


def points_in_box(xy: np.ndarray, centre: np.ndarray, size_lw: np.ndarray, yaw: float) -> np.ndarray:
    """(N,) bool: which (N, 2) points lie inside the BEV box (centre (2,), (length, width), yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = xy - centre
    along = d[:, 0] * c + d[:, 1] * s  # box-frame coordinates: R(yaw)^T d
    across = -d[:, 0] * s + d[:, 1] * c
    return (np.abs(along) <= 0.5 * size_lw[0]) & (np.abs(across) <= 0.5 * size_lw[1])


def point_cell_index(grid: GridConfig, xyz: np.ndarray) -> np.ndarray:
    """(N, >=2) points -> (N,) int64 flat cell index `row * W + col` (`workbench.grid`'s
    `metric_to_cell`), -1 for points outside the grid's extent (z is not looked at)."""
    ij = metric_to_cell(grid, np.asarray(xyz)[:, :2])
    flat = ij[:, 0] * grid.W + ij[:, 1]
    flat[ij[:, 0] < 0] = -1
    return flat


def extract_objects(
    velocity: np.ndarray,
    dynamic_prob: np.ndarray,
    grid: GridConfig,
    xyz: np.ndarray | None,
    config: ObjectConfig = ObjectConfig(),
    *,
    point_cells: np.ndarray | None = None,
    bodies: np.ndarray | None = None,
) -> list[MotionObject]:
    """Moving objects of one BEV frame, in the sensor frame of its sweep.

    `velocity` (2, H, W) m/s (vx, vy), masked by the segmentation (NaN cells are ignored);
    `dynamic_prob` (H, W) in [0, 1]; `xyz` (N, 3) the sweep's points (for box heights) or None;
    `point_cells` (N,) `point_cell_index(grid, xyz)` when the caller has it already;
    `bodies` (H, W) int, the rigid check's bodies (`workbench.methods.PublishedStep.bodies`, 0
    for none) or None: the clusters that share a body are one object (a truck's side with gaps
    in it is one truck, not three slivers).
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
    if point_cells is not None and (xyz is None or np.shape(point_cells) != (len(xyz),)):
        raise ConfigError(f"point_cells must be ({'N' if xyz is None else len(xyz)},) cell "
                          f"indices of xyz, got shape {np.shape(point_cells)}")

    dynamic = (dynamic_prob >= config.seg_threshold) & np.isfinite(velocity).all(axis=0)
    rows, cols = np.nonzero(dynamic)
    if rows.size < config.min_cells:
        return []
    xy = _cell_centers(grid)[rows, cols]  # (M, 2) metric x, y
    vel = velocity[:, rows, cols].T.astype(np.float64)  # (M, 2)
    features = np.concatenate([xy, config.velocity_scale_s * vel], axis=1)  # (M, 4)
    labels = DBSCAN(eps=config.dbscan_eps_m, min_samples=config.dbscan_min_samples).fit_predict(features)
    if bodies is not None:
        labels = _join_bodies(labels, np.asarray(bodies)[rows, cols])

    keep = labels >= 0
    if not keep.any():
        return []
    _, inverse, counts = np.unique(labels[keep], return_inverse=True, return_counts=True)
    # Each cluster's cells as one slice of a single sort, in cell order (no mask per cluster).
    members = np.flatnonzero(keep)[np.argsort(inverse, kind="stable")]
    starts = np.concatenate([[0], np.cumsum(counts)])

    kept = []  # (mean velocity (2,), cell count) of the clusters that become objects
    hulls = []
    for c in np.argsort(-counts, kind="stable"):  # largest first
        count = int(counts[c])
        if count < config.min_cells:
            break  # the rest are smaller still
        cells = members[starts[c]:starts[c + 1]]
        v_mean = vel[cells].mean(axis=0)
        if float(np.hypot(*v_mean)) < config.min_speed_mps:
            continue
        kept.append((v_mean, count))
        hulls.append(_hull(xy[cells]))
    if not kept:
        return []
    # The rectangle through the cell centres is one cell short of the cells' footprint (half a
    # cell at each end), so both sides grow by one cell; a single cell becomes a cell-sized box.
    centres, sizes, yaws = _min_area_rects(hulls)
    sizes = sizes + grid.cell_m
    v = np.array([v_mean for v_mean, _ in kept])  # (B, 2)
    backwards = np.cos(yaws) * v[:, 0] + np.sin(yaws) * v[:, 1] < 0  # yaw follows the velocity
    yaws = np.where(backwards, (yaws + 2 * np.pi) % (2 * np.pi) - np.pi, yaws)  # + pi, in [-pi, pi)
    boxes = [(centres[b], sizes[b], float(yaws[b]), v_mean, count)
             for b, (v_mean, count) in enumerate(kept)]

    bottom, top, body = _heights(grid, xyz, point_cells, boxes, config)
    if xyz is not None and config.min_body_points > 0:
        keep = np.flatnonzero(body >= config.min_body_points)
        boxes = [boxes[b] for b in keep]
        bottom, top = bottom[keep], top[keep]
    return [MotionObject(
        center_m=np.array([centre[0], centre[1], 0.5 * (b + t)]),
        size_m=np.array([size_lw[0], size_lw[1], t - b]),
        yaw_rad=yaw,
        velocity_mps=v_mean,
        num_cells=count,
    ) for (centre, size_lw, yaw, v_mean, count), b, t in zip(boxes, bottom.tolist(), top.tolist())]


def _join_bodies(labels: np.ndarray, body: np.ndarray) -> np.ndarray:
    """(M,) cluster labels (-1 noise) of the dynamic cells with the clusters that share a body
    (`body` (M,) > 0) made one. Noise stays noise: a body of scattered cells is no object."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    on = body > 0
    if not on.any():
        return labels
    n_labels = int(labels.max()) + 1
    _, body_node = np.unique(body[on], return_inverse=True)
    body_node = body_node + n_labels  # graph nodes: the clusters, then the bodies
    n = int(body_node.max()) + 1
    clustered = labels[on] >= 0
    edges = coo_matrix((np.ones(int(clustered.sum())), (labels[on][clustered], body_node[clustered])),
                       shape=(n, n))
    _, component = connected_components(edges, directed=False)
    return np.where(labels >= 0, component[np.maximum(labels, 0)], -1)


def published_grids(step, xyz: np.ndarray, grid: GridConfig, config: ObjectConfig,
                    cells: np.ndarray | None = None):
    """The `MotionStream` step result whose grids annotate publishes and reads back at the
    points: all static on a sweep the model saw with fewer than `config.min_history` earlier
    sweeps (it has seen no motion; the network is not trained on such sweeps, and on the
    validation logs it called a quarter of the static points of a first sweep moving), otherwise
    with the ground gate applied (`workbench.objects.ground`; off when `config.ground_gate_m` is 0).
    `xyz`: the sweep's points, `cells` their `point_cell_index` when already known."""
    if step.history < config.min_history:
        return step._replace(velocity=np.zeros_like(step.velocity),
                             dynamic_prob=np.zeros_like(step.dynamic_prob))
    if config.ground_gate_m <= 0:
        return step
    xyz = np.asarray(xyz)[:, :3]
    cells = point_cell_index(grid, xyz) if cells is None else cells
    road = road_only_cells(grid, cells, xyz[:, 2], config.ground_gate_m)
    velocity, dynamic_prob = gate_grids(step.velocity, step.dynamic_prob, road)
    return step._replace(velocity=velocity, dynamic_prob=dynamic_prob)


def published_objects(step, sweep, grid: GridConfig, objects: ObjectConfig, tracker: "Tracker",
                      cells: np.ndarray | None = None) -> list[MotionObject]:
    """The moving objects annotate publishes for one model step (a `MotionStream` step result
    of the `readers.Sweep` `sweep`): the boxes of `extract_objects`, then the tracker's confirmed
    tracks seen in this sweep, with their track ids. The tracker restarts where the stream did
    (`step.reset`). Annotate and eval's object metrics both call this."""
    if step.reset:
        tracker.reset()
    if step.history < objects.min_history:  # no motion seen yet: nothing to detect
        found = []
    else:
        found = extract_objects(step.velocity, step.dynamic_prob, grid, sweep.xyz, objects,
                                point_cells=cells, bodies=getattr(step, "bodies", None))
    return tracker.update_objects(sweep.t_ns, found, sweep.world_from_sensor)


@functools.lru_cache(maxsize=4)
def _cell_centers(grid: GridConfig) -> np.ndarray:
    # Built once per grid (a 400 x 400 grid costs ~2.5 ms a frame otherwise); read-only.
    centers = cell_centers(grid)
    centers.flags.writeable = False
    return centers


def _heights(grid: GridConfig, xyz: np.ndarray | None, cells: np.ndarray | None, boxes: list,
             config: ObjectConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B,) bottom and top z of each box: the lowest and highest point inside it that the model
    saw (inside the grid's extent and z range), the defaults for a box without such points; and
    (B,) its body points: those at least `body_clearance_m` above that bottom (0 without points).

    Vectorised over boxes: each box tests only the points in the cells under its bounding
    rectangle (found by binary search in the points sorted by cell, one search per cell row),
    so the exact rotated-box test sees a few thousand (point, box) pairs.
    """
    B, W = len(boxes), grid.W
    bottom = np.full(B, config.default_bottom_z_m)
    top = np.full(B, config.default_bottom_z_m + config.default_height_m)
    body = np.zeros(B, np.int64)
    if xyz is None:
        return bottom, top, body
    xyz = np.asarray(xyz)[:, :3]
    cells = point_cell_index(grid, xyz) if cells is None else cells
    centre = np.array([b[0] for b in boxes])  # (B, 2)
    size = np.array([b[1] for b in boxes])  # (B, 2) length, width
    yaw = np.array([b[2] for b in boxes])
    c, s = np.cos(yaw), np.sin(yaw)
    ac, as_ = np.abs(c), np.abs(s)
    half = 0.5 * np.stack([ac * size[:, 0] + as_ * size[:, 1], as_ * size[:, 0] + ac * size[:, 1]], 1)
    lo, hi = _cell_index(grid, centre - half), _cell_index(grid, centre + half)  # (B, 2) row, col

    rows = hi[:, 0] - lo[:, 0] + 1  # (B,) cell rows under each rectangle
    seg_box = np.repeat(np.arange(B), rows)  # (S,) one segment per (box, row)
    seg_row = lo[seg_box, 0] + np.arange(len(seg_box)) - np.repeat(np.cumsum(rows) - rows, rows)
    seg_lo = seg_row * W + lo[seg_box, 1]  # flat cell range [seg_lo, seg_hi) of the segment
    seg_hi = seg_row * W + hi[seg_box, 1] + 1
    cover = np.zeros(grid.H * W + 1, np.int32)  # +1 where a segment starts, -1 past its end
    np.add.at(cover, seg_lo, 1)
    np.add.at(cover, seg_hi, -1)
    near = np.cumsum(cover[:-1]) > 0  # (H * W,) cells under any rectangle: a cheap first cut
    cand = np.flatnonzero(near.take(np.maximum(cells, 0)) & (cells >= 0))
    z = xyz[cand, 2]
    cand = cand[(z >= grid.z_min_m) & (z < grid.z_max_m)]
    if not len(cand):
        return bottom, top, body
    cand = cand[np.argsort(cells[cand], kind="stable")]
    sorted_cells = cells[cand]
    a, e = np.searchsorted(sorted_cells, seg_lo), np.searchsorted(sorted_cells, seg_hi)
    n = e - a  # (S,) candidates per segment
    pair_box = np.repeat(seg_box, n)  # (P,) grouped by box
    pair_pt = cand[np.repeat(a - (np.cumsum(n) - n), n) + np.arange(n.sum())]
    pts = xyz[pair_pt].astype(np.float64)  # (P, 3)
    dx, dy = pts[:, 0] - centre[pair_box, 0], pts[:, 1] - centre[pair_box, 1]
    along = dx * c[pair_box] + dy * s[pair_box]  # box-frame coordinates: R(yaw)^T d
    across = -dx * s[pair_box] + dy * c[pair_box]
    inside = ((np.abs(along) <= 0.5 * size[pair_box, 0])
              & (np.abs(across) <= 0.5 * size[pair_box, 1]))
    low, high = np.full(B, np.inf), np.full(B, -np.inf)
    np.minimum.at(low, pair_box[inside], pts[inside, 2])
    np.maximum.at(high, pair_box[inside], pts[inside, 2])
    found = np.isfinite(low)
    bottom[found] = low[found]
    top[found] = np.maximum(high[found], low[found] + config.min_height_m)
    in_box, in_z = pair_box[inside], pts[inside, 2]
    np.add.at(body, in_box[in_z >= low[in_box] + config.body_clearance_m], 1)
    return bottom, top, body


def _cell_index(grid: GridConfig, xy: np.ndarray) -> np.ndarray:
    """(N, 2) metric x, y -> (N, 2) (row i, col j) of the nearest cell inside the grid."""
    # metric_to_cell marks out-of-grid rows -1; clamp into the grid first so none is lost.
    lo = np.array([[grid.x_min_m, grid.y_min_m]]) + 0.5 * grid.cell_m
    hi = np.array([[grid.x_max_m, grid.y_max_m]]) - 0.5 * grid.cell_m
    return metric_to_cell(grid, np.clip(xy, lo, hi))


def _hull(xy: np.ndarray) -> np.ndarray:
    """(K, 2) convex-hull vertices in order; collinear input gives its two extreme points."""
    # = np.unique(xy, axis=0) (rows sorted by x then y, no repeats), ~10x cheaper for a few cells.
    xy = xy[np.lexsort((xy[:, 1], xy[:, 0]))]
    unique = xy[np.r_[True, (xy[1:] != xy[:-1]).any(axis=1)]]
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
