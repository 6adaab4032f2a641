"""Anytime grid search (extra costs, a time budget) and the reference generator's stall escape."""
import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from kcpmpc.core import ProgressMonitor
from kcpmpc.planning.grid import astar, grid_search
from kcpmpc.planning.reference import ReferenceGenerator
from kcpmpc.world.obstacles import Circle


def dijkstra_cost(free, extra, start, goal):
    """The cheapest cost from start to goal by scipy's Dijkstra on the same graph (8-connected,
    no corner cutting, a move costs its length times 1 + the entered cell's extra): an oracle."""
    nx, ny = free.shape
    rows, cols, w = [], [], []
    for i in range(nx):
        for j in range(ny):
            if not free[i, j]:
                continue
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    if (di, dj) == (0, 0) or not (0 <= a < nx and 0 <= b < ny) or not free[a, b]:
                        continue
                    if di and dj and not (free[i + di, j] and free[i, j + dj]):
                        continue
                    rows.append(i * ny + j)
                    cols.append(a * ny + b)
                    w.append(math.hypot(di, dj) * (1.0 + extra[a, b]))
    graph = coo_matrix((w, (rows, cols)), shape=(nx * ny, nx * ny)).tocsr()
    return float(dijkstra(graph, directed=True, indices=start[0] * ny + start[1])[goal[0] * ny + goal[1]])


def path_cost(cells, extra):
    return sum(math.hypot(b[0] - a[0], b[1] - a[1]) * (1.0 + extra[b]) for a, b in zip(cells, cells[1:]))


@pytest.mark.parametrize("seed", range(12))
def test_search_with_extra_costs_is_cheapest_as_dijkstra(seed):
    rng = np.random.default_rng(seed)
    free = rng.random((18, 15)) > 0.25
    extra = np.where(rng.random(free.shape) < 0.3, rng.uniform(0, 5, free.shape), 0.0)
    start, goal = (0, 0), (17, 14)
    free[start] = free[goal] = True
    found = grid_search(free, start, goal, extra)
    best = dijkstra_cost(free, extra, start, goal)
    if math.isinf(best):
        assert found.cells == [] and not found.complete
        return
    assert found.complete and found.cells[0] == start and found.cells[-1] == goal
    assert found.cost == pytest.approx(best, abs=1e-9)
    assert path_cost(found.cells, extra) == pytest.approx(best, abs=1e-9)
    plain = grid_search(free, start, goal)
    assert plain.cells == astar(free, start, goal)
    assert plain.cost == pytest.approx(dijkstra_cost(free, np.zeros(free.shape), start, goal), abs=1e-9)


def test_budgeted_search_is_partial_and_an_ample_budget_is_the_full_search():
    free = np.ones((200, 200), dtype=bool)
    free[50:150, 100] = False
    full = grid_search(free, (0, 0), (199, 199))
    assert grid_search(free, (0, 0), (199, 199), budget_s=60.0).cells == full.cells
    partial = grid_search(free, (0, 0), (199, 199), budget_s=0.0)
    assert not partial.complete and partial.cells[0] == (0, 0) and partial.expanded < full.expanded


def test_replan_with_no_budget_keeps_the_path_and_an_ample_one_finds_the_new():
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=None)
    target = np.array([2.0, 0.0])
    ref((-2.0, 0.0), target, [], 0.0, 0.05)
    old = ref.path_.copy()
    wall = [Circle((0.0, 0.0), 0.8)]
    assert not ref.replan((-2.0, 0.0), target, wall, 0.0, 0.05, budget_ms=0.0)
    np.testing.assert_array_equal(ref.path_, old)         # kept: the budget ran out
    assert ref.replan((-2.0, 0.0), target, wall, 0.0, 0.05, budget_ms=60_000.0)
    fresh = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=None)
    fresh((-2.0, 0.0), target, wall, 0.0, 0.05)
    np.testing.assert_allclose(ref.path_, fresh.path_)    # the full search's path
    assert min(wall[0].signed_distance(ref.path_, t=0.0)) > 0.05


