"""Training data: each MCAP log preprocessed ONCE into a compact on-disk cache, then sequences of
T consecutive sweeps sampled from memory-mapped arrays.

Decoding and untwisting 120k-point sweeps is far slower than a training step on a small CPU, so
`cache_log` reads a log once (readers' `open_log`, untwisted) and keeps, per sweep: the points
near the sensor (xyz as int16 at `XYZ_STEP_M`, other model columns as float32), the pose, the
label boxes (with velocities, yaw rates from consecutive boxes of one id) and, for simulated logs,
a per-point "GT mover" flag from `/gt/points`. The cache is a folder of raw arrays plus a
`meta.json` written last (so a half-written cache is never used), keyed by the log's identity
and every option that changes its content.

Label sources (`LabelSource`): `gt` reads `/gt/boxes` (true velocities); `detections` runs the
Kalman tracker (`workbench.objects.tracking.track_boxes`) over `/gt/detections`, the paper's
pipeline and
the way to train on one's own fleet logs with a boxes channel. Either way only `label_classes`
are kept. `pseudo` reads a pseudo-label sidecar of `workbench pseudo-label` instead of a log
(`workbench.train.pseudo_labels`): the points of the log it names, its boxes (every class) with
their confidences as loss weights (`box_weight`; 1 for the other sources), its ignore marks and
its refined poses.
"""

from __future__ import annotations

import enum
import hashlib
import json
import os
import shutil
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from readers.groundtruth import (BOXES_TOPIC, DETECTIONS_TOPIC, LABELLED_CLASSES, POINTS_TOPIC,
                                 Box, boxes_from_json)
from readers.transforms import yaw_of
from workbench.errors import ConfigError, SourceNotFoundError
from workbench.labels import DYNAMIC_THRESHOLD_MPS, LabelBoxes
from workbench.train.augment import SequenceSample

__all__ = ["CACHE_VERSION", "XYZ_STEP_M", "CacheSpec", "LabelSet", "LabelSource", "LogCache",
           "TrainingSet", "cache_log"]

CACHE_VERSION = 1
XYZ_STEP_M = 0.005  # int16 at 5 mm covers +-163 m, far below LiDAR noise
_MAX_YAW_RATE_RADPS = 1.5  # beyond any car or pedestrian: a yaw flip in the boxes, not a turn


class LabelSource(enum.Enum):
    GT = "gt"
    DETECTIONS = "detections"
    PSEUDO = "pseudo"


class LabelSet(enum.Enum):
    """Which logs a run trains on: `gt` labelled logs (boxes of their `LabelSource`), `pseudo`
    pseudo-label sidecars only, `mixed` both (each read by its kind)."""

    GT = "gt"
    PSEUDO = "pseudo"
    MIXED = "mixed"


@dataclass(frozen=True)
class CacheSpec:
    """Everything that changes a log's cache. `max_radius_m` / z bounds: points kept (sensor
    frame); `point_features`: the model's input columns in order; `mover_threshold_mps`: a
    `/gt/points` point faster than this is a GT mover (ignored where no label box covers it)."""

    point_features: tuple[str, ...] = ("x", "y", "z", "intensity")
    label_source: LabelSource = LabelSource.GT
    label_classes: tuple[str, ...] = LABELLED_CLASSES
    max_radius_m: float = 60.0
    z_min_m: float = -4.0
    z_max_m: float = 3.0
    lidar_topic: str | None = None
    ignore_unlabelled_movers: bool = True
    mover_threshold_mps: float = DYNAMIC_THRESHOLD_MPS
    yaw_rate_from_boxes: bool = True

    def key(self, log: Path) -> str:
        st = log.stat()
        ident = {"log": str(log.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns,
                 "version": CACHE_VERSION, **asdict(self), "label_source": self.label_source.value}
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:12]


def _gt_mover_rows(msg_data: bytes, threshold_mps: float) -> np.ndarray:
    """A `/gt/points` PointCloud2 payload -> (N,) bool: the point moves faster than threshold."""
    from readers.pointcloud2 import parse_pointcloud2, structured_view

    h = parse_pointcloud2(msg_data)
    view = structured_view(msg_data, h).reshape(-1)
    v = np.stack([view["vx"], view["vy"]], axis=1).astype(np.float32)
    return np.hypot(v[:, 0], v[:, 1]) > threshold_mps


