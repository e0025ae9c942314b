"""Reference paths and vectorized queries against them.

A :class:`Path` is a dense polyline in the map frame with heading, arc length and expected speed per
point. Queries take batches of positions ``(B, 2)`` and return, per position, the closest point on the
path (projection onto the nearest segment), the signed lateral error (positive = left of the path), the
path heading and expected speed there, and the arc length.

The projection maths (:func:`project`, :func:`nearest_in_window`) is written once with operations that
numpy arrays and torch tensors share, so training (torch, batched, differentiable in the position) and
the online tracker (numpy) use the same code. Several paths of a task can be stacked into one
:class:`PathArrays` of shape ``(K, N)``; every query then names its path with ``path_index``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .scenario import wrap_angle


def array_module(a: Any):
    """numpy or torch, whichever ``a`` belongs to (torch is imported only if the caller uses it)."""
    if type(a).__module__.startswith("torch"):
        import torch

        return torch
    return np


@dataclass(frozen=True)
class PathArrays:
    """Stacked segment data of K paths, each padded to N points (numpy or torch arrays).

    Shorter paths are padded by continuing their last segment straight, so every padded point is a
    valid (if unneeded) extension of the lead-out.
    """

    xy: Any  # (K, N, 2) points [m]
    seg_dir: Any  # (K, N-1, 2) unit segment directions
    seg_len: Any  # (K, N-1) segment lengths [m]
    s: Any  # (K, N) arc length at the points [m]
    heading: Any  # (K, N) unwrapped heading [rad]
    speed: Any  # (K, N) expected speed [m/s]
    n_points: Any  # (K,) number of real points of each path
    table: Any  # (K, N-1, 10) per segment: x, y, dir_x, dir_y, length, s, heading, heading_next, speed, speed_next

    def to(self, convert) -> "PathArrays":
        """Apply ``convert`` (e.g. ``lambda a: torch.as_tensor(a, device=d)``) to every array."""
        return PathArrays(*(convert(getattr(self, f)) for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class PathQuery:
    """Result of projecting a batch of positions onto paths. Arrays of shape (B,) unless noted."""

    segment: Any  # index of the segment the foot lies on
    foot: Any  # (B, 2) closest point on the path [m]
    s: Any  # arc length of the foot [m], clamped to [0, length]
    lateral_error: Any  # signed distance to the path's tangent line [m], positive = left of the path
    heading: Any  # path heading at the foot [rad], wrapped to (-pi, pi]
    speed: Any  # expected speed at the foot [m/s]


def project(points: Any, segment: Any, arrays: PathArrays, path_index: Any = None) -> PathQuery:
    """Project ``points`` (B, 2) onto segment ``segment`` (B,) of path ``path_index`` (B,) (default 0).

    The foot is clamped to the segment; the lateral error is measured to the segment's line, so beyond
    the path ends it is the offset from the extended first/last segment.
    """
    xp = array_module(points)
    if path_index is None:
        path_index = segment * 0
    row = arrays.table[path_index, segment]  # one gather for everything the projection needs
    d = row[..., 2:4]
    length = row[..., 4]
    rel = points - row[..., 0:2]
    along = (rel * d).sum(-1)
    lateral = d[..., 0] * rel[..., 1] - d[..., 1] * rel[..., 0]
    t = xp.clip(along / length, 0.0, 1.0)
    foot = row[..., 0:2] + d * (t * length)[..., None]
    heading = row[..., 6] + t * (row[..., 7] - row[..., 6])
    speed = row[..., 8] + t * (row[..., 9] - row[..., 8])
    return PathQuery(segment, foot, row[..., 5] + t * length, lateral, wrap_angle(heading), speed)


def advance_segment(
    points: Any, segment: Any, arrays: PathArrays, path_index: Any = None, iterations: int = 2, max_step: int = 50
) -> Any:
    """Segment nearest to ``points`` found by walking from ``segment`` along the path.

    Each iteration moves by the number of segment lengths the point lies ahead of (or behind) the
    current segment's start, so a position that moved a few metres since ``segment`` is found with two
    gathers instead of a window search: the rollout's per-step path update.
    """
    xp = array_module(points)
    if path_index is None:
        path_index = segment * 0
    n_seg = arrays.table.shape[-2]
    for _ in range(iterations):
        row = arrays.table[path_index, segment]
        along = ((points - row[..., 0:2]) * row[..., 2:4]).sum(-1) / row[..., 4]
        step = xp.clip(xp.floor(along), -max_step, max_step)
        step = step.astype(segment.dtype) if xp is np else step.to(segment.dtype)
        segment = xp.clip(segment + step, 0, n_seg - 1)
    return segment


def nearest_in_window(points: Any, previous: Any, arrays: PathArrays, window: int, path_index: Any = None) -> Any:
    """Index of the segment nearest to ``points`` within ``previous +- window`` segments.

    For rollouts, where the position moves a little each step: O(B * window) instead of O(B * N).
    """
    xp = array_module(points)
    if path_index is None:
        path_index = previous * 0
    n_seg = arrays.seg_len.shape[-1]
    if xp is np:
        offsets = np.arange(-window, window + 1)
    else:
        offsets = xp.arange(-window, window + 1, device=points.device)
    idx = xp.clip(previous[:, None] + offsets[None, :], 0, n_seg - 1)
    # distance to each segment of the window (foot clamped to the segment), not to its midpoint: the
    # segment with the nearest midpoint is not always the one with the nearest foot
    k = path_index[:, None]
    rel = points[:, None, :] - arrays.xy[k, idx]
    d = arrays.seg_dir[k, idx]
    along = (rel * d).sum(-1)
    along = xp.minimum(xp.maximum(along, 0.0 * along), arrays.seg_len[k, idx])
    d2 = ((rel - d * along[..., None]) ** 2).sum(-1)
    best = d2.argmin(-1)
    return idx[xp.arange(idx.shape[0]) if xp is np else xp.arange(idx.shape[0], device=points.device), best]


def stack_paths(paths: Sequence["Path"]) -> PathArrays:
    """Stack paths into one :class:`PathArrays` (numpy), padding each to the longest."""
    n = max(p.n for p in paths)
    fields: dict[str, list[np.ndarray]] = {k: [] for k in ("xy", "seg_dir", "seg_len", "s", "heading", "speed")}
    for p in paths:
        extra = n - p.n
        ext = np.arange(1, extra + 1) * float(np.mean(p.seg_len))
        last_dir = p.seg_dir[-1]
        xy = np.concatenate([p.xy, p.xy[-1] + ext[:, None] * last_dir]) if extra else p.xy
        seg = np.diff(xy, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        fields["xy"].append(xy)
        fields["seg_dir"].append(seg / seg_len[:, None])
        fields["seg_len"].append(seg_len)
        fields["s"].append(np.concatenate([p.s, p.s[-1] + ext]))
        fields["heading"].append(np.concatenate([p.heading_unwrapped, np.full(extra, p.heading_unwrapped[-1])]))
        fields["speed"].append(np.concatenate([p.speed, np.full(extra, p.speed[-1])]))
    out = {k: np.stack(v) for k, v in fields.items()}
    h, v = out["heading"], out["speed"]
    table = np.concatenate(
        [
            out["xy"][:, :-1],
            out["seg_dir"],
            out["seg_len"][..., None],
            out["s"][:, :-1, None],
            h[:, :-1, None],
            h[:, 1:, None],
            v[:, :-1, None],
            v[:, 1:, None],
        ],
        axis=-1,
    )
    return PathArrays(**out, n_points=np.array([p.n for p in paths]), table=table)


class Path:
    """A reference path: points (N, 2) [m], heading (N,) [rad], expected speed (N,) [m/s].

    Arrays are read-only. Arc length and segment data are derived from the points.
    """

    def __init__(self, id: str, xy: np.ndarray, heading: np.ndarray, speed: np.ndarray) -> None:
        xy = np.asarray(xy, dtype=float)
        heading = np.asarray(heading, dtype=float)
        speed = np.asarray(speed, dtype=float)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2:
            raise ValueError(f"path {id!r}: expected points of shape (N>=2, 2), got {xy.shape}")
        if heading.shape != (len(xy),) or speed.shape != (len(xy),):
            raise ValueError(f"path {id!r}: heading and speed must have shape ({len(xy)},)")
        if not (np.isfinite(xy).all() and np.isfinite(heading).all() and np.isfinite(speed).all()):
            raise ValueError(f"path {id!r}: non-finite values")
        seg = np.diff(xy, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        if np.any(seg_len <= 1e-9):
            raise ValueError(f"path {id!r}: repeated consecutive points")
        self.id = id
        self.xy = xy
        self.heading = wrap_angle(heading)
        self.heading_unwrapped = np.unwrap(heading)
        self.speed = speed
        self.seg_len = seg_len
        self.seg_dir = seg / seg_len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(seg_len)])
        for a in (self.xy, self.heading, self.heading_unwrapped, self.speed, self.seg_len, self.seg_dir, self.s):
            a.setflags(write=False)
        self._tree: cKDTree | None = None
        self._arrays: PathArrays | None = None

    def __repr__(self) -> str:
        return f"Path({self.id!r}, n={self.n}, length={self.length:.2f} m)"

    @property
    def n(self) -> int:
        return len(self.xy)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def arrays(self) -> PathArrays:
        if self._arrays is None:
            self._arrays = stack_paths([self])
        return self._arrays

    @property
    def curvature(self) -> np.ndarray:
        """Curvature per point [1/m] from the heading's derivative along arc length."""
        return np.gradient(self.heading_unwrapped, self.s)

    # ---------------------------------------------------------------- queries (batched, numpy)

    def nearest_segment(self, points: np.ndarray) -> np.ndarray:
        """Index (B,) of the segment nearest to each of ``points`` (B, 2).

        The nearest vertex ``v`` (k-d tree) borders segments ``v-1`` and ``v``. Where both feet are
        inside their segments (the inner side of the corner at ``v``), the corner's angle bisector
        separates the points closer to segment ``v`` from those closer to ``v-1``; it is the line through
        ``v`` normal to ``d[v-1] + d[v]``. Elsewhere both give the same (the one whose foot is not clamped,
        or the vertex itself). Exact where the closest point of the polyline lies on a segment next to the
        nearest vertex, as it does for smooth, densely sampled paths and points within their radius of
        curvature.
        """
        if self._tree is None:
            self._tree = cKDTree(self.xy)
        _, v = self._tree.query(points)
        after = np.minimum(v, self.n - 2)  # segment starting at v (at the last point: the last segment)
        before = np.maximum(v - 1, 0)  # segment ending at v (at the first point: the first segment)
        side = ((points - self.xy[v]) * (self.seg_dir[before] + self.seg_dir[after])).sum(-1)
        return np.where(side >= 0.0, after, before)

    def query(self, points: np.ndarray) -> PathQuery:
        """Project ``points`` (B, 2) (or a single (2,) point) onto the path."""
        points = np.asarray(points, dtype=float)
        single = points.ndim == 1
        pts = points[None] if single else points
        q = project(pts, self.nearest_segment(pts), self.arrays)
        if single:
            return PathQuery(*(np.asarray(getattr(q, f))[0] for f in q.__dataclass_fields__))
        return q

    def closest_point(self, points: np.ndarray) -> np.ndarray:
        return self.query(points).foot

    def lateral_error(self, points: np.ndarray) -> np.ndarray:
        """Signed lateral error [m], positive when the point lies left of the path."""
        return self.query(points).lateral_error

    def heading_error(self, points: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """``yaw - path heading`` at the closest point [rad], wrapped to (-pi, pi]."""
        return wrap_angle(np.asarray(yaw) - self.query(points).heading)

    def arc_length(self, points: np.ndarray) -> np.ndarray:
        return self.query(points).s

    def expected_speed(self, points: np.ndarray) -> np.ndarray:
        return self.query(points).speed

    # ---------------------------------------------------------------- construction helpers

    def at_arc_length(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (.., 2), heading and speed interpolated at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        xy = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], axis=-1)
        heading = wrap_angle(np.interp(s, self.s, self.heading_unwrapped))
        return xy, heading, np.interp(s, self.s, self.speed)

    def resample(self, n: int) -> "Path":
        """The same path with ``n`` points equally spaced in arc length."""
        if n < 2:
            raise ValueError("resample needs n >= 2")
        xy, heading, speed = self.at_arc_length(np.linspace(0.0, self.length, n))
        return Path(self.id, xy, heading, speed)

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "x": self.xy[:, 0].tolist(),
            "y": self.xy[:, 1].tolist(),
            "heading": self.heading.tolist(),
            "speed": self.speed.tolist(),
        }


def heading_from_points(xy: np.ndarray) -> np.ndarray:
    """Heading per point from finite differences (the paper's Algorithm 1), last point repeated."""
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])
