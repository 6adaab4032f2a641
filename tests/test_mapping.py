"""The map built from scans (kcpmpc.perception.mapping) against an independent oracle: scans of a
known shapely polygon cast with shapely (not kcpmpc's lidar); the occupied cells lie within the
sensor noise and one cell of the polygon's boundary, no free cell lies inside the polygon, and the
reference generator planning on the map routes round a dead end seen once."""
import math

import numpy as np
import pytest
import shapely

from kcpmpc.core import LaserScan
from kcpmpc.perception import MappingPerception, ScanMap
from kcpmpc.planning import ReferenceGenerator

#: a non-convex L-shaped obstacle (its notch is a dead end seen from the lower left)
L_SHAPE = shapely.Polygon([(2, 1), (4, 1), (4, 3), (3, 3), (3, 2), (2, 2)])


def shapely_scan(polygon, pose, n=360, range_max=6.0, sigma=0.0, rng=None) -> LaserScan:
    """A scan of ``polygon`` from ``pose`` by shapely's ray-boundary intersections; +inf where a
    beam hits nothing within ``range_max``, Gaussian noise of ``sigma`` on the returns."""
    pose = np.asarray(pose, dtype=float)
    a = -math.pi + 2 * math.pi / n * np.arange(n)
    ends = pose[:2] + range_max * np.column_stack([np.cos(a + pose[2]), np.sin(a + pose[2])])
    rays = shapely.linestrings(np.stack([np.broadcast_to(pose[:2], ends.shape), ends], axis=1))
    hits = shapely.intersection(rays, polygon.boundary)
    r = np.where(shapely.is_empty(hits), np.inf, shapely.distance(shapely.Point(pose[:2]), hits))
    if sigma:
        r = r + sigma * rng.standard_normal(n)
    return LaserScan(-math.pi, 2 * math.pi / n, r, 0.05, range_max, pose, noise_std=sigma)


def cell_squares(m: ScanMap, ij: np.ndarray):
    lo = m.lower + ij * m.resolution
    return shapely.box(lo[:, 0], lo[:, 1], lo[:, 0] + m.resolution, lo[:, 1] + m.resolution)


@pytest.mark.parametrize("sigma", [0.0, 0.02])
def test_occupied_cells_lie_on_the_boundary_and_no_free_cell_inside(sigma):
    rng = np.random.default_rng(3)
    m = ScanMap((0, 0), (6, 5), 0.1)
    for pose in [(0.5, 0.5, 0.3), (5.5, 4.5, -2.0), (1.0, 4.0, 0.0), (5.5, 0.5, 2.5)]:
        m.update(shapely_scan(L_SHAPE, pose, sigma=sigma, rng=rng))
    state = m.state
    occupied, free = np.argwhere(state == 1), np.argwhere(state == 0)
    assert len(occupied) > 60 and len(free) > 2000
    centres = m.lower + (occupied + 0.5) * m.resolution
    # within the noise (3 sigma) and one cell of the boundary
    assert shapely.distance(shapely.points(centres), L_SHAPE.boundary).max() <= 3 * sigma + m.resolution
    # no free cell inside: not even one cell square wholly within the polygon
    assert not shapely.within(cell_squares(m, free), L_SHAPE).any()
    # every side of the polygon was seen: its boundary is within one cell of an occupied cell
    sides = shapely.segmentize(L_SHAPE.boundary, 0.05)
    pts = shapely.points(np.asarray(sides.coords))
    assert shapely.distance(pts, shapely.multipoints(centres)).max() <= math.sqrt(2) * m.resolution + 3 * sigma


def test_no_return_beams_clear_to_range_max_and_failed_readings_change_nothing():
    m = ScanMap((-5, -5), (5, 5), 0.1)
    n = 8
    pose = np.zeros(3)
    m.update(LaserScan(0.0, 2 * math.pi / n, np.full(n, np.nan), 0.05, 4.0, pose))
    assert m.version == 0 and not m.log_odds.any()            # NaN: a failed reading
    m.update(LaserScan(0.0, 2 * math.pi / n, np.full(n, 0.01), 0.05, 4.0, pose))
    assert not m.log_odds.any()                                # below range_min: failed too
    m.update(LaserScan(0.0, 2 * math.pi / n, np.full(n, np.inf), 0.05, 4.0, pose))
    free = m.state == 0
    centres = m.lower + (np.argwhere(free) + 0.5) * m.resolution
    assert free.any() and not (m.state == 1).any()
    assert np.hypot(*centres.T).max() <= 4.0 + m.resolution   # cleared up to range_max, not beyond
    assert m.distance(np.zeros((1, 2)))[0] >= m.distance_cap - math.sqrt(2) * m.resolution - 1e-9   # nothing occupied: the cap


