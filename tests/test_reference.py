import logging
import math

import numpy as np
import pytest

from kcpmpc.world.obstacles import Circle, ObstacleSet, Polygon, Workspace
from kcpmpc.planning.grid import arc_lengths, point_at, project
from kcpmpc.planning.reference import ReferenceGenerator, TargetOnlyReference

DT, STEP = 0.1, 0.05   # simulated single integrator: 0.5 m/s at most


def clearance(obstacles, p, t, radius=0.0):
    return min(float(o.signed_distance(p, t=t, radius=radius)) for o in obstacles)


def follow(ref, start, target, obstacles, delta, radius=0.0, steps=300, safety_filter=False):
    """Drive p += clip(waypoint - p, STEP) with the obstacles' true motion; returns (P, T).

    With ``safety_filter`` the step is projected onto the tightened half-spaces of the obstacles
    (a one-step MPC with linear constraints): it cannot enter, so a target-only reference stalls.
    """
    p, t = np.asarray(start, dtype=float), 0.0
    target = np.asarray(target, dtype=float)
    P, T = [p], [t]
    for _ in range(steps):
        w = ref(p, target, obstacles, t, delta, radius)
        assert w.shape == (2,) and np.all(np.isfinite(w))
        d = w - p
        n = np.linalg.norm(d)
        if n > STEP:
            d *= STEP / n
        if safety_filter:
            for o in obstacles:
                a, c = o.halfspace(p, t + DT, radius)
                violation = a @ (p + d) + c - delta
                if violation < 0:
                    d = d - violation * a
        p, t = p + d, t + DT
        P.append(p)
        T.append(t)
        if np.linalg.norm(p - target) < 0.02:
            break
    return np.array(P), np.array(T)


def min_clearance(obstacles, P, T, radius=0.0):
    return min(clearance(obstacles, p, t, radius) for p, t in zip(P, T))


def reached(P, target, tol=0.1):
    return np.linalg.norm(P[-1] - np.asarray(target)) < tol


# -- the point of the module: the symmetric deadlock ------------------------------------------
def test_symmetric_deadlock_is_broken_and_target_only_stalls():
    obstacles = [Circle((0.0, 0.0), 0.3)]
    start, target, delta = (-1.0, 0.0), (1.0, 0.0), 0.1
    P, T = follow(ReferenceGenerator(), start, target, obstacles, delta)
    assert reached(P, target)
    assert min_clearance(obstacles, P, T) >= delta
    # with the same one-step safety filter the planner still gets there ...
    P, _ = follow(ReferenceGenerator(), start, target, obstacles, delta, safety_filter=True)
    assert reached(P, target)
    # ... while the target-only reference stalls in front of the obstacle
    P, T = follow(TargetOnlyReference(), start, target, obstacles, delta, safety_filter=True)
    assert not reached(P, target)
    assert abs(P[-1, 1]) < 1e-9 and P[-1, 0] < -0.3
    assert min_clearance(obstacles, P, T) >= delta - 1e-9


def test_gap_between_two_obstacles():
    obstacles = [Circle((0.0, 0.5), 0.3), Circle((0.0, -0.5), 0.3)]
    start, target, delta = (-1.5, 0.05), (1.5, 0.0), 0.05
    ref = ReferenceGenerator()
    P, T = follow(ref, start, target, obstacles, delta)
    assert reached(P, target)
    assert min_clearance(obstacles, P, T) >= delta
    assert np.max(np.abs(P[:, 1])) < 0.3     # through the gap, not around


def test_wall_with_off_axis_opening():
    wall = [Polygon([(-0.1, -1.5), (0.1, -1.5), (0.1, 0.4), (-0.1, 0.4)]),
            Polygon([(-0.1, 1.0), (0.1, 1.0), (0.1, 2.5), (-0.1, 2.5)])]
    start, target, delta = (-1.0, 0.0), (1.0, 0.0), 0.05
    P, T = follow(ReferenceGenerator(), start, target, wall, delta, steps=400)
    assert reached(P, target)
    assert min_clearance(wall, P, T) >= delta
    crossing = P[np.argmin(np.abs(P[:, 0]))]
    assert 0.4 < crossing[1] < 1.0


