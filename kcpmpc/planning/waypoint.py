"""The waypoint handed to the MPC (``Waypoints``, the fourth layer of ``ReferenceGenerator``;
data flow: ``extents`` -> ``field`` -> ``route`` -> ``replans`` -> ``waypoint`` -> ``reference``).

The waypoint is the point at ``lookahead`` of arc length beyond the projection of the position on
the path, pulled back (to ``LOOKAHEAD_FRACTIONS`` of the look-ahead: 3/4, 1/2, 1/4) when the
straight chord from the position to it crosses a blocked cell, so that cutting corners does not
cut into obstacles (no chord sampled when the grid's ``Blockers`` show it clear). A position in
the blocked cells leads straight out (``field``'s exit point). With ``evade_within``, a mover
whose straight course is about to cover the position or the waypoint makes the waypoint evade
(``_evasion``).
"""
from __future__ import annotations

import math
from typing import Any, Optional, Tuple

import numpy as np

from .extents import is_static, swept_distance
from .replans import Replanning
from .route import interpolate
from ..world import travel

__all__ = ["LOOKAHEAD_FRACTIONS", "Waypoints"]

LOOKAHEAD_FRACTIONS = np.array([1.0, 0.75, 0.5, 0.25])  # of the look-ahead, first visible wins
_FRACTIONS = LOOKAHEAD_FRACTIONS.tolist()


class Waypoints(Replanning):
    """The waypoint on the path, or an evasive one: the fourth layer of ``ReferenceGenerator``
    (see the module docstring)."""

    evade_within: Optional[float]
    evading_: bool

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
        candidates = [interpolate(e, arcs, xs, ys) for e in ends]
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
        here = float(swept_distance(mover, position[None], t, passing, self.resolution)[0])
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
        ok = swept_distance(mover, ends, t, passing, self.resolution) >= need
        box = self._bounds if self._bounds is not None else self._box
        if box is not None:
            lower, upper = np.asarray(box[0], dtype=float), np.asarray(box[1], dtype=float)
            ok &= np.all((ends >= lower + radius + self.margin) & (ends <= upper - radius - self.margin), axis=1)
        near = [o for o in self._near(obstacles, t, position - self.lookahead, position + self.lookahead, need)
                if is_static(o, t)] if ok.any() else []
        f = np.linspace(0.0, 1.0, 1 + int(math.ceil(self.lookahead / self.resolution)))
        for e in ends[ok]:
            chord = position + f[:, None] * (e - position)
            if any(float(np.min(swept_distance(o, chord, t, 0.0, self.resolution))) < need for o in near):
                continue
            if self.static_map is not None and float(np.min(self.static_map.distance(chord))) < need:
                continue
            self.evading_ = True
            return e.copy()
        self.evading_ = False
        return ahead

