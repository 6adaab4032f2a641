"""The grid and the polylines of the reference generators (``kcpmpc.planning.reference``,
``kcpmpc.planning.car_reference``): an occupancy grid over the workspace box with point and segment
queries, 8-connected A* on it (with extra costs per cell and a time budget), and arc-length parametrised polylines (points at arc lengths, the
projection of a point).
"""
from __future__ import annotations

import array
import functools
import heapq
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
from scipy import ndimage

from .native import SearchLibrary, compiled_search_library

__all__ = ["Grid", "Blockers", "Search", "GridSearch", "astar", "grid_search", "arc_lengths", "point_at", "project", "path_segments", "project_segments"]

_SQRT2 = math.sqrt(2.0)
_ENDS = 16   # segments' end points ``Grid.visible`` checks in C without allocating


@dataclass
class Grid:
    lower: np.ndarray
    resolution: float
    nx: int
    ny: int
    centres: np.ndarray      # (nx * ny, 2), flat index i * ny + j
    free: np.ndarray         # (nx, ny) bool
    clearance: Optional[np.ndarray] = None   # (nx, ny): field minus the inflation (>= 0: free)
    #: what makes a cell blocked, as bounds (None: unknown): ``Blockers``
    blockers: Optional["Blockers"] = None
    _padded: Optional[np.ndarray] = field(default=None, init=False, repr=False)
    _last: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=int), init=False, repr=False)
    _native: Union[None, "_Checks", Tuple[()]] = field(default=None, init=False, repr=False)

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
        padded = self._padded if self._padded is not None else self._pad()
        q = P - self.lower
        q /= self.resolution
        ij = np.floor(q, out=q).astype(int)
        ij += 1
        np.minimum(np.maximum(ij, 0, out=ij), self._last, out=ij)
        return padded[ij[..., 0], ij[..., 1]]

    def _pad(self) -> np.ndarray:
        """``free`` with a border of blocked cells (``np.pad(self.free, 1)``, without its overhead)."""
        self._padded = np.zeros((self.nx + 2, self.ny + 2), dtype=bool)
        self._padded[1:-1, 1:-1] = self.free
        self._last = np.array([self.nx + 1, self.ny + 1])
        return self._padded

    def _compiled(self) -> Optional["_Checks"]:
        """The compiled segment checks (``native.compiled_search_library``'s ``visible``,
        ``shortcut`` and ``region``) with their leading arguments for this grid (``_Checks``);
        None without the library (looked up once per grid)."""
        if self._native is None:
            library = compiled_search_library()
            if library is None:
                self._native = ()
            else:
                padded = self._padded if self._padded is not None else self._pad()
                frame = np.array([self.lower[0], self.lower[1], self.resolution], dtype=float)
                # room for the end points of a few segments and their answers (``visible``)
                ends, answers = np.empty((_ENDS, 2)), np.empty(_ENDS, dtype=np.uint8)
                self._native = _Checks(library, (padded.ctypes.data, self.ny + 2, self.nx + 1, self.ny + 1,
                                                 frame.ctypes.data), frame, ends, ends.ctypes.data,
                                       answers, answers.ctypes.data)
        return self._native or None

    def samples(self, length: float) -> int:
        """The samples of a segment ``visible`` checks for a longest segment of ``length``: every
        half cell."""
        return max(2, int(math.ceil(length / (0.5 * self.resolution))) + 1)

    def visible(self, a: np.ndarray, B: np.ndarray, length: Optional[float] = None) -> np.ndarray:
        """For each end point in ``B`` (J, 2), whether the segment from ``a`` only crosses free
        cells (sampled every half cell of ``length``, by default the longest segment's). A
        single segment that ``blockers`` shows clear (``Blockers.clear``) is not sampled: every
        sample's cell is free, so the answer is the same."""
        if len(B) == 0:
            return np.zeros(0, dtype=bool)
        if len(B) == 1 and self.blockers is not None and self.blockers.clear(a, B[0]):
            return np.ones(1, dtype=bool)
        if length is None:
            length = float(np.max(np.linalg.norm(B - a, axis=1)))
        m = self.samples(length)
        native = self._compiled()
        if native is not None:   # the same samples and cells, in C
            n = len(B)
            if n <= _ENDS:
                native.ends[:n] = B
                native.library.visible(*native.args, float(a[0]), float(a[1]), native.ends_ptr, n, m,
                                       native.answers_ptr)
                return native.answers[:n].view(bool).copy()
            B = np.ascontiguousarray(B, dtype=float)
            out = np.empty(n, dtype=np.uint8)
            native.library.visible(*native.args, float(a[0]), float(a[1]), B.ctypes.data, n, m, out.ctypes.data)
            return out.view(bool)
        s = _fractions(m)
        P = a[None, None, :] + s[None, :, None] * (B - a)[:, None, :]
        return np.asarray(self.free_at(P).all(axis=1))

    def region(self, cell: Tuple[int, int]) -> np.ndarray:
        """The cells (nx, ny) bool of the region of ``cell``: the 4-connected free cells holding
        it (a path of moves without corner cutting stays in one), as ``scipy.ndimage.label``'s
        default structure labels them (``labels == labels[cell]``, so for a blocked cell the
        blocked cells); a flood fill in C where the library is compiled."""
        native = self._compiled()
        i, j = cell
        if native is None or not self.free[i, j]:
            labels = ndimage.label(self.free)[0]
            return labels == labels[i, j]
        w = self.ny + 2
        mark = np.zeros((self.nx + 2, w), dtype=np.uint8)
        queue = np.empty(self.nx * self.ny, dtype=np.int64)
        native.library.region(native.args[0], w, (i + 1) * w + j + 1, mark.ctypes.data, queue.ctypes.data)
        return mark[1:-1, 1:-1].view(bool)

    def shortcut(self, pts: np.ndarray, cells: int, chunk: int) -> Optional[np.ndarray]:
        """The indices of the points of ``pts`` (K, 2) that line-of-sight shortcutting keeps
        (``replans.Replanning._shortcut``'s rule: each segment to the farthest point of the next
        ``cells`` whose segment is ``visible``, looked for from the farthest in chunks of
        ``chunk``, every chunk sampled as the longest segment needs), computed in C; None
        without the compiled library."""
        native = self._compiled()
        if native is None:
            return None
        pts = np.ascontiguousarray(pts, dtype=float)
        out = np.empty(len(pts), dtype=np.int64)
        n = native.library.shortcut(*native.args, pts.ctypes.data, len(pts), int(cells), int(chunk), out.ctypes.data)
        return out[:n]


