"""Obstacles and the workspace: exact signed distances and the half-spaces that convexify them.

The MPC needs, at every control step, a convex (linear) safe set around the robot's previous plan.
Each obstacle supplies a separating half-space a'p + c >= 0 (the convex feasible set of
Liu et al., "Convex feasible set algorithm for constrained trajectory smoothing", 2018): a
unit-normal linear function that is a lower bound of the obstacle's signed distance everywhere
and tight at the reference point, so tightening it by a conformal margin Delta tightens the true
distance by at least Delta. The signed distance is 1-Lipschitz in position (``lipschitz``).

Obstacles move as the scenario format says: constant velocity, or with ``reverse_every`` T the
velocity flips sign every T seconds (a triangle wave in position). The controller only sees the
current position and velocity and extrapolates it (``horizon_halfspaces``).
"""
from __future__ import annotations

import difflib
import json
import math
from typing import Iterable, Sequence, Tuple

import numpy as np

__all__ = ["Obstacle", "Circle", "Polygon", "Workspace", "ObstacleSet", "obstacle_from_dict",
           "min_signed_distance", "horizon_halfspaces"]

_EPS = 1e-12


# -- input checking (shared with kcpmpc.scenario: messages are "field: problem") ---------------
def _show(value) -> str:
    """A value as it would read in a JSON file, shortened for one-line error messages."""
    try:
        text = json.dumps(value.tolist() if isinstance(value, np.ndarray) else value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value) -> bool:
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)))


def _check_number(name: str, value) -> float:
    """A finite real number (not a bool, not a string), as a float."""
    if not _is_number(value):
        raise ValueError(f"{name}: must be a number, got {_show(value)}")
    if not math.isfinite(value):
        raise ValueError(f"{name}: must be finite, got {_show(value)}")
    return float(value)


def _check_positive(name: str, value) -> float:
    if _check_number(name, value) <= 0:
        raise ValueError(f"{name}: must be > 0, got {_show(value)}")
    return float(value)


def _check_vector(name: str, value, n: int, what: str = "") -> np.ndarray:
    """A list of exactly ``n`` finite numbers, as a float array; ``what`` explains ``n``."""
    if isinstance(value, np.ndarray):
        value = value.tolist() if value.ndim == 1 else value
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name}: must be a list of {n} numbers{what}, got {_show(value)}")
    if len(value) != n:
        raise ValueError(f"{name}: needs {n} numbers{what}, got {len(value)}")
    return np.array([_check_number(f"{name}[{i}]", v) for i, v in enumerate(value)], dtype=float)


def _check_points(name: str, value, min_count: int = 1) -> np.ndarray:
    """A list of at least ``min_count`` points [x, y], as a (K, 2) float array."""
    if isinstance(value, np.ndarray) and value.ndim == 2:
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name}: must be a list of [x, y] points, got {_show(value)}")
    if len(value) < min_count:
        raise ValueError(f"{name}: needs at least {min_count} point{'s' * (min_count > 1)}, "
                         f"got {len(value)}")
    return np.array([_check_vector(f"{name}[{i}]", p, 2) for i, p in enumerate(value)],
                    dtype=float).reshape(-1, 2)


def _points(p) -> Tuple[np.ndarray, bool]:
    """Points as an (..., 2) float array, and whether a single point (2,) was given."""
    p = np.asarray(p, dtype=float)
    if p.shape[-1:] != (2,):
        raise ValueError(f"p: points must have shape (2,) or (K, 2), got {p.shape}")
    return p, p.ndim == 1


def _travel(t, period):
    """Distance-in-time s(t) travelled along +velocity and the current sign of the velocity.

    Constant velocity (period inf): s = t, sign = +1. With reversals every T: a triangle wave,
    s = T - |(t mod 2T) - T| and sign = +1 on [2kT, (2k+1)T), -1 on [(2k+1)T, (2k+2)T).
    Vectorised: ``t`` and ``period`` broadcast.
    """
    t = np.asarray(t, dtype=float)
    period = np.asarray(period, dtype=float)
    finite = np.isfinite(period)
    T = np.where(finite, period, 1.0)
    phase = np.mod(t, 2.0 * T)
    s = np.where(finite, T - np.abs(phase - T), t)
    sign = np.where(finite & (phase >= T), -1.0, 1.0)
    return s, sign


