"""Long-vehicle augmentation: labelled moving cars made longer, wider and taller, so that the
training labels also hold vehicles of truck and bus size.

The paper's point is that AMDNet finds movers of classes its labels never had. Ours are labelled
on cars and pedestrians only, and the benchmark's trucks and buses (6.5-13 m, 2.5-3 m tall) are
most of its unseen-class error: a car is 3.8-5 m, so the network never learns to carry a
motion seen at an object's ends across 50 cells of a flat, featureless side. This augmentation
makes such objects out of the cars of the training logs, in every sweep of a sequence alike.

An object is extended along one of its box axes by cutting it at the box's mid-plane and moving
the far part out by `gap`; the gap is filled with copies of the slice just below the cut (a
door-and-roof section for a car's length), so the surface keeps its point density and its ends
keep their shape (a cab, a tail). Along the length the object is re-centred (both ends move out
by gap / 2); along the height only the top moves up (the wheels stay on the road). It is done in
the box's frame, so the motion of the new points is the box's rigid motion, and the same gaps in
every sweep give the same new shape in every sweep: the labels (the enlarged boxes, with the
same velocity and yaw rate) stay exact. Points of other things inside the new volume (not the
road under it) are dropped, as the larger body would hide or displace them; occlusion behind the
larger body is not simulated.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from readers.transforms import from_xyz_yaw, invert, transform_points
from workbench.errors import ConfigError
from workbench.labels import LabelBoxes
from workbench.train.augment import SequenceSample

__all__ = ["StretchConfig", "stretch_vehicles"]


@dataclass(frozen=True)
class StretchConfig:
    """`prob`: chance that each eligible box (moving faster than `min_speed_mps`, at least
    `min_length_m` long, in every sweep of the sequence) is extended; the new length, width and
    height are drawn uniformly from the ranges (m; a dimension already above its range is kept).
    `slice_m`: the width of the copied slice. `ground_m`: points this close to the box bottom
    (the road) are neither moved nor dropped."""

    prob: float = 0.0
    length_m: tuple[float, float] = (6.0, 13.0)
    width_m: tuple[float, float] = (2.0, 2.6)
    height_m: tuple[float, float] = (1.8, 3.2)
    min_length_m: float = 3.0
    min_speed_mps: float = 0.8
    slice_m: float = 0.4
    ground_m: float = 0.15

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ConfigError(f"stretch prob must be in [0, 1], got {self.prob}")
        for name in ("length_m", "width_m", "height_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(f"stretch {name} must be 0 < lo <= hi, got {(lo, hi)}")
        if not self.slice_m > 0 or self.ground_m < 0:
            raise ConfigError(f"stretch slice_m must be > 0 and ground_m >= 0, got "
                              f"{self.slice_m}, {self.ground_m}")


def stretch_vehicles(sample: SequenceSample, boxes: list[LabelBoxes], ids: list[np.ndarray],
                     rng: np.random.Generator, config: StretchConfig) -> SequenceSample:
    """`sample` with some of its moving vehicles extended (see the module docstring).

    boxes[t] / ids[t]: the label boxes of every sweep t of the sample (in its sensor frame) and
    their track ids; the sample's own labelled boxes are the last `label_sweeps` of them, in the
    same order. Rows of the unchanged points keep their values and order; new rows are appended
    (not ignored: a label box covers them) and dropped rows leave the ignore flags with them.
    """
    T = len(sample.points)
    if config.prob <= 0 or len(boxes) != T:
        return sample
    common = set(ids[0].tolist())
    for t in range(1, T):
        common &= set(ids[t].tolist())
    last = boxes[-1]
    speed = np.hypot(*last.velocity.T)
    chosen = {}
    for j, i in enumerate(ids[-1].tolist()):
        if (i in common and speed[j] > config.min_speed_mps
                and last.size[j, 0] >= config.min_length_m and rng.random() < config.prob):
            size = last.size[j]
            new = np.array([rng.uniform(*config.length_m), rng.uniform(*config.width_m),
                            rng.uniform(*config.height_m)])
            chosen[i] = np.maximum(new - size, 0.0)  # gaps along length, width, height
    if not chosen:
        return sample

    points, new_boxes = [], []
    k = sample.label_sweeps
    ignore = [None] * (T - k) + [*sample.earlier_ignore, sample.ignore_points]
    for t in range(T):
        b = boxes[t]
        p, keep_mask, extra = sample.points[t], np.ones(len(sample.points[t]), bool), []
        center, size = b.center.copy(), b.size.copy()
        for j, i in enumerate(ids[t].tolist()):
            gaps = chosen.get(i)
            if gaps is None:
                continue
            own, inside_new, moved = _extend(p, b.center[j], b.size[j], b.yaw[j], gaps, config)
            keep_mask &= ~(inside_new & ~own)  # others' points inside the new body
            if not extra:
                p = p.copy()  # once a sweep; the sample's own arrays stay as they are
            p[own] = moved[:int(own.sum())]
            extra.append(moved[int(own.sum()):])
            size[j] = b.size[j] + gaps
            center[j, 2] = b.center[j, 2] + gaps[2] / 2
        if extra or not keep_mask.all():
            p = np.concatenate([p[keep_mask], *extra]) if extra else p[keep_mask]
            if ignore[t] is not None:
                n_new = sum(len(e) for e in extra)
                ignore[t] = np.concatenate([ignore[t][keep_mask], np.zeros(n_new, bool)])
        points.append(p)
        new_boxes.append(replace(b, center=center, size=size))
    return replace(sample, points=tuple(points), boxes=new_boxes[-1],
                   earlier_boxes=tuple(new_boxes[T - k:T - 1]),
                   ignore_points=ignore[-1], earlier_ignore=tuple(ignore[T - k:T - 1]))


def _extend(p: np.ndarray, center: np.ndarray, size: np.ndarray, yaw: float, gaps: np.ndarray,
            config: StretchConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows of the object's own points, rows inside the extended box above the road, the own
    points moved followed by the new ones) for one box of one sweep; the new rows copy the
    feature columns of the points they repeat."""
    sensor_from_box = from_xyz_yaw(*center, yaw)
    local = transform_points(invert(sensor_from_box), p[:, :3].astype(np.float64))
    half = size / 2
    above_road = local[:, 2] > -half[2] + config.ground_m
    margin = np.array([0.2, 0.2, 0.2])
    own = (np.abs(local) <= half + margin).all(axis=1) & above_road
    new_half = half + gaps / 2
    new_center_z = gaps[2] / 2
    inside_new = ((np.abs(local[:, 0]) <= new_half[0] + margin[0])
                  & (np.abs(local[:, 1]) <= new_half[1] + margin[1])
                  & (np.abs(local[:, 2] - new_center_z) <= new_half[2] + margin[2]) & above_road)

    obj = local[own]
    feats = p[own, 3:]
    # Length and width: cut at the mid-plane, far side out by the gap, re-centred; height: the
    # top half up by the gap, the bottom stays.
    for axis, centred in ((0, True), (1, True), (2, False)):
        obj, feats = _split_fill(obj, feats, axis, gaps[axis], config.slice_m, centred)
    # The moved own points first (their rows stay), then the copies.
    moved = np.concatenate([transform_points(sensor_from_box, obj).astype(p.dtype), feats], axis=1)
    return own, inside_new, moved


def _split_fill(obj: np.ndarray, feats: np.ndarray, axis: int, gap: float, slice_m: float,
                centred: bool) -> tuple[np.ndarray, np.ndarray]:
    """Points above the mid-plane of `axis` move out by `gap`; copies of the slice just below it
    fill the gap. The original rows come first in the same order, the copies after them."""
    if gap <= 0 or not len(obj):
        return obj, feats
    out = obj.copy()
    out[obj[:, axis] > 0, axis] += gap
    band = (obj[:, axis] > -slice_m) & (obj[:, axis] <= 0)
    b_obj, b_feats = obj[band], feats[band]
    pieces, piece_feats = [out], [feats]
    for m in range(1, int(np.ceil(gap / slice_m)) + 1):
        fits = b_obj[:, axis] + m * slice_m <= gap
        piece = b_obj[fits].copy()
        piece[:, axis] += m * slice_m
        pieces.append(piece)
        piece_feats.append(b_feats[fits])
    out, feats = np.concatenate(pieces), np.concatenate(piece_feats)
    if centred:
        out[:, axis] -= gap / 2
    return out, feats
