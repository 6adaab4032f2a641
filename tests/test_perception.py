"""kcpmpc.perception against independent geometry: synthetic scans ray-cast exactly by shapely
at known shapes recover their outlines within the noise; the stacked Kalman filter equals
filterpy's; tracks of a moving box recover its velocity; occlusion keeps what is not seen."""
import math

import numpy as np
import pytest
import shapely
import shapely.affinity

from kcpmpc.core import LaserScan
from kcpmpc.perception import (Breakpoints, Perception, ShapeSettings, Tracker, TrackerSettings,
                               cv_predict, cv_update, scan_obstacles, segment)
from kcpmpc.world import Circle, Wall

STD = 0.01


def cast(world, pose, t=0.0, n=360, rmax=8.0, std=0.0, seed=0):
    """A full-circle scan of the shapely geometry ``world`` from ``pose`` by exact ray casting,
    with Gaussian range noise clipped at 3 std (so the inflation bounds it), and the exact hits."""
    pose = np.asarray(pose, dtype=float)
    a = -math.pi + 2 * math.pi / n * np.arange(n)
    ends = pose[:2] + rmax * np.column_stack([np.cos(a + pose[2]), np.sin(a + pose[2])])
    hits = shapely.intersection(shapely.linestrings([[pose[:2], e] for e in ends]), world)
    r = np.full(n, np.inf)
    for i, h in enumerate(hits):
        if not h.is_empty:
            r[i] = np.hypot(*(shapely.get_coordinates(h) - pose[:2]).T).min()
    exact = LaserScan(-math.pi, 2 * math.pi / n, r, 0.05, rmax, pose, t=t)
    noise = np.clip(np.random.default_rng(seed).normal(0.0, std, n), -3 * std, 3 * std)
    return LaserScan(-math.pi, 2 * math.pi / n, r + noise, 0.05, rmax, pose, t=t, noise_std=std), exact


def as_shapely(ob):
    if isinstance(ob, Circle):
        return shapely.Point(ob.center).buffer(ob.radius, 256)
    if isinstance(ob, Wall):
        return shapely.LineString(ob.vertices).buffer(ob.thickness / 2, 256)
    return shapely.Polygon(ob.vertices)


BOX = shapely.box(1.0, -0.3, 1.6, 0.3)
DISC = shapely.Point(-1.5, -1.0).buffer(0.3, 256)
TRIANGLE = shapely.Polygon([[-1.0, 1.0], [-0.4, 1.2], [-0.8, 1.6]])
WALL = shapely.LineString([[-3.0, 2.5], [3.0, 2.5], [3.0, -2.5]]).buffer(0.05)
POSE = [0.1, -0.2, 0.3]


@pytest.fixture(scope="module")
def scene():
    world = shapely.union_all([BOX, DISC, TRIANGLE, WALL])
    return cast(world, POSE, std=STD)


def test_segments_are_the_separate_objects_and_nan_is_no_return(scene):
    scan, _ = scene
    seg = segment(scan)
    truths = [BOX, DISC, TRIANGLE, WALL]
    owner = np.array([np.argmin([shapely.distance(shapely.Point(p), g) for g in truths]) for p in seg.points])
    for c in range(seg.count):  # each cluster is one object's returns
        assert len(set(owner[seg.labels == c])) == 1
    for i in range(3):  # each object is one cluster (the wall: pieces between the objects' shadows)
        assert len(set(seg.labels[owner == i])) == 1
    assert len(set(seg.labels[owner == 3])) == seg.count - 3 >= 1
    ranges = scan.ranges.copy()
    ranges[::7] = np.nan
    ranges[3::7] = -np.inf
    holes = segment(LaserScan(scan.angle_min, scan.angle_increment, ranges, scan.range_min,
                              scan.range_max, scan.pose, noise_std=STD))
    assert len(holes.points) == np.isfinite(ranges).sum() - np.sum(ranges[np.isfinite(ranges)] >= 8.0)


