"""The grid and the polylines of the reference generators (``kcpmpc.planning.reference``,
``kcpmpc.planning.car_reference``): an occupancy grid over the workspace box with point and segment
queries, 8-connected A* on it, and arc-length parametrised polylines (points at arc lengths, the
projection of a point).
"""
from __future__ import annotations

import functools
import heapq
import math
from dataclasses import dataclass, field
from typing import Optional, Tuple

import numpy as np

__all__ = ["Grid", "astar", "arc_lengths", "point_at", "project", "path_segments", "project_segments"]

_SQRT2 = math.sqrt(2.0)


@dataclass
class Grid:
    lower: np.ndarray
    resolution: float
    nx: int
    ny: int
    centres: np.ndarray      # (nx * ny, 2), flat index i * ny + j
    free: np.ndarray         # (nx, ny) bool
    clearance: Optional[np.ndarray] = None   # (nx, ny): field minus the inflation (>= 0: free)
    _padded: Optional[np.ndarray] = field(default=None, init=False, repr=False)
    _last: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=int), init=False, repr=False)

    def _index(self, p: np.ndarray) -> Tuple[int, int]:
        """The cell indices (not clipped to the grid) of one finite point (2,), without array
        overhead."""
        return (math.floor((float(p[0]) - float(self.lower[0])) / self.resolution),
                math.floor((float(p[1]) - float(self.lower[1])) / self.resolution))

    def cell(self, p: np.ndarray) -> Tuple[int, int]:
        """The cell holding the point (2,), or the nearest border cell."""
        i, j = self._index(p)
        return min(max(i, 0), self.nx - 1), min(max(j, 0), self.ny - 1)

    def free_point(self, p: np.ndarray) -> bool:
        """``free_at`` of one point (2,) (called every step)."""
        i, j = self._index(p)
        return 0 <= i < self.nx and 0 <= j < self.ny and bool(self.free[i, j])

    def free_at(self, P: np.ndarray) -> np.ndarray:
        """Whether the cells holding the points ``P`` (..., 2) are free (outside the box: blocked,
        read from a border of blocked cells around the grid)."""
        if self._padded is None:   # np.pad(self.free, 1), without np.pad's overhead
            self._padded = np.zeros((self.nx + 2, self.ny + 2), dtype=bool)
            self._padded[1:-1, 1:-1] = self.free
            self._last = np.array([self.nx + 1, self.ny + 1])
        q = P - self.lower
        q /= self.resolution
        ij = np.floor(q, out=q).astype(int)
        ij += 1
        np.minimum(np.maximum(ij, 0, out=ij), self._last, out=ij)
        return self._padded[ij[..., 0], ij[..., 1]]

    def visible(self, a: np.ndarray, B: np.ndarray, length: Optional[float] = None) -> np.ndarray:
        """For each end point in ``B`` (J, 2), whether the segment from ``a`` only crosses free
        cells (sampled every half cell of ``length``, by default the longest segment's)."""
        if len(B) == 0:
            return np.zeros(0, dtype=bool)
        if length is None:
            length = float(np.max(np.linalg.norm(B - a, axis=1)))
        s = _fractions(max(2, int(math.ceil(length / (0.5 * self.resolution))) + 1))
        P = a[None, None, :] + s[None, :, None] * (B - a)[:, None, :]
        return np.asarray(self.free_at(P).all(axis=1))


@functools.lru_cache(maxsize=512)
def _fractions(m: int) -> np.ndarray:
    """``linspace(0, 1, m)``, kept (read-only) for the chord checks of every step."""
    s = np.linspace(0.0, 1.0, m)
    s.flags.writeable = False
    return s


