"""Reference generators: the local waypoint handed to the MPC at every step (Algorithm 1, line 9).

``ReferenceGenerator`` plans, for the single integrator ``p+ = p + dt * v``, a collision-free path
from the current position to the current target through the free space *tightened* by the
conformal margin Delta (plus the robot radius and a small grid ``margin``), and returns the point
``lookahead`` metres ahead on that path. The MPC then only has to track a nearby waypoint that lies
in tightened free space, so it keeps the clearance Delta proactively instead of reacting to it.

Why a grid search (A*, 8-connected, octile heuristic) and not something else:

* A short-horizon QP that pushes the reference away from obstacles with half-spaces is a local
  method. It stalls in local minima: behind a wall, in front of a gap that is off the direct
  line, and in the *symmetric deadlock* (obstacle exactly on the start-target line), where the
  repulsions balance and the reference stops in front of the obstacle.
* Sampling planners (RRT, PRM) escape those minima but are random: without fixed seeds and care
  the waypoint changes from run to run and from step to step, which makes closed-loop results
  irreproducible and the reference jittery.
* A grid search is complete at its resolution (if a corridor at least one free cell wide exists,
  it is found), deterministic (ties are broken by cell index, so the symmetric deadlock is broken
  the same way every time), and cheap at the sizes involved (a 6 m x 6 m box at 0.05 m is
  120 x 120 cells).

The generator is built in layers, one module each, in the order the data flows (each reads the
one before it):

1. ``extents``: the obstacles' bounding circles over time, the swept distance of a moving obstacle.
2. ``field`` (``ObstacleField``): the distance field and the grid of the tightened free space.
3. ``route`` (``PathChecks``): the current path, its caches, and the check that it is still clear.
4. ``replans`` (``Replanning``): plans (goal, anytime search, smoothing, hysteresis) and escapes.
5. ``waypoint`` (``Waypoints``): the waypoint on the path, or an evasive one.
6. ``reference`` (this module): the settings, and the call that decides what to do each step.

A good ``lookahead`` is a large part of what the MPC can travel over its horizon,
``v_max * N * dt`` (1 m/s * 10 * 0.1 s = 1 m for the unicycle): the default 0.8 m. Measured in
closed loop on the shipped examples (27 runs): 0.4 m made the robot crawl behind its own waypoint
(1752 steps in all), 0.8 m took 1477 with no collision.

Replanning starts every ``replan_every`` calls (unless a replan is under way, or the scene is
unchanged, or no new path could beat the current one), when the target changes, and when the
rest of the current path becomes blocked. Between replans a call costs a projection on the path
(shared by the blocked check and the waypoint), a chord check and the moving obstacles near the
path. A replan reuses the cell centres and their distance to the workspace walls while the box is
the same, and the static obstacles' field while the static scene is the same.

Special cases, none of which raise in the control loop:

* ``Delta = +inf`` (an infinite conformal margin: maximally conservative): return the position.
* The position's cell is blocked (pushed in by noise, or Delta grew): the plan starts at an exit
  point ``p + (Delta + radius + margin - d(p) + resolution) * grad d(p) / |grad d(p)|`` (``d`` is
  the swept distance field, gradient by central differences), or at the nearest free cell when
  that exit point is blocked too, and the waypoint is that exit point: straight out.
* No free cell at all: return the position (stop), with a warning.

``TargetOnlyReference`` returns the target itself: the soft-constraints-only baseline, which
deadlocks in front of a symmetric obstacle.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np

from .native import compiled_search_library
from .extents import as_point, workspace_bounds
from .field import AUTO_PAD, MAX_CELLS
from .waypoint import Waypoints
from ..core import ProgressMonitor, check_number

__all__ = ["ReferenceGenerator", "TargetOnlyReference"]


@dataclass
class ReferenceGenerator(Waypoints):
    """Grid A* reference generator keeping the tightened clearance Delta (see module docstring).

    Settings:
        workspace: None (automatic box around position, target and obstacles, padded by 1 m), a
            (lower, upper) pair of 2-vectors, or an object with ``.lower`` and ``.upper``.
        resolution: grid cell size [m] (0.05).
        margin: extra inflation beyond ``Delta + radius`` [m] (0.05); keep it >= ~0.96 *
            resolution for the shortcut segments to keep the clearance exactly.
        lookahead: arc length [m] of the waypoint ahead on the path (0.8, ~ 0.8 v_max * N * dt).
        replan_every: replan every this many calls at the latest (5).
        hysteresis: a periodic replan replaces the current path (still clear, same goal) only
            when that path is more than this fraction longer than the new one (0.2). Without
            it the route around a moving obstacle flips from side to side as the obstacle moves.
        prediction_horizon: time window [s] of the predicted sweep of moving obstacles (0.0: the
            obstacles where they are now). The MPC already extrapolates each obstacle over its
            own horizon with half-spaces; the reference only has to choose the way around. A
            sweep narrows gaps and made the robot wait beside moving obstacles in closed loop
            (1.0 s: 1758 steps over the 27 runs above, 0.0 s: 1477, both collision-free).
        static_map: None, or a map of static structure planned on as a whole besides the
            obstacles (``kcpmpc.world.OccupancyMap``: anything with ``distance(P)``, a lower
            bound of the points' distance to it): its cells closer than Delta + radius + margin
            are blocked, so the route goes round the whole map, not only the obstacles given;
            the map's own pieces among the obstacles given (``MapPlant``'s: the map's fixed
            ``pieces``; a map whose pieces change, ``ScanMap``'s: the objects whose ids are in its
            ``piece_ids``) are left out, so the scene the planner sees does not change as they
            come and go. A map with a
            ``version`` (a number that changes whenever its blocked cells do: a map built from
            scans, ``kcpmpc.perception.ScanMap``) has its field rebuilt at the next plan after a
            change: a periodic replan is then neither skipped nor keeps the current path.

        escape_after: calls without progress toward the target (``kcpmpc.core.ProgressMonitor``'s
            definition) after which the robot is taken to be stuck (25; None: never): unless a
            moving obstacle is in its way (``waiting_``), the path ahead is marked as a pocket and
            the route replanned round it (``escaping_``; see "Stalls and escapes" below).
        pocket_radius: radius [m] of the discs marking a pocket (0.4).
        pocket_cost: extra cost per cell of a pocket's cells in the grid search (10: a path
            through a pocket counts 11 times its length there, so a way round up to that much
            longer is preferred, and a pocket that is the only way stays passable).
        budget_ms: the time [ms] a replan's search may take (None: unbounded). A search that
            runs out keeps the current path (or, without one, holds the position: the waypoint
            is the position) and goes on at the next calls.
        search_per_call: the cells a call may expand of the search of a periodic replan or of
            one for a new target (100; the call that starts it builds its grid and the search
            starts at the next call; None: every plan is searched to its end in the call that
            starts it). A search that needs more goes on at the next calls on the grid it
            started on, the current path followed meanwhile: replanning is anytime, and a
            call's cost bounded by a count, so the closed loop stays deterministic. A path that
            becomes blocked is replanned at once (a replan under way is dropped; over two calls
            as ``split_blocked_beyond`` says), and the first plan (no path to follow), escapes
            and ``replan`` search to the end in the call.
        split_blocked_beyond: with ``search_per_call`` set and a path to follow, a path that has
            become blocked farther than this arc length [m] ahead of the position's projection
            is replanned over two calls (None, the default: never): the call that finds it blocked
            builds the grid and gives the blocked path's waypoint once more (the waypoint only
            guides, and the MPC's own constraints keep the clearance), the next call searches
            that grid to its end and smooths the new path, the path a replan within the call
            finds. No call then does a whole replan. A nearer block is replanned within the
            call; the default replans every block within its call (following a path blocked
            within the look-ahead for one more call can cost the robot steps).
        evade_within: seconds [s] (None, the default: never; for example 1.0). When a moving
            obstacle's straight course at its measured velocity (its bounding circle grown by Delta + radius + margin) covers
            the position or the path's waypoint within this time, the waypoint evades
            (``evading_``): the position itself when it is outside the whole course (obstacle
            swept until it has passed: hold, the way ahead is the mover's for now), else a point
            up to ``lookahead`` away leading out of the course sideways on the robot's side of
            it (or ahead of the mover, then the other side), its chord clear of the static
            obstacles. The sweep of ``prediction_horizon`` alone covers only the next second of
            a mover's way, so a route planned round it can lead in front of the mover, and a
            robot that has slowed inside its course is not led out of it.

    Stalls and escapes. A robot can stand still with a path ahead that the MPC cannot follow
    (a pocket between obstacles its tightened constraints do not let it through, or a heading
    its horizon cannot turn out of). The generator watches its own progress (the robot's
    position at every call, ``ProgressMonitor``): after ``escape_after`` calls without progress
    it looks whether a moving obstacle is within ``Delta + radius + margin + lookahead`` of the
    position or of the path's next ``lookahead`` metres (its swept distance when
    ``prediction_horizon`` > 0). If one is, the robot is waiting for it to pass (``waiting_``;
    those calls do not count as calls without progress, and once the way is clear it gets
    ``escape_after`` more calls to move on). If none is, the stretch of the path from
    ``pocket_radius`` behind the robot's projection to ``lookahead`` ahead is marked with discs
    of ``pocket_radius`` and the route is replanned at once; every later search of the same
    target pays ``pocket_cost`` for the marked cells, so the route backs out and goes round when
    a way round exists (``escaping_`` until the robot is nearer the target than where the
    escape began, ``n_escapes_`` counts the escapes). When the target is out of reach of the
    robot's free region (a mover that stopped closed the way it came in by), the escape and every
    later plan for that target block only the cells closer than ``Delta + radius`` (no
    ``margin``): the gaps the MPC's constraints still admit. Pockets are forgotten when the
    target changes.

    After a call, ``path_`` (K, 2) is the last planned (smoothed) path, ``goal_`` the point it
    leads to (the target, or the reachable point nearest it; None when stopped), ``n_replans_``
    counts the plans, ``replan_complete_`` whether the last replan's search completed within its
    budget, ``pockets_`` (K, 3) the marked discs (x, y, radius).
    """

    workspace: Any = None
    resolution: float = 0.05
    margin: float = 0.05
    lookahead: float = 0.8
    replan_every: int = 5
    prediction_horizon: float = 0.0
    hysteresis: float = 0.2
    static_map: Any = None
    escape_after: Optional[int] = 25
    pocket_radius: float = 0.4
    pocket_cost: float = 10.0
    budget_ms: Optional[float] = None
    search_per_call: Optional[int] = 100
    split_blocked_beyond: Optional[float] = None
    evade_within: Optional[float] = None

    path_: np.ndarray = field(init=False, repr=False)
    goal_: Optional[np.ndarray] = field(init=False, repr=False)
    n_replans_: int = field(init=False, repr=False)

    def __post_init__(self):
        self.resolution = check_number("resolution", self.resolution, greater_than=0)
        self.margin = check_number("margin", self.margin, at_least=0)
        self.lookahead = check_number("lookahead", self.lookahead, greater_than=0)
        self.replan_every = int(check_number("replan_every", self.replan_every, integer=True, at_least=1))
        self.prediction_horizon = check_number("prediction_horizon", self.prediction_horizon, at_least=0)
        self.hysteresis = check_number("hysteresis", self.hysteresis, at_least=0)
        if self.escape_after is not None:
            self.escape_after = int(check_number("escape_after", self.escape_after, integer=True, at_least=1))
        self.pocket_radius = check_number("pocket_radius", self.pocket_radius, greater_than=0)
        self.pocket_cost = check_number("pocket_cost", self.pocket_cost, at_least=0)
        if self.budget_ms is not None:
            self.budget_ms = check_number("budget_ms", self.budget_ms, at_least=0)
        if self.evade_within is not None:
            self.evade_within = check_number("evade_within", self.evade_within, at_least=0)
        if self.search_per_call is not None:
            self.search_per_call = int(check_number("search_per_call", self.search_per_call, integer=True,
                                                    at_least=1))
        if self.split_blocked_beyond is not None:
            self.split_blocked_beyond = check_number("split_blocked_beyond", self.split_blocked_beyond, at_least=0)
        self._bounds = workspace_bounds(self.workspace)
        # the map's own pieces, left out of the obstacles (``_without_map``): a map built from
        # scans keeps the ids of its current pieces (``piece_ids``), a given map has fixed pieces
        self._map_ids: Any = getattr(self.static_map, "piece_ids", None)
        if self._map_ids is None:
            self._map_ids = frozenset(map(id, getattr(self.static_map, "pieces", ())))
        if self._bounds is not None:
            n = np.prod(np.ceil((self._bounds[1] - self._bounds[0]) / self.resolution))
            if n > MAX_CELLS:
                raise ValueError(f"workspace / resolution gives {int(n)} grid cells, more than "
                                 f"{MAX_CELLS}: use a coarser resolution")
        # caches keyed by value, kept across episodes (``reset``; described in ``ObstacleField``)
        self._static_cache = None
        self._base = None
        self._geometry = None
        compiled_search_library()   # the compiled search built (once) now, not in a control step
        self.reset()

    def reset(self) -> None:
        """Forget the plan, its grid and the warnings (call between episodes). The caches keyed
        by value (the cells of a box, the static obstacles' field) are kept. The state is
        described where it is used: ``ObstacleField``, ``PathChecks``, ``Replanning``,
        ``Waypoints``."""
        self.path_ = np.zeros((0, 2))
        self.goal_ = None
        self.n_replans_ = 0
        self._arc = np.zeros(0)
        self._target: Optional[np.ndarray] = None
        self._calls_since_plan = 0
        self._grid = None
        self._box = None
        self._auto_pad = AUTO_PAD
        self._floats = None
        self._projection = None
        self._n_static = 0
        self._extents = None
        self._scene = None
        self._samples = None
        self._screen = None
        self._warned = set()
        self.waiting_ = False
        self.escaping_ = False
        self.evading_ = False
        self.n_escapes_ = 0
        self.replan_complete_ = True
        self.pockets_ = np.zeros((0, 3))
        self._monitor = ProgressMonitor(1.0, self.escape_after)
        self._escape_distance = math.inf
        self._deadline = None
        self._job = None
        self._closed_at = math.inf
        self._squeeze = False
        self._exits = {}

    # -- call -------------------------------------------------------------------------------
    def __call__(self, position, target, obstacles, t, delta, radius=0.0) -> np.ndarray:
        """Next local waypoint (2,) for the MPC. Raises ValueError only on malformed inputs."""
        position, target = as_point("position", position), as_point("target", target)
        t = float(t)
        delta = float(delta)
        if math.isnan(delta) or delta < 0:
            raise ValueError(f"delta must be >= 0 (or +inf), got {delta!r}")
        if not (type(radius) is float and 0.0 <= radius < math.inf):   # the usual case, checked
            radius = check_number("radius", radius, at_least=0)
        # a list of obstacles, or an ObstacleSet (its .obstacles)
        obstacles = list(getattr(obstacles, "obstacles", obstacles) if obstacles is not None else [])
        if self._map_ids:   # the map's own pieces: planned on as the whole map already
            ids = self._map_ids
            obstacles = [o for o in obstacles if id(o) not in ids]
        if math.isinf(delta):
            self._set_path(position[None], None)
            self._grid = self._job = None   # plan afresh once Delta is finite again
            return position.copy()

        target_changed = (self._target is None or target[0] != self._target[0]
                          or target[1] != self._target[1])
        if target_changed:
            self._target = target.copy()
            self._auto_pad = AUTO_PAD
            self._warned.discard("goal")
            self._forget_pockets(position, target)
        self._calls_since_plan += 1
        self._exits = {}
        self._deadline = None if self.budget_ms is None else time.perf_counter() + 1e-3 * self.budget_ms
        # the call starting a plan builds its grid and searches at the next calls; the first
        # plan, with no path to keep meanwhile, searches to its end; the replan of a path
        # blocked far enough ahead ends at the next call (``split_blocked_beyond``)
        first = None if self.search_per_call is None or len(self.path_) < 2 else self.search_per_call
        try:
            if not target_changed and self._stuck(position, target, obstacles, t, delta, radius):
                self._escape(position, target, obstacles, t, delta, radius)
            elif target_changed or self._grid is None:
                self._plan(position, target, obstacles, t, delta, radius, expansions=first)
            elif self._job is not None and self._job.urgent:   # a blocked path's replan: ended now
                self._advance(None)
            elif (blocked := self._blocked(position, obstacles, t, delta, radius)) or \
                    self._map_blocks(position, delta, radius):   # a new path is needed now
                later = (blocked and first is not None and self.split_blocked_beyond is not None
                         and self._closed_at - self._progress(position) > self.split_blocked_beyond)
                self._plan(position, target, obstacles, t, delta, radius, expansions=0 if later else None,
                           urgent=later)
            elif self._job is not None:   # a plan under way goes on (with no path to follow, for the budget)
                self._advance(self.search_per_call if len(self.path_) >= 2 else None)
            elif self._calls_since_plan >= self.replan_every:
                if self._unchanged(obstacles, t, delta, radius) or \
                        self._kept_anyway(position, target, obstacles, t, delta, radius):
                    self._calls_since_plan = 0
                else:
                    self._plan(position, target, obstacles, t, delta, radius, periodic=True, expansions=first)
        finally:
            self._deadline = None
        return self._evasion(position, obstacles, t, delta, radius)

    def replan(self, position, target, obstacles, t, delta, radius=0.0,
               budget_ms: Optional[float] = None) -> bool:
        """Plan now from ``position`` to ``target`` (the arguments of a call), the search given
        ``budget_ms`` milliseconds (None: unbounded): returns whether it completed. A search
        that runs out keeps the current path (``path_``), or without one holds the position
        (``path_`` the position alone), and goes on at the next calls. The grid is built
        before the search, outside the budget."""
        position, target = as_point("position", position), as_point("target", target)
        delta = float(delta)
        if math.isnan(delta) or delta < 0 or math.isinf(delta):
            raise ValueError(f"delta must be a finite number >= 0, got {delta!r}")
        radius = check_number("radius", radius, at_least=0)
        if budget_ms is not None:
            budget_ms = check_number("budget_ms", budget_ms, at_least=0)
        obstacles = list(getattr(obstacles, "obstacles", obstacles) if obstacles is not None else [])
        if self._map_ids:
            obstacles = [o for o in obstacles if id(o) not in self._map_ids]
        if self._target is None or not np.array_equal(target, self._target):
            self._target = target.copy()
            self._forget_pockets(position, target)
        self._deadline = None if budget_ms is None else time.perf_counter() + 1e-3 * budget_ms
        self._exits = {}
        try:
            self.replan_complete_ = True
            self._plan(position, target, obstacles, float(t), delta, float(radius), search_first=False)
        finally:
            self._deadline = None
        return self.replan_complete_


class TargetOnlyReference:
    """The soft-constraints-only baseline: the waypoint is the target itself."""

    def reset(self) -> None:
        """Nothing to forget (same interface as ``ReferenceGenerator``)."""

    def __call__(self, position, target, obstacles, t, delta, radius=0.0) -> np.ndarray:
        return as_point("target", target).copy()
