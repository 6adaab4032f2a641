"""Recursive feasibility of the MPC (``kcpmpc.control.problem``): with the terminal condition
(the plan ends at its stop input) the previous plan shifted by one step keeps every row of the
next step for a static obstacle and an exact model, and the first step's rows are kept whenever
they can be, however far the tail must be relaxed. The oracle is the rows themselves: the next
step's QP (``MPC.qp_data``) evaluated at the shifted plan, and the exact signed distance of the
positions the true system reaches."""
import numpy as np
import pytest

from kcpmpc.control import terminal_input
from kcpmpc.control.mpc import MPC, MPCSettings, Status
from kcpmpc.core import check_terminal
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.world.obstacles import Polygon
from kcpmpc.world.systems import KinematicBicycle, System


class Integrator(System):
    """x+ = x + dt u: velocity inputs, a model that learns it exactly (its lift holds the state)."""

    name = "test-integrator"
    state_names = ("x", "y")
    input_names = ("vx", "vy")
    default_u_lower = (-1.0, -1.0)
    default_u_upper = (1.0, 1.0)
    sample_lower = (-2.0, -2.0)
    sample_upper = (2.0, 2.0)

    def dynamics(self, x, u, m):
        return [x[0] + self.dt * u[0], x[1] + self.dt * u[1]]


# a wall across the way at x = 1 (a box, wide enough that no plan goes round it in one horizon),
# the reference behind it: every plan presses toward it at full speed
WALL = Polygon([[1.0, -3.0], [1.5, -3.0], [1.5, 3.0], [1.0, 3.0]])
REF = np.array([3.0, 0.0])
DELTA = 0.05


@pytest.fixture(scope="module")
def system():
    return Integrator()


@pytest.fixture(scope="module")
def model(system):
    return make_model("edmd", system, 4).fit_trajectories(collect_random(system, 20, 20))


def mpc_of(model, system, **settings):
    settings.setdefault("standstill_iterations", 0)
    return MPC(model, system, [WALL], None, 0.0, DELTA, MPCSettings(compile=False, **settings))


def shifted_rows(mpc, system, x0):
    """One step from x0, the true system moved by its input, and the least slack of the next
    step's rows (dynamics, safety, bounds) at the previous plan shifted by one step with its
    last input repeated and zero slacks (>= 0: feasible), with that step's exact clearances."""
    step = mpc.step(x0, REF, 0.0)
    assert step.status == Status.SOLVED
    x1 = system.step(x0, step.u)
    qp = mpc.qp_data(x1, REF, system.dt)
    N, m = mpc.N, system.n_u
    U = np.vstack([step.inputs[1:], step.inputs[-1:]])
    w = np.concatenate([U.ravel(), np.zeros(qp.A.shape[1] - N * m)])
    Aw = qp.A @ w
    gap = min(float(np.min(Aw - qp.l)), float(np.min(qp.u - Aw)))
    # the positions the true system reaches along the shifted plan, and their clearance
    xs = [x1]
    for u in U:
        xs.append(system.step(xs[-1], u))
    clearance = WALL.signed_distance(np.array(xs[1:]))
    return step, gap, clearance


def test_the_model_is_exact(model, system):
    x, U = np.array([0.3, -0.2]), np.random.default_rng(0).uniform(-1, 1, (10, 2))
    truth = [x]
    for u in U:
        truth.append(system.step(truth[-1], u))
    np.testing.assert_allclose(model.rollout(x, U), np.array(truth), atol=1e-9)


def test_the_shifted_plan_of_a_solve_is_feasible_at_the_next_step(model, system):
    # 0.9 m from the wall: the plan (its last input the stop input) ends pressing on the margin
    x0 = np.array([0.1, 0.0])
    step, gap, clearance = shifted_rows(mpc_of(model, system), system, x0)
    np.testing.assert_allclose(step.inputs[-1], system.stop_input(np.zeros(2)), atol=1e-9)
    assert step.plan[-1, 0] == pytest.approx(1.0 - DELTA, abs=1e-6)   # it presses on the wall
    assert gap >= -1e-7
    assert clearance.min() >= DELTA - 1e-7


