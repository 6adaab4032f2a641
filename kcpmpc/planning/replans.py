"""When and how the reference generator plans (``Replanning``, the third layer of
``ReferenceGenerator``; data flow: ``extents`` -> ``field`` -> ``route`` -> ``replans`` ->
``waypoint`` -> ``reference``).

A plan is a job (``PlanJob``) done in steps: the grid (``field``), the goal, the search, the
smoothing. The goal is the target's cell if that cell is free and connected to the start (checked
with the start's region (``Grid.region``: a flood fill, or ``scipy.ndimage.label``), so A* never exhausts the grid: beforehand, or, when the last plan
reached the target, once the search has not ended within its first call, and in a plan searched
to its end within one call, once it has not ended within ``SEARCH_FIRST_CELLS`` cells); otherwise the free cell
of the start's component nearest to the target (a warning is logged once per target). The search
is ``grid.GridSearch`` (compiled: ``csearch``; 8-connected A*, octile heuristic, no corner
cutting, ties broken by cell index, so the symmetric deadlock is broken the same way every time)
with the pockets' extra cost.
A replan's search is anytime: at most ``search_per_call`` cells a call, the current path followed
meanwhile, and within ``budget_ms``.

The cell path is shortened by line-of-sight shortcutting against the blocked grid (``_shortcut``;
segments sampled every half cell). With ``margin >= ~0.96 * resolution`` a segment through free
cells keeps the true clearance ``Delta + radius`` (half a cell diagonal plus a quarter cell of
sampling, using that signed distances are 1-Lipschitz); the default margin equals the default
resolution. A periodic replan replaces the current path only when it is shorter by more than
``hysteresis`` (``_keeps``).

Stalls and escapes (``_stuck``, ``_escape``): see ``ReferenceGenerator``'s docstring.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import ClassVar, Optional, Tuple

import numpy as np

from .extents import is_static, swept_distance
from .field import AUTO_PAD_LARGE
from .csearch import CompiledGridSearch, grid_search_for
from .grid import Grid, GridSearch, arc_lengths, point_at, project
from .route import PathChecks
from ..core import ProgressMonitor

__all__ = ["PlanJob", "Replanning", "SEARCH_FIRST_CELLS", "SHORTCUT_CELLS", "SHORTCUT_CHUNK"]

logger = logging.getLogger("kcpmpc.planning.reference")

SHORTCUT_CELLS = 80     # path cells a shortcut segment looks ahead (4 m at the default 0.05 m)
SHORTCUT_CHUNK = 16     # of them checked at once, from the farthest
#: the cells a plan searched to its end within one call expands toward the target before the
#: free regions are labelled to tell whether it can reach it (labelling a 120 x 120 grid costs
#: about what a thousand expansions do)
SEARCH_FIRST_CELLS = 1000


@dataclass
class PlanJob:
    """A plan whose search is under way: the call it was started by, the path it may replace
    (periodic replans: the hysteresis), the grid, the start point, the goal cell and point,
    the search, and whether the goal is the target searched for before labelling."""

    call: tuple
    previous: Optional[tuple]
    grid: Grid
    start_pt: np.ndarray
    goal: Tuple[int, int]
    goal_pt: np.ndarray
    search: Optional[CompiledGridSearch | GridSearch]   # None: to be labelled first (``Replanning._label``)
    optimistic: bool


class Replanning(PathChecks):
    """Plans (started, searched in parts, smoothed, kept by hysteresis) and escapes from stalls:
    the third layer of ``ReferenceGenerator`` (see the module docstring)."""

    #: whether a plan for the target the last plan reached searches before labelling the regions
    _search_first: ClassVar[bool] = True

    lookahead: float
    escape_after: Optional[int]
    pocket_radius: float
    pocket_cost: float
    n_replans_: int
    replan_complete_: bool
    waiting_: bool
    escaping_: bool
    n_escapes_: int
    pockets_: np.ndarray
    _grid: Optional[Grid]
    _calls_since_plan: int
    _monitor: ProgressMonitor
    _escape_distance: float          # distance to the target to beat to end an escape
    _deadline: Optional[float]       # perf_counter time the current search must end by
    _job: Optional[PlanJob]          # the plan whose search is under way

    def _plan(self, position, target, obstacles, t, delta, radius, periodic: bool = False,
              expansions: Optional[int] = None, search_first: bool = True) -> None:
        """Start a plan (the grid, the start, the goal and the search) and, with ``expansions``
        None, run its search to the end (``_advance``); otherwise the rest is done at the next
        calls (``_advance`` with ``expansions`` cells a call: the grid was this call's work).
        ``search_first``: when the last plan reached the target, search for it before labelling
        the free regions (``_label``). A periodic replan keeps the last path by hysteresis
        unless the static map has changed."""
        previous = (self.path_, self._arc, self.goal_) if periodic and not self._map_changed() else None
        self.n_replans_ += 1
        self._calls_since_plan = 0
        self._scene = (delta, radius)   # a periodic check on the same scene skips (``_unchanged``)
        self._job = None
        grid = self._grid = self._build_grid(position, target, obstacles, t, delta, radius)
        if not grid.free.any():
            self._warn_once("blocked", "reference: no free cell in the tightened workspace; stopping")
            self._set_path(position[None], None)
            return
        start_pt = position
        if not grid.free_point(position):
            self._warn_once("start", "reference: position inside the inflated obstacles; "
                                     "leading out first", logging.DEBUG)  # routine near an obstacle
            start_pt = self._exit_point(grid, position, obstacles, t, delta, radius)
        tc = grid.cell(target)
        call = (position, target, obstacles, t, delta, radius)
        if (search_first and self._search_first and grid.free_point(target)
                and (expansions is None or self.goal_ is not None and np.array_equal(self.goal_, target))):
            # searched to its end in this call, or the last plan reached the target (so most likely
            # this one can): the search tells, and the regions are labelled only when it does not
            # end within its first cells (``_advance``)
            self._job = PlanJob(call, previous, grid, start_pt, tc, target,
                                self._cell_search(grid, grid.cell(start_pt), tc), True)
        else:   # the regions to be labelled (``_label``)
            self._job = PlanJob(call, previous, grid, start_pt, tc, target, None, False)
        if expansions is None:
            self._advance(None)

    def _label(self, job: PlanJob, expansions: Optional[int], region: Optional[np.ndarray] = None) -> None:
        """Find the start's free region of the job's grid (``Grid.region``, or take ``region``)
        and give the job its goal and search: the target if its cell is free and in the start's
        region, else the free cell of that region nearest the target (the automatic box first
        enlarged once: maybe the way round is outside it, a new plan)."""
        grid = job.grid
        start = grid.cell(job.start_pt)
        region = grid.region(start) if region is None else region
        position, target, obstacles, t, delta, radius = job.call
        tc = grid.cell(target)
        if grid.free_point(target) and region[tc]:
            job.goal, job.goal_pt = tc, target
        else:
            if self._bounds is None and self._auto_pad < AUTO_PAD_LARGE:
                # maybe the way round is outside the automatic box: try once with a larger one
                self._auto_pad, self._box = AUTO_PAD_LARGE, None
                self.n_replans_ -= 1
                return self._plan(position, target, obstacles, t, delta, radius, job.previous is not None, expansions)
            self._warn_once("goal", f"reference: target {target.tolist()} is blocked or unreachable; "
                                    "heading for the nearest reachable free point")
            idx = np.flatnonzero(region.ravel())
            k = idx[int(np.argmin(np.sum((grid.centres[idx] - target) ** 2, axis=1)))]
            job.goal, job.goal_pt = divmod(int(k), grid.ny), grid.centres[k]
        job.optimistic = False
        job.search = self._cell_search(grid, start, job.goal)

    def _advance(self, expansions: Optional[int]) -> None:
        """Run the pending plan's search for ``expansions`` more cells (None: to the end) within
        the budget; once it has ended, the path (``_route``) replaces the current one unless the
        hysteresis keeps that. A search that has not ended keeps the current path (or, without
        one, the robot holds its position meanwhile) and goes on at the next call. A plan
        without a search yet has its regions labelled (``_label``). A search for the target
        (before labelling) that does not end in its first call of cells has the regions
        labelled at the next call; one whose target is out of the start's region gets the
        reachable point nearest the target as its goal and a new search. In calls of
        ``expansions`` cells, a search that ends is smoothed into the path at the next call
        (each call after the one that built the grid does one of the three: search, label,
        smooth)."""
        job = self._job
        if job is None:
            return
        if job.search is None:
            self._label(job, expansions)
            if expansions is None and self._job is job:
                self._advance(None)
            return
        if job.optimistic and expansions is None and not job.search.done:
            # within this call: the regions are labelled only if the search for the target has
            # not ended within its first ``SEARCH_FIRST_CELLS`` cells (the same plan either way)
            if job.search.expanded < SEARCH_FIRST_CELLS:
                job.search.run(SEARCH_FIRST_CELLS - job.search.expanded, self._deadline)
            if not job.search.done and self._remaining() != 0.0 and self._cut_off(job, None):
                if self._job is job:
                    self._advance(None)
                return
        if job.optimistic and job.search.expanded and not job.search.done and expansions is not None:
            # a search for the target that did not end in its first call: the regions are
            # labelled in this call, in place of its cells, to tell whether it can end
            self._cut_off(job, expansions)
            return
        if not job.search.done:
            job.search.run(expansions, self._deadline)
            if job.search.exhausted and job.optimistic:   # the target is out of the start's region
                job.search = None
                if expansions is None:
                    self._advance(None)
                return
            if job.search.done and expansions is not None:
                return   # a call either searches or smooths: the next smooths
        if job.search.done:
            self._job = None
        position = job.call[0]
        # an unfinished search's partial path is not used (``_route`` keeps the current path)
        path = self._route(job.grid, position, job.start_pt, job.goal, job.goal_pt, job.search.result(partial=False))
        if path is None:   # not ended (or the budget ran out): keep the current path meanwhile
            return
        if (job.previous is not None and job.start_pt is position
                and self._keeps(job.previous, path, job.goal_pt, position)):
            return
        self._set_path(path, job.goal_pt)

    def _cut_off(self, job: PlanJob, expansions: Optional[int]) -> bool:
        """Whether the target of a search for it (``job.optimistic``, which this ends) is out of
        the start's region; if so the regions are labelled (``_label`` with ``expansions``)."""
        region = job.grid.region(job.grid.cell(job.start_pt))
        job.optimistic = False
        if region[job.goal]:
            return False
        self._label(job, expansions, region)
        return True

    def _cell_search(self, grid: Grid, start: Tuple[int, int],
                     goal: Tuple[int, int]) -> CompiledGridSearch | GridSearch:
        """The search (``GridSearch``, compiled where it can be: ``csearch.grid_search_for``) from
        cell ``start`` to ``goal`` with the pockets' extra cost."""
        return grid_search_for(grid.free, start, goal, self._pocket_cost(grid))

    def _route(self, grid: Grid, position, start_pt, goal, goal_pt, search=None) -> Optional[np.ndarray]:
        """The path from the position to ``goal_pt`` (in the goal cell ``goal``): A* from the
        cell of ``start_pt`` (the position, or the exit point leading out of the blocked
        region) with the pockets' extra cost (``search``, if it was run already), smoothed,
        after the position when it is not ``start_pt``. When the budget runs out: None (the
        current path kept; without one the robot holds its position: a partial path, to the
        expanded cell nearest the goal by the heuristic, can lead into a dead end)."""
        if search is None:
            found = self._cell_search(grid, grid.cell(start_pt), goal)
            found.run(None, self._deadline)
            search = found.result(partial=False)
        self.replan_complete_ = search.complete
        if not search.complete:
            if len(self.path_) < 2:
                self._set_path(position[None], None)
            return None
        pts = grid.centres[[i * grid.ny + j for i, j in search.cells[1:-1]]].reshape(-1, 2)
        smooth = self._shortcut(grid, np.vstack([start_pt, pts, goal_pt]))
        return smooth if start_pt is position else np.vstack([position, smooth])

    def _remaining(self) -> Optional[float]:
        """Seconds left of the current replan's budget (None: unbounded)."""
        return None if self._deadline is None else max(0.0, self._deadline - time.perf_counter())

    def _pocket_cost(self, grid: Grid) -> Optional[np.ndarray]:
        """The extra cost (nx, ny) of the cells in a marked pocket (None without pockets)."""
        if not len(self.pockets_):
            return None
        extra = np.zeros((grid.nx, grid.ny))
        res, lower = grid.resolution, grid.lower
        cells = grid.centres.reshape(grid.nx, grid.ny, 2)
        for x, y, r in self.pockets_.tolist():
            (i0, j0), (i1, j1) = (np.clip(np.floor((np.array([x, y]) + sign * r - lower) / res).astype(int)
                                          + (sign > 0), 0, [grid.nx, grid.ny]) for sign in (-1, 1))
            block = cells[i0:i1, j0:j1]
            inside = (block[..., 0] - x) ** 2 + (block[..., 1] - y) ** 2 <= r * r
            extra[i0:i1, j0:j1][inside] = self.pocket_cost
        return extra

    def _keeps(self, previous, path, goal_pt, position) -> bool:
        """Hysteresis: the current path (clear, same goal) stays unless the new one is shorter
        by more than ``hysteresis``."""
        old_path, old_arc, old_goal = previous
        if old_goal is None or len(old_path) < 2 or not np.allclose(old_goal, goal_pt):
            return False
        old_left = old_arc[-1] - project(old_path, old_arc, position)
        new_len = float(arc_lengths(path)[-1])
        return old_left <= (1.0 + self.hysteresis) * new_len

    @staticmethod
    def _shortcut(grid: Grid, pts: np.ndarray) -> np.ndarray:
        """Line-of-sight shortcutting, each segment looking at most ``SHORTCUT_CELLS`` path
        cells ahead (a longer look costs cells^2 samples on large grids and smooths nothing the
        look-ahead would see). Each segment goes to the farthest visible cell: the cells are
        checked from the farthest in chunks of ``SHORTCUT_CHUNK``, all sampled as the longest
        segment needs, until one is visible (else the next cell). A farthest cell that the
        grid's ``Blockers`` show visible is taken without sampling (sampled, it is visible).
        The same rule runs in C where the grid search is compiled (``Grid.shortcut``: every
        chunk sampled, so the same points are kept)."""
        kept = grid.shortcut(pts, SHORTCUT_CELLS, SHORTCUT_CHUNK)
        if kept is not None:
            return pts[kept]
        out, i = [pts[0]], 0
        blockers = grid.blockers
        while i < len(pts) - 1:
            ahead = pts[i + 1:i + 1 + SHORTCUT_CELLS]
            if blockers is not None and blockers.clear(pts[i], ahead[-1]):
                i += len(ahead)
                out.append(pts[i])
                continue
            length = float(np.max(np.linalg.norm(ahead - pts[i], axis=1)))
            k = 0
            for stop in range(len(ahead), 1, -SHORTCUT_CHUNK):
                first = max(1, stop - SHORTCUT_CHUNK)
                vis = grid.visible(pts[i], ahead[first:stop], length)
                if vis.any():
                    k = first + int(np.flatnonzero(vis)[-1])
                    break
            i = i + 1 + k
            out.append(pts[i])
        return np.asarray(out)

    # -- stalls and escapes -----------------------------------------------------------------
    def _forget_pockets(self, position, target) -> None:
        """A new target: no pockets, no escape, progress counted afresh."""
        self.pockets_ = np.zeros((0, 3))
        self.escaping_ = self.waiting_ = self._squeeze = False
        self._monitor.start(position, target)
        self._escape_distance = math.inf

    def _stuck(self, position, target, obstacles, t, delta, radius) -> bool:
        """Record the position's progress (``ProgressMonitor``); True when the robot has made
        none for ``escape_after`` calls and no moving obstacle is in its way (``waiting_``)."""
        if self.escape_after is None:
            return False
        monitor = self._monitor
        if self.escaping_ and float(np.hypot(*(position - target))) < self._escape_distance:
            self.escaping_ = False
        if self.waiting_:
            self.waiting_ = self._mover_in_way(position, obstacles, t, delta, radius)
            if self.waiting_:
                monitor.update(position, target, 0, waiting=True)
            else:   # the way is clear: time to move on before an escape
                monitor.start(position, target)
            return False
        monitor.update(position, target, 0)
        if not monitor.stalled:
            return False
        self.waiting_ = self._mover_in_way(position, obstacles, t, delta, radius)
        return not self.waiting_

    def _ahead(self, position, back: float = 0.0) -> np.ndarray:
        """Points of the path from ``back`` metres behind the position's projection to
        ``lookahead`` ahead of it (every half ``pocket_radius``), the position first."""
        if len(self.path_) < 2:
            return position[None]
        s = self._progress(position)
        n = max(2, int(math.ceil((self.lookahead + back) / (0.5 * self.pocket_radius))) + 1)
        arcs = np.clip(np.linspace(s - back, s + self.lookahead, n), 0.0, self._arc[-1])
        return np.vstack([position, point_at(self.path_, self._arc, arcs)])

    def _mover_in_way(self, position, obstacles, t, delta, radius) -> bool:
        """Whether a moving obstacle is within ``Delta + radius + margin + lookahead`` of the
        position or of the path's next ``lookahead`` metres."""
        moving = [o for o in obstacles if not is_static(o, t)]
        if not moving:
            return False
        reach = delta + radius + self.margin + self.lookahead
        P = self._ahead(position)
        d = np.full(len(P), np.inf)
        for o in moving:
            np.minimum(d, swept_distance(o, P, t, self.prediction_horizon, self.resolution), out=d)
        return bool(d.min() < reach)

    def _escape(self, position, target, obstacles, t, delta, radius) -> None:
        """Mark the path ahead as a pocket and replan round it (see the class docstring)."""
        P = self._ahead(position, back=self.pocket_radius)
        self.pockets_ = np.vstack([self.pockets_, np.column_stack([P, np.full(len(P), self.pocket_radius)])])
        self.escaping_ = True
        self.n_escapes_ += 1
        self._escape_distance = min(self._escape_distance, float(np.hypot(*(position - target))))
        logger.info("reference: no progress for %d calls; replanning round the pocket at %s (escape %d)",
                    self.escape_after, np.round(position, 2).tolist(), self.n_escapes_)
        self._monitor.start(position, target)
        self._plan(position, target, obstacles, t, delta, radius, search_first=False)
        if not self._squeeze and self.margin > 0 and (self.goal_ is None or not np.array_equal(self.goal_, target)):
            # the target is out of reach of the robot's free region: plan through the gaps that
            # keep Delta + radius without the grid's extra margin, for the rest of this target
            self._squeeze = True
            self._plan(position, target, obstacles, t, delta, radius, search_first=False)