def test_first_plan_out_of_budget_holds_the_position_until_its_search_ends():
    """With no path to follow, a search that runs out of its budget holds the robot where it is
    (a partial path can lead into a dead end) and goes on at the next calls, a budget's worth
    each, to the path an unbudgeted plan finds."""
    start, target, wall = np.array([-2.0, 0.0]), np.array([2.0, 0.0]), [Circle((0.0, 0.0), 0.8)]
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=None, budget_ms=0.0)
    w = ref(start, target, wall, 0.0, 0.05)
    assert not ref.replan_complete_ and np.array_equal(w, start)
    calls = 1
    while len(ref.path_) < 2 and calls < 1000:
        w = ref(start, target, wall, 0.0, 0.05)
        assert len(ref.path_) >= 2 or np.array_equal(w, start)
        calls += 1
    assert 1 < calls < 1000
    full = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=None)
    full(start, target, wall, 0.0, 0.05)
    np.testing.assert_array_equal(ref.path_, full.path_)


def stand(ref, position, target, obstacles, calls, t0=0.0, delta=0.05):
    """Call the reference ``calls`` times from a robot that does not move (stuck)."""
    for k in range(calls):
        ref(position, target, obstacles, t0 + 0.1 * k, delta)


def pocket_length(ref, path):
    """Arc length of ``path`` inside the marked pockets (sampled every centimetre)."""
    seg = np.diff(path, axis=0)
    pts = np.vstack([path[i] + np.linspace(0, 1, max(2, int(np.linalg.norm(s) / 0.01)))[:, None] * s
                     for i, s in enumerate(seg)])
    c, r = ref.pockets_[:, :2], ref.pockets_[:, 2]
    inside = (np.linalg.norm(pts[:, None] - c[None], axis=2) <= r).any(axis=1)
    return 0.01 * inside.sum()


def test_a_robot_stuck_in_a_pocket_gets_a_route_round_it():
    # two discs with a narrow gap on the straight line, open space round them
    obstacles = [Circle((0.0, 0.42), 0.3), Circle((0.0, -0.42), 0.3)]
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=10)
    position, target = np.array([-0.6, 0.0]), np.array([2.0, 0.0])
    ref(position, target, obstacles, 0.0, 0.0)
    through = ref.path_.copy()
    assert np.all(np.abs(through[:, 1]) < 0.05)       # the gap
    stand(ref, position, target, obstacles, 9)
    assert ref.n_escapes_ == 0
    stand(ref, position, target, obstacles, 2)
    assert ref.n_escapes_ == 1 and ref.escaping_ and not ref.waiting_ and len(ref.pockets_)
    assert pocket_length(ref, ref.path_) < 0.5 * pocket_length(ref, through)
    assert np.abs(ref.path_[:, 1]).max() > 0.6        # round a disc, not through the gap
    # the escape ends once the robot is nearer the target than where it began
    ref(np.array([1.2, 0.0]), target, obstacles, 5.0, 0.0)
    assert not ref.escaping_
    ref(position, np.array([2.0, 0.5]), obstacles, 5.1, 0.0)   # a new target: pockets forgotten
    assert len(ref.pockets_) == 0


def test_a_robot_waiting_for_a_mover_does_not_escape_and_moves_on_when_it_has_gone():
    ref = ReferenceGenerator(workspace=((-4, -4), (4, 4)), escape_after=10)
    position, target = np.array([-1.0, 0.0]), np.array([2.0, 0.0])
    mover = [Circle((0.0, -0.3), 0.3, velocity=(0.0, 0.2))]
    stand(ref, position, target, mover, 30)
    assert ref.waiting_ and ref.n_escapes_ == 0
    gone = [Circle((0.0, 3.5), 0.3)]     # it has passed and stopped far away
    stand(ref, position, target, gone, 1, t0=3.0)
    assert not ref.waiting_
    stand(ref, position, target, gone, 9, t0=3.1)
    assert ref.n_escapes_ == 0           # escape_after more calls to move on first
    stand(ref, position, target, gone, 2, t0=4.0)
    assert ref.n_escapes_ == 1


def test_waiting_steps_do_not_count_as_steps_without_progress():
    m = ProgressMonitor(0.1, stall_time=1.0)
    m.start((0.0, 0.0), (5.0, 0.0))
    for _ in range(30):
        m.update((0.0, 0.0), (5.0, 0.0), 0, waiting=True)
    assert not m.stalled and m.waiting_steps == 30 and m.steps_without_progress == 0
    for _ in range(10):
        m.update((0.0, 0.0), (5.0, 0.0), 0)
    assert m.stalled


@pytest.mark.parametrize("kwargs", [{"escape_after": 0}, {"pocket_radius": 0.0}, {"pocket_cost": -1.0},
                                    {"budget_ms": -1.0}])