def test_wall_wider_than_the_automatic_box():
    # no obstacle attributes to size the box: the box grows once when the target is unreachable
    class Band:
        def __init__(self, lo, hi):
            self.lo, self.hi = lo, hi

        def signed_distance(self, p, t=0.0, radius=0.0):
            p = np.asarray(p, dtype=float)
            x, y = p[..., 0], p[..., 1]
            dx = np.abs(x) - 0.1
            dy = np.maximum(self.lo - y, y - self.hi)
            out = np.hypot(np.maximum(dx, 0), np.maximum(dy, 0)) + np.minimum(np.maximum(dx, dy), 0)
            return out - radius

        def velocity_at(self, t):
            return np.zeros(2)

    wall = [Band(-5.0, 1.5), Band(2.2, 5.0)]
    P, T = follow(ReferenceGenerator(), (-1.0, 0.0), (1.0, 0.0), wall, 0.05, steps=500)
    assert reached(P, (1.0, 0.0))
    assert min_clearance(wall, P, T) >= 0.05


def test_larger_delta_gives_larger_clearance():
    obstacles = [Circle((0.0, 0.0), 0.3)]
    measured = []
    for delta in (0.0, 0.1, 0.2, 0.35):
        P, T = follow(ReferenceGenerator(), (-1.2, 0.0), (1.2, 0.0), obstacles, delta, radius=0.05)
        assert reached(P, (1.2, 0.0))
        c = min_clearance(obstacles, P, T, radius=0.05)
        assert delta <= c <= delta + 0.12
        measured.append(c)
    assert np.all(np.diff(measured) > 0)


# -- special cases -------------------------------------------------------------------------
@pytest.mark.parametrize("position", [(0.4, 0.05), (0.05, 0.0), (0.0, 0.0), (-0.45, 0.3)])
def test_start_inside_inflated_region_leads_out(position, caplog):
    obstacles = [Circle((0.0, 0.0), 0.3)]
    ref = ReferenceGenerator()
    p = np.array(position)
    with caplog.at_level(logging.DEBUG, logger="kcpmpc.planning.reference"):  # routine: a debug line
        w = ref(p, (1.5, 1.0), obstacles, 0.0, 0.2)
        ref(p, (1.5, 1.0), obstacles, 0.0, 0.2)
    assert np.all(np.isfinite(w))
    d = w - p
    p_next = p + d * min(1.0, STEP / np.linalg.norm(d))
    assert clearance(obstacles, p_next, 0.0) > clearance(obstacles, p, 0.0)
    assert sum("inside" in r.message for r in caplog.records) == 1   # said once
    assert all(r.levelno == logging.DEBUG for r in caplog.records if "inside" in r.message)
    # and it then gets out and on to the target
    P, T = follow(ref, p, (1.5, 1.0), obstacles, 0.2)
    assert reached(P, (1.5, 1.0))


def test_an_exit_point_is_kept_within_its_call_only():
    """Inside the inflation of a moving obstacle, standing still: each call's waypoint leads out
    of the obstacle where it is at that call (the exit point kept for the plan's start is not
    reused at the next call), the same point as computed afresh on the call's grid."""
    ref = ReferenceGenerator(workspace=([-2.0, -2.0], [2.0, 2.0]))
    p, target = np.array([0.4, 0.05]), np.array([1.5, 1.0])
    waypoints = []
    for k in range(4):   # snapshots of a disc moving along y, as a plant measures them
        mover = Circle((0.0, -0.05 + 0.04 * k), 0.3, velocity=(0.0, 0.4))
        w = ref(p, target, [mover], 0.0, 0.2)
        fresh = ref._exit_from(ref._grid, p, [mover], 0.0, 0.2, 0.0)
        assert np.array_equal(w, fresh)
        waypoints.append(w)
    # the disc moved up: its exit leads less up and more down each call
    assert waypoints[-1][1] < waypoints[0][1]


