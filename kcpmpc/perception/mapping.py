"""A map of what the lidar has seen: an occupancy grid accumulated from range scans.

``ScanMap`` is occupancy-grid mapping with the log-odds update and an inverse sensor model along
the beams (Thrun, Burgard and Fox, *Probabilistic Robotics*, 2005, Table 9.1 and 9.2), with the
hit, miss and clamping values of OctoMap (Hornung et al. 2013): every cell holds the log-odds
``L`` of being occupied, 0 (p = 0.5) before anything is seen. For each scan (a ``LaserScan``, the
sensor's pose included):

- a beam with a return at range r (``LaserScan.valid``) passes through free space up to the
  return: the cells of its points sampled every half cell from the sensor up to
  ``r - max(resolution / 2, 3 noise_std)`` (the scan's documented noise; the return itself may
  lie that far beyond the surface) gain ``miss``; the cell of the return (of the point
  ``HIT_BEHIND`` of a cell behind it: a return on a cell's side belongs to the cell behind it)
  gains ``hit``;
- a beam that reads +inf or at least ``range_max`` saw nothing up to ``range_max``: its cells up
  to ``range_max`` gain ``miss`` (ROS's convention for "no return within range");
- a NaN, -inf or a range below ``range_min`` is a failed reading and changes nothing;
- each cell changes at most once per scan (a return wins over a beam passing through it), and
  ``L`` is clamped to ``clamp`` so that a cell can change its state again (a mover that left);
- the returns in cells the map held free before the scan are ``intruding``: something has moved
  into space the beams had seen through (a static surface's returns fall in its occupied or
  unknown cells, never in free ones: the misses stop short of every return).

A cell is occupied when ``L > 0``, free when ``L < 0``, unknown when ``L == 0`` (never seen, or
seen both ways equally). ``version`` changes whenever the set of occupied cells does.

The map for the reference generator (``ReferenceGenerator.static_map``) is the occupied cells,
with the unknown ones *not* blocked (the free-space assumption of navigation in unknown terrain,
Koenig and Likhachev 2002: the route goes through what has not been seen), and ``distance(P)``
its lower bound of the distance to the occupied cells. A dead end seen once stays in the map, so
the route does not lead back into it after the walls have left the scan. The distance field
between cell centres is kept capped at ``distance_cap`` (``min(d, cap)`` is still a lower bound)
and per tile of ``TILE`` x ``TILE`` cells: a scan that changes cells marks the tiles within the
cap of them stale, and ``distance`` recomputes only the stale tiles it reads, each from the
Euclidean distance transform (scipy) of its cells grown by the cap, which is exact up to the cap
there (one transform of the whole grid when that is fewer cells).

The MPC's safety constraints are not given unseen cells as free: its map pieces
(``pieces_near``, ``OccupancyMap.pieces`` of each tile's ``blocked`` cells, rebuilt only when a
tile's blocked cells changed) cover the occupied cells and the unknown cells within ``shadow`` of
an occupied one (the unseen back of what the beams hit). They stand for the static structure
the scans have seen: beside them the MPC gets only the moving tracks, whose outlines' depths
behind their returns end where the map's free cells begin (``depths``); the static tracks and
the walls, hulls of returns whose cells the map holds already, are not given (a hull of a
cluster covers free space between and behind its returns that the cells do not, and closes
narrow passages).

``MappingPerception`` is a ``Perception`` that also updates a ``ScanMap`` with every scan
(``mapping_ms`` the updates' and queries' wall times, kept apart from the perception's
``elapsed_ms``) and, with a query radius, gives the map's pieces near the sensor with the
perceived obstacles.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Set, Tuple

import numpy as np
from scipy import ndimage

from ..core import LaserScan, check_array, check_number
from ..world import OccupancyMap, Polygon, Slots, anchor_points, merge_slots
from .convex import Perceived, ShapeSettings
from .scene import Perception
from .tracking import TrackerSettings

__all__ = ["ScanMap", "MappingPerception", "MAX_SCAN_MAP_CELLS"]

#: the most cells ``ScanMap.for_box`` gives a map (its resolution grows to keep within it)
MAX_SCAN_MAP_CELLS = 62_500
#: how far behind its return, in cells, the cell of a return is taken (a return on a cell's side,
#: as on a map whose cells are the sensor map's, belongs to the cell behind it, where the surface is)
HIT_BEHIND = 1e-3
#: the side, in cells, of the square tiles whose pieces and distance field are kept apart
TILE = 16
#: the most vertices of a map piece (``OccupancyMap.max_vertices``'s default), the size its
#: parameters are stacked at for the exact distances of ``pieces_near``
PIECE_SIZE = OccupancyMap.max_vertices


@dataclass(eq=False)
class _Tile:
    """One tile's blocked cells when its pieces were built, the pieces, and their slot
    parameters stacked at ``PIECE_SIZE`` and anchors (the kind's ``stack``, ``anchor_points``)."""

    blocked: np.ndarray
    pieces: List[Polygon]
    params: np.ndarray
    anchors: np.ndarray


class ScanMap:
    """An occupancy grid over the box [``lower``, ``upper``] with square cells of ``resolution``
    [m] (see the module); ``hit`` and ``miss`` the log-odds of a return and of a beam passing
    through (OctoMap's 0.85 and -0.4: p = 0.7 and 0.4), ``clamp`` the bounds of a cell's
    log-odds (OctoMap's -2 and 3.5: p = 0.12 and 0.97)."""

    def __init__(self, lower: Any, upper: Any, resolution: float = 0.1, hit: float = 0.85,
                 miss: float = -0.4, clamp: Tuple[float, float] = (-2.0, 3.5), shadow: float = 0.2,
                 distance_cap: float = 3.0):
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
        self.shadow = check_number("map.shadow", shadow, at_least=0.0)
        self.distance_cap = check_number("map.distance_cap", distance_cap, greater_than=0.0)
        shape = np.ceil((upper - self.lower) / self.resolution - 1e-9).astype(int)
        if int(np.prod(shape)) > 4 * MAX_SCAN_MAP_CELLS:
            raise ValueError(f"map.resolution: {self.resolution:g} m gives {int(np.prod(shape))} cells, "
                             f"more than {4 * MAX_SCAN_MAP_CELLS}: use a coarser resolution")
        self.log_odds = np.zeros(tuple(int(n) for n in shape))
        self.version = 0
        self.intruding = np.zeros((0, 2))   # the last scan's returns in cells the map held free
        self._occupancy: Optional[OccupancyMap] = None
        self._reach = int(math.ceil(self.shadow / self.resolution - 1e-9))   # the shadow in cells
        self._pad = int(math.ceil(self.distance_cap / self.resolution)) + 1   # the capped field's reach
        self._tiles: Dict[Tuple[int, int], _Tile] = {}
        tiles = (-(-self.log_odds.shape[0] // TILE), -(-self.log_odds.shape[1] // TILE))
        self._dirty = np.zeros(tiles, dtype=bool)   # tiles whose pieces may have changed
        self._stale = np.zeros(tiles, dtype=bool)   # tiles whose distance field must be recomputed
        self._field = np.full(self.shape, self.distance_cap)   # the capped cell-centre distances
        #: the ids of the tiles' pieces (every ``pieces_near`` answer is among them): what a
        #: planner that plans on the map as a whole leaves out of the obstacles it is given
        self.piece_ids: Set[int] = set()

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
        self.intruding = np.zeros((0, 2))
        self._occupancy = None
        self._tiles.clear()
        self.piece_ids.clear()
        self._dirty[:] = False
        self._stale[:] = False
        self._field[:] = self.distance_cap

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
        """A lower bound of each point's (..., 2) distance to the occupied cells, at most
        ``distance_cap``: the capped distance field between cell centres (see the module) less
        half a cell diagonal and the point's distance to its (clipped) cell's centre, as
        ``OccupancyMap.distance``."""
        P = np.asarray(P, dtype=float)
        ij = np.clip(np.floor((P - self.lower) / self.resolution).astype(int), 0, np.array(self.shape) - 1)
        if self._stale.any():
            self._refresh(ij.reshape(-1, 2) // TILE)
        gap = np.linalg.norm(P - (self.lower + (ij + 0.5) * self.resolution), axis=-1)
        return self._field[ij[..., 0], ij[..., 1]] - self.resolution / math.sqrt(2.0) - gap

    def _window(self, tile: Tuple[int, int], pad: int) -> Tuple[slice, slice, slice, slice]:
        """The cells of ``tile`` grown by ``pad`` cells (clipped to the grid), and the tile's own
        cells within that window."""
        nx, ny = self.shape
        i0, j0 = tile[0] * TILE, tile[1] * TILE
        i1, j1 = min(i0 + TILE, nx), min(j0 + TILE, ny)
        a, b = max(i0 - pad, 0), max(j0 - pad, 0)
        return (slice(a, min(i1 + pad, nx)), slice(b, min(j1 + pad, ny)),
                slice(i0 - a, i1 - a), slice(j0 - b, j1 - b))

    def _refresh(self, tiles: np.ndarray) -> None:
        """The capped distance field recomputed on the stale ones of ``tiles`` (T, 2): each from
        the EDT of its cells grown by the cap (exact up to the cap there), or from one EDT of the
        whole grid when that is fewer cells."""
        want = np.zeros_like(self._stale)
        want[tiles[:, 0], tiles[:, 1]] = True
        stale = np.argwhere(want & self._stale)
        if not len(stale):
            return
        occupied = self.occupied
        if len(stale) * (TILE + 2 * self._pad) ** 2 >= occupied.size:
            self._field = self._capped(occupied)
            self._stale[:] = False
            return
        for t in stale.tolist():
            wi, wj, ti, tj = self._window((t[0], t[1]), self._pad)
            self._field[wi, wj][ti, tj] = self._capped(occupied[wi, wj])[ti, tj]
            self._stale[t[0], t[1]] = False

    def _capped(self, occupied: np.ndarray) -> np.ndarray:
        """The distances [m] between cell centres to the nearest of ``occupied``, at most the cap."""
        if not occupied.any():
            return np.full(occupied.shape, self.distance_cap)
        return np.minimum(ndimage.distance_transform_edt(~occupied) * self.resolution, self.distance_cap)

    def _mark(self, cells: np.ndarray, pad: int, into: np.ndarray) -> None:
        """Set in ``into`` (the tiles' flags) every tile within ``pad`` cells of the flat ``cells``."""
        if not len(cells):
            return
        ny = self.shape[1]
        hit = np.zeros_like(into)
        hit[cells // ny // TILE, cells % ny // TILE] = True
        k = -(-pad // TILE)
        into |= ndimage.maximum_filter(hit, size=2 * k + 1, mode="constant") if k else hit

    @property
    def blocked(self) -> np.ndarray:
        """(nx, ny) bool: the cells the MPC's pieces cover (see the module): the occupied cells
        and the unknown cells within ``shadow`` of one."""
        return self._blocked(self.log_odds)

    def _blocked(self, L: np.ndarray) -> np.ndarray:
        occupied = L > 0.0
        if self._reach == 0 or not occupied.any():
            return occupied
        r = self._reach
        d = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1])
        near = ndimage.binary_dilation(occupied, d <= self.shadow / self.resolution + 1e-9)
        return occupied | (near & (L == 0.0))

    def pieces_near(self, p: np.ndarray, radius: float) -> List[Polygon]:
        """The convex pieces (``kcpmpc.world.Polygon``) of the ``blocked`` cells within
        ``radius`` of the point ``p``, nearest first by their exact signed distance (the kind's
        ``stacked_distance``, one call for all the tiles in reach: a bound such as the bounding
        circle's ranks a small piece beside ``p`` behind large ones whose circles hold ``p``, and
        a caller keeping the first few would drop it): per tile of ``TILE`` x ``TILE`` cells
        ``OccupancyMap.pieces`` of its blocked cells, rebuilt only when they changed (the same
        objects otherwise)."""
        x, y = float(p[0]), float(p[1])
        lo = np.floor((np.array([x, y]) - radius - self.lower) / (self.resolution * TILE)).astype(int)
        hi = np.floor((np.array([x, y]) + radius - self.lower) / (self.resolution * TILE)).astype(int)
        top = np.array([(self.shape[0] - 1) // TILE, (self.shape[1] - 1) // TILE])
        lo, hi = np.maximum(lo, 0), np.minimum(hi, top)
        tiles = [self._tile((i, j)) for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1)]
        tiles = [t for t in tiles if t.pieces]
        if not tiles:
            return []
        pieces = [q for t in tiles for q in t.pieces]
        rel = np.array([x, y]) - np.concatenate([t.anchors for t in tiles])
        d = type(pieces[0]).stacked_distance(rel[None], np.concatenate([t.params for t in tiles]), PIECE_SIZE)[0]
        idx = np.flatnonzero(d <= radius)
        return [pieces[i] for i in idx[np.argsort(d[idx], kind="stable")]]

    def _tile(self, key: Tuple[int, int]) -> "_Tile":
        """The tile's pieces, rebuilt when it is dirty and its blocked cells changed."""
        tile = self._tiles.get(key)
        if tile is not None and not self._dirty[key]:
            return tile
        self._dirty[key] = False
        wi, wj, ti, tj = self._window(key, self._reach)
        blocked = self._blocked(self.log_odds[wi, wj])[ti, tj]
        if tile is not None and np.array_equal(tile.blocked, blocked):
            return tile
        if tile is not None:
            self.piece_ids.difference_update(map(id, tile.pieces))
        pieces: List[Polygon] = []
        if blocked.any():
            origin = self.lower + self.resolution * np.array([wi.start + ti.start, wj.start + tj.start])
            pieces = OccupancyMap(blocked.astype(np.int8), self.resolution, origin).pieces
        self.piece_ids.update(map(id, pieces))
        params = type(pieces[0]).stack(pieces, PIECE_SIZE) if pieces else np.zeros((0, 0))
        tile = self._tiles[key] = _Tile(blocked, pieces, params, anchor_points(pieces))
        return tile

    def depths(self, points: np.ndarray, sensor: np.ndarray, depth: float) -> np.ndarray:
        """Each return's (k, 2) depth behind it along its beam from ``sensor`` (2,), at most
        ``depth``: up to the last of its samples every half cell behind it before the first one in
        a free cell (unknown and occupied cells are not free; ``scan_obstacles``'s ``depths``)."""
        points = np.asarray(points, dtype=float).reshape(-1, 2)
        step = 0.5 * self.resolution
        n = int(math.ceil(depth / step - 1e-9))
        if n == 0 or not len(points):
            return np.full(len(points), float(depth))
        ray = points - sensor
        ray /= np.maximum(np.hypot(ray[:, 0], ray[:, 1]), 1e-12)[:, None]
        t = step * np.arange(1, n + 1)
        cells = self.cells((points[:, None, :] + ray[:, None, :] * t[None, :, None]).reshape(-1, 2)).reshape(-1, n)
        free = (cells >= 0) & (self.log_odds.reshape(-1)[np.maximum(cells, 0)] < 0.0)
        first = np.where(free.any(axis=1), free.argmax(axis=1), n)
        return np.minimum(float(depth), step * first)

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
        a = scan.angles[valid] + scan.pose[2]
        behind = r[valid] + HIT_BEHIND * self.resolution   # a return on a cell side: the cell behind it
        returns = scan.pose[:2] + r[valid, None] * np.column_stack([np.cos(a), np.sin(a)])
        hits = self.cells(scan.pose[:2] + behind[:, None] * np.column_stack([np.cos(a), np.sin(a)]))
        flat = self.log_odds.reshape(-1)
        self.intruding = returns[(hits >= 0) & (flat[np.maximum(hits, 0)] < 0.0)]
        touched = np.zeros(flat.size, dtype=bool)
        touched[free[free >= 0]] = True
        hit = np.zeros(flat.size, dtype=bool)
        hit[hits[hits >= 0]] = True
        touched &= ~hit
        changed = np.flatnonzero(touched | hit)
        was = np.sign(flat[changed])
        flat[touched] += self.miss
        flat[hit] += self.hit
        np.clip(flat, *self.clamp, out=flat)
        now = np.sign(flat[changed])
        self._mark(changed[was != now], self._reach, self._dirty)
        flipped = changed[(was > 0) != (now > 0)]
        if len(flipped):
            self.version += 1
            self._occupancy = None
            self._mark(flipped, self._pad, self._stale)


class MappingPerception(Perception):
    """A ``Perception`` that also builds ``map`` (a ``ScanMap``) from every scan, before the
    scan's obstacles are made, whose depths behind their returns the map bounds
    (``ScanMap.depths``). ``update`` returns the perceived obstacles as ``Perception.update``
    does and, with a ``radius``, the at most ``max_pieces`` nearest of the map's pieces within
    ``radius`` of the sensor (``ScanMap.pieces_near``: the MPC keeps the nearest to its plan in
    ``map_slots`` polygon slots more than the perception's, ``slots``), and of the perceived
    obstacles only the moving tracks (``given``). ``mapping_ms`` holds the
    map's update and query wall time [ms] of every scan since the last ``reset``, which forgets
    the map too; ``piece_counts`` the pieces given after each scan."""

    def __init__(self, scan_map: ScanMap, shapes: Optional[ShapeSettings] = None,
                 tracking: Optional[TrackerSettings] = None, radius: Optional[float] = None,
                 max_pieces: int = 24, map_slots: int = 8):
        super().__init__(shapes, tracking)
        if not isinstance(scan_map, ScanMap):
            raise ValueError(f"perception.map: must be a ScanMap, got {scan_map!r}")
        self.map = scan_map
        self.radius = None if radius is None else check_number("perception.radius", radius, greater_than=0.0)
        self.max_pieces = check_number("perception.max_pieces", max_pieces, integer=True, at_least=1)
        self.map_slots = check_number("perception.map_slots", map_slots, integer=True, at_least=1)
        self.depths = scan_map.depths
        self.mapping_ms: List[float] = []
        self.piece_counts: List[int] = []

    @property
    def slots(self) -> Slots:
        s = self.shapes
        if self.radius is None:
            return s.slots
        kinds = {kind: slot for kind, slot in s.slots.items() if kind != "wall"}   # walls are in the map
        return merge_slots(kinds, {"polygon": (s.polygon_slots + self.map_slots, max(s.max_vertices, 6))})

    def given(self, seen: Perceived) -> list:
        """Without a ``radius`` the tracks and walls (``Perception.given``); with one only the
        moving tracks whose outline holds a return of this scan that intrudes into the map's free
        cells (``ScanMap.intruding``): everything else the scans see is the map's cells already
        (its returns occupied and its unseen back shadowed as soon as it is seen), so the map's
        pieces given beside the movers stand for it, exact to a cell instead of hulled. A static
        outline's reference point drifts as the view changes (``kcpmpc.perception.tracking``),
        which can pass the tracker's motion test; it never intrudes into seen free space."""
        if self.radius is None:
            return super().given(seen)
        pts = self.map.intruding
        if not len(pts):
            return []
        return [o for o in self.tracker.obstacles(moving_only=True) if float(np.min(o.signed_distance(pts))) <= 0.0]

    def reset(self) -> None:
        super().reset()
        self.map.reset()
        self.mapping_ms, self.piece_counts = [], []

    def record(self) -> dict:
        """The map's pieces given after each scan and the map's time per scan [ms] (median, p95)."""
        ms = np.asarray(self.mapping_ms if self.mapping_ms else [0.0])
        return {"scan_map_pieces_per_step": list(self.piece_counts),
                "scan_map_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95))}}

    def update(self, scan: LaserScan) -> list:
        t0 = time.perf_counter()
        self.map.update(scan)
        ms = 1e3 * (time.perf_counter() - t0)
        out = super().update(scan)
        if self.radius is not None:
            t0 = time.perf_counter()
            pieces = self.map.pieces_near(scan.pose[:2], self.radius)[:self.max_pieces]
            ms += 1e3 * (time.perf_counter() - t0)
            self.piece_counts.append(len(pieces))
            out += pieces
        self.mapping_ms.append(ms)
        return out
