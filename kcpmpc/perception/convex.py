"""A scan's clusters as convex obstacles of ``kcpmpc.world``'s kinds, each inflated by the
sensor's noise.

Every cluster of ``segmentation.segment`` becomes:

* a **wall** (``kcpmpc.world.obstacles.Wall``) when it spans more than ``object_size``: its
  returns in beam order simplified to a polyline (Douglas-Peucker, shapely's ``simplify``, at
  ``wall_tolerance + inflation``, above the noise: split-and-merge line extraction) of at most
  ``max_segments`` segments per wall (a longer run is cut into several walls), with half
  thickness ``2 inflation + wall_tolerance``, so every return grown by the inflation lies inside
  the capsules;
* otherwise an **object**: the convex hull of its returns and of the same returns pushed
  ``depth`` further along their beams (the unseen back of what the beams hit: occlusion is
  honest, the shadow is not assumed free up to the object's assumed depth), grown by
  ``inflation + tolerance`` (a mitred buffer: convex, containing the hull's Minkowski sum with
  the disc) and simplified at ``tolerance`` (Douglas-Peucker keeps a subset of the convex
  vertices, each removed vertex within ``tolerance`` of the new edge, so the result is convex and
  still contains the hull grown by ``inflation``), as a ``Polygon`` of at most ``max_vertices``
  vertices (else its minimum rotated rectangle, shapely's ``oriented_envelope``), or a
  ``Circle`` (shapely's minimum bounding circle) when that circle's radius is below
  ``circle_below``.

``inflation`` is ``sigmas`` standard deviations of the scan's range noise (``noise_std``). All
the geometry is shapely 2's vectorised operations over the scan's clusters at once.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

import numpy as np
import shapely

from ..core import LaserScan, bounded, check_fields
from ..world import Circle, Obstacle, Polygon, Slots, Wall
from .segmentation import Breakpoints, Segments, segment

__all__ = ["ShapeSettings", "Perceived", "scan_obstacles"]


@dataclass(frozen=True)
class ShapeSettings:
    """How clusters become obstacles (see the module), and the MPC's slots for them (``slots``:
    ``polygon_slots``, ``wall_slots``). Lengths in metres: ``object_size`` (a
    cluster spanning more is a wall), ``depth`` (an object's assumed depth behind what is seen),
    ``tolerance`` / ``wall_tolerance`` (outline simplification), ``circle_below`` (0: never a
    circle); counts ``max_vertices`` (the MPC's polygon slot size), ``max_segments`` (its wall
    slot size); ``sigmas`` the range noise standard deviations of the inflation;
    ``segmentation`` the breakpoint detector's."""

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


def _objects(points: np.ndarray, labels: np.ndarray, counts: np.ndarray, sensor: np.ndarray, grow: float,
             s: ShapeSettings) -> List[Obstacle]:
    """The objects of the returns ``points`` (k, 2) with sorted cluster ``labels`` 0 .. C-1 and
    ``counts`` (C,) (see the module): each step one shapely call for all the clusters."""
    ray = points - sensor
    back = points + ray * (s.depth / np.maximum(np.sqrt(ray[:, 0] ** 2 + ray[:, 1] ** 2), 1e-12))[:, None]
    # one linestring per cluster through its returns then their backs (two or more points each):
    # its hull is the hull of the cluster's returns and backs
    first = counts.cumsum() - counts
    front_at = np.arange(len(points)) + first[labels]
    coords = np.empty((2 * len(points), 2))
    coords[front_at] = points
    coords[front_at + counts[labels]] = back
    lines = shapely.linestrings(coords, indices=np.arange(len(counts)).repeat(2 * counts))
    grown = shapely.simplify(shapely.buffer(shapely.convex_hull(lines), grow + s.tolerance, cap_style="square",
                                            join_style="mitre", mitre_limit=10.0), s.tolerance)
    ring, index = shapely.get_coordinates(grown, return_index=True)  # exteriors (no holes), closed
    sizes = np.bincount(index) - 1
    if sizes.max() > s.max_vertices:
        many = sizes > s.max_vertices
        grown[many] = shapely.oriented_envelope(grown[many])
        ring, index = shapely.get_coordinates(grown, return_index=True)
        sizes = np.bincount(index) - 1
    keep = index[1:] == index[:-1]  # each ring without its closing vertex (the last one's cut below)
    out: List[Obstacle] = list(Polygon.from_hulls(ring[:-1][keep], sizes.cumsum() - sizes))
    if s.circle_below > 0:
        radius = shapely.minimum_bounding_radius(grown)
        for i in np.flatnonzero(radius < s.circle_below):
            centre = shapely.get_coordinates(shapely.centroid(shapely.minimum_bounding_circle(grown[i])))[0]
            out[i] = Circle(centre, float(radius[i]))
    return out


def _walls(points: np.ndarray, labels: np.ndarray, grow: float, s: ShapeSettings) -> List[Wall]:
    """The walls of the returns ``points`` (k, 2) with sorted cluster ``labels`` 0 .. W-1."""
    tol = s.wall_tolerance + grow
    lines = shapely.simplify(shapely.linestrings(points, indices=labels), tol, preserve_topology=False)
    coords, index = shapely.get_coordinates(lines, return_index=True)
    step = coords[1:] - coords[:-1]
    keep = (index[1:] != index[:-1]) | (step[:, 0] != 0) | (step[:, 1] != 0)  # repeated vertices out
    coords, index = np.concatenate([coords[:1], coords[1:][keep]]), np.concatenate([index[:1], index[1:][keep]])
    ends = np.bincount(index).cumsum().tolist()
    walls, a = [], 0
    for b in ends:  # each polyline cut into walls of max_segments segments
        for c in range(a, max(b - 1, a + 1), s.max_segments):
            if min(c + s.max_segments + 1, b) - c >= 2:
                walls.append(Wall(coords[c:min(c + s.max_segments + 1, b)], 2.0 * (grow + tol)))
        a = b
    return walls


def scan_obstacles(scan: LaserScan, settings: ShapeSettings = ShapeSettings()) -> Perceived:
    """``scan``'s clusters as convex obstacles (see the module), static (velocity zero)."""
    seg = segment(scan, settings.segmentation)
    grow = settings.inflation(scan)
    if seg.count == 0:
        return Perceived([], [], seg, np.zeros(0, dtype=int))
    labels = seg.labels  # labels run in order: 0, 0, 1, ...
    counts = np.bincount(labels)
    first = counts.cumsum() - counts
    span = np.maximum.reduceat(seg.points, first) - np.minimum.reduceat(seg.points, first)
    is_wall = span[:, 0] ** 2 + span[:, 1] ** 2 > settings.object_size ** 2
    objects: List[Obstacle] = []
    walls: List[Wall] = []
    if not is_wall.any():
        return Perceived(_objects(seg.points, labels, counts, scan.pose[:2], grow, settings), walls, seg,
                         np.arange(seg.count))
    object_labels = (~is_wall).nonzero()[0]
    on_wall = is_wall[labels]
    if len(object_labels):
        keep = ~on_wall
        objects = _objects(seg.points[keep], (~is_wall).cumsum()[labels[keep]] - 1, counts[object_labels],
                           scan.pose[:2], grow, settings)
    walls = _walls(seg.points[on_wall], is_wall.cumsum()[labels[on_wall]] - 1, grow, settings)
    return Perceived(objects, walls, seg, object_labels)