def test_unreachable_target_heads_for_nearest_reachable_point(caplog):
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = [Circle((0.8 * math.cos(a), 0.8 * math.sin(a)), 0.2) for a in angles]
    target = (0.0, 0.0)
    ref = ReferenceGenerator()
    with caplog.at_level(logging.WARNING, logger="kcpmpc.planning.reference"):
        P, T = follow(ref, (-2.0, 0.2), target, ring, 0.05, steps=120)
    assert sum("unreachable" in r.message for r in caplog.records) == 1
    assert min_clearance(ring, P, T) >= 0.05
    # it waits outside the ring, in a notch between two circles (nearest the target)
    assert np.linalg.norm(P[-1] - ref.goal_) < 0.05
    assert np.linalg.norm(ref.goal_) < 1.1 and clearance(ring, ref.goal_, 0.0) >= 0.05


def test_target_inside_an_obstacle():
    obstacles = [Circle((1.0, 0.0), 0.3)]
    ref = ReferenceGenerator()
    P, T = follow(ref, (-1.0, 0.0), (1.0, 0.0), obstacles, 0.1)
    assert min_clearance(obstacles, P, T) >= 0.1
    # it stops next to the obstacle, as near the target as the tightened clearance allows
    assert np.linalg.norm(P[-1] - ref.goal_) < 0.05
    assert 0.3 + 0.1 <= np.linalg.norm(ref.goal_ - np.array([1.0, 0.0])) < 0.3 + 0.1 + 0.05 + 0.04


def test_infinite_delta_stops():
    ref = ReferenceGenerator()
    p = np.array([0.3, -0.2])
    w = ref(p, (1.0, 1.0), [Circle((0.0, 0.0), 0.1)], 0.0, math.inf)
    assert np.array_equal(w, p) and w is not p


def test_moves_again_after_infinite_delta():
    obstacles = [Circle((0.0, 0.0), 0.3)]
    ref = ReferenceGenerator()
    p = np.array([-1.0, 0.0])
    ref(p, (1.0, 0.0), obstacles, 0.0, 0.1)
    assert np.array_equal(ref(p, (1.0, 0.0), obstacles, 0.1, math.inf), p)
    w = ref(p, (1.0, 0.0), obstacles, 0.2, 0.1)
    assert np.linalg.norm(w - p) > 0.3


def test_static_field_is_cached():
    class Counting(Circle):
        calls = 0

        def signed_distance(self, p, t=0.0, radius=0.0):
            if np.ndim(p) == 2 and len(p) > 1000:
                Counting.calls += 1
            return super().signed_distance(p, t, radius)

    obstacles = [Counting((0.0, 0.0), 0.3)]
    # hysteresis 0: the path round the circle is longer than the straight line, so no periodic
    # replan is skipped as one that would keep the path; each replan searched within its call
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), replan_every=1, hysteresis=0.0, search_per_call=None)
    p = np.array([-1.0, 0.0])
    for k in range(5):
        ref(p, (1.0, 0.0), obstacles, 0.1 * k, 0.1 + 0.01 * k)
    assert ref.n_replans_ == 5 and Counting.calls == 1


@pytest.mark.parametrize("hysteresis, replans", [(0.2, 1), (0.0, 5)])
def test_a_periodic_replan_that_would_keep_the_path_is_skipped(hysteresis, replans):
    """A moving obstacle far off the path: each periodic replan would find the same free way.
    With the default hysteresis the path round a static circle (at most 1.2 times the straight
    line) would be kept by any replan (``_keeps``), so none runs; with hysteresis 0 each does,
    and finds the same path."""
    obstacles = [Circle((0.0, 0.0), 0.3), Circle((0.0, 2.5), 0.2, velocity=(0.1, 0.0))]
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), replan_every=1, hysteresis=hysteresis,
                             search_per_call=None)   # each replan searched within its call
    p = np.array([-1.0, 0.0])
    waypoints = [ref(p, (1.0, 0.0), obstacles, 0.1 * k, 0.1) for k in range(5)]
    assert ref.n_replans_ == replans
    assert all(np.allclose(w, waypoints[0]) for w in waypoints)


