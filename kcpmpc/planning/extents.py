"""What the reference generator knows of the obstacles before it builds a grid: each obstacle's
bounding circle over time, the signed distance to an obstacle swept along its measured velocity,
and whether an obstacle is at rest. Data flow: ``extents`` -> ``field`` (the distance field and the
grid) -> ``route`` (the path and its checks) -> ``replans`` (searches, escapes) -> ``waypoint`` ->
``reference`` (``ReferenceGenerator``).

Moving obstacles are inflated by their predicted sweep (``swept_distance``): the union of the
obstacle translated by ``s * v`` for ``s`` in ``[0, horizon]`` with ``v = velocity_at(t)`` (constant
velocity extrapolation of the *measured* velocity). The sweep is sampled with a spacing of at most
one cell, in one vectorised ``signed_distance`` call, and the sampled distance is lowered by half a
sample spacing so the sampled union contains the continuous sweep.

``Extents`` holds the bounding circles of kcpmpc obstacles (registered kinds, ``world.is_registered``)
as arrays, so that a query evaluates only the obstacles that can be near it, and identifies the
static ones by value (``static_fingerprint``), so that measured snapshots of an unchanged scene
reuse what was computed for it.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Generic, Optional, Sequence, Tuple, TypeVar, overload

import numpy as np

from ..world import is_registered, travel

__all__ = ["Extents", "MAX_SWEEP_SAMPLES", "SCREEN_SLACK", "as_point", "has_extent", "is_static", "same_values",
           "swept_distance", "workspace_bounds"]

MAX_SWEEP_SAMPLES = 41   # samples of a sweep at most
SCREEN_SLACK = 1e-9      # [m] taken off clearance bounds against rounding (``route``, ``field``)


def as_point(name: str, value: Any) -> np.ndarray:
    """``value`` as a finite 2-vector (ValueError naming ``name`` otherwise)."""
    p = np.asarray(value, dtype=float).reshape(-1)
    if p.shape != (2,):
        raise ValueError(f"{name} must be a 2-vector, got shape {np.shape(value)}")
    if not (math.isfinite(p[0]) and math.isfinite(p[1])):   # a tenth of np.isfinite's cost
        raise ValueError(f"{name} must be finite, got {p.tolist()}")
    return p


def same_values(a: np.ndarray, b: np.ndarray) -> bool:
    """``np.array_equal(a, b)``, the same object taken as equal without comparing (the caches'
    keys are kept objects: the box, the static obstacles' fingerprint)."""
    return a is b or np.array_equal(a, b)


def workspace_bounds(workspace: Any) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(lower, upper) of a workspace given as a pair of 2-vectors or an object with ``.lower``
    and ``.upper`` (None: none), checked."""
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


_T = TypeVar("_T")


class _once(Generic[_T]):
    """``functools.cached_property`` without its lock (Python 3.11's takes one on every first
    read, and ``Extents`` are made anew for every set of measured snapshots): the value is
    computed at the first read and kept in the instance's ``__dict__``, which later reads find
    first."""

    def __init__(self, compute: Callable[[Any], _T]):
        self.compute = compute
        self.name = compute.__name__
        self.__doc__ = compute.__doc__

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, obj: None, owner: Optional[type] = None) -> "_once[_T]": ...

    @overload
    def __get__(self, obj: object, owner: Optional[type] = None) -> _T: ...

    def __get__(self, obj: Any, owner: Optional[type] = None) -> Any:
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.compute(obj)
        return value


def swept_distance(obstacle: Any, P: np.ndarray, t: float, horizon: float,
                    spacing: float) -> np.ndarray:
    """Signed distance (radius 0) from the points ``P`` (K, 2) to the obstacle swept over
    ``[t, t + horizon]`` at its measured velocity, sampled every ``spacing`` metres at most
    (``horizon`` 0: the obstacle where it is, its velocity not read; at t = 0 a kcpmpc shape is
    where it starts, so its ``static_distance``: ``signed_distance``'s arithmetic less a zero
    displacement)."""
    if horizon == 0.0:
        if t == 0.0 and is_registered(obstacle):
            return obstacle.static_distance(P)
        return np.asarray(obstacle.signed_distance(P, t=t), dtype=float).reshape(len(P))
    v = np.asarray(obstacle.velocity_at(t), dtype=float).reshape(2)
    travel = float(np.hypot(v[0], v[1])) * horizon
    if not travel > 1e-12 or not np.all(np.isfinite(v)):
        return np.asarray(obstacle.signed_distance(P, t=t), dtype=float).reshape(len(P))
    n = int(min(MAX_SWEEP_SAMPLES, 1 + math.ceil(travel / spacing)))
    s = np.linspace(0.0, horizon, n)
    Q = (P[None, :, :] - s[:, None, None] * v[None, None, :]).reshape(-1, 2)
    d = np.asarray(obstacle.signed_distance(Q, t=t), dtype=float).reshape(n, len(P)).min(axis=0)
    return d - 0.5 * travel / (n - 1)


def is_static(obstacle: Any, t: float) -> bool:
    """Whether the obstacle is at rest at time t (a kcpmpc obstacle: not ``moving``)."""
    if has_extent([obstacle]):  # a kcpmpc obstacle: moves iff its velocity is not zero
        return not obstacle.moving
    v = np.asarray(obstacle.velocity_at(t), dtype=float).reshape(2)
    return bool(np.all(v == 0.0))


class Extents:
    """Bounding circles of kcpmpc obstacles over time (each kind's ``bounding_circle``), moved
    vectorised by the obstacles' own motion model (``obstacles.travel``), so that a query only
    evaluates the obstacles that can be near it. Cheap enough to rebuild every step for measured
    snapshots (a snapshot carries its original's bounding circle moved). ``fingerprint``
    identifies the shapes and motions by value."""

    rows: list

    def __init__(self, obstacles: Sequence[Any], previous: Optional["Extents"] = None):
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
                cx, cy = c.tolist()
                vx, vy = o.velocity.tolist()
                rows.append((cx, cy, float(r), vx, vy, float(o.period), bool(o.exact_bounding_circle)))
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

    @_once
    def _table(self) -> np.ndarray:
        return np.array(self.rows, dtype=float).reshape(-1, 7)

    @_once
    def centre0(self) -> np.ndarray:
        return self._table[:, 0:2]

    @_once
    def extent(self) -> np.ndarray:
        return self._table[:, 2]

    @_once
    def velocity(self) -> np.ndarray:
        return self._table[:, 3:5]

    @_once
    def period(self) -> np.ndarray:
        return self._table[:, 5]

    @_once
    def is_circle(self) -> np.ndarray:
        return self._table[:, 6] != 0.0

    @_once
    def static(self) -> np.ndarray:
        mask = np.zeros(len(self.rows), dtype=bool)
        mask[self.static_index] = True
        return mask

    @_once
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

    @_once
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
        gap = np.maximum(lower - c, c - upper)     # distance to the box
        np.maximum(gap, 0.0, out=gap)
        return (np.hypot(gap[:, 0], gap[:, 1]) <= r + pad).nonzero()[0]


def has_extent(obstacles: Sequence[Any]) -> bool:
    """Obstacles of registered kinds (their extents and motion are vectorised)."""
    return all(is_registered(o) for o in obstacles)

