"""The car's reference (Hybrid A*): paths a car can drive, checked against exact oracles."""
import math

import numpy as np
import pytest

from kcpmpc.planning.car_reference import CarReference, _cs_to_point, car_reference_options
from kcpmpc.integrations.irsim import irsim_system
from kcpmpc.world.obstacles import Circle, Polygon
from kcpmpc.planning.reference import ReferenceGenerator
from kcpmpc.world.systems import KinematicBicycle, System, Unicycle

R = KinematicBicycle().turning_radius   # 0.3 / tan 0.6 = 0.44 m


def curvatures(P):
    """Menger curvature of every triple of consecutive distinct points (1 / circumradius)."""
    a, b, c = P[:-2], P[1:-1], P[2:]
    ab, bc, ca = (np.linalg.norm(u, axis=1) for u in (b - a, c - b, a - c))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    return 2 * cross / np.maximum(ab * bc * ca, 1e-12)


def segments(ref):
    ends = [0, *ref.cusps_.tolist(), len(ref.path_) - 1]
    return [ref.path_[i:j + 1] for i, j in zip(ends[:-1], ends[1:])]


def drive(ref, pose, target, obstacles, delta=0.0, radius=0.0, steps=400, v_max=1.0):
    """A kinematic car (wheelbase 0.3 m, steering 0.6 rad) following the waypoints by pure
    pursuit, backward when the waypoint is behind it; returns the poses (K, 3)."""
    x = np.array(pose, dtype=float)
    poses = [x.copy()]
    for _ in range(steps):
        w = ref(x[:2], np.asarray(target, float), obstacles, 0.0, delta, radius, heading=x[2])
        c, s = math.cos(x[2]), math.sin(x[2])
        lx, ly = c * (w[0] - x[0]) + s * (w[1] - x[1]), -s * (w[0] - x[0]) + c * (w[1] - x[1])
        d2 = lx * lx + ly * ly
        if d2 < 1e-8:
            break
        sign = 1.0 if lx >= 0 else -1.0
        steer = float(np.clip(math.atan(2 * 0.3 * ly / d2), -0.6, 0.6))   # same circle either way
        v = sign * min(v_max, 2.0 * math.sqrt(d2))
        x = x + 0.05 * np.array([v * c, v * s, v * math.tan(steer) / 0.3])
        poses.append(x.copy())
        if np.linalg.norm(x[:2] - target) < 0.05:
            break
    return np.array(poses)


def test_the_car_reference_is_chosen_by_declared_properties_not_names():
    bike = car_reference_options(KinematicBicycle())
    assert bike == {"turning_radius": pytest.approx(0.3 / math.tan(0.6)), "forward_speed": 1.5,
                    "reverse_speed": 0.5}
    assert car_reference_options(Unicycle()) is None

    class Cart(System):   # a user's own car-like robot, no reverse gear
        name = "cart"
        state_names, input_names = ("px", "py", "yaw"), ("v", "curvature")
        angle_indices, heading_index = (2,), 2
        default_u_lower, default_u_upper = (0.0, -1.0), (2.0, 1.0)
        turning_radius = 1.0
        speed_range = (0.0, 2.0)

    assert car_reference_options(Cart()) == {"turning_radius": 1.0, "forward_speed": 2.0,
                                             "reverse_speed": 0.0}
    # IR-SIM's car: from its wheelbase and velocity bounds (no IR-SIM needed to build the class)
    acker = irsim_system("acker", True)(0.1, (-0.5, -0.6), (1.0, 0.6), wheelbase=0.34)
    assert car_reference_options(acker) == {"turning_radius": pytest.approx(0.34 / math.tan(0.6)),
                                            "forward_speed": 1.0, "reverse_speed": 0.5}
    assert car_reference_options(irsim_system("diff")(0.1, (-1.0, -1.0), (1.0, 1.0))) is None