def test_fully_blocked_workspace_stops(caplog):
    ref = ReferenceGenerator(workspace=((-1, -1), (1, 1)))
    p = np.array([0.9, 0.9])
    with caplog.at_level(logging.WARNING, logger="kcpmpc.planning.reference"):
        w = ref(p, (-0.9, -0.9), [Circle((0.0, 0.0), 0.3)], 0.0, 5.0)
        assert np.array_equal(w, p)
        q = np.array([0.8, 0.9])
        assert np.array_equal(ref(q, (-0.9, -0.9), [Circle((0.0, 0.0), 0.3)], 0.1, 5.0), q)
    assert sum("no free cell" in r.message for r in caplog.records) == 1


# -- moving obstacles ----------------------------------------------------------------------
@pytest.mark.parametrize("velocity, reverse_every", [((0.0, 0.4), None), ((0.0, 0.5), 2.5)])
def test_moving_obstacle_crossing_the_path(velocity, reverse_every):
    obstacles = [Circle((0.0, -1.0), 0.3, velocity=velocity, reverse_every=reverse_every)]
    P, T = follow(ReferenceGenerator(), (-1.5, 0.0), (1.5, 0.0), obstacles, 0.05, steps=400)
    assert reached(P, (1.5, 0.0))
    assert min_clearance(obstacles, P, T) >= 0.0


# -- interface -----------------------------------------------------------------------------
def test_deterministic_and_reset():
    obstacles = [Circle((0.0, 0.0), 0.3), Circle((0.6, 0.5), 0.2, velocity=(-0.1, 0.0))]
    runs = []
    for ref in (ReferenceGenerator(), ReferenceGenerator()):
        runs.append(follow(ref, (-1.0, 0.0), (1.0, 0.0), obstacles, 0.1)[0])
        ref.reset()
        runs.append(follow(ref, (-1.0, 0.0), (1.0, 0.0), obstacles, 0.1)[0])
    for other in runs[1:]:
        assert np.array_equal(runs[0], other)


def test_path_exposed_and_workspace_forms():
    obstacles = [Circle((0.0, 0.0), 0.3)]
    for ws in (None, ((-2, -2), (2, 2)), Workspace((-2, -2), (2, 2))):
        ref = ReferenceGenerator(workspace=ws)
        assert ref.path_.shape == (0, 2)
        w = ref(np.array([-1.0, 0.0]), np.array([1.0, 0.0]), ObstacleSet(obstacles), 0.0, 0.1)
        path = ref.path_
        assert path.ndim == 2 and path.shape[1] == 2 and len(path) >= 3
        assert np.allclose(path[0], [-1, 0]) and np.allclose(path[-1], [1, 0])
        assert np.min([clearance(obstacles, q, 0.0) for q in path]) >= 0.1
        assert np.isclose(np.linalg.norm(w - path[0]), ref.lookahead, atol=0.02)
        ref.reset()
        assert ref.path_.shape == (0, 2)


def test_replans_every_few_steps_and_on_target_change():
    ref = ReferenceGenerator(replan_every=5, hysteresis=0.0)  # no replan could keep the path
    still = [Circle((0.0, 0.0), 0.3)]
    p = np.array([-1.0, 0.0])
    for _ in range(10):   # the scene of the plan: the periodic replans are skipped
        ref(p, (1.0, 0.0), still, 0.0, 0.1)
    assert ref.n_replans_ == 1
    ref.reset()
    obstacles = still + [Circle((0.0, -1.5), 0.1, velocity=(0.01, 0.0))]   # a mover: replanned
    for _ in range(10):
        ref(p, (1.0, 0.0), obstacles, 0.0, 0.1)
    assert ref.n_replans_ == 2
    ref(p, (1.0, 0.5), obstacles, 0.0, 0.1)
    assert ref.n_replans_ == 3
    # a grown Delta that blocks the path triggers a replan at once
    ref(p, (1.0, 0.5), obstacles, 0.0, 0.5)
    assert ref.n_replans_ == 4