# -- obstacles --------------------------------------------------------------------------------
class Obstacle:
    """A rigid convex obstacle translating with the scenario format's motion model.

    Subclasses implement the static shape at its initial position (``_sd_static``,
    ``_halfspace_static``, ``_moved``, ``_center0``); motion is handled here.
    """

    shape = "obstacle"
    lipschitz = 1.0  # |sd(p) - sd(q)| <= ||p - q||: a distance function is 1-Lipschitz

    def __init__(self, velocity: Sequence[float] = (0.0, 0.0), reverse_every: float | None = None):
        self.velocity = _check_vector("velocity", velocity, 2)
        self.reverse_every = (None if reverse_every is None
                              else _check_positive("reverse_every", reverse_every))

    # -- motion ---------------------------------------------------------------------------
    @property
    def _period(self) -> float:
        return math.inf if self.reverse_every is None else self.reverse_every

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity != 0.0))

    def displacement(self, t) -> np.ndarray:
        """Offset from the initial position at time(s) t: v t, or v times a triangle wave of t."""
        s, _ = _travel(t, self._period)
        return s[..., None] * self.velocity

    def velocity_at(self, t) -> np.ndarray:
        """The velocity at time(s) t (what the controller measures): +-velocity."""
        _, sign = _travel(t, self._period)
        return sign[..., None] * self.velocity

    def center_at(self, t) -> np.ndarray:
        """The reference point (circle centre, polygon area centroid) at time(s) t."""
        return self._center0() + self.displacement(t)

    def at(self, t: float) -> "Obstacle":
        """A static copy (velocity zero) at the position of time t."""
        return self._moved(self.displacement(float(t)))

    # -- geometry -------------------------------------------------------------------------
    def signed_distance(self, p, t=0.0, radius: float = 0.0):
        """Exact signed distance from point(s) p to the obstacle at time t, minus ``radius``.

        Negative inside. p is (2,) (returns a float) or (K, 2) (returns (K,)); t may be a scalar
        or broadcast with p's leading axes (one time per point).
        """
        p, single = _points(p)
        q = p - self.displacement(t)
        d = self._sd_static(q.reshape(-1, 2)).reshape(q.shape[:-1]) - radius
        return float(d) if single and d.ndim == 0 else d

    def halfspace(self, p_ref, t: float = 0.0, radius: float = 0.0) -> Tuple[np.ndarray, float]:
        """Separating half-space a'p + c >= 0 with ||a|| = 1 (convex feasible set, Liu et al. 2018).

        a'p + c <= signed_distance(p, t, radius) for every p: the obstacle O lies in the
        half-plane H = {a'x + c' <= 0} (c' = c + radius) and O subset of H implies sd_O >= sd_H,
        which is exactly a'p + c' (outside: points are farther from a subset; inside: the largest
        disc inside O is inside H). Equality at p_ref when p_ref is outside, or inside for polygons.
        """
        p_ref = np.asarray(p_ref, dtype=float)
        if p_ref.shape != (2,):
            raise ValueError(f"p_ref: must have shape (2,), got {p_ref.shape}")
        d = self.displacement(float(t))
        a, c = self._halfspace_static((p_ref - d)[None, :])
        return a[0], float(c[0] - a[0] @ d - radius)

    def to_dict(self) -> dict:
        """The obstacle as a scenario-format object (``velocity`` only if moving)."""
        out = {"shape": self.shape, **self._shape_dict()}
        if self.moving:
            out["velocity"] = self.velocity.tolist()
        if self.reverse_every is not None:
            out["reverse_every"] = self.reverse_every
        return out

    def __eq__(self, other) -> bool:
        return isinstance(other, Obstacle) and self.to_dict() == other.to_dict()

    __hash__ = None

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.to_dict().items() if k != "shape")
        return f"{type(self).__name__}({args})"

    # -- for subclasses -------------------------------------------------------------------
    def _center0(self) -> np.ndarray:
        raise NotImplementedError

    def _sd_static(self, p: np.ndarray) -> np.ndarray:
        """Signed distance of (K, 2) points to the shape at its initial position."""
        raise NotImplementedError

    def _halfspace_static(self, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Half-spaces (a (K, 2), c (K,)) against (K, 2) reference points, radius 0, t = 0."""
        raise NotImplementedError

    def _moved(self, offset: np.ndarray) -> "Obstacle":
        raise NotImplementedError

    def _shape_dict(self) -> dict:
        raise NotImplementedError


def _circle_halfspaces(p, centers, radii):
    """Vectorised circle half-spaces: a = (p - centre)/||.||, c = -a'centre - r; (1, 0) at the centre.

    ``p`` and ``centers`` broadcast as (..., 2), ``radii`` as (...).
    """
    diff = p - centers
    norm = np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)
    small = norm < _EPS
    a = np.where(small[..., None], np.array([1.0, 0.0]), diff / np.where(small, 1.0, norm)[..., None])
    c = -(a[..., 0] * centers[..., 0] + a[..., 1] * centers[..., 1]) - radii
    return a, c


class Circle(Obstacle):
    """A disc with ``center`` [x, y] (at t = 0) and ``radius`` > 0."""

    shape = "circle"

    def __init__(self, center: Sequence[float], radius: float,
                 velocity: Sequence[float] = (0.0, 0.0), reverse_every: float | None = None):
        self.center = _check_vector("center", center, 2)
        self.radius = _check_positive("radius", radius)
        super().__init__(velocity, reverse_every)

    def _center0(self):
        return self.center

    def _sd_static(self, p):
        return np.hypot(p[:, 0] - self.center[0], p[:, 1] - self.center[1]) - self.radius

    def _halfspace_static(self, p):
        return _circle_halfspaces(p, self.center, self.radius)

    def _moved(self, offset):
        return Circle(self.center + offset, self.radius)

    def _shape_dict(self):
        return {"center": self.center.tolist(), "radius": self.radius}


class Polygon(Obstacle):
    """A convex polygon: three or more ``vertices`` in order (either orientation; stored CCW).

    Collinear consecutive vertices are allowed; repeated vertices, zero area, reflex corners and
    self-intersecting (star) vertex orders are rejected.
    """

    shape = "polygon"

    def __init__(self, vertices, velocity: Sequence[float] = (0.0, 0.0),
                 reverse_every: float | None = None):
        self.vertices = _convex_ccw(_check_points("vertices", vertices, min_count=3))
        self._features = _edge_features(self.vertices)
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        cross = x * np.roll(y, -1) - np.roll(x, -1) * y
        self.area = 0.5 * float(cross.sum())
        self._centroid = np.array([((x + np.roll(x, -1)) * cross).sum(),
                                   ((y + np.roll(y, -1)) * cross).sum()]) / (6.0 * self.area)
        super().__init__(velocity, reverse_every)

    def _center0(self):
        return self._centroid

    def _sd_static(self, p):
        return _polygon_signed_distance(p, *self._features)

    def _halfspace_static(self, p):
        return _polygon_halfspaces(p, *self._features)

    def _moved(self, offset):
        return Polygon(self.vertices + offset)

    def _shape_dict(self):
        return {"vertices": self.vertices.tolist()}


def _edge_features(v: np.ndarray) -> np.ndarray:
    """Per-edge arrays (8, M) of a CCW polygon: vertex x, y, edge x, y, |edge|^2, outward normal
    x, y (unit) and the offset n'v, so that the polygon is {x: n_i'x <= offset_i for all i}."""
    e = np.roll(v, -1, axis=0) - v
    len2 = e[:, 0] ** 2 + e[:, 1] ** 2
    nx, ny = e[:, 1] / np.sqrt(len2), -e[:, 0] / np.sqrt(len2)
    return np.stack([v[:, 0], v[:, 1], e[:, 0], e[:, 1], len2, nx, ny, nx * v[:, 0] + ny * v[:, 1]])


def _polygon_parts(p, vx, vy, ex, ey, len2, nx, ny, off):
    """Edge offsets n'p - offset and vectors from the nearest point of each edge to p.

    ``p`` is (..., 2); the edge arrays are (..., M) and broadcast with p's leading axes, so one
    call handles K points against one polygon ((M,) arrays) or against a stack of polygons.
    """
    px, py = p[..., 0, None], p[..., 1, None]
    rx, ry = px - vx, py - vy
    s = np.clip((rx * ex + ry * ey) / len2, 0.0, 1.0)
    dx, dy = rx - s * ex, ry - s * ey
    return px * nx + py * ny - off, dx, dy, dx * dx + dy * dy


def _polygon_signed_distance(p, *features):
    """Exact signed distance to a convex polygon: distance to the nearest edge outside;
    inside, minus the distance to the boundary, which equals the largest edge offset."""
    side, _, _, d2 = _polygon_parts(p, *features)
    worst = side.max(axis=-1)
    return np.where(worst <= 0.0, worst, np.sqrt(d2.min(axis=-1)))


def _polygon_halfspaces(p, *features):
    """Polygon half-spaces (a (..., 2), c (...)): outside, a = (p - q)/||p - q|| with q the nearest
    point and c = -a'q; inside or on the boundary, the line of the closest edge (largest offset)."""
    side, dx, dy, d2 = _polygon_parts(p, *features)
    edge = np.arange(side.shape[-1])
    near = edge == np.argmin(d2, axis=-1)[..., None]  # one-hot masks: cheaper than fancy indexing
    dx, dy = (dx * near).sum(axis=-1), (dy * near).sum(axis=-1)
    dist = np.sqrt(dx * dx + dy * dy)
    outside = (side.max(axis=-1) > 0.0) & (dist > _EPS)
    dist = np.where(outside, dist, 1.0)
    ax, ay = dx / dist, dy / dist
    c_out = -(ax * (p[..., 0] - dx) + ay * (p[..., 1] - dy))
    close = edge == np.argmax(side, axis=-1)[..., None]
    nx, ny, off = ((f * close).sum(axis=-1) for f in features[5:])
    a = np.stack([np.where(outside, ax, nx), np.where(outside, ay, ny)], axis=-1)
    return a, np.where(outside, c_out, -off)