def test_version_changes_with_the_occupied_cells_only():
    m = ScanMap((0, 0), (6, 5), 0.1)
    scan = shapely_scan(L_SHAPE, (0.5, 0.5, 0.3))
    m.update(scan)
    v = m.version
    assert v > 0 and m.occupancy.blocked.sum() == m.occupied.sum()
    m.update(scan)                # the same cells occupied again: no change of the map's blocked set
    assert m.version == v
    m.reset()
    assert not m.occupied.any() and m.version > v


def test_mapping_perception_builds_the_map_and_forgets_it_on_reset():
    p = MappingPerception(ScanMap((0, 0), (6, 5), 0.1))
    p.update(shapely_scan(L_SHAPE, (0.5, 0.5, 0.3)))
    assert p.map.occupied.any() and len(p.mapping_ms) == 1
    p.reset()
    assert not p.map.occupied.any() and p.mapping_ms == []
    with pytest.raises(ValueError, match="perception.map: must be a ScanMap"):
        MappingPerception("map")


def test_bad_map_settings_are_one_line():
    for kw, match in [({"resolution": 0.0}, "map.resolution"), ({"miss": 0.2}, "map.miss"),
                      ({"clamp": (1.0, 2.0)}, "map.clamp"), ({"resolution": 1e-4}, "map.resolution")]:
        with pytest.raises(ValueError, match=match):
            ScanMap((0, 0), (6, 5), **{"resolution": 0.1, **kw})
    with pytest.raises(ValueError, match="map.upper"):
        ScanMap((0, 0), (0, 5))
    assert ScanMap.for_box((0, 0), (50, 50), 0.1).resolution == pytest.approx(0.2, rel=1e-2)


def test_the_route_keeps_out_of_a_dead_end_seen_once():
    """A U-shaped dead end between the robot and its target: once the map holds it, the route goes
    round it, even when no obstacle is given at all (the walls have left the scan); its unseen far
    sides are assumed free (the free-space assumption)."""
    u = shapely.Polygon([(3, 1), (4, 1), (4, 4), (3, 4), (3, 3.8), (3.8, 3.8), (3.8, 1.2), (3, 1.2)])
    m = ScanMap((0, 0), (7, 5), 0.1)
    ref = ReferenceGenerator(workspace=((0, 0), (7, 5)), resolution=0.1, margin=0.1, static_map=m, replan_every=1)
    position, target = np.array([1.0, 2.5]), np.array([6.0, 2.5])
    ref(position, target, [], 0.0, 0.0, 0.2)
    assert shapely.intersects(shapely.LineString(ref.path_), u)   # nothing seen: straight through
    m.update(shapely_scan(u, (1.0, 2.5, 0.0)))
    ref(position, target, [], 0.1, 0.0, 0.2)
    path = shapely.LineString(ref.path_)
    assert not shapely.intersects(path, u.convex_hull)            # not into the dead end, nor through it
    seen = shapely.union_all(cell_squares(m, np.argwhere(m.state == 1)))
    assert shapely.distance(path, seen) >= 0.2                    # clear of what was seen by the radius
    assert np.allclose(ref.path_[-1], target, atol=0.1)


def scanned_map(resolution=0.1) -> ScanMap:
    m = ScanMap((0, 0), (6, 5), resolution)
    for pose in [(0.5, 0.5, 0.3), (5.5, 4.5, -2.0), (1.0, 4.0, 0.0)]:
        m.update(shapely_scan(L_SHAPE, pose))
    return m