def test_target_only_reference():
    ref = TargetOnlyReference()
    w = ref(np.zeros(2), [1.0, 2.0], [], 0.0, 0.1)
    assert np.array_equal(w, [1.0, 2.0])
    ref.reset()


@pytest.mark.parametrize("kwargs", [
    {"resolution": 0.0}, {"resolution": -0.1}, {"resolution": math.nan}, {"margin": -0.01},
    {"lookahead": 0.0}, {"replan_every": 0}, {"replan_every": 2.5}, {"replan_every": True},
    {"prediction_horizon": -1.0}, {"workspace": ((1, 1), (0, 0))}, {"workspace": (1, 2, 3)},
    {"workspace": ((0, 0), (1e4, 1e4))}, {"resolution": "0.05"},
])
def test_invalid_settings(kwargs):
    with pytest.raises(ValueError):
        ReferenceGenerator(**kwargs)


def test_invalid_call_inputs():
    ref = ReferenceGenerator()
    with pytest.raises(ValueError):
        ref(np.array([np.nan, 0.0]), (1.0, 0.0), [], 0.0, 0.1)
    with pytest.raises(ValueError):
        ref(np.zeros(3), (1.0, 0.0), [], 0.0, 0.1)
    with pytest.raises(ValueError):
        ref(np.zeros(2), (1.0, 0.0), [], 0.0, -0.1)
    with pytest.raises(ValueError):
        ref(np.zeros(2), (1.0, 0.0), [], 0.0, math.nan)
    for radius in (-0.1, math.inf, math.nan, "0.1"):
        with pytest.raises(ValueError):
            ref(np.zeros(2), (1.0, 0.0), [], 0.0, 0.1, radius)


def test_kept_projection_follows_a_new_path():
    """``_progress`` keeps the path's segments: a new plan's path must not reuse them."""
    obstacles = [Circle((0.0, 0.0), 0.4)]
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)))
    p = np.array([-1.5, 0.2])
    for target in [(1.5, 0.0), (0.0, 2.0), (-2.0, -2.5)]:
        ref(p, target, obstacles, 0.0, 0.1)
        assert ref._progress(p) == project(ref.path_, ref._arc, p)
        q = p + 0.05
        assert ref._progress(q) == project(ref.path_, ref._arc, q)


def test_field_of_moving_polygons_is_their_signed_distance_at_each_time():
    """``_field`` evaluates polygons with the extents' displacements, kept per time: exactly
    ``Obstacle.signed_distance`` at every t, for measured snapshots and motion models alike."""
    square = [[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.3, 0.3]]
    obstacles = [Polygon(square, velocity=(0.4, 0.1), reverse_every=1.5),
                 Polygon(np.array(square) + 1.0, velocity=(0.0, -0.2)), Polygon(np.array(square) - 1.0)]
    ref = ReferenceGenerator()
    P = np.random.default_rng(0).uniform(-2.5, 2.5, size=(50, 2))
    for t in [0.0, 0.7, 1.9, 3.2, 0.7]:
        exact = np.min([o.signed_distance(P, t=t) for o in obstacles], axis=0)
        assert np.array_equal(ref._field(obstacles, P, t, math.inf), exact)


def test_hysteresis_keeps_a_clear_route_until_a_much_shorter_one_opens():
    from kcpmpc.world.obstacles import Circle as RealCircle

    start, target = np.array([-1.0, 0.0]), np.array([1.0, 0.0])
    probe = ReferenceGenerator(workspace=((-2, -2), (2, 2)))
    probe(start, target, [RealCircle([0.0, 0.0], 0.3)], 0.0, 0.05)
    side = np.sign(probe.path_[:, 1][np.argmax(np.abs(probe.path_[:, 1]))])
    # the obstacle leaves the line to the target on the side away from the route
    moving = [RealCircle([0.0, 0.0], 0.3, velocity=[0.0, -side * 1.0])]
    paths = {}
    for h in (0.0, 5.0):
        ref = ReferenceGenerator(workspace=((-2, -2), (2, 2)), hysteresis=h, replan_every=1)
        ref(start, target, moving, 0.0, 0.05)
        first = ref.path_.copy()
        for _ in range(3):   # the obstacle is 1.5 m away now: the line is free (the anytime
            ref(start, target, moving, 1.5, 0.05)   # replan: its grid, its search, its smoothing)
        paths[h] = (first, ref.path_.copy())
    first, later = paths[5.0]
    assert np.array_equal(first, later)                     # kept the detour
    first, later = paths[0.0]
    assert _length(later) < _length(first) - 0.05           # took the straight line
    with pytest.raises(ValueError, match="hysteresis"):
        ReferenceGenerator(hysteresis=-0.1)