def test_cs_shot_is_an_arc_of_radius_r_then_a_straight_line_to_the_point():
    (length, P), = [s for s in _cs_to_point(np.array([0.0, 0.0, 0.0]), np.array([0.0, 3.0]), 1.0, 0.01)
                    if s[1][0, 1] > 0]   # the left turn
    np.testing.assert_allclose(P[-1], [0.0, 3.0], atol=1e-9)
    # left circle about (0, 1): the tangent from (0, 3) touches it after a quarter turn plus
    # the angle asin(1/2) beyond it; the straight part is sqrt(2^2 - 1)
    assert length == pytest.approx(math.pi / 2 + math.pi / 6 + math.sqrt(3.0), abs=1e-9)
    arc = P[np.linalg.norm(P - [0.0, 1.0], axis=1) < 1.0 + 1e-9]
    assert len(arc) > 10


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, math.pi, -2.5])
def test_every_arc_respects_the_turning_radius_and_the_tightened_clearance(heading):
    obstacles = [Circle((4.0, 4.0), 0.5), Circle((2.6, 3.2), 0.25),
                 Polygon([(5.2, 4.6), (5.8, 4.4), (5.9, 5.3), (5.3, 5.4)])]
    delta, radius = 0.02, 0.1
    ref = CarReference(workspace=((0, 0), (8, 8)), turning_radius=R, forward_speed=1.5)
    ref(np.array([1.0, 4.0]), np.array([7.0, 4.5]), obstacles, 0.0, delta, radius, heading=heading)
    assert np.linalg.norm(ref.path_[-1] - [7.0, 4.5]) < 0.1
    for seg in segments(ref):
        assert np.all(curvatures(seg) <= 1.0 / R + 1e-6)
    # the path's first direction is the car's heading (forward) or its opposite (backward)
    d = (ref.path_[1] - ref.path_[0]) * ref.directions_[1]
    assert np.dot(d / np.linalg.norm(d), [math.cos(heading), math.sin(heading)]) > 0.99
    clear = np.min([o.signed_distance(ref.path_, radius=radius) for o in obstacles], axis=0)
    assert clear.min() >= delta


def test_a_goal_behind_the_car_in_a_corridor_is_reached_in_reverse():
    # a 1.2 m corridor (walls 0.3 m thick): no room to turn round with R = 0.44 m and a 0.1 m disc
    walls = [Polygon([(0, 0), (4, 0), (4, 0.3), (0, 0.3)]), Polygon([(0, 1.5), (4, 1.5), (4, 1.8), (0, 1.8)])]
    ref = CarReference(workspace=((0, 0), (4, 1.8)), turning_radius=R, forward_speed=1.0)
    poses = drive(ref, (3.0, 0.9, 0.0), np.array([1.0, 0.9]), walls, radius=0.1)
    assert np.linalg.norm(poses[-1, :2] - [1.0, 0.9]) < 0.05
    assert -1.0 in ref.directions_
    clear = np.min([o.signed_distance(poses[:, :2], radius=0.1) for o in walls], axis=0)
    assert clear.min() > 0


def test_a_goal_beside_the_car_takes_a_turn_the_car_can_follow():
    # the goal 0.5 m to the left: inside the left turning circle, out of reach of a plain turn
    ref = CarReference(workspace=((-3, -3), (3, 3)), turning_radius=R, forward_speed=1.0)
    poses = drive(ref, (0.0, 0.0, 0.0), np.array([0.0, 0.5]), [])
    # the follower stops where the goal is abeam: within the dense fields' 0.15 m tolerance
    assert np.linalg.norm(poses[-1, :2] - [0.0, 0.5]) < 0.15
    step = np.diff(poses[:, :2], axis=0)
    backward = np.sum(step * np.stack([np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])], axis=1), axis=1) < 0
    assert backward.any() or np.ptp(poses[:, 0]) > R   # a reversal or a loop round


def test_without_a_heading_it_is_the_point_robot_reference():
    obstacles = [Circle((0.0, 0.0), 0.3)]
    args = (np.array([-1.0, 0.0]), np.array([1.0, 0.0]), obstacles, 0.0, 0.1)
    car, point = CarReference(turning_radius=R), ReferenceGenerator()
    np.testing.assert_array_equal(car(*args), point(*args))
    np.testing.assert_array_equal(car.path_, point.path_)
    assert np.all(car.directions_ == 1)


