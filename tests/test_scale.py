"""Many obstacles: the MPC's nearest-obstacle slots against the full problem, and a scenario of
1,000 obstacles (the documented maximum) run in closed loop (reference generator + MPC)."""
import numpy as np
import pytest

from kcpmpc.control.mpc import MPC, MPCSettings
from kcpmpc.world.obstacles import Circle, Polygon
from kcpmpc.world.scenario import MAX_OBSTACLES, parse_scenario
from kcpmpc.control.controllers import run_scenario

# the full problem against the slots over many steps, and a closed loop among 1,000 obstacles
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def system(unicycle):
    return unicycle


@pytest.fixture(scope="module")
def model(unicycle_bilinear):
    return unicycle_bilinear


def scattered(rng, n, half, keep_clear):
    """``n`` circles and small squares in [-half, half]^2, none within 0.6 m of ``keep_clear``."""
    out = []
    while len(out) < n:
        c = rng.uniform(-half, half, 2)
        if min(np.linalg.norm(c - p) for p in keep_clear) < 0.6:
            continue
        r = rng.uniform(0.05, 0.15)
        if len(out) % 3 == 2:
            out.append(Polygon(c + r * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])))
        else:
            out.append(Circle(c, r, velocity=rng.uniform(-0.2, 0.2, 2) if len(out) % 5 == 0 else (0, 0)))
    return out


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_nearest_slots_give_the_full_problems_steps(model, system, solver):
    """40 obstacles, 8 slots per shape: the same inputs as the MPC that holds all 40 (the far
    ones are inactive), over a closed loop that passes between them."""
    rng = np.random.default_rng(1)
    start, goal = np.array([-2.0, 0.0]), np.array([2.0, 0.0])
    obstacles = scattered(rng, 40, 2.5, [start, goal])
    options = {} if solver == "daqp" else dict(eps_abs=1e-9, eps_rel=1e-9, polishing=True,
                                                max_iter=100000)
    full = MPC(model, system, obstacles, None, 0.0, 0.05,
               MPCSettings(solver=solver, solver_options=options, obstacle_slots=40))
    slots = MPC(model, system, obstacles, None, 0.0, 0.05,
                MPCSettings(solver=solver, solver_options=options, obstacle_slots=8))
    assert slots.qp_data(np.r_[start, 0.0], goal, 0.0).A.shape[0] < \
        full.qp_data(np.r_[start, 0.0], goal, 0.0).A.shape[0]
    x = np.r_[start, 0.0]
    for k in range(25):
        a, b = full.step(x, goal, 0.1 * k), slots.step(x, goal, 0.1 * k)
        # solved, no row relaxed (the exact penalty is above the multipliers of a goal 4 m away:
        # ``MPCSettings.slack_linear``)
        assert a.status == b.status == "solved"
        # DAQP's answers are exact; OSQP's rows are tightened by its stopping bound (eps_abs +
        # eps_rel times the largest row bound, which differs between the two problems): the
        # applied input agrees closely, the plan's tail to that bound
        if solver == "daqp":
            np.testing.assert_allclose(b.inputs, a.inputs, atol=1e-5)
        else:
            np.testing.assert_allclose(b.u, a.u, atol=5e-5)
            np.testing.assert_allclose(b.inputs, a.inputs, atol=5e-4)
        x = system.step(x, a.u)


def test_a_thousand_obstacles_run_in_closed_loop(model):
    """The documented maximum number of obstacles: the reference generator and the MPC run, the
    robot makes progress without collision or solver failure."""
    rng = np.random.default_rng(0)
    half = 15.0
    start, goal = np.array([-half + 1, 0.0]), np.array([half - 1, 0.0])
    obstacles = scattered(rng, MAX_OBSTACLES, half, [start, goal])
    scenario = parse_scenario({
        "name": "thousand", "system": {"name": "unicycle", "dt": 0.1},
        "start": [start[0], start[1], 0.0], "targets": [goal.tolist()], "tolerance": 0.1,
        "max_steps": 15, "workspace": {"lower": [-half - 0.5] * 2, "upper": [half + 0.5] * 2},
        "obstacles": [o.to_dict() for o in obstacles]})
    res = run_scenario(scenario, model, "rg", delta=0.05, seed=0)
    assert res.steps == 15 and res.collision_steps == 0 and res.solver_failures == 0
    assert res.trajectory[-1][0] - res.trajectory[0][0] > 0.5  # it moves toward the target
