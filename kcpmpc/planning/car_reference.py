"""The reference of a car-like robot: a path it can drive (turning radius, reversing), Hybrid A*.

``ReferenceGenerator`` plans for a point that can move in any direction. A robot with a minimum
turning radius R cannot follow such a path where it turns tighter than R, and a waypoint behind
it or inside one of its turning circles can only be reached by a manoeuvre (a turn, a reversal,
a three-point turn) that no short MPC horizon toward that single point starts: measured on the
dense fields (bicycle, R = 0.44 m), 11 of 48 runs stood creeping by a centimetre in front of such
a waypoint until the progress monitor ended them; on an IR-SIM world whose car starts facing away
from its goal it reversed the whole 6 m at its reverse speed.

``CarReference`` keeps everything of ``ReferenceGenerator`` (the grid over the tightened free
space, its caches, the replanning rules, the chord check of the waypoint) and replaces the path
by one over poses (x, y, heading), Hybrid A* (Dolgov, Thrun, Montemerlo and Diebel 2008):

1. Motion primitives: arcs of arc length ``step`` (2.5 grid cells, at least 0.1 m) at the
   curvatures {-1, -1/2, 0, 1/2, 1} / (``radius_factor`` * R), forward and, when the robot can
   reverse, backward. An arc is sampled every half cell; it is admissible when every sample is
   in a free cell, or, from a pose inside the inflated obstacles, when no sample is deeper in
   them than the pose (so the search leads out of a blocked start, forward or backward).
2. Cost: time, the arc length over the speed of its direction (``forward_speed``,
   ``reverse_speed``), plus ``cusp_cost`` seconds at each change of direction and 5% on curved
   arcs (straighter paths among equals).
3. Search: A* over continuous poses pruned by a closed set of cells (two grid cells, 5 degree
   heading bins), weighted heuristic ``2 h``, h the grid distance to the goal through the free
   cells (Dijkstra on the same 8-connected grid as ``ReferenceGenerator``, obstacles included,
   ``scipy.sparse.csgraph``) over the forward speed.
4. Analytic expansion: from each expanded pose near enough (every pose within 1 m of the goal
   by the grid distance, else every 8th), the shortest arc-then-straight path to the goal with
   the free final heading (a turn of radius ``radius_factor`` * R to the tangent, then the
   tangent: Dubins' CS to a point), forward and backward, is tried. A free one is kept as the
   best way found; the search ends as soon as it costs no more than the expanded pose's
   weighted estimate, or when no pose left has a lower estimate than the best way. A pose
   within two cells of the goal also ends it.
5. The path is the concatenation of the arcs' samples, each with its direction; it splits into
   segments at the cusps. If the search finds nothing within ``max_expansions`` (the car cannot
   get there on this grid, or not cheaply enough), the point-robot path of
   ``ReferenceGenerator`` is used, with a warning.

Waypoint: the point ``lookahead`` ahead on the *current segment* (the projection of the position
is taken on that segment only, since a path that reverses overlaps itself), never beyond its
cusp, pulled back when its chord crosses a blocked cell; the next segment starts once the robot
is within ``cusp_tolerance`` of the cusp. Between replans a call costs what
``ReferenceGenerator``'s does. A periodic replan keeps the current path unless the new one is
faster by more than ``hysteresis``; a robot more than ``replan_distance`` off its segment (the
MPC tracks a point, not the path) is replanned from where it is when the periodic replan falls
due, since the manoeuvre it needs starts from its pose.

The robot's heading comes with each call (``heading=``; ``uses_heading`` tells the closed loop
to pass it). ``kcpmpc.control.controllers.make_controller`` chooses this reference for every system that
declares a turning radius (``System.turning_radius`` > 0) and a heading (``System.heading_index``),
with the prediction horizon of the moving obstacles' sweep set to the MPC's horizon (a car
cannot sidestep: on the dense fields' moving grids that removed a contact bought with the slack).
Measured on the dense fields' bicycle runs (48): 36 -> 48 successes, 11 stalls -> 0, collision
steps 8 -> 0; on IR-SIM's car worlds (8) every goal still reached, ``random-acker-0-8`` in 6.4 s
instead of 15.0 s (README, "Dense and narrow worlds" and "IR-SIM worlds").
"""
from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import ClassVar, Optional, Tuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from .grid import Grid, arc_lengths, point_at, project
from .reference import LOOKAHEAD_FRACTIONS, ReferenceGenerator, as_point
from ..core import check_array, check_number