@dataclass(frozen=True)
class Blockers:
    """Bounds on what blocks a grid's cells, to show a segment clear without sampling it. Per
    obstacle in ``reach``, (x, y, r, rows): a cell whose centre is at least r from (x, y), or
    on the free side of one of the half-planes ``rows`` ((a, b, c): a x + b y + c >= 0), is out
    of that obstacle's reach; a cell out of every obstacle's reach whose centre is inside the
    box ``inside`` (x0, y0, x1, y1) is free. ``spread`` is the farthest a point is from the
    centre of its cell (half a cell's diagonal)."""

    reach: list
    inside: Tuple[float, float, float, float]
    spread: float

    def clear(self, a: "np.ndarray | Sequence[float]", b: "np.ndarray | Sequence[float]") -> bool:
        """Whether every point of the segment a-b (2,) lies in a free cell: the segment keeps
        ``spread`` from the box's sides and, for every obstacle, ``r + spread`` from its centre
        or ``spread`` (times the row's norm) inside one of its half-planes at both ends (a row
        is linear along the segment, so it is at least its smaller end value everywhere)."""
        ax, ay, bx, by = float(a[0]), float(a[1]), float(b[0]), float(b[1])
        x0, y0, x1, y1 = self.inside
        e = self.spread
        if not (x0 + e <= min(ax, bx) and max(ax, bx) <= x1 - e and y0 + e <= min(ay, by)
                and max(ay, by) <= y1 - e):
            return False
        dx, dy = bx - ax, by - ay
        den = dx * dx + dy * dy
        divisor = den if den > 0 else 1.0
        for cx, cy, r, rows in self.reach:
            u = min(max(((cx - ax) * dx + (cy - ay) * dy) / divisor, 0.0), 1.0)
            qx, qy = ax + u * dx - cx, ay + u * dy - cy
            if qx * qx + qy * qy >= (r + e) * (r + e):
                continue
            if not any(min(na * ax + nb * ay, na * bx + nb * by) + c >= e * math.hypot(na, nb)
                       for na, nb, c in rows):
                return False
        return True


