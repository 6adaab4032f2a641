"""The wall kind: a line segment or polyline with a thickness (IR-SIM's ``linestring``).

A wall with vertices v_0 .. v_S and thickness t is the union of S capsules, each segment
[v_i, v_i+1] inflated by h = t/2. A capsule's signed distance is exact and 1-Lipschitz,

    sd_i(p) = ||p - q_i(p)|| - h,   q_i(p) = v_i + clip((p - v_i)'e_i / ||e_i||^2, 0, 1) e_i,

convex (a distance to a convex set minus a constant), and its half-space is the tangent at the
nearest point: a = (p - q_i)/||p - q_i||, a'x - a'q_i - h (the capsule lies in {a'x <= a'q_i + h}
by the projection's obtuse angle). The wall's signed distance is the smallest capsule's:
exact outside (the distance to the union is the smallest distance to a piece), 1-Lipschitz (a
minimum of 1-Lipschitz functions), negative exactly inside; inside, at a joint where capsules
overlap, it is the deepest capsule's depth, which can be less than the union's. It is
not convex, so the MPC gets one row per capsule (``casadi_distance`` is a column of S), each
linearised on its own: together they keep every capsule, hence the wall, at the margin. A
thickness of 0 is the polyline itself (IR-SIM's collision geometry).
"""
from __future__ import annotations

from functools import lru_cache
from typing import Any, List, Optional, Sequence, Tuple

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ...core import check_number, check_points
from .base import EPS, INERT_AT, STILL, Obstacle, read_keys, support_outline

__all__ = ["Wall"]

#: per segment: start x, y, edge x, y, |edge|^2
FEATURES = 5


#: the features (5, 1) of ``Wall._padding``'s segment
_PAD = np.array([[INERT_AT], [INERT_AT], [1.0], [0.0], [1.0]])


@lru_cache(maxsize=256)
def _padded_columns(counts: Tuple[int, ...], size: int) -> np.ndarray:
    """The columns (M, size) of walls of ``counts`` segments, their segments side by side and
    one padding segment after them all, that fill each wall's room beyond its segments with
    the padding (``Wall.stack``)."""
    c = np.array(counts)
    j = np.arange(size)
    cols = np.where(j < c[:, None], (np.cumsum(c) - c)[:, None] + j, c.sum())
    cols.setflags(write=False)
    return cols