__all__ = ["CarReference", "car_reference_options"]

_HEADING_BINS = 72
_WEIGHT = 2.0          # weighted A*: the path's cost is within twice the optimum
_CURVE_COST = 0.05     # extra time fraction of a curved arc
_SHOT_NEAR = 1.0       # metres of grid distance within which every expansion tries the shot
_SHOT_EVERY = 8


def car_reference_options(system) -> Optional[dict]:
    """The ``CarReference`` settings a system declares (its turning radius and its signed speed
    range), or None when it can turn in place or declares no heading."""
    radius = float(getattr(system, "turning_radius", 0.0) or 0.0)
    if not (0 < radius < math.inf) or getattr(system, "heading_index", None) is None:
        return None
    low, high = getattr(system, "speed_range", None) or (-1.0, 1.0)
    return {"turning_radius": radius, "forward_speed": float(high),
            "reverse_speed": float(max(-low, 0.0))}


def _cs_to_point(pose: np.ndarray, goal: np.ndarray, r: float, spacing: float):
    """The shortest turn-then-straight paths (left, right) of a forward-driving car of turning
    radius r from ``pose`` to the point ``goal`` (free final heading): [(length, samples (K, 2))]
    for each turn direction whose circle does not contain the goal."""
    x, y, th = pose
    out = []
    for side in (1.0, -1.0):   # left (counter-clockwise), right
        cx, cy = x - side * r * math.sin(th), y + side * r * math.cos(th)
        dx, dy = goal[0] - cx, goal[1] - cy
        dist = math.hypot(dx, dy)
        if dist < r:
            continue
        a0 = math.atan2(y - cy, x - cx)
        at = math.atan2(dy, dx) - side * math.acos(min(1.0, r / dist))
        sweep = (side * (at - a0)) % (2 * math.pi)
        straight = math.sqrt(max(dist * dist - r * r, 0.0))
        n_arc = max(1, int(math.ceil(r * sweep / spacing)))
        a = a0 + side * sweep * np.arange(1, n_arc + 1) / n_arc
        arc = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1)
        tangent = arc[-1]
        n_line = max(1, int(math.ceil(straight / spacing)))
        line = tangent + np.outer(np.arange(1, n_line + 1) / n_line, np.asarray(goal) - tangent)
        out.append((r * sweep + straight, np.vstack([arc, line])))
    return out


def _distance_to(free: np.ndarray, goal: Tuple[int, int]) -> np.ndarray:
    """Grid distance (in cells) from every cell to ``goal`` through free cells, 8-connected
    without corner cutting (inf where unreachable)."""
    nx, ny = free.shape
    idx = np.arange(nx * ny).reshape(nx, ny)

    def part(shift: int, n: int, moved: bool) -> slice:   # the cells a step of ``shift`` joins
        return slice(max(0, shift), n + min(0, shift)) if moved else slice(max(0, -shift), n - max(0, shift))

    rows, cols, w = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = (part(di, nx, False), part(dj, ny, False))
        b = (part(di, nx, True), part(dj, ny, True))
        ok = free[a] & free[b]
        if di and dj:   # no corner cutting: both orthogonal neighbours free
            ok &= free[b[0], a[1]] & free[a[0], b[1]]
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
        w.append(np.full(int(ok.sum()), math.sqrt(2.0) if di and dj else 1.0))
    graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nx * ny, nx * ny)).tocsr()
    return np.asarray(dijkstra(graph, directed=False, indices=goal[0] * ny + goal[1])).reshape(nx, ny)


