"""Moving objects and tracks against ground-truth boxes: what annotate publishes, scored.

The point metrics say how good the velocity grid is; these say how good the boxes and track ids
that a user opens are. Per scored sweep, the published objects (annotate's confirmed tracks
with a detection in this sweep) are matched to the ground-truth movers by BEV centre distance,
then the CLEAR-MOT counts are accumulated over the sweeps of each log.

- **Ground-truth movers** of a sweep: `/gt/boxes` with a known velocity of at least
  `min_speed_mps` over the ground (the Threeway EPE's dynamic threshold), centre inside the
  eval region, and at least `min_points` LiDAR points of the sweep (fewer cannot be seen).
- **Don't-care boxes**: every other box moving at least `dont_care_mps` (a mover slower than
  the threshold, hardly seen, or just outside the region), and boxes whose velocity is unknown.
  A published object matched to one of them is neither a hit nor a false positive. Static boxes
  (parked cars) and the static world are not don't-care: an object there is a false positive.
- **Matching** (CLEAR-MOT, Bernardin & Stiefelhagen 2008): a ground-truth mover keeps last
  sweep's track when that track is published again within `match_distance_m`; the rest are
  assigned by Hungarian matching on the BEV centre distance, gated at `match_distance_m` (2 m,
  as the nuScenes detection benchmark's tightest threshold; a centre on a 12 m bus moves more
  than 1 m as its visible part changes).
- **Counts**: hits (TP), misses (FN), false positives (FP), identity switches (a mover matched to
  another track than the last one it was matched to, within the log). MOTA = 1 - (FN + FP +
  IDSW) / movers. Per ground-truth object: the distinct track ids it was matched to
  (fragmentation; 1 is perfect) and the share of its scored sweeps in which it was matched
  (mostly tracked >= 0.8, mostly lost < 0.2). Per hit: centre error (m) and velocity error
  (|v_pred - v_gt|, m/s, BEV).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from workbench.errors import ConfigError

__all__ = ["ObjectMetricsConfig", "ObjectStats", "SweepObjects", "TruthBox"]

_FAR = 1e9


@dataclass(frozen=True)
class ObjectMetricsConfig:
    match_distance_m: float = 2.0
    min_speed_mps: float = 0.5
    min_points: int = 5
    dont_care_mps: float = 0.1
    mostly_tracked: float = 0.8
    mostly_lost: float = 0.2

    def __post_init__(self) -> None:
        if not self.match_distance_m > 0:
            raise ConfigError(f"match_distance_m must be > 0, got {self.match_distance_m}")
        if not 0 <= self.dont_care_mps <= self.min_speed_mps:
            raise ConfigError(f"need 0 <= dont_care_mps <= min_speed_mps, got "
                              f"{self.dont_care_mps} and {self.min_speed_mps}")
        if self.min_points < 0:
            raise ConfigError(f"min_points must be >= 0, got {self.min_points}")


@dataclass(frozen=True)
class TruthBox:
    """One ground-truth box of a sweep, reduced to what the matching needs (sensor frame)."""

    object_id: int
    cls: str
    center_xy: tuple[float, float]
    velocity_xy: tuple[float, float] | None  # None: unknown
    points: int  # LiDAR points of the sweep inside it
    in_region: bool


@dataclass(frozen=True)
class SweepObjects:
    """The published objects of one sweep: (M, 2) centres, (M, 2) velocities, (M,) track ids."""

    center_xy: np.ndarray
    velocity_xy: np.ndarray
    track_id: np.ndarray

    @classmethod
    def from_motion_objects(cls, objects) -> "SweepObjects":
        n = len(objects)
        return cls(np.array([o.center_m[:2] for o in objects], np.float64).reshape(n, 2),
                   np.array([o.velocity_mps[:2] for o in objects], np.float64).reshape(n, 2),
                   np.array([o.track_id for o in objects], np.int64))

    def __len__(self) -> int:
        return len(self.track_id)


@dataclass
class _ObjectRecord:
    cls: str
    sweeps: int = 0
    matched: int = 0
    tracks: set = field(default_factory=set)


class ObjectStats:
    """CLEAR-MOT counts and per-hit errors, accumulated sweep by sweep (`add`), log by log
    (`new_log` between logs: identities do not carry over)."""

    def __init__(self, config: ObjectMetricsConfig = ObjectMetricsConfig()) -> None:
        self.config = config
        self.sweeps = 0
        self.tp = self.fn = self.fp = self.idsw = self.dont_care = 0
        self.center_err: list[float] = []
        self.velocity_err: list[float] = []
        self._objects: dict[tuple[int, int], _ObjectRecord] = {}
        self._last_track: dict[int, int] = {}  # gt id -> track id, this log
        self._log = 0

    def new_log(self) -> None:
        self._log += 1
        self._last_track = {}

    def movers(self, truth: list[TruthBox]) -> tuple[list[TruthBox], list[TruthBox]]:
        """(movers to find, don't-care boxes) of a sweep's ground truth."""
        cfg = self.config
        movers, dont_care = [], []
        for b in truth:
            if b.velocity_xy is None:  # not known to move, nor known to stand still
                dont_care.append(b)
                continue
            speed = math.hypot(*b.velocity_xy)
            if speed >= cfg.min_speed_mps and b.in_region and b.points >= cfg.min_points:
                movers.append(b)
            elif speed >= cfg.dont_care_mps:
                dont_care.append(b)
        return movers, dont_care

    def add(self, truth: list[TruthBox], objects: SweepObjects) -> None:
        """Score one sweep: `truth` = its boxes, `objects` = the published ones in the region."""
        cfg = self.config
        movers, dont_care = self.movers(truth)
        self.sweeps += 1
        gate = cfg.match_distance_m
        gt_xy = np.array([b.center_xy for b in movers], np.float64).reshape(-1, 2)
        dist = np.linalg.norm(gt_xy[:, None, :] - objects.center_xy[None, :, :], axis=2)
        pairs: dict[int, int] = {}  # mover index -> object index
        # Correspondences of the last sweep are kept while they hold (CLEAR-MOT).
        track_col = {int(t): j for j, t in enumerate(objects.track_id)}
        for i, b in enumerate(movers):
            j = track_col.get(self._last_track.get(b.object_id, -1))
            if j is not None and dist[i, j] <= gate and j not in pairs.values():
                pairs[i] = j
        free_g = [i for i in range(len(movers)) if i not in pairs]
        free_o = [j for j in range(len(objects)) if j not in pairs.values()]
        if free_g and free_o:
            sub = dist[np.ix_(free_g, free_o)]
            cost = np.where(sub <= gate, sub, _FAR)
            for r, c in zip(*linear_sum_assignment(cost)):
                if cost[r, c] < _FAR:
                    pairs[free_g[r]] = free_o[c]
        # Unmatched objects on a don't-care box are left out of the counts.
        left = [j for j in range(len(objects)) if j not in pairs.values()]
        if left and dont_care:
            dc_xy = np.array([b.center_xy for b in dont_care], np.float64)
            d = np.linalg.norm(dc_xy[:, None, :] - objects.center_xy[left][None, :, :], axis=2)
            cost = np.where(d <= gate, d, _FAR)
            hit = {left[c] for r, c in zip(*linear_sum_assignment(cost)) if cost[r, c] < _FAR}
            self.dont_care += len(hit)
            left = [j for j in left if j not in hit]
        self.fp += len(left)

        for i, b in enumerate(movers):
            rec = self._objects.setdefault((self._log, b.object_id), _ObjectRecord(b.cls))
            rec.sweeps += 1
            j = pairs.get(i)
            if j is None:
                self.fn += 1
                continue
            self.tp += 1
            rec.matched += 1
            track = int(objects.track_id[j])
            rec.tracks.add(track)
            last = self._last_track.get(b.object_id)
            if last is not None and last != track:
                self.idsw += 1
            self._last_track[b.object_id] = track
            self.center_err.append(float(dist[i, j]))
            self.velocity_err.append(float(np.hypot(*(objects.velocity_xy[j]
                                                      - np.asarray(b.velocity_xy)))))

    def summary(self) -> dict:
        cfg = self.config
        n_gt = self.tp + self.fn
        recs = list(self._objects.values())
        seen = [r for r in recs if r.matched]
        share = np.array([r.matched / r.sweeps for r in recs]) if recs else np.zeros(0)
        return {
            "sweeps": self.sweeps,
            "movers": n_gt,  # mover-sweeps to find
            "objects": len(recs),  # distinct ground-truth movers
            "tp": self.tp, "fn": self.fn, "fp": self.fp, "id_switches": self.idsw,
            "dont_care": self.dont_care,
            "precision": _ratio(self.tp, self.tp + self.fp),
            "recall": _ratio(self.tp, n_gt),
            "mota": 1.0 - (self.fn + self.fp + self.idsw) / n_gt if n_gt else float("nan"),
            "tracks_per_object": (float(np.mean([len(r.tracks) for r in seen]))
                                  if seen else float("nan")),
            "mostly_tracked": _ratio(int((share >= cfg.mostly_tracked).sum()), len(recs)),
            "mostly_lost": _ratio(int((share < cfg.mostly_lost).sum()), len(recs)),
            "center_error_m": float(np.mean(self.center_err)) if self.center_err else float("nan"),
            "velocity_error_mps": (float(np.mean(self.velocity_err)) if self.velocity_err
                                   else float("nan")),
            "per_class": self._per_class(),
        }

    def _per_class(self) -> dict:
        out: dict[str, dict] = defaultdict(lambda: {"objects": 0, "sweeps": 0, "matched": 0,
                                                    "tracks": 0})
        for r in self._objects.values():
            row = out[r.cls]
            row["objects"] += 1
            row["sweeps"] += r.sweeps
            row["matched"] += r.matched
            row["tracks"] += len(r.tracks)
        return {c: {**row, "recall": _ratio(row["matched"], row["sweeps"])}
                for c, row in sorted(out.items())}


def _ratio(num: int, den: int) -> float:
    return num / den if den else float("nan")