def test_invalid_escape_settings(kwargs):
    with pytest.raises(ValueError):
        ReferenceGenerator(**kwargs)


def test_the_loop_does_not_end_a_run_waiting_for_a_mover_and_records_waits_and_escapes():
    from kcpmpc.core.protocols import ControlStep
    from kcpmpc.loop.closedloop import Task, run
    from kcpmpc.world.plant import SystemPlant
    from kcpmpc.world.systems import Unicycle

    class Standing:
        """Stands still: waiting for 150 steps, then escaping for 5, then waiting again."""

        def reset(self):
            self.k = 0

        def step(self, observation):
            self.k += 1
            return ControlStep(u=np.zeros(2), waiting=self.k <= 150 or self.k > 155,
                               escaping=150 < self.k <= 155)

    task = Task("wait", Unicycle(), np.zeros(3), targets=np.array([[3.0, 0.0]]), max_steps=300)
    res = run(Standing(), SystemPlant(Unicycle()), task, stall_time=1.0)   # 10 steps
    # 150 waiting steps do not stall it; 5 escaping steps without progress do not reach 10
    assert res.termination == "max_steps" and res.steps == 300
    assert res.waiting_steps == 295 and res.escape_steps == 5 and res.escapes == 1
    d = res.to_dict()
    assert (d["waiting_steps"], d["escape_steps"], d["escapes"]) == (295, 5, 1)
    res = run(Standing(), SystemPlant(Unicycle()), task, stall_time=0.3)   # 3 steps: the escape stalls
    assert res.termination == "stalled" and res.steps == 153


def test_an_escape_from_a_closed_pocket_plans_through_the_gaps_that_keep_delta_and_radius():
    angles = np.arange(8) * np.pi / 4 + np.pi / 8
    ring = [Circle((0.8 * math.cos(a), 0.8 * math.sin(a)), 0.26) for a in angles]   # gaps 9 cm
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=5)
    position, target = np.array([0.0, 0.0]), np.array([2.0, 0.0])
    ref(position, target, ring, 0.0, 0.0)
    assert not np.array_equal(ref.goal_, target)      # closed at the grid's margin
    stand(ref, position, target, ring, 6, delta=0.0)
    assert ref.n_escapes_ == 1
    np.testing.assert_array_equal(ref.goal_, target)  # through a gap
    P = np.vstack([np.linspace(a, b, 50) for a, b in zip(ref.path_[:-1], ref.path_[1:])])
    assert min(float(np.min(o.signed_distance(P, t=0.0))) for o in ring) > -0.02


@pytest.mark.parametrize("seed", range(6))
def test_a_search_run_in_parts_is_the_search_run_once_and_as_cheap_as_dijkstra(seed):
    """``GridSearch`` run a few cells at a time (as the reference generator's anytime replans
    do) expands the same cells and ends with the same path as one run, whose cost is scipy's
    Dijkstra's on the same graph (the oracle)."""
    from kcpmpc.planning.grid import GridSearch
    rng = np.random.default_rng(100 + seed)
    free = rng.random((16, 14)) > 0.3
    extra = np.where(rng.random(free.shape) < 0.2, rng.uniform(0, 3, free.shape), 0.0)
    start, goal = (0, 0), (15, 13)
    free[start] = free[goal] = True
    whole = grid_search(free, start, goal, extra)
    parts = GridSearch(free, start, goal, extra)
    runs = 1
    while not parts.run(int(rng.integers(1, 9))):
        runs += 1
        assert not parts.result().complete
    found = parts.result()
    assert (found.cells, found.cost, found.expanded) == (whole.cells, whole.cost, whole.expanded)
    best = dijkstra_cost(free, extra, start, goal)
    if math.isinf(best):
        assert parts.exhausted and found.cells == []
    else:
        assert runs > 1 and found.complete and found.cost == pytest.approx(best, abs=1e-9)