def astar(free: np.ndarray, start: Tuple[int, int], goal: Tuple[int, int]) -> list:
    """8-connected A* without corner cutting, octile heuristic, deterministic tie-breaking.
    Returns the list of (i, j) cells from start to goal ([] if unreachable).

    The search runs on the grid padded with a border of blocked cells (no bounds checks); its
    flat indices keep the order of the grid's, so ties break by cell index as on the grid."""
    nx, ny = free.shape
    w = ny + 2   # row length of the padded grid
    padded = np.zeros((nx + 2, w), dtype=bool)
    padded[1:-1, 1:-1] = free
    fl = padded.tobytes()   # 1 free, 0 blocked (bytes: no per-cell Python objects to build)
    gi, gj = goal[0] + 1, goal[1] + 1
    s, g = (start[0] + 1) * w + start[1] + 1, gi * w + gj
    n = len(fl)
    cost = [math.inf] * n
    parent = [-1] * n
    open_ = bytearray(fl)   # free and not closed yet (the start counts as free)
    open_[s] = 1
    cost[s] = 0.0
    heap = [(0.0, 0.0, s)]
    straight = tuple((di * w + dj, di, dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)))
    # diagonal moves with the two cells they pass between (both must be free)
    diagonal = tuple((di * w + dj, di, dj, dj, di * w) for di, dj in ((1, 1), (1, -1), (-1, 1), (-1, -1)))
    push, pop = heapq.heappush, heapq.heappop
    c_diag = _SQRT2 - 2.0
    # octile heuristic dx + dy + (sqrt 2 - 2) min(dx, dy), from each row's and column's offset
    row_dx = [abs(i - gi) for i in range(nx + 2)]
    col_dy = [abs(j - gj) for j in range(w)]
    while heap:
        _, _, k = pop(heap)
        if not open_[k]:
            continue
        if k == g:
            break
        open_[k] = 0
        i, j = divmod(k, w)
        ck = cost[k]
        c = ck + 1.0
        for step, di, dj in straight:
            nk = k + step
            if open_[nk] and c < cost[nk]:
                cost[nk] = c
                parent[nk] = k
                dx, dy = row_dx[i + di], col_dy[j + dj]
                h = dx + dy + c_diag * (dx if dx < dy else dy)
                push(heap, (c + h, h, nk))
        c = ck + _SQRT2
        for step, di, dj, side_a, side_b in diagonal:
            nk = k + step
            if open_[nk] and fl[k + side_a] and fl[k + side_b] and c < cost[nk]:
                cost[nk] = c
                parent[nk] = k
                dx, dy = row_dx[i + di], col_dy[j + dj]
                h = dx + dy + c_diag * (dx if dx < dy else dy)
                push(heap, (c + h, h, nk))
    if parent[g] < 0 and g != s:
        return []
    cells, k = [], g
    while k >= 0:
        i, j = divmod(k, w)
        cells.append((i - 1, j - 1))
        k = parent[k]
    return cells[::-1]


def arc_lengths(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def point_at(path: np.ndarray, arc: np.ndarray, s: "np.ndarray | float") -> np.ndarray:
    """The points at arc lengths ``s`` along the path (its ends beyond them: ``np.interp``
    holds the end values outside ``[arc[0], arc[-1]]``, and ``arc[0]`` is 0)."""
    out = np.empty(np.shape(s) + (2,))
    out[..., 0] = np.interp(s, arc, path[:, 0])
    out[..., 1] = np.interp(s, arc, path[:, 1])
    return out


def project(path: np.ndarray, arc: np.ndarray, p: np.ndarray) -> float:
    """Arc length of the point of the polyline nearest to ``p`` (first one on ties)."""
    if len(path) == 1:
        return 0.0
    a = path[:-1]
    ab = path[1:] - a
    den = np.einsum("ij,ij->i", ab, ab)
    u = np.einsum("ij,ij->i", p - a, ab) / np.where(den > 0, den, 1.0)
    np.minimum(np.maximum(u, 0.0, out=u), 1.0, out=u)   # np.clip(u, 0, 1) without its wrapper
    q = a + u[:, None] * ab - p
    q *= q
    d2 = q[:, 0] + q[:, 1]
    k = int(np.argmin(d2))
    return float(arc[k] + u[k] * math.sqrt(den[k]))


def path_segments(path: np.ndarray, arc: np.ndarray) -> list:
    """The polyline's segments for ``project_segments``, as floats: start x, y, vector x, y,
    squared length, the divisor (the squared length, 1 for a zero-length segment) and the arc
    length at the start."""
    a = path[:-1]
    ab = path[1:] - a
    den = np.einsum("ij,ij->i", ab, ab)
    return np.column_stack([a, ab, den, np.where(den > 0, den, 1.0), arc[:-1]]).tolist()


def project_segments(segments: list, p: np.ndarray) -> float:
    """``project`` on the path of ``segments`` (``segments``): the same operations in float
    arithmetic, so the same result, without array overhead (a smoothed point-robot path has a
    few segments; ``project`` is faster from a few tens of them on)."""
    px, py = float(p[0]), float(p[1])
    best, s = math.inf, 0.0
    for ax, ay, abx, aby, den, divisor, start in segments:
        u = min(max(((px - ax) * abx + (py - ay) * aby) / divisor, 0.0), 1.0)
        qx, qy = ax + u * abx - px, ay + u * aby - py
        d2 = qx * qx + qy * qy
        if d2 < best:   # the first nearest, as np.argmin
            best, s = d2, start + u * math.sqrt(den)
    return s
