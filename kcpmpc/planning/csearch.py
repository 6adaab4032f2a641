"""``grid.GridSearch`` compiled to C: the same A*, expanding the same cells in the same order, at
the speed of C (a replan's search is then a small part of the control step, not its tail).

Why not a library: scikit-image's ``MCP``/``MCP_Geometric`` is a Dijkstra over the whole grid (no
heuristic, so it expands a disc around the start, and several milliseconds on a 120 x 120 grid),
and it cuts corners (a diagonal move between two blocked cells); scipy's ``csgraph`` has no A*
and would need the grid's graph built for every replan. The search here is ``GridSearch``'s own
loop: the open set a binary heap of (f, h, cell) ordered as Python's tuples are (so ties break by
cell index, the same way), the costs and the heuristic in the same floating-point operations
(compiled with ``-ffp-contract=off``, so no fused multiply-add changes a rounding), the deadline
read on ``time.perf_counter``'s clock (``CLOCK_MONOTONIC``). Its state lives in numpy arrays held
by ``CompiledGridSearch``, so a search runs in parts like ``GridSearch``.

The library is built once with the system's C compiler (``search_compiler``) into
``kcpmpc.core.cache_root()/compiled`` (written atomically, keyed by the source and the compiler)
and loaded with ``ctypes``; without a compiler, or when the build fails (logged once),
``grid_search_for`` gives the Python ``GridSearch``.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import math
import os
import shutil
import subprocess
from typing import Any, Optional, Tuple

import numpy as np

from .grid import GridSearch, Search
from ..core import atomic_path, cache_root

__all__ = ["CompiledGridSearch", "compiled_search_library", "grid_search_for", "search_compiler"]

logger = logging.getLogger(__name__)

_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <time.h>

/* the open set: a binary min-heap of (f, h, k), ordered as Python's tuples */
static int before(double fa, double ha, int64_t ka, double fb, double hb, int64_t kb) {
    if (fa != fb) return fa < fb;
    if (ha != hb) return ha < hb;
    return ka < kb;
}

static void push(double *hf, double *hh, int64_t *hk, int64_t *n, double f, double h, int64_t k) {
    int64_t i = (*n)++;
    while (i > 0) {
        int64_t p = (i - 1) / 2;
        if (!before(f, h, k, hf[p], hh[p], hk[p])) break;
        hf[i] = hf[p]; hh[i] = hh[p]; hk[i] = hk[p];
        i = p;
    }
    hf[i] = f; hh[i] = h; hk[i] = k;
}

static void pop(double *hf, double *hh, int64_t *hk, int64_t *n) {
    int64_t last = --(*n), i = 0;
    if (last == 0) return;
    double f = hf[last], h = hh[last];
    int64_t k = hk[last];
    for (;;) {
        int64_t c = 2 * i + 1;
        if (c >= last) break;
        if (c + 1 < last && before(hf[c + 1], hh[c + 1], hk[c + 1], hf[c], hh[c], hk[c])) c++;
        if (!before(hf[c], hh[c], hk[c], f, h, k)) break;
        hf[i] = hf[c]; hh[i] = hh[c]; hk[i] = hk[c];
        i = c;
    }
    hf[i] = f; hh[i] = h; hk[i] = k;
}

/* the octile distance of a cell offset (dx, dy) from the goal: the heuristic */
static double octile(int64_t dx, int64_t dy, double c_diag) {
    if (dx < 0) dx = -dx;
    if (dy < 0) dy = -dy;
    return (double)(dx + dy) + c_diag * (double)(dx < dy ? dx : dy);
}

static double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* state: [heap size, expanded, best, complete, exhausted]; best_h: [best h]; stop < 0: no limit;
   deadline < 0: none. Returns whether the search is done. */
int grid_search_run(int64_t w, const uint8_t *fl, const double *weight, int64_t gi, int64_t gj,
                    int64_t g, int64_t s, double *cost, int64_t *parent, uint8_t *open,
                    double *hf, double *hh, int64_t *hk, int64_t *state, double *best_h_out,
                    int64_t stop, double deadline, int64_t check_every) {
    static const int sd[4][2] = {{1, 0}, {-1, 0}, {0, 1}, {0, -1}};
    static const int dd[4][2] = {{1, 1}, {1, -1}, {-1, 1}, {-1, -1}};
    const double sqrt2 = 1.4142135623730951, c_diag = sqrt2 - 2.0;
    int64_t n = state[0], expanded = state[1], best = state[2], complete = state[3];
    double best_h = *best_h_out;
    if (complete || state[4]) return 1;
    while (n > 0 && (stop < 0 || expanded < stop)) {
        int64_t k = hk[0];
        double h_k = hh[0];
        if (!open[k]) { pop(hf, hh, hk, &n); continue; }
        if (k == g) { complete = 1; break; }
        pop(hf, hh, hk, &n);
        open[k] = 0;
        expanded++;
        if (k == s || h_k < best_h) { best = k; best_h = h_k; }
        int64_t i = k / w, j = k % w;
        double ck = cost[k];
        for (int m = 0; m < 4; m++) {
            int64_t di = sd[m][0], dj = sd[m][1], nk = k + di * w + dj;
            if (open[nk]) {
                double c = ck + (weight == 0 ? 1.0 : weight[nk]);
                if (c < cost[nk]) {
                    cost[nk] = c; parent[nk] = k;
                    double h = octile(i + di - gi, j + dj - gj, c_diag);
                    push(hf, hh, hk, &n, c + h, h, nk);
                }
            }
        }
        for (int m = 0; m < 4; m++) {
            int64_t di = dd[m][0], dj = dd[m][1], nk = k + di * w + dj;
            if (open[nk] && fl[k + dj] && fl[k + di * w]) {
                double c = ck + (weight == 0 ? sqrt2 : sqrt2 * weight[nk]);
                if (c < cost[nk]) {
                    cost[nk] = c; parent[nk] = k;
                    double h = octile(i + di - gi, j + dj - gj, c_diag);
                    push(hf, hh, hk, &n, c + h, h, nk);
                }
            }
        }
        if (deadline >= 0.0 && expanded % check_every == 0 && now() > deadline) break;
    }
    state[0] = n; state[1] = expanded; state[2] = best; state[3] = complete;
    state[4] = !complete && n == 0;
    *best_h_out = best_h;
    return complete || state[4];
}

/* the cells from the start to cell end, following parent (-1 ends): written to out backwards
   from the end; returns their number */
int64_t grid_search_trace(const int64_t *parent, int64_t end, int64_t *out, int64_t capacity) {
    int64_t n = 0;
    for (int64_t k = end; k >= 0 && n < capacity; k = parent[k]) out[n++] = k;
    return n;
}

/* Grid.visible's samples of the segment a-b: the m fractions of numpy's linspace(0, 1, m), the
   points a + s (b - a), each one's cell of the padded grid (floor((p - lower) / res) + 1, held to
   the border) free. grid: [lower x, lower y, resolution]; padded: (lx + 1, ly + 1) inclusive. */
static int segment_free(const uint8_t *padded, int64_t w, int64_t lx, int64_t ly, const double *grid,
                        double ax, double ay, double bx, double by, int64_t m) {
    double step = 1.0 / (double)(m - 1), dx = bx - ax, dy = by - ay;
    for (int64_t k = 0; k < m; k++) {
        double s = k == m - 1 ? 1.0 : (double)k * step;
        int64_t i = (int64_t)floor((ax + s * dx - grid[0]) / grid[2]) + 1;
        int64_t j = (int64_t)floor((ay + s * dy - grid[1]) / grid[2]) + 1;
        i = i < 0 ? 0 : (i > lx ? lx : i);
        j = j < 0 ? 0 : (j > ly ? ly : j);
        if (!padded[i * w + j]) return 0;
    }
    return 1;
}

/* Grid.visible: out[q] whether the segment from a to B[q] (n, 2) is free at m samples */
void grid_visible(const uint8_t *padded, int64_t w, int64_t lx, int64_t ly, const double *grid,
                  double ax, double ay, const double *B, int64_t n, int64_t m, uint8_t *out) {
    for (int64_t q = 0; q < n; q++) out[q] = (uint8_t)segment_free(padded, w, lx, ly, grid, ax, ay,
                                                                   B[2 * q], B[2 * q + 1], m);
}

/* the 4-connected region of free cells holding cell s of the padded grid (row length w):
   mark[k] = 1 for its cells (mark zeroed before); returns their number */
int64_t grid_region(const uint8_t *padded, int64_t w, int64_t s, uint8_t *mark, int64_t *queue) {
    int64_t head = 0, tail = 0;
    if (!padded[s]) return 0;
    mark[s] = 1;
    queue[tail++] = s;
    while (head < tail) {
        int64_t k = queue[head++], next[4] = {k + w, k - w, k + 1, k - 1};
        for (int q = 0; q < 4; q++) {
            int64_t n = next[q];
            if (padded[n] && !mark[n]) { mark[n] = 1; queue[tail++] = n; }
        }
    }
    return tail;
}

/* Replanning._shortcut on the points pts (n, 2): the indices of the points kept, written to out;
   returns their number. Each segment looks at most `cells` points ahead, from the farthest in
   chunks of `chunk`, every chunk sampled as the longest segment needs. */
int64_t grid_shortcut(const uint8_t *padded, int64_t w, int64_t lx, int64_t ly, const double *grid,
                      const double *pts, int64_t n, int64_t cells, int64_t chunk, int64_t *out) {
    int64_t count = 0, i = 0;
    out[count++] = 0;
    while (i < n - 1) {
        int64_t ahead = n - 1 - i < cells ? n - 1 - i : cells, k = 0;
        double ax = pts[2 * i], ay = pts[2 * i + 1], length = 0.0;
        for (int64_t q = 1; q <= ahead; q++) {
            double dx = pts[2 * (i + q)] - ax, dy = pts[2 * (i + q) + 1] - ay;
            double d = sqrt(dx * dx + dy * dy);
            if (q == 1 || d > length) length = d;
        }
        int64_t m = (int64_t)ceil(length / (0.5 * grid[2])) + 1;
        if (m < 2) m = 2;
        for (int64_t stop = ahead; stop > 1 && k == 0; stop -= chunk) {
            int64_t first = stop - chunk > 1 ? stop - chunk : 1;
            for (int64_t q = stop - 1; q >= first; q--) {   /* the farthest visible of the chunk */
                const double *b = pts + 2 * (i + 1 + q);
                if (segment_free(padded, w, lx, ly, grid, ax, ay, b[0], b[1], m)) { k = q; break; }
            }
        }
        i = i + 1 + k;
        out[count++] = i;
    }
    return count;
}
"""

