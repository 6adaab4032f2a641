"""The C library of the reference generator's grid: the A* of ``grid.GridSearch`` (run by
``csearch.CompiledGridSearch``) and the grid's segment checks (``grid.Grid.visible``,
``Grid.shortcut``, ``Grid.region``), each the same floating-point operations as the Python it
replaces (compiled with ``-ffp-contract=off``, so no fused multiply-add changes a rounding), so
the same answers.

It also lowers a grid's distance field by discs (``grid_discs``: ``field.ObstacleField``'s field
of the obstacles whose distance is their bounding circle's), in the same operations as numpy.

The library is built once with the system's C compiler (``search_compiler``) into
``kcpmpc.core.cache_root()/compiled`` (written atomically, keyed by the source and the compiler)
and loaded with ``ctypes``; without a compiler, or when the build fails (logged once),
``compiled_search_library`` is None and the Python code runs.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import shutil
import subprocess
from typing import Any, NamedTuple, Optional

from ..core import atomic_path, cache_root

__all__ = ["SearchLibrary", "compiled_search_library", "search_compiler"]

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

/* ObstacleField's field of discs on a grid's cells: for each disc q (discs[9 q ..]: its window of
   cells i0, j0, i1, j1, its displacement ox, oy, its centre at rest cx, cy and its radius r),
   d[i ny + j] over the window lowered to hypot((x - ox) - cx, (y - oy) - cy) - r - less at the
   cell's centre (x, y) = centres[2 (i ny + j) ..], as np.minimum lowers it (a NaN kept) */
void grid_discs(double *d, int64_t ny, const double *centres, const double *discs, int64_t n, double less) {
    for (int64_t q = 0; q < n; q++) {
        const double *disc = discs + 9 * q;
        int64_t i0 = (int64_t)disc[0], j0 = (int64_t)disc[1], i1 = (int64_t)disc[2], j1 = (int64_t)disc[3];
        double ox = disc[4], oy = disc[5], cx = disc[6], cy = disc[7], r = disc[8];
        for (int64_t i = i0; i < i1; i++) {
            for (int64_t j = j0; j < j1; j++) {
                int64_t k = i * ny + j;
                double w = hypot((centres[2 * k] - ox) - cx, (centres[2 * k + 1] - oy) - cy) - r;
                w = w - less;
                if (w < d[k] || w != w) d[k] = w;
            }
        }
    }
}
"""

_FLAGS = ["-O2", "-shared", "-fPIC", "-ffp-contract=off"]


def search_compiler() -> Optional[str]:
    """The C compiler the search is built with: ``$CC``, else ``cc`` or ``gcc`` on the path."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


class SearchLibrary(NamedTuple):
    """The compiled library's ``ctypes`` functions: the search and the tracing of its path
    (``CompiledGridSearch``), the grid's checks (``Grid.visible``, ``Grid.shortcut``,
    ``Grid.region``), and the field of discs on a grid's cells (``ObstacleField``)."""
    search: Any
    trace: Any
    visible: Any
    shortcut: Any
    region: Any
    discs: Any


@functools.lru_cache(maxsize=1)
def compiled_search_library() -> Optional[SearchLibrary]:
    """The compiled search (``SearchLibrary``: the search, the tracing of its path, the grid's
    checks ``Grid.visible``, ``Grid.shortcut`` and ``Grid.region`` use, and the field of discs),
    built on first use and cached on disk; None without a C compiler or when the build fails (logged once)."""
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
        discs = loaded.grid_discs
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
    discs.restype = None
    discs.argtypes = [p, i64, p, p, i64, f64]
    return SearchLibrary(fn, trace, visible, shortcut, region, discs)
