"""Training-free rigid motion: clusters of two ego-compensated sweeps, each fitted by a rigid motion.

An ICP-Flow-style method (Lin & Caesar, CVPR 2024), used two ways (`workbench.methods`):
- `rigid`: every non-ground cluster is checked; it is the whole method (no network).
- `hybrid`: the network proposes (clusters holding its moving cells), this check disposes: a
  cluster that fits zero motion about as well as a motion is published static, and one that fits
  its own rigid motion gets that motion's velocity, more exact than the grid's.

The steps, for the current sweep C and the previous one P moved into C's frame with the refined
ego motion (`workbench.odometry`), both in the current sensor frame:
1. Ground: the height of every point above a local ground estimate, the lowest return of each
   `ground_cell_m` block and its 3 x 3 neighbourhood (both sweeps together; the same rule as the
   ground gate, `workbench.objects.ground`). Points `ground_clearance_m` or more above it, up to
   `max_height_m`, within the grid's extent and beyond `min_range_m`, are the movers' candidates.
2. Clusters: 8-connected components of the BEV cells (the grid's `cell_m`) that hold such points
   of either sweep, after a dilation by `cluster_dilation_cells` (a car seen only from behind
   is two thin lines, one per sweep, that are 0.4-0.5 m apart at 4-5 m/s of relative speed). A
   component longer than `max_extent_m` is split again without the dilation (a walker along a
   facade, a car beside a parked row). A cluster smaller than `min_points` in either sweep,
   still longer than `max_extent_m`, or not touching the ground (its lowest point more than
   `max_bottom_m` up: canopy, signs) stays static.
3. A cluster whose current points nearly all lie within `still_m` of its previous ones is slow
   (under still_m / dt, 2.5 m/s). It is fitted only when it stands `slow_min_height_m` tall (a
   walker; not a bump of rough ground seen anew), and only motions under still_m count; others
   are static without a fit.
4. The fit: translations voted by a 2-D histogram of point displacements (`vote_bin_m` bins,
   up to `max_speed_mps` x dt), the peak refined by point-to-point ICP (`small_gicp`, about the
   cluster's centre); in `hybrid` the network's mean velocity is a second hypothesis. The score
   of a motion is the mean nearest distance of the cluster's current points to its moved
   previous points, capped at `score_cap_m`.
5. Accepted only when the motion clearly beats zero motion: score(T) <= `accept_ratio` x
   score(0), the share of current points within `inlier_m` of a moved previous point at least
   `min_inliers` and `accept_gain` above zero motion's (`proposal_*` for a proposal, `slow_gain`
   for a slow cluster: a 10 cm step leaves most points within `inlier_m` either way), a yaw below
   `max_yaw_deg` a sweep (and, for a cluster 2 m long or more, below its travel over
   `min_turn_radius_m`), and a speed of at least `min_speed_mps`.

Outputs are per point (the cluster's rigid flow over dt, as a velocity), so a static wall beside
a mover stays static although it shares the mover's grid cells.

Convention: `curr_from_prev` 4x4 float64 maps previous-sensor-frame points into the current one;
velocities are (vx, vy) m/s over the ground in the current sensor axes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from readers.transforms import transform_points
from workbench.errors import ConfigError
from workbench.grid import GridConfig, metric_to_cell

__all__ = ["RigidConfig", "RigidResult", "height_above_ground", "rigid_motion"]


@dataclass(frozen=True)
class RigidConfig:
    ground_cell_m: float = 1.0
    ground_clearance_m: float = 0.3
    max_height_m: float = 3.0  # above the local ground: canopy over the road is left out
    min_range_m: float = 2.5  # the ego's own body
    min_points: int = 10
    cluster_dilation_cells: int = 1
    trim_static_points: bool = True  # of an accepted cluster, points only zero motion explains
    max_extent_m: float = 20.0
    max_bottom_m: float = 0.8
    still_m: float = 0.25  # a cluster with fewer than `still_fraction` of its points farther
    still_fraction: float = 0.05  # than this from the previous sweep is still (no fit)
    inlier_m: float = 0.15  # a current point within this of a moved previous point is explained
    vote_points: int = 200
    vote_bin_m: float = 0.1
    max_speed_mps: float = 40.0
    icp_max_correspondence_m: float = 0.5
    icp_voxel_m: float = 0.1
    icp_iterations: int = 20
    score_points: int = 2000  # a larger cluster's motions are scored on a sample of this many points
    score_cap_m: float = 0.5
    accept_ratio: float = 0.8  # mean distance: score(T) <= accept_ratio * score(0)
    accept_gain: float = 0.15  # explained share: inliers(T) - inliers(0) >= accept_gain
    min_inliers: float = 0.6  # explained share at T
    # A cluster the network proposed (hybrid) needs less: its motion must explain the cluster
    # better than zero motion does, by these margins (a mover sliding along its own side, or a
    # slow one, beats zero motion only at its ends).
    proposal_ratio: float = 0.95
    proposal_gain: float = 0.05
    proposal_min_inliers: float = 0.3
    proposal_prob: float = 0.3  # the network's dynamic probability that makes a point a proposal
    # A slow cluster (fewer than `still_fraction`, or `proposal_still_fraction` of a proposal, of
    # its points farther than `still_m` from the last sweep: under still_m / dt, 2.5 m/s) is
    # fitted only when it stands `slow_min_height_m` tall (a walker; not a bump of rough ground
    # seen anew); it is accepted by `slow_ratio`, `slow_gain` and `min_inliers` with a motion
    # under still_m, and ICP starts only from a vote that scores below `slow_icp_ratio` x zero
    # motion's (a tree or a facade that votes ~0 is not refined into a small false motion).
    # `slow_ratio` is stricter than `accept_ratio`: parked cars on the KITTI sample, under the
    # poses' few centimetres of residual, fit 6-10 cm motions at 0.64-0.79 x zero motion's score,
    # where the simulated walkers score a median 0.46.
    proposal_still_fraction: float = 0.02
    slow_min_height_m: float = 1.0
    slow_gain: float = 0.0
    slow_ratio: float = 0.75
    slow_icp_ratio: float = 0.95
    max_yaw_deg: float = 15.0
    # A cluster at least 2 m long turns by at most its travel over this radius: what steers turns
    # with its travel, and a van that fits 5 degrees while moving 11 cm is a static van under a
    # pose error. Shorter clusters (walkers) may turn as they like.
    min_turn_radius_m: float = 2.0
    min_speed_mps: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("ground_cell_m", "max_height_m", "max_extent_m", "vote_bin_m",
                     "max_speed_mps", "icp_max_correspondence_m", "score_cap_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.accept_ratio <= 1 or not 0 <= self.accept_gain <= 1:
            raise ConfigError(f"accept_ratio must be in (0, 1], got {self.accept_ratio}")
        if self.min_points < 3:
            raise ConfigError(f"min_points must be >= 3, got {self.min_points}")


class RigidResult(NamedTuple):
    """`point_velocity` (N, 2) float32 m/s of the current sweep's points, `point_dynamic` (N,)
    bool (an accepted motion of at least `min_speed_mps`); `clusters` checked, `fitted` (fits
    run), `accepted` (clusters published moving); `point_loose` (N,) bool: the points that would
    move with the acceptance margins of unproposed clusters opened to "beats zero motion at
    all" (`accept_ratio` 1, `accept_gain` 0, `min_inliers` 0): the accepted ones and the
    ambiguous ones (pseudo-labels ignore the latter); `point_body` (N,) int32: the points
    published moving numbered by their cluster (one rigid body each: 1, 2, ...), 0 elsewhere."""

    point_velocity: np.ndarray
    point_dynamic: np.ndarray
    clusters: int
    fitted: int
    accepted: int
    point_loose: np.ndarray
    point_body: np.ndarray


def height_above_ground(xy: np.ndarray, z: np.ndarray, cell_m: float = 1.0) -> np.ndarray:
    """(N,) height of each point above the local ground: the lowest z of its `cell_m` block's
    3 x 3 neighbourhood of blocks (a block that saw only a roof borrows the road beside it)."""
    if len(z) == 0:
        return np.zeros(0, np.float32)
    xy = np.asarray(xy)
    # Column by column: axis reductions of an (N, 2) array are strided and ~10x slower here.
    i = np.floor(xy[:, 0] * (1.0 / cell_m)).astype(np.int64)
    j = np.floor(xy[:, 1] * (1.0 / cell_m)).astype(np.int64)
    i0, j0 = int(i.min()) - 1, int(j.min()) - 1
    h, w = int(i.max()) - i0 + 2, int(j.max()) - j0 + 2
    flat = (i - i0) * w + (j - j0)
    zf = np.asarray(z, np.float32)
    low = np.full(h * w, np.inf, np.float32)
    np.minimum.at(low, flat, zf)
    ground = ndimage.minimum_filter(low.reshape(h, w), size=3, mode="nearest").ravel()
    return zf - ground[flat]


def rigid_motion(curr_xyz: np.ndarray, prev_xyz: np.ndarray, curr_from_prev: np.ndarray,
                 dt_s: float, grid: GridConfig, config: RigidConfig = RigidConfig(), *,
                 candidates: np.ndarray | None = None,
                 proposed_velocity: np.ndarray | None = None) -> RigidResult:
    """The rigid motion of each non-ground cluster of the current sweep (module docstring).

    `curr_xyz` (N, 3) and `prev_xyz` (M, 3) in their own sensor frames; `dt_s` the time between
    them. `candidates` (N,) bool: only clusters holding at least a third of their current points
    there, or 5 of them, are proposed (hybrid): they skip the "still" test, are accepted by the
    `proposal_*` margins and have the network's velocity `proposed_velocity` (N, 2) at their
    points as a second hypothesis; every other cluster is checked as without a network."""
    curr_xyz = np.asarray(curr_xyz, np.float32)[:, :3]
    n = len(curr_xyz)
    velocity = np.zeros((n, 2), np.float32)
    dynamic = np.zeros(n, bool)
    loose = np.zeros(n, bool)
    body = np.zeros(n, np.int32)
    if dt_s <= 0 or n == 0 or len(prev_xyz) == 0:
        return RigidResult(velocity, dynamic, 0, 0, 0, loose, body)
    c = config
    prev = transform_points(curr_from_prev, np.asarray(prev_xyz)[:, :3].astype(np.float32))

    both = np.concatenate([curr_xyz, prev])
    height = height_above_ground(both[:, :2], both[:, 2], c.ground_cell_m)
    r2 = np.einsum("ij,ij->i", both[:, :2], both[:, :2])
    ij = metric_to_cell(grid, both[:, :2])  # (N, 2) row, col; -1 outside the grid
    H, W = grid.shape
    keep = ((height >= c.ground_clearance_m) & (height <= c.max_height_m)
            & (r2 >= c.min_range_m ** 2) & (ij[:, 0] >= 0))
    row, col = ij[:, 0], ij[:, 1]
    occupied = np.zeros((H, W), bool)
    occupied[row[keep], col[keep]] = True
    grown = occupied
    if c.cluster_dilation_cells > 0:  # the two sweeps' footprints of a mover seen end-on touch
        grown = _dilate(occupied, c.cluster_dilation_cells)
    labels, count = ndimage.label(grown, structure=_EIGHT)
    labels, count = _split_long(labels, count, occupied, c.max_extent_m / grid.cell_m)
    point_label = np.where(keep, labels[row, col], 0)  # row, col -1 outside: masked by keep
    cur_label, prev_label = point_label[:n], point_label[n:]
    cur_h = height[:n]

    # Clusters as slices of one sort.
    cur_order = np.argsort(cur_label, kind="stable")
    cur_starts = np.searchsorted(cur_label[cur_order], np.arange(count + 2))
    prev_order = np.argsort(prev_label, kind="stable")
    prev_starts = np.searchsorted(prev_label[prev_order], np.arange(count + 2))
    n_cur = np.diff(cur_starts)[: count + 1]
    n_prev = np.diff(prev_starts)[: count + 1]
    ids = np.flatnonzero((n_cur >= c.min_points) & (n_prev >= c.min_points))
    ids = ids[ids > 0]
    proposed_ids = np.zeros(count + 1, bool)
    if candidates is not None:
        cand = np.bincount(cur_label, weights=np.asarray(candidates, bool), minlength=count + 1)
        proposed_ids[ids] = (cand[ids] >= 5) | (cand[ids] >= n_cur[ids] / 3)
    if len(ids) == 0:
        return RigidResult(velocity, dynamic, 0, 0, 0, loose, body)

    pv = None if proposed_velocity is None else np.asarray(proposed_velocity)  # once, not per cluster
    fitted = accepted = 0
    max_shift = c.max_speed_mps * dt_s
    for k in ids:
        ci = cur_order[cur_starts[k]:cur_starts[k + 1]]
        pi = prev_order[prev_starts[k]:prev_starts[k + 1]]
        cp, pp = curr_xyz[ci], prev[pi]
        ext = cp[:, :2].max(axis=0) - cp[:, :2].min(axis=0)
        if float(np.hypot(*ext)) > c.max_extent_m or float(cur_h[ci].min()) > c.max_bottom_m:
            continue
        # Each cluster's samples are its own: its fit does not depend on which others were fitted.
        rng = np.random.default_rng((c.seed, int(k)))
        # The quick "already still" test: the share of a sample of the current points farther
        # than still_m from the cluster's previous ones.
        pp_tree = cKDTree(pp)
        probe = cp if len(cp) <= 400 else cp[rng.choice(len(cp), 400, replace=False)]
        d0, _ = pp_tree.query(probe, k=1, distance_upper_bound=c.still_m)
        proposed = bool(proposed_ids[k])
        far = float(np.mean(~np.isfinite(d0)))
        slow = far < (c.proposal_still_fraction if proposed else c.still_fraction)
        if slow and float(cur_h[ci].max()) < c.slow_min_height_m:
            continue
        fitted += 1
        # A slow cluster's points are within still_m of the last sweep's: so is its motion.
        reach = c.still_m if slow else max_shift
        hyps = [_vote(cp, pp, c, reach, rng)]
        if proposed and pv is not None:
            v_net = pv[ci].astype(np.float64).mean(axis=0)
            t_net = np.array([v_net[0] * dt_s, v_net[1] * dt_s, 0.0])
            # One near the vote starts ICP in the same basin: not a second hypothesis.
            if hyps[0] is None or np.linalg.norm(t_net[:2] - hyps[0][:2]) > 2 * c.vote_bin_m:
                hyps.append(t_net)
        # Every hypothesis is scored on the same sample of the cluster's current points.
        cs = cp if len(cp) <= c.score_points else cp[rng.choice(len(cp), c.score_points,
                                                                 replace=False)]
        cs = cs.astype(np.float64)  # once for every hypothesis's score
        score0, in0 = _score(cs, pp_tree, None, c)
        best, best_score, best_in = None, np.inf, 0.0
        icp = _Icp(cp, pp, c)
        centre = icp.centre
        for t in hyps:
            if t is None or not np.all(np.isfinite(t)):
                continue
            planar = _planar(0.0, t)
            if np.linalg.norm(t[:2]) > reach:
                continue
            s, inl = _score(cs, pp_tree, planar, c)
            if s < best_score:
                best, best_score, best_in = planar, s, inl
            if slow and s > c.slow_icp_ratio * score0:
                continue  # a slow cluster's vote that barely beats zero motion: no ICP from it
            T = icp(t)
            if T is None or np.linalg.norm(_shift(T, centre)) > reach:
                continue
            s, inl = _score(cs, pp_tree, T, c)
            if s < best_score:
                best, best_score, best_in = T, s, inl
        if best is None:
            continue
        yaw = np.degrees(abs(np.arctan2(best[1, 0], best[0, 0])))
        ratio, gain, least = ((c.slow_ratio, c.slow_gain, c.min_inliers) if slow else
                              (c.proposal_ratio, c.proposal_gain, c.proposal_min_inliers)
                              if proposed else (c.accept_ratio, c.accept_gain, c.min_inliers))
        shift = float(np.linalg.norm(_shift(best, centre)))
        half = 0.5 * float(np.hypot(*ext))
        shape_ok = (yaw <= c.max_yaw_deg and shift <= max_shift
                    and (half < 1.0 or np.radians(yaw) * c.min_turn_radius_m <= shift))
        strict_ok = (shape_ok and best_score <= ratio * score0 and best_in - in0 >= gain
                     and best_in >= least)
        if not (strict_ok or (shape_ok and not proposed and best_score <= score0
                              and best_in >= in0)):
            continue
        # Where each current point was one sweep ago under the cluster's motion: flow / dt.
        back = transform_points(np.linalg.inv(best), cp.astype(np.float64))
        v = ((cp[:, :2] - back[:, :2]) / dt_s).astype(np.float32)
        if float(np.hypot(*v.mean(axis=0))) < c.min_speed_mps:
            continue
        moves = np.ones(len(ci), bool)
        if c.trim_static_points:
            # A point that only zero motion explains (a wall, a parked car joined to the mover's
            # cluster) stays static; one that both explain (a side sliding along itself) moves.
            d_zero, _ = pp_tree.query(cp, k=1, distance_upper_bound=c.inlier_m)
            d_moved, _ = pp_tree.query(back, k=1, distance_upper_bound=c.inlier_m)
            moves = ~(np.isfinite(d_zero) & ~np.isfinite(d_moved))
        loose[ci[moves]] = True
        if strict_ok:
            accepted += 1
            velocity[ci[moves]] = v[moves]
            dynamic[ci[moves]] = True
            body[ci[moves]] = accepted
    return RigidResult(velocity, dynamic, len(ids), fitted, accepted, loose, body)


_EIGHT = np.ones((3, 3), bool)


def _split_long(labels: np.ndarray, count: int, occupied: np.ndarray,
                max_cells: float) -> tuple[np.ndarray, int]:
    """`labels` with each component whose bounding box is longer than `max_cells` (diagonal)
    relabelled by the 8-connected components of its undilated `occupied` cells: a walker beside
    a facade, or a car beside a parked row, that the dilation joined to them."""
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None or np.hypot(*[s.stop - s.start for s in box]) <= max_cells:
            continue
        mine = labels[box] == k
        sub, n = ndimage.label(occupied[box] & mine, structure=_EIGHT)
        view = labels[box]
        view[mine] = np.where(sub[mine] > 0, sub[mine] + count, 0)
        count += n
    return labels, count


def _dilate(mask: np.ndarray, k: int) -> np.ndarray:
    """(H, W) bool grown by `k` cells in every direction (a (2k+1)^2 square), by shifted ORs
    (~1 ms on 400 x 400; scipy's binary_dilation ~13 ms)."""
    out = mask.copy()
    for _ in range(k):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        wide = grown.copy()
        wide[:, 1:] |= grown[:, :-1]
        wide[:, :-1] |= grown[:, 1:]
        out = wide
    return out


def _vote(cp: np.ndarray, pp: np.ndarray, c: RigidConfig, max_shift: float,
          rng: np.random.Generator) -> np.ndarray | None:
    """The xy translation most point pairs agree on: the peak of the 2-D histogram of every
    displacement from a sample of previous points to a sample of current ones, then the mean
    displacement of the pairs in the peak's 3 x 3 bins (sub-bin precision). (3,) or None."""
    a = cp if len(cp) <= c.vote_points else cp[rng.choice(len(cp), c.vote_points, replace=False)]
    b = pp if len(pp) <= c.vote_points else pp[rng.choice(len(pp), c.vote_points, replace=False)]
    # Column by column (axis reductions of an (N, 2) array are strided and slow).
    dx = (a[None, :, 0] - b[:, None, 0]).ravel()  # (Nb * Na,)
    dy = (a[None, :, 1] - b[:, None, 1]).ravel()
    near = (np.abs(dx) <= max_shift) & (np.abs(dy) <= max_shift)
    if not near.any():
        return None
    d = np.stack([dx[near], dy[near]], axis=1)
    nb = int(np.ceil(max_shift / c.vote_bin_m))
    ij = np.floor(d / c.vote_bin_m).astype(np.int64) + nb
    side = 2 * nb + 1
    ij = np.clip(ij, 0, side - 1)
    hist = np.bincount(ij[:, 0] * side + ij[:, 1], minlength=side * side).reshape(side, side)
    hist = ndimage.uniform_filter(hist.astype(np.float32), size=3, mode="constant")
    pi, pj = np.unravel_index(int(np.argmax(hist)), hist.shape)
    near = (np.abs(ij[:, 0] - pi) <= 1) & (np.abs(ij[:, 1] - pj) <= 1)
    t = d[near].mean(axis=0)
    return np.array([t[0], t[1], 0.0])


class _Icp:
    """Point-to-point ICP of a cluster's previous points onto its current ones (`small_gicp`),
    from a translation: both clouds are voxelised, and the target's tree built, once a cluster
    for all its hypotheses. The fit runs about the cluster's centre (`centre`): about the sensor
    a turn of 2 degrees moves a cluster 30 m away by a metre more than its own motion, and every
    fit with a turn far from the sensor would be dropped as wandering."""

    def __init__(self, cp: np.ndarray, pp: np.ndarray, c: RigidConfig) -> None:
        self._cp, self._pp, self._c = cp, pp, c
        self.centre = cp.mean(axis=0).astype(np.float64)
        self._ok = None  # the clouds are voxelised at the first fit (many clusters need none)

    def _prepare(self) -> None:
        import small_gicp

        c, self._sg = self._c, small_gicp
        self._target = small_gicp.voxelgrid_sampling(
            np.ascontiguousarray(self._cp - self.centre, np.float64), c.icp_voxel_m)
        self._source = small_gicp.voxelgrid_sampling(
            np.ascontiguousarray(self._pp - self.centre, np.float64), c.icp_voxel_m)
        self._ok = min(self._target.size(), self._source.size()) >= _ICP_MIN_POINTS
        self._tree = small_gicp.KdTree(self._target) if self._ok else None

    def __call__(self, t: np.ndarray) -> np.ndarray | None:
        """The fit from the translation `t`, keeping only yaw and the planar shift (a mover turns
        about z and keeps its height). None (keep `t`) for clusters of fewer than
        `_ICP_MIN_POINTS` voxels and for a result that wanders more than
        `icp_max_correspondence_m` from `t` (the shift of the cluster's centre). The result
        is in the sensor frame."""
        if self._ok is None:
            self._prepare()
        if not self._ok:
            return None
        c = self._c
        init = np.eye(4)
        init[:3, 3] = t
        res = self._sg.align(self._target, self._source, self._tree, init,
                             registration_type="ICP",
                             max_correspondence_distance=c.icp_max_correspondence_m,
                             num_threads=1, max_iterations=c.icp_iterations)
        T = np.asarray(res.T_target_source)
        if not np.all(np.isfinite(T)) or \
                np.linalg.norm(T[:2, 3] - init[:2, 3]) > c.icp_max_correspondence_m:
            return None
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        rot = _planar(yaw, (0.0, 0.0))[:2, :2]
        return _planar(yaw, T[:2, 3] + self.centre[:2] - rot @ self.centre[:2])


def _shift(T: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(2,) how far the planar motion T moves the point `centre` (the cluster's): a turn about
    the sensor moves a far cluster more than its own motion does."""
    return T[:2, :2] @ centre[:2] + T[:2, 3] - centre[:2]


def _planar(yaw: float, t_xy) -> np.ndarray:
    """4x4: a rotation by `yaw` about z, then the shift (tx, ty, 0)."""
    out = np.eye(4)
    out[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    out[:2, 3] = np.asarray(t_xy)[:2]
    return out


_ICP_MIN_POINTS = 30  # small_gicp warns on (and cannot constrain) smaller clouds


def _score(cp: np.ndarray, pp_tree: cKDTree, T: np.ndarray | None,
           c: RigidConfig) -> tuple[float, float]:
    """How well the motion T explains the cluster: the mean distance, capped at `score_cap_m`,
    from each current point to the nearest previous point moved by T (T maps previous points
    forward, so current points are moved back by T^-1), and the share within `inlier_m`.
    `cp` (N, 3) float64; T None is zero motion (the points as they are: what the identity
    transform gives, exactly)."""
    back = cp if T is None else transform_points(np.linalg.inv(T), cp)
    d, _ = pp_tree.query(back, k=1, distance_upper_bound=c.score_cap_m)
    return float(np.minimum(d, c.score_cap_m).mean()), float(np.mean(d <= c.inlier_m))