_FLAGS = ["-O2", "-shared", "-fPIC", "-ffp-contract=off"]
_CHECK_EVERY = 64   # expansions between two looks at the clock (``grid._CHECK_EVERY``'s value)


def search_compiler() -> Optional[str]:
    """The C compiler the search is built with: ``$CC``, else ``cc`` or ``gcc`` on the path."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


@functools.lru_cache(maxsize=1)
def compiled_search_library() -> Optional[Any]:
    """The compiled search (``ctypes`` functions: the search, the tracing of its path, and the
    grid's checks ``Grid.visible``, ``Grid.shortcut`` and ``Grid.region`` use), built on first use and
    cached on disk; None without a C compiler or when the build fails (logged once)."""
    compiler = search_compiler()
    if compiler is None:
        logger.info("no C compiler found; the reference generator's grid search runs in Python")
        return None
    key = hashlib.sha256("\0".join([_SOURCE, compiler, *_FLAGS]).encode()).hexdigest()[:16]
    directory = cache_root() / "compiled"
    lib = directory / f"gridsearch-{key}.so"
    try:
        if not lib.exists():
            directory.mkdir(parents=True, exist_ok=True)
            src = directory / f"gridsearch-{key}.{os.getpid()}.c"
            src.write_text(_SOURCE)
            try:
                with atomic_path(lib) as tmp:
                    subprocess.run([compiler, *_FLAGS, "-o", str(tmp), str(src)], check=True,
                                   capture_output=True, timeout=120)
            finally:
                src.unlink(missing_ok=True)
        loaded = ctypes.CDLL(str(lib))
        fn, trace = loaded.grid_search_run, loaded.grid_search_trace
        visible, shortcut, region = loaded.grid_visible, loaded.grid_shortcut, loaded.grid_region
    except (OSError, subprocess.SubprocessError, AttributeError) as exc:
        logger.warning("the grid search could not be compiled (%s); it runs in Python",
                       str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return None
    fn.restype = ctypes.c_int
    p, i64, f64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
    fn.argtypes = [i64, p, p, i64, i64, i64, i64, p, p, p, p, p, p, p, p, i64, f64, i64]
    trace.restype = i64
    trace.argtypes = [p, i64, p, i64]
    visible.restype = None
    visible.argtypes = [p, i64, i64, i64, p, f64, f64, p, i64, i64, p]
    shortcut.restype = i64
    shortcut.argtypes = [p, i64, i64, i64, p, p, i64, i64, i64, p]
    region.restype = i64
    region.argtypes = [p, i64, i64, p, p]
    return fn, trace, visible, shortcut, region


class CompiledGridSearch:
    """``GridSearch`` run by the compiled loop (``compiled_search_library``): the same
    constructor, ``run``, ``result``, ``done``, ``expanded``, ``complete`` and ``exhausted``, and
    the same cells expanded in the same order, so the same ``Search``."""

    def __init__(self, free: np.ndarray, start: Tuple[int, int], goal: Tuple[int, int],
                 extra: Optional[np.ndarray] = None):
        nx, ny = free.shape
        self._w = w = ny + 2
        padded = np.zeros((nx + 2, w), dtype=np.uint8)
        padded[1:-1, 1:-1] = free
        size = padded.size
        self._free = padded.ravel()
        self._weight: Optional[np.ndarray] = None
        if extra is not None:
            wp = np.ones((nx + 2, w))
            wp[1:-1, 1:-1] += extra
            self._weight = wp.ravel()
        self._goal_ij = (goal[0] + 1, goal[1] + 1)
        s = (start[0] + 1) * w + start[1] + 1
        self._start, self._goal = s, self._goal_ij[0] * w + self._goal_ij[1]
        self._cost = np.full(size, math.inf)
        self._cost[s] = 0.0
        self._parent = np.full(size, -1, dtype=np.int64)
        self._open = self._free.copy()
        self._open[s] = 1
        capacity = 8 * size + 1   # a push per improved neighbour: at most 8 per expanded cell
        self._heap = (np.empty(capacity), np.empty(capacity), np.empty(capacity, dtype=np.int64))
        self._heap[0][0] = self._heap[1][0] = 0.0
        self._heap[2][0] = s
        complete = s == self._goal
        self._state = np.array([1, 0, s, int(complete), 0], dtype=np.int64)
        self._best_h = np.array([math.inf])
        # the arguments of every run but the last three (the arrays never move)
        hf, hh, hk = self._heap
        weight = None if self._weight is None else self._weight.ctypes.data
        self._args = (w, self._free.ctypes.data, weight, self._goal_ij[0], self._goal_ij[1], self._goal, s,
                      self._cost.ctypes.data, self._parent.ctypes.data, self._open.ctypes.data, hf.ctypes.data,
                      hh.ctypes.data, hk.ctypes.data, self._state.ctypes.data, self._best_h.ctypes.data)

    @property
    def expanded(self) -> int:
        return self._state.item(1)

    @property
    def complete(self) -> bool:
        return bool(self._state.item(3))

    @property
    def exhausted(self) -> bool:
        return bool(self._state.item(4))

    @property
    def done(self) -> bool:
        """Whether the search has ended: the goal reached or the open set exhausted."""
        return self.complete or self.exhausted

    def run(self, expansions: Optional[int] = None, deadline: Optional[float] = None) -> bool:
        """``GridSearch.run``: at most ``expansions`` more cells, until ``deadline``."""
        if self.done:
            return True
        library = compiled_search_library()
        assert library is not None   # built by ``grid_search_for`` before this search was made
        stop = -1 if expansions is None else self.expanded + int(expansions)
        library[0](*self._args, stop, -1.0 if deadline is None else float(deadline), _CHECK_EVERY)
        return self.done

    def result(self, partial: bool = True) -> Search:
        """``GridSearch.result``: to the goal when complete, [] when exhausted, else the partial
        path to the expanded cell nearest the goal by the heuristic (``partial`` False: [])."""
        if self.exhausted or not (partial or self.complete):
            return Search([], False, math.inf, self.expanded)
        end = self._goal if self.complete else self._state.item(2)
        library = compiled_search_library()
        assert library is not None
        out = np.empty(self.expanded + 1, dtype=np.int64)   # a path holds expanded cells and its end
        n = library[1](self._parent.ctypes.data, end, out.ctypes.data, len(out))
        i, j = np.divmod(out[n - 1::-1], self._w)
        cells = list(zip((i - 1).tolist(), (j - 1).tolist()))
        return Search(cells, self.complete, float(self._cost[end]), self.expanded)


def grid_search_for(free: np.ndarray, start: Tuple[int, int], goal: Tuple[int, int],
                    extra: Optional[np.ndarray] = None) -> "CompiledGridSearch | GridSearch":
    """The compiled search when its library loads, else ``GridSearch``: the same search either way."""
    if compiled_search_library() is not None:
        return CompiledGridSearch(free, start, goal, extra)
    return GridSearch(free, start, goal, extra)