def test_a_car_off_its_path_is_replanned_from_its_pose():
    """A car pushed more than ``replan_distance`` off its path (the MPC tracks a point, not the
    path) gets a new path from where it is by the time the periodic replan falls due, also in a
    static scene (where the periodic replan itself is skipped)."""
    obstacles = [Circle((2.0, 0.0), 0.4)]
    ref = CarReference(workspace=((-1, -2), (5, 2)), turning_radius=R, forward_speed=1.0,
                       replan_every=5, replan_distance=0.15)
    target = np.array([4.0, 0.0])
    ref(np.array([0.0, 0.0]), target, obstacles, 0.0, 0.0, 0.1, heading=0.0)
    first = ref.path_.copy()
    pushed = np.array([0.5, -0.8])   # 0.8 m beside the path, heading up
    dist = np.min(np.linalg.norm(first - pushed, axis=1))
    assert dist > 0.5
    for k in range(ref.replan_every):
        ref(pushed, target, obstacles, 0.0, 0.0, 0.1, heading=math.pi / 2)
    assert ref.n_replans_ == 2
    # the replan is anytime: the call that starts it builds its grid, the search and the
    # smoothing follow at the next calls
    for k in range(ref.replan_every - 1):
        if np.allclose(ref.path_[0], pushed):
            break
        ref(pushed, target, obstacles, 0.0, 0.0, 0.1, heading=math.pi / 2)
    assert ref.n_replans_ == 2
    np.testing.assert_allclose(ref.path_[0], pushed)
    # on its path, the car keeps it (the periodic replan's hysteresis keeps the current path)
    on_path = ref.path_[3].copy()
    along = (ref.path_[4] - ref.path_[3]) * ref.directions_[4]
    for k in range(3 * ref.replan_every):
        ref(on_path, target, obstacles, 0.0, 0.0, 0.1, heading=math.atan2(along[1], along[0]))
    np.testing.assert_allclose(ref.path_[0], pushed)



def _walls(lower, upper, t=0.3):
    (x0, y0), (x1, y1) = lower, upper
    return [Polygon([(x0 - t, y0 - t), (x1 + t, y0 - t), (x1 + t, y0), (x0 - t, y0)]),
            Polygon([(x0 - t, y1), (x1 + t, y1), (x1 + t, y1 + t), (x0 - t, y1 + t)]),
            Polygon([(x0 - t, y0), (x0, y0), (x0, y1), (x0 - t, y1)]),
            Polygon([(x1, y0), (x1 + t, y0), (x1 + t, y1), (x1, y1)])]


def _drivable(ref, obstacles, pose, delta, radius):
    """The oracles of a drivable plan: every segment between cusps turns no tighter than R,
    the first motion is along the heading (either way), and the polyline keeps Delta + radius
    from every obstacle (shapely's distances)."""
    import shapely.geometry as sg
    for seg in segments(ref):
        if len(seg) > 2:
            assert np.all(curvatures(seg) <= 1.0 / R + 1e-6)
    d = (ref.path_[1] - ref.path_[0]) * ref.directions_[1]
    assert np.dot(d / np.linalg.norm(d), [math.cos(pose[2]), math.sin(pose[2])]) > 0.99
    line = sg.LineString(ref.path_)
    clear = min(line.distance(sg.Polygon(o.vertices)) for o in obstacles) - radius
    assert clear >= delta - 1e-3   # the polyline's chords of the sampled arcs: within a millimetre


# a slot between a box and the right wall, 0.41 m wide: with Delta 0.02, a 0.1 m disc and the
# planner's 0.05 m margin its free cells are a strip about one cell wide
SLOT = [Polygon([(1.6, 0), (2.59, 0), (2.59, 1.0), (1.6, 1.0)])] + _walls((0, 0), (3, 3))


@pytest.mark.parametrize("heading", [0.0, -0.8])
def test_a_car_facing_the_wall_in_a_dead_end_gets_a_drivable_way_out(heading):
    """Facing the wall at the bottom of the slot, no arc of the search stays in its free strip:
    the search from the pose finds nothing, and the escape (arcs of one cell, allowed into the
    margin band while keeping Delta + radius) turns the car out in short legs."""
    pose = (2.795, 0.5, heading)
    target = np.array([0.8, 2.5])
    ref = CarReference(workspace=((-0.5, -0.5), (3.5, 3.5)), turning_radius=R, forward_speed=1.0)
    ref(np.array(pose[:2]), target, SLOT, 0.0, 0.02, 0.1, heading=heading)
    assert ref.escaped_
    assert np.linalg.norm(ref.path_[-1] - target) < 0.1
    _drivable(ref, SLOT, pose, 0.02, 0.1)


