"""A scan's clusters as convex obstacles of ``kcpmpc.world``'s kinds, each inflated by the
sensor's noise.

Every cluster of ``segmentation.segment`` becomes:

* a **wall** (``kcpmpc.world.obstacles.Wall``) when it spans more than ``object_size``: its
  returns in beam order simplified to a polyline (Douglas-Peucker, shapely's ``simplify``, at
  ``wall_tolerance + inflation``, above the noise: split-and-merge line extraction) of at most
  ``max_segments`` segments per wall (a longer run is cut into several walls), with half
  thickness ``2 inflation + wall_tolerance``, so every return grown by the inflation lies inside
  the capsules;
* otherwise an **object**: a K-DOP (a discrete orientation polytope: the intersection of K
  half-planes n_j'x <= h_j with fixed directions; Klosowski et al., "Efficient collision
  detection using bounding volume hierarchies of k-DOPs", IEEE TVCG 4(1), 1998) of its returns
  and of the same returns pushed ``depth`` further along their beams (the unseen back of what the
  beams hit: occlusion is honest, the shadow is not assumed free up to the object's assumed
  depth; with a map of the scans, each return's depth ends where the map's free cells begin,
  ``kcpmpc.perception.ScanMap.depths``), with K = ``max_vertices`` directions n_j = (cos phi_j, sin phi_j), phi_j =
  2 pi (j + r / R) / K, and h_j each direction's support max_i n_j'p_i plus ``inflation +
  tolerance``. The support function of a Minkowski sum is the sum of the support functions, so
  the K-DOP contains the points' convex hull grown by the inflation (the disc of that radius);
  with ``tolerance`` > 0 every edge is at least 2 tolerance tan(pi / K) long. Of the R =
  ``ROTATIONS`` rotations r the one of least area is taken (``_objects``). Its vertices,
  consecutive faces' intersections, are a fixed linear map of the supports. A ``Circle``
  replaces it (shapely's minimum bounding circle) when that circle's radius is below
  ``circle_below``.

``inflation`` is ``sigmas`` standard deviations of the scan's range noise (``noise_std``). The
objects are computed by numpy over all the scan's clusters at once (a fixed number of array
operations per scan, whatever its clusters); the walls by shapely 2's vectorised operations.
shapely's hull, mitred buffer and simplification are not used for the objects: they cost one
GEOS pass per cluster and operation, several times the K-DOP's array operations, and the
simplified buffered hull has to fall back to its minimum rotated rectangle whenever it keeps
more vertices than the MPC's slot holds, which makes it the looser outline.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, List, Optional, Tuple

import numpy as np
import shapely

from ..core import LaserScan, bounded, check_fields
from ..world import Circle, Obstacle, Polygon, Slots, Wall
from .segmentation import Breakpoints, Segments, segment

__all__ = ["ShapeSettings", "Perceived", "scan_obstacles"]

#: each return's depth behind it from the returns (k, 2), the sensor (2,) and the assumed depth
Depths = Callable[[np.ndarray, np.ndarray, float], np.ndarray]

#: the rotations of an object's K-DOP tried (its least-area one is taken): R, evenly over 2 pi / K
ROTATIONS = 12


@dataclass(frozen=True)
class ShapeSettings:
    """How clusters become obstacles (see the module), and the MPC's slots for them (``slots``:
    ``polygon_slots``, ``wall_slots``). Lengths in metres: ``object_size`` (a
    cluster spanning more is a wall), ``depth`` (an object's assumed depth behind what is seen),
    ``tolerance`` (added to an object's inflation) / ``wall_tolerance`` (the wall polylines'
    simplification), ``circle_below`` (0: never a circle); counts ``max_vertices`` (an object's
    K: the vertices of its K-DOP, the MPC's polygon slot size), ``max_segments`` (its wall slot
    size); ``sigmas`` the range noise standard deviations of the inflation; ``segmentation`` the
    breakpoint detector's."""

    object_size: float = bounded(1.0, greater_than=0.0)
    depth: float = bounded(0.2, at_least=0.0)
    tolerance: float = bounded(0.01, greater_than=0.0)
    wall_tolerance: float = bounded(0.03, greater_than=0.0)
    circle_below: float = bounded(0.0, at_least=0.0)
    max_vertices: int = bounded(6, integer=True, at_least=4)
    max_segments: int = bounded(3, integer=True, at_least=1)
    sigmas: float = bounded(3.0, at_least=0.0)
    segmentation: Breakpoints = field(default_factory=Breakpoints)
    polygon_slots: int = bounded(6, integer=True, at_least=1)
    wall_slots: int = bounded(3, integer=True, at_least=1)

    def __post_init__(self):
        check_fields("perception", self)
        if not isinstance(self.segmentation, Breakpoints):
            raise ValueError(f"perception.segmentation: must be a Breakpoints, got {self.segmentation!r}")

    @property
    def slots(self) -> Slots:
        """The MPC's slots for what these settings perceive (``MPCSettings.min_slots``): the
        nearest ``polygon_slots`` polygons of ``max_vertices`` and ``wall_slots`` walls of
        ``max_segments`` (and circles of ``polygon_slots`` when ``circle_below`` makes any)."""
        out = {"polygon": (self.polygon_slots, self.max_vertices), "wall": (self.wall_slots, self.max_segments)}
        return {**out, "circle": (self.polygon_slots, 0)} if self.circle_below > 0 else out

    def inflation(self, scan: LaserScan) -> float:
        """The grow of every outline: ``sigmas`` times the scan's range noise [m]."""
        return self.sigmas * scan.noise_std


@dataclass(frozen=True)
class Perceived:
    """One scan's obstacles: ``objects`` (polygons and circles, what the tracker follows) and
    ``walls``, with the segmentation they came from and each object's cluster label."""

    objects: List[Obstacle]
    walls: List[Wall]
    segments: Segments
    object_labels: np.ndarray

    @property
    def obstacles(self) -> List[Obstacle]:
        return [*self.objects, *self.walls]


@lru_cache(maxsize=None)
def _kdop(K: int, R: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The directions D (2, R K) of K-DOPs in R rotations, phi_rj = 2 pi (j + r / R) / K, and
    the maps (R, K, K) of supports h (K,) to the x and y of the vertices, vertex j the meeting of
    faces j and j + 1: x_j = (h_j sin phi_j+1 - h_j+1 sin phi_j) / sin(2 pi / K),
    y_j = (h_j+1 cos phi_j - h_j cos phi_j+1) / sin(2 pi / K)."""
    phi = 2.0 * np.pi * (np.arange(K)[None, :] + np.arange(R)[:, None] / R) / K
    c, s = np.cos(phi), np.sin(phi)
    j, n = np.arange(K), (np.arange(K) + 1) % K
    X, Y = np.zeros((R, K, K)), np.zeros((R, K, K))  # vertex = h @ X[r], h @ Y[r]
    X[:, j, j], X[:, n, j] = s[:, n], -s[:, j]
    Y[:, j, j], Y[:, n, j] = -c[:, n], c[:, j]
    sa = np.sin(2.0 * np.pi / K)
    return np.array([c.ravel(), s.ravel()]), X / sa, Y / sa


def _objects(points: np.ndarray, ranges: np.ndarray, first: np.ndarray, sensor: np.ndarray, grow: float,
             s: ShapeSettings, depths: Optional[Depths] = None) -> np.ndarray:
    """The K-DOPs (C, K, 2) of the clusters of returns ``points`` (k, 2) at ``ranges`` (k,)
    starting at rows ``first`` (C,) (see the module): numpy over all the clusters at once. Of
    the R rotations the one of least area is taken: with every face touching the grown set, face
    j's length is (h_j-1 + h_j+1 - 2 h_j cos a) / sin a (a = 2 pi / K), so the area, half the sum
    of h_j times it, is (sum_j h_j h_j+1 - cos a sum_j h_j^2) / sin a."""
    K, R = s.max_vertices, ROTATIONS
    D, X, Y = _kdop(K, R)
    # the returns and their backs, interleaved: cluster c's rows from 2 first[c]
    P = np.empty((len(points), 2, 2))
    P[:, 0] = points
    depth = s.depth if depths is None else depths(points, sensor, s.depth)
    np.multiply(points - sensor, (depth / np.maximum(ranges, 1e-12))[:, None], out=P[:, 1])  # a range 0: no back
    P[:, 1] += points
    h = (np.maximum.reduceat(P.reshape(-1, 2) @ D, 2 * first) + (grow + s.tolerance)).reshape(len(first), R, K)
    best = (np.add.reduce(h * np.concatenate([h[..., 1:], h[..., :1]], axis=2), axis=2)
            - math.cos(2.0 * math.pi / K) * np.add.reduce(h * h, axis=2)).argmin(axis=1)
    at = np.arange(len(first))
    hb = h[at, best][:, None]  # (C, 1, K)
    return np.concatenate([hb @ X[best], hb @ Y[best]], axis=1).transpose(0, 2, 1)


def _circles(out: List[Obstacle], rings: np.ndarray, s: ShapeSettings) -> None:
    """Each object of ``out`` (the polygons of ``rings``) whose minimum bounding circle
    (shapely's) has a radius below ``circle_below`` replaced by that circle."""
    grown = shapely.polygons(rings)
    radius = shapely.minimum_bounding_radius(grown)
    for i in np.flatnonzero(radius < s.circle_below):
        centre = shapely.get_coordinates(shapely.centroid(shapely.minimum_bounding_circle(grown[i])))[0]
        out[i] = Circle(centre, float(radius[i]))


def _walls(points: np.ndarray, spans: List[Tuple[int, int]], grow: float, s: ShapeSettings) -> List[Wall]:
    """The walls of the clusters of returns ``points[a:b]`` (k, 2) for each ``(a, b)`` of ``spans``."""
    tol = s.wall_tolerance + grow
    lines = shapely.simplify([shapely.linestrings(points[a:b]) for a, b in spans], tol, preserve_topology=False)
    # a subset of distinct returns in beam order: no vertex repeated
    coords, index = shapely.get_coordinates(lines, return_index=True)
    pieces, a, m = [], 0, s.max_segments
    for b in np.bincount(index).cumsum().tolist():  # each polyline cut into walls of max_segments segments
        pieces += [(c, min(c + m + 1, b)) for c in range(a, max(b - 1, a + 1), m) if min(c + m + 1, b) - c >= 2]
        a = b
    return Wall.from_polylines(coords, pieces, 2.0 * (grow + tol))


def scan_obstacles(scan: LaserScan, settings: ShapeSettings = ShapeSettings(),
                   depths: Optional[Depths] = None) -> Perceived:
    """``scan``'s clusters as convex obstacles (see the module), static (velocity zero);
    ``depths(points, sensor, depth)``, when given, is each object return's depth behind it (at
    most ``depth``, ``settings.depth``) instead of ``depth`` for all (``ScanMap.depths``: bounded
    by the cells a map holds free)."""
    seg = segment(scan, settings.segmentation)
    if seg.count == 0:
        return Perceived([], [], seg, np.zeros(0, dtype=int))
    grow = settings.inflation(scan)
    labels = seg.labels  # labels run in order: 0, 0, 1, ...
    counts = np.bincount(labels)
    first = counts.cumsum() - counts
    span = np.maximum.reduceat(seg.points, first) - np.minimum.reduceat(seg.points, first)
    is_wall = np.add.reduce(span * span, axis=1) > settings.object_size ** 2
    walls: List[Wall] = []
    if is_wall.any():
        ends = first + counts
        walls = _walls(seg.points, list(zip(first[is_wall].tolist(), ends[is_wall].tolist())), grow, settings)
        object_labels = (~is_wall).nonzero()[0]
    else:
        object_labels = np.arange(seg.count)
    objects: List[Obstacle] = []
    if len(object_labels) == seg.count:
        rings = _objects(seg.points, seg.ranges, first, scan.pose[:2], grow, settings, depths)
    elif len(object_labels):
        on = ~is_wall[labels]
        n = counts[object_labels]
        rings = _objects(seg.points[on], seg.ranges[on], n.cumsum() - n, scan.pose[:2], grow, settings, depths)
    if len(object_labels):
        objects = list(Polygon.from_rings(rings))
        if settings.circle_below > 0:
            _circles(objects, rings, settings)
    return Perceived(objects, walls, seg, object_labels)