def test_without_the_terminal_condition_the_shifted_plan_runs_into_the_wall(model, system):
    # the oracle can fail: a plan that reaches Delta at its end still moving does not stay clear
    # (1 m from the wall, it drives at full speed to the margin at its last step)
    step, gap, clearance = shifted_rows(mpc_of(model, system, terminal=False), system, np.zeros(2))
    assert step.inputs[-1, 0] > 0.1
    assert gap < -1e-3
    assert clearance.min() < DELTA - 1e-3


def test_the_applied_step_is_kept_when_only_the_tail_is_infeasible(model, system):
    """A wall behind the robot whose region radius grows to 0.6 m from step 2 on (a predicted
    obstacle's conformal region, ``radii``): no position within reach keeps the tail's rows, and
    the way to need less slack is forward, into the wall ahead; the first step can be kept. Its
    rows hold (the robot stops at the margin, 3 cm on) and the step says it was relaxed. With
    one slack shared by every step, the first step's rows were relaxed as much as the tail's,
    and the robot drove on at full speed to 2 cm inside the wall."""
    behind = Polygon([[0.0, -3.0], [0.5, -3.0], [0.5, 3.0], [0.0, 3.0]])
    obstacles = [WALL, behind]
    mpc = MPC(model, system, obstacles, None, 0.0, DELTA,
              MPCSettings(compile=False, standstill_iterations=0, slack_max=10.0))
    N = mpc.N
    predicted = np.stack([np.tile(o.reference_point, (N, 1)) for o in obstacles])
    radii = np.zeros((2, N))
    radii[1, 1:] = 0.6
    x0 = np.array([1.0 - DELTA - 0.03, 0.0])   # 3 cm outside the first step's margin
    step = mpc.step(x0, REF, 0.0, obstacles, predicted, radii)
    assert step.status == Status.SOLVED_RELAXED
    assert step.slack_shared + step.slacks[1:].min() > 0.05
    assert step.slacks[0] < 1e-6
    x1 = system.step(x0, step.u)
    assert WALL.signed_distance(x1[None])[0] == pytest.approx(DELTA, abs=1e-6)   # active, kept
    assert behind.signed_distance(x1[None])[0] > DELTA


def test_a_first_step_that_cannot_be_kept_is_relaxed_by_its_own_need(model, system):
    # 1 cm from the wall, Delta 0.2 m: the best first step backs off at full speed to 0.11 m and
    # still misses Delta by 0.09 m; its slack is that and no more
    mpc = mpc_of(model, system)
    x0 = np.array([1.0 - 0.01, 0.0])
    mpc.set_delta(np.full(mpc.N, 0.2))
    step = mpc.step(x0, REF, 0.0)
    need = 0.2 - (0.01 + system.dt * 1.0)   # full reverse: 0.11 m clear after one step
    assert step.status == Status.SOLVED_RELAXED
    assert step.u[0] == pytest.approx(-1.0, abs=1e-6)
    assert step.slacks[0] == pytest.approx(need, abs=1e-5)


def test_the_terminal_input_is_the_stop_input_of_velocity_inputs_only(system):
    np.testing.assert_array_equal(terminal_input(system, MPCSettings(compile=False)), [0.0, 0.0])
    assert terminal_input(system, MPCSettings(compile=False, terminal=False)) is None
    assert terminal_input(KinematicBicycle(), MPCSettings(compile=False)) is None


def test_an_unreachable_stop_input_is_one_line():
    with pytest.raises(ValueError, match=r"^terminal: the stop input v = 0 is not reachable within the horizon "
                                         r"of 10 steps .*needs a horizon of 20"):
        check_terminal("terminal", [0.0], [-1.0], [1.0], [0.05], 10, ["v"])
    with pytest.raises(ValueError, match="^terminal: the stop input v = 0 is outside its bounds"):
        check_terminal("terminal", [0.0], [0.2], [1.0], [np.inf], 10, ["v"])
    with pytest.raises(ValueError, match="^terminal: a horizon of 1 step would hold the robot at rest"):
        check_terminal("terminal", [0.0], [-1.0], [1.0], [np.inf], 1, ["v"])
    with pytest.raises(ValueError, match="^terminal: must be true or false"):
        MPCSettings(terminal="yes")
