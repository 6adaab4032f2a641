"""The obstacle kind: one class per shape carries all of its maths (the ``ObstacleKind`` API).

The MPC needs, at every control step, a convex (linear) safe set around the robot's previous plan.
Each obstacle supplies separating half-spaces a'p + c >= 0 (the convex feasible set of
Liu et al., "Convex feasible set algorithm for constrained trajectory smoothing", 2018): unit-normal
linear functions whose smallest value is a lower bound of the obstacle's signed distance
everywhere and tight at the reference point, so tightening them by a conformal margin Delta
tightens the true distance by at least Delta. The signed distance is 1-Lipschitz in position
(``lipschitz``). A convex kind has one such row; a kind that is a union of convex pieces (a wall)
has one per piece.

A kind (a subclass of ``Obstacle``, registered by its ``shape`` name, see ``registry``) supplies:

* ``pack(size)`` / ``stack(members, size)`` / ``anchors(members)`` / ``param_count(size)`` / ``inert(size)``: the shape as a fixed-size float vector
  for the MPC's slots (``size`` the kind's ``slot_size``, e.g. a polygon's edge count; the slot's
  per-step translation carries ``anchor`` plus the displacement), and an empty slot's vector and
  translation far away (``INERT_AT``), where it never binds;
* ``stacked_distance(p, params, size)``: the exact signed distance in numpy, vectorised over points
  and over a stack of obstacles of the kind (one definition: ``signed_distance`` uses it);
* ``casadi_distance(p, params, size)``: the same distance in CasADi, one row per convex piece: the
  NLP uses it exactly, the QP its first-order expansion (``kcpmpc.control.problem``);
* ``static_halfspaces(p)``: the half-spaces against reference points;
* ``bounding_circle()``, ``reference_point``, ``lower_bound_lines()``: for the reference
  generator's screening and the slots' selection;
* ``patch`` / ``move_patch`` / ``outline``: the plot;
* ``from_dict`` / ``shape_dict``: the scenario-file reader and writer;
* ``translated(offset)``: a static copy moved by ``offset``.

Motion is the base class's: constant velocity, or with ``reverse_every`` T the velocity flips sign
every T seconds (a triangle wave in position). The controller only sees the current position and
velocity and extrapolates it (``ObstacleSet.predicted_offsets``).
"""
from __future__ import annotations

import math
from functools import cached_property
from typing import Any, ClassVar, List, Optional, Sequence, Set, Tuple

import numpy as np
from numpy.typing import ArrayLike

from ...core import check_number, check_vector, did_you_mean, show

__all__ = ["Obstacle", "ObstacleKind", "INERT_AT", "as_points", "travel", "read_keys",
           "support_outline"]

EPS = 1e-12
#: metres (x and y) at which an inert slot's obstacle stands: far beyond any workspace, so its
#: half-space never binds, and near enough for exact double-precision distances
INERT_AT = 1e6

#: the origin (read-only): the base class's ``anchor``
ORIGIN = np.zeros(2)
ORIGIN.setflags(write=False)

#: the default velocity of an obstacle: standing still
STILL = (0.0, 0.0)


def as_points(p: Any) -> Tuple[np.ndarray, bool]:
    """Points as an (..., 2) float array, and whether a single point (2,) was given."""
    p = np.asarray(p, dtype=float)
    if p.shape[-1:] != (2,):
        raise ValueError(f"p: points must have shape (2,) or (K, 2), got {p.shape}")
    return p, p.ndim == 1


def travel(t: Any, period: Any) -> Tuple[np.ndarray, np.ndarray]:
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


