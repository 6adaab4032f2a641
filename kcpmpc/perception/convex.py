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
from typing import List, Tuple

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


def _rings(geoms: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The polygons' exterior rings without their closing vertices, stacked (V, 2), and each
    ring's first row."""
    coords, index = shapely.get_coordinates(shapely.get_exterior_ring(geoms), return_index=True)
    last = np.append(index[1:] != index[:-1], True)  # each ring's closing vertex
    keep = ~last
    return coords[keep], np.flatnonzero(np.diff(index[keep], prepend=-1))


def _objects(points: np.ndarray, labels: np.ndarray, sensor: np.ndarray, grow: float,
             s: ShapeSettings) -> List[Obstacle]:
    ray = points - sensor
    back = points + s.depth * ray / np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-12)[:, None]
    both = np.concatenate([labels, labels])
    order = np.argsort(both, kind="stable")
    hulls = shapely.convex_hull(shapely.multipoints(np.vstack([points, back])[order], indices=both[order]))
    grown = shapely.simplify(shapely.buffer(hulls, grow + s.tolerance, cap_style="square",
                                            join_style="mitre", mitre_limit=10.0), s.tolerance)
    many = shapely.get_num_coordinates(grown) - 1 > s.max_vertices
    if many.any():
        grown[many] = shapely.oriented_envelope(grown[many])
    grown = shapely.orient_polygons(grown)  # counter-clockwise exteriors
    out: List[Obstacle] = list(Polygon.from_hulls(*_rings(grown)))
    if s.circle_below > 0:
        radius = shapely.minimum_bounding_radius(grown)
        for i in np.flatnonzero(radius < s.circle_below):
            centre = shapely.get_coordinates(shapely.centroid(shapely.minimum_bounding_circle(grown[i])))[0]
            out[i] = Circle(centre, float(radius[i]))
    return out


def _walls(points: np.ndarray, labels: np.ndarray, grow: float, s: ShapeSettings) -> List[Wall]:
    tol = s.wall_tolerance + grow
    lines = shapely.simplify(shapely.linestrings(points, indices=np.unique(labels, return_inverse=True)[1]), tol)
    coords, index = shapely.get_coordinates(lines, return_index=True)
    walls = []
    for run in np.split(coords, np.flatnonzero(np.diff(index)) + 1):
        run = run[np.concatenate([[True], np.any(np.diff(run, axis=0) != 0, axis=1)])]
        for a in range(0, max(len(run) - 1, 1), s.max_segments):
            piece = run[a:a + s.max_segments + 1]
            if len(piece) >= 2:
                walls.append(Wall(piece, 2.0 * (grow + tol)))
    return walls


def scan_obstacles(scan: LaserScan, settings: ShapeSettings = ShapeSettings()) -> Perceived:
    """``scan``'s clusters as convex obstacles (see the module), static (velocity zero)."""
    seg = segment(scan, settings.segmentation)
    grow = settings.inflation(scan)
    if seg.count == 0:
        return Perceived([], [], seg, np.zeros(0, dtype=int))
    first = np.flatnonzero(np.diff(seg.labels, prepend=-1))  # labels run in order: 0, 0, 1, ...
    span = np.maximum.reduceat(seg.points, first) - np.minimum.reduceat(seg.points, first)
    is_wall = np.hypot(span[:, 0], span[:, 1]) > settings.object_size
    on_wall = is_wall[seg.labels]
    objects: List[Obstacle] = []
    object_labels = np.flatnonzero(~is_wall)
    if len(object_labels):
        keep = ~on_wall
        dense = np.cumsum(~is_wall)[seg.labels[keep]] - 1
        objects = _objects(seg.points[keep], dense, scan.pose[:2], grow, settings)
    walls = _walls(seg.points[on_wall], seg.labels[on_wall], grow, settings) if is_wall.any() else []
    return Perceived(objects, walls, seg, object_labels)