def test_outlines_contain_every_exact_hit_and_stay_within_the_inflation(scene):
    scan, exact = scene
    s = ShapeSettings()
    seen = scan_obstacles(scan, s)
    assert len(seen.walls) >= 1 and len(seen.objects) >= 3
    hits = exact.points()
    union = shapely.union_all([as_shapely(o) for o in seen.obstacles])
    # every exact surface point the beams touched is inside a perceived obstacle
    assert shapely.distance(union, shapely.MultiPoint(hits)) == 0.0
    assert np.all(shapely.contains_xy(union.buffer(1e-9), hits[:, 0], hits[:, 1]))
    grow = s.sigmas * STD + s.tolerance
    for ob in seen.objects:  # each object lies within the assumed depth and the inflation of its truth
        g = as_shapely(ob)
        truth = min([BOX, DISC, TRIANGLE, WALL], key=lambda o: shapely.distance(o, g))
        assert g.difference(truth.buffer(s.depth + 3 * grow)).area < 1e-9
    for w in seen.walls:  # a wall's polyline within the simplification of the true wall's face
        assert all(WALL.buffer(s.wall_tolerance + 3 * s.sigmas * STD).contains(shapely.Point(v))
                   for v in w.vertices)


def test_an_object_seen_face_on_has_its_front_within_the_inflation():
    scan, _ = cast(BOX, [0.0, 0.0, 0.0], std=STD)
    s = ShapeSettings(depth=0.6)
    (ob,) = scan_obstacles(scan, s).objects
    front = ob.vertices[:, 0].min()
    bound = 3 * STD + s.sigmas * STD + 2 * s.tolerance  # the noise (clipped at 3 std), the inflation
    assert 1.0 - bound - 1e-9 <= front <= 1.0
    assert ob.vertices[:, 0].max() <= 1.6 + bound + 1e-9


def test_settings_are_one_line_errors():
    with pytest.raises(ValueError, match="perception.max_vertices"):
        ShapeSettings(max_vertices=3)
    with pytest.raises(ValueError, match="segmentation.incidence"):
        Breakpoints(incidence=2.0)
    with pytest.raises(ValueError, match="tracking.gate"):
        TrackerSettings(gate=0.0)


def test_the_stacked_filter_equals_filterpy_step_for_step():
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import KalmanFilter
    rng = np.random.default_rng(1)
    q, r = 0.7, 0.05
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.x = np.array([0.5, -0.2, 0.0, 0.0])
    kf.P = np.diag([r * r, r * r, 1.0, 1.0])
    kf.H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    kf.R = r * r * np.eye(2)
    x, P = kf.x[None].copy(), kf.P[None].copy()
    for k in range(15):
        dt = 0.05 + 0.1 * rng.random()
        kf.F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        # filterpy's white-noise Q is for state order (x, vx, y, vy): reorder to (x, y, vx, vy)
        Qb = Q_discrete_white_noise(dim=2, dt=dt, var=q * q, block_size=2, order_by_dim=False)
        kf.Q = Qb
        kf.predict()
        x, P = cv_predict(x, P, dt, q)
        np.testing.assert_allclose(x[0], kf.x, atol=1e-12)
        np.testing.assert_allclose(P[0], kf.P, atol=1e-12)
        z = np.array([0.5 + 0.3 * k * 0.1, -0.2]) + rng.normal(0, r, 2)
        kf.update(z)
        x, P = cv_update(x, P, z[None], r)
        np.testing.assert_allclose(x[0], kf.x, atol=1e-10)
        np.testing.assert_allclose(P[0], kf.P, atol=1e-10)


def test_tracks_of_a_moving_box_recover_its_velocity_and_keep_one_identity():
    velocity = np.array([0.25, -0.15])
    per = Perception()
    static = shapely.Point(-1.5, 1.0).buffer(0.25, 64)
    for k in range(30):
        t = 0.1 * k
        box = shapely.affinity.translate(shapely.box(1.2, 0.0, 1.6, 0.4), *(velocity * t))
        scan, _ = cast(shapely.union_all([box, static]), POSE, t=t, std=STD, seed=k)
        obstacles = per.update(scan)
    assert len(per.tracks) == 2 and {k.id for k in per.tracks} == {0, 1}
    moving = max(per.tracks, key=lambda k: np.linalg.norm(k.velocity))
    still = min(per.tracks, key=lambda k: np.linalg.norm(k.velocity))
    np.testing.assert_allclose(moving.velocity, velocity, atol=0.05)
    assert np.linalg.norm(still.velocity) < 0.05
    assert moving.age(scan.t) == pytest.approx(2.9)
    reported = max(obstacles, key=lambda o: np.linalg.norm(o.velocity))
    np.testing.assert_allclose(reported.velocity, moving.velocity)
    assert reported.track_id == moving.id and {o.track_id for o in obstacles[:2]} == {0, 1}
    # the snapshot is where the box is now (its outline contains the box's seen face)
    assert shapely.distance(as_shapely(reported), box) == 0.0


