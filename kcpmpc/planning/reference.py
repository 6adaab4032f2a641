"""Reference generators: the local waypoint handed to the MPC at every step (Algorithm 1, line 9).
The grid, A* and the polylines they use are in ``kcpmpc.planning.grid``.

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

Construction of a plan:

1. Grid: cell centres over the workspace box (given, or else the bounding box of the position, the
   target and any obstacle ``center``/``vertices`` attributes, padded by 1 m; enlarged once to 3 m
   of padding when the target cannot be reached). The distance field ``min_i sd_i`` is evaluated
   vectorised, one ``signed_distance`` call per obstacle on all cell centres. Obstacles whose
   ``velocity_at(t)`` is zero are static: their field is cached and reused while the same
   obstacle objects are static and the grid is unchanged. A cell is blocked if the field is below
   ``Delta + radius + margin``. Walls of an explicit workspace block cells closer than
   ``radius + margin`` (Delta is the margin of the obstacle predictions, not of the box).
2. Moving obstacles are inflated by their predicted sweep: the union of the obstacle translated
   by ``s * v`` for ``s`` in ``[0, prediction_horizon]`` with ``v = velocity_at(t)`` (constant
   velocity extrapolation of the *measured* velocity). The sweep is sampled with a spacing of at
   most one cell, computed in the same single vectorised call, and the sampled distance is lowered
   by half a sample spacing so the sampled union contains the continuous sweep.
3. A* (pure Python, ``heapq``; ``grid.GridSearch``) from the start cell to the goal cell, no
   corner cutting. The goal is the target's cell if that cell is free and connected to the start
   (checked with ``scipy.ndimage.label``, so A* never exhausts the grid: beforehand, or, when the
   last plan reached the target, once the search has not ended within its first call);
   otherwise the free cell of the start's component nearest to the target (a warning is logged
   once per target). A replan's search is anytime: at most ``search_per_call`` cells a call,
   the current path followed meanwhile (see ``ReferenceGenerator``).
4. The cell path is shortened by line-of-sight shortcutting against the blocked grid (segments
   sampled every half cell). With ``margin >= ~0.96 * resolution`` a segment through free cells
   keeps the true clearance ``Delta + radius`` (half a cell diagonal plus a quarter cell of
   sampling, using that signed distances are 1-Lipschitz); the default margin equals the default
   resolution.
5. Waypoint: the point at ``lookahead`` of arc length beyond the projection of the position on
   the path, pulled back (to 3/4, 1/2, 1/4 of the look-ahead) when the straight chord from the
   position to it crosses a blocked cell, so that cutting corners does not cut into obstacles.
   A good ``lookahead`` is a large part of what the MPC can travel over its horizon,
   ``v_max * N * dt`` (1 m/s * 10 * 0.1 s = 1 m for the unicycle): the default 0.8 m. Measured in
   closed loop on the shipped examples (27 runs): 0.4 m made the robot crawl behind its own
   waypoint (1752 steps in all), 0.8 m took 1477 with no collision.

Replanning starts every ``replan_every`` calls (unless a replan is under way), when the target
changes, and when the rest of the current path becomes blocked: its points, checked every call against the swept field at the
current time, come closer than ``Delta + radius`` (this also catches a Delta that grew).
Between replans a call costs a projection on the path (shared by the blocked check and the
waypoint), a chord check (none when the grid's ``Blockers`` show the chord clear) and one small
``signed_distance`` call per moving obstacle (kcpmpc circles that
are not swept: one array operation for all of them), none for the kcpmpc obstacles whose lower
bound of the distance along the rest of the path is above the threshold (kept per path for the
static ones; for the moving ones, unswept, their bounding circle now): when no obstacle is that
close the points of the path are not even sampled. The static kcpmpc obstacles' field on the
path's points is computed once per path and static scene, not per call. A replan reuses the
cell centres and their distance to the workspace walls while the box is the same.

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

import bisect
import functools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional, Sequence, Set, Tuple

import numpy as np
from scipy import ndimage

from .grid import Blockers, Grid, GridSearch, arc_lengths, path_segments, point_at, project, project_segments
from ..world import Obstacle, is_registered, travel
from ..core import ProgressMonitor, check_number

__all__ = ["ReferenceGenerator", "TargetOnlyReference", "LOOKAHEAD_FRACTIONS", "as_point"]

logger = logging.getLogger(__name__)

_AUTO_PAD = 1.0          # padding of the automatic workspace box [m]
_AUTO_PAD_LARGE = 3.0    # padding used once when the target is unreachable in the automatic box
_MAX_CELLS = 4_000_000   # larger grids are refused (explicit workspace) or coarsened (automatic)
_MAX_SWEEP_SAMPLES = 41
_SHORTCUT_CELLS = 80     # path cells a shortcut segment looks ahead (4 m at the default 0.05 m)
_SHORTCUT_CHUNK = 16     # of them checked at once, from the farthest
_SCREEN_SLACK = 1e-9     # [m] of clearance bounds against rounding (``ReferenceGenerator._unscreened``)
LOOKAHEAD_FRACTIONS = np.array([1.0, 0.75, 0.5, 0.25])  # of the look-ahead, first visible wins


def as_point(name: str, value: Any) -> np.ndarray:
    p = np.asarray(value, dtype=float).reshape(-1)
    if p.shape != (2,):
        raise ValueError(f"{name} must be a 2-vector, got shape {np.shape(value)}")
    if not (math.isfinite(p[0]) and math.isfinite(p[1])):   # a tenth of np.isfinite's cost
        raise ValueError(f"{name} must be finite, got {p.tolist()}")
    return p


def _workspace_bounds(workspace: Any) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    if workspace is None:
        return None
    if hasattr(workspace, "lower") and hasattr(workspace, "upper"):
        lower, upper = workspace.lower, workspace.upper
    else:
        try:
            lower, upper = workspace
        except (TypeError, ValueError):
            raise ValueError("workspace must be None, a (lower, upper) pair of 2-vectors or an "
                             f"object with .lower and .upper, got {workspace!r}") from None
    lower, upper = as_point("workspace lower", lower), as_point("workspace upper", upper)
    if np.any(lower >= upper):
        raise ValueError(f"workspace needs lower < upper, got {lower.tolist()} and {upper.tolist()}")
    return lower, upper


def _swept_distance(obstacle: Any, P: np.ndarray, t: float, horizon: float,
                    spacing: float) -> np.ndarray:
    """Signed distance (radius 0) from the points ``P`` (K, 2) to the obstacle swept over
    ``[t, t + horizon]`` at its measured velocity, sampled every ``spacing`` metres at most
    (``horizon`` 0: the obstacle where it is, its velocity not read)."""
    if horizon == 0.0:
        return np.asarray(obstacle.signed_distance(P, t=t), dtype=float).reshape(len(P))
    v = np.asarray(obstacle.velocity_at(t), dtype=float).reshape(2)
    travel = float(np.hypot(v[0], v[1])) * horizon
    if not travel > 1e-12 or not np.all(np.isfinite(v)):
        return np.asarray(obstacle.signed_distance(P, t=t), dtype=float).reshape(len(P))
    n = int(min(_MAX_SWEEP_SAMPLES, 1 + math.ceil(travel / spacing)))
    s = np.linspace(0.0, horizon, n)
    Q = (P[None, :, :] - s[:, None, None] * v[None, None, :]).reshape(-1, 2)
    d = np.asarray(obstacle.signed_distance(Q, t=t), dtype=float).reshape(n, len(P)).min(axis=0)
    return d - 0.5 * travel / (n - 1)


def _is_static(obstacle: Any, t: float) -> bool:
    if _has_extent([obstacle]):  # a kcpmpc obstacle: moves iff its velocity is not zero
        return not obstacle.moving
    v = np.asarray(obstacle.velocity_at(t), dtype=float).reshape(2)
    return bool(np.all(v == 0.0))


class _Extents:
    """Bounding circles of kcpmpc obstacles over time (each kind's ``bounding_circle``), moved
    vectorised by the obstacles' own motion model (``obstacles.travel``), so that a query only
    evaluates the obstacles that can be near it. Cheap enough to rebuild every step for measured
    snapshots (a snapshot carries its original's bounding circle moved). ``fingerprint``
    identifies the shapes and motions by value."""

    rows: list

    def __init__(self, obstacles: Sequence[Any], previous: Optional["_Extents"] = None):
        self.obstacles = obstacles
        self._at: Any = None  # (t, displacements, centres) of the last query
        old = previous.obstacles if previous is not None else ()
        old_rows = previous.rows if previous is not None else ()
        # per obstacle, as floats: the bounding circle's centre at t = 0 and radius, the velocity,
        # the period and whether the circle is exact (kept for the objects of ``previous``)
        rows = []
        #: whether every obstacle is of a registered kind (else the extents are not used)
        self.registered = True
        for i, o in enumerate(obstacles):
            if i < len(old) and old[i] is o:
                rows.append(old_rows[i])
            elif not is_registered(o):
                self.registered = False
                return
            else:
                c, r = o.bounding
                v = o.velocity
                rows.append((float(c[0]), float(c[1]), float(r), float(v[0]), float(v[1]), float(o.period),
                             bool(o.exact_bounding_circle)))
        self.rows = rows
        static = [r[3] == 0.0 and r[4] == 0.0 for r in rows]
        self.static_index = [i for i, k in enumerate(static) if k]
        self.moving_index = [i for i, k in enumerate(static) if not k]
        self._periodic = any(r[5] != math.inf for r in rows)   # else s(t) = t for all
        self.only_circles = all(r[6] for r in rows)
        if previous is not None and len(previous.static_index) == len(self.static_index) and all(
                old[i] is obstacles[j] for i, j in zip(previous.static_index, self.static_index)) \
                and "static_fingerprint" in previous.__dict__:
            # the same static objects: the same shapes (``static_fingerprint`` is by value)
            self.__dict__["static_fingerprint"] = previous.static_fingerprint

    @functools.cached_property
    def _table(self) -> np.ndarray:
        return np.array(self.rows, dtype=float).reshape(-1, 7)

    @functools.cached_property
    def centre0(self) -> np.ndarray:
        return self._table[:, 0:2]

    @functools.cached_property
    def extent(self) -> np.ndarray:
        return self._table[:, 2]

    @functools.cached_property
    def velocity(self) -> np.ndarray:
        return self._table[:, 3:5]

    @functools.cached_property
    def period(self) -> np.ndarray:
        return self._table[:, 5]

    @functools.cached_property
    def is_circle(self) -> np.ndarray:
        return self._table[:, 6] != 0.0

    @functools.cached_property
    def static(self) -> np.ndarray:
        mask = np.zeros(len(self.rows), dtype=bool)
        mask[self.static_index] = True
        return mask

    @functools.cached_property
    def static_fingerprint(self) -> np.ndarray:
        """``fingerprint`` of the static obstacles, once per extents (carried over to the next
        extents while the static obstacles are the same objects)."""
        return self.fingerprint(self.static)

    def fingerprint(self, mask: np.ndarray) -> np.ndarray:
        """The selected obstacles' shapes, velocities and periods as one array."""
        shapes = [np.concatenate([o.anchor, o.params]) for o, keep in zip(self.obstacles, mask) if keep]
        return np.concatenate(shapes + [self.velocity[mask].ravel(), self.period[mask],
                                        [len(sh) for sh in shapes]]) if shapes else np.zeros(0)

    def moving_circles(self, t: float) -> list:
        """(index, centre x, y at time t, radius) of each moving obstacle, as floats (the motion
        model of ``obstacles.travel``, one obstacle at a time: a few of them per step)."""
        out = []
        for i in self.moving_index:
            cx, cy, r, vx, vy, period, _ = self.rows[i]
            s = t
            if period != math.inf:   # the triangle wave of ``travel``
                s = period - abs(t % (2.0 * period) - period)
            out.append((i, cx + s * vx, cy + s * vy, r))
        return out

    @functools.cached_property
    def speed(self) -> np.ndarray:
        return np.hypot(self.velocity[:, 0], self.velocity[:, 1])

    def circles(self, t: float, horizon: float) -> Tuple[np.ndarray, np.ndarray]:
        """Centres at time t (kept for the next query at the same t) and radii covering the
        motion over ``horizon`` (the extents themselves for ``horizon`` 0)."""
        centres = self._motion(t)[1]
        return centres, self.extent if horizon == 0.0 else self.extent + self.speed * horizon

    def displacement(self, t: float) -> np.ndarray:
        """Every obstacle's ``displacement(t)``, as the obstacle computes it."""
        return self._motion(t)[0]

    def _motion(self, t: float) -> Tuple[np.ndarray, np.ndarray]:
        """(displacements, centres) at time t, kept for the next query at the same t."""
        if self._at is None or self._at[0] != t:
            s: Any = travel(float(t), self.period)[0][:, None] if self._periodic else float(t)
            offset = s * self.velocity
            self._at = (t, offset, self.centre0 + offset)
        return self._at[1:]

    def near(self, t, lower, upper, pad, horizon) -> np.ndarray:
        c, r = self.circles(t, horizon)
        gap = np.maximum(np.maximum(lower - c, c - upper), 0.0)     # distance to the box
        return np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) <= r + pad)


