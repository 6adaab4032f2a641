"""A map of what the lidar has seen: an occupancy grid accumulated from range scans.

``ScanMap`` is occupancy-grid mapping with the log-odds update and an inverse sensor model along
the beams (Thrun, Burgard and Fox, *Probabilistic Robotics*, 2005, Table 9.1 and 9.2), with the
hit, miss and clamping values of OctoMap (Hornung et al. 2013): every cell holds the log-odds
``L`` of being occupied, 0 (p = 0.5) before anything is seen. For each scan (a ``LaserScan``, the
sensor's pose included):

- a beam with a return at range r (``LaserScan.valid``) passes through free space up to the
  return: the cells of its points sampled every half cell from the sensor up to
  ``r - max(resolution / 2, 3 noise_std)`` (the scan's documented noise; the return itself may
  lie that far beyond the surface) gain ``miss``; the cell of the return gains ``hit``;
- a beam that reads +inf or at least ``range_max`` saw nothing up to ``range_max``: its cells up
  to ``range_max`` gain ``miss`` (ROS's convention for "no return within range");
- a NaN, -inf or a range below ``range_min`` is a failed reading and changes nothing;
- each cell changes at most once per scan (a return wins over a beam passing through it), and
  ``L`` is clamped to ``clamp`` so that a cell can change its state again (a mover that left).

A cell is occupied when ``L > 0``, free when ``L < 0``, unknown when ``L == 0`` (never seen, or
seen both ways equally). ``version`` changes whenever the set of occupied cells does.

The map for the reference generator (``ReferenceGenerator.static_map``) is ``occupancy``: an
``kcpmpc.world.OccupancyMap`` of the current states whose unknown cells are *not* blocked (the
free-space assumption of navigation in unknown terrain, Koenig and Likhachev 2002: the route
goes through what has not been seen; the MPC still gets its convex obstacles from the current
scan, so nothing unseen is assumed free by the safety constraints), and ``distance(P)`` its
lower bound of the distance to the occupied cells. A dead end seen once stays in the map, so
the route does not lead back into it after the walls have left the scan.

``MappingPerception`` is a ``Perception`` that also updates a ``ScanMap`` with every scan
(``mapping_ms`` the updates' wall times, kept apart from the perception's ``elapsed_ms``).
"""
from __future__ import annotations

import math
import time
from typing import Any, List, Optional, Tuple

import numpy as np

from ..core import LaserScan, check_array, check_number
from ..world import OccupancyMap
from .convex import ShapeSettings
from .scene import Perception
from .tracking import TrackerSettings

__all__ = ["ScanMap", "MappingPerception", "MAX_SCAN_MAP_CELLS"]

#: the most cells ``ScanMap.for_box`` gives a map (its resolution grows to keep within it)
MAX_SCAN_MAP_CELLS = 62_500