def read_keys(d: Any, shape: str, required: Set[str], optional: Set[str]) -> dict:
    """Check a scenario-format object's keys for a kind (``shape`` is checked by the registry):
    an unknown key (with a did-you-mean), a missing one, a null ``reverse_every``. Returns the
    motion keywords (``velocity``, ``reverse_every``) for the constructor."""
    if not isinstance(d, dict):
        raise ValueError(f"must be an object, got {show(d)}")
    known = required | optional | {"shape", "velocity", "reverse_every"}
    for key in d:
        if key not in known:
            raise ValueError(f"unknown key {key!r} for a {shape}{did_you_mean(key, sorted(known))}")
    missing = sorted(required - set(d))
    if missing:
        raise ValueError(f"{missing[0]}: required for a {shape}")
    if "reverse_every" in d and d["reverse_every"] is None:
        raise ValueError("reverse_every: must be a number, got null")
    return {"velocity": d.get("velocity", (0.0, 0.0)), "reverse_every": d.get("reverse_every")}


class Obstacle:
    """A rigid obstacle translating with the scenario format's motion model (see the module)."""

    #: the kind's name in scenario files and the registry
    shape: ClassVar[str] = "obstacle"
    #: |sd(p) - sd(q)| <= ||p - q||: a distance function is 1-Lipschitz
    lipschitz: ClassVar[float] = 1.0
    #: the signed distance is the distance to ``bounding_circle()`` (a disc): screening is exact
    exact_bounding_circle: ClassVar[bool] = False
    #: a perceived obstacle's track id (``kcpmpc.perception.Tracker``'s, set on its snapshots): which
    #: object it is from scan to scan; None for an obstacle that is not tracked (the truth's)
    track_id: Optional[int] = None
    #: the smallest slot size ``inert`` can fill (a polygon's three edges)
    min_slot_size: ClassVar[int] = 0

    def __init__(self, velocity: ArrayLike = STILL, reverse_every: Optional[float] = None):
        self.velocity = np.zeros(2) if velocity is STILL else check_vector("velocity", velocity, 2)
        self.reverse_every = (None if reverse_every is None
                              else check_number("reverse_every", reverse_every, greater_than=0))

    # -- motion ---------------------------------------------------------------------------
    @property
    def period(self) -> float:
        """The reversal period T (inf for constant velocity)."""
        return math.inf if self.reverse_every is None else float(self.reverse_every)

    @property
    def moving(self) -> bool:
        return bool(np.any(self.velocity != 0.0))

    def displacement(self, t: Any) -> np.ndarray:
        """Offset from the initial position at time(s) t: v t, or v times a triangle wave of t."""
        s, _ = travel(t, self.period)
        return s[..., None] * self.velocity

    def velocity_at(self, t: Any) -> np.ndarray:
        """The velocity at time(s) t (what the controller measures): +-velocity."""
        _, sign = travel(t, self.period)
        return sign[..., None] * self.velocity

    def center_at(self, t: Any) -> np.ndarray:
        """The reference point (circle centre, polygon area centroid, ...) at time(s) t."""
        return self.reference_point + self.displacement(t)

    def at(self, t: float) -> "Obstacle":
        """A static copy (velocity zero) at the position of time t (carrying ``bounding``
        moved: computed once for all the snapshots of an obstacle)."""
        d = self.displacement(float(t))
        out = self.translated(d)
        centre, radius = self.bounding
        out.__dict__["bounding"] = (centre + d, radius)
        return out

    # -- geometry, derived from the kind's maths -------------------------------------------
    @cached_property
    def bounding(self) -> Tuple[np.ndarray, float]:
        """``bounding_circle()`` (computed once)."""
        return self.bounding_circle()

    @cached_property
    def params(self) -> np.ndarray:
        """``pack(slot_size)``: the shape's slot parameters (computed once)."""
        return self.pack(self.slot_size)

    def static_distance(self, p: np.ndarray) -> np.ndarray:
        """Signed distance of (K, 2) points to the shape at its initial position (K,)."""
        q = np.asarray(p, dtype=float) - self.anchor
        return self.stacked_distance(q[:, None, :], self.params[None], self.slot_size)[:, 0]

    def signed_distance(self, p: Any, t: Any = 0.0, radius: float = 0.0) -> Any:
        """Exact signed distance from point(s) p to the obstacle at time t, minus ``radius``.

        Negative inside. p is (2,) (returns a float) or (K, 2) (returns (K,)); t may be a scalar
        or broadcast with p's leading axes (one time per point).
        """
        p, single = as_points(p)
        q = p - self.displacement(t)
        d = self.static_distance(q.reshape(-1, 2)).reshape(q.shape[:-1]) - radius
        return float(d) if single and d.ndim == 0 else d

    def halfspaces(self, p_ref: Any, t: float = 0.0, radius: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
        """Separating half-spaces A p + c >= 0 (A (R, 2) unit rows, c (R,); one row per convex
        piece) of the convex feasible set (Liu et al. 2018): min_r (A p + c)_r <=
        signed_distance(p, t, radius) for every p. Each piece O_r lies in the half-plane
        {a_r'x + c_r' <= 0} (c_r' = c_r + radius), and a subset's signed distance is at least the
        superset's, which is exactly a_r'p + c_r'; the obstacle's is the smallest of its pieces'.
        Equality at p_ref when p_ref is outside (for a polygon also inside)."""
        p_ref = np.asarray(p_ref, dtype=float)
        if p_ref.shape != (2,):
            raise ValueError(f"p_ref: must have shape (2,), got {p_ref.shape}")
        d = self.displacement(float(t))
        a, c = self.static_halfspaces((p_ref - d)[None, :])
        return a[0], c[0] - a[0] @ d - radius

    def halfspace(self, p_ref: Any, t: float = 0.0, radius: float = 0.0) -> Tuple[np.ndarray, float]:
        """The row of ``halfspaces`` with the smallest value at p_ref (the nearest piece): a'p + c
        with ||a|| = 1, tight at p_ref; for a convex kind a lower bound of the signed distance
        everywhere, the point p_ref - (a'p_ref + c) a the nearest one of the obstacle (outside)."""
        A, c = self.halfspaces(p_ref, t, radius)
        r = int(np.argmin(A @ np.asarray(p_ref, dtype=float) + c))
        return A[r], float(c[r])

    def margin_patch(self, t: float, grow: float, **kw: Any) -> Any:
        """A matplotlib patch of the outline grown by ``grow`` at time t (the tightened
        constraint): a polygon, or a compound path of one ring per piece."""
        from matplotlib import patches
        from matplotlib.path import Path
        rings = self.outline(t, grow)
        if len(rings) == 1:
            return patches.Polygon(rings[0], closed=True, **kw)
        path = Path.make_compound_path(*[Path(np.vstack([r, r[:1]]), closed=True) for r in rings])
        return patches.PathPatch(path, **kw)

    def to_dict(self) -> dict:
        """The obstacle as a scenario-format object (``velocity`` only if moving)."""
        out = {"shape": self.shape, **self.shape_dict()}
        if self.moving:
            out["velocity"] = self.velocity.tolist()
        if self.reverse_every is not None:
            out["reverse_every"] = self.reverse_every
        return out

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Obstacle) and self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.to_dict().items() if k != "shape")
        return f"{type(self).__name__}({args})"

    # -- what a kind supplies --------------------------------------------------------------
    @property
    def reference_point(self) -> np.ndarray:
        """The point measured obstacles are tracked by (a snapshot's moves): at t = 0."""
        raise NotImplementedError

    @property
    def anchor(self) -> np.ndarray:
        """The point the slot's translation carries: ``pack`` describes the shape relative to it
        (the origin, read-only, unless the kind says otherwise)."""
        return ORIGIN

    @classmethod
    def anchors(cls, members: Sequence["Obstacle"]) -> np.ndarray:
        """The ``anchor`` of each of ``members`` (obstacles of this kind) stacked (M, 2): zeros
        for a kind that keeps the base class's ``anchor`` (the origin)."""
        if cls.anchor is Obstacle.anchor:
            return np.zeros((len(members), 2))
        return np.array([o.anchor for o in members], dtype=float).reshape(len(members), 2)

    @property
    def slot_size(self) -> int:
        """The size key of the kind's slots (a polygon's edge count); 0 when it has none."""
        return 0

    @classmethod
    def param_count(cls, size: int) -> int:
        """The length of ``pack(size)``."""
        raise NotImplementedError

    def pack(self, size: int) -> np.ndarray:
        """The shape relative to ``anchor`` as the slot's parameters, for slots of ``size``
        (>= slot_size: the extra room padded so that the distance is unchanged)."""
        raise NotImplementedError

    @classmethod
    def stack(cls, members: Sequence["Obstacle"], size: int) -> np.ndarray:
        """``pack(size)`` of each of ``members`` (obstacles of this kind) stacked, (M,
        param_count(size)); a kind whose parameters pad in one array operation overrides it."""
        return np.array([o.pack(size) for o in members], dtype=float).reshape(len(members), cls.param_count(size))

    @classmethod
    def inert(cls, size: int) -> Tuple[np.ndarray, np.ndarray]:
        """An empty slot's parameters and translation (2,): an obstacle ``INERT_AT`` out."""
        raise NotImplementedError

    @classmethod
    def stacked_distance(cls, p: np.ndarray, params: np.ndarray, size: int) -> np.ndarray:
        """Exact signed distance from points p (..., M, 2), each relative to its obstacle's
        translation, to M obstacles of the kind given by ``params`` (M, param_count(size)):
        (..., M)."""
        raise NotImplementedError

    @classmethod
    def casadi_distance(cls, p: Any, params: Any, size: int) -> Any:
        """The same signed distance in CasADi, one row per convex piece (a column): p (2, 1)
        relative to the translation, params (param_count(size), 1) symbols."""
        raise NotImplementedError

    def static_halfspaces(self, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Half-spaces (A (K, R, 2), c (K, R)) against (K, 2) reference points, radius 0, t = 0."""
        raise NotImplementedError

    def bounding_circle(self) -> Tuple[np.ndarray, float]:
        """(centre (2,), radius) of a disc that contains the shape at t = 0."""
        raise NotImplementedError

    def lower_bound_lines(self) -> Tuple[np.ndarray, np.ndarray]:
        """Lines A x + c (A (R, 2), c (R,)) each a lower bound of the signed distance everywhere
        (a convex polygon's edge lines); none by default."""
        return np.zeros((0, 2)), np.zeros(0)

    def outline(self, t: float, grow: float = 0.0, n: int = 96) -> List[np.ndarray]:
        """The boundary of the shape at time t grown by ``grow``: one closed ring (k, 2) per piece."""
        raise NotImplementedError

    def patch(self, t: float = 0.0, **kw: Any) -> Any:
        """A matplotlib patch of the shape at time t (``kw``: the patch's properties)."""
        raise NotImplementedError

    def move_patch(self, patch: Any, t: float) -> None:
        """Move a ``patch()`` of this obstacle to time t."""
        raise NotImplementedError

    def translated(self, offset: np.ndarray) -> "Obstacle":
        """A static copy moved by ``offset``."""
        raise NotImplementedError

    def shape_dict(self) -> dict:
        """The shape's keys of the scenario format (without shape and motion)."""
        raise NotImplementedError

    @classmethod
    def from_dict(cls, d: dict) -> "Obstacle":
        """The obstacle from a scenario-format object; bad input raises ValueError "key: problem"."""
        raise NotImplementedError


#: the protocol of a kind: a subclass of ``Obstacle`` that implements the methods under "what a
#: kind supplies" (a base class rather than a ``typing.Protocol``: the motion and the derived
#: geometry come with it)
ObstacleKind = Obstacle


def support_outline(vertices: np.ndarray, grow: float, n: int) -> np.ndarray:
    """The boundary of conv(vertices) grown by ``grow``: the support point v*(d) + grow d in n
    directions d (rounded corners)."""
    angles = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return vertices[np.argmax(normals @ vertices.T, axis=1)] + grow * normals
