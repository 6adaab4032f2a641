"""Occupancy-grid maps: the ROS ``map_server`` format read safely, covered by convex pieces for
the MPC, and a distance field for the reference generator.

A map is a grid of square cells of side ``resolution`` [m] whose lower-left corner is at
``origin`` (x, y); cell (i, j) spans [x0 + i r, x0 + (i + 1) r] x [y0 + j r, y0 + (j + 1) r].
Each cell is occupied, free or unknown. From an image (ROS ``map_server``, "trinary" mode) a
pixel of value v in [0, 1] (colour channels averaged) has occupancy p = 1 - v (``negate``: p =
v); p > ``occupied_thresh`` is occupied, p < ``free_thresh`` free, anything between unknown.
Image row 0 is the top of the map (largest y). Unknown cells are *blocked* like occupied ones
(``unknown_blocked``, the default: what has not been mapped is not assumed free); outside the
grid nothing is blocked (the scenario's workspace bounds the robot there).

A map is not one obstacle. ``OccupancyMap.pieces`` covers the blocked cells once with convex
polygons (``kcpmpc.world.obstacles.Polygon``): the 8-connected components of the blocked cells
(``scipy.ndimage.label``), each replaced by the convex hull of its cells' squares (shapely; its
minimum rotated rectangle, which contains it, when the hull has more than ``max_vertices``
vertices) while its cells fill at least ``fill`` of that piece, else split in two across its longer side and each
half's components covered again. Every blocked cell lies inside the hull of a piece of its own,
so no piece ever claims a blocked cell free. ``pieces_near(p, radius)`` returns,
nearest first, every piece that can come within ``radius`` of ``p`` (bounding circles, one array
operation): each step the MPC gets these and keeps the nearest ones to its predicted plan in
its polygon slots (``kcpmpc.control.mpc``'s varying list).

``distance(P)`` is a lower bound of the distance from each point to the blocked cells: from the
Euclidean distance transform of the grid (``scipy.ndimage.distance_transform_edt``, between cell
centres) less half a cell diagonal and the point's distance to its (clipped) cell's centre.
``MapPlant`` is any plant whose obstacles also include the map's pieces near the robot.

Every map file is untrusted and read through ``kcpmpc.core.formats`` (the limits' definitions, checks the command line runs before its heavy imports): its size (``MAX_MAP_BYTES``;
a map YAML ``MAX_MAP_YAML_BYTES``, parsed with bounded nesting and alias expansion) is checked
before it is read, the image's dimensions (``MAX_MAP_CELLS``) from its header before it is decoded (Pillow, which
matplotlib reads images with, opens lazily), and every field with ``kcpmpc.core.validation``;
each problem is one ``ValueError`` (``InputFileError`` for the files themselves) line naming the file and the field.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, List, Optional, Tuple

import numpy as np
from scipy import ndimage

from ..core.files import InputFileError
from ..core.formats import MAX_MAP_BYTES, MAX_MAP_CELLS, MAX_MAP_YAML_BYTES, open_map_image, read_map_yaml_document
from ..core.validation import check_array, check_number, show
from .footprint import Footprint
from .obstacles import Obstacle, Polygon, anchor_points
from .systems import System

__all__ = ["OccupancyMap", "MapPlant", "read_map_yaml", "map_from_dict", "MAX_MAP_BYTES", "MAX_MAP_YAML_BYTES", "MAX_MAP_CELLS"]

_MAP_KEYS = ("yaml", "image", "resolution", "origin", "occupied_thresh", "free_thresh", "negate", "mode",
             "unknown_blocked")
_CORNERS = np.array([[0, 0], [1, 0], [1, 1], [0, 1]])
_EIGHT = np.ones((3, 3), dtype=bool)


def _runs(mask: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs of True along axis 1 of ``mask`` (A, B): (row, start, stop) of each, stop exclusive."""
    d = np.diff(np.pad(mask, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    rows, start = np.nonzero(d == 1)
    _, stop = np.nonzero(d == -1)   # row-major order: each run's stop follows its start
    return rows, start, stop


@dataclass(eq=False)
class OccupancyMap:
    """A grid of cells (see the module): ``state`` (nx, ny) int, 1 occupied, 0 free, -1 unknown,
    indexed [i, j] with i along x; ``resolution`` [m]; ``origin`` (x, y) of cell (0, 0)'s lower-left
    corner. ``fill`` and ``max_vertices`` shape the convex pieces; ``source`` is the block it was
    read from (written back by ``to_dict``)."""

    state: np.ndarray
    resolution: float
    origin: np.ndarray
    unknown_blocked: bool = True
    fill: float = 0.8
    max_vertices: int = 6
    source: Optional[dict] = None

    def __post_init__(self):
        self.state = np.asarray(self.state, dtype=np.int8)
        if self.state.ndim != 2 or self.state.size == 0:
            raise ValueError(f"map: the grid must be 2-dimensional and not empty, got shape {self.state.shape}")
        if not np.isin(self.state, (-1, 0, 1)).all():
            raise ValueError("map: cell states must be -1 (unknown), 0 (free) or 1 (occupied)")
        self.resolution = check_number("map.resolution", self.resolution, greater_than=0.0)
        self.origin = check_array("map.origin", self.origin, shape=(2,))
        self.fill = check_number("map.fill", self.fill, greater_than=0.0, at_most=1.0)
        self.max_vertices = check_number("map.max_vertices", self.max_vertices, integer=True, at_least=4)

    @classmethod
    def from_image(cls, pixels: Any, resolution: float, origin: Any,
                   occupied_thresh: float = 0.65, free_thresh: float = 0.196, negate: bool = False,
                   **kw: Any) -> "OccupancyMap":
        """The map of an image (H, W) or (H, W, channels) of values in [0, 1] (integers: scaled
        by their type's maximum), thresholded as ROS ``map_server`` does (see the module)."""
        a = np.asarray(pixels)
        if np.issubdtype(a.dtype, np.integer):
            a = a / float(np.iinfo(a.dtype).max)
        a = np.asarray(a, dtype=float)
        if a.ndim == 3:   # colour: the mean of the colour channels (alpha dropped), as map_server
            a = a[..., :3].mean(axis=2) if a.shape[2] >= 3 else a[..., 0]
        if a.ndim != 2:
            raise ValueError(f"map.image: must be a 2-dimensional image, got shape {a.shape}")
        p = a if negate else 1.0 - a
        state = np.where(p > occupied_thresh, 1, np.where(p < free_thresh, 0, -1))
        return cls(state[::-1].T, resolution, np.asarray(origin, dtype=float), **kw)   # row 0 is the top: j = H - 1 - row

    # -- geometry -------------------------------------------------------------------------------
    @property
    def shape(self) -> Tuple[int, int]:
        return (int(self.state.shape[0]), int(self.state.shape[1]))

    @property
    def upper(self) -> np.ndarray:
        """The corner opposite ``origin``."""
        return self.origin + self.resolution * np.array(self.shape)

    @cached_property
    def blocked(self) -> np.ndarray:
        """(nx, ny) bool: occupied, or unknown when ``unknown_blocked``."""
        return (self.state == 1) | ((self.state == -1) & self.unknown_blocked)

    def cell_boxes(self, cells: np.ndarray) -> np.ndarray:
        """The squares (lower x, lower y, upper x, upper y) (K, 4) of the cells (K, 2)."""
        lo = self.origin + self.resolution * np.asarray(cells, dtype=float).reshape(-1, 2)
        return np.hstack([lo, lo + self.resolution])

    @cached_property
    def _edt(self) -> np.ndarray:
        if not self.blocked.any():
            return np.full(self.shape, np.inf)
        return ndimage.distance_transform_edt(~self.blocked) * self.resolution

    def distance(self, P: np.ndarray) -> np.ndarray:
        """A lower bound (see the module) of each point's (..., 2) distance to the blocked cells
        (inf without any)."""
        P = np.asarray(P, dtype=float)
        ij = np.floor((P - self.origin) / self.resolution).astype(int)
        ij = np.clip(ij, 0, np.array(self.shape) - 1)
        centre = self.origin + (ij + 0.5) * self.resolution
        gap = np.linalg.norm(P - centre, axis=-1)
        return self._edt[ij[..., 0], ij[..., 1]] - self.resolution / math.sqrt(2.0) - gap

    @cached_property
    def _tree(self) -> Any:
        import shapely
        return shapely.STRtree(shapely.box(*self.cell_boxes(np.argwhere(self.blocked)).T))

    def signed_distance(self, P: np.ndarray) -> np.ndarray:
        """The exact distance of each point (K, 2) to the blocked cells' squares (shapely's
        ``STRtree.query_nearest``), -resolution / 2 inside a blocked cell (a collision, not its
        depth); inf without any blocked cell. The judge of runs on a map."""
        P = np.asarray(P, dtype=float).reshape(-1, 2)
        if not self.blocked.any():
            return np.full(len(P), np.inf)
        import shapely
        points = shapely.points(P)
        (ip, _), d = self._tree.query_nearest(points, return_distance=True, all_matches=False)
        out = np.full(len(P), np.inf)
        out[ip] = d
        ij = np.floor((P - self.origin) / self.resolution).astype(int)
        inside = np.all((ij >= 0) & (ij < np.array(self.shape)), axis=1)
        hit = np.zeros(len(P), dtype=bool)
        hit[inside] = self.blocked[ij[inside, 0], ij[inside, 1]]
        out[hit] = -0.5 * self.resolution
        return out

    def robot_clearance(self, poses: np.ndarray, radius: float, footprint: Optional[Footprint] = None) -> np.ndarray:
        """The clearance of the robot to the blocked cells at each pose (K, >= 3: x, y, heading
        first; (K, 2) positions without a footprint): a disc of
        ``radius`` at the position (``signed_distance`` less the radius), or a ``footprint``'s
        rectangle (shapely's exact distance to the cells' squares; where it touches them, its
        covering discs' signed clearance, <= 0)."""
        poses = np.asarray(poses, dtype=float)
        if footprint is None:
            return self.signed_distance(poses[:, :2]) - radius
        poses = poses[:, :3]
        if not self.blocked.any():
            return np.full(len(poses), np.inf)
        import shapely
        bodies = shapely.polygons([footprint.outline(q) for q in poses])
        (ib, _), near = self._tree.query_nearest(bodies, return_distance=True, all_matches=False)
        d = np.full(len(poses), np.inf)
        d[ib] = near
        discs = self.signed_distance(footprint.centres(poses).reshape(-1, 2)).reshape(len(poses), -1)
        touching = d <= 0.0
        d[touching] = np.minimum(0.0, discs[touching].min(axis=1) - footprint.disc_radius)
        return d

    # -- convex pieces --------------------------------------------------------------------------
    @cached_property
    def pieces(self) -> List[Polygon]:
        """Convex polygons covering every blocked cell (see the module), built once."""
        import shapely

        out: List[Polygon] = []
        labels, n = ndimage.label(self.blocked, _EIGHT)
        stack = [np.argwhere(labels[sl] == k + 1) + [sl[0].start, sl[1].start]
                 for k, sl in enumerate(ndimage.find_objects(labels)) if sl is not None]
        while stack:
            ij = stack.pop()
            hull = shapely.convex_hull(shapely.multipoints((ij[:, None, :] + _CORNERS).reshape(-1, 2)))
            if len(hull.exterior.coords) > self.max_vertices + 1:
                hull = hull.minimum_rotated_rectangle
            if len(ij) == 1 or len(ij) / hull.area >= self.fill:
                ring = np.asarray(hull.exterior.coords)[:-1]
                out.append(Polygon.from_hull(self.origin + self.resolution * ring))
                continue
            span = ij.max(axis=0) - ij.min(axis=0)
            axis = int(np.argmax(span))
            mid = ij[:, axis].min() + (span[axis] + 1) // 2
            for half in (ij[ij[:, axis] < mid], ij[ij[:, axis] >= mid]):
                lo = half.min(axis=0)
                box = np.zeros(half.max(axis=0) - lo + 1, dtype=bool)
                box[tuple((half - lo).T)] = True
                sub, m = ndimage.label(box, _EIGHT)
                stack.extend(np.argwhere(sub == k) + lo for k in range(1, m + 1))
        return out

    @cached_property
    def _circles(self) -> Tuple[np.ndarray, np.ndarray]:
        circles = [p.bounding_circle() for p in self.pieces]
        return (np.array([c for c, _ in circles], dtype=float).reshape(-1, 2),
                np.array([r for _, r in circles], dtype=float))

    @cached_property
    def boundary(self) -> np.ndarray:
        """The blocked cells' outline as line segments (E, 2, 2): every cell side between a
        blocked cell and one that is not (or the outside of the grid), collinear neighbours
        joined into one segment (runs along each grid line, one array operation per axis). What a
        lidar sees of the map (``kcpmpc.world.Lidar.scan``'s ``segments``)."""
        b = np.pad(self.blocked, 1)
        x0, y0 = self.origin
        r = self.resolution
        # sides at x = x0 + i r (i = 0 .. nx) along y, and at y = y0 + j r along x
        i, j0, j1 = _runs(b[1:, 1:-1] != b[:-1, 1:-1])
        j, i0, i1 = _runs((b[1:-1, 1:] != b[1:-1, :-1]).T)
        vertical = np.stack([np.c_[x0 + i * r, y0 + j0 * r], np.c_[x0 + i * r, y0 + j1 * r]], axis=1)
        horizontal = np.stack([np.c_[x0 + i0 * r, y0 + j * r], np.c_[x0 + i1 * r, y0 + j * r]], axis=1)
        return np.concatenate([vertical, horizontal]).astype(float)

    def pieces_near(self, p: np.ndarray, radius: float) -> List[Polygon]:
        """Every piece within ``radius`` of the point ``p``, nearest first by its exact signed
        distance (the kind's ``stacked_distance`` on the pieces whose bounding circles come
        within ``radius``: ranked by the circles, a small piece beside ``p`` would come after
        large ones whose circles hold ``p``, and a caller keeping the first few would drop it);
        the same objects at every call."""
        centres, radii = self._circles
        d = np.hypot(centres[:, 0] - float(p[0]), centres[:, 1] - float(p[1])) - radii
        idx = np.flatnonzero(d <= radius)
        if not len(idx):
            return []
        params, anchors = self._stacked
        rel = np.asarray(p, dtype=float)[:2] - anchors[idx]
        d = type(self.pieces[0]).stacked_distance(rel[None], params[idx], self.max_vertices)[0]
        keep = d <= radius
        idx, d = idx[keep], d[keep]
        return [self.pieces[i] for i in idx[np.argsort(d, kind="stable")]]

    @cached_property
    def _stacked(self) -> Tuple[np.ndarray, np.ndarray]:
        """The pieces' slot parameters stacked at ``max_vertices`` and their anchors."""
        return type(self.pieces[0]).stack(self.pieces, self.max_vertices), anchor_points(self.pieces)

    def to_dict(self) -> dict:
        """The scenario file's ``map`` block it was read from (else the grid's own numbers)."""
        if self.source is not None:
            return dict(self.source)
        return {"resolution": self.resolution, "origin": [*self.origin.tolist(), 0.0]}


# -- reading the ROS map_server format ------------------------------------------------------------
def _read_image(path: Path, name: str) -> np.ndarray:
    """The pixels of a PGM/PNG (any format Pillow reads): its size and dimensions checked from
    the file and its header before decoding (``kcpmpc.core.formats.open_map_image``)."""
    from PIL import UnidentifiedImageError

    with open_map_image(path, name) as img:
        try:
            if img.mode in ("L", "I;16", "I", "F"):
                return np.asarray(img)
            return np.asarray(img.convert("RGBA" if "A" in img.getbands() else "RGB"))
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
            raise ValueError(f"{name}: cannot read {str(path)!r} as an image ({' '.join(str(exc).split())})") from None


def map_from_dict(d: Any, base: Optional[Path] = None, where: str = "map") -> OccupancyMap:
    """The map of a scenario file's ``map`` block (docs/scenario-format.md): ``{"yaml": PATH}``
    (a ROS map YAML) or the map YAML's own fields (``image``, ``resolution``, ``origin`` [x, y,
    yaw], ``occupied_thresh``, ``free_thresh``, ``negate``, ``mode``) and ``unknown_blocked``;
    relative paths are taken from ``base``. ``where`` names the block in messages."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: must be an object, got {show(d)}")
    for key in d:
        if key not in _MAP_KEYS:
            raise ValueError(f"{where}: unknown key {key!r}; known: {', '.join(_MAP_KEYS)}")
    base = Path(".") if base is None else base
    if "yaml" in d:
        if set(d) - {"yaml", "unknown_blocked"}:
            raise ValueError(f"{where}: give either yaml or the map's own fields, not both")
        path = d["yaml"]
        if not isinstance(path, str) or not path:
            raise ValueError(f"{where}.yaml: must be a path, got {show(path)}")
        m = read_map_yaml(base / path, unknown_blocked=_flag(f"{where}.unknown_blocked", d.get("unknown_blocked", True)))
        m.source = dict(d)
        return m
    for key in ("image", "resolution", "origin"):
        if key not in d:
            raise ValueError(f"{where}.{key}: required")
    image = d["image"]
    if not isinstance(image, str) or not image:
        raise ValueError(f"{where}.image: must be a path, got {show(image)}")
    resolution = check_number(f"{where}.resolution", d["resolution"], greater_than=0.0)
    origin = check_array(f"{where}.origin", d["origin"], ndim=1)
    if origin.shape != (3,):
        raise ValueError(f"{where}.origin: must be [x, y, yaw], got {show(d['origin'])}")
    if origin[2] != 0.0:
        raise ValueError(f"{where}.origin: a rotated map (yaw {origin[2]:g}) is not supported; yaw must be 0")
    occ = check_number(f"{where}.occupied_thresh", d.get("occupied_thresh", 0.65), at_least=0.0, at_most=1.0)
    free = check_number(f"{where}.free_thresh", d.get("free_thresh", 0.196), at_least=0.0, at_most=1.0)
    if free > occ:
        raise ValueError(f"{where}.free_thresh: must be <= occupied_thresh ({occ:g}), got {free:g}")
    negate = d.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, float):
        raise ValueError(f"{where}.negate: must be 0 or 1 (or false/true), got {show(negate)}")
    mode = d.get("mode", "trinary")
    if mode != "trinary":
        raise ValueError(f"{where}.mode: only 'trinary' is supported, got {show(mode)}")
    path = Path(image) if Path(image).is_absolute() else base / image
    pixels = _read_image(path, f"{where}.image")
    return OccupancyMap.from_image(pixels, resolution, origin[:2], occ, free, bool(negate),
                                   unknown_blocked=_flag(f"{where}.unknown_blocked", d.get("unknown_blocked", True)),
                                   source=dict(d))


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name}: must be true or false, got {show(value)}")
    return value


def read_map_yaml(path: "str | Path", unknown_blocked: bool = True) -> OccupancyMap:
    """A ROS ``map_server`` map YAML and its image (relative to the YAML's folder); every error
    is one line naming the file and the field."""
    path = Path(path)
    try:
        data = read_map_yaml_document(path)
    except InputFileError as exc:
        raise ValueError(f"map.yaml: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: must be a YAML mapping of the map's fields, got {show(data)}")
    if "yaml" in data or "unknown_blocked" in data:
        raise ValueError(f"{path}: unknown key {'yaml' if 'yaml' in data else 'unknown_blocked'!r} in a map YAML")
    try:
        return map_from_dict({**data, "unknown_blocked": unknown_blocked}, path.parent)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


# -- a plant that also sees the map -----------------------------------------------------------------
class MapPlant:
    """``plant`` in a mapped world: ``obstacles()`` are the inner plant's and the map's pieces
    within ``radius`` of the robot (``OccupancyMap.pieces_near``; choose ``radius`` to cover the
    MPC's reach over its horizon), at most the ``max_pieces`` nearest (None: all; the MPC keeps
    the nearest to its plan in its slots, and the cost of its varying list grows with the list).
    ``collided()`` is the inner plant's; ``query_ms`` and ``piece_counts`` record each step's
    query."""

    def __init__(self, plant: Any, system: System, occupancy: OccupancyMap, radius: float = 2.0,
                 max_pieces: Optional[int] = 24):
        self.plant, self.system, self.map = plant, system, occupancy
        self.radius = check_number("radius", radius, greater_than=0.0)
        self.max_pieces = None if max_pieces is None else check_number("max_pieces", max_pieces, integer=True,
                                                                        at_least=1)
        self.dt = plant.dt
        self.query_ms: List[float] = []
        self.piece_counts: List[int] = []
        self._near: List[Polygon] = []
        self.n_pieces = len(self.map.pieces)   # built once, before the run

    @property
    def t(self) -> float:
        return self.plant.t

    def _query(self, x: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        self._near = self.map.pieces_near(self.system.position(x), self.radius)[:self.max_pieces]
        self.query_ms.append(1e3 * (time.perf_counter() - t0))
        self.piece_counts.append(len(self._near))
        return x

    def reset(self, x0: Optional[np.ndarray] = None, seed: Any = None) -> np.ndarray:
        self.query_ms, self.piece_counts = [], []
        return self._query(self.plant.reset(x0, seed))

    def apply(self, u: np.ndarray) -> np.ndarray:
        return self._query(self.plant.apply(u))

    def obstacles(self) -> List[Obstacle]:
        return [*self.plant.obstacles(), *self._near]

    def collided(self) -> bool:
        return bool(self.plant.collided())

    def record(self) -> dict:
        """The result file's map fields: the pieces given each step and the query time [ms]."""
        ms = np.asarray(self.query_ms if self.query_ms else [0.0])
        return {"map": self.map.to_dict(), "map_pieces": len(self.map.pieces),
                "map_pieces_per_step": list(self.piece_counts),
                "map_query_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95))}}