def test_a_static_object_through_a_noisy_lidar_is_reported_nearly_static():
    # range noise of 10 cm jitters the outline's reference point: r grows with it, so the
    # filter does not read the jitter as motion (without: speeds of about a metre per second)
    box = shapely.box(1.2, 0.0, 1.8, 0.5)
    scans = [cast(box, POSE, t=0.1 * k, std=0.1, seed=k)[0] for k in range(40)]

    def fastest(settings):
        per, speeds = Perception(tracking=settings), []
        for scan in scans:
            seen = per.update(scan)
            speeds += [np.linalg.norm(o.velocity) for o in seen[:len(per.tracks)]]
        return max(speeds)

    assert fastest(TrackerSettings()) < 0.3
    assert fastest(TrackerSettings(noise_sigmas=0.0)) > 0.5


def _drive_past(world_at, settings, steps=50, speed=0.5):
    """Tracks of ``world_at(t)`` scanned from a robot driving along the x axis at ``speed``:
    the reported (track id, velocity) pairs after every scan, and the perception."""
    per, out = Perception(tracking=settings), []
    for k in range(steps):
        t = 0.1 * k
        scan, _ = cast(world_at(t), [-1.5 + speed * t, 0.0, 0.0], t=t, std=STD, seed=k)
        out.append([(o.track_id, o.velocity.copy()) for o in per.update(scan)])
    return per, out


def test_a_static_box_seen_from_a_moving_robot_is_reported_static_and_a_moving_one_keeps_its_speed():
    # the visible part of a static box changes as the robot drives past: its outline's reference
    # point drifts, and without the significance gate the filter reports the drift as motion
    box = shapely.box(1.0, 0.5, 1.6, 1.1)
    fastest = {}
    for confidence in (0.0, 0.99):
        per, out = _drive_past(lambda t: box, TrackerSettings(motion_confidence=confidence), speed=1.0)
        assert {i for step in out for i, _ in step} == {0}  # one track throughout
        fastest[confidence] = max(np.linalg.norm(v) for step in out for _, v in step)
    assert fastest[0.0] > 0.2 and fastest[0.99] == 0.0
    # a box moving beside the path at 0.3 m/s (slower than the chi-square test detects at once)
    # is reported moving once it has gone farther than its outline's radius, with its speed
    velocity = np.array([0.3, 0.0])
    per, out = _drive_past(lambda t: shapely.affinity.translate(shapely.box(1.0, 0.8, 1.6, 1.4), *(velocity * t)),
                           TrackerSettings())
    (track,) = per.tracks
    assert track.displaced and track.moving
    (reported,) = [v for i, v in out[-1] if i == track.id]
    np.testing.assert_allclose(reported, velocity, atol=0.06)
    moving_from = next(k for k, step in enumerate(out) if any(np.any(v) for _, v in step))
    radius = track.outline.bounding[1]
    assert 0.1 * moving_from <= (radius + 3.1 * math.hypot(0.03, 3 * STD)) / 0.3 + 0.5  # soon after that
    # a fast mover is reported at once (its velocity is significant against its covariance)
    fast = np.array([0.0, -1.2])
    per, out = _drive_past(lambda t: shapely.affinity.translate(shapely.box(2.0, 2.5, 2.4, 2.9), *(fast * t)),
                           TrackerSettings(), steps=15, speed=0.0)
    moving_from = next(k for k, step in enumerate(out) if any(np.any(v) for _, v in step))
    assert moving_from <= TrackerSettings().confirm + 3
    np.testing.assert_allclose(out[-1][0][1], fast, atol=0.15)


def test_what_is_not_seen_is_kept_and_what_is_seen_free_dies():
    box = shapely.box(2.0, -0.2, 2.4, 0.2)
    blocker = shapely.box(1.0, -0.5, 1.1, 0.5)
    tracker = Tracker(TrackerSettings(max_misses=2, max_occluded=1.0))
    settings = ShapeSettings()

    def step(world, t):
        scan, _ = cast(world, [0.0, 0.0, 0.0], t=t, std=STD)
        tracker.update(scan, scan_obstacles(scan, settings).objects)
        return tracker.tracks

    first = step(box, 0.0)
    assert len(first) == 1
    box_id = first[0].id
    # the box hidden behind a blocker (and itself gone): not seen, so kept, as predicted
    assert box_id in {k.id for k in step(blocker, 0.1)}
    assert box_id in {k.id for k in step(blocker, 0.2)}
    # out of sight for longer than max_occluded: forgotten
    assert box_id not in {k.id for k in step(blocker, 1.3)}
    tracker.reset()
    (track,) = step(box, 0.0)
    empty = shapely.Point(50, 50).buffer(0.1)  # nothing in range: the box's place is seen free
    assert [k.id for k in step(empty, 0.1)] == [track.id]
    assert step(empty, 0.2) == []


