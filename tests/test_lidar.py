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