class Wall(Obstacle):
    """A polyline through two or more ``vertices`` with a ``thickness`` >= 0 (metres; 0: a line).

    Its slot parameters are the half thickness and the segments' features (feature-major,
    (5, size)), a wall with fewer segments padded with degenerate ones ``INERT_AT`` out; its slot
    size is its segment count.
    """

    shape = "wall"
    min_slot_size = 1

    def __init__(self, vertices: ArrayLike, thickness: float = 0.0, velocity: ArrayLike = STILL,
                 reverse_every: Optional[float] = None):
        v = check_points("vertices", vertices, min_count=2)
        e = v[1:] - v[:-1]
        len2 = e[:, 0] ** 2 + e[:, 1] ** 2
        small = len2 <= (EPS * max(1.0, float(abs(v).max()))) ** 2
        if small.any():
            raise ValueError(f"vertices: vertex {int(small.argmax())} and the next one coincide")
        self.vertices = v
        self.mean = v.mean(axis=0)
        self.thickness = check_number("thickness", thickness, at_least=0)
        self.features = np.array([v[:-1, 0], v[:-1, 1], e[:, 0], e[:, 1], len2])
        super().__init__(velocity, reverse_every)

    @classmethod
    def from_polylines(cls, vertices: np.ndarray, pieces: Sequence[Tuple[int, int]],
                       thickness: float) -> List["Wall"]:
        """Static walls of one ``thickness`` from the rows ``a:b`` (b - a >= 2) of ``vertices``
        (V, 2) for each ``(a, b)`` of ``pieces`` (which may share rows): the array, the
        thickness and each piece's segments are checked as ``__init__`` checks them, and the
        segments' features of all the pieces are computed at once."""
        v = check_points("vertices", vertices, min_count=2)
        h = check_number("thickness", thickness, at_least=0)
        e = v[1:] - v[:-1]
        len2 = np.add.reduce(e * e, axis=1)
        tiny = (EPS * max(1.0, float(abs(v).max()))) ** 2
        small = (len2 <= tiny).tolist() if len2.min() <= tiny else None
        features = np.array([v[:-1, 0], v[:-1, 1], e[:, 0], e[:, 1], len2])
        out = []
        for a, b in pieces:
            if b - a < 2 or a < 0 or b > len(v):
                raise ValueError(f"pieces: rows {a}:{b} of {len(v)} vertices are not a polyline")
            if small is not None and any(small[a:b - 1]):
                raise ValueError(f"vertices: vertex {a + small[a:b - 1].index(True)} and the next one coincide")
            w = cls.__new__(cls)
            w.vertices, w.features, w.thickness = v[a:b], features[:, a:b - 1], h
            w.mean = w.vertices.sum(axis=0) / (b - a)
            Obstacle.__init__(w)
            out.append(w)
        return out

    @property
    def reference_point(self) -> np.ndarray:
        return self.mean

    @property
    def slot_size(self) -> int:
        return len(self.vertices) - 1

    @classmethod
    def param_count(cls, size: int) -> int:
        return 1 + FEATURES * size

    @staticmethod
    def _padding(count: int) -> np.ndarray:
        """``count`` degenerate unit segments INERT_AT out (features (5, count))."""
        return np.tile(_PAD, (1, count))

    def pack(self, size: int) -> np.ndarray:
        f = np.hstack([self.features, self._padding(size - self.features.shape[1])])
        return np.concatenate([[0.5 * self.thickness], f.ravel()])

    @classmethod
    def stack(cls, members: Sequence[Any], size: int) -> np.ndarray:
        """``pack(size)`` of every member in one gather: the room beyond a wall's segments
        filled with ``_padding``'s segment."""
        features = [o.features for o in members]
        if not features:
            return np.zeros((0, cls.param_count(size)))
        out = np.empty((len(features), cls.param_count(size)))
        out[:, 0] = [o.thickness for o in members]
        out[:, 0] *= 0.5
        cols = _padded_columns(tuple(f.shape[1] for f in features), size)
        f = np.concatenate(features + [_PAD], axis=1)[:, cols]   # (5, M, size)
        out[:, 1:] = f.transpose(1, 0, 2).reshape(len(features), -1)
        return out

    @classmethod
    def inert(cls, size: int) -> Tuple[np.ndarray, np.ndarray]:
        return np.concatenate([[0.0], cls._padding(size).ravel()]), np.zeros(2)

    @staticmethod
    def _nearest(p: np.ndarray, ax, ay, ex, ey, len2) -> Tuple[np.ndarray, np.ndarray]:
        """Vectors (dx, dy) from each segment's nearest point to p: p (..., 2), segments (..., S)."""
        rx, ry = p[..., 0, None] - ax, p[..., 1, None] - ay
        s = np.clip((rx * ex + ry * ey) / len2, 0.0, 1.0)
        return rx - s * ex, ry - s * ey

    @classmethod
    def stacked_distance(cls, p: np.ndarray, params: np.ndarray, size: int) -> np.ndarray:
        f = np.moveaxis(params[:, 1:].reshape(len(params), FEATURES, size), 1, 0)  # (5, M, S)
        dx, dy = cls._nearest(p, *f)
        return np.sqrt((dx * dx + dy * dy).min(axis=-1)) - params[:, 0]

    @classmethod
    def casadi_distance(cls, p: Any, params: Any, size: int) -> Any:
        """The capsules' distances, one row each (the square root smoothed by 1e-16 m^2)."""
        f = ca.reshape(params[1:], size, FEATURES)
        ax, ay, ex, ey, len2 = (f[:, i] for i in range(FEATURES))
        rx, ry = p[0] - ax, p[1] - ay
        s = ca.fmin(ca.fmax((rx * ex + ry * ey) / len2, 0), 1)
        dx, dy = rx - s * ex, ry - s * ey
        return ca.sqrt(dx * dx + dy * dy + 1e-16) - params[0]

    def static_halfspaces(self, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Per capsule: the tangent at the nearest point, a = (p - q)/||p - q||, c = -a'q - h;
        on the segment itself its normal."""
        ax, ay, ex, ey, len2 = self.features
        dx, dy = self._nearest(p, *self.features)                      # (K, S)
        dist = np.sqrt(dx * dx + dy * dy)
        on = dist <= EPS
        length = np.sqrt(len2)
        ux = np.where(on, ey / length, dx / np.where(on, 1.0, dist))
        uy = np.where(on, -ex / length, dy / np.where(on, 1.0, dist))
        qx, qy = p[:, 0, None] - dx, p[:, 1, None] - dy
        return np.stack([ux, uy], axis=-1), -(ux * qx + uy * qy) - 0.5 * self.thickness

    def bounding_circle(self) -> Tuple[np.ndarray, float]:
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        centre = 0.5 * (lo + hi)
        d = self.vertices - centre
        return centre, float(np.sqrt(np.max(np.sum(d * d, axis=1)))) + 0.5 * self.thickness

    def outline(self, t: float, grow: float = 0.0, n: int = 96) -> List[np.ndarray]:
        """One ring per capsule: the support outline of its segment grown by h + grow."""
        v = self.vertices + self.displacement(t)
        return [support_outline(v[i:i + 2], 0.5 * self.thickness + grow, n) for i in range(len(v) - 1)]

    def patch(self, t: float = 0.0, **kw: Any) -> Any:
        """The capsules as one compound path (a line of zero thickness drawn by its edge)."""
        from matplotlib import patches
        from matplotlib.path import Path
        rings = self.outline(t, 0.0, 32)
        return patches.PathPatch(Path.make_compound_path(
            *[Path(np.vstack([r, r[:1]]), closed=True) for r in rings]), **kw)

    def move_patch(self, patch: Any, t: float) -> None:
        rings = self.outline(t, 0.0, 32)
        patch.get_path().vertices[:] = np.vstack([np.vstack([r, r[:1]]) for r in rings])

    def translated(self, offset: np.ndarray) -> "Wall":
        return Wall(self.vertices + offset, self.thickness)

    def shape_dict(self) -> dict:
        return {"vertices": self.vertices.tolist(), "thickness": self.thickness}

    @classmethod
    def from_dict(cls, d: dict) -> "Wall":
        motion = read_keys(d, cls.shape, {"vertices"}, {"thickness"})
        return cls(d["vertices"], d.get("thickness", 0.0), **motion)
