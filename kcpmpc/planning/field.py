"""The reference generator's distance field and grid (``ObstacleField``, the first layer of
``ReferenceGenerator``; data flow: ``extents`` -> ``field`` -> ``route`` -> ``replans`` ->
``waypoint`` -> ``reference``).

The grid: cell centres over the workspace box (given, or else the bounding box of the position,
the target and any obstacle ``center``/``vertices`` attributes, padded by ``AUTO_PAD``; enlarged
once to ``AUTO_PAD_LARGE`` when the target cannot be reached). The distance field ``min_i sd_i``
is evaluated vectorised, each obstacle on the cells near its bounding circle only (``_grid_field``)
and swept at its measured velocity over ``prediction_horizon`` (``extents.swept_distance``).
Obstacles at rest are static: their field is cached and reused while the same static scene (by
value for kcpmpc shapes, by identity otherwise) and the same box are planned on. A cell is blocked
if the field is below ``Delta + radius + margin``. Walls of an explicit workspace block cells
closer than ``radius + margin`` (Delta is the margin of the obstacle predictions, not of the box).
A static map (``static_map``) adds its ``distance`` to the static field. The grid carries its
``Blockers`` (``grid.Blockers``): bounds that show a segment clear without sampling it.

A position inside the blocked cells leads out along the gradient of the distance field, or to the
nearest free cell (``_exit_point``).
"""
from __future__ import annotations

import logging
import math
from typing import Any, Optional, Sequence, Set, Tuple

import numpy as np
from scipy import ndimage

from .extents import SCREEN_SLACK, Extents, is_static, same_values, swept_distance
from .grid import Blockers, Grid
from .native import compiled_search_library
from ..world import Obstacle

__all__ = ["AUTO_PAD", "AUTO_PAD_LARGE", "MAX_CELLS", "ObstacleField"]

#: one logger for all the layers of the reference generator
logger = logging.getLogger("kcpmpc.planning.reference")

AUTO_PAD = 1.0          # padding of the automatic workspace box [m]
AUTO_PAD_LARGE = 3.0    # padding used once when the target is unreachable in the automatic box
MAX_CELLS = 4_000_000   # larger grids are refused (explicit workspace) or coarsened (automatic)