@dataclass
class CarReference(ReferenceGenerator):
    """Hybrid A* reference for a robot with a minimum turning radius (see the module docstring).

    Settings beyond ``ReferenceGenerator``'s:
        turning_radius: the robot's minimum turning radius R [m] (> 0).
        forward_speed, reverse_speed: its top speeds [m/s] forward and backward (the search
            minimises time); ``reverse_speed`` 0: it cannot reverse (a Dubins car).
        radius_factor: the planned arcs have radius ``radius_factor * R`` at the tightest (1.1:
            room for the MPC to track them).
        cusp_cost: seconds charged for each change of direction (1.0: stopping and starting).
        cusp_tolerance: distance [m] to a cusp at which the next segment starts (0.1).
        max_expansions: poses the search expands before it gives up (10,000); ``budget_ms``
            bounds its time as well.
        replan_distance: a robot farther than this [m] from the current segment (checked every
            ``replan_every`` calls) gets a new plan from where it is (0.15).
        footprint_offsets: a long robot's covering discs, their centres' offsets [m] along the
            heading from its position (``kcpmpc.world.Footprint.offsets``; the call's ``radius``
            then the discs'): each arc sample's discs, at the sample's heading, must be free;
            (0,): the robot is a disc about its position.

    ``directions_`` (K,) holds the direction (+1 forward, -1 backward) of each point of
    ``path_`` (the point-robot fallback: all +1), ``cusps_`` the indices where it changes.
    """

    turning_radius: float = 0.5
    forward_speed: float = 1.0
    reverse_speed: float = 0.5
    radius_factor: float = 1.1
    cusp_cost: float = 1.0
    cusp_tolerance: float = 0.1
    max_expansions: int = 10_000
    replan_distance: float = 0.15
    footprint_offsets: Tuple[float, ...] = (0.0,)
    search_per_call: Optional[int] = None   # the cell search is the connectivity check and fallback

    _search_first: ClassVar[bool] = False   # the regions labelled: the cell search is not the plan

    uses_heading: ClassVar[bool] = True
    directions_: np.ndarray = field(init=False, repr=False)
    cusps_: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        self.turning_radius = check_number("turning_radius", self.turning_radius, greater_than=0)
        self.forward_speed = check_number("forward_speed", self.forward_speed, greater_than=0)
        self.reverse_speed = check_number("reverse_speed", self.reverse_speed, at_least=0)
        self.radius_factor = check_number("radius_factor", self.radius_factor, at_least=1)
        self.cusp_cost = check_number("cusp_cost", self.cusp_cost, at_least=0)
        self.cusp_tolerance = check_number("cusp_tolerance", self.cusp_tolerance, greater_than=0)
        self.max_expansions = int(check_number("max_expansions", self.max_expansions, integer=True,
                                               at_least=1))
        self.replan_distance = check_number("replan_distance", self.replan_distance, greater_than=0)
        self.footprint_offsets = tuple(check_array("footprint_offsets", self.footprint_offsets, ndim=1).tolist())
        super().__post_init__()

    def reset(self) -> None:
        super().reset()
        self.directions_ = np.zeros(0)
        self.cusps_ = np.zeros(0, dtype=int)
        self._heading: Optional[float] = None
        self._segment = 0          # index of the current segment (between cusps)
        self._bounds_of = (0, 0)   # (first, last) point index of the current segment
        self._times = np.zeros(0)  # (K,) cumulative driving time along the path [s]
        self._pending: Optional[Tuple[np.ndarray, np.ndarray, float]] = None
        self._h_cache: Optional[Tuple[Tuple[int, int], np.ndarray, np.ndarray]] = None
        self.out_of_budget_ = False

    # -- call -------------------------------------------------------------------------------
    def __call__(self, position, target, obstacles, t, delta, radius=0.0,
                 heading: Optional[float] = None) -> np.ndarray:
        """Next local waypoint (2,) for the MPC; ``heading`` is the robot's heading [rad]
        (without it, the point-robot path of ``ReferenceGenerator``)."""
        if heading is not None:
            heading = check_number("heading", heading)
        self._heading = heading
        # checked on the call on which the base class's periodic replan falls due (its count
        # is raised by that call, then reset by the replan)
        if (heading is not None and len(self.path_) > 1 and self._calls_since_plan + 1 >= self.replan_every
                and self._off_path(np.asarray(position, dtype=float))):
            self._grid = None   # plan afresh from here: the manoeuvre has to start from this pose
        return super().__call__(position, target, obstacles, t, delta, radius)

    def _off_path(self, position: np.ndarray) -> bool:
        """Whether the robot is farther than ``replan_distance`` from the current segment."""
        p = as_point("position", position)
        s = self._progress(p)
        return float(np.hypot(*(point_at(self.path_, self._arc, s) - p))) > self.replan_distance

    # -- planning ---------------------------------------------------------------------------
    def _route(self, grid: Grid, position, start_pt, goal, goal_pt, search=None) -> Optional[np.ndarray]:
        """Hybrid A* from the pose; when it finds nothing, the point-robot path (``search``:
        its cell search, if it was run already). When the budget runs out first, None (keep the
        current path) if there is one."""
        self._pending = None
        if self._heading is not None:
            found = self._search(grid, np.array([position[0], position[1], self._heading]),
                                 goal, np.asarray(goal_pt, dtype=float))
            if found is not None:
                self._pending = found
                return found[0]
            if self.out_of_budget_ and len(self.path_) >= 2:
                self.replan_complete_ = False
                return None
            self._warn_once("car", "car reference: no drivable path found; following the "
                                   "point-robot path")
        return super()._route(grid, position, start_pt, goal, goal_pt, search)

    def _set_path(self, path: np.ndarray, goal: Optional[np.ndarray]) -> None:
        pending, self._pending = self._pending, None
        if pending is not None and pending[0] is path:
            pts, dirs, _ = pending
            keep = np.concatenate([[True], np.any(np.diff(pts, axis=0) != 0, axis=1)])
            self.path_, self.directions_ = pts[keep], dirs[keep]
            self.goal_ = None if goal is None else np.asarray(goal, dtype=float).copy()
            self._arc = arc_lengths(self.path_)
        else:
            super()._set_path(path, goal)
            self.directions_ = np.ones(len(self.path_))
        steps = np.diff(self._arc)
        speed = np.where(self.directions_[1:] > 0, self.forward_speed, max(self.reverse_speed, 1e-9))
        self.cusps_ = np.flatnonzero(np.diff(self.directions_) != 0) + 1
        self._times = np.concatenate([[0.0], np.cumsum(steps / speed)])
        self._segment = 0
        self._bounds_of = self._segment_bounds(0)

    def _segment_bounds(self, k: int) -> Tuple[int, int]:
        """(first, last) point index of segment k: a cusp point ends one segment and starts
        the next."""
        ends = [0, *self.cusps_.tolist(), len(self.path_) - 1]
        k = min(k, len(ends) - 2)
        return ends[k], ends[k + 1]

    def _keeps(self, previous, path, goal_pt, position) -> bool:
        """Hysteresis on driving time: the current path (clear, same goal) stays unless the
        new one is faster by more than ``hysteresis``."""
        old_path, old_arc, old_goal = previous
        if old_goal is None or len(old_path) < 2 or not np.allclose(old_goal, goal_pt):
            return False
        pending = self._pending
        new_time = pending[2] if pending is not None and pending[0] is path else (
            float(arc_lengths(path)[-1]) / self.forward_speed)
        s = self._progress(position)
        old_left = self._times[-1] - float(np.interp(s, self._arc, self._times))
        old_left += self.cusp_cost * int(np.sum(self.cusps_ > self._bounds_of[0]))
        if old_left <= (1.0 + self.hysteresis) * new_time:
            self._pending = None
            return True
        return False

    def _search(self, grid: Grid, start: np.ndarray, goal: Tuple[int, int], goal_pt: np.ndarray):
        """Hybrid A* from the pose ``start`` to ``goal_pt``: (points (K, 2), directions (K,),
        cost [s]) or None (see the module docstring)."""
        res = grid.resolution
        h_cells = self._distances(grid, goal)
        h_field = h_cells * res / self.forward_speed
        # the heuristic of a cell: NaN where blocked or outside (the straight distance is used)
        h_pad = np.pad(np.where(grid.free, h_field, np.nan), 1, constant_values=np.nan)
        r = self.radius_factor * self.turning_radius
        step = max(2.5 * res, 0.1)
        spacing = 0.5 * res
        m = max(2, int(math.ceil(step / spacing)))
        curvatures = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) / r
        directions = [1.0] + ([-1.0] if self.reverse_speed > 0 else [])
        kap = np.repeat(curvatures[None, :], len(directions), axis=0).ravel()
        dirs = np.repeat(np.array(directions), len(curvatures))
        sigma = dirs[:, None] * step * np.arange(1, m + 1)[None, :] / m      # (P, m) signed arc
        safe = np.where(kap == 0.0, 1.0, kap)[:, None]
        lx = np.where(kap[:, None] == 0.0, sigma, np.sin(kap[:, None] * sigma) / safe)
        ly = np.where(kap[:, None] == 0.0, 0.0, (1.0 - np.cos(kap[:, None] * sigma)) / safe)
        turned = kap[:, None] * sigma          # (P, m) each sample's heading change
        offsets = np.asarray(self.footprint_offsets, dtype=float)
        turn = kap * dirs * step
        speed = np.where(dirs > 0, self.forward_speed, max(self.reverse_speed, 1e-9))
        cost = step / speed * (1.0 + _CURVE_COST * (kap != 0.0))
        clear = grid.clearance if grid.clearance is not None else np.where(grid.free, 0.0, -1.0)
        pad = np.pad(clear, 1, constant_values=-np.inf)
        lower, nx, ny = grid.lower, grid.nx, grid.ny
        key_size, bins = 2 * res, _HEADING_BINS
        pocket = self._pocket_cost(grid)   # a primitive ending in a pocket costs 1 + its extra
        extra_pad = None if pocket is None else np.pad(pocket, 1)
        remaining = self._remaining()
        deadline = None if remaining is None else time.perf_counter() + remaining
        self.out_of_budget_ = False
        goal_tol = 2 * res

        last = np.array([nx + 1, ny + 1])

        def cells_of(P):   # indices into the padded arrays (the border holds what is outside)
            ij = np.floor((P - lower) / res).astype(int) + 1
            return np.minimum(np.maximum(ij, 0, out=ij), last, out=ij)

        def h_of(x, y):
            """(heuristic time, grid distance): inf in a free cell the goal is not reachable
            from, the straight distance in a blocked one (a start leading out)."""
            i, j = int((x - lower[0]) // res), int((y - lower[1]) // res)
            if 0 <= i < nx and 0 <= j < ny and grid.free[i, j]:
                return float(h_field[i, j]), float(h_cells[i, j]) * res
            dist = math.hypot(goal_pt[0] - x, goal_pt[1] - y)
            return dist / self.forward_speed, dist

        def discs(P, heading):   # (..., D, 2) the covering discs' centres at the poses
            return P[..., None, :] + offsets[:, None] * np.stack([np.cos(heading), np.sin(heading)],
                                                                  axis=-1)[..., None, :]

        def body(pts, heading0, d):   # a shot's discs: the heading along its points' chords
            step_dir = np.diff(pts, axis=0)
            motion = np.arctan2(step_dir[:, 1], step_dir[:, 0]) + (0.0 if d > 0 else math.pi)
            return discs(pts, np.concatenate([[heading0], motion]))

        def shot(pose, g, last_dir):
            best = None
            for d, v in ((1.0, self.forward_speed), (-1.0, self.reverse_speed)):
                if v <= 0:
                    continue
                p = pose if d > 0 else np.array([pose[0], pose[1], pose[2] + math.pi])
                for length, pts in _cs_to_point(p, goal_pt, r, spacing):
                    time = g + length / v * (1.0 + _CURVE_COST) + (
                        self.cusp_cost if last_dir not in (0.0, d) else 0.0)
                    if best is not None and time >= best[0]:
                        continue
                    if np.all(grid.free_at(body(pts, pose[2], d))):
                        best = (time, pts, d)
            return best

        start_ij = cells_of(discs(start[:2], np.asarray(start[2])))
        node_clear = [float(pad[start_ij[..., 0], start_ij[..., 1]].min())]
        node_pose = [start]
        node_parent = [-1]
        node_dir = [0.0]
        node_pts = [start[:2][None]]
        node_g = [0.0]
        h0, _ = h_of(start[0], start[1])
        heap = [(_WEIGHT * h0, 0.0, 0)]
        closed = set()
        expansions = 0
        # the best way to the goal found so far: (cost, node, shot points, shot direction)
        end: Optional[Tuple[float, int, np.ndarray, float]] = None
        while heap and expansions < self.max_expansions:
            if deadline is not None and expansions % 16 == 15 and time.perf_counter() > deadline:
                self.out_of_budget_ = True
                break
            f, _, k = heapq.heappop(heap)
            if end is not None and f >= end[0]:
                break   # no pose left can lead to a cheaper way (within the heuristic's weight)
            x, y, th = node_pose[k]
            key = (int(x // key_size), int(y // key_size), int(round(th / (2 * math.pi) * bins)) % bins)
            if key in closed:
                continue
            closed.add(key)
            expansions += 1
            g = node_g[k]
            if math.hypot(goal_pt[0] - x, goal_pt[1] - y) <= goal_tol:
                end = (g, k, np.zeros((0, 2)), node_dir[k])
                break
            _, dist = h_of(x, y)
            if dist <= _SHOT_NEAR or expansions % _SHOT_EVERY == 1:
                found = shot(node_pose[k], g, node_dir[k])
                if found is not None and (end is None or found[0] < end[0]):
                    end = (found[0], k, found[1], found[2])
                    if found[0] <= f:
                        break
            c, s = math.cos(th), math.sin(th)
            P = np.empty(lx.shape + (2,))
            P[..., 0] = x + c * lx - s * ly
            P[..., 1] = y + s * lx + c * ly
            ij = cells_of(P)
            dj = cells_of(discs(P, th + turned))
            depth = pad[dj[..., 0], dj[..., 1]].min(axis=-1)   # (P, m) the deepest disc's
            ok = np.all(depth >= min(0.0, node_clear[k] - 1e-9), axis=1)
            ends = ij[:, -1]
            hs = h_pad[ends[:, 0], ends[:, 1]]
            away = np.isnan(hs)
            if away.any():
                hs[away] = np.hypot(goal_pt[0] - P[away, -1, 0], goal_pt[1] - P[away, -1, 1]) / self.forward_speed
            ok &= np.isfinite(hs)
            step_cost = cost if extra_pad is None else cost * (1.0 + extra_pad[ends[:, 0], ends[:, 1]])
            for p in np.flatnonzero(ok):
                ex, ey = float(P[p, -1, 0]), float(P[p, -1, 1])
                eth = th + float(turn[p])
                if (int(ex // key_size), int(ey // key_size),
                        int(round(eth / (2 * math.pi) * bins)) % bins) in closed:
                    continue
                d = float(dirs[p])
                gn = g + float(step_cost[p]) + (self.cusp_cost if node_dir[k] not in (0.0, d) else 0.0)
                hn = float(hs[p])
                node_pose.append(np.array([ex, ey, eth]))
                node_parent.append(k)
                node_dir.append(d)
                node_pts.append(P[p])
                node_g.append(gn)
                node_clear.append(float(depth[p, -1]))
                heapq.heappush(heap, (gn + _WEIGHT * hn, hn, len(node_g) - 1))
        self.last_expansions_ = expansions
        if end is None:
            return None
        total, k, tail, d_tail = end
        chain = []
        while k > 0:
            chain.append(k)
            k = node_parent[k]
        chain.reverse()
        pts = [start[:2][None]] + [node_pts[k] for k in chain] + ([tail] if len(tail) else [])
        dirs_out = [np.array([node_dir[chain[0]] if chain else d_tail])]
        dirs_out += [np.full(len(node_pts[k]), node_dir[k]) for k in chain]
        if len(tail):
            dirs_out.append(np.full(len(tail), d_tail))
        return np.vstack(pts), np.concatenate(dirs_out), float(total)

    def _distances(self, grid: Grid, goal: Tuple[int, int]) -> np.ndarray:
        """``_distance_to`` the goal cell, kept while the free cells and the goal are the same
        (a static scene's replans)."""
        c = self._h_cache
        if c is None or c[0] != goal or c[1].shape != grid.free.shape or not np.array_equal(c[1], grid.free):
            c = self._h_cache = (goal, grid.free.copy(), _distance_to(grid.free, goal))
        return c[2]

    # -- the waypoint -----------------------------------------------------------------------
    def _progress(self, position) -> float:
        """The projection of the position on the current segment, as arc length of the path;
        moves on to the next segment within ``cusp_tolerance`` of the current one's end."""
        key = position.tobytes()
        c = self._projection
        if c is not None and c[0] is self._arc and c[1] == key and c[3] == self._segment:
            return c[2]
        while True:
            i0, i1 = self._bounds_of
            if i1 <= i0:
                s = float(self._arc[i0]) if len(self._arc) else 0.0
            else:
                s = float(self._arc[i0]) + project(self.path_[i0:i1 + 1],
                                                    self._arc[i0:i1 + 1] - self._arc[i0], position)
            last = self._segment >= len(self.cusps_)
            if last or self._arc[i1] - s > self.cusp_tolerance:
                break
            self._segment += 1
            self._bounds_of = self._segment_bounds(self._segment)
        self._projection = (self._arc, key, s, self._segment)
        return s

    def _waypoint(self, position, obstacles, t, delta, radius) -> np.ndarray:
        grid, path, arc = self._grid, self.path_, self._arc
        if len(path) < 2:
            return position.copy() if self.goal_ is None else self.goal_.copy()
        s = self._progress(position)
        end = float(arc[self._bounds_of[1]])
        fractions = LOOKAHEAD_FRACTIONS
        ahead = np.minimum(s + self.lookahead * fractions, end)
        candidates = point_at(path, arc, ahead)
        if grid is not None and grid.free_point(position):
            length = float(np.max(np.linalg.norm(candidates - position, axis=1)))
            if grid.visible(position, candidates[:1], length)[0]:
                k = 0
            else:
                vis = grid.visible(position, candidates[1:], length)
                k = 1 + int(np.flatnonzero(vis)[0]) if vis.any() else len(fractions) - 1
        else:   # leading out of the inflated obstacles along the planned manoeuvre
            k = len(fractions) - 1
        if self._segment >= len(self.cusps_) and s + self.lookahead * fractions[k] >= arc[-1]:
            return self.goal_.copy() if self.goal_ is not None else path[-1].copy()
        return candidates[k]