def _read_boxes(path: Path, topic: str) -> dict[int, list[Box]]:
    from readers.mcap_io import McapSource

    out: dict[int, list[Box]] = {}
    for _, _, msg in McapSource(path).iter_messages(topics=[topic]):
        t_ns, _, boxes = boxes_from_json(msg.data)
        out[t_ns] = boxes
    return out


def _yaw_rates(ids: np.ndarray, sweep: np.ndarray, t_ns: np.ndarray, yaw_world: np.ndarray
               ) -> np.ndarray:
    """(K,) yaw rates rad/s: central differences of each id's world yaw over consecutive sweeps
    (one-sided at a track's ends, 0 for a box seen once)."""
    K = len(ids)
    out = np.zeros(K)
    if K < 2:
        return out
    order = np.lexsort((sweep, ids))  # by id, then sweep
    i, s, y = ids[order], sweep[order], yaw_world[order]
    same = (i[1:] == i[:-1]) & (s[1:] - s[:-1] == 1)  # (K-1,) pairs of consecutive sweeps of one id
    # A BEV heading is ambiguous by pi: wrap each step's change into [-pi/2, pi/2).
    dyaw = (y[1:] - y[:-1] + np.pi / 2) % np.pi - np.pi / 2
    dt_s = np.where(same, (t_ns[s[1:]] - t_ns[s[:-1]]) * 1e-9, 1.0)
    step_rate = np.where(same, dyaw / dt_s, np.nan)
    both = np.stack([np.append(step_rate, np.nan), np.insert(step_rate, 0, np.nan)])  # (2, K)
    n = np.isfinite(both).sum(axis=0)
    rate = np.nansum(both, axis=0) / np.maximum(n, 1)
    out[order] = np.clip(rate, -_MAX_YAW_RATE_RADPS, _MAX_YAW_RATE_RADPS)
    return out