def test_an_anytime_replan_keeps_the_path_until_its_search_ends_then_takes_the_full_plan():
    """With a few cells per call, the replan for a new target goes on over several calls, the
    old path followed meanwhile, and ends with the path a plan searched within one call finds;
    a path that becomes blocked is replanned at once."""
    start, first, second = np.array([-2.0, 0.0]), np.array([2.0, 0.0]), np.array([0.0, 2.5])
    paths = {}
    for per_call in (None, 10):
        ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=None, search_per_call=per_call)
        ref(start, first, [], 0.0, 0.05)
        old = ref.path_.copy()
        ref(start, second, [], 0.0, 0.05)   # a new target: a replan
        calls = 1
        while np.array_equal(ref.path_, old) and calls < 1000:   # the old path kept meanwhile
            ref(start, second, [], 0.0, 0.05)
            calls += 1
        paths[per_call] = (ref.path_.copy(), calls)
        blocked = ref.path_.copy()
        ref(start, second, [Circle((-1.0, 1.25), 0.4)], 0.0, 0.05)   # across the path
        assert not np.array_equal(ref.path_, blocked) and ref._job is None
    assert paths[None][1] == 1 and 1 < paths[10][1] < 1000   # kept for more than one call
    np.testing.assert_array_equal(paths[10][0], paths[None][0])


@pytest.mark.parametrize("case", ["open", "detour", "shut_in", "random"])
def test_a_plan_within_its_call_searching_before_labelling_finds_the_plan_labelling_first_finds(case):
    """A plan searched to its end within its call searches for the target before labelling the
    free regions (``SEARCH_FIRST_CELLS``): the same path and goal as ``replan`` (which labels
    first), whether the target is near, behind a long detour (the search outruns its first
    cells), shut in by walls (out of the start's region) or among random boxes."""
    from kcpmpc.planning.replans import SEARCH_FIRST_CELLS
    from kcpmpc.world.obstacles import Polygon

    def box(x0, y0, x1, y1):
        return Polygon([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    start, target = np.array([-2.0, -2.0]), np.array([1.5, 1.5])
    obstacles = {"open": [],
                 "detour": [box(-3.5, -1.0, 2.0, -0.9)],
                 "shut_in": [box(0.9, 0.9, 2.1, 1.0), box(0.9, 2.0, 2.1, 2.1), box(0.9, 0.9, 1.0, 2.1),
                             box(2.0, 0.9, 2.1, 2.1)]}
    rng = np.random.default_rng(3)
    corners = rng.uniform(-2.5, 2.0, size=(12, 2))
    obstacles["random"] = [box(x, y, x + 0.4, y + 0.3) for x, y in corners
                           if np.hypot(*(np.array([x, y]) - start)) > 0.8 and np.hypot(*(np.array([x, y]) - target)) > 0.8]
    searched, labelled = (ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=None) for _ in range(2))
    searched(start, target, obstacles[case], 0.0, 0.05)
    labelled.replan(start, target, obstacles[case], 0.0, 0.05)
    np.testing.assert_array_equal(searched.path_, labelled.path_)
    np.testing.assert_array_equal(searched.goal_, labelled.goal_)
    assert np.array_equal(searched.goal_, target) == (case != "shut_in")
    if case == "detour":   # the search went on past its first cells, the regions labelled
        grid = searched._grid
        found = grid_search(grid.free, grid.cell(start), grid.cell(target))
        assert found.expanded > SEARCH_FIRST_CELLS


def test_an_anytime_replan_finds_a_target_shut_in_by_labelling_not_by_exhausting_the_grid():
    """The target the last plan reached is shut in by walls: an anytime replan's search for it
    does not end in its first call, the next call labels the free regions, and the plan heads
    for the reachable point nearest the target, as a plan searched within one call does, after
    a few calls (exhausting the start's region, some 14,000 cells, would take over 1000)."""
    from kcpmpc.world.obstacles import Polygon
    start, target = np.array([-2.0, -2.0]), np.array([1.5, 1.5])

    def box(x0, y0, x1, y1):
        return Polygon([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    walls = [box(0.9, 0.9, 2.1, 1.0), box(0.9, 2.0, 2.1, 2.1), box(0.9, 0.9, 1.0, 2.1), box(2.0, 0.9, 2.1, 2.1)]
    goals = {}
    for per_call in (None, 10):
        ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), escape_after=None, search_per_call=per_call)
        ref(start, target, [], 0.0, 0.05)
        assert np.array_equal(ref.goal_, target)
        # a replan started as a periodic one is (with its first cells), then called on
        ref._plan(start, target, walls, 0.0, 0.05, 0.0, periodic=True,
                  expansions=None if per_call is None else per_call // 2)
        calls = 1
        while ref._job is not None and calls < 1000:
            ref._advance(per_call)
            calls += 1
        goals[per_call] = (ref.goal_.copy(), calls)
    assert goals[None][1] == 1 and 2 < goals[10][1] < 100
    assert not np.array_equal(goals[None][0], target)
    np.testing.assert_array_equal(goals[10][0], goals[None][0])


# -- a mover coming at the robot: the evasive waypoint ------------------------------------------
def mover_course(centre, radius, velocity, seconds):
    """The region a circle covers on its straight course over ``seconds`` (shapely): an oracle."""
    from shapely.geometry import LineString
    c, v = np.asarray(centre, float), np.asarray(velocity, float)
    return LineString([c, c + seconds * v]).buffer(radius, quad_segs=64)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_a_robot_standing_in_a_movers_path_is_led_out_of_its_course(side):
    """A circle comes at the robot from the south at 0.5 m/s (0.4 s to contact): the waypoint
    leaves the circle's whole course (shapely's buffer of its straight path) by Delta + radius +
    margin, sideways to the robot's side of the course; without evasion it lies in the course."""
    from shapely.geometry import Point
    position, target, delta, radius = np.array([0.05 * side, 0.0]), np.array([0.0, 2.0]), 0.05, 0.2
    mover = Circle((0.0, -0.8), 0.3, velocity=(0.0, 0.5))
    course = mover_course((0.0, -0.8), 0.3, (0.0, 0.5), 10.0)
    need = delta + radius + 0.05
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), prediction_horizon=1.0, evade_within=1.0)
    wp = ref(position, target, [mover], 0.0, delta, radius)
    assert ref.evading_ and course.distance(Point(wp)) >= need - 1e-3
    assert np.sign(wp[0]) == side and wp[1] < 0.5   # sideways on its side, not ahead into the course
    plain = ReferenceGenerator(workspace=((-3, -3), (3, 3)), prediction_horizon=1.0, evade_within=None)
    assert course.distance(Point(plain(position, target, [mover], 0.0, delta, radius))) < need


