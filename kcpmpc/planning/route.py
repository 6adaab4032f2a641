"""The reference generator's current path and the checks made on it every call
(``PathChecks``, the second layer of ``ReferenceGenerator``; data flow: ``extents`` -> ``field``
-> ``route`` -> ``replans`` -> ``waypoint`` -> ``reference``).

The path is a polyline with its arc lengths (``path_``, ``_arc``); what is computed on it is kept
while it is the same object: its segments and the position's projection (``_progress``, shared by
the blocked check and the waypoint), its samples every ``resolution`` of arc length, the static
obstacles' field on them, and the static obstacles' lower bounds of the distance over each segment
to the path's end (``_clearance_bounds``).

Every call checks whether the rest of the path has become blocked (``_blocked``): its points,
against the swept field at the current time, come closer than ``Delta + radius`` (this also catches
a Delta that grew). Obstacles whose lower bound along the rest of the path is above that
threshold are not evaluated (kept per path for the static ones; for the moving ones, unswept,
their bounding circle now): when no obstacle is that close the points of the path are not even
sampled. The static obstacles' field on the path's points is computed once per path and static
scene, so a call evaluates the moving obstacles near the path only.
"""
from __future__ import annotations

import bisect
import math
from typing import Any, Optional, Tuple

import numpy as np

from .extents import SCREEN_SLACK, Extents, is_static, same_values, swept_distance
from .field import ObstacleField
from .grid import arc_lengths, path_segments, point_at, project_segments

__all__ = ["PathChecks", "interpolate"]

_LOOP_PAIRS = 24   # (mover, segment) pairs screened in Python floats; more: in one array operation