def cache_log(log: str | os.PathLike, cache_dir: str | os.PathLike, spec: CacheSpec = CacheSpec()
              ) -> Path:
    """Preprocess `log` into `cache_dir/<stem>-<key>/` unless already there; returns that folder."""
    from readers import open_log

    log = Path(log)
    if not log.is_file():
        raise SourceNotFoundError(f"training log {log} does not exist")
    final = Path(cache_dir) / f"{log.stem}-{spec.key(log)}"
    if (final / "meta.json").is_file():
        return final
    tmp = final.with_name(final.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)

    pseudo = None
    if spec.label_source is LabelSource.PSEUDO:
        from workbench.train.pseudo_labels import read_pseudo_labels

        pseudo = read_pseudo_labels(log)
        boxes_by_t = pseudo.boxes
        box_topic = "/pseudo/boxes"
    else:
        box_topic = BOXES_TOPIC if spec.label_source is LabelSource.GT else DETECTIONS_TOPIC
        boxes_by_t = _read_boxes(log, box_topic)
    if not boxes_by_t:
        raise SourceNotFoundError(f"{log}: no messages on {box_topic!r}; training needs label "
                                  f"boxes (label source {spec.label_source.value!r})")
    movers_by_t: dict[int, bytes] = {}
    if spec.ignore_unlabelled_movers and pseudo is None:
        from readers.mcap_io import McapSource
        from readers.pointcloud2 import parse_pointcloud2

        for _, _, msg in McapSource(log).iter_messages(topics=[POINTS_TOPIC]):
            # Keyed by the header stamp, which is the LiDAR cloud's (and so the Sweep's) t_ns.
            movers_by_t[parse_pointcloud2(msg.data).stamp_ns] = msg.data

    t_list, poses, counts, n_dropped_gt = [], [], [], 0
    col = None
    with open(tmp / "xyz.i16", "wb") as f_xyz, open(tmp / "feat.f32", "wb") as f_feat, \
            open(tmp / "mover.u8", "wb") as f_mov:
        if pseudo is None:
            sweeps = open_log(log, lidar_topic=spec.lidar_topic, untwist=True).sweeps()
        else:  # the source log, read as the labeller read it, with the labels' refined poses
            sweeps = _pseudo_sweeps(open_log(pseudo.source, lidar_topic=pseudo.lidar_topic,
                                             pose_source=pseudo.pose_source,
                                             untwist=pseudo.pose_source != "none"), pseudo)
        for sw in sweeps:
            if col is None:
                missing = [n for n in spec.point_features if n not in sw.fields]
                if missing:
                    raise ConfigError(f"{log}: the model needs point fields {missing}; the "
                                      f"cloud has {list(sw.fields)}")
                col = [sw.fields.index(n) for n in spec.point_features]
            p = sw.points
            keep = ((np.hypot(p[:, 0], p[:, 1]) <= spec.max_radius_m)
                    & (p[:, 2] >= spec.z_min_m) & (p[:, 2] <= spec.z_max_m))
            mover = np.zeros(len(p), dtype=bool)
            if pseudo is not None:
                mover = pseudo.ignore[sw.t_ns]
                if len(mover) != len(p):
                    raise ConfigError(f"{log}: /pseudo/points at t={sw.t_ns} ns has {len(mover)} "
                                      f"rows, the sweep of {pseudo.source} {len(p)}; the "
                                      "sidecar does not label this log as it reads now")
            elif sw.t_ns in movers_by_t:
                rows = _gt_mover_rows(movers_by_t.pop(sw.t_ns), spec.mover_threshold_mps)
                if len(rows) == len(p):
                    mover = rows
                else:  # the reader dropped invalid returns: rows no longer line up
                    n_dropped_gt += 1
            p = p[keep][:, col]
            np.round(p[:, :3] / XYZ_STEP_M).astype(np.int16).tofile(f_xyz)
            np.ascontiguousarray(p[:, 3:], np.float32).tofile(f_feat)
            mover[keep].astype(np.uint8).tofile(f_mov)
            t_list.append(sw.t_ns)
            poses.append(sw.world_from_sensor)
            counts.append(len(p))
    if not t_list:
        raise SourceNotFoundError(f"{log}: no LiDAR sweeps")
    if n_dropped_gt:
        warnings.warn(f"{log}: {n_dropped_gt} sweeps' /gt/points do not line up with the cloud; "
                      "their unlabelled movers are not ignored")
    t_ns = np.asarray(t_list, np.int64)
    poses = np.stack(poses).astype(np.float64)

    if spec.label_source is LabelSource.DETECTIONS:
        from workbench.objects.tracking import track_boxes

        frames = [(int(t), poses[s], boxes_by_t.get(int(t), [])) for s, t in enumerate(t_ns)]
        tracked = track_boxes(frames)
        boxes_by_t = {int(t): b for t, b in zip(t_ns, tracked)}
    labelled = np.array([int(t) in boxes_by_t for t in t_ns])
    # Pseudo boxes have no class to filter by (the rigid method does not classify).
    rows = [(s, b) for s, t in enumerate(t_ns) for b in boxes_by_t.get(int(t), [])
            if (pseudo is not None or b.cls in spec.label_classes) and b.velocity is not None]
    arr = {
        "box_sweep": np.array([s for s, _ in rows], np.int64),
        "box_id": np.array([b.id for _, b in rows], np.int64),
        "box_center": np.array([b.center for _, b in rows], np.float64).reshape(-1, 3),
        "box_size": np.array([b.size for _, b in rows], np.float64).reshape(-1, 3),
        "box_yaw": np.array([b.yaw for _, b in rows], np.float64),
        "box_velocity": np.array([b.velocity[:2] for _, b in rows], np.float64).reshape(-1, 2),
    }
    yaw_world = arr["box_yaw"] + np.array([yaw_of(poses[s]) for s, _ in rows])
    arr["box_yaw_rate"] = (_yaw_rates(arr["box_id"], arr["box_sweep"], t_ns, yaw_world)
                           if spec.yaw_rate_from_boxes else np.zeros(len(rows)))
    arr["box_weight"] = np.ones(len(rows))
    if pseudo is not None:  # the fit's own yaw rate, and its confidence as the loss weight
        rates = {(int(t_ns[s]), b.id): r for s in range(len(t_ns))
                 for b, r in zip(boxes_by_t.get(int(t_ns[s]), []),
                                 pseudo.yaw_rate.get(int(t_ns[s]), []))}
        arr["box_yaw_rate"] = np.array([rates[(int(t_ns[s]), b.id)] for s, b in rows],
                                       np.float64)
        arr["box_weight"] = np.array([b.score for _, b in rows], np.float64)
    np.savez(tmp / "sweeps.npz", t_ns=t_ns, world_from_sensor=poses, labelled=labelled,
             counts=np.asarray(counts, np.int64), **arr)
    meta = {"version": CACHE_VERSION, "log": str(log), "fields": list(spec.point_features),
            "n_sweeps": len(t_ns), "n_points": int(sum(counts)), "n_boxes": len(rows)}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return final


