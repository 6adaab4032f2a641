"""A solver outage mid-run: the robot brakes to a stop without collision and resumes (issue 25).

The outage is a test back-end registered through ``register_qp_solver``: DAQP whose solves fail
while a switch is on; a wrapper controller turns it on for 20 control steps mid-run."""
import numpy as np
import pytest

from kcpmpc.control import run_scenario
from kcpmpc.control.controllers import make_controller
from kcpmpc.control.mpc import MPCSettings
from kcpmpc.control.qp import DAQPBackend, QPResult, register_qp_solver, unregister_qp_solver
from kcpmpc.core import Fallback, Status
from kcpmpc.world.scenario import example_path, list_examples, load_scenario

OUTAGE = {"on": False}
START, LENGTH = 30, 20


class OutageBackend(DAQPBackend):
    """DAQP whose solves report "infeasible" while ``OUTAGE["on"]``."""

    def solve(self):
        res = super().solve()
        if OUTAGE["on"]:
            return QPResult(Status.FALLBACK_INFEASIBLE, res.iterations, res.x, res.y)
        return res


class Outage:
    """The controller with the back-end failing on its steps START .. START + LENGTH - 1;
    records each step's status and input and the state it was computed at."""

    def __init__(self, controller):
        self.controller, self.k, self.log = controller, 0, []

    def reset(self):
        self.controller.reset()
        self.k, self.log = 0, []

    def step(self, observation):
        OUTAGE["on"] = START <= self.k < START + LENGTH
        try:
            step = self.controller.step(observation)
        finally:
            OUTAGE["on"] = False
        self.log.append((step.status, np.array(step.u), np.array(observation.x)))
        self.k += 1
        return step


@pytest.fixture
def outage_solver():
    register_qp_solver("outage", OutageBackend)
    yield "outage"
    unregister_qp_solver("outage")


def run_with_outage(scenario, model, delta):
    ctrl = Outage(make_controller("rg", scenario, model, delta, MPCSettings(solver="outage")))
    result = run_scenario(scenario, model, "rg", delta=delta, seed=0, controller_objects=ctrl)
    return result, ctrl.log


def check_outage(scenario, result, log):
    """Every outage step fell back; by its end the robot commands the stop input (it has
    stopped); no collision in the whole run, and it still reaches every target."""
    system = scenario.system
    window = log[START:START + LENGTH]
    assert len(window) == LENGTH, "the run ended before the outage did"
    assert all(Status(s).failed for s, _, _ in window)
    for _, u, x in window[-5:]:  # stopped: the stop input at the measured state
        np.testing.assert_allclose(u, system.stop_input(x), atol=1e-9)
    assert result.collision_steps == 0, f"min clearance {result.min_clearance:.3f} m"
    assert result.reached_all and result.termination == "reached"
    assert not any(Status(s).failed for s, _, _ in log[START + LENGTH:])  # solves resumed


def test_outage_on_an_example_brakes_to_a_stop_and_resumes(unicycle_bilinear, outage_solver):
    scenario = load_scenario(example_path("dynamic_sequence"))
    result, log = run_with_outage(scenario, unicycle_bilinear, 0.05)
    check_outage(scenario, result, log)
    speeds = [abs(u[0]) for _, u, _ in log[START - 1:START + 5]]
    assert all(b <= a + 1e-12 for a, b in zip(speeds, speeds[1:]))  # braking, never speeding up


def test_fallback_kind_is_in_the_step(unicycle_bilinear, outage_solver):
    scenario = load_scenario(example_path("single_obstacle"))
    ctrl = make_controller("rg", scenario, unicycle_bilinear, 0.05, MPCSettings(solver="outage"))
    mpc = ctrl.mpc
    x = np.asarray(scenario.start, float)
    first = mpc.step(x, np.asarray(scenario.targets[0], float))
    assert first.fallback == Fallback.NONE and first.status.ok
    OUTAGE["on"] = True
    try:
        second = mpc.step(scenario.system.step(x, first.u), np.asarray(scenario.targets[0], float), 0.1)
    finally:
        OUTAGE["on"] = False
    assert second.fallback in (Fallback.BRAKE, Fallback.STOP) and second.failed
    assert np.all(np.isfinite(second.plan))  # the manoeuvre's predicted positions


@pytest.mark.slow
@pytest.mark.parametrize("name", list_examples())
def test_every_example_survives_a_20_step_solver_outage(name, outage_solver):
    from kcpmpc.pipeline.calibration import default_model, margin_for
    scenario = load_scenario(example_path(name))
    model, calibration = default_model(scenario, progress=False, confidence=0.98)
    result, log = run_with_outage(scenario, model, margin_for(calibration, 0.98))
    check_outage(scenario, result, log)