def test_a_polygon_from_a_hull_equals_the_checked_constructor():
    from kcpmpc.world import Polygon
    ring = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [1.0, 1.2]])  # clockwise
    a, b = Polygon.from_hull(ring), Polygon(ring)
    assert np.array_equal(a.vertices, b.vertices) and np.allclose(a.features, b.features)
    assert a.area == pytest.approx(b.area) and np.allclose(a.centroid, b.centroid)
    assert np.allclose(a.translated([0.5, -1.0]).vertices, b.vertices + [0.5, -1.0])
    with pytest.raises(ValueError, match="vertices: the polygon has zero area"):
        Polygon.from_hull([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    with pytest.raises(ValueError, match="vertices: must be finite"):
        Polygon.from_hull([[0.0, 0.0], [1.0, np.nan], [2.0, 0.0]])


def test_the_batch_constructors_equal_the_checked_ones():
    from kcpmpc.world import Polygon
    rings = np.array([[[0.0, 0.0], [1.0, 0.0], [1.2, 1.0], [0.0, 1.0]], [[2.0, 0.0], [3.0, 0.5], [2.5, 1.5], [2.0, 1.0]]])
    for a, ring in zip(Polygon.from_rings(rings), rings):
        b = Polygon(ring)
        assert np.array_equal(a.vertices, b.vertices) and np.allclose(a.features, b.features)
        assert a.area == pytest.approx(b.area) and np.allclose(a.centroid, b.centroid)
        assert a.bounding[1] == pytest.approx(b.bounding_circle()[1])
    with pytest.raises(ValueError, match="counter-clockwise"):
        Polygon.from_rings(rings[:, ::-1])
    v = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [2.0, 1.0], [2.0, 3.0]])
    walls = Wall.from_polylines(v, [(0, 3), (2, 5)], 0.1)
    for w, (a, b) in zip(walls, [(0, 3), (2, 5)]):
        ref = Wall(v[a:b], 0.1)
        assert np.array_equal(w.features, ref.features) and np.allclose(w.reference_point, ref.reference_point)
    with pytest.raises(ValueError, match="coincide"):
        Wall.from_polylines(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]), [(0, 3)], 0.1)


def test_each_object_contains_the_hull_of_its_returns_and_backs_grown_by_the_inflation(scene):
    scan, _ = scene
    s = ShapeSettings()
    seen = scan_obstacles(scan, s)
    seg, grow = seen.segments, s.inflation(scan)
    for ob, label in zip(seen.objects, seen.object_labels):
        p = seg.points[seg.labels == label]
        back = p + (p - scan.pose[:2]) * (s.depth / np.hypot(*(p - scan.pose[:2]).T))[:, None]
        grown = shapely.MultiPoint(np.vstack([p, back])).convex_hull.buffer(grow, 64)
        assert as_shapely(ob).buffer(1e-9).contains(grown) and len(ob.vertices) == s.max_vertices


def test_the_scan_figure_draws_the_scan_its_obstacles_and_the_mpcs_halfspaces():
    """benchmarks/perception.py's figure: one scatter of every return, one patch per true and per
    perceived obstacle, and one dashed line per half-space row, each a separating line: every
    perceived obstacle's outline on its far side and the robot on the near side."""
    import importlib.util
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "perception.py"
    spec = importlib.util.spec_from_file_location("perception_benchmark", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    fig, seen, rows = bench.scan_figure(0)
    ax = fig.axes[0]
    world = bench.perception_world(0, 0)
    (scatter,) = ax.collections
    assert len(scatter.get_offsets()) == len(seen.segments.points) > 0
    assert len(ax.patches) == len(world.obstacles) + len(seen.obstacles)
    dashed = [ln for ln in ax.lines if ln.get_linestyle() == "--"]
    assert len(dashed) == len(rows) >= len(seen.obstacles)
    p = world.start_position
    k = 0
    for ob in seen.obstacles:   # min over an obstacle's rows bounds its signed distance from below
        n = len(ob.halfspaces(p)[1])
        a, c = rows[k:k + n, :2], rows[k:k + n, 2]
        ring = np.vstack(ob.outline(0.0, 0.0))
        assert np.all(a @ p + c > 0) and np.all((ring @ a.T + c).min(axis=1) <= 1e-6)
        k += n
    assert k == len(rows)
    plt.close(fig)