def _pseudo_sweeps(log, pseudo):
    """The log's sweeps that the sidecar labels, each with the sidecar's refined pose."""
    import dataclasses

    for sw in log.sweeps():
        pose = pseudo.world_from_sensor.get(int(sw.t_ns))
        if pose is not None and int(sw.t_ns) in pseudo.ignore:
            yield dataclasses.replace(sw, world_from_sensor=pose)


class LogCache:
    """One cached log, memory-mapped: sweeps, poses and label boxes by sweep index."""

    def __init__(self, folder: str | os.PathLike) -> None:
        folder = Path(folder)
        self.meta = json.loads((folder / "meta.json").read_text())
        C = len(self.meta["fields"])
        n = self.meta["n_points"]
        z = np.load(folder / "sweeps.npz")
        self.t_ns = z["t_ns"]
        self.world_from_sensor = z["world_from_sensor"]
        self.labelled = z["labelled"]
        self.offsets = np.concatenate([[0], np.cumsum(z["counts"])])
        self._boxes = {k: z[k] for k in z.files if k.startswith("box_")}
        order = np.argsort(self._boxes["box_sweep"], kind="stable")
        self._boxes = {k: v[order] for k, v in self._boxes.items()}
        self._box_off = np.searchsorted(self._boxes["box_sweep"], np.arange(len(self.t_ns) + 1))
        mm = lambda name, dt, shape: (np.memmap(folder / name, dt, "r", shape=shape)  # noqa: E731
                                      if n else np.zeros(shape, dt))
        self._xyz = mm("xyz.i16", np.int16, (n, 3))
        self._feat = mm("feat.f32", np.float32, (n, C - 3))
        self._mover = mm("mover.u8", np.uint8, (n,))

    def __len__(self) -> int:
        return len(self.t_ns)

    def sequence_ends(self, T: int, max_gap_factor: float = 1.5, label_sweeps: int = 1
                      ) -> np.ndarray:
        """Sweep indices e such that sweeps e-T+1..e are consecutive (no gap longer than
        max_gap_factor x the median period) and sweeps e-label_sweeps+1..e have labels."""
        if len(self.t_ns) < T:
            return np.zeros(0, np.int64)
        dt = np.diff(self.t_ns)
        ok = dt <= max_gap_factor * np.median(dt) if len(dt) else np.zeros(0, bool)
        # run[e] = consecutive good steps ending at e
        bad = np.concatenate([[0], np.cumsum(~ok)])
        ends = np.arange(T - 1, len(self.t_ns))
        consecutive = bad[ends] - bad[ends - (T - 1)] == 0
        labelled = np.ones(len(ends), bool)
        for back in range(min(label_sweeps, T)):
            labelled &= self.labelled[ends - back]
        return ends[consecutive & labelled]

    def _rows(self, s: int, disc: tuple[float, float, float] | None) -> np.ndarray:
        """Point indices of sweep s, all of them or those within the disc (x, y, radius) m."""
        a, b = self.offsets[s], self.offsets[s + 1]
        if disc is None:
            return np.arange(a, b)
        cx, cy, r = disc
        # Compare in the int16 units: no float copy of the points that are thrown away.
        xy = self._xyz[a:b, :2].astype(np.float32)
        d2 = (xy[:, 0] - cx / XYZ_STEP_M) ** 2 + (xy[:, 1] - cy / XYZ_STEP_M) ** 2
        return a + np.flatnonzero(d2 <= (r / XYZ_STEP_M) ** 2)

    def points(self, s: int, disc: tuple[float, float, float] | None = None) -> np.ndarray:
        """(N, C) float32 points of sweep s in its sensor frame, columns in `meta["fields"]`;
        only those within `disc` (x, y, radius in m) when given."""
        return self._points_at(self._rows(s, disc))

    def _points_at(self, rows: np.ndarray) -> np.ndarray:
        xyz = self._xyz[rows].astype(np.float32) * np.float32(XYZ_STEP_M)
        return np.concatenate([xyz, np.asarray(self._feat[rows])], axis=1)

    def boxes(self, s: int) -> LabelBoxes:
        a, b = self._box_off[s], self._box_off[s + 1]
        bx = self._boxes
        return LabelBoxes(center=bx["box_center"][a:b], size=bx["box_size"][a:b],
                          yaw=bx["box_yaw"][a:b], velocity=bx["box_velocity"][a:b],
                          yaw_rate=bx["box_yaw_rate"][a:b])

    def box_weights(self, s: int) -> np.ndarray:
        """(K,) loss weights of `boxes(s)`, row for row: pseudo-labels' confidences, else 1."""
        a, b = self._box_off[s], self._box_off[s + 1]
        w = self._boxes.get("box_weight")
        return np.ones(b - a) if w is None else w[a:b]

    def box_ids(self, s: int) -> np.ndarray:
        """(K,) track ids of `boxes(s)`, row for row."""
        return self._boxes["box_id"][self._box_off[s]:self._box_off[s + 1]]

    def sample(self, end: int, T: int, disc: tuple[float, float, float] | None = None,
               label_sweeps: int = 1) -> SequenceSample:
        """The T sweeps ending at `end`, with the boxes and mover flags of the last
        `label_sweeps` of them; points only within `disc` (x, y, radius in m, the same in every
        sweep's own frame) when given."""
        idx = range(end - T + 1, end + 1)
        rows = {s: self._rows(s, disc) for s in idx}  # once a sweep: points and movers share it

        def movers(s: int) -> np.ndarray | None:
            mover = np.asarray(self._mover[rows[s]]).astype(bool)
            return mover if mover.any() else None

        earlier = range(end - min(label_sweeps, T) + 1, end)
        weights = [self.box_weights(s) for s in (*earlier, end)]
        weighted = any((w != 1).any() for w in weights)  # else the unweighted loss, as before
        return SequenceSample(points=tuple(self._points_at(rows[s]) for s in idx),
                              world_from_sensor=self.world_from_sensor[list(idx)].copy(),
                              boxes=self.boxes(end), ignore_points=movers(end),
                              earlier_boxes=tuple(self.boxes(s) for s in earlier),
                              earlier_ignore=tuple(movers(s) for s in earlier),
                              box_weights=tuple(weights) if weighted else None)