class _Checks(NamedTuple):
    """A grid's compiled segment checks (``Grid._compiled``): the library, the checks' leading
    arguments (the padded cells' address, the row length, the last indices, the frame's
    address), the frame (lower corner and resolution, kept alive for its address), and the
    buffers of ``Grid.visible``'s end points and answers with their addresses."""
    library: SearchLibrary
    args: tuple
    frame: np.ndarray
    ends: np.ndarray
    ends_ptr: int
    answers: np.ndarray
    answers_ptr: int


@functools.lru_cache(maxsize=512)
def _fractions(m: int) -> np.ndarray:
    """``linspace(0, 1, m)``, kept (read-only) for the chord checks of every step."""
    s = np.linspace(0.0, 1.0, m)
    s.flags.writeable = False
    return s


@dataclass(frozen=True)
class Search:
    """What ``grid_search`` found: the ``cells`` (i, j) from the start, to the goal when
    ``complete``, else to the expanded cell nearest the goal by the heuristic (the budget ran out;
    [] when the goal is unreachable), their ``cost`` (the sum of the moves' lengths in cells times
    1 + the extra cost of the cell entered) and the cells ``expanded``."""

    cells: list
    complete: bool
    cost: float
    expanded: int


def astar(free: np.ndarray, start: Tuple[int, int], goal: Tuple[int, int]) -> list:
    """``grid_search``'s cells without extra costs or a budget: the list of (i, j) cells from
    start to goal ([] if unreachable)."""
    return grid_search(free, start, goal).cells


_CHECK_EVERY = 64   # expansions between two looks at the clock of a budgeted search


def grid_search(free: np.ndarray, start: Tuple[int, int], goal: Tuple[int, int],
                extra: Optional[np.ndarray] = None, budget_s: Optional[float] = None) -> Search:
    """8-connected A* without corner cutting, octile heuristic, deterministic tie-breaking
    (``GridSearch`` run once).

    ``extra`` (nx, ny) >= 0: a move into a cell costs its length times 1 + the cell's extra cost
    (the octile heuristic stays admissible, so the path is still a cheapest one). ``budget_s``:
    the search stops after that many seconds of its own time (checked every ``_CHECK_EVERY``
    expansions, and never before the first ones) with the cheapest-looking partial path (to the
    expanded cell nearest the goal by the heuristic), ``complete`` False: an anytime search."""
    search = GridSearch(free, start, goal, extra)
    search.run(deadline=None if budget_s is None else time.perf_counter() + float(budget_s))
    return search.result()