def test_distance_field_kept_by_tiles_is_the_capped_distance_between_cell_centres():
    m = ScanMap((0, 0), (6, 5), 0.1, distance_cap=1.0)
    rng = np.random.default_rng(1)
    P = rng.uniform((0, 0), (6, 5), size=(400, 2))
    for pose in [(0.5, 0.5, 0.3), (5.5, 4.5, -2.0), (1.0, 4.0, 0.0)]:
        m.update(shapely_scan(L_SHAPE, pose))
        near = P[np.hypot(*(P - pose[:2]).T) < 1.5]   # a few tiles refreshed at a time
        m.distance(near)
        got = m.distance(P)
        # oracle: brute-force distances between the cells' centres, capped
        cell = np.clip(np.floor((P - m.lower) / m.resolution).astype(int), 0, np.array(m.shape) - 1)
        occ = np.argwhere(m.occupied)
        exact = np.minimum(np.hypot(*(cell[:, None, :] - occ[None]).transpose(2, 0, 1)).min(axis=1) * m.resolution, 1.0)
        gap = np.hypot(*(P - m.lower - (cell + 0.5) * m.resolution).T)
        assert np.allclose(got, exact - m.resolution / math.sqrt(2) - gap)
        # a lower bound of the exact distance to the occupied squares (shapely)
        squares = shapely.union_all(cell_squares(m, occ))
        assert np.all(got <= shapely.distance(shapely.points(P), squares) + 1e-9)


def test_pieces_near_cover_the_occupied_and_shadowed_cells_and_are_kept_while_unchanged():
    m = scanned_map()
    blocked = m.blocked
    state = m.state
    assert (blocked & (state == 0)).sum() == 0 and (blocked & (state == -1)).any()   # shadows, never free cells
    occ = np.argwhere(state == 1)
    near_occ = np.hypot(*((np.argwhere(state == -1)[:, None] - occ[None]) * m.resolution).transpose(2, 0, 1)).min(axis=1)
    assert np.array_equal(np.argwhere(blocked & (state == -1)), np.argwhere(state == -1)[near_occ <= m.shadow + 1e-9])
    p = np.array([1.0, 1.0])
    pieces = m.pieces_near(p, 2.5)
    union = shapely.union_all([shapely.Polygon(q.vertices) for q in pieces]).buffer(1e-9)
    squares = cell_squares(m, np.argwhere(blocked))
    within = squares[shapely.distance(squares, shapely.Point(p)) <= 2.5]
    assert len(within) > 20 and shapely.covers(union, within).all()
    gaps = shapely.distance(np.array([shapely.Polygon(q.vertices) for q in pieces]), shapely.Point(p))
    assert np.all(np.diff(gaps) >= -1e-9) and gaps.max() <= 2.5 + 1e-9   # nearest first, exactly (shapely)
    assert all(a is b for a, b in zip(pieces, m.pieces_near(p, 2.5)))   # unchanged: the same objects
    m.update(shapely_scan(shapely.box(0.2, 0.2, 0.4, 2.0), (1.0, 1.0, 0.0)))   # a new wall near p
    again = m.pieces_near(p, 2.5)
    assert any(q not in pieces for q in again)
    union = shapely.union_all([shapely.Polygon(q.vertices) for q in again]).buffer(1e-9)
    squares = cell_squares(m, np.argwhere(m.blocked))
    assert shapely.covers(union, squares[shapely.distance(squares, shapely.Point(p)) <= 2.5]).all()


def test_depths_end_where_the_map_holds_free_cells():
    wall = shapely.box(2.0, 0.5, 2.1, 4.5)   # a thin wall, 0.1 m thick
    m = ScanMap((0, 0), (6, 5), 0.05)
    left, right = (1.0, 2.5, 0.0), (3.5, 2.5, math.pi)
    scan = shapely_scan(wall, left)
    pts, sensor = scan.points(), np.array(left[:2])
    assert np.allclose(m.depths(pts, sensor, 0.2), 0.2)      # an empty map: unknown, the whole depth
    m.update(scan)
    assert np.allclose(m.depths(pts, sensor, 0.2)[1:-1], 0.2)   # the wall's back not seen yet (beside its ends: free)
    m.update(shapely_scan(wall, right))                      # now the far side's free cells are known
    d = m.depths(pts, sensor, 0.2)
    backs = pts + (pts - sensor) / np.hypot(*(pts - sensor).T)[:, None] * d[:, None]
    assert (d < 0.2).mean() > 0.25 and shapely.distance(shapely.points(backs), wall).max() <= 0.1
    free = m.state == 0
    ij = np.floor((backs - m.lower) / m.resolution).astype(int)
    assert not free[ij[:, 0], ij[:, 1]].any()                 # no back in a free cell