class TrainingSet:
    """Every valid T-sweep window of a set of cached logs, sampled uniformly."""

    def __init__(self, caches: list[LogCache], T: int, label_sweeps: int = 1) -> None:
        self.caches = caches
        self.T = T
        self.label_sweeps = label_sweeps
        ends = [c.sequence_ends(T, label_sweeps=label_sweeps) for c in caches]
        self._windows = np.concatenate(
            [np.stack([np.full(len(e), k), e], axis=1) for k, e in enumerate(ends)]
            or [np.zeros((0, 2), np.int64)]).astype(np.int64)
        if not len(self._windows):
            raise ConfigError(f"no window of {T} consecutive labelled sweeps in "
                              f"{[c.meta['log'] for c in caches]}")

    def __len__(self) -> int:
        return len(self._windows)

    def pick(self, rng: np.random.Generator, n: int) -> list[tuple[LogCache, int]]:
        """n random windows as (log cache, end sweep index)."""
        picks = self._windows[rng.integers(len(self._windows), size=n)]
        return [(self.caches[k], int(e)) for k, e in picks]

    def sample(self, rng: np.random.Generator, n: int) -> list[SequenceSample]:
        return [cache.sample(end, self.T, label_sweeps=self.label_sweeps)
                for cache, end in self.pick(rng, n)]