class GridSearch:
    """``grid_search`` as a search that can be run in parts: ``run`` expands cells until the
    goal is reached, the open set is exhausted, ``expansions`` more cells are expanded or the
    ``deadline`` passes; a later ``run`` goes on from there; ``result`` is the ``Search`` so
    far. Run in any number of parts, it expands the same cells in the same order as in one.

    The search runs on the grid padded with a border of blocked cells (no bounds checks); its
    flat indices keep the order of the grid's, so ties break by cell index as on the grid; only
    the cells reached hold a cost (a search costs what it expands, not the grid's size)."""

    def __init__(self, free: np.ndarray, start: Tuple[int, int], goal: Tuple[int, int],
                 extra: Optional[np.ndarray] = None):
        nx, ny = free.shape
        self._w = w = ny + 2   # row length of the padded grid
        padded = np.zeros((nx + 2, w), dtype=bool)
        padded[1:-1, 1:-1] = free
        self._free = fl = padded.tobytes()   # 1 free, 0 blocked (no per-cell Python objects)
        self._weight = None
        if extra is not None:   # the move's factor 1 + extra per padded cell, as Python floats
            wp = np.ones((nx + 2, w))
            wp[1:-1, 1:-1] += extra
            self._weight = array.array("d", wp.tobytes())
        self._goal_ij = (goal[0] + 1, goal[1] + 1)
        s = (start[0] + 1) * w + start[1] + 1
        self._start, self._goal = s, self._goal_ij[0] * w + self._goal_ij[1]
        self._cost = {s: 0.0}
        self._parent = {s: -1}
        self._open = bytearray(fl)   # free and not closed yet (the start counts as free)
        self._open[s] = 1
        self._heap = [(0.0, 0.0, s)]
        self.expanded = 0
        self._best, self._best_h = s, math.inf
        self.complete = s == self._goal
        self.exhausted = False

    @property
    def done(self) -> bool:
        """Whether the search has ended: the goal reached or the open set exhausted."""
        return self.complete or self.exhausted

    def run(self, expansions: Optional[int] = None, deadline: Optional[float] = None) -> bool:
        """Expand at most ``expansions`` more cells (None: no limit) until ``deadline``
        (``time.perf_counter``, checked every ``_CHECK_EVERY`` expansions); returns ``done``."""
        if self.done:
            return True
        w, fl, weight = self._w, self._free, self._weight
        gi, gj = self._goal_ij
        g, s = self._goal, self._start
        cost, parent, open_, heap = self._cost, self._parent, self._open, self._heap
        expanded, best, best_h = self.expanded, self._best, self._best_h
        stop = math.inf if expansions is None else expanded + expansions
        push, pop = heapq.heappush, heapq.heappop
        inf = math.inf
        c_diag = _SQRT2 - 2.0
        while heap and expanded < stop:
            _, h_k, k = heap[0]
            if not open_[k]:
                pop(heap)
                continue
            if k == g:
                self.complete = True
                break
            pop(heap)
            open_[k] = 0
            expanded += 1
            if k == s or h_k < best_h:
                best, best_h = k, h_k
            i, j = divmod(k, w)
            ck = cost[k]
            for di, dj in _STRAIGHT:
                nk = k + di * w + dj
                if open_[nk]:
                    c = ck + (1.0 if weight is None else weight[nk])
                    if c < cost.get(nk, inf):
                        cost[nk] = c
                        parent[nk] = k
                        # octile heuristic dx + dy + (sqrt 2 - 2) min(dx, dy)
                        dx, dy = abs(i + di - gi), abs(j + dj - gj)
                        h = dx + dy + c_diag * (dx if dx < dy else dy)
                        push(heap, (c + h, h, nk))
            for di, dj in _DIAGONAL:
                nk = k + di * w + dj
                # both cells the move passes between must be free
                if open_[nk] and fl[k + dj] and fl[k + di * w]:
                    c = ck + (_SQRT2 if weight is None else _SQRT2 * weight[nk])
                    if c < cost.get(nk, inf):
                        cost[nk] = c
                        parent[nk] = k
                        dx, dy = abs(i + di - gi), abs(j + dj - gj)
                        h = dx + dy + c_diag * (dx if dx < dy else dy)
                        push(heap, (c + h, h, nk))
            if deadline is not None and expanded % _CHECK_EVERY == 0 and time.perf_counter() > deadline:
                break
        self.expanded, self._best, self._best_h = expanded, best, best_h
        self.exhausted = not self.complete and not heap
        return self.done

    def result(self, partial: bool = True) -> Search:
        """The ``Search`` so far: to the goal when complete, [] when exhausted, else the
        partial path to the expanded cell nearest the goal by the heuristic (``partial`` False:
        [], not traced)."""
        if self.exhausted or not (partial or self.complete):   # the goal unreachable, or not traced
            return Search([], False, math.inf, self.expanded)
        end = self._goal if self.complete else self._best
        cells, k, w = [], end, self._w
        while k >= 0:
            i, j = divmod(k, w)
            cells.append((i - 1, j - 1))
            k = self._parent[k]
        return Search(cells[::-1], self.complete, float(self._cost[end]), self.expanded)


_STRAIGHT = ((1, 0), (-1, 0), (0, 1), (0, -1))
_DIAGONAL = ((1, 1), (1, -1), (-1, 1), (-1, -1))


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