def test_a_robot_outside_a_movers_course_holds_rather_than_step_into_it():
    """The path's waypoint lies in the course of a circle about to cross it: the robot holds where
    it is (outside the course) until the circle has passed, then follows its path again."""
    position, target = np.array([-0.9, 0.0]), np.array([2.0, 0.0])
    mover = Circle((0.0, -0.8), 0.3, velocity=(0.0, 0.8))
    ref = ReferenceGenerator(workspace=((-3, -3), (3, 3)), prediction_horizon=1.0, evade_within=1.0)
    np.testing.assert_array_equal(ref(position, target, [mover], 0.0, 0.05, 0.2), position)
    assert ref.evading_
    later = ref(position, target, [mover], 3.0, 0.05, 0.2)   # the circle is 1.6 m north of the path by now
    assert not ref.evading_ and later[0] > position[0] + 0.5


def test_closed_loop_a_mover_cutting_across_the_robot_is_evaded_with_room_to_spare(unicycle_bilinear):
    """kcpmpc's own simulator, the unicycle with IR-SIM's kind of rate limits (2 m/s^2): a circle
    crosses the robot's line at it. With evasion the robot holds back or steps aside and keeps
    more than the planner's margin; without it the route leads in front of the circle and only
    the MPC's safety rows, at their bound Delta, keep it off."""
    from kcpmpc.control import run_scenario
    from kcpmpc.control.controllers import make_controller
    from kcpmpc.world.scenario import parse_scenario

    def run(evade_within):
        scenario = parse_scenario({
            "name": "cutting", "system": {"name": "unicycle", "dt": 0.1}, "start": [0.0, 0.0, 0.0],
            "targets": [[4.0, 0.0]], "max_steps": 45,
            "obstacles": [{"shape": "circle", "center": [1.8, -1.2], "radius": 0.3, "velocity": [-0.2, 0.4]}]})
        scenario.system.input_rate_limits = {"v": 2.0, "omega": 3.0}
        ctrl = make_controller("rg", scenario, unicycle_bilinear, 0.05,
                               reference_options={"prediction_horizon": 1.0, "evade_within": evade_within})
        return run_scenario(scenario, unicycle_bilinear, "rg", delta=0.05, seed=0, controller_objects=ctrl)

    evaded, plain = run(1.0), run(None)
    assert evaded.collision_steps == 0 and evaded.trajectory[-1, 0] > 0.5   # on its way
    assert evaded.min_clearance > 0.05 + 0.05, f"min clearance {evaded.min_clearance:.3f} m"
    assert plain.collision_steps == 0 and plain.min_clearance < 0.05 + 0.01