class PathChecks(ObstacleField):
    """The current path (``path_``, leading to ``goal_``), its caches and its checks: the second
    layer of ``ReferenceGenerator`` (see the module docstring)."""

    hysteresis: float
    path_: np.ndarray
    goal_: Optional[np.ndarray]
    _arc: np.ndarray         # the path's arc lengths (the path's identity for the caches)
    _floats: Any             # (arc lengths of the path, them, its x and its y as lists)
    _projection: Optional[tuple]   # (arc lengths of the path, position bytes, its projection, the
    #                                path's segments)
    _samples: Any            # (arc lengths of the path, _path_samples, (cap, static fingerprint,
    #                          _static_samples' field))
    _screen: Any             # [arc lengths of the path, as a list, its segments, the static
    #                          obstacles, their bounds per segment, their fingerprint]: _unscreened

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
            d = float(swept_distance(o, position[None], t, self.prediction_horizon, self.resolution)[0])
            if d < delta + radius or (d < delta + radius + self.margin and not is_static(o, t)):
                return False
        return True

    def _blocked(self, position, obstacles, t, delta, radius) -> bool:
        """Whether the rest of the path (``_rest_start``, judged from its first clear point:
        ``_closed``) is now closer than ``delta + radius`` to the (swept) obstacles (sampled
        every ``resolution``; obstacles ``_unscreened`` shows clear of it are not evaluated, and
        with none left the path is not sampled). For kcpmpc shapes the samples are the path's
        own (``_path_samples``, fixed per path) and the static obstacles' field on them is
        computed once per path and static scene (``_static_samples``; made at the first call
        that screens every obstacle out while movers are about): a call evaluates the moving
        obstacles only."""
        s0 = self._rest_start(position) if len(obstacles) else None
        if s0 is None:
            return False
        threshold = delta + radius
        among = self._unscreened(obstacles, t, s0, threshold)
        if among is not None and not any(among):
            c = self._samples
            if c is None or c[0] is not self._arc or c[3] is None:
                ext = self._extents_of(obstacles)
                if ext is not None and ext.moving_index:
                    # a mover may close the path later: its samples and their static field made
                    # in this call, which evaluates no obstacle, not in the one that finds it blocked
                    self._path_samples()
                    self._static_samples(obstacles, ext, t, threshold)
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
        return np.array(interpolate(s, arcs, xs, ys))

    def _path_samples(self) -> Tuple[list, np.ndarray]:
        """The path's points every ``resolution`` of arc length from its start, and its end
        (their arc lengths as a list, the points), kept while the path is the same."""
        c = self._samples
        if c is None or c[0] is not self._arc:
            end = float(self._arc[-1])
            arcs = np.append(np.arange(0.0, end, self.resolution), end)
            c = self._samples = (self._arc, arcs.tolist(), point_at(self.path_, self._arc, arcs), None)
        return c[1], c[2]

    def _static_samples(self, obstacles, ext: Extents, t: float, threshold: float) -> Tuple[float, np.ndarray]:
        """(cap, the static obstacles' field on ``_path_samples`` capped at ``cap``): the cap a
        little above ``threshold``, the field of the static obstacles whose
        ``_clearance_bounds`` over the whole path are below it (the others' is above it
        everywhere), kept while the path, the static obstacles (by value,
        ``Extents.static_fingerprint``) and a threshold within the cap are the same."""
        c = self._samples
        key = ext.static_fingerprint
        kept = c[3]
        if kept is not None and kept[0] >= threshold and same_values(kept[1], key):
            return kept[0], kept[2]
        cap = threshold + 4.0 * self.resolution
        mask = np.zeros(len(obstacles), dtype=bool)
        if len(ext.static_index):
            screen = self._screen   # the bounds ``_unscreened`` keeps for this path, if current
            whole = screen[4][0] if screen is not None and screen[0] is self._arc and screen[4] is not None \
                and same_values(screen[5], key) else self._clearance_bounds(obstacles, ext, cap)[:, 0]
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
        less ``SCREEN_SLACK`` (the rounding of the samples and of the distances is far below
        it): for the static obstacles ``_clearance_bounds``, kept while the path is the same object
        and the static obstacles the same by value (``Extents.static_fingerprint``); for the moving ones (at ``prediction_horizon`` 0, where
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
            if c[5] is None or not same_values(c[5], key):
                c[4], c[5] = self._clearance_bounds(obstacles, ext, threshold + 4.0 * self.resolution).T.tolist(), key
            c[3] = static
        _, arc, segments, _, bounds, _ = c
        j = min(bisect.bisect_right(arc, s0), len(arc) - 1) - 1   # the segment holding s0
        keep = [True] * len(obstacles)
        for i, bound in zip(ext.static_index, bounds[j]):
            keep[i] = bound < threshold
        if self.prediction_horizon == 0.0 and ext.moving_index:
            if len(ext.moving_index) * (len(segments) - j) <= _LOOP_PAIRS:
                for i, cx, cy, extent in ext.moving_circles(t):
                    d2 = math.inf
                    for ax, ay, abx, aby, _, divisor, _ in segments[j:]:
                        u = min(max(((cx - ax) * abx + (cy - ay) * aby) / divisor, 0.0), 1.0)
                        dx, dy = ax + u * abx - cx, ay + u * aby - cy
                        d2 = min(d2, dx * dx + dy * dy)
                    keep[i] = math.sqrt(d2) - extent - SCREEN_SLACK < threshold
            else:   # many movers (a perceived scene): every (mover, segment) pair at once
                moving = np.asarray(ext.moving_index)
                centres = ext.circles(t, 0.0)[0][moving]
                seg = np.asarray(segments[j:])   # start x, y, vector x, y, squared length, divisor
                q = centres[:, None, :] - seg[None, :, 0:2]
                u = np.clip((q[..., 0] * seg[:, 2] + q[..., 1] * seg[:, 3]) / seg[:, 5], 0.0, 1.0)
                gap = np.hypot(q[..., 0] - u * seg[:, 2], q[..., 1] - u * seg[:, 3]).min(axis=1)
                for i, near in zip(ext.moving_index, (gap - ext.extent[moving] - SCREEN_SLACK < threshold).tolist()):
                    keep[i] = near
        if all(keep):
            return None
        return keep

    def _clearance_bounds(self, obstacles, ext: Extents, enough: float) -> np.ndarray:
        """(static obstacles, segments): a lower bound of each static obstacle's signed distance
        over the path from each segment to its end, less ``SCREEN_SLACK`` (the rounding of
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
        u = np.minimum(np.maximum(np.sum(q * ab, axis=2) / np.where(den > 0, den, 1.0), 0.0), 1.0)   # np.clip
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
        return np.minimum.accumulate(gap[:, ::-1], axis=1)[:, ::-1] - SCREEN_SLACK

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
        return all(float(swept_distance(o, position[None], t, self.prediction_horizon, self.resolution)[0])
                   >= need for o in self._near(obstacles, t, position, position, need))

    def _path_floats(self) -> Tuple[list, list, list]:
        """The path's arc lengths and coordinates as lists, kept while the path is the same."""
        c = self._floats
        if c is None or c[0] is not self._arc:
            c = self._floats = (self._arc, self._arc.tolist(), self.path_[:, 0].tolist(), self.path_[:, 1].tolist())
        return c[1], c[2], c[3]


def interpolate(s: float, arcs: list, xs: list, ys: list) -> Tuple[float, float]:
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