def _length(path):
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))


def test_blocked_check_skipping_clear_obstacles_agrees_with_the_full_check():
    """``_blocked`` does not evaluate obstacles whose bounds keep clear of the rest of the path
    (``_unscreened``): it must agree with the check over all obstacles, also when the path or
    the static obstacles change (their bounds are kept per path and obstacle objects) and for
    moving ones at any time. The obstacles are placed about the threshold away from the path."""
    rng = np.random.default_rng(3)
    ref, full = ReferenceGenerator(), ReferenceGenerator()
    full._unscreened = lambda *args: None
    outcomes, skipped = set(), 0
    triangle = np.array([[-0.2, -0.1], [0.2, -0.1], [0.0, 0.2]])

    def beside(path, clearance):
        k = int(rng.integers(len(path) - 1))
        p = path[k] + rng.uniform() * (path[k + 1] - path[k])
        angle = rng.uniform(0.0, 2 * np.pi)
        return p + (clearance + rng.uniform(-0.05, 0.1)) * np.array([np.cos(angle), np.sin(angle)])

    for trial in range(150):
        path = np.cumsum(rng.uniform(-1.0, 1.0, size=(int(rng.integers(2, 6)), 2)), axis=0)
        for r in (ref, full):
            r._set_path(path, path[-1])
        for version in range(2):   # new obstacle objects along the same path
            delta, t = rng.uniform(0.0, 0.3), rng.uniform(0.0, 2.0)
            threshold = delta + 0.1
            obstacles = []
            for k in range(int(rng.integers(1, 4))):
                if rng.random() < 0.5:
                    radius = rng.uniform(0.05, 0.4)
                    obstacles.append(Circle(beside(path, radius + threshold), radius))
                else:
                    w, h = rng.uniform(0.05, 0.5, size=2)
                    c = beside(path, max(w, h) + threshold)
                    obstacles.append(Polygon(c + [[-w, -h], [w, -h], [w, h], [-w, h]]))
            for k in range(int(rng.integers(0, 3))):
                v = rng.uniform(-0.5, 0.5, size=2)
                if k:
                    obstacles.append(Circle(beside(path, 0.2 + threshold) - v * t, 0.2, velocity=v))
                else:   # placed at time t through its triangle-wave motion
                    moving = Polygon(triangle, velocity=v, reverse_every=0.7)
                    c = beside(path, 0.2 + threshold) - moving.reference_point - moving.displacement(t)
                    obstacles.append(Polygon(triangle + c, velocity=v, reverse_every=0.7))
            for position in path[:-1] + rng.uniform(0.0, 1.0) * np.diff(path, axis=0):
                blocked = ref._blocked(position, obstacles, t, delta, 0.1)
                assert blocked == full._blocked(position, obstacles, t, delta, 0.1)
                outcomes.add(blocked)
                among = ref._unscreened(obstacles, t, ref._progress(position) + ref.resolution, threshold)
                skipped += among is not None and not all(among)
    assert outcomes == {True, False} and skipped > 50


