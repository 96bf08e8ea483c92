"""Scene-flow metrics, pointwise: the paper's EPE / EPE-dynamic / AP and today's Threeway EPE and
dynamic normalised EPE, accumulated sweep by sweep in `FlowStats`.

Convention:
- Flow is displacement over one sweep period: `flow = velocity * period_s` (m). Predictions have
  z-flow 0 (the grid predicts vx, vy only); ground truth keeps its vz. Velocities are m/s over the
  ground in the sweep's sensor axes, so "dynamic" needs no further ego-motion compensation.
- EPE is the 3D end-point error |flow_pred - flow_gt| in m.
- The paper's dynamic split: |flow_gt| > 0.08 m (0.8 m/s at 0.1 s, the label threshold theta).
  AP ranks the points by predicted speed against that split.
- Threeway EPE (Argoverse 2 scene-flow devkit): the mean of foreground-dynamic, foreground-static
  and background-static EPE; dynamic = |v_gt| >= 0.5 m/s, foreground = a point of an object
  (instance_id >= 0). Background points that move are in none of the three.
- Dynamic normalised EPE (Argoverse 2 2024 challenge, Khatri et al. 2024, "I Can't Believe It's
  Not Scene Flow!"): per class, speed buckets 0.4 m/s wide from 0 to 20 m/s plus one bucket for
  everything faster; bucket 0 ([0, 0.4) m/s) is "static" and keeps its raw EPE; each dynamic
  bucket's error is its mean EPE divided by its mean |flow_gt|; a class's dynamic error is the
  mean over its non-empty dynamic buckets, and the metric is the mean over the classes that have
  one. Simplification: our `CLASSES` stand in for the challenge's meta-classes (CAR,
  OTHER_VEHICLES, PEDESTRIAN, WHEELED_VRU), and points are pooled over all sweeps before
  averaging (the devkit's count-weighted frame averages give the same number).

AP is computed from histograms of the predicted speed quantised to float16 (65536 bins, exact in
the ranking of float16 values), so that memory stays flat over long benchmarks; it equals
`sklearn.metrics.average_precision_score` whenever the scores are float16-representable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from readers.groundtruth import CLASSES, LABELLED_CLASSES
from workbench.errors import InputError

__all__ = [
    "MetricsConfig",
    "FlowStats",
    "point_flow",
    "endpoint_error",
    "region_mask",
    "estimate_road",
    "class_group",
]

_NBINS = 1 << 16  # float16 bit patterns: for values >= 0 their order is the order of the values
_FD, _FS, _BS = 0, 1, 2  # threeway categories


@dataclass(frozen=True)
class MetricsConfig:
    """What the metrics measure. The defaults are the paper's and the Argoverse 2 2024 protocol's."""

    period_s: float = 0.1  # flow = velocity * period
    x_range_m: tuple[float, float] = (0.0, 40.0)  # open intervals, sensor frame
    y_range_m: tuple[float, float] = (-40.0, 40.0)
    road_height_m: float = 0.1  # "without road": points less than this above the ground dropped
    dynamic_flow_m: float = 0.08  # paper: EPE-dynamic and the AP split, |flow_gt| > this
    threeway_dynamic_mps: float = 0.5
    bucket_width_mps: float = 0.4
    bucket_max_mps: float = 20.0

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise InputError(f"period_s must be > 0, got {self.period_s}")
        n = self.bucket_max_mps / self.bucket_width_mps
        if not (self.bucket_width_mps > 0 and abs(n - round(n)) < 1e-6 and n >= 1):
            raise InputError(f"bucket_max_mps ({self.bucket_max_mps}) must be a positive multiple "
                             f"of bucket_width_mps ({self.bucket_width_mps})")

    @property
    def num_buckets(self) -> int:
        """Finite buckets plus the overflow bucket."""
        return round(self.bucket_max_mps / self.bucket_width_mps) + 1

    def bucket_edges_mps(self) -> np.ndarray:
        """(num_buckets + 1,) edges in m/s, the last one inf."""
        finite = np.arange(self.num_buckets) * self.bucket_width_mps
        return np.append(finite, np.inf)


def point_flow(velocity: np.ndarray, period_s: float) -> np.ndarray:
    """(N, 2) or (N, 3) velocity m/s -> (N, 3) float64 flow m over one period (2D input: z = 0)."""
    v = np.asarray(velocity, np.float64)
    if v.ndim != 2 or v.shape[1] not in (2, 3):
        raise InputError(f"velocity must be (N, 2) or (N, 3), got shape {v.shape}")
    if v.shape[1] == 2:
        v = np.concatenate([v, np.zeros((len(v), 1))], axis=1)
    return v * period_s


def endpoint_error(pred_flow: np.ndarray, gt_flow: np.ndarray) -> np.ndarray:
    """(N, 3), (N, 3) -> (N,) |pred - gt| in m."""
    if pred_flow.shape != gt_flow.shape:
        raise InputError(f"pred and gt flow shapes differ: {pred_flow.shape} vs {gt_flow.shape}")
    return np.linalg.norm(pred_flow - gt_flow, axis=1)


def region_mask(xy: np.ndarray, config: MetricsConfig) -> np.ndarray:
    """(N, 2+) sensor-frame points -> (N,) bool inside the open box x_range x y_range."""
    (x0, x1), (y0, y1) = config.x_range_m, config.y_range_m
    x, y = xy[:, 0], xy[:, 1]
    return (x > x0) & (x < x1) & (y > y0) & (y < y1)


def estimate_road(xyz: np.ndarray, road_height_m: float, cell_m: float = 1.0) -> np.ndarray:
    """(N, 3) sensor-frame points -> (N,) bool "road": less than `road_height_m` above a min-z
    height map (per `cell_m` cell, the lowest point within its 3 x 3 neighbourhood)."""
    from scipy.ndimage import minimum_filter

    if len(xyz) == 0:
        return np.zeros(0, bool)
    ij = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    ij -= ij.min(axis=0)
    H, W = ij.max(axis=0) + 1
    height = np.full(H * W, np.inf)
    np.minimum.at(height, ij[:, 0] * W + ij[:, 1], xyz[:, 2].astype(np.float64))
    # A cell that only saw an object (a roof, a wall's top) borrows the ground seen next to it.
    height = minimum_filter(height.reshape(H, W), size=3, mode="nearest")
    return xyz[:, 2] - height[ij[:, 0], ij[:, 1]] < road_height_m


def class_group(name: str) -> str:
    """'background', 'seen' (in the training labels, `LABELLED_CLASSES`) or 'unseen'."""
    if name == "background":
        return "background"
    return "seen" if name in LABELLED_CLASSES else "unseen"


class FlowStats:
    """Sufficient statistics of one method on one point set, added to sweep by sweep.

    Per (class, speed bucket): count, sum of EPE, sum of |flow_gt|; per (class, paper split):
    count and EPE sum; per threeway category: count and EPE sum; per float16 predicted speed:
    dynamic and static counts (for AP and the precision-recall curve).
    """

    def __init__(self, config: MetricsConfig = MetricsConfig()) -> None:
        self.config = config
        C, B = len(CLASSES), config.num_buckets
        self.bucket_count = np.zeros((C, B), np.int64)
        self.bucket_epe = np.zeros((C, B))
        self.bucket_gt = np.zeros((C, B))
        self.split_count = np.zeros((C, 2), np.int64)  # [:, 0] static, [:, 1] dynamic (paper)
        self.split_epe = np.zeros((C, 2))
        self.threeway_count = np.zeros(3, np.int64)
        self.threeway_epe = np.zeros(3)
        self.ap_dynamic = np.zeros(_NBINS, np.int64)
        self.ap_static = np.zeros(_NBINS, np.int64)
        # The moving/static split at `threeway_dynamic_mps` of both the labels and the predicted
        # speed: [labelled moving, predicted moving] counts, index = 2 * label + prediction.
        self.moving_split = np.zeros(4, np.int64)

    # ---- accumulation ------------------------------------------------------------------------
    def add(self, pred_flow: np.ndarray, gt_flow: np.ndarray, class_id: np.ndarray,
            instance_id: np.ndarray) -> None:
        """One sweep's points (already masked): (N, 3) flows in m, (N,) class and instance ids."""
        n = len(gt_flow)
        if not (len(pred_flow) == len(class_id) == len(instance_id) == n):
            raise InputError(f"point arrays disagree in length: pred {len(pred_flow)}, gt {n}, "
                             f"class {len(class_id)}, instance {len(instance_id)}")
        if n == 0:
            return
        cls = np.asarray(class_id, np.int64)
        if cls.min() < 0 or cls.max() >= len(CLASSES):
            raise InputError(f"class_id must index CLASSES (0..{len(CLASSES) - 1}), got "
                             f"{cls.min()}..{cls.max()}")
        cfg, C, B = self.config, len(CLASSES), self.config.num_buckets
        err = endpoint_error(pred_flow, gt_flow)
        gt_norm = np.linalg.norm(gt_flow, axis=1)
        gt_mps = gt_norm / cfg.period_s
        # floor() of a speed just under an edge can round up; the edges are only a binning.
        bucket = np.minimum((gt_mps / cfg.bucket_width_mps).astype(np.int64), B - 1)
        cb = cls * B + bucket
        self.bucket_count += np.bincount(cb, minlength=C * B).reshape(C, B)
        self.bucket_epe += np.bincount(cb, weights=err, minlength=C * B).reshape(C, B)
        self.bucket_gt += np.bincount(cb, weights=gt_norm, minlength=C * B).reshape(C, B)
        dynamic = gt_norm > cfg.dynamic_flow_m
        cs = cls * 2 + dynamic
        self.split_count += np.bincount(cs, minlength=C * 2).reshape(C, 2)
        self.split_epe += np.bincount(cs, weights=err, minlength=C * 2).reshape(C, 2)
        fg = np.asarray(instance_id) >= 0
        moving = gt_mps >= cfg.threeway_dynamic_mps
        cat = np.where(fg, np.where(moving, _FD, _FS), np.where(moving, -1, _BS))
        keep = cat >= 0
        self.threeway_count += np.bincount(cat[keep], minlength=3)
        self.threeway_epe += np.bincount(cat[keep], weights=err[keep], minlength=3)
        pred_moving = np.linalg.norm(pred_flow[:, :2], axis=1) / cfg.period_s >= cfg.threeway_dynamic_mps
        self.moving_split += np.bincount(2 * moving + pred_moving, minlength=4)
        pred_speed = np.linalg.norm(pred_flow[:, :2], axis=1).astype(np.float16).view(np.uint16)
        self.ap_dynamic += np.bincount(pred_speed[dynamic], minlength=_NBINS)
        self.ap_static += np.bincount(pred_speed[~dynamic], minlength=_NBINS)

    def merge(self, other: "FlowStats") -> None:
        """Add another accumulator's statistics (same config) into this one."""
        if other.config != self.config:
            raise InputError("cannot merge FlowStats computed with different MetricsConfigs")
        for name in ("bucket_count", "bucket_epe", "bucket_gt", "split_count", "split_epe",
                     "threeway_count", "threeway_epe", "ap_dynamic", "ap_static", "moving_split"):
            getattr(self, name).__iadd__(getattr(other, name))

    @property
    def num_points(self) -> int:
        return int(self.split_count.sum())

    # ---- the paper's metrics -----------------------------------------------------------------
    def epe(self) -> float:
        """Mean 3D EPE (m) over every point; NaN when empty."""
        return _ratio(self.split_epe.sum(), self.split_count.sum())

    def epe_dynamic(self) -> float:
        """Mean EPE (m) over the points with |flow_gt| > dynamic_flow_m."""
        return _ratio(self.split_epe[:, 1].sum(), self.split_count[:, 1].sum())

    def epe_static(self) -> float:
        return _ratio(self.split_epe[:, 0].sum(), self.split_count[:, 0].sum())

    def pr_curve(self) -> tuple[np.ndarray, np.ndarray]:
        """(recall, precision) at each distinct predicted speed, from the fastest down."""
        pos, neg = self.ap_dynamic[::-1], self.ap_static[::-1]  # descending speed
        seen = (pos + neg) > 0
        tp, fp = np.cumsum(pos)[seen], np.cumsum(neg)[seen]
        total = pos.sum()
        if total == 0:
            return np.zeros(0), np.zeros(0)
        return tp / total, tp / (tp + fp)

    def average_precision(self) -> float:
        """AP of the dynamic/static split ranked by predicted speed (sklearn's step-wise sum
        of precision times recall increments); NaN when no point is dynamic."""
        recall, precision = self.pr_curve()
        if len(recall) == 0:
            return float("nan")
        return float(np.sum(np.diff(recall, prepend=0.0) * precision))

    # ---- today's metrics ---------------------------------------------------------------------
    def threeway(self) -> dict[str, float]:
        """{'fg_dynamic', 'fg_static', 'bg_static', 'threeway'} EPE in m (mean of the non-empty
        parts; a part with no points is NaN and left out of the mean)."""
        parts = self.threeway_epe / np.maximum(self.threeway_count, 1)
        parts = np.where(self.threeway_count > 0, parts, np.nan)
        names = ("fg_dynamic", "fg_static", "bg_static")
        out = {k: float(v) for k, v in zip(names, parts)}
        out["threeway"] = _nanmean(parts)
        return out

    def bucket_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """((C, B) mean EPE per class and bucket, (C, B) the normalised error: bucket 0 raw EPE,
        the others EPE / mean |flow_gt|); NaN where a bucket is empty."""
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_epe = np.where(self.bucket_count > 0, self.bucket_epe / self.bucket_count, np.nan)
            norm = mean_epe.copy()
            norm[:, 1:] = self.bucket_epe[:, 1:] / self.bucket_gt[:, 1:]
            norm[:, 1:][self.bucket_count[:, 1:] == 0] = np.nan
        return mean_epe, norm

    def class_dynamic_normalized(self) -> np.ndarray:
        """(C,) each class's dynamic normalised EPE (NaN for a class with no dynamic bucket)."""
        _, norm = self.bucket_errors()
        return np.array([_nanmean(row[1:]) for row in norm])

    def dynamic_normalized_epe(self, classes: tuple[str, ...] | None = None) -> float:
        """Mean over classes (all, or those named) of their dynamic normalised EPE."""
        per = self.class_dynamic_normalized()
        if classes is not None:
            per = per[[CLASSES.index(c) for c in classes]]
        return _nanmean(per)

    def static_normalized_epe(self) -> float:
        """Mean over classes of their static-bucket EPE (the challenge's "static EPE")."""
        mean_epe, _ = self.bucket_errors()
        return _nanmean(mean_epe[:, 0])

    # ---- breakdowns --------------------------------------------------------------------------
    def per_class(self) -> dict[str, dict]:
        """Every class with points: count, group, EPE, EPE-dynamic, dynamic normalised EPE."""
        dyn_norm = self.class_dynamic_normalized()
        out = {}
        for c, name in enumerate(CLASSES):
            n = int(self.split_count[c].sum())
            if n == 0:
                continue
            out[name] = {
                "group": class_group(name), "points": n,
                "dynamic_points": int(self.split_count[c, 1]),
                "epe": _ratio(self.split_epe[c].sum(), n),
                "epe_dynamic": _ratio(self.split_epe[c, 1], self.split_count[c, 1]),
                "dynamic_normalized_epe": float(dyn_norm[c]),
            }
        return out

    def per_group(self) -> dict[str, dict]:
        """'seen' / 'unseen' / 'background': pooled EPE and EPE-dynamic, mean dyn-norm EPE."""
        dyn_norm = self.class_dynamic_normalized()
        out = {}
        for group in ("seen", "unseen", "background"):
            idx = [c for c, name in enumerate(CLASSES) if class_group(name) == group]
            cnt, epe = self.split_count[idx], self.split_epe[idx]
            out[group] = {
                "classes": [CLASSES[c] for c in idx if cnt[idx.index(c)].sum() > 0],
                "points": int(cnt.sum()), "dynamic_points": int(cnt[:, 1].sum()),
                "epe": _ratio(epe.sum(), cnt.sum()),
                "epe_dynamic": _ratio(epe[:, 1].sum(), cnt[:, 1].sum()),
                "dynamic_normalized_epe": _nanmean(dyn_norm[idx]),
            }
        return out

    def moving_static(self) -> dict[str, float]:
        """The moving/static split at `threeway_dynamic_mps` (labels and predicted speed alike):
        precision and recall of the points called moving, and the share of static points called
        moving (what a user sees as false motion)."""
        static_ok, static_moving, moving_missed, moving_ok = self.moving_split.tolist()
        return {"moving_precision": _ratio(moving_ok, moving_ok + static_moving),
                "moving_recall": _ratio(moving_ok, moving_ok + moving_missed),
                "static_called_moving": _ratio(static_moving, static_ok + static_moving)}

    def summary(self) -> dict:
        """Every number of this point set as a JSON-ready dict."""
        return {
            **self.moving_static(),
            "points": self.num_points, "dynamic_points": int(self.split_count[:, 1].sum()),
            "epe": self.epe(), "epe_dynamic": self.epe_dynamic(), "epe_static": self.epe_static(),
            "ap": self.average_precision(), **self.threeway(),
            "dynamic_normalized_epe": self.dynamic_normalized_epe(),
            "static_normalized_epe": self.static_normalized_epe(),
            "per_class": self.per_class(), "per_group": self.per_group(),
        }


def _ratio(num, den) -> float:
    return float(num / den) if den > 0 else float("nan")


def _nanmean(values) -> float:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("nan")