def _has_extent(obstacles: Sequence[Any]) -> bool:
    """Obstacles of registered kinds (their extents and motion are vectorised)."""
    return all(is_registered(o) for o in obstacles)


@dataclass
class _Job:
    """A plan whose search is under way: the call it was started by, the path it may replace
    (periodic replans: the hysteresis), the grid, the start point, the goal cell and point,
    the search, and whether the goal is the target searched for before labelling."""

    call: tuple
    previous: Optional[tuple]
    grid: Grid
    start_pt: np.ndarray
    goal: Tuple[int, int]
    goal_pt: np.ndarray
    search: Optional[GridSearch]   # None: to be labelled first (``ReferenceGenerator._label``)
    optimistic: bool


@dataclass
class ReferenceGenerator:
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
            becomes blocked is replanned at once (a replan under way is dropped), and the first
            plan (no path to follow), escapes and ``replan`` search to the end.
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
    evade_within: Optional[float] = None

    #: whether a plan for the target the last plan reached searches before labelling the regions
    _search_first: ClassVar[bool] = True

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
        self._bounds = _workspace_bounds(self.workspace)
        # the map's own pieces, left out of the obstacles (``_without_map``): a map built from
        # scans keeps the ids of its current pieces (``piece_ids``), a given map has fixed pieces
        self._map_ids: Any = getattr(self.static_map, "piece_ids", None)
        if self._map_ids is None:
            self._map_ids = frozenset(map(id, getattr(self.static_map, "pieces", ())))
        if self._bounds is not None:
            n = np.prod(np.ceil((self._bounds[1] - self._bounds[0]) / self.resolution))
            if n > _MAX_CELLS:
                raise ValueError(f"workspace / resolution gives {int(n)} grid cells, more than "
                                 f"{_MAX_CELLS}: use a coarser resolution")
        # caches keyed by value, kept across episodes (``reset``)
        self._static_cache: Any = None   # (box, resolution, static scene key, field, its cap,
        #                                   the static map's version, the static obstacles' Blockers rows)
        self._base: Any = None      # (static field, (need, wall inflation), the clearance without movers)
        self._geometry: Any = None  # (resolution, lower, upper, the cells, their wall distance)
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan, its grid and the warnings (call between episodes). The caches keyed
        by value (the cells of a box, the static obstacles' field) are kept."""
        self.path_ = np.zeros((0, 2))
        self.goal_ = None
        self.n_replans_ = 0
        self._arc = np.zeros(0)
        self._target = None
        self._calls_since_plan = 0
        self._grid: Optional[Grid] = None
        self._box: Any = None       # (lower, upper) of the current grid
        self._auto_pad = _AUTO_PAD
        self._floats: Any = None    # (arc lengths of the path, them, its x and its y as lists)
        self._projection: Optional[tuple] = None  # (arc lengths of the path, position bytes, its
        #                                            projection, the path's segments)
        self._n_static = 0
        self._extents: Any = None   # (ids of the obstacles, their _Extents, the obstacles)
        self._scene: Any = None     # (delta, radius) of the last plan or periodic check
        self._samples: Any = None   # (arc lengths of the path, _path_samples, (cap, static
        #                             fingerprint, _static_samples' field))
        self._screen: Any = None    # [arc lengths of the path, as a list, its segments, the static
        #                             obstacles, their bounds per segment, their fingerprint]: _unscreened
        self._warned: Set[str] = set()
        self.waiting_ = False
        self.escaping_ = False
        self.evading_ = False
        self.n_escapes_ = 0
        self.replan_complete_ = True
        self.pockets_ = np.zeros((0, 3))
        self._monitor = ProgressMonitor(1.0, self.escape_after)
        self._escape_distance = math.inf   # distance to the target to beat to end an escape
        self._deadline: Optional[float] = None   # perf_counter time the current search must end by
        self._job: Optional[_Job] = None   # the plan whose search is under way
        self._squeeze = False   # an escape found the target out of reach: plan without ``margin``

    def _warn_once(self, kind: str, message: str, level: int = logging.WARNING) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            logger.log(level, message)

    # -- distance field ---------------------------------------------------------------------
    def _near(self, obstacles: Sequence[Any], t: float, lower, upper, pad: float) -> list:
        """The obstacles that can come within ``pad`` of the box [lower, upper] (all of them
        when they are not kcpmpc shapes). The index of the extents is kept while the same
        obstacle objects are passed."""
        ext = self._extents_of(obstacles)
        if ext is None:
            return list(obstacles)
        return [obstacles[i] for i in ext.near(t, lower, upper, pad, self.prediction_horizon)]

    def _extents_of(self, obstacles: Sequence[Any]) -> Optional[_Extents]:
        """The extents of these obstacles, None when there are none or some are not kcpmpc
        shapes: kept while the same objects are passed, rebuilt for new ones (measured
        snapshots)."""
        key = tuple(map(id, obstacles))
        if self._extents is None or self._extents[0] != key:
            previous = self._extents[1] if self._extents is not None else None
            ext: Optional[_Extents] = _Extents(obstacles, previous) if obstacles else None
            if ext is not None and not ext.registered:
                ext = None
            self._extents = (key, ext, obstacles)  # the objects keep their ids
        return self._extents[1]

    def _split(self, obstacles: Sequence[Any], t: float):
        """(static obstacles, moving obstacles, the key of the static ones: by value when they
        are kcpmpc shapes, so that measured snapshots of an unchanged scene reuse the static
        field, else by identity)."""
        ext = self._extents_of(obstacles)
        if ext is not None:
            mask = ext.static
            static = [o for o, k in zip(obstacles, mask) if k]
            moving = [o for o, k in zip(obstacles, mask) if not k]
            return static, moving, ("value", ext.static_fingerprint)
        static = [o for o in obstacles if _is_static(o, t)]
        ids = set(map(id, static))
        return static, [o for o in obstacles if id(o) not in ids], ("identity", tuple(map(id, static)),
                                                                    tuple(static))

    @staticmethod
    def _same_key(a, b) -> bool:
        if a is None or b is None or a[0] != b[0]:
            return False
        return np.array_equal(a[1], b[1]) if a[0] == "value" else a[1] == b[1]

    def _field(self, obstacles: Sequence[Any], P: np.ndarray, t: float, cap: float,
               among: Optional[np.ndarray] = None) -> np.ndarray:
        """The swept distance field at the points ``P``, exact where it is below ``cap`` (only
        the obstacles that can come that close are evaluated; elsewhere it may be larger), of
        the obstacles selected by the mask ``among`` (kcpmpc shapes only; None: all)."""
        ext = self._extents_of(obstacles)
        if ext is None:
            d, rest = np.full(len(P), np.inf), list(obstacles)
        else:
            idx = ext.near(t, P.min(axis=0), P.max(axis=0), cap, self.prediction_horizon)
            if among is not None:
                idx = idx[among[idx]]
            # discs (the distance is the bounding circle's) that are not swept (at rest, or no
            # prediction horizon): one array operation
            swept: Any
            if self.prediction_horizon == 0.0 and ext.only_circles:
                plain, swept = idx, ()
            else:
                mask = ext.is_circle[idx] & ((self.prediction_horizon == 0.0) | ext.static[idx])
                plain, swept = idx[mask], idx[~mask]
            if len(plain):
                c = ext.circles(t, 0.0)[0][plain]
                dc = np.hypot(P[:, None, 0] - c[:, 0], P[:, None, 1] - c[:, 1]) - ext.extent[plain]
                d = dc.min(axis=1)
            else:
                d = np.full(len(P), np.inf)
            if self.prediction_horizon == 0.0:
                # the other kinds where they are: Obstacle.signed_distance's arithmetic, without
                # its per-call motion model (the displacements are the extents' own)
                offset = ext.displacement(t)
                for i in swept:
                    np.minimum(d, obstacles[i].static_distance(P - offset[i]), out=d)
                return d
            rest = [obstacles[i] for i in swept]
        for o in rest:
            np.minimum(d, _swept_distance(o, P, t, self.prediction_horizon, self.resolution), out=d)
        return d

    def _grid_field(self, obstacles, grid: "Grid", t, cap, static: bool,
                    into: Optional[np.ndarray] = None, less: float = 0.0) -> np.ndarray:
        """The field of the static (``static``) or of the moving ones among ``obstacles`` on the
        grid's cells (nx, ny), exact below ``cap``: each obstacle is evaluated only on the cells
        of its bounding square grown by ``cap`` (cost: the cells near each obstacle, not
        obstacles x cells). The extents are those of all the obstacles (kept between calls).
        ``into``: an (nx, ny) array lowered in place to the field less ``less`` (returned)."""
        lower, res, nx, ny = grid.lower, grid.resolution, grid.nx, grid.ny
        d = np.full((nx, ny), np.inf) if into is None else into
        ext = self._extents_of(obstacles)
        if ext is None:
            chosen = [o for o in obstacles if _is_static(o, t) == static]
            if chosen:
                np.minimum(d, self._field(chosen, grid.centres, t, cap).reshape(nx, ny) - less, out=d)
            return d
        idx = ext.near(t, lower, lower + res * np.array([nx, ny]), cap, self.prediction_horizon)
        idx = idx[ext.static[idx] == static]
        centres, radii = ext.circles(t, self.prediction_horizon)
        centres, radii = centres[idx], radii[idx]
        lo = np.clip(np.floor((centres - (radii + cap)[:, None] - lower) / res).astype(int), 0, [nx, ny])
        hi = np.clip(np.ceil((centres + (radii + cap)[:, None] - lower) / res).astype(int), 0, [nx, ny])
        cells = grid.centres.reshape(nx, ny, 2)
        for k, (i0, j0), (i1, j1) in zip(idx, lo, hi):
            if i1 <= i0 or j1 <= j0:
                continue
            P = cells[i0:i1, j0:j1].reshape(-1, 2)
            if self.prediction_horizon == 0.0:   # as in _field: Obstacle.signed_distance's arithmetic
                w = obstacles[k].static_distance(P - ext.displacement(t)[k])
            else:
                w = _swept_distance(obstacles[k], P, t, self.prediction_horizon, self.resolution)
            np.minimum(d[i0:i1, j0:j1], w.reshape(i1 - i0, j1 - j0) - less, out=d[i0:i1, j0:j1])
        return d

    def _auto_box(self, position, target, obstacles) -> Tuple[np.ndarray, np.ndarray]:
        pts = [position, target]
        for o in obstacles:
            vertices = getattr(o, "vertices", None)
            center, rad = getattr(o, "center", None), getattr(o, "radius", None)
            if vertices is None and center is None and isinstance(o, Obstacle):
                center, rad = o.bounding
            try:
                if vertices is not None:
                    pts.extend(np.asarray(vertices, dtype=float).reshape(-1, 2))
                elif center is not None and rad is not None:
                    c, r = np.asarray(center, dtype=float).reshape(2), float(rad)
                    pts.extend([c - r, c + r])
            except (TypeError, ValueError):
                pass
        box = np.asarray(pts)
        box = box[np.all(np.isfinite(box), axis=1)]
        res = self.resolution
        lower = np.floor((box.min(axis=0) - self._auto_pad) / res) * res
        upper = np.ceil((box.max(axis=0) + self._auto_pad) / res) * res
        return lower, upper

    def _build_grid(self, position, target, obstacles, t, delta, radius) -> Grid:
        lower: Any
        upper: Any
        if self._bounds is not None:
            lower, upper = self._bounds
        else:
            lower, upper = self._box if self._box is not None else (None, None)
            if (lower is None or np.any(position < lower) or np.any(position > upper)
                    or np.any(target < lower) or np.any(target > upper)):
                lower, upper = self._auto_box(position, target, obstacles)
        self._box = (lower, upper)
        res = self.resolution
        if self._bounds is None and np.prod(np.ceil((upper - lower) / res)) > _MAX_CELLS:
            res = float(math.sqrt(np.prod(upper - lower) / _MAX_CELLS)) * 1.01
            self._warn_once("coarse", f"automatic workspace too large: resolution {res:.3f} m")
        g = self._geometry
        if g is None or g[0] != res or not (np.array_equal(g[1], lower) and np.array_equal(g[2], upper)):
            # cell centres and their distance to the box's walls: once per box
            nx, ny = (int(n) for n in np.maximum(2, np.ceil((upper - lower) / res)))
            xs, ys = lower[0] + (np.arange(nx) + 0.5) * res, lower[1] + (np.arange(ny) + 0.5) * res
            centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
            walls = np.minimum.outer(np.minimum(xs - lower[0], upper[0] - xs),
                                     np.minimum(ys - lower[1], upper[1] - ys)).ravel()
            g = self._geometry = (res, lower, upper, Grid(lower, res, nx, ny, centres,
                                                           np.ones((nx, ny), bool)), walls)
        cells, walls = g[3], g[4]

        static, moving, key = self._split(obstacles, t)
        margin = 0.0 if self._squeeze else self.margin
        need = delta + radius + margin
        c = self._static_cache
        if (c is not None and np.array_equal(c[0][0], lower) and np.array_equal(c[0][1], upper)
                and c[1] == res and c[4] >= need and self._same_key(c[2], key) and c[5] == self._map_version()):
            d_static = c[3]
        else:  # exact up to a little more than needed, so that a growing Delta can reuse it
            cap = need + 4 * res
            d_static = self._grid_field(obstacles, cells, t, cap, static=True).ravel()
            if self.static_map is not None:
                d_static = np.minimum(d_static, self.static_map.distance(cells.centres))
            self._static_cache = ((lower, upper), res, key, d_static, cap, self._map_version(), None)
        self._n_static = len(static)
        shape = (cells.nx, cells.ny)
        b = self._base
        if b is None or b[0] is not d_static or b[1] != (need, radius + margin):
            # the static field and the walls less the inflation, kept while they are the same
            base = d_static - need
            if self._bounds is not None:
                base = np.minimum(base, walls - (radius + margin))
            b = self._base = (d_static, (need, radius + margin), base.reshape(shape))
        clearance = b[2]
        if moving:   # lowered where the moving obstacles are (min(a, b) - c = min(a - c, b - c))
            clearance = self._grid_field(obstacles, cells, t, need, static=False, into=clearance.copy(), less=need)
        return Grid(lower, res, cells.nx, cells.ny, cells.centres, clearance >= 0, clearance,
                    self._blockers(obstacles, cells, t, need, radius + margin))

    def _blockers(self, obstacles, cells: Grid, t: float, need: float, wall: float) -> Optional[Blockers]:
        """The grid's ``Blockers`` (None without them: obstacles that are not kcpmpc shapes, or a
        static map): each obstacle's bounding circle at t (grown by its sweep over
        ``prediction_horizon``, and by half a cell for the sampled sweep's lowering) grown by
        ``need``, and for the static ones the kind's ``lower_bound_lines`` less ``need``; the
        box: the workspace less ``wall``, or the grid's cells."""
        if self.static_map is not None:
            return None
        ext = self._extents_of(obstacles)
        if ext is None and obstacles:
            return None
        c = self._static_cache
        if c[6] is None:   # the static obstacles' circles and lines, with the cached field
            rows = []
            static, table = (ext.static_index, ext.rows) if ext is not None else ([], [])
            for i in static:
                cx, cy, r = table[i][:3]
                lines, offsets = obstacles[i].lower_bound_lines()
                rows.append((cx, cy, r, [(a, b, o) for (a, b), o in zip(lines.tolist(), offsets.tolist())]))
            self._static_cache = c = c[:6] + (rows,)
        slack = _SCREEN_SLACK
        reach = [(cx, cy, r + need + slack, [(a, b, o - need - slack) for a, b, o in rows])
                 for cx, cy, r, rows in c[6]]
        if ext is not None and ext.moving_index:
            h = self.prediction_horizon
            grow = 0.0 if h == 0.0 else 0.5 * self.resolution
            for i, cx, cy, r in ext.moving_circles(t):
                speed = math.hypot(ext.rows[i][3], ext.rows[i][4])
                reach.append((cx, cy, r + speed * h + grow + need + slack, []))
        if self._bounds is not None:
            (x0, y0), (x1, y1) = self._bounds[0].tolist(), self._bounds[1].tolist()
            inside = (x0 + wall, y0 + wall, x1 - wall, y1 - wall)
        else:
            (x0, y0) = cells.lower.tolist()
            inside = (x0, y0, x0 + cells.nx * cells.resolution, y0 + cells.ny * cells.resolution)
        return Blockers(reach, inside, (0.5 + 1e-9) * math.sqrt(2.0) * cells.resolution)

    # -- planning ---------------------------------------------------------------------------
    def _exit_point(self, grid: Grid, p, obstacles, t, delta, radius) -> np.ndarray:
        """A free point leading out of the blocked region: along the gradient of the distance
        field, or else the nearest free cell."""
        h = 0.5 * grid.resolution
        P = p + np.array([[0.0, 0.0], [h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
        d = self._field(obstacles, P, t, delta + radius + self.margin + grid.resolution)
        with np.errstate(invalid="ignore"):   # no obstacle within reach: inf - inf, no gradient
            grad = np.array([d[1] - d[2], d[3] - d[4]]) / (2 * h)
        norm = float(np.hypot(*grad)) if np.all(np.isfinite(grad)) else 0.0
        if norm > 1e-6 and np.isfinite(d[0]):
            step = max(delta + radius + self.margin - d[0], 0.0) + grid.resolution
            e = p + step * grad / norm
            if grid.free_at(e[None])[0]:
                return e
        _, idx = ndimage.distance_transform_edt(~grid.free, return_indices=True)
        i, j = grid.cell(p)
        return grid.centres[idx[0][i, j] * grid.ny + idx[1][i, j]].copy()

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
        if (search_first and self._search_first and self.goal_ is not None and np.array_equal(self.goal_, target)
                and grid.free_point(target)):
            # the last plan reached the target, so most likely this one can: the search tells
            # (it exhausts the start's region when it cannot), and the regions are labelled only then
            self._job = _Job(call, previous, grid, start_pt, tc, target,
                             self._cell_search(grid, grid.cell(start_pt), tc), True)
        else:   # the regions to be labelled (``_label``)
            self._job = _Job(call, previous, grid, start_pt, tc, target, None, False)
        if expansions is None:
            self._advance(None)

    def _label(self, job: _Job, expansions: Optional[int], labels: Optional[np.ndarray] = None) -> None:
        """Label the free regions of the job's grid (or take ``labels``) and give the job its
        goal and search: the target if its cell is free and in the start's region, else the
        free cell of that region nearest the target (the automatic box first enlarged once:
        maybe the way round is outside it, a new plan)."""
        grid = job.grid
        labels = ndimage.label(grid.free)[0] if labels is None else labels
        start = grid.cell(job.start_pt)
        position, target, obstacles, t, delta, radius = job.call
        comp = labels[start]
        tc = grid.cell(target)
        if grid.free_point(target) and labels[tc] == comp:
            job.goal, job.goal_pt = tc, target
        else:
            if self._bounds is None and self._auto_pad < _AUTO_PAD_LARGE:
                # maybe the way round is outside the automatic box: try once with a larger one
                self._auto_pad, self._box = _AUTO_PAD_LARGE, None
                self.n_replans_ -= 1
                return self._plan(position, target, obstacles, t, delta, radius, job.previous is not None, expansions)
            self._warn_once("goal", f"reference: target {target.tolist()} is blocked or unreachable; "
                                    "heading for the nearest reachable free point")
            idx = np.flatnonzero(labels.ravel() == comp)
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
        if job.optimistic and job.search.expanded and not job.search.done and expansions is not None:
            # a search for the target that did not end in its first call: the regions are
            # labelled in this call, in place of its cells, to tell whether it can end
            labels, _ = ndimage.label(job.grid.free)
            job.optimistic = False
            if labels[job.grid.cell(job.start_pt)] != labels[job.goal]:
                self._label(job, expansions, labels)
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
        path = self._route(job.grid, position, job.start_pt, job.goal, job.goal_pt, job.search.result())
        if path is None:   # not ended (or the budget ran out): keep the current path meanwhile
            return
        if (job.previous is not None and job.start_pt is position
                and self._keeps(job.previous, path, job.goal_pt, position)):
            return
        self._set_path(path, job.goal_pt)

    def _cell_search(self, grid: Grid, start: Tuple[int, int], goal: Tuple[int, int]) -> GridSearch:
        """The ``GridSearch`` from cell ``start`` to ``goal`` with the pockets' extra cost."""
        return GridSearch(grid.free, start, goal, self._pocket_cost(grid))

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
            search = found.result()
        self.replan_complete_ = search.complete
        cells = search.cells   # never empty: same component
        if not search.complete:
            if len(self.path_) < 2:
                self._set_path(position[None], None)
            return None
        pts = grid.centres[[i * grid.ny + j for i, j in cells[1:-1]]].reshape(-1, 2)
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
        """Line-of-sight shortcutting, each segment looking at most ``_SHORTCUT_CELLS`` path
        cells ahead (a longer look costs cells^2 samples on large grids and smooths nothing the
        look-ahead would see). Each segment goes to the farthest visible cell: the cells are
        checked from the farthest in chunks of ``_SHORTCUT_CHUNK``, all sampled as the longest
        segment needs, until one is visible (else the next cell). A farthest cell that the
        grid's ``Blockers`` show visible is taken without sampling (sampled, it is visible)."""
        out, i = [pts[0]], 0
        blockers = grid.blockers
        while i < len(pts) - 1:
            ahead = pts[i + 1:i + 1 + _SHORTCUT_CELLS]
            if blockers is not None and blockers.clear(pts[i], ahead[-1]):
                i += len(ahead)
                out.append(pts[i])
                continue
            length = float(np.max(np.linalg.norm(ahead - pts[i], axis=1)))
            k = 0
            for stop in range(len(ahead), 1, -_SHORTCUT_CHUNK):
                first = max(1, stop - _SHORTCUT_CHUNK)
                vis = grid.visible(pts[i], ahead[first:stop], length)
                if vis.any():
                    k = first + int(np.flatnonzero(vis)[-1])
                    break
            i = i + 1 + k
            out.append(pts[i])
        return np.asarray(out)

    def _progress(self, position) -> float:
        """``project`` of the position on the current path, kept for the next call with the
        same path and position (``_blocked`` and ``_waypoint`` both need it every step); the
        path's ``path_segments`` are kept while the path is the same (``project_segments``)."""
        key = position.tobytes()
        c = self._projection
        if c is None or c[0] is not self._arc or c[1] != key:
            segments = c[3] if c is not None and c[0] is self._arc else path_segments(self.path_, self._arc)
            c = self._projection = (self._arc, key, project_segments(segments, position), segments)
        return c[2]

    def _set_path(self, path: np.ndarray, goal: Optional[np.ndarray]) -> None:
        """Store the plan; ``goal`` None means stop (no plan)."""
        keep = np.concatenate([[True], np.any(np.diff(path, axis=0) != 0, axis=1)])
        self.path_ = np.asarray(path, dtype=float)[keep]
        self._arc = arc_lengths(self.path_)
        self.goal_ = None if goal is None else np.asarray(goal, dtype=float).copy()

    def _in_static_margin(self, position, obstacles, t, delta, radius) -> bool:
        """Whether the position keeps the tightened clearance delta + radius (the safety
        requirement; the grid adds ``margin`` on top of it) and every obstacle closer than
        delta + radius + margin is at rest."""
        for o in self._near(obstacles, t, position, position, delta + radius + self.margin):
            d = float(_swept_distance(o, position[None], t, self.prediction_horizon, self.resolution)[0])
            if d < delta + radius or (d < delta + radius + self.margin and not _is_static(o, t)):
                return False
        return True

    def _blocked(self, position, obstacles, t, delta, radius) -> bool:
        """Whether the rest of the path (``_rest_start``, judged from its first clear point:
        ``_closed``) is now closer than ``delta + radius`` to the (swept) obstacles (sampled
        every ``resolution``; obstacles ``_unscreened`` shows clear of it are not evaluated, and
        with none left the path is not sampled). For kcpmpc shapes the samples are the path's
        own (``_path_samples``, fixed per path) and the static obstacles' field on them is
        computed once per path and static scene (``_static_samples``): a call evaluates the
        moving obstacles only."""
        s0 = self._rest_start(position) if len(obstacles) else None
        if s0 is None:
            return False
        threshold = delta + radius
        among = self._unscreened(obstacles, t, s0, threshold)
        if among is not None and not any(among):
            return False
        ext = self._extents_of(obstacles)
        if ext is None:
            P = self._rest_samples(s0)
            return self._closed(self._field(obstacles, P, t, threshold) >= threshold)
        # the samples: the point at s0 (where ``_closed`` judges from), then the path's beyond it
        arcs, Q = self._path_samples()
        j = bisect.bisect_right(arcs, s0)
        cap, h = self._static_samples(obstacles, ext, t, threshold)
        # the static field at s0 (capped, so 1-Lipschitz along the path) bracketed by its
        # neighbouring samples, evaluated only when the bracket does not decide
        lo, hi = h[j - 1] - (s0 - arcs[j - 1]), h[j - 1] + (s0 - arcs[j - 1])
        if j < len(arcs):
            lo, hi = max(lo, h[j] - (arcs[j] - s0)), min(hi, h[j] + (arcs[j] - s0))
        first = self._point(s0)
        if lo < threshold <= hi:
            static = ext.static if among is None else ext.static & np.array(among)
            lo = float(self._field(obstacles, first[None], t, cap, static)[0]) if static.any() else math.inf
        d = np.concatenate([[lo], h[j:]])
        moving = ~ext.static if among is None else ~ext.static & np.array(among)
        if moving.any():
            d = np.minimum(d, self._field(obstacles, np.vstack([first, Q[j:]]), t, threshold, moving))
        return self._closed(d >= threshold)

    def _point(self, s: float) -> np.ndarray:
        """The path's point at arc length ``s`` (2,)."""
        arcs, xs, ys = self._path_floats()
        return np.array(_interpolate(s, arcs, xs, ys))

    def _path_samples(self) -> Tuple[list, np.ndarray]:
        """The path's points every ``resolution`` of arc length from its start, and its end
        (their arc lengths as a list, the points), kept while the path is the same."""
        c = self._samples
        if c is None or c[0] is not self._arc:
            end = float(self._arc[-1])
            arcs = np.append(np.arange(0.0, end, self.resolution), end)
            c = self._samples = (self._arc, arcs.tolist(), point_at(self.path_, self._arc, arcs), None)
        return c[1], c[2]

    def _static_samples(self, obstacles, ext: _Extents, t: float, threshold: float) -> Tuple[float, np.ndarray]:
        """(cap, the static obstacles' field on ``_path_samples`` capped at ``cap``): the cap a
        little above ``threshold``, the field of the static obstacles whose
        ``_clearance_bounds`` over the whole path are below it (the others' is above it
        everywhere), kept while the path, the static obstacles (by value,
        ``_Extents.static_fingerprint``) and a threshold within the cap are the same."""
        c = self._samples
        key = ext.static_fingerprint
        kept = c[3]
        if kept is not None and kept[0] >= threshold and np.array_equal(kept[1], key):
            return kept[0], kept[2]
        cap = threshold + 4.0 * self.resolution
        mask = np.zeros(len(obstacles), dtype=bool)
        if len(ext.static_index):
            screen = self._screen   # the bounds ``_unscreened`` keeps for this path, if current
            whole = screen[4][0] if screen is not None and screen[0] is self._arc and screen[4] is not None \
                and np.array_equal(screen[5], key) else self._clearance_bounds(obstacles, ext, cap)[:, 0]
            mask[np.asarray(ext.static_index)[np.asarray(whole) < cap]] = True
        d = np.full(len(c[2]), cap)
        if mask.any():
            np.minimum(d, self._field(obstacles, c[2], t, cap, mask), out=d)
        self._samples = c[:3] + ((cap, key, d),)
        return cap, d

    def _map_blocks(self, position, delta, radius) -> bool:
        """Whether a static map that changed since the last plan now comes closer than
        ``delta + radius`` to the rest of the path (sampled and judged as in ``_blocked``):
        cells seen since then may close it."""
        s0 = self._rest_start(position) if self._map_changed() else None
        if s0 is None:
            return False
        return self._closed(self.static_map.distance(self._rest_samples(s0)) >= delta + radius)

    def _rest_start(self, position) -> Optional[float]:
        """The arc length one cell past the position's projection on the path, where the
        checks of the rest of the path start (None: no path, or nothing of it left)."""
        if len(self.path_) < 2:
            return None
        s0 = self._progress(position) + self.resolution
        return s0 if s0 < self._arc[-1] else None

    def _rest_samples(self, s0: float) -> np.ndarray:
        """Points of the path from arc length ``s0`` to its end, every ``resolution`` at most."""
        n = int(math.ceil((self._arc[-1] - s0) / self.resolution)) + 1
        return point_at(self.path_, self._arc, np.linspace(s0, self._arc[-1], n))

    @staticmethod
    def _closed(ok: np.ndarray) -> bool:
        """Whether samples that keep their clearance (``ok``) show the path closed: a path leading
        out of a blocked region starts blocked, so it is judged from its first clear sample."""
        first = int(ok.argmax())
        return bool(ok[first] and not ok[first:].all())

    def _unscreened(self, obstacles, t: float, s0: float, threshold: float) -> Optional[list]:
        """Which obstacles ``_blocked`` has to evaluate on the path beyond arc length ``s0``
        (one bool per obstacle; None: all of them). Not a kcpmpc shape whose lower bound of the signed distance
        over every segment from the one holding ``s0`` on is at least ``threshold``: it is
        above ``threshold`` at every sample there, so it cannot change the check. The bounds,
        less ``_SCREEN_SLACK`` (the rounding of the samples and of the distances is far below
        it): for the static obstacles ``_clearance_bounds``, kept while the path is the same object
        and the static obstacles the same by value (``_Extents.static_fingerprint``); for the moving ones (at ``prediction_horizon`` 0, where
        they are not swept) the distance to the bounding circle at t, every call."""
        ext = self._extents_of(obstacles)
        if ext is None:
            return None
        c = self._screen
        if c is None or c[0] is not self._arc:   # a new path: its segments; bounds to compute
            c = self._screen = [self._arc, self._arc.tolist(), path_segments(self.path_, self._arc), None, None,
                                None]
        # the same static obstacles, or the same by value (measured snapshots of an unchanged
        # scene are new objects)
        static = [obstacles[i] for i in ext.static_index]
        if c[3] is None or len(c[3]) != len(static) or any(a is not b for a, b in zip(c[3], static)):
            key = ext.static_fingerprint
            if c[5] is None or not np.array_equal(c[5], key):
                c[4], c[5] = self._clearance_bounds(obstacles, ext, threshold + 4.0 * self.resolution).T.tolist(), key
            c[3] = static
        _, arc, segments, _, bounds, _ = c
        j = min(bisect.bisect_right(arc, s0), len(arc) - 1) - 1   # the segment holding s0
        keep = [True] * len(obstacles)
        for i, bound in zip(ext.static_index, bounds[j]):
            keep[i] = bound < threshold
        if self.prediction_horizon == 0.0 and ext.moving_index:
            for i, cx, cy, extent in ext.moving_circles(t):
                d2 = math.inf
                for ax, ay, abx, aby, _, divisor, _ in segments[j:]:
                    u = min(max(((cx - ax) * abx + (cy - ay) * aby) / divisor, 0.0), 1.0)
                    dx, dy = ax + u * abx - cx, ay + u * aby - cy
                    d2 = min(d2, dx * dx + dy * dy)
                keep[i] = math.sqrt(d2) - extent - _SCREEN_SLACK < threshold
        if all(keep):
            return None
        return keep

    def _clearance_bounds(self, obstacles, ext: _Extents, enough: float) -> np.ndarray:
        """(static obstacles, segments): a lower bound of each static obstacle's signed distance
        over the path from each segment to its end, less ``_SCREEN_SLACK`` (the rounding of
        the samples and of the distances is far below it). Per segment: the distance to the
        bounding circle, and, for the obstacles whose circle comes closer than ``enough`` to
        the path, the larger of that and the best of the kind's ``lower_bound_lines`` (a
        polygon's signed distance is at least every edge's offset n'x - n'v, which is linear
        along a segment: its smaller end value bounds it). Every bound is a lower bound;
        ``enough`` only sets where the lines are worth their cost."""
        static = ext.static_index
        a = self.path_[:-1]
        b = self.path_[1:]
        ab = b - a
        den = np.sum(ab * ab, axis=1)
        q = ext.centre0[static, None, :] - a                   # (static, segments, 2)
        u = np.clip(np.sum(q * ab, axis=2) / np.where(den > 0, den, 1.0), 0.0, 1.0)
        gap = np.linalg.norm(q - u[..., None] * ab, axis=2) - ext.extent[static, None]
        # every obstacle's lines at once: (segments, all lines), the best of each obstacle's
        close = np.flatnonzero(gap.min(axis=1, initial=math.inf) < enough).tolist()
        pieces = {r: obstacles[static[r]].lower_bound_lines() for r in close}
        rows = [r for r in close if len(pieces[r][1])]
        if rows:
            lines = np.concatenate([pieces[r][0] for r in rows])
            offsets = np.concatenate([pieces[r][1] for r in rows])
            starts = np.cumsum([0] + [len(pieces[r][1]) for r in rows[:-1]])
            nx, ny = lines[:, 0], lines[:, 1]
            side_a = a[:, 0, None] * nx + a[:, 1, None] * ny + offsets   # (segments, lines)
            side_b = b[:, 0, None] * nx + b[:, 1, None] * ny + offsets
            best = np.maximum.reduceat(np.minimum(side_a, side_b), starts, axis=1)   # (segments, rows)
            gap[rows] = np.maximum(gap[rows], best.T)
        # from each segment to the path's end: a running minimum from the end
        return np.minimum.accumulate(gap[:, ::-1], axis=1)[:, ::-1] - _SCREEN_SLACK

    def _kept_anyway(self, position, target, obstacles, t, delta, radius) -> bool:
        """Whether a periodic replan would keep the current path (``_keeps``), so it is
        skipped: the path leads to the target, the position is free in the grid's sense (it
        keeps ``Delta + radius + margin`` from every obstacle and ``radius + margin`` from the
        workspace's walls, so a replan would start there), and what is left of the path is at
        most ``1 + hysteresis`` times the straight line to the target, which no new path can
        beat. Whether the path is still clear is ``_blocked``'s check, at every call."""
        if self.goal_ is None or len(self.path_) < 2 or not np.array_equal(self.goal_, target) \
                or self._map_changed():
            return False
        left = float(self._arc[-1]) - self._progress(position)
        if left > (1.0 + self.hysteresis) * math.hypot(*(target - position)):
            return False
        if self._bounds is not None and np.min(np.minimum(position - self._bounds[0], self._bounds[1] - position)) \
                < radius + self.margin:
            return False
        need = delta + radius + (0.0 if self._squeeze else self.margin)
        return all(float(_swept_distance(o, position[None], t, self.prediction_horizon, self.resolution)[0])
                   >= need for o in self._near(obstacles, t, position, position, need))

    def _unchanged(self, obstacles, t, delta, radius) -> bool:
        """Whether the scene is the one of the last plan: every obstacle static (the same
        objects) and the same Delta and radius. A periodic replan would then find the same free
        space, so it is skipped (on large grids it is the tail of the control step)."""
        c = self._static_cache
        key = (delta, radius)
        if c is None or self._n_static != len(obstacles) or self._scene != key:
            self._scene = key
            return False
        static, moving, static_key = self._split(obstacles, t)
        return not moving and self._same_key(c[2], static_key) and c[5] == self._map_version()

    def _map_version(self) -> Any:
        """The static map's ``version`` (None: a map that never changes, or none)."""
        return getattr(self.static_map, "version", None)

    def _map_changed(self) -> bool:
        """Whether the static map changed since the last plan (which the current path may cross:
        ``_blocked`` checks the obstacles only, so it is not kept as it is)."""
        return self._static_cache is not None and self._static_cache[5] != self._map_version()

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
            self._auto_pad = _AUTO_PAD
            self._warned.discard("goal")
            self._forget_pockets(position, target)
        self._calls_since_plan += 1
        self._deadline = None if self.budget_ms is None else time.perf_counter() + 1e-3 * self.budget_ms
        # the call starting a plan builds its grid and searches at the next calls; the first
        # plan, with no path to keep meanwhile, searches to its end
        first = None if self.search_per_call is None or len(self.path_) < 2 else self.search_per_call
        try:
            if not target_changed and self._stuck(position, target, obstacles, t, delta, radius):
                self._escape(position, target, obstacles, t, delta, radius)
            elif target_changed or self._grid is None:
                self._plan(position, target, obstacles, t, delta, radius, expansions=first)
            elif self._blocked(position, obstacles, t, delta, radius) or \
                    self._map_blocks(position, delta, radius):   # at once: a new path is needed now
                self._plan(position, target, obstacles, t, delta, radius)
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
        try:
            self.replan_complete_ = True
            self._plan(position, target, obstacles, float(t), delta, float(radius), search_first=False)
        finally:
            self._deadline = None
        return self.replan_complete_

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
        moving = [o for o in obstacles if not _is_static(o, t)]
        if not moving:
            return False
        reach = delta + radius + self.margin + self.lookahead
        P = self._ahead(position)
        d = np.full(len(P), np.inf)
        for o in moving:
            np.minimum(d, _swept_distance(o, P, t, self.prediction_horizon, self.resolution), out=d)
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

    def _waypoint(self, position, obstacles, t, delta, radius) -> np.ndarray:
        grid, path = self._grid, self.path_
        if len(path) < 2 or grid is None:   # at the goal already, or stopped
            return position.copy() if self.goal_ is None else self.goal_.copy()
        if not grid.free_point(position) and not self._in_static_margin(position, obstacles, t, delta, radius):
            if grid.free.any():
                return self._exit_point(grid, position, obstacles, t, delta, radius)
            return position.copy()
        # free, or only inside the planner's extra ``margin`` of static obstacles: follow the path
        # (leading out to the exit point there stalls the robot at the edge of the band; a
        # moving obstacle that comes that close is still backed away from)
        s = self._progress(position)
        # the candidates as floats (``point_at``'s interpolation, the path being a few segments)
        arcs, xs, ys = self._path_floats()
        ends = [s + self.lookahead * f for f in _FRACTIONS]
        candidates = [_interpolate(e, arcs, xs, ys) for e in ends]
        px, py = float(position[0]), float(position[1])
        if grid.blockers is not None and grid.blockers.clear(position, candidates[0]):
            k = 0   # the usual case: the first chord, shown clear without sampling it
        else:   # the chords sampled as finely as the longest one needs
            length = math.sqrt(max((x - px) * (x - px) + (y - py) * (y - py) for x, y in candidates))
            vis = grid.visible(position, np.array(candidates), length)
            k = int(np.argmax(vis)) if vis.any() else len(ends) - 1
        if ends[k] >= arcs[-1]:
            return path[-1].copy()
        return np.array(candidates[k])

    def _threat(self, points: np.ndarray, obstacles, t: float,
                need: float) -> Optional[Tuple[Any, np.ndarray, float, np.ndarray]]:
        """The moving obstacle (a kcpmpc shape) whose straight course at its measured velocity
        (its bounding circle grown by ``need``) covers one of the ``points`` (K, 2) soonest and
        within ``evade_within`` seconds, with its unit velocity and the time [s] until that circle
        has passed the farthest of them, and the circle's centre at t; None when there is none
        (vectorised over the movers; those whose circle grown by their travel over ``evade_within``
        does not reach the points' box are left out first)."""
        ext = self._extents_of(obstacles) if self.evade_within is not None and obstacles else None
        if ext is None or not ext.moving_index:
            return None
        # a covered point is within sqrt(R^2 + (R + speed * T)^2) <= 2 R + speed * T of the circle's
        # centre (R = extent + need): the box test with that padding keeps every mover that can cover one
        pad = 2.0 * need + float(ext.extent[ext.moving_index].max())
        near = ext.near(t, points.min(axis=0), points.max(axis=0), pad, self.evade_within)
        idx = near[~ext.static[near]]   # the movers that can get that close within the time
        if not len(idx):
            return None
        c = ext.circles(t, 0.0)[0][idx]
        r = (ext.extent[idx] + need)[:, None]
        v = ext.velocity[idx] * travel(t, ext.period[idx])[1][:, None]   # each one's velocity_at(t)
        speed = np.hypot(v[:, 0], v[:, 1])
        moving = speed > 1e-9
        if not moving.any():
            return None
        idx, c, r, v, speed = idx[moving], c[moving], r[moving], v[moving], speed[moving]
        u = v / speed[:, None]
        rel = points[None, :, :] - c[:, None, :]                          # (M, K, 2)
        along = rel[..., 0] * u[:, None, 0] + rel[..., 1] * u[:, None, 1]
        lateral = np.abs(rel[..., 0] * u[:, None, 1] - rel[..., 1] * u[:, None, 0])
        contact = np.maximum(along - r, 0.0) / speed[:, None]
        hit = (lateral < r) & (along > -r) & (contact <= self.evade_within)
        if not hit.any():
            return None
        soonest = np.where(hit, contact, np.inf).min(axis=1)
        k = int(np.argmin(soonest))
        return obstacles[int(idx[k])], u[k], float((along[k].max() + r[k, 0]) / speed[k]), c[k]

    def _evasion(self, position, obstacles, t, delta, radius) -> np.ndarray:
        """The waypoint (``_waypoint``'s), or an evasive one when a mover's straight course (``_threat``) is about to cover the
        position or the path's waypoint: the position itself when it is outside that course
        (hold: the way ahead is the mover's for now), else the point ``lookahead`` (or 3/4, 1/2,
        1/4 of it) away that leaves it. "Outside" is the obstacle swept at its velocity until it
        has passed, ``need`` = Delta + radius + margin from it; a candidate's straight chord keeps
        ``need`` from the static obstacles and the static map, and the point lies inside the
        workspace. Directions tried in order, ``n`` the normal of the mover's velocity ``u`` on
        the robot's side: n, (n + u)/sqrt(2) (sideways and ahead of it), (n - u)/sqrt(2), then
        the same on the other side; with no candidate free, the path's waypoint (``evading_``
        False)."""
        need = delta + radius + self.margin
        ahead = self._waypoint(position, obstacles, t, delta, radius)
        threat = None if self.evade_within is None else \
            self._threat(np.vstack([position, ahead]), obstacles, t, need)
        if threat is None:
            self.evading_ = False
            return ahead
        mover, u, passing, centre = threat
        here = float(_swept_distance(mover, position[None], t, passing, self.resolution)[0])
        if here >= need:
            self.evading_ = True
            return position.copy()
        n = np.array([-u[1], u[0]])
        if float(n @ (position - centre)) < 0.0:
            n = -n
        s2 = math.sqrt(0.5)
        dirs = np.array([n, s2 * (n + u), s2 * (n - u), -n, s2 * (u - n), -s2 * (n + u)])
        lengths = self.lookahead * LOOKAHEAD_FRACTIONS
        ends = (position[None, None, :] + lengths[None, :, None] * dirs[:, None, :]).reshape(-1, 2)
        ok = _swept_distance(mover, ends, t, passing, self.resolution) >= need
        box = self._bounds if self._bounds is not None else self._box
        if box is not None:
            lower, upper = np.asarray(box[0], dtype=float), np.asarray(box[1], dtype=float)
            ok &= np.all((ends >= lower + radius + self.margin) & (ends <= upper - radius - self.margin), axis=1)
        near = [o for o in self._near(obstacles, t, position - self.lookahead, position + self.lookahead, need)
                if _is_static(o, t)] if ok.any() else []
        f = np.linspace(0.0, 1.0, 1 + int(math.ceil(self.lookahead / self.resolution)))
        for e in ends[ok]:
            chord = position + f[:, None] * (e - position)
            if any(float(np.min(_swept_distance(o, chord, t, 0.0, self.resolution))) < need for o in near):
                continue
            if self.static_map is not None and float(np.min(self.static_map.distance(chord))) < need:
                continue
            self.evading_ = True
            return e.copy()
        self.evading_ = False
        return ahead

    def _path_floats(self) -> Tuple[list, list, list]:
        """The path's arc lengths and coordinates as lists, kept while the path is the same."""
        c = self._floats
        if c is None or c[0] is not self._arc:
            c = self._floats = (self._arc, self._arc.tolist(), self.path_[:, 0].tolist(), self.path_[:, 1].tolist())
        return c[1], c[2], c[3]


_FRACTIONS = LOOKAHEAD_FRACTIONS.tolist()


def _interpolate(s: float, arcs: list, xs: list, ys: list) -> Tuple[float, float]:
    """``point_at`` of one arc length on a path given as lists: ``np.interp``'s arithmetic
    (the segment holding s, its slope times the offset plus the start; the ends held)."""
    if s <= arcs[0]:
        return xs[0], ys[0]
    j = bisect.bisect_right(arcs, s) - 1
    if j >= len(arcs) - 1 or arcs[j] == s:
        return xs[j], ys[j]
    d = arcs[j + 1] - arcs[j]
    u = s - arcs[j]
    return (xs[j + 1] - xs[j]) / d * u + xs[j], (ys[j + 1] - ys[j]) / d * u + ys[j]


class TargetOnlyReference:
    """The soft-constraints-only baseline: the waypoint is the target itself."""

    def reset(self) -> None:
        """Nothing to forget (same interface as ``ReferenceGenerator``)."""

    def __call__(self, position, target, obstacles, t, delta, radius=0.0) -> np.ndarray:
        return as_point("target", target).copy()
