"""Ground truth derived from tracked cuboids: per-point rigid flow, box velocities, ground flags.

Pure numpy; dataset-agnostic (the Argoverse 2 importer feeds it). The derivation follows the
Argoverse 2 scene-flow devkit: a point inside a tracked box (box grown by 0.2 m in length and
width, the devkit's `BOUNDING_BOX_EXPANSION`) moves with that box's rigid motion between the two
timestamps, every other point is static in the world frame. Points of a box whose track has no
box at the second timestamp get no flow (`valid = False`), as in the devkit.

Convention: poses are `world_from_ego` (4, 4) float64; boxes are in the ego frame of their own
timestamp; velocities are m/s over the ground, expressed in the axes of the ego frame at t0.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from readers.transforms import invert

__all__ = [
    "BOX_EXPANSION_M",
    "Cuboids",
    "GroundRaster",
    "PointFlow",
    "box_flow",
    "ground_flags",
    "points_in_boxes",
    "track_velocities",
]

BOX_EXPANSION_M = 0.2  # AV2 devkit: "the bounding boxes are a little too tight sometimes"


@dataclass(frozen=True)
class Cuboids:
    """The boxes of one timestamp.

    `ids` (M,) int64 unique track ids; `ego_from_box` (M, 4, 4) float64 maps box coordinates
    (origin at the box centre, x along its length) into the ego frame; `size_m` (M, 3) is
    length, width, height; `class_id` (M,) uint16 indexes `readers.groundtruth.CLASSES`.
    """

    ids: np.ndarray
    ego_from_box: np.ndarray
    size_m: np.ndarray
    class_id: np.ndarray

    def __post_init__(self) -> None:
        m = len(self.ids)
        assert self.ego_from_box.shape == (m, 4, 4) and self.size_m.shape == (m, 3), (
            self.ego_from_box.shape, self.size_m.shape)
        assert self.class_id.shape == (m,)
        assert len(np.unique(self.ids)) == m, "track ids must be unique within a timestamp"

    def __len__(self) -> int:
        return len(self.ids)


class PointFlow(NamedTuple):
    velocity: np.ndarray  # (N, 3) float32 m/s over the ground, ego axes at t0; NaN where invalid
    instance_id: np.ndarray  # (N,) int32 track id, -1 = static world
    class_id: np.ndarray  # (N,) uint16, 0 = background
    valid: np.ndarray  # (N,) bool


def points_in_boxes(xyz: np.ndarray, boxes: Cuboids, *, expand_m: float = 0.0) -> np.ndarray:
    """(N,) int64 index into `boxes` of the box holding each point of `xyz` (N, 3), -1 for none.

    Length and width grow by `expand_m` (height does not). Where boxes overlap the later wins.
    """
    out = np.full(len(xyz), -1, dtype=np.int64)
    if len(boxes) == 0 or len(xyz) == 0:
        return out
    half = (boxes.size_m + np.array([expand_m, expand_m, 0.0])) / 2  # (M, 3)
    centres = boxes.ego_from_box[:, :3, 3]
    # Candidates within each box's circumscribed sphere, then the exact test in box axes.
    candidates = cKDTree(xyz).query_ball_point(centres, np.linalg.norm(half, axis=1))
    for j, near in enumerate(candidates):  # loop over boxes (tens), vectorised over points
        near = np.sort(np.asarray(near, dtype=np.int64))
        local = (xyz[near] - centres[j]) @ boxes.ego_from_box[j, :3, :3]  # R^T (p - c)
        out[near[np.all(np.abs(local) <= half[j], axis=1)]] = j
    return out


def box_flow(
    xyz: np.ndarray, boxes_t0: Cuboids, boxes_t1: Cuboids, world_from_ego_t0: np.ndarray,
    world_from_ego_t1: np.ndarray, dt_s: float, *, expand_m: float = BOX_EXPANSION_M,
) -> PointFlow:
    """Per-point ground-truth velocity of the sweep `xyz` (N, 3) taken at t0 (ego frame at t0).

    A point p inside box j (ego0_from_box0 = B0, same track ego1_from_box1 = B1) moves to
    `ego0_from_ego1 @ B1 @ inv(B0) @ p` at t1 = t0 + dt_s; its velocity is that displacement /
    dt_s, in ego-t0 axes and over the ground (the ego's own motion is not in it). Points outside
    every box are static in the world: velocity 0. `dt_s` may be negative (backward difference).
    """
    assert xyz.ndim == 2 and xyz.shape[1] == 3, xyz.shape
    assert dt_s != 0
    n = len(xyz)
    velocity = np.zeros((n, 3), dtype=np.float64)
    instance_id = np.full(n, -1, dtype=np.int32)
    class_id = np.zeros(n, dtype=np.uint16)
    valid = np.ones(n, dtype=bool)
    box_of = points_in_boxes(xyz, boxes_t0, expand_m=expand_m)
    ego0_from_ego1 = invert(world_from_ego_t0) @ world_from_ego_t1
    row_t1 = {int(i): k for k, i in enumerate(boxes_t1.ids)}
    for j in np.unique(box_of[box_of >= 0]):
        sel = box_of == j
        track = int(boxes_t0.ids[j])
        instance_id[sel] = track
        class_id[sel] = boxes_t0.class_id[j]
        k = row_t1.get(track)
        if k is None:
            valid[sel] = False
            velocity[sel] = np.nan
            continue
        ego0_from_ego0_moved = (ego0_from_ego1 @ boxes_t1.ego_from_box[k]
                                @ invert(boxes_t0.ego_from_box[j]))
        p = xyz[sel].astype(np.float64)
        moved = p @ ego0_from_ego0_moved[:3, :3].T + ego0_from_ego0_moved[:3, 3]
        velocity[sel] = (moved - p) / dt_s
    return PointFlow(velocity.astype(np.float32), instance_id, class_id, valid)


def track_velocities(
    times_ns: np.ndarray, boxes: list[Cuboids], world_from_ego: np.ndarray,
) -> list[np.ndarray]:
    """Each box's velocity by central difference of its track's centres in the world frame.

    `times_ns` (K,) increasing, `boxes[k]` the boxes at `times_ns[k]`, `world_from_ego` (K, 4, 4).
    Returns per k an (M_k, 3) float64 array in m/s over the ground, in the ego axes at
    `times_ns[k]`. The track's previous and next observations are used (one-sided at its ends);
    a track seen once gets NaN.
    """
    ids = np.concatenate([b.ids for b in boxes]).astype(np.int64)
    step = np.concatenate([np.full(len(b), k) for k, b in enumerate(boxes)]).astype(np.int64)
    centre_ego = np.concatenate([b.ego_from_box[:, :3, 3] for b in boxes]).reshape(-1, 3)
    rot = world_from_ego[step, :3, :3]  # (O, 3, 3)
    centre_world = np.einsum("oij,oj->oi", rot, centre_ego) + world_from_ego[step, :3, 3]
    order = np.lexsort((step, ids))  # by track, then time
    same_prev = np.r_[False, ids[order][1:] == ids[order][:-1]]
    same_next = np.r_[ids[order][:-1] == ids[order][1:], False]
    pos = np.arange(len(order))
    prev = order[np.where(same_prev, pos - 1, pos)]
    nxt = order[np.where(same_next, pos + 1, pos)]
    t_s = np.asarray(times_ns, dtype=np.int64)[step] * 1e-9
    vel_world = np.full((len(ids), 3), np.nan)
    dt = t_s[nxt] - t_s[prev]
    ok = dt != 0
    vel_world[order[ok]] = (centre_world[nxt[ok]] - centre_world[prev[ok]]) / dt[ok, None]
    vel_ego = np.einsum("oji,oj->oi", rot, vel_world)  # R^T v: world axes -> ego axes
    return np.split(vel_ego, np.cumsum([len(b) for b in boxes])[:-1])


@dataclass(frozen=True)
class GroundRaster:
    """A ground-height raster of the world (city) frame: `pixel = scale * (R @ xy + t)`.

    `height_m` (H, W) float32 (NaN = unknown), row = pixel y, column = pixel x.
    """

    height_m: np.ndarray
    rotation: np.ndarray  # (2, 2)
    translation: np.ndarray  # (2,)
    scale: float

    def height_at(self, xy_world: np.ndarray) -> np.ndarray:
        """(N,) ground height at world xy (N, 2); NaN outside the raster or where unknown."""
        pix = self.scale * (xy_world @ self.rotation.T + self.translation)
        pix = np.round(pix).astype(np.int64)
        h, w = self.height_m.shape
        inside = (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
        out = np.full(len(xy_world), np.nan, dtype=np.float32)
        out[inside] = self.height_m[pix[inside, 1], pix[inside, 0]]
        return out


def ground_flags(xyz_ego: np.ndarray, world_from_ego: np.ndarray, raster: GroundRaster, *,
                 threshold_m: float = 0.3) -> np.ndarray:
    """(N,) bool: the point is within `threshold_m` of (or below) the ground; False if unknown."""
    world = xyz_ego.astype(np.float64) @ world_from_ego[:3, :3].T + world_from_ego[:3, 3]
    with np.errstate(invalid="ignore"):
        return world[:, 2] - raster.height_at(world[:, :2]) <= threshold_m
