"""A simulated planar lidar for kcpmpc's own simulator: a scenario's ``"lidar"`` block.

``Lidar.scan(obstacles, pose, t, rng)`` casts ``beams`` rays evenly over ``fov`` (centred on the
sensor's heading; a full circle when ``fov`` is 2 pi) against the obstacles' outlines
(``Obstacle.outline`` at time 0 of the snapshots, or at ``t`` of obstacles with a motion model):
every ray is intersected with every outline ring at once (shapely 2's vectorised
``intersection`` of the rays with one multi-line of all rings), the range is the nearest hit, and
Gaussian noise of ``noise_std`` is added to the returns. A beam that hits nothing within
``range_max`` returns +inf ("no return", ``kcpmpc.core.LaserScan``). Polygons and walls' straight
parts are exact; round outlines (circles, the walls' end caps) are their ``outline`` rings of
``RING_POINTS`` vertices, inscribed, so a return lies within r (1 - cos(pi / RING_POINTS)) =
7.5e-5 r of the true surface (the range itself longer by that over the cosine of the incidence). The workspace's boundary is not scanned (the MPC knows it).

Defaults of the block (every key optional): ``beams`` 360, ``range_max`` 8 m, ``range_min``
0.05 m, ``noise_std`` 0.01 m, ``fov`` 2 pi rad.

A map is seen through ``scan``'s ``segments``: the outline of its blocked cells
(``OccupancyMap.boundary``), every ray intersected with every segment within range in numpy
(``ray_segment_ranges``, exact).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np
import shapely

from ..core import LaserScan, check_number, show
from .obstacles import Obstacle

__all__ = ["Lidar", "RING_POINTS", "ray_segment_ranges"]

#: vertices of a round outline's ring in the ray casting
RING_POINTS = 256
_KEYS = ("beams", "range_max", "range_min", "noise_std", "fov")


def ray_segment_ranges(origin: np.ndarray, angles: np.ndarray, segments: np.ndarray,
                       range_max: float) -> np.ndarray:
    """The distance from ``origin`` (2,) along each ray of ``angles`` (B,) to the nearest of the
    line ``segments`` (E, 2, 2) it meets within ``range_max`` (+inf for none), exactly: with ray
    direction d, segment a + u e (u in [0, 1]) and w = a - origin, the hit is at t = (w x e) /
    (d x e) with u = (w x d) / (d x e), for d x e != 0 (a ray along a segment meets its ends,
    which the neighbouring segments share). Only the segments whose box comes within
    ``range_max`` of the origin are tested: one (B, E') array operation."""
    a, b = segments[:, 0], segments[:, 1]
    near = np.all((np.minimum(a, b) <= origin + range_max) & (np.maximum(a, b) >= origin - range_max), axis=1)
    a, e = a[near] - origin, (b - segments[:, 0])[near]
    out = np.full(len(angles), np.inf)
    if not len(a):
        return out
    d = np.column_stack([np.cos(angles), np.sin(angles)])
    denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    ok = np.abs(denom) > 1e-12
    denom = np.where(ok, denom, 1.0)
    t = (a[None, :, 0] * e[None, :, 1] - a[None, :, 1] * e[None, :, 0]) / denom
    u = (a[None, :, 0] * d[:, None, 1] - a[None, :, 1] * d[:, None, 0]) / denom
    hit = ok & (t >= 0.0) & (t <= range_max) & (u >= 0.0) & (u <= 1.0)
    return np.where(hit, t, np.inf).min(axis=1, initial=np.inf)


@dataclass(frozen=True)
class Lidar:
    """A planar lidar (see the module): ``beams`` (integer >= 1), ``range_max`` > ``range_min`` >= 0
    [m], ``noise_std`` >= 0 [m], ``fov`` in (0, 2 pi] [rad]."""

    beams: int = 360
    range_max: float = 8.0
    range_min: float = 0.05
    noise_std: float = 0.01
    fov: float = 2 * math.pi

    def __post_init__(self):
        check_number("lidar.beams", self.beams, integer=True, at_least=1)
        check_number("lidar.range_min", self.range_min, at_least=0.0)
        check_number("lidar.range_max", self.range_max, greater_than=self.range_min)
        check_number("lidar.noise_std", self.noise_std, at_least=0.0)
        check_number("lidar.fov", self.fov, greater_than=0.0, at_most=2 * math.pi)

    @classmethod
    def from_dict(cls, d: Any) -> "Lidar":
        """The scenario's ``"lidar"`` block: an object of the keys above, each optional."""
        if not isinstance(d, dict):
            raise ValueError(f"lidar: must be an object, got {show(d)}")
        for key in d:
            if key not in _KEYS:
                raise ValueError(f"lidar: unknown key {key!r}; known: {', '.join(_KEYS)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in _KEYS}

    @property
    def angle_min(self) -> float:
        full = self.fov >= 2 * math.pi - 1e-12
        return -math.pi if full else -0.5 * self.fov

    @property
    def angle_increment(self) -> float:
        full = self.fov >= 2 * math.pi - 1e-12
        return self.fov / (self.beams if full or self.beams == 1 else self.beams - 1)

    def scan(self, obstacles: Sequence[Obstacle], pose: Any, t: float = 0.0,
             rng: Optional[np.random.Generator] = None, at: float = 0.0,
             segments: Optional[np.ndarray] = None) -> LaserScan:
        """The scan from ``pose`` (x, y, heading) of ``obstacles`` at their time ``at`` (0: the
        snapshots' present) and of static line ``segments`` (E, 2, 2) (a map's
        ``OccupancyMap.boundary``), stamped ``t``; ``rng`` draws the noise (none without it)."""
        pose = np.asarray(pose, dtype=float)
        a = self.angle_min + self.angle_increment * np.arange(self.beams) + pose[2]
        ranges = np.full(self.beams, np.inf)
        if segments is not None and len(segments):
            ranges = np.minimum(ranges, ray_segment_ranges(pose[:2], a, segments, self.range_max))
        rings = [r for ob in obstacles for r in ob.outline(at, 0.0, RING_POINTS)]
        if rings:
            closed = [np.vstack([r, r[:1]]) for r in rings]
            index = np.repeat(np.arange(len(closed)), [len(c) for c in closed])
            lines = shapely.multilinestrings(shapely.linestrings(np.vstack(closed), indices=index))
            ends = pose[:2] + self.range_max * np.column_stack([np.cos(a), np.sin(a)])
            starts = np.broadcast_to(pose[:2], ends.shape)
            rays = shapely.linestrings(np.stack([starts, ends], axis=1))
            coords, index = shapely.get_coordinates(shapely.intersection(rays, lines), return_index=True)
            if len(index):
                np.minimum.at(ranges, index, np.hypot(*(coords - pose[:2]).T))
        hit = np.isfinite(ranges)
        if rng is not None and self.noise_std > 0 and hit.any():
            ranges[hit] += rng.normal(0.0, self.noise_std, int(hit.sum()))
        return LaserScan(self.angle_min, self.angle_increment, ranges, self.range_min, self.range_max,
                         pose, t=float(t), noise_std=self.noise_std)