@pytest.mark.parametrize("pose", [(2.55, 0.45, 0.0), (2.7, 0.6, 0.3), (2.5, 0.3, -math.pi / 2)])
def test_a_car_in_a_corner_backs_out_on_a_drivable_path(pose):
    box = [Polygon([(1.6, 0), (2.1, 0), (2.1, 1.0), (1.6, 1.0)])] + _walls((0, 0), (3, 3))
    target = np.array([0.8, 2.5])
    ref = CarReference(workspace=((-0.5, -0.5), (3.5, 3.5)), turning_radius=R, forward_speed=1.0)
    ref(np.array(pose[:2]), target, box, 0.0, 0.02, 0.1, heading=pose[2])
    assert np.linalg.norm(ref.path_[-1] - target) < 0.1
    _drivable(ref, box, pose, 0.02, 0.1)
    poses = drive(ref, pose, target, box, delta=0.02, radius=0.1, steps=600)
    assert np.linalg.norm(poses[-1, :2] - target) < 0.15


def test_a_replan_is_spread_over_calls_and_finds_the_path_of_a_whole_search(monkeypatch):
    """With ``search_per_call`` k no call expands more than k poses of a replan (the current
    path followed meanwhile), and the path it ends with is the one the search finds in one go."""
    from kcpmpc.planning import car_reference as cr
    obstacles = [Circle((2.0, 0.0), 0.4), Circle((3.0, 1.0), 0.3), Circle((3.2, -0.9), 0.3)]
    args = (np.array([4.5, 0.2]), obstacles, 0.0, 0.02, 0.1)
    runs: list = []
    run = cr._PoseSearch.run

    def counted(search, expansions=None, deadline=None):
        before = search.expanded
        done = run(search, expansions, deadline)
        runs.append(search.expanded - before)
        return done

    monkeypatch.setattr(cr._PoseSearch, "run", counted)
    paths = []
    for per_call in (None, 3):
        ref = CarReference(workspace=((-1, -2), (5, 2)), turning_radius=R, forward_speed=1.0,
                           replan_every=2, search_per_call=per_call)
        ref(np.array([0.0, 0.0]), *args, heading=0.0)   # the first plan: to the end
        runs.clear()
        for _ in range(40):   # off the path, heading up: replanned from the pose
            ref(np.array([0.0, 0.6]), *args, heading=math.pi / 2)
        paths.append(ref.path_.copy())
        if per_call is not None:
            assert max(runs) <= per_call and sum(runs) > per_call
    np.testing.assert_allclose(paths[0][0], [0.0, 0.6])
    np.testing.assert_array_equal(paths[0], paths[1])


def test_a_car_at_the_end_of_its_path_beside_the_goal_is_replanned_from_its_pose():
    """The car stopped at its path's end 0.13 m beside the goal (inside its turning circle,
    within ``replan_distance`` of the path): tracking the point cannot reach it, so the periodic
    check plans the manoeuvre from the pose, which ends within two cells of the goal."""
    target = np.array([2.0, 0.0])
    ref = CarReference(workspace=((-1, -2), (4, 2)), turning_radius=R, forward_speed=1.0, replan_every=5)
    ref(np.array([0.0, 0.0]), target, [], 0.0, 0.0, 0.1, heading=0.0)
    beside = np.array([2.0, 0.13])
    for _ in range(3 * ref.replan_every):
        ref(beside, target, [], 0.0, 0.0, 0.1, heading=0.0)
    np.testing.assert_allclose(ref.path_[0], beside)
    assert np.linalg.norm(ref.path_[-1] - target) <= 0.1 + 1e-9
    assert len(ref.cusps_) >= 1 or np.ptp(ref.path_[:, 0]) > R   # a reversal or a loop round


def test_a_car_stuck_driving_one_way_escapes_the_other_way_first():
    """A car that makes no progress along its path (the MPC cannot follow it: nosed up to an
    obstacle its footprint does not clear) escapes by a plan whose first leg leaves the way it
    was stuck driving: backward from a forward leg, then forward from the backward one."""
    ref = CarReference(workspace=((0, 0), (6, 4)), turning_radius=R, forward_speed=1.0, reverse_speed=0.5,
                       escape_after=3)
    obstacles = [Circle((2.2, 2.0), 0.3)]
    position, heading, target = np.array([0.8, 2.0]), 0.0, np.array([5.0, 2.0])
    first = []   # (escapes so far, the direction of the path's first leg) at every call
    for _ in range(8):   # the car stands where it is
        ref(position, target, obstacles, 0.0, 0.05, 0.2, heading=heading)
        first.append((ref.n_escapes_, float(ref.directions_[1])))
    assert first[0] == (0, 1.0)                  # the plan drives forward round the circle
    escapes = dict(first)
    assert escapes[1] == -1.0 and escapes[2] == 1.0   # escape 1 backward, escape 2 forward again