def _convex_ccw(v: np.ndarray) -> np.ndarray:
    """Check that vertices in order form a convex polygon; return them counter-clockwise."""
    edges = np.roll(v, -1, axis=0) - v
    lengths = np.linalg.norm(edges, axis=1)
    if np.any(lengths <= _EPS * max(1.0, float(np.abs(v).max()))):
        i = int(np.argmax(lengths <= _EPS * max(1.0, float(np.abs(v).max()))))
        raise ValueError(f"vertices: vertex {i} and the next one coincide")
    nxt = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
    dot = np.einsum("ij,ij->i", edges, nxt)
    tol = 1e-9 * lengths * np.roll(lengths, -1)
    cross = np.where(np.abs(cross) <= tol, 0.0, cross)
    area = 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    if abs(area) <= _EPS * max(1.0, float(np.abs(v).max())) ** 2:
        raise ValueError("vertices: the polygon has zero area")
    orient = 1.0 if area > 0 else -1.0
    bad = (cross * orient < 0) | ((cross == 0) & (dot < 0))
    turning = float(np.sum(np.arctan2(cross, dot)))
    if np.any(bad) or abs(abs(turning) - 2.0 * math.pi) > 1e-6:
        where = f" (at vertex {(int(np.argmax(bad)) + 1) % len(v)})" if np.any(bad) else \
            " (the vertices wind around more than once)"
        raise ValueError(f"vertices: the polygon is not convex{where}")
    return v.copy() if orient > 0 else v[::-1].copy()