class ScanMap:
    """An occupancy grid over the box [``lower``, ``upper``] with square cells of ``resolution``
    [m] (see the module); ``hit`` and ``miss`` the log-odds of a return and of a beam passing
    through (OctoMap's 0.85 and -0.4: p = 0.7 and 0.4), ``clamp`` the bounds of a cell's
    log-odds (OctoMap's -2 and 3.5: p = 0.12 and 0.97)."""

    def __init__(self, lower: Any, upper: Any, resolution: float = 0.1, hit: float = 0.85,
                 miss: float = -0.4, clamp: Tuple[float, float] = (-2.0, 3.5)):
        self.lower = check_array("map.lower", lower, shape=(2,))
        upper = check_array("map.upper", upper, shape=(2,))
        if np.any(upper <= self.lower):
            raise ValueError(f"map.upper: must exceed map.lower {self.lower.tolist()}, got {upper.tolist()}")
        self.resolution = check_number("map.resolution", resolution, greater_than=0.0)
        self.hit = check_number("map.hit", hit, greater_than=0.0)
        self.miss = check_number("map.miss", miss, less_than=0.0)
        low, high = (check_number("map.clamp", c) for c in clamp)
        if not low < 0.0 < high:
            raise ValueError(f"map.clamp: must be (low < 0, high > 0), got {tuple(clamp)}")
        self.clamp = (low, high)
        shape = np.ceil((upper - self.lower) / self.resolution - 1e-9).astype(int)
        if int(np.prod(shape)) > 4 * MAX_SCAN_MAP_CELLS:
            raise ValueError(f"map.resolution: {self.resolution:g} m gives {int(np.prod(shape))} cells, "
                             f"more than {4 * MAX_SCAN_MAP_CELLS}: use a coarser resolution")
        self.log_odds = np.zeros(tuple(int(n) for n in shape))
        self.version = 0
        self._occupancy: Optional[OccupancyMap] = None

    @classmethod
    def for_box(cls, lower: Any, upper: Any, resolution: float = 0.1, **kw: Any) -> "ScanMap":
        """A map of the box at ``resolution``, coarser where the box would need more than
        ``MAX_SCAN_MAP_CELLS`` cells (the cell side that keeps it within)."""
        lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        area = float(np.prod(upper - lower))
        return cls(lower, upper, max(float(resolution), math.sqrt(area / MAX_SCAN_MAP_CELLS) * 1.001), **kw)

    @property
    def shape(self) -> Tuple[int, int]:
        return (int(self.log_odds.shape[0]), int(self.log_odds.shape[1]))

    def reset(self) -> None:
        """Forget everything seen."""
        self.log_odds[:] = 0.0
        self.version += 1
        self._occupancy = None

    @property
    def state(self) -> np.ndarray:
        """(nx, ny) int8: 1 occupied, 0 free, -1 unknown (see the module)."""
        L = self.log_odds
        return np.where(L > 0.0, 1, np.where(L < 0.0, 0, -1)).astype(np.int8)

    @property
    def occupied(self) -> np.ndarray:
        """(nx, ny) bool: the occupied cells."""
        return self.log_odds > 0.0

    @property
    def occupancy(self) -> OccupancyMap:
        """The map as an ``OccupancyMap`` (unknown cells not blocked), rebuilt when ``version``
        changes."""
        if self._occupancy is None:
            self._occupancy = OccupancyMap(self.state, self.resolution, self.lower, unknown_blocked=False)
        return self._occupancy

    def distance(self, P: np.ndarray) -> np.ndarray:
        """A lower bound of each point's distance to the occupied cells (``OccupancyMap.distance``)."""
        return self.occupancy.distance(P)

    def cells(self, P: np.ndarray) -> np.ndarray:
        """The flat cell index of each point (K, 2), -1 outside the grid."""
        P = np.asarray(P, dtype=float).reshape(-1, 2)
        return self._flat((P[:, 0] - self.lower[0]) / self.resolution, (P[:, 1] - self.lower[1]) / self.resolution)

    def _flat(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The flat index of the cells at grid coordinates (u, v) (in cells from ``lower``), -1 outside."""
        nx, ny = self.shape
        i, j = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        return np.where(inside, i * ny + j, -1)

    def update(self, scan: LaserScan) -> None:
        """Integrate one scan (see the module)."""
        r = scan.ranges
        valid = scan.valid
        with np.errstate(invalid="ignore"):
            clear = ~valid & ((r == np.inf) | (np.isfinite(r) & (r >= scan.range_max)))
        stop = np.zeros(len(r))
        stop[valid] = r[valid] - max(0.5 * self.resolution, 3.0 * scan.noise_std)
        stop[clear] = scan.range_max
        beams = np.flatnonzero(stop > 0.0)
        angles = scan.angles[beams] + scan.pose[2]
        res = self.resolution
        step = 0.5 * res
        along = step * np.arange(int(math.ceil(float(stop[beams].max(initial=0.0)) / step)))
        keep = along[None, :] < stop[beams, None]
        u0, v0 = (scan.pose[:2] - self.lower) / res
        free = self._flat(u0 + np.outer(np.cos(angles) / res, along)[keep],
                          v0 + np.outer(np.sin(angles) / res, along)[keep])
        hits = self.cells(scan.points())
        flat = self.log_odds.reshape(-1)
        touched = np.zeros(flat.size, dtype=bool)
        touched[free[free >= 0]] = True
        hit = np.zeros(flat.size, dtype=bool)
        hit[hits[hits >= 0]] = True
        touched &= ~hit
        changed = touched | hit
        was = flat[changed] > 0.0
        flat[touched] += self.miss
        flat[hit] += self.hit
        np.clip(flat, *self.clamp, out=flat)
        if np.any(was != (flat[changed] > 0.0)):
            self.version += 1
            self._occupancy = None


class MappingPerception(Perception):
    """A ``Perception`` that also builds ``map`` (a ``ScanMap``) from every scan: ``update``
    returns the perceived obstacles as ``Perception.update`` does; ``mapping_ms`` holds the map
    update's wall time [ms] of every scan since the last ``reset``, which forgets the map too."""

    def __init__(self, scan_map: ScanMap, shapes: Optional[ShapeSettings] = None,
                 tracking: Optional[TrackerSettings] = None):
        super().__init__(shapes, tracking)
        if not isinstance(scan_map, ScanMap):
            raise ValueError(f"perception.map: must be a ScanMap, got {scan_map!r}")
        self.map = scan_map
        self.mapping_ms: List[float] = []

    def reset(self) -> None:
        super().reset()
        self.map.reset()
        self.mapping_ms = []

    def update(self, scan: LaserScan) -> list:
        out = super().update(scan)
        t0 = time.perf_counter()
        self.map.update(scan)
        self.mapping_ms.append(1e3 * (time.perf_counter() - t0))
        return out
