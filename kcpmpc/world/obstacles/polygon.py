"""The polygon kind: a convex polygon given by its vertices."""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Any, List, Optional, Sequence, Tuple

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ...core import check_array, check_points, check_vector
from .base import EPS, INERT_AT, STILL, Obstacle, read_keys, support_outline

__all__ = ["Polygon", "edge_features"]

#: edge features per edge: vertex x, y, edge x, y, |edge|^2, outward unit normal x, y, offset
FEATURES = 8


def edge_features(v: np.ndarray) -> np.ndarray:
    """Per-edge arrays (8, M) of a CCW polygon: vertex x, y, edge x, y, |edge|^2, outward normal
    x, y (unit) and the offset n'v, so that the polygon is {x: n_i'x <= offset_i for all i}."""
    return _features(v, np.roll(v, -1, axis=0) - v)


def _features(v: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``edge_features`` of vertices v (M, 2) and their edges e (M, 2) to the next vertex."""
    len2 = e[:, 0] ** 2 + e[:, 1] ** 2
    length = np.sqrt(len2)
    nx, ny = e[:, 1] / length, -e[:, 0] / length
    return np.array([v[:, 0], v[:, 1], e[:, 0], e[:, 1], len2, nx, ny, nx * v[:, 0] + ny * v[:, 1]])


def _parts(p, vx, vy, ex, ey, len2, nx, ny, off):
    """Edge offsets n'p - offset and vectors from the nearest point of each edge to p.

    ``p`` is (..., 2); the edge arrays are (..., M) and broadcast with p's leading axes, so one
    call handles K points against one polygon ((M,) arrays) or against a stack of polygons.
    """
    px, py = p[..., 0, None], p[..., 1, None]
    rx, ry = px - vx, py - vy
    s = np.clip((rx * ex + ry * ey) / len2, 0.0, 1.0)
    dx, dy = rx - s * ex, ry - s * ey
    return px * nx + py * ny - off, dx, dy, dx * dx + dy * dy


def _signed_distance(p, *features):
    """Exact signed distance to a convex polygon: distance to the nearest edge outside;
    inside, minus the distance to the boundary, which equals the largest edge offset."""
    side, _, _, d2 = _parts(p, *features)
    worst = side.max(axis=-1)
    return np.where(worst <= 0.0, worst, np.sqrt(d2.min(axis=-1)))


def _halfspaces(p, *features):
    """Polygon half-spaces (a (..., 2), c (...)): outside, a = (p - q)/||p - q|| with q the nearest
    point and c = -a'q; inside or on the boundary, the line of the closest edge (largest offset)."""
    side, dx, dy, d2 = _parts(p, *features)
    edge = np.arange(side.shape[-1])
    near = edge == np.argmin(d2, axis=-1)[..., None]  # one-hot masks: cheaper than fancy indexing
    dx, dy = (dx * near).sum(axis=-1), (dy * near).sum(axis=-1)
    dist = np.sqrt(dx * dx + dy * dy)
    outside = (side.max(axis=-1) > 0.0) & (dist > EPS)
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
    if np.any(lengths <= EPS * max(1.0, float(np.abs(v).max()))):
        i = int(np.argmax(lengths <= EPS * max(1.0, float(np.abs(v).max()))))
        raise ValueError(f"vertices: vertex {i} and the next one coincide")
    nxt = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
    dot = np.einsum("ij,ij->i", edges, nxt)
    tol = 1e-9 * lengths * np.roll(lengths, -1)
    cross = np.where(np.abs(cross) <= tol, 0.0, cross)
    area = 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    if abs(area) <= EPS * max(1.0, float(np.abs(v).max())) ** 2:
        raise ValueError("vertices: the polygon has zero area")
    orient = 1.0 if area > 0 else -1.0
    bad = (cross * orient < 0) | ((cross == 0) & (dot < 0))
    turning = float(np.sum(np.arctan2(cross, dot)))
    if np.any(bad) or abs(abs(turning) - 2.0 * math.pi) > 1e-6:
        where = f" (at vertex {(int(np.argmax(bad)) + 1) % len(v)})" if np.any(bad) else \
            " (the vertices wind around more than once)"
        raise ValueError(f"vertices: the polygon is not convex{where}")
    return v.copy() if orient > 0 else v[::-1].copy()


def _geometry(v: np.ndarray) -> Tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Vertices in order and what is derived from them: edge features, signed area, centroid."""
    x, y = v[:, 0], v[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = 0.5 * float(cross.sum())
    centroid = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * area)
    return v, edge_features(v), area, centroid


@lru_cache(maxsize=256)
def _repeat_last(counts: Tuple[int, ...], size: int) -> np.ndarray:
    """The columns (M, size) of polygons of ``counts`` edges, their edges side by side, that
    pad each to ``size`` edges by repeating its last one (``Polygon.stack``)."""
    c = np.array(counts)
    cols = (np.cumsum(c) - c)[:, None] + np.minimum(np.arange(size), c[:, None] - 1)
    cols.setflags(write=False)
    return cols


class Polygon(Obstacle):
    """A convex polygon: three or more ``vertices`` in order (either orientation; stored CCW).

    Collinear consecutive vertices are allowed; repeated vertices, zero area, reflex corners and
    self-intersecting (star) vertex orders are rejected. Its slot parameters are the edge
    features (``edge_features``, feature-major, (8, size)), a polygon with fewer edges repeating
    its last one; its slot size is its edge count.
    """

    shape = "polygon"
    min_slot_size = 3

    def __init__(self, vertices: ArrayLike, velocity: ArrayLike = STILL,
                 reverse_every: Optional[float] = None):
        self.vertices, self.features, self.area, self.centroid = _geometry(
            _convex_ccw(check_points("vertices", vertices, min_count=3)))
        super().__init__(velocity, reverse_every)

    @classmethod
    def from_hull(cls, vertices: np.ndarray) -> "Polygon":
        """A static polygon from the vertices (K, 2), K >= 3, of a convex ring in order (either
        orientation) that a convex-hull operation made (``from_hulls`` of one ring)."""
        v = check_array("vertices", vertices, ndim=2, width=2)
        if len(v) < 3:
            raise ValueError(f"vertices: needs at least 3 points, got {len(v)}")
        return cls.from_hulls(v, np.zeros(1, dtype=int))[0]

    @classmethod
    def from_hulls(cls, vertices: np.ndarray, starts: np.ndarray) -> List["Polygon"]:
        """Static polygons from convex rings stacked in ``vertices`` (V, 2), ring r the rows
        ``starts[r]`` up to the next start, each of three or more vertices in order (either
        orientation) made by a convex-hull operation: convex by construction, so only the array
        and each ring's size, area and orientation are checked (``__init__`` checks each vertex
        and the convexity), and the geometry of all the rings is computed at once."""
        v = check_array("vertices", vertices, ndim=2, width=2)
        starts = np.asarray(starts, dtype=int)
        ends = np.empty_like(starts)
        ends[:-1], ends[-1:] = starts[1:], len(v)
        counts = ends - starts
        if len(starts) == 0 or starts[0] != 0 or counts.min() < 3:
            raise ValueError(f"vertices: every ring needs at least 3 points, got {counts.min(initial=0)}")
        nxt = np.arange(1, len(v) + 1)
        nxt[ends - 1] = starts
        w = v[nxt]
        cross = v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]
        area = 0.5 * np.add.reduceat(cross, starts)
        if (area < 0).any():  # clockwise rings reversed in place
            ring = np.repeat(np.arange(len(starts)), counts)
            at = np.arange(len(v))
            v = v[np.where((area < 0)[ring], starts[ring] + ends[ring] - 1 - at, at)]
            w = v[nxt]
            cross = v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]
            area = np.abs(area)
        if not (area > EPS * max(1.0, float(abs(v).max())) ** 2).all():
            raise ValueError("vertices: the polygon has zero area")
        centroid = np.add.reduceat((v + w) * cross[:, None], starts) / (6.0 * area[:, None])
        features = _features(v, w - v)
        out = []
        for r, (a, b) in enumerate(zip(starts.tolist(), ends.tolist())):
            p = cls.__new__(cls)
            p.vertices, p.features, p.area, p.centroid = v[a:b], features[:, a:b], float(area[r]), centroid[r]
            Obstacle.__init__(p)
            out.append(p)
        return out

    @classmethod
    def from_rings(cls, vertices: np.ndarray) -> List["Polygon"]:
        """Static polygons from ``vertices`` (C, K, 2), K >= 3: C convex rings of K distinct
        consecutive vertices each, counter-clockwise (a construction that is convex by design, such as the k-DOPs of
        ``kcpmpc.perception.convex``): only finiteness and each ring's orientation and area are
        checked (``__init__`` checks each vertex and the convexity). The geometry of all the rings
        is computed at once, and each polygon's ``bounding`` circle (about its centroid) with it."""
        v = np.asarray(vertices, dtype=float)
        if v.ndim != 3 or v.shape[1] < 3 or v.shape[2] != 2:
            raise ValueError(f"vertices: must have shape (rings, 3 or more, 2), got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError("vertices: must be finite (it contains NaN or infinite values)")
        C, K = v.shape[:2]
        e = np.concatenate([v[:, 1:], v[:, :1]], axis=1) - v
        cross = v[..., 0] * e[..., 1] - e[..., 0] * v[..., 1]  # v_i x v_i+1 = v_i x e_i
        area = 0.5 * np.add.reduce(cross, axis=1)
        if len(v) and not (area > EPS * max(1.0, float(abs(v).max())) ** 2).all():
            raise ValueError("vertices: every ring must be counter-clockwise with a nonzero area")
        centroid = np.add.reduce((2.0 * v + e) * cross[..., None], axis=1) / (6.0 * area[:, None])
        d = v - centroid[:, None]
        radius = np.sqrt(np.maximum.reduce(np.add.reduce(d * d, axis=2), axis=1)).tolist()
        features = _features(v.reshape(-1, 2), e.reshape(-1, 2)).reshape(FEATURES, C, K).transpose(1, 0, 2).copy()
        out = []
        for r, (a, rad) in enumerate(zip(area.tolist(), radius)):
            p = cls.__new__(cls)
            p.vertices, p.features, p.area, p.centroid = v[r], features[r], a, centroid[r]
            p.__dict__["bounding"] = (p.centroid, rad)
            p.__dict__["params"] = p.features.reshape(-1)   # ``pack(slot_size)``: a view of the features
            Obstacle.__init__(p)
            out.append(p)
        return out

    @property
    def reference_point(self) -> np.ndarray:
        return self.centroid

    @property
    def slot_size(self) -> int:
        return len(self.vertices)

    @classmethod
    def param_count(cls, size: int) -> int:
        return FEATURES * size

    def pack(self, size: int) -> np.ndarray:
        extra = size - self.features.shape[1]
        if extra == 0:   # its own slot size (``params``): the features as they are, copied
            return self.features.flatten()
        return np.pad(self.features, ((0, 0), (0, extra)), mode="edge").ravel()

    @classmethod
    def stack(cls, members: Sequence[Any], size: int) -> np.ndarray:
        """``pack(size)`` of every member in one gather: each polygon's last edge repeated."""
        features = [o.features for o in members]
        if not features:
            return np.zeros((0, cls.param_count(size)))
        counts = tuple(f.shape[1] for f in features)
        if counts.count(size) == len(counts):  # nothing to repeat (a perceived scene's K-DOPs)
            return np.concatenate(features).reshape(len(features), -1)   # (8 M, size) rows by member
        cols = _repeat_last(counts, size)
        return np.concatenate(features, axis=1)[:, cols].transpose(1, 0, 2).reshape(len(features), -1)

    @classmethod
    def inert(cls, size: int) -> Tuple[np.ndarray, np.ndarray]:
        tri = edge_features(INERT_AT + np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
        return np.pad(tri, ((0, 0), (0, size - 3)), mode="edge").ravel(), np.zeros(2)

    @staticmethod
    def _unpacked(params: np.ndarray, size: int) -> np.ndarray:
        """(M, 8 size) parameters as the features (8, M, size)."""
        return np.moveaxis(params.reshape(len(params), FEATURES, size), 1, 0)

    @classmethod
    def stacked_distance(cls, p: np.ndarray, params: np.ndarray, size: int) -> np.ndarray:
        return _signed_distance(p, *cls._unpacked(params, size))

    @classmethod
    def casadi_distance(cls, p: Any, params: Any, size: int) -> Any:
        """The nearest edge's distance outside, the largest edge offset inside (the numpy
        definition ``stacked_distance``)."""
        f = ca.reshape(params, size, FEATURES).T
        vx, vy, ex, ey, len2, nx, ny, off = (f[i, :] for i in range(FEATURES))
        rx, ry = p[0] - vx, p[1] - vy
        s = ca.fmin(ca.fmax((rx * ex + ry * ey) / len2, 0), 1)
        dx, dy = rx - s * ex, ry - s * ey
        face = ca.mmax(p[0] * nx + p[1] * ny - off)
        return ca.if_else(face > 0, ca.sqrt(ca.mmin(dx * dx + dy * dy) + 1e-16), face)

    def static_halfspaces(self, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        a, c = _halfspaces(p, *self.features)
        return a[:, None, :], c[:, None]

    def bounding_circle(self) -> Tuple[np.ndarray, float]:
        d = self.vertices - self.centroid
        return self.centroid, float(np.sqrt(np.max(np.sum(d * d, axis=1))))

    def lower_bound_lines(self) -> Tuple[np.ndarray, np.ndarray]:
        """The edge lines n_i'x - offset_i: a convex polygon's signed distance is at least each."""
        nx, ny, off = self.features[5:]
        return np.stack([nx, ny], axis=1), -off

    def outline(self, t: float, grow: float = 0.0, n: int = 96) -> List[np.ndarray]:
        verts = self.vertices + self.displacement(t)
        return [support_outline(verts, grow, n) if grow > 0 else verts]

    def patch(self, t: float = 0.0, **kw: Any) -> Any:
        from matplotlib import patches
        return patches.Polygon(self.vertices + self.displacement(t), closed=True, **kw)

    def move_patch(self, patch: Any, t: float) -> None:
        patch.set_xy(self.vertices + self.displacement(t))

    def translated(self, offset: np.ndarray) -> "Polygon":
        """A static copy moved by ``offset``: the vertices, centroid and edge offsets moved, the
        edges, normals and area as they are (no checks: a moved convex polygon is one)."""
        d = check_vector("offset", offset, 2)
        out = Polygon.__new__(Polygon)
        out.vertices, out.area, out.centroid = self.vertices + d, self.area, self.centroid + d
        out.features = self.features.copy()
        out.features[:2] += d[:, None]
        out.features[7] += d @ self.features[5:7]
        Obstacle.__init__(out)
        return out

    def shape_dict(self) -> dict:
        return {"vertices": self.vertices.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Polygon":
        motion = read_keys(d, cls.shape, {"vertices"}, set())
        return cls(d["vertices"], **motion)
