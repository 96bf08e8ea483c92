"""`FrameGraph`: a TF tree that grows while a log streams, with vectorised lookups.

Convention: each edge holds `parent_from_child` samples. `lookup(target, source, t)` returns
`target_from_source` (K, 4, 4) by composing both frames' chains up to their common root, so
a world frame that is not the root (a user-named `odom` under `map`) works too.

Static edges (from `/tf_static`) hold one transform, valid at every time. A dynamic edge with a
single sample is treated as static once the caller forces a lookup (`forced=True`): foxglove
has no `/tf_static`, and mounts published once on `/tf` behave the same way.
Samples that arrive out of order are inserted in order; duplicates of a timestamp keep the last
one; both are counted and warned about once per edge.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from readers.posetrack import (DEFAULT_TOLERANCE_NS, interpolate, matrices_from_quat,
                               matrix_from_quat, normalise_quat, pose_at)
from workbench.errors import PoseError

__all__ = ["FrameGraph"]


class _Edge:
    """The samples of one parent -> child edge, kept sorted in growable arrays."""

    __slots__ = ("parent", "child", "static", "n", "t", "q", "tr", "duplicates", "backwards",
                 "_first")

    def __init__(self, parent: str, child: str) -> None:
        self.parent, self.child = parent, child
        self.static = False
        self.n = 0
        self.t = np.empty(16, np.int64)
        self.q = np.empty((16, 4))
        self.tr = np.empty((16, 3))
        self.duplicates = 0
        self.backwards = 0
        self._first: np.ndarray | None = None  # (4, 4) of sample 0, cached for static use

    @property
    def name(self) -> str:
        return f"{self.parent} -> {self.child}"

    def add(self, t_ns: int, q: tuple, tr: tuple, static: bool) -> None:
        self._first = None
        if static or self.static:
            if not static:
                return  # a /tf sample for a mount that /tf_static already fixed: keep the mount
            self.static, self.n = True, 1
            self.t[0], self.q[0], self.tr[0] = t_ns, q, tr
            return
        n = self.n
        if n and t_ns <= self.t[n - 1]:
            i = int(np.searchsorted(self.t[:n], t_ns))
            if self.t[i] == t_ns:
                self.duplicates += 1
                self.q[i], self.tr[i] = q, tr
                self._warn_once("duplicate timestamps (kept the last sample)", self.duplicates)
                return
            self.backwards += 1
            self._warn_once("timestamps going backwards (inserted in time order)", self.backwards)
        else:
            i = n
        if n == self.t.shape[0]:
            self.t = np.resize(self.t, 2 * n)
            self.q = np.resize(self.q, (2 * n, 4))
            self.tr = np.resize(self.tr, (2 * n, 3))
        if i < n:  # rare: shift the tail right by one
            self.t[i + 1:n + 1] = self.t[i:n].copy()
            self.q[i + 1:n + 1] = self.q[i:n].copy()
            self.tr[i + 1:n + 1] = self.tr[i:n].copy()
        self.t[i], self.q[i], self.tr[i] = t_ns, q, tr
        self.n = n + 1

    def _warn_once(self, what: str, count: int) -> None:
        if count == 1:
            warnings.warn(f"transform {self.name}: {what}", stacklevel=4)

    def covers(self, t_ns: int) -> bool:
        return self.static or (self.n > 0 and int(self.t[self.n - 1]) >= t_ns)

    def at(self, times: np.ndarray, tolerance_ns: int, forced: bool) -> np.ndarray:
        """(K, 4, 4) parent_from_child at (K,) int64 times."""
        if self.static or (forced and self.n == 1):
            if self._first is None:
                self._first = matrix_from_quat(self.q[0], self.tr[0])
            return self._first[None] if times.size == 1 else \
                np.broadcast_to(self._first, (times.size, 4, 4))
        if times.size == 1:  # the per-sweep lookup: scalar arithmetic, same rule
            return pose_at(self.t[:self.n], self.q[:self.n], self.tr[:self.n], int(times[0]),
                           tolerance_ns=tolerance_ns, what=f"transform {self.name}")[None]
        q, tr = interpolate(self.t[:self.n], self.q[:self.n], self.tr[:self.n], times,
                            tolerance_ns=tolerance_ns, what=f"transform {self.name}")
        return matrices_from_quat(q, tr)


class FrameGraph:
    """A tree of frames; each child has one parent."""

    def __init__(self, tolerance_ns: int = DEFAULT_TOLERANCE_NS) -> None:
        self.tolerance_ns = int(tolerance_ns)
        self._edges: dict[str, _Edge] = {}  # child -> edge to its parent

    def add(self, parent: str, child: str, t_ns: int, quat_xyzw, translation, *,
            static: bool = False) -> None:
        """Add one `parent_from_child` sample; raises `PoseError` on a bad quaternion, a frame
        with two parents, or a cycle."""
        if not parent or not child or parent == child:
            raise PoseError(f"transform {parent!r} -> {child!r}: expected two distinct, "
                            f"non-empty frame ids")
        q = normalise_quat(quat_xyzw, what=f"transform {parent} -> {child}")
        tr = tuple(float(v) for v in translation)
        if len(tr) != 3 or not all(math.isfinite(v) for v in tr):
            raise PoseError(f"transform {parent} -> {child}: non-finite translation {list(tr)}")
        edge = self._edges.get(child)
        if edge is None:
            if child in self.path_to_root(parent):
                raise PoseError(f"transform {parent} -> {child} would close a cycle "
                                f"({' -> '.join(reversed(self.path_to_root(parent)))})")
            edge = self._edges[child] = _Edge(parent, child)
        elif edge.parent != parent:
            raise PoseError(f"frame {child!r} has two parents: {edge.parent!r} and {parent!r}")
        edge.add(int(t_ns), q, tr, static)

    # -- structure ---------------------------------------------------------------------------
    def frames(self) -> set[str]:
        return set(self._edges) | {e.parent for e in self._edges.values()}

    def parent(self, frame: str) -> str | None:
        edge = self._edges.get(frame)
        return edge.parent if edge else None

    def path_to_root(self, frame: str) -> list[str]:
        """[frame, parent, ..., root]."""
        path = [frame]
        while path[-1] in self._edges:
            path.append(self._edges[path[-1]].parent)
        return path

    def root_of(self, frame: str) -> str:
        return self.path_to_root(frame)[-1]

    def roots(self) -> list[str]:
        return sorted(f for f in self.frames() if f not in self._edges)

    def static_top(self, frame: str) -> str:
        """The highest frame reachable from `frame` through static edges only."""
        while frame in self._edges and self._edges[frame].static:
            frame = self._edges[frame].parent
        return frame

    def edges(self) -> list[str]:
        return [e.name + (" (static)" if e.static else "") for e in self._edges.values()]

    def counters(self) -> dict[str, int]:
        return {"duplicates": sum(e.duplicates for e in self._edges.values()),
                "backwards": sum(e.backwards for e in self._edges.values())}

    # -- lookups -----------------------------------------------------------------------------
    def connected(self, target: str, source: str) -> bool:
        return target == source or self.root_of(target) == self.root_of(source)

    def covers(self, target: str, source: str, t_ns: int) -> bool:
        """Whether both chains are connected and every dynamic edge has a sample at or after
        `t_ns` (so that later messages cannot change the interpolated answer)."""
        if not self.connected(target, source):
            return False
        frames = self.path_to_root(target)[:-1] + self.path_to_root(source)[:-1]
        return all(self._edges[f].covers(t_ns) for f in frames)

    def _root_from(self, frame: str, times: np.ndarray, forced: bool) -> np.ndarray:
        out = None
        for f in self.path_to_root(frame)[:-1]:
            m = self._edges[f].at(times, self.tolerance_ns, forced)  # parent_from_f
            out = m if out is None else m @ out
        return np.broadcast_to(np.eye(4), (times.size, 4, 4)) if out is None else out

    def lookup(self, target: str, source: str, t_ns, *, forced: bool = True) -> np.ndarray:
        """`target_from_source` at a scalar time (4, 4) or at (K,) times (K, 4, 4)."""
        times = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if not self.connected(target, source):
            trees = {r: sorted(f for f in self.frames() if self.root_of(f) == r)
                     for r in self.roots()}
            raise PoseError(
                f"no transform chain from {source!r} to {target!r}: "
                + (f"{source!r} is not in any transform; " if source not in self.frames() else "")
                + f"known trees (root: frames): {trees or 'none'}")
        root_from_source = self._root_from(source, times, forced)
        if target != self.root_of(target):
            root_from_target = self._root_from(target, times, forced)
            r_t = np.swapaxes(root_from_target[:, :3, :3], 1, 2)
            target_from_root = np.zeros_like(root_from_target)
            target_from_root[:, :3, :3] = r_t
            target_from_root[:, :3, 3] = -np.einsum("kij,kj->ki", r_t, root_from_target[:, :3, 3])
            target_from_root[:, 3, 3] = 1.0
            root_from_source = target_from_root @ root_from_source
        out = np.array(root_from_source)
        return out[0] if np.ndim(t_ns) == 0 else out
