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

The C source and its build are ``native``'s (the library also holds the grid's segment
checks); without a compiler, or when the build fails, ``grid_search_for`` gives the Python
``GridSearch``.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

from .grid import GridSearch, Search
from .native import compiled_search_library

__all__ = ["CompiledGridSearch", "grid_search_for"]

_CHECK_EVERY = 64   # expansions between two looks at the clock (``grid._CHECK_EVERY``'s value)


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
        self._goal_ij = (goal[0] + 1, goal[1] + 1)
        s = (start[0] + 1) * w + start[1] + 1
        self._start, self._goal = s, self._goal_ij[0] * w + self._goal_ij[1]
        capacity = 8 * size + 1   # a push per improved neighbour: at most 8 per expanded cell
        # the search's arrays in one block of 8-byte words (one allocation, one address): the
        # cost, the parent, the heap's f, h and cell, the state, the best h, the open flags
        # (size bytes), then the weights
        words = 2 * size + 3 * capacity + 6 + (size + 7) // 8
        block = np.empty(words + (size if extra is not None else 0))
        base = block.ctypes.data
        at = np.cumsum([0, size, size, capacity, capacity, capacity, 5, 1]).tolist()
        self._cost = block[at[0]:at[1]]
        self._cost.fill(math.inf)
        self._cost[s] = 0.0
        self._parent = block[at[1]:at[2]].view(np.int64)   # read only along the cells reached
        self._parent[s] = -1
        self._heap = (block[at[2]:at[3]], block[at[3]:at[4]], block[at[4]:at[5]].view(np.int64))
        self._heap[0][0] = self._heap[1][0] = 0.0
        self._heap[2][0] = s
        complete = s == self._goal
        self._state = block[at[5]:at[6]].view(np.int64)
        self._state[:] = (1, 0, s, int(complete), 0)
        self._best_h = block[at[6]:at[7]]
        self._best_h[0] = math.inf
        self._open = block[at[7]:words].view(np.uint8)[:size]
        self._open[:] = self._free
        self._open[s] = 1
        self._weight: Optional[np.ndarray] = None
        if extra is not None:
            self._weight = block[words:].reshape(nx + 2, w)
            self._weight.fill(1.0)
            self._weight[1:-1, 1:-1] += extra
            self._weight = self._weight.ravel()
        self._block = block   # the arrays' memory, kept with them
        # the arguments of every run but the last three (the arrays never move)
        address = [base + 8 * a for a in at]
        self._args = (w, self._free.ctypes.data, None if extra is None else base + 8 * words, self._goal_ij[0],
                      self._goal_ij[1], self._goal, s, address[0], address[1], address[7], address[2], address[3],
                      address[4], address[5], address[6])
        self._parent_address = address[1]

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
        library.search(*self._args, stop, -1.0 if deadline is None else float(deadline), _CHECK_EVERY)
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
        n = library.trace(self._parent_address, end, out.ctypes.data, len(out))
        i, j = np.divmod(out[n - 1::-1], self._w)
        cells = list(zip((i - 1).tolist(), (j - 1).tolist()))
        return Search(cells, self.complete, float(self._cost[end]), self.expanded)


def grid_search_for(free: np.ndarray, start: Tuple[int, int], goal: Tuple[int, int],
                    extra: Optional[np.ndarray] = None) -> "CompiledGridSearch | GridSearch":
    """The compiled search when its library loads, else ``GridSearch``: the same search either way."""
    if compiled_search_library() is not None:
        return CompiledGridSearch(free, start, goal, extra)
    return GridSearch(free, start, goal, extra)