def test_mapping_perception_gives_the_map_pieces_near_the_sensor():
    p = MappingPerception(ScanMap((0, 0), (6, 5), 0.1), radius=2.0)
    out = p.update(shapely_scan(L_SHAPE, (0.5, 0.5, 0.3)))
    pieces = p.map.pieces_near(np.array([0.5, 0.5]), 2.0)
    assert pieces and all(any(q is o for o in out) for q in pieces) and p.piece_counts == [len(pieces)]
    assert p.slots["polygon"][0] == p.shapes.polygon_slots + p.map_slots
    assert p.record()["scan_map_pieces_per_step"] == [len(pieces)]


def test_with_the_map_only_movers_into_seen_free_space_are_given_beside_its_pieces():
    # a static L seen from a moving sensor: its hulls are not given, the map's pieces stand for
    # it and cover every return; a box that drives into space the beams had seen through is given
    import dataclasses

    p = MappingPerception(ScanMap((0, 0), (6, 5), 0.1), radius=3.0)
    assert "wall" not in p.slots
    for k in range(12):
        pose = (0.5 + 0.05 * k, 0.5 + 0.02 * k, 0.3)
        scan = dataclasses.replace(shapely_scan(L_SHAPE, pose), t=0.1 * k)
        out = p.update(scan)
        pieces = p.map.pieces_near(np.array(pose[:2]), 3.0)[:p.max_pieces]
        assert len(out) == len(pieces) and all(a is b for a, b in zip(out, pieces))
    covered = shapely.union_all([shapely.Polygon(q.vertices) for q in out]).buffer(1e-9)
    assert shapely.contains(covered, shapely.points(scan.points())).all()
    given = []
    for k in range(12):   # a 0.4 m box crossing at 1 m/s in front of the sensor, on seen-free cells
        box = shapely.box(0.8 + 0.1 * k, 2.0, 1.2 + 0.1 * k, 2.4)
        scan = dataclasses.replace(shapely_scan(shapely.union(L_SHAPE, box), (1.0, 0.7, 0.3)), t=1.2 + 0.1 * k)
        given.append([o for o in p.update(scan) if o.track_id is not None])
    assert given[-1] and all(np.hypot(*o.velocity) > 0.3 for o in given[-1])
    assert all(shapely.Polygon(o.vertices).intersects(box) for o in given[-1])


def test_a_return_on_a_cell_side_marks_the_cell_behind_it():
    box = shapely.box(0.2, 0.2, 1.0, 1.8)   # its right side on the grid line x = 1.0
    m = ScanMap((0, 0), (2, 2), 0.1)
    m.update(shapely_scan(box, (1.5, 1.0, math.pi), n=90, range_max=1.0))
    occupied = np.argwhere(m.state == 1)
    assert len(occupied) > 5 and set(occupied[:, 0].tolist()) == {9}   # the box's cells, not the free ones at x >= 1


def test_a_route_through_unknown_space_keeps_the_passages_the_robot_fits():
    """A wall across the box with a 0.4 m gap, seen from one side: on the map of the scans with
    the options ``--obstacles lidar`` plans with (``scan_map_options``: half a cell of margin)
    the route leads through the gap to the target, clear of the wall by the radius; with a
    whole cell of margin (a given map's) the gap is closed and the target out of reach, which
    an optimistic route could only learn by exploring the whole region first."""
    from kcpmpc.integrations import scan_map_options

    wall = shapely.union(shapely.box(3.0, 0.0, 3.5, 2.3), shapely.box(3.0, 2.7, 3.5, 5.0))
    m = ScanMap((0, 0), (6, 5), 0.1)
    m.update(shapely_scan(wall, (1.5, 2.5, 0.0)))
    position, target, radius = np.array([1.5, 2.5]), np.array([5.0, 1.0]), 0.05
    ref = ReferenceGenerator(**scan_map_options(m))
    ref(position, target, [], 0.0, 0.0, radius)
    path = shapely.LineString(ref.path_)
    assert np.allclose(ref.path_[-1], target)
    assert shapely.intersects(path, shapely.box(3.0, 2.3, 3.5, 2.7))   # through the gap
    assert shapely.distance(path, wall) >= radius
    whole = ReferenceGenerator(**{**scan_map_options(m), "margin": m.resolution})
    whole(position, target, [], 0.0, 0.0, radius)
    assert not np.allclose(whole.path_[-1], target, atol=0.5)