@pytest.mark.parametrize("horizon", [0.0, 1.0])
def test_segments_the_blockers_show_clear_cross_only_free_cells(horizon):
    """``Blockers.clear`` (bounding circles and edge lines grown by the inflation) never calls a
    segment clear that crosses a blocked cell: checked by sampling it every twentieth of a cell
    on the grid (the oracle), for static and moving circles and polygons."""
    import dataclasses
    rng = np.random.default_rng(3)
    obstacles = [Circle((0.5, 0.4), 0.3), Polygon([[-1.0, -1.0], [-0.4, -1.1], [-0.6, -0.3]]),
                 Circle((-1.2, 1.0), 0.25, velocity=(0.3, -0.2)),
                 Polygon([[1.0, -1.5], [1.6, -1.5], [1.6, -0.9]], velocity=(-0.2, 0.1), reverse_every=2.0)]
    ref = ReferenceGenerator(workspace=((-2, -2), (2, 2)), prediction_horizon=horizon)
    grid = ref._build_grid(np.zeros(2), np.ones(2), obstacles, 0.7, 0.05, 0.1)
    assert grid.blockers is not None
    sampled = dataclasses.replace(grid, blockers=None)
    shown = 0
    for _ in range(400):
        a, b = rng.uniform(-2.1, 2.1, size=(2, 2))
        b = a + rng.uniform(0.05, 1.0) * (b - a) / np.linalg.norm(b - a)
        if grid.blockers.clear(a, b):
            shown += 1
            s = np.linspace(0.0, 1.0, 400)[:, None]
            assert sampled.free_at(a + s * (b - a)).all()
            assert grid.visible(a, b[None])[0]
    assert shown > 50


def test_the_waypoint_interpolation_is_point_at():
    from kcpmpc.planning.route import interpolate
    rng = np.random.default_rng(0)
    path = np.cumsum(rng.normal(size=(6, 2)), axis=0)
    arc = arc_lengths(path)
    for s in np.concatenate([rng.uniform(-1.0, arc[-1] + 1.0, 50), arc]):
        assert interpolate(float(s), arc.tolist(), path[:, 0].tolist(), path[:, 1].tolist()) == \
            tuple(point_at(path, arc, float(s)).tolist())


def test_a_map_built_from_scans_is_planned_on_whole_and_its_pieces_given_are_left_out():
    """``ScanMap.piece_ids`` holds the ids of the map's current pieces (a tile rebuilt: its old
    pieces' ids gone); given among the obstacles (as ``MappingPerception`` gives them), they
    change nothing of the plan: the route is the one planned with the map alone."""
    import shapely
    from kcpmpc.core import LaserScan
    from kcpmpc.perception import ScanMap

    def scan(polygon, pose, n=180):   # shapely's ray-boundary intersections
        a = -math.pi + 2 * math.pi / n * np.arange(n)
        ends = np.asarray(pose[:2]) + 6.0 * np.column_stack([np.cos(a), np.sin(a)])
        rays = shapely.linestrings(np.stack([np.broadcast_to(pose[:2], ends.shape), ends], axis=1))
        hits = shapely.intersection(rays, polygon.boundary)
        r = np.where(shapely.is_empty(hits), np.inf, shapely.distance(shapely.Point(pose[:2]), hits))
        return LaserScan(-math.pi, 2 * math.pi / n, r, 0.05, 6.0, np.asarray(pose, dtype=float))

    m = ScanMap((0, 0), (7, 5), 0.1)
    position, target = np.array([1.0, 2.5]), np.array([6.0, 2.5])
    m.update(scan(shapely.box(3.0, 1.5, 3.6, 3.5), (1.0, 2.5, 0.0)))
    pieces = m.pieces_near(position, 4.0)
    assert pieces and {id(q) for q in pieces} <= m.piece_ids
    m.update(scan(shapely.box(3.0, 1.5, 3.6, 4.2), (1.0, 2.5, 0.0)))   # more of the wall: tiles rebuilt
    again = m.pieces_near(position, 4.0)
    gone = [q for q in pieces if q not in again]
    assert gone and not {id(q) for q in gone} & m.piece_ids and {id(q) for q in again} <= m.piece_ids
    paths = []
    for given in (again, []):
        ref = ReferenceGenerator(workspace=((0, 0), (7, 5)), resolution=0.1, margin=0.1, static_map=m)
        ref(position, target, given + [Circle((5.0, 1.0), 0.3)], 0.0, 0.05, 0.2)
        paths.append(ref.path_)
    assert np.array_equal(paths[0], paths[1])