class ObstacleField:
    """The distance field of the obstacles and the grid of the free space tightened by
    ``Delta + radius + margin`` (see the module docstring): the first layer of
    ``ReferenceGenerator``, which sets the settings and the state declared here."""

    # settings (``ReferenceGenerator``'s)
    resolution: float
    margin: float
    prediction_horizon: float
    static_map: Any
    # kept across episodes (caches keyed by value)
    _bounds: Optional[Tuple[np.ndarray, np.ndarray]]   # the explicit workspace, or None
    _static_cache: Any   # (box, resolution, static scene key, field, its cap, the static map's
    #                      version, the static obstacles' Blockers rows)
    _base: Any       # (static field, (need, wall inflation), the clearance without movers)
    _geometry: Any   # (resolution, lower, upper, the cells, their wall distance)
    # per episode (``ReferenceGenerator.reset``)
    _box: Any        # (lower, upper) of the current grid
    _auto_pad: float
    _n_static: int
    _extents: Any    # (ids of the obstacles, their Extents, the obstacles)
    _scene: Any      # (delta, radius) of the last plan or periodic check
    _squeeze: bool   # an escape found the target out of reach: plan without ``margin``
    _exits: dict     # this call's exit points (``_exit_point``)
    _warned: Set[str]

    def _warn_once(self, kind: str, message: str, level: int = logging.WARNING) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            logger.log(level, message)

    def _near(self, obstacles: Sequence[Any], t: float, lower, upper, pad: float) -> list:
        """The obstacles that can come within ``pad`` of the box [lower, upper] (all of them
        when they are not kcpmpc shapes). The index of the extents is kept while the same
        obstacle objects are passed."""
        ext = self._extents_of(obstacles)
        if ext is None:
            return list(obstacles)
        return [obstacles[i] for i in ext.near(t, lower, upper, pad, self.prediction_horizon)]

    def _extents_of(self, obstacles: Sequence[Any]) -> Optional[Extents]:
        """The extents of these obstacles, None when there are none or some are not kcpmpc
        shapes: kept while the same objects are passed, rebuilt for new ones (measured
        snapshots)."""
        key = tuple(map(id, obstacles))
        if self._extents is None or self._extents[0] != key:
            previous = self._extents[1] if self._extents is not None else None
            ext: Optional[Extents] = Extents(obstacles, previous) if obstacles else None
            if ext is not None and not ext.registered:
                ext = None
            self._extents = (key, ext, obstacles)  # the objects keep their ids
        return self._extents[1]

    def _split(self, obstacles: Sequence[Any], t: float):
        """(static obstacles, moving obstacles, the key of the static ones: by value when they
        are kcpmpc shapes, so that measured snapshots of an unchanged scene reuse the static
        field, else by identity)."""
        ext = self._extents_of(obstacles)
        if ext is not None:
            mask = ext.static
            static = [o for o, k in zip(obstacles, mask) if k]
            moving = [o for o, k in zip(obstacles, mask) if not k]
            return static, moving, ("value", ext.static_fingerprint)
        static = [o for o in obstacles if is_static(o, t)]
        ids = set(map(id, static))
        return static, [o for o in obstacles if id(o) not in ids], ("identity", tuple(map(id, static)),
                                                                    tuple(static))

    @staticmethod
    def _same_key(a, b) -> bool:
        if a is None or b is None or a[0] != b[0]:
            return False
        return same_values(a[1], b[1]) if a[0] == "value" else a[1] == b[1]

    def _field(self, obstacles: Sequence[Any], P: np.ndarray, t: float, cap: float,
               among: Optional[np.ndarray] = None) -> np.ndarray:
        """The swept distance field at the points ``P``, exact where it is below ``cap`` (only
        the obstacles that can come that close are evaluated; elsewhere it may be larger), of
        the obstacles selected by the mask ``among`` (kcpmpc shapes only; None: all)."""
        ext = self._extents_of(obstacles)
        if ext is None:
            d, rest = np.full(len(P), np.inf), list(obstacles)
        else:
            idx = ext.near(t, P.min(axis=0), P.max(axis=0), cap, self.prediction_horizon)
            if among is not None:
                idx = idx[among[idx]]
            # discs (the distance is the bounding circle's) that are not swept (at rest, or no
            # prediction horizon): one array operation
            swept: Any
            if self.prediction_horizon == 0.0 and ext.only_circles:
                plain, swept = idx, idx[:0]
            else:
                mask = ext.is_circle[idx] & ((self.prediction_horizon == 0.0) | ext.static[idx])
                plain, swept = idx[mask], idx[~mask]
            if len(plain):
                c = ext.circles(t, 0.0)[0][plain]
                dc = np.hypot(P[:, None, 0] - c[:, 0], P[:, None, 1] - c[:, 1]) - ext.extent[plain]
                d = dc.min(axis=1)
            else:
                d = np.full(len(P), np.inf)
            if self.prediction_horizon == 0.0:
                # the other kinds where they are: Obstacle.signed_distance's arithmetic, without
                # its per-call motion model (the displacements are the extents' own)
                offset = ext.displacement(t) if t != 0.0 else None   # at t = 0 every one is where it starts
                for i in swept.tolist():
                    np.minimum(d, obstacles[i].static_distance(P if offset is None else P - offset[i]), out=d)
                return d
            rest = [obstacles[i] for i in swept]
        for o in rest:
            np.minimum(d, swept_distance(o, P, t, self.prediction_horizon, self.resolution), out=d)
        return d

    def _grid_field(self, obstacles, grid: "Grid", t, cap, static: bool,
                    into: Optional[np.ndarray] = None, less: float = 0.0) -> np.ndarray:
        """The field of the static (``static``) or of the moving ones among ``obstacles`` on the
        grid's cells (nx, ny), exact below ``cap``: each obstacle is evaluated only on the cells
        of its bounding square grown by ``cap`` (cost: the cells near each obstacle, not
        obstacles x cells; the discs, the obstacles whose distance is their bounding circle's,
        in C where the library is compiled, without ``prediction_horizon``). The extents are
        those of all the obstacles (kept between calls).
        ``into``: an (nx, ny) array lowered in place to the field less ``less`` (returned)."""
        lower, res, nx, ny = grid.lower, grid.resolution, grid.nx, grid.ny
        d = np.full((nx, ny), np.inf) if into is None else into
        ext = self._extents_of(obstacles)
        if ext is None:
            chosen = [o for o in obstacles if is_static(o, t) == static]
            if chosen:
                np.minimum(d, self._field(chosen, grid.centres, t, cap).reshape(nx, ny) - less, out=d)
            return d
        idx = ext.near(t, lower, lower + res * np.array([nx, ny]), cap, self.prediction_horizon)
        idx = idx[ext.static[idx] == static]
        centres, radii = ext.circles(t, self.prediction_horizon)
        # each one's window of cells (np.floor / np.ceil of the bounding square's corners, held to
        # the grid), in floats: a few obstacles
        (lx, ly), rc = lower.tolist(), radii.tolist()
        windows = []
        for k, (cx, cy) in zip(idx.tolist(), centres[idx].tolist()):
            grow = rc[k] + cap
            windows.append((k, min(max(math.floor(((cx - grow) - lx) / res), 0), nx),
                            min(max(math.floor(((cy - grow) - ly) / res), 0), ny),
                            min(max(math.ceil(((cx + grow) - lx) / res), 0), nx),
                            min(max(math.ceil(((cy + grow) - ly) / res), 0), ny)))
        cells = grid.centres.reshape(nx, ny, 2)
        # as in _field: Obstacle.signed_distance's arithmetic (at t = 0 without the zero displacement)
        offset = ext.displacement(t) if self.prediction_horizon == 0.0 and t != 0.0 else None
        library = compiled_search_library() if self.prediction_horizon == 0.0 else None
        if library is not None and d.flags.c_contiguous and d.dtype == np.float64 and grid.centres.flags.c_contiguous:
            # the discs in C (``native``'s grid_discs: the same operations as static_distance's):
            # per disc its window, displacement, centre at rest and radius
            shift = offset.tolist() if offset is not None else None
            discs = [(i0, j0, i1, j1, *(shift[k] if shift is not None else (0.0, 0.0)), *ext.rows[k][:3])
                     for k, i0, j0, i1, j1 in windows if ext.rows[k][6]]
            if discs:
                rows = np.array(discs, dtype=float)
                library.discs(d.ctypes.data, ny, grid.centres.ctypes.data, rows.ctypes.data, len(rows), float(less))
                windows = [w for w in windows if not ext.rows[w[0]][6]]
        for k, i0, j0, i1, j1 in windows:
            if i1 <= i0 or j1 <= j0:
                continue
            P = cells[i0:i1, j0:j1].reshape(-1, 2)
            if self.prediction_horizon != 0.0:
                w = swept_distance(obstacles[k], P, t, self.prediction_horizon, self.resolution)
            else:
                w = obstacles[k].static_distance(P if offset is None else P - offset[k])
            block = d[i0:i1, j0:j1]
            np.minimum(block, w.reshape(i1 - i0, j1 - j0) - less, out=block)
        return d

    def _auto_box(self, position, target, obstacles) -> Tuple[np.ndarray, np.ndarray]:
        pts = [position, target]
        for o in obstacles:
            vertices = getattr(o, "vertices", None)
            center, rad = getattr(o, "center", None), getattr(o, "radius", None)
            if vertices is None and center is None and isinstance(o, Obstacle):
                center, rad = o.bounding
            try:
                if vertices is not None:
                    pts.extend(np.asarray(vertices, dtype=float).reshape(-1, 2))
                elif center is not None and rad is not None:
                    c, r = np.asarray(center, dtype=float).reshape(2), float(rad)
                    pts.extend([c - r, c + r])
            except (TypeError, ValueError):
                pass
        box = np.asarray(pts)
        box = box[np.all(np.isfinite(box), axis=1)]
        res = self.resolution
        lower = np.floor((box.min(axis=0) - self._auto_pad) / res) * res
        upper = np.ceil((box.max(axis=0) + self._auto_pad) / res) * res
        return lower, upper

    def _build_grid(self, position, target, obstacles, t, delta, radius) -> Grid:
        lower: Any
        upper: Any
        if self._bounds is not None:
            lower, upper = self._bounds
        else:
            lower, upper = self._box if self._box is not None else (None, None)
            if (lower is None or np.any(position < lower) or np.any(position > upper)
                    or np.any(target < lower) or np.any(target > upper)):
                lower, upper = self._auto_box(position, target, obstacles)
        self._box = (lower, upper)
        res = self.resolution
        if self._bounds is None and np.prod(np.ceil((upper - lower) / res)) > MAX_CELLS:
            res = float(math.sqrt(np.prod(upper - lower) / MAX_CELLS)) * 1.01
            self._warn_once("coarse", f"automatic workspace too large: resolution {res:.3f} m")
        g = self._geometry
        if g is None or g[0] != res or not (same_values(g[1], lower) and same_values(g[2], upper)):
            # cell centres and their distance to the box's walls: once per box
            nx, ny = (int(n) for n in np.maximum(2, np.ceil((upper - lower) / res)))
            xs, ys = lower[0] + (np.arange(nx) + 0.5) * res, lower[1] + (np.arange(ny) + 0.5) * res
            centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
            walls = np.minimum.outer(np.minimum(xs - lower[0], upper[0] - xs),
                                     np.minimum(ys - lower[1], upper[1] - ys)).ravel()
            g = self._geometry = (res, lower, upper, Grid(lower, res, nx, ny, centres,
                                                           np.ones((nx, ny), bool)), walls)
        cells, walls = g[3], g[4]

        static, moving, key = self._split(obstacles, t)
        margin = 0.0 if self._squeeze else self.margin
        need = delta + radius + margin
        c = self._static_cache
        if (c is not None and same_values(c[0][0], lower) and same_values(c[0][1], upper)
                and c[1] == res and c[4] >= need and self._same_key(c[2], key) and c[5] == self._map_version()):
            d_static = c[3]
        else:  # exact up to a little more than needed, so that a growing Delta can reuse it
            cap = need + 4 * res
            d_static = self._grid_field(obstacles, cells, t, cap, static=True).ravel()
            if self.static_map is not None:
                d_static = np.minimum(d_static, self.static_map.distance(cells.centres))
            self._static_cache = ((lower, upper), res, key, d_static, cap, self._map_version(), None)
        self._n_static = len(static)
        shape = (cells.nx, cells.ny)
        b = self._base
        if b is None or b[0] is not d_static or b[1] != (need, radius + margin):
            # the static field and the walls less the inflation, kept while they are the same
            base = d_static - need
            if self._bounds is not None:
                base = np.minimum(base, walls - (radius + margin))
            b = self._base = (d_static, (need, radius + margin), base.reshape(shape))
        clearance = b[2]
        if moving:   # lowered where the moving obstacles are (min(a, b) - c = min(a - c, b - c))
            clearance = self._grid_field(obstacles, cells, t, need, static=False, into=clearance.copy(), less=need)
        return Grid(lower, res, cells.nx, cells.ny, cells.centres, clearance >= 0, clearance,
                    self._blockers(obstacles, cells, t, need, radius + margin))

    def _blockers(self, obstacles, cells: Grid, t: float, need: float, wall: float) -> Optional[Blockers]:
        """The grid's ``Blockers`` (None without them: obstacles that are not kcpmpc shapes, or a
        static map): each obstacle's bounding circle at t (grown by its sweep over
        ``prediction_horizon``, and by half a cell for the sampled sweep's lowering) grown by
        ``need``, and for the static ones the kind's ``lower_bound_lines`` less ``need``; the
        box: the workspace less ``wall``, or the grid's cells."""
        if self.static_map is not None:
            return None
        ext = self._extents_of(obstacles)
        if ext is None and obstacles:
            return None
        c = self._static_cache
        if c[6] is None:   # the static obstacles' circles and lines, with the cached field
            rows = []
            static, table = (ext.static_index, ext.rows) if ext is not None else ([], [])
            for i in static:
                cx, cy, r = table[i][:3]
                lines, offsets = obstacles[i].lower_bound_lines()
                rows.append((cx, cy, r, [(a, b, o) for (a, b), o in zip(lines.tolist(), offsets.tolist())]))
            self._static_cache = c = c[:6] + (rows,)
        slack = SCREEN_SLACK
        reach = [(cx, cy, r + need + slack, [(a, b, o - need - slack) for a, b, o in rows])
                 for cx, cy, r, rows in c[6]]
        if ext is not None and ext.moving_index:
            h = self.prediction_horizon
            grow = 0.0 if h == 0.0 else 0.5 * self.resolution
            for i, cx, cy, r in ext.moving_circles(t):
                speed = math.hypot(ext.rows[i][3], ext.rows[i][4])
                reach.append((cx, cy, r + speed * h + grow + need + slack, []))
        if self._bounds is not None:
            (x0, y0), (x1, y1) = self._bounds[0].tolist(), self._bounds[1].tolist()
            inside = (x0 + wall, y0 + wall, x1 - wall, y1 - wall)
        else:
            (x0, y0) = cells.lower.tolist()
            inside = (x0, y0, x0 + cells.nx * cells.resolution, y0 + cells.ny * cells.resolution)
        return Blockers(reach, inside, (0.5 + 1e-9) * math.sqrt(2.0) * cells.resolution)

    def _exit_point(self, grid: Grid, p, obstacles, t, delta, radius) -> np.ndarray:
        """A free point leading out of the blocked region: along the gradient of the distance
        field, or else the nearest free cell. Kept for the rest of the call (``_exits``, emptied
        at every call: a plan's start and the call's waypoint are the same point)."""
        key = (id(grid), p.tobytes(), delta, radius)
        kept = self._exits.get(key)
        if kept is not None:
            return kept[1].copy()
        e = self._exit_from(grid, p, obstacles, t, delta, radius)
        self._exits[key] = (grid, e.copy())   # the grid kept alive with its id
        return e

    def _exit_from(self, grid: Grid, p, obstacles, t, delta, radius) -> np.ndarray:
        """``_exit_point`` computed."""
        h = 0.5 * grid.resolution
        P = p + np.array([[0.0, 0.0], [h, 0.0], [-h, 0.0], [0.0, h], [0.0, -h]])
        d = self._field(obstacles, P, t, delta + radius + self.margin + grid.resolution)
        with np.errstate(invalid="ignore"):   # no obstacle within reach: inf - inf, no gradient
            grad = np.array([d[1] - d[2], d[3] - d[4]]) / (2 * h)
        norm = float(np.hypot(*grad)) if np.all(np.isfinite(grad)) else 0.0
        if norm > 1e-6 and np.isfinite(d[0]):
            step = max(delta + radius + self.margin - d[0], 0.0) + grid.resolution
            e = p + step * grad / norm
            if grid.free_at(e[None])[0]:
                return e
        _, idx = ndimage.distance_transform_edt(~grid.free, return_indices=True)
        i, j = grid.cell(p)
        return grid.centres[idx[0][i, j] * grid.ny + idx[1][i, j]].copy()

    def _unchanged(self, obstacles, t, delta, radius) -> bool:
        """Whether the scene is the one of the last plan: every obstacle static (the same
        objects) and the same Delta and radius. A periodic replan would then find the same free
        space, so it is skipped (on large grids it is the tail of the control step)."""
        c = self._static_cache
        key = (delta, radius)
        if c is None or self._n_static != len(obstacles) or self._scene != key:
            self._scene = key
            return False
        static, moving, static_key = self._split(obstacles, t)
        return not moving and self._same_key(c[2], static_key) and c[5] == self._map_version()

    def _map_version(self) -> Any:
        """The static map's ``version`` (None: a map that never changes, or none)."""
        return getattr(self.static_map, "version", None)

    def _map_changed(self) -> bool:
        """Whether the static map changed since the last plan (which the current path may cross:
        ``_blocked`` checks the obstacles only, so it is not kept as it is)."""
        return self._static_cache is not None and self._static_cache[5] != self._map_version()

