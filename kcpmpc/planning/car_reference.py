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
   cells over the forward speed (Dijkstra, ``scipy.sparse.csgraph``, on the 8-connected grid
   of ``ReferenceGenerator`` coarsened two by two, a coarse cell free when any of its cells is:
   a quarter of the nodes; cells it cannot reach are unreachable on the grid).
4. Analytic expansion: from each expanded pose near enough (every pose within 1 m of the goal
   by the grid distance, else every 8th), the shortest arc-then-straight path to the goal with
   the free final heading (a turn of radius ``radius_factor`` * R to the tangent, then the
   tangent: Dubins' CS to a point), forward and backward, is tried. A free one is kept as the
   best way found; the search ends as soon as it costs no more than the expanded pose's
   weighted estimate, or when no pose left has a lower estimate than the best way. A pose
   within two cells of the goal also ends it.
5. Escape: when the search from the pose ends with nothing (every arc from it leaves the free
   cells: a car facing a wall in a dead end, or standing in a strip of free cells about a cell
   wide at a heading across it, the PyBullet racecar between a box and a wall), it searches
   again from the pose with arcs of one cell (and a closed set of one cell) that may enter the
   planner's ``margin`` band: an arc is admissible when the distance field at its samples,
   bounded below by max over the four nearest cell centres c of clearance(c) - |sample - c|
   (the field is 1-Lipschitz), keeps ``Delta + radius`` (or, from a pose deeper than that, gets
   no deeper). That is a turn of short legs (forward and backward, each at most the full lock)
   out of the dead end, drivable at the turning radius, keeping the MPC's own tightened
   clearance; ``escaped_`` says the last plan needed it. It expands at most a quarter of
   ``max_expansions``.
6. The path is the concatenation of the arcs' samples, each with its direction; it splits into
   segments at the cusps. If neither search finds a way (the car cannot get there on this grid,
   or not cheaply enough), the point-robot path of ``ReferenceGenerator`` is used, with a
   warning.

An escape from a stall (``ReferenceGenerator``'s, after ``escape_after`` calls without progress)
searches from the pose with its first leg the other way from the segment the car was stuck on:
backward from a forward one, forward from a backward one (either way when that finds nothing).
A car nosed up to an obstacle that the grid's cells pass but the MPC's exact footprint does not
is otherwise planned forward again at every escape: measured on ``random-acker-53-98``
(``benchmarks/irsim.py``), a car stopped 3 cm in front of a polygon escaped three times with a
first leg of 0.1 m forward, stood until the run ended, and with this rule backs out at the
first escape and reaches the goal.

The search runs in parts (``_PoseSearch``, ``grid.GridSearch``'s interface), so replanning is
anytime as ``ReferenceGenerator``'s: with ``search_per_call`` k (None by default: every search
to its end in one call), a periodic replan, one for a new target and one for a blocked path or
a car off its path expand at most k poses a call, the
current path followed meanwhile (its checks, blocked and off-path, wait until the search has
ended and its path is taken); a heuristic that is not cached (the free cells changed) is
computed in a call of its own, after the call that built the grid. The first plan (no path to
follow) and ``replan()`` search to their end; a search stopped by ``budget_ms`` with no path to
follow holds the robot where it is (waypoint: its position) until it ends. Run in any number of
parts, the search expands the same poses in the same order as in one.

Waypoint: the point ``lookahead`` ahead on the *current segment* (the projection of the position
is taken on that segment only, since a path that reverses overlaps itself), never beyond its
cusp, pulled back when its chord crosses a blocked cell; the next segment starts once the robot
is within ``cusp_tolerance`` of the cusp (``cusps_`` holds the index of the last point before
each reversal). Between replans a call costs what ``ReferenceGenerator``'s does. A periodic replan keeps the current path unless the new one is
faster by more than ``hysteresis``; a robot more than ``replan_distance`` off its segment (the
MPC tracks a point, not the path), or at the end of its path short of its goal by more than
``cusp_tolerance`` (a goal abeam), is replanned from where it is when the periodic replan falls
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

import functools
import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Callable, ClassVar, Optional, Tuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from .grid import Grid, arc_lengths, point_at, project
from .extents import as_point
from .reference import ReferenceGenerator
from .waypoint import LOOKAHEAD_FRACTIONS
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


def _coarse_distance_to(free: np.ndarray, goal: Tuple[int, int]) -> np.ndarray:
    """``_distance_to`` on the grid coarsened two by two (a coarse cell is free when any of its
    four cells is), in cells of the grid: a quarter of the Dijkstra's nodes. A coarse path
    joins the blocks of every path of the grid, so the cells it finds unreachable (inf) are
    unreachable on the grid; elsewhere it is the grid distance to within about a block."""
    nx, ny = free.shape
    padded = np.pad(free, ((0, nx % 2), (0, ny % 2)))
    coarse = np.asarray(padded.reshape(padded.shape[0] // 2, 2, padded.shape[1] // 2, 2).any(axis=(1, 3)))
    d = _distance_to(coarse, (goal[0] // 2, goal[1] // 2))
    return 2.0 * np.repeat(np.repeat(d, 2, axis=0), 2, axis=1)[:nx, :ny]


class _PoseSearch:
    """Hybrid A* from a pose to a point (steps 1 to 5 of the module docstring), run in parts as
    ``grid.GridSearch`` is (the plan's search in ``ReferenceGenerator``'s anytime replanning):
    ``run`` expands poses until the search has ended, ``expansions`` more poses are expanded
    or the ``deadline`` passes; a later ``run`` goes on from there, expanding the same poses in
    the same order as in one run. Run in parts (``expansions`` given), a search whose heuristic
    is not cached yet spends its first ``run`` (the call that built the grid) on nothing and
    its second on the heuristic (a grid-wide Dijkstra), so no call does two of these.
    ``first_direction`` (1 forward, -1 backward; an escape's): the start's arcs and shot drive
    only that way; when that finds nothing, the search starts again with both.

    After the end, ``complete``: a way was found (``path``); ``exhausted``: none was, within
    ``max_expansions`` poses or before the open set ran out."""

    def __init__(self, grid: Grid, start: np.ndarray, goal_pt: np.ndarray, distances: Callable[[], np.ndarray],
                 staged: bool, *, radius: float, forward_speed: float, reverse_speed: float,
                 cusp_cost: float, offsets: Tuple[float, ...], pocket: Optional[np.ndarray],
                 max_expansions: int, band: float = 0.0, per_run: Optional[int] = None,
                 first_direction: float = 0.0):
        self.grid, self.start, self.goal_pt = grid, np.asarray(start, dtype=float), np.asarray(goal_pt, dtype=float)
        self._distances, self._staged, self._runs = distances, staged, 0
        self.r, self.forward_speed, self.reverse_speed = radius, forward_speed, reverse_speed
        self.cusp_cost, self.max_expansions, self.band = cusp_cost, max_expansions, band
        self.first_direction = first_direction   # the start's arcs and shot only this way (0: both)
        self.escaping = False   # searching again with the band allowed (see ``run``)
        self.per_run = per_run  # the poses a run without a count expands at most
        self._limit = max_expansions
        self.offsets = np.asarray(offsets, dtype=float)
        self.pocket = None if pocket is None else np.pad(pocket, 1)
        self.expanded = 0
        self.complete = self.exhausted = False
        self._heap: Optional[list] = None   # set up with the heuristic

    @property
    def done(self) -> bool:
        """Whether the search has ended (``complete`` or ``exhausted``)."""
        return self.complete or self.exhausted

    def result(self, partial: bool = True) -> "_PoseSearch":
        """The search itself (``ReferenceGenerator._route``'s argument; ``partial`` as
        ``GridSearch.result``'s, unused: the search holds its way)."""
        return self

    # -- set-up --------------------------------------------------------------------------------
    def _setup(self) -> None:
        grid = self.grid
        res = grid.resolution
        self.h_cells = self._distances()
        self.h_field = self.h_cells * res / self.forward_speed
        # the heuristic of a cell: NaN where blocked or outside (the straight distance is used)
        self.h_pad = np.pad(np.where(grid.free, self.h_field, np.nan), 1, constant_values=np.nan)
        self.spacing = 0.5 * res
        self._primitives(max(2.5 * res, 0.1), 2 * res)
        clear = grid.clearance if grid.clearance is not None else np.where(grid.free, 0.0, -1.0)
        self.pad = np.pad(clear, 1, constant_values=-np.inf)
        self.last = np.array([grid.nx + 1, grid.ny + 1])
        self._start_nodes()

    def _primitives(self, step: float, key_size: float) -> None:
        """The motion primitives, arcs of arc length ``step`` sampled every ``spacing``, and the
        size [m] of the closed set's cells."""
        m = max(2, int(math.ceil(step / self.spacing)))
        self.key_size = key_size
        curvatures = np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) / self.r
        directions = [1.0] + ([-1.0] if self.reverse_speed > 0 else [])
        kap = np.repeat(curvatures[None, :], len(directions), axis=0).ravel()
        self.dirs = dirs = np.repeat(np.array(directions), len(curvatures))
        sigma = dirs[:, None] * step * np.arange(1, m + 1)[None, :] / m      # (P, m) signed arc
        safe = np.where(kap == 0.0, 1.0, kap)[:, None]
        self.lx = np.where(kap[:, None] == 0.0, sigma, np.sin(kap[:, None] * sigma) / safe)
        self.ly = np.where(kap[:, None] == 0.0, 0.0, (1.0 - np.cos(kap[:, None] * sigma)) / safe)
        self.turned = kap[:, None] * sigma          # (P, m) each sample's heading change
        self.turn = kap * dirs * step
        speed = np.where(dirs > 0, self.forward_speed, max(self.reverse_speed, 1e-9))
        self.cost = step / speed * (1.0 + _CURVE_COST * (kap != 0.0))

    def _start_nodes(self) -> None:
        """The open set holding the start pose alone."""
        start = self.start
        self.node_clear = [float(self._depth(self._discs(start[:2], np.asarray(start[2]))).min())]   # every disc's
        self.node_pose = [start]
        self.node_parent = [-1]
        self.node_dir = [0.0]
        self.node_pts = [start[:2][None]]
        self.node_g = [0.0]
        h0, _ = self._h_of(start[0], start[1])
        self._heap = [(_WEIGHT * h0, 0.0, 0)]
        self.closed: set = set()
        # the best way to the goal found so far: (cost, node, shot points, shot direction)
        self.end: Optional[Tuple[float, int, np.ndarray, float]] = None

    def _depth(self, Q: np.ndarray) -> np.ndarray:
        """The clearance (..., D) beyond the inflation of the disc centres ``Q`` (..., D, 2): the
        clearance of their cells (>= 0: free); while ``escaping``, a lower bound of the true
        clearance at the points themselves, max over the four nearest cell centres c of
        clearance(c) - |Q - c| (the distance field is 1-Lipschitz)."""
        if not self.escaping:
            ij = self._cells(Q)
            return self.pad[ij[..., 0], ij[..., 1]]
        grid = self.grid
        q = (Q - grid.lower) / grid.resolution - 0.5
        base = np.floor(q).astype(int)
        best = np.full(Q.shape[:-1], -np.inf)
        for di in (0, 1):
            for dj in (0, 1):
                ij = base + (di, dj)
                far = np.hypot(q[..., 0] - ij[..., 0], q[..., 1] - ij[..., 1]) * grid.resolution
                ij += 1
                np.minimum(np.maximum(ij, 0, out=ij), self.last, out=ij)
                np.maximum(best, self.pad[ij[..., 0], ij[..., 1]] - far, out=best)
        return best

    def _cells(self, P: np.ndarray) -> np.ndarray:
        """Indices into the padded arrays (the border holds what is outside)."""
        ij = np.floor((P - self.grid.lower) / self.grid.resolution).astype(int) + 1
        return np.minimum(np.maximum(ij, 0, out=ij), self.last, out=ij)

    def _h_of(self, x: float, y: float) -> Tuple[float, float]:
        """(heuristic time, grid distance): inf in a free cell the goal is not reachable from,
        the straight distance in a blocked one (a start leading out)."""
        grid, res = self.grid, self.grid.resolution
        i, j = int((x - grid.lower[0]) // res), int((y - grid.lower[1]) // res)
        if 0 <= i < grid.nx and 0 <= j < grid.ny and grid.free[i, j]:
            return float(self.h_field[i, j]), float(self.h_cells[i, j]) * res
        dist = math.hypot(self.goal_pt[0] - x, self.goal_pt[1] - y)
        return dist / self.forward_speed, dist

    def _discs(self, P: np.ndarray, heading) -> np.ndarray:
        """(..., D, 2) the covering discs' centres at the poses."""
        if not np.any(self.offsets):   # a disc about the position
            return P[..., None, :]
        return P[..., None, :] + self.offsets[:, None] * np.stack([np.cos(heading), np.sin(heading)],
                                                                  axis=-1)[..., None, :]

    def _body(self, pts: np.ndarray, heading0: float, d: float) -> np.ndarray:
        """A shot's discs: the heading along its points' chords."""
        step_dir = np.diff(pts, axis=0)
        motion = np.arctan2(step_dir[:, 1], step_dir[:, 0]) + (0.0 if d > 0 else math.pi)
        return self._discs(pts, np.concatenate([[heading0], motion]))

    def _shot(self, pose: np.ndarray, g: float, last_dir: float, only: float = 0.0):
        best = None
        for d, v in ((1.0, self.forward_speed), (-1.0, self.reverse_speed)):
            if v <= 0 or only not in (0.0, d):
                continue
            p = pose if d > 0 else np.array([pose[0], pose[1], pose[2] + math.pi])
            for length, pts in _cs_to_point(p, self.goal_pt, self.r, self.spacing):
                cost = g + length / v * (1.0 + _CURVE_COST) + (
                    self.cusp_cost if last_dir not in (0.0, d) else 0.0)
                if best is not None and cost >= best[0]:
                    continue
                if np.all(self.grid.free_at(self._body(pts, pose[2], d))):
                    best = (cost, pts, d)
        return best

    # -- the search ----------------------------------------------------------------------------
    def run(self, expansions: Optional[int] = None, deadline: Optional[float] = None) -> bool:
        """Expand at most ``expansions`` more poses (None: no limit) until ``deadline``
        (``time.perf_counter``, checked every 16 expansions); returns ``done``."""
        if self.done:
            return True
        self._runs += 1
        if expansions is None:
            expansions = self.per_run
        if self._heap is None:
            if expansions is not None and self._staged:
                if self._runs == 1:
                    return False   # the call that built the grid
                self._setup()
                return False       # the call that computed the heuristic
            self._setup()
        heap, closed, goal_pt = self._heap, self.closed, self.goal_pt
        res = self.grid.resolution
        bins, goal_tol = _HEADING_BINS, 2 * res
        node_pose, node_parent, node_dir = self.node_pose, self.node_parent, self.node_dir
        node_pts, node_g, node_clear = self.node_pts, self.node_g, self.node_clear
        stop = math.inf if expansions is None else self.expanded + expansions
        while True:
            if not heap or self.expanded >= self._limit:
                if self.end is not None:
                    self.complete = True
                    return True
                if self.first_direction:   # no way starting that way: search again, either way
                    self.first_direction = 0.0
                    self._limit = self.expanded + self.max_expansions
                elif self.escaping or self.band <= 0:
                    self.exhausted = True
                    return True
                else:
                    # no way from the pose: search again from it, the samples allowed into the band
                    # (they keep the tightened clearance itself, by the Lipschitz bound)
                    self.escaping = True
                    self._limit = self.expanded + max(1, self.max_expansions // 4)
                    self._primitives(res, res)   # with arcs of one cell: room for a turn of short legs
                self._start_nodes()
                heap, closed = self._heap, self.closed
                node_pose, node_parent, node_dir = self.node_pose, self.node_parent, self.node_dir
                node_pts, node_g, node_clear = self.node_pts, self.node_g, self.node_clear
                continue
            key_size = self.key_size
            lx, ly, turned, turn, dirs, h_pad = self.lx, self.ly, self.turned, self.turn, self.dirs, self.h_pad
            if self.expanded >= stop:
                return False
            if deadline is not None and self.expanded % 16 == 15 and time.perf_counter() > deadline:
                return False
            f, _, k = heapq.heappop(heap)
            if self.end is not None and f >= self.end[0]:
                self.complete = True   # no pose left leads to a cheaper way (within the weight)
                return True
            x, y, th = node_pose[k]
            key = (int(x // key_size), int(y // key_size), int(round(th / (2 * math.pi) * bins)) % bins)
            if key in closed:
                continue
            closed.add(key)
            self.expanded += 1
            g = node_g[k]
            if math.hypot(goal_pt[0] - x, goal_pt[1] - y) <= goal_tol:
                self.end = (g, k, np.zeros((0, 2)), node_dir[k])
                self.complete = True
                return True
            _, dist = self._h_of(x, y)
            if dist <= _SHOT_NEAR or self.expanded % _SHOT_EVERY == 1:
                found = self._shot(node_pose[k], g, node_dir[k], self.first_direction if k == 0 else 0.0)
                if found is not None and (self.end is None or found[0] < self.end[0]):
                    self.end = (found[0], k, found[1], found[2])
                    if found[0] <= f:
                        self.complete = True
                        return True
            c, s = math.cos(th), math.sin(th)
            P = np.empty(lx.shape + (2,))
            P[..., 0] = x + c * lx - s * ly
            P[..., 1] = y + s * lx + c * ly
            ends = self._cells(P[:, -1])
            depth = self._depth(self._discs(P, th + turned)).min(axis=-1)   # (P, m) the deepest disc's
            floor = -self.band if self.escaping else 0.0
            ok = np.all(depth >= min(floor, node_clear[k] - 1e-9), axis=1)
            if k == 0 and self.first_direction:
                ok &= dirs == self.first_direction
            hs = h_pad[ends[:, 0], ends[:, 1]]
            away = np.isnan(hs)
            if away.any():
                hs[away] = np.hypot(goal_pt[0] - P[away, -1, 0], goal_pt[1] - P[away, -1, 1]) / self.forward_speed
            ok &= np.isfinite(hs)
            step_cost = self.cost if self.pocket is None else self.cost * (1.0 + self.pocket[ends[:, 0], ends[:, 1]])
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

    def path(self) -> Tuple[np.ndarray, np.ndarray, float]:
        """The way found: points (K, 2) from the start, their directions (K,) and its cost [s]."""
        assert self.end is not None
        total, k, tail, d_tail = self.end
        chain = []
        while k > 0:
            chain.append(k)
            k = self.node_parent[k]
        chain.reverse()
        pts = [self.start[:2][None]] + [self.node_pts[k] for k in chain] + ([tail] if len(tail) else [])
        dirs_out = [np.array([self.node_dir[chain[0]] if chain else d_tail])]
        dirs_out += [np.full(len(self.node_pts[k]), self.node_dir[k]) for k in chain]
        if len(tail):
            dirs_out.append(np.full(len(tail), d_tail))
        return np.vstack(pts), np.concatenate(dirs_out), float(total)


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
        max_expansions: poses the search expands before it gives up (10,000; the escape a
            quarter of them); ``budget_ms`` bounds its time as well.
        search_per_call: poses a call expands of a search that has a path to follow meanwhile
            (None: every search to its end in the call that starts it; 8 bounds a call's search
            to about the cost of a replan-starting call of ``ReferenceGenerator``).
        replan_distance: a robot farther than this [m] from the current segment (checked every
            ``replan_every`` calls) gets a new plan from where it is (0.15).
        footprint_offsets: a long robot's covering discs, their centres' offsets [m] along the
            heading from its position (``kcpmpc.world.Footprint.offsets``; the call's ``radius``
            then the discs'): each arc sample's discs, at the sample's heading, must be free;
            (0,): the robot is a disc about its position.

    ``directions_`` (K,) holds the direction (+1 forward, -1 backward) of the motion arriving at
    each point of ``path_`` (the point-robot fallback: all +1), ``cusps_`` the indices of the
    last point before each change; ``escaped_`` whether the last plan came from the escape
    search, ``last_expansions_`` the poses its search expanded.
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
    search_per_call: Optional[int] = None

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
        self._position = np.zeros(2)   # the call's position (the pose search's start)
        self.last_expansions_ = 0
        self.escaped_ = False
        self._whole = False        # ``replan``: its search goes to the end
        self._escape_direction = 0.0   # an escape's search: the way its first leg drives (0: either)

    # -- call -------------------------------------------------------------------------------
    def __call__(self, position, target, obstacles, t, delta, radius=0.0,
                 heading: Optional[float] = None) -> np.ndarray:
        """Next local waypoint (2,) for the MPC; ``heading`` is the robot's heading [rad]
        (without it, the point-robot path of ``ReferenceGenerator``)."""
        if heading is not None:
            heading = check_number("heading", heading)
        self._heading = heading
        self._position = as_point("position", position)
        # checked on the call on which the base class's periodic replan falls due (its count
        # is raised by that call, then reset by the replan)
        if (heading is not None and len(self.path_) > 1 and self._calls_since_plan + 1 >= self.replan_every
                and not self._replanning() and self._off_path(np.asarray(position, dtype=float))):
            self._grid = None   # plan afresh from here: the manoeuvre has to start from this pose
        return super().__call__(position, target, obstacles, t, delta, radius)

    def replan(self, position, target, obstacles, t, delta, radius=0.0,
               budget_ms: Optional[float] = None, heading: Optional[float] = None) -> bool:
        """``ReferenceGenerator.replan`` from the pose (``heading`` [rad]; None: the point-robot
        path), its search run to the end within ``budget_ms``."""
        self._heading = None if heading is None else check_number("heading", heading)
        self._position = as_point("position", position)
        self._whole = True
        try:
            return super().replan(position, target, obstacles, t, delta, radius, budget_ms)
        finally:
            self._whole = False

    def _escape(self, position, target, obstacles, t, delta, radius) -> None:
        """``ReferenceGenerator._escape``, its search from the pose leaving the way the car was
        stuck driving: its first leg backward when the current segment drives forward, forward
        when it reverses (either way when no such way exists)."""
        i0, i1 = self._bounds_of
        if len(self.path_) >= 2 and len(self.directions_) > i0:
            self._escape_direction = -float(self.directions_[min(i0 + 1, i1)])
        try:
            super()._escape(position, target, obstacles, t, delta, radius)
        finally:
            self._escape_direction = 0.0

    def _replanning(self) -> bool:
        """Whether a Hybrid A* search is under way, or has ended and its path is still to be
        taken (at the next call)."""
        job = self._job
        return job is not None and isinstance(job.search, _PoseSearch)

    def _blocked(self, position, obstacles, t, delta, radius) -> bool:
        """``ReferenceGenerator._blocked``, not checked while a search is under way: the
        current path is followed until it ends (a blocked path would restart it every call)."""
        return not self._replanning() and super()._blocked(position, obstacles, t, delta, radius)

    def _map_blocks(self, position, delta, radius) -> bool:
        """``ReferenceGenerator._map_blocks``, not checked while a search is under way."""
        return not self._replanning() and super()._map_blocks(position, delta, radius)

    def _off_path(self, position: np.ndarray) -> bool:
        """Whether the robot is farther than ``replan_distance`` from the current segment, or
        has come to the end of its path (projected within ``cusp_tolerance`` of it) farther
        than ``cusp_tolerance`` from its goal: a goal abeam of a car, inside its turning
        circle, is reached by a manoeuvre from where the car is, not by tracking the point."""
        p = as_point("position", position)
        s = self._progress(p)
        if float(np.hypot(*(point_at(self.path_, self._arc, s) - p))) > self.replan_distance:
            return True
        return (self.goal_ is not None and self._segment >= len(self.cusps_)
                and float(self._arc[-1]) - s <= self.cusp_tolerance
                and float(np.hypot(*(self.goal_ - p))) > self.cusp_tolerance)

    # -- planning ---------------------------------------------------------------------------
    def _cell_search(self, grid: Grid, start: Tuple[int, int], goal: Tuple[int, int]):
        """The plan's search: Hybrid A* (``_PoseSearch``) from the call's pose to the target
        (or, when the target is out of reach, to the centre of ``goal``, the reachable cell
        nearest it); without a heading, the point robot's cell search."""
        if self._heading is None:
            return super()._cell_search(grid, start, goal)
        target = self._target
        goal_pt = target if target is not None and grid.cell(target) == goal else \
            grid.centres[goal[0] * grid.ny + goal[1]]
        return _PoseSearch(grid, np.array([self._position[0], self._position[1], self._heading]), goal_pt,
                           functools.partial(self._distances, grid, goal),
                           staged=not self._heuristic_cached(grid, goal),
                           radius=self.radius_factor * self.turning_radius, forward_speed=self.forward_speed,
                           reverse_speed=self.reverse_speed, cusp_cost=self.cusp_cost,
                           offsets=self.footprint_offsets, pocket=self._pocket_cost(grid),
                           max_expansions=self.max_expansions, band=0.0 if self._squeeze else self.margin,
                           per_run=None if self._whole or len(self.path_) < 2 else self.search_per_call,
                           first_direction=self._escape_direction)

    def _route(self, grid: Grid, position, start_pt, goal, goal_pt, search=None) -> Optional[np.ndarray]:
        """The way Hybrid A* found (``search``, a ``_PoseSearch``); while it has not ended,
        None (keep the current path) if there is one; when it found nothing, the point-robot
        path."""
        self._pending = None
        if isinstance(search, _PoseSearch):
            self.replan_complete_ = search.done
            self.last_expansions_ = search.expanded
            self.escaped_ = search.escaping
            if search.complete:
                self._pending = search.path()
                return self._pending[0]
            if not search.done:
                if len(self.path_) >= 2:
                    return None   # the current path meanwhile
                # no path to follow (the budget ran out): hold where it is meanwhile
                self._pending = (position[None], np.ones(1), math.inf)
                return self._pending[0]
            self._warn_once("car", "car reference: no drivable path found; following the "
                                   "point-robot path")
            cells = super()._cell_search(grid, grid.cell(start_pt), goal)
            cells.run(None, self._deadline)
            search = cells.result()
        return super()._route(grid, position, start_pt, goal, goal_pt, search)

    def _set_path(self, path: np.ndarray, goal: Optional[np.ndarray]) -> None:
        pending, self._pending = self._pending, None
        if pending is not None and pending[0] is path:
            pts, dirs, cost = pending
            keep = np.concatenate([[True], np.any(np.diff(pts, axis=0) != 0, axis=1)])
            self.path_, self.directions_ = pts[keep], dirs[keep]
            # a hold (the search under way, ``_route``) has no goal: its waypoint is the position
            self.goal_ = None if goal is None or math.isinf(cost) else np.asarray(goal, dtype=float).copy()
            self._arc = arc_lengths(self.path_)
        else:
            super()._set_path(path, goal)
            self.directions_ = np.ones(len(self.path_))
        steps = np.diff(self._arc)
        speed = np.where(self.directions_[1:] > 0, self.forward_speed, max(self.reverse_speed, 1e-9))
        self.cusps_ = np.flatnonzero(np.diff(self.directions_) != 0)   # the last point before a reversal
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

    def _heuristic_cached(self, grid: Grid, goal: Tuple[int, int]) -> bool:
        """Whether ``_distances`` of the goal on this grid's free cells is kept already."""
        c = self._h_cache
        return c is not None and c[0] == goal and c[1].shape == grid.free.shape and np.array_equal(c[1], grid.free)

    def _distances(self, grid: Grid, goal: Tuple[int, int]) -> np.ndarray:
        """``_distance_to`` the goal cell, kept while the free cells and the goal are the same
        (a static scene's replans)."""
        if not self._heuristic_cached(grid, goal):
            self._h_cache = (goal, grid.free.copy(), _coarse_distance_to(grid.free, goal))
        assert self._h_cache is not None
        return self._h_cache[2]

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