_OBSTACLE_KEYS = {"circle": ({"shape", "center", "radius"}, {"velocity", "reverse_every"}),
                  "polygon": ({"shape", "vertices"}, {"velocity", "reverse_every"})}


def obstacle_from_dict(d: dict) -> Obstacle:
    """Build an obstacle from a scenario-format object; bad input raises ValueError "key: problem"."""
    if not isinstance(d, dict):
        raise ValueError(f"must be an object, got {_show(d)}")
    shape = d.get("shape")
    if not isinstance(shape, str) or shape not in _OBSTACLE_KEYS:
        raise ValueError(f"shape: must be 'circle' or 'polygon', got {_show(shape)}")
    required, optional = _OBSTACLE_KEYS[shape]
    for key in d:
        if key not in required | optional:
            close = difflib.get_close_matches(str(key), sorted(required | optional), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown key {key!r} for a {shape}{hint}")
    missing = sorted(required - set(d))
    if missing:
        raise ValueError(f"{missing[0]}: required for a {shape}")
    motion = {"velocity": d.get("velocity", (0.0, 0.0)), "reverse_every": d.get("reverse_every")}
    if "reverse_every" in d and d["reverse_every"] is None:
        raise ValueError("reverse_every: must be a number, got null")
    if shape == "circle":
        return Circle(d["center"], d["radius"], **motion)
    return Polygon(d["vertices"], **motion)


# -- workspace --------------------------------------------------------------------------------
class Workspace:
    """The box lower <= p <= upper the position must stay in (a safety constraint)."""

    def __init__(self, lower: Sequence[float], upper: Sequence[float]):
        self.lower = _check_vector("lower", lower, 2)
        self.upper = _check_vector("upper", upper, 2)
        if np.any(self.lower >= self.upper):
            i = int(np.argmax(self.lower >= self.upper))
            raise ValueError(f"lower: must be < upper component by component, got "
                             f"lower[{i}] = {self.lower[i]:g} >= upper[{i}] = {self.upper[i]:g}")

    def signed_distance(self, p, radius: float = 0.0):
        """Exact signed distance to the boundary: positive inside, negative outside, minus radius."""
        p, single = _points(p)
        slack = np.minimum(p - self.lower, self.upper - p)
        inside = np.min(slack, axis=-1)
        outside = -np.linalg.norm(np.minimum(slack, 0.0), axis=-1)
        d = np.where(inside >= 0.0, inside, outside) - radius
        return float(d) if single else d

    def halfspaces(self, radius: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
        """Rows a'p + c >= 0 (A (4, 2), c (4,)), unit a, exactly the box shrunk by ``radius``."""
        A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
        c = np.concatenate([-self.lower, self.upper]) - radius
        return A, c

    def contains(self, p, radius: float = 0.0):
        return self.signed_distance(p, radius) >= 0.0

    def to_dict(self) -> dict:
        return {"lower": self.lower.tolist(), "upper": self.upper.tolist()}

    def __eq__(self, other) -> bool:
        return isinstance(other, Workspace) and self.to_dict() == other.to_dict()

    __hash__ = None

    def __repr__(self) -> str:
        return f"Workspace(lower={self.lower.tolist()}, upper={self.upper.tolist()})"


# -- many obstacles ---------------------------------------------------------------------------
class ObstacleSet:
    """A fixed list of obstacles stacked into arrays (circles; polygons padded to a common
    vertex count by repeating an edge) so per-step queries are a few numpy calls.

    Build it once per run and call ``horizon_halfspaces`` every control step; the module
    functions of the same names accept a plain list too (and build one on the fly).
    """

    def __init__(self, obstacles: Iterable[Obstacle]):
        self.obstacles = list(obstacles)
        for i, ob in enumerate(self.obstacles):
            if not isinstance(ob, Obstacle):
                raise ValueError(f"obstacles[{i}]: must be an Obstacle, got {type(ob).__name__}")
        kinds = {Circle: [], Polygon: []}
        self._others = []
        for i, ob in enumerate(self.obstacles):
            kinds.get(type(ob), self._others).append(i)
        self._circle_idx, self._polygon_idx = (np.array(kinds[k], dtype=int) for k in (Circle, Polygon))
        circles = [self.obstacles[i] for i in self._circle_idx]
        polygons = [self.obstacles[i] for i in self._polygon_idx]
        self._velocity_all = np.array([o.velocity for o in self.obstacles], dtype=float).reshape(-1, 2)
        self._period_all = np.array([o._period for o in self.obstacles], dtype=float)
        self._centers = np.array([c.center for c in circles]).reshape(-1, 2)
        self._radii = np.array([c.radius for c in circles], dtype=float)
        self._motion = {kind: (np.array([o.velocity for o in group]).reshape(-1, 2),
                               np.array([o._period for o in group], dtype=float))
                        for kind, group in ((Circle, circles), (Polygon, polygons))}
        width = max([pg._features.shape[1] for pg in polygons], default=0)
        # (8, Mp, width), feature-major so that *self._features unpacks one array per feature
        self._features = np.moveaxis(np.array(
            [np.pad(pg._features, ((0, 0), (0, width - pg._features.shape[1])), mode="edge")
             for pg in polygons]), 1, 0).copy() if polygons else None

    def __len__(self) -> int:
        return len(self.obstacles)

    def predicted_offsets(self, t: float, lead) -> np.ndarray:
        """Displacements (K, M, 2) from the initial positions, in obstacle order, predicted
        ``lead`` (K,) seconds ahead of time t with the velocity measured at t (constant over the
        horizon, as the controller sees it): displacement(t) + lead * velocity_at(t)."""
        s, sign = _travel(float(t), self._period_all)
        now = s[:, None] * self._velocity_all
        return now + np.asarray(lead, dtype=float)[:, None, None] * (sign[:, None] * self._velocity_all)

    def _offsets(self, kind, t, lead):
        """Displacements (..., M_kind, 2): at time t, plus ``lead`` seconds of measured velocity."""
        vel, period = self._motion[kind]
        s, sign = _travel(t, period)
        return s[..., None] * vel + np.asarray(lead)[..., None, None] * (sign[..., None] * vel)

    def min_signed_distance(self, p, t=0.0, radius: float = 0.0):
        """Smallest signed distance from p ((2,) or (K, 2)) to any obstacle at time t; +inf for none.

        ``t`` is a scalar or one time per point.
        """
        p, single = _points(p)
        best = np.full(p.shape[:-1], np.inf)
        t = np.asarray(t, dtype=float)[..., None]  # broadcast against the obstacle axis
        if len(self._circle_idx):
            centers = self._centers + self._offsets(Circle, t, 0.0)
            d = np.linalg.norm(p[..., None, :] - centers, axis=-1) - self._radii
            best = np.minimum(best, d.min(axis=-1))
        if len(self._polygon_idx):
            rel = p[..., None, :] - self._offsets(Polygon, t, 0.0)
            best = np.minimum(best, _polygon_signed_distance(rel, *self._features).min(axis=-1))
        for i in self._others:
            best = np.minimum(best, self.obstacles[i].signed_distance(p, t[..., 0]))
        best = best - radius
        return float(best) if single else best

    def horizon_halfspaces(self, t: float, p_plan, dt: float,
                           radius: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
        """Half-spaces for an N-step horizon from the measured state of every obstacle at time t.

        Step k = 1..N (time t + k dt): each obstacle is extrapolated with its measured velocity
        velocity_at(t), constant over the horizon, and its half-space (``Obstacle.halfspace``) is
        taken against p_plan[k-1]. Returns A (N, M, 2) and c (N, M).
        """
        p_plan = np.asarray(p_plan, dtype=float)
        if p_plan.ndim != 2 or p_plan.shape[1] != 2:
            raise ValueError(f"p_plan: must have shape (N, 2), got {p_plan.shape}")
        n = len(p_plan)
        A = np.empty((n, len(self.obstacles), 2))
        c = np.empty((n, len(self.obstacles)))
        lead = dt * np.arange(1, n + 1)
        if len(self._circle_idx):
            centers = self._centers + self._offsets(Circle, float(t), lead)  # (N, Mc, 2)
            a, cc = _circle_halfspaces(p_plan[:, None, :], centers, self._radii)
            A[:, self._circle_idx], c[:, self._circle_idx] = a, cc - radius
        if len(self._polygon_idx):
            offset = self._offsets(Polygon, float(t), lead)  # (N, Mp, 2)
            a, cc = _polygon_halfspaces(p_plan[:, None, :] - offset, *self._features)
            A[:, self._polygon_idx] = a
            c[:, self._polygon_idx] = cc - (a * offset).sum(axis=-1) - radius
        for i in self._others:
            ob = self.obstacles[i]
            offset = ob.displacement(t) + lead[:, None] * ob.velocity_at(t)  # (N, 2)
            a, cc = ob._halfspace_static(p_plan - offset)
            A[:, i], c[:, i] = a, cc - (a * offset).sum(axis=-1) - radius
        return A, c


def _as_set(obstacles) -> ObstacleSet:
    return obstacles if isinstance(obstacles, ObstacleSet) else ObstacleSet(obstacles)


def min_signed_distance(obstacles, p, t=0.0, radius: float = 0.0):
    """min over obstacles of signed_distance(p, t, radius); +inf with no obstacles. Vectorised over p.

    ``obstacles`` is a list of ``Obstacle`` or an ``ObstacleSet`` (faster when reused).
    """
    return _as_set(obstacles).min_signed_distance(p, t, radius)


def horizon_halfspaces(obstacles, t: float, p_plan, dt: float,
                       radius: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """A (N, M, 2), c (N, M): obstacle half-spaces over the horizon (see ``ObstacleSet``).

    ``obstacles`` is a list of ``Obstacle`` or an ``ObstacleSet`` (build one once per run for
    the fastest path: circles are handled as arrays, polygons one by one, vectorised over k).
    """
    return _as_set(obstacles).horizon_halfspaces(t, p_plan, dt, radius)
