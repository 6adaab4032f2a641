"""``kcpmpc.core.LaserScan``: beam geometry, "no return" rules and one-line errors."""
import numpy as np
import pytest

from kcpmpc.core import LaserScan


def test_points_are_the_returns_in_the_world_frame():
    rng = np.random.default_rng(3)
    n = 37
    ranges = rng.uniform(0.2, 4.0, n)
    ranges[[2, 5, 9]] = [np.nan, np.inf, 7.0]  # NaN, inf and beyond range_max: no return
    pose = np.array([0.5, -1.0, 0.7])
    scan = LaserScan(-1.2, 0.05, ranges, 0.1, 5.0, pose)
    keep = np.ones(n, bool)
    keep[[2, 5, 9]] = False
    assert np.array_equal(scan.valid, keep)
    # independent route: rotate the sensor-frame points by the heading, then translate
    a = -1.2 + 0.05 * np.arange(n)
    local = np.column_stack([ranges * np.cos(a), ranges * np.sin(a)])[keep]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    world = local @ np.array([[c, s], [-s, c]]) + pose[:2]
    assert np.allclose(scan.points(), world, atol=1e-12)


@pytest.mark.parametrize("kw, message", [
    (dict(angle_increment=0.0), "scan.angle_increment"),
    (dict(range_max=0.05), "scan.range_max"),
    (dict(pose=[0.0, 0.0]), "scan.pose"),
    (dict(ranges=[]), "scan.ranges"),
    (dict(ranges=[[1.0]]), "scan.ranges"),
    (dict(ranges=["a"]), "scan.ranges"),
])
def test_malformed_scans_are_one_line(kw, message):
    args = dict(angle_min=0.0, angle_increment=0.1, ranges=[1.0, 2.0], range_min=0.1,
                range_max=5.0, pose=[0.0, 0.0, 0.0]) | kw
    with pytest.raises(ValueError, match=message) as e:
        LaserScan(**args)
    assert "\n" not in str(e.value)
