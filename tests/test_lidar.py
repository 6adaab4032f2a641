"""The simulated lidar (kcpmpc.world.lidar) against shapely's exact distances, the scenario's
"lidar" block, and LidarPlant: the closed loop unchanged, its obstacles the perceived ones."""
import math

import numpy as np
import pytest
import shapely

from kcpmpc.perception import LidarPlant
from kcpmpc.world import RING_POINTS, Circle, Lidar, Polygon, SystemPlant, Unicycle, Wall, parse_scenario
from kcpmpc.world.scenario import ScenarioError

OBSTACLES = [Circle([1.5, 0.3], 0.4), Polygon([[-1.0, -2.0], [0.5, -1.5], [-0.5, -1.0]]),
             Wall([[-3.0, 2.0], [2.0, 2.5]], 0.1)]
TRUE = shapely.union_all([shapely.Point(1.5, 0.3).buffer(0.4, 4096),
                          shapely.Polygon([[-1.0, -2.0], [0.5, -1.5], [-0.5, -1.0]]),
                          shapely.LineString([[-3.0, 2.0], [2.0, 2.5]]).buffer(0.05, 4096)])


def test_each_return_is_the_exact_distance_along_its_beam():
    lidar = Lidar(beams=90, range_max=6.0, noise_std=0.0, fov=math.radians(270))
    pose = np.array([0.1, 0.2, 0.4])
    scan = lidar.scan(OBSTACLES, pose)
    assert len(scan.ranges) == 90
    assert scan.angles[0] == pytest.approx(-math.radians(135)) and scan.angles[-1] == pytest.approx(math.radians(135))
    for r, a in zip(scan.ranges, scan.angles + pose[2]):
        ray = shapely.LineString([pose[:2], pose[:2] + 6.0 * np.array([math.cos(a), math.sin(a)])])
        hit = ray.intersection(TRUE.boundary)
        if hit.is_empty:
            assert r == np.inf
        else:  # the nearest hit: exact on straight edges, on round ones within the ring's error
            true = min(shapely.Point(pose[:2]).distance(shapely.Point(c)) for c in shapely.get_coordinates(hit))
            point = shapely.Point(pose[:2] + r * np.array([math.cos(a), math.sin(a)]))
            assert point.distance(TRUE.boundary) <= 0.4 * (1 - math.cos(math.pi / RING_POINTS)) + 1e-9
            assert r == pytest.approx(true, abs=2e-4)
    noisy = Lidar(beams=90, range_max=6.0, noise_std=0.02, fov=math.radians(270)).scan(
        OBSTACLES, pose, rng=np.random.default_rng(0))
    hit = np.isfinite(scan.ranges)
    err = noisy.ranges[hit] - scan.ranges[hit]
    assert 0.01 < err.std() < 0.03 and noisy.noise_std == 0.02


def test_the_lidar_block_is_validated_like_the_rest_of_a_scenario():
    base = {"system": {"name": "unicycle"}, "start": [0, 0, 0], "targets": [[1, 1]]}
    s = parse_scenario({**base, "lidar": {"beams": 180, "noise_std": 0.0}})
    assert s.lidar == Lidar(beams=180, noise_std=0.0)
    assert parse_scenario(s.to_dict()).lidar == s.lidar
    assert parse_scenario(base).lidar is None
    for block, message in (({"beams": 0}, "lidar.beams"), ({"fov": 7.0}, "lidar.fov"),
                           ({"range": 3}, "lidar: unknown key 'range'"), ([], "lidar: must be an object"),
                           ({"range_min": 2.0, "range_max": 1.0}, "lidar.range_max")):
        with pytest.raises(ScenarioError, match=message):
            parse_scenario({**base, "lidar": block})


def test_a_lidar_plant_perceives_what_its_inner_plant_holds():
    system = Unicycle(dt=0.1)
    inner = SystemPlant(system, [Polygon([[1.0, -0.3], [1.5, -0.3], [1.5, 0.3], [1.0, 0.3]])])
    plant = LidarPlant(inner, system, Lidar())
    plant.reset(np.array([0.0, 0.0, 0.0]), seed=3)
    x = plant.apply(np.array([0.2, 0.0]))
    assert np.allclose(x, SystemPlant(system).reset(np.zeros(3)) + [0.02, 0.0, 0.0])
    seen = plant.obstacles()
    assert len(seen) == 1 and len(plant.track_counts) == 2 == len(plant.perception_ms)
    box = shapely.box(1.0, -0.3, 1.5, 0.3)
    assert shapely.Polygon(seen[0].vertices).intersection(box).area > 0.5 * 0.2 * 0.6
    with pytest.raises(ValueError, match="lidar: the plant has no scan"):
        LidarPlant(inner, system)


def _slab_range(o, d, boxes, range_max):
    """The exact ray-box intersection (the slab method, Kay & Kajiya 1986): the nearest entry
    t >= 0 of the ray o + t d into any box (K, 4), +inf for none within range_max."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1, t2 = (boxes[:, :2] - o) * inv, (boxes[:, 2:] - o) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    near = np.max(np.minimum(t1, t2), axis=1)
    far = np.min(np.maximum(t1, t2), axis=1)
    t = np.where((far >= np.maximum(near, 0.0)) & (near >= 0.0), near, np.inf)
    return float(min(t.min(), np.inf)) if float(t.min()) <= range_max else np.inf


def test_the_lidar_sees_a_maps_blocked_cells_exactly():
    """Every beam's range on a random map equals the exact ray-box intersection with the
    blocked cells' squares (slab method), from free poses; the map's outline segments cover
    exactly the blocked cells' boundary (shapely)."""
    from scipy import ndimage

    from kcpmpc.world import OccupancyMap
    g = ndimage.gaussian_filter(np.random.default_rng(5).normal(size=(60, 50)), 2.0)
    m = OccupancyMap(np.where(g > 0.4 * g.std(), 1, 0), 0.1, [-1.0, 0.5])
    boxes = m.cell_boxes(np.argwhere(m.blocked))
    union = shapely.union_all(shapely.set_precision(shapely.box(*boxes.T), 1e-6))  # snapped: exact sides meet
    seg = m.boundary
    lines = shapely.multilinestrings(list(seg))
    outline = union.boundary
    assert lines.length == pytest.approx(outline.length, abs=1e-6)
    assert shapely.difference(lines, outline.buffer(1e-6)).length < 1e-9
    lidar = Lidar(beams=181, range_max=4.0, noise_std=0.0)
    rng = np.random.default_rng(0)
    P = rng.uniform(m.origin - 0.5, m.upper + 0.5, size=(40, 2))
    P = P[m.signed_distance(P) > 0.02][:8]
    assert len(P) == 8
    for p in P:
        pose = np.array([*p, rng.uniform(-np.pi, np.pi)])
        scan = lidar.scan([], pose, segments=seg)
        for r, a in zip(scan.ranges, scan.angles + pose[2]):
            expected = _slab_range(p, np.array([math.cos(a), math.sin(a)]), boxes, 4.0)
            assert r == pytest.approx(expected, abs=1e-9) or (r == np.inf and expected == np.inf)
    # and the obstacles still: the nearer of a circle and the map along each beam
    c = Circle(P[0] + [0.3, 0.0], 0.1)
    both = lidar.scan([c], [*P[0], 0.0], segments=seg)
    alone = lidar.scan([], [*P[0], 0.0], segments=seg)
    assert np.all(both.ranges <= alone.ranges) and both.ranges[lidar.beams // 2] == pytest.approx(0.2, abs=1e-3)
