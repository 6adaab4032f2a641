"""A solver outage mid-run: the robot brakes to a stop without collision and resumes (issue 25).

The outage is a test back-end registered through ``register_qp_solver``: DAQP whose solves fail
while a switch is on; a wrapper controller turns it on for 20 control steps mid-run."""
import time

import numpy as np
import pytest

from kcpmpc.control import run_scenario
from kcpmpc.control.controllers import make_controller
from kcpmpc.control.mpc import MPCSettings
from kcpmpc.control.qp import DAQPBackend, QPResult, register_qp_solver, unregister_qp_solver
from kcpmpc.core import Fallback, Status
from kcpmpc.world.scenario import example_path, list_examples, load_scenario

OUTAGE = {"on": False}
START, LENGTH = 10, 20  # the outage from the 11th step: mid-run on every example (the shortest reach in ~30)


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
        self.controller, self.k, self.log, self.plans = controller, 0, [], []

    def reset(self):
        self.controller.reset()
        self.k, self.log, self.plans = 0, [], []

    def step(self, observation):
        OUTAGE["on"] = START <= self.k < START + LENGTH
        before = len(PLANS)
        try:
            step = self.controller.step(observation)
        finally:
            OUTAGE["on"] = False
        self.log.append((step.status, np.array(step.u), np.array(observation.x)))
        self.plans.append(PLANS[-1] if len(PLANS) > before else None)   # (chosen, candidates)
        self.k += 1
        return step


PLANS: list = []   # every BrakingFallback.plan's (chosen, candidates), with ``planned``


@pytest.fixture
def planned(monkeypatch):
    """Record every fallback's chosen manoeuvre and candidates in PLANS."""
    from kcpmpc.control.fallback import BrakingFallback
    plan = BrakingFallback.plan

    def recording(self, *args, **kw):
        out = plan(self, *args, **kw)
        PLANS.append(out)
        return out

    monkeypatch.setattr(BrakingFallback, "plan", recording)
    yield PLANS
    PLANS.clear()


@pytest.fixture
def outage_solver():
    register_qp_solver("outage", OutageBackend)
    yield "outage"
    unregister_qp_solver("outage")


def run_with_outage(scenario, model, delta, reference_options=None, plans=None):
    ctrl = Outage(make_controller("rg", scenario, model, delta, MPCSettings(solver="outage"),
                                  reference_options=reference_options))
    result = run_scenario(scenario, model, "rg", delta=delta, seed=0, controller_objects=ctrl)
    if plans is not None:
        plans[:] = ctrl.plans
    return result, ctrl.log


def check_outage(scenario, result, log, plans=None):
    """Every outage step fell back; by its end the robot commands the stop input (it has
    stopped), except on a step where standing there fails the check (a mover coming) and an
    escape that keeps clearer is applied (``plans``: each step's recorded fallback); no
    collision in the whole run, and it still reaches every target."""
    system = scenario.system
    window = log[START:START + LENGTH]
    assert len(window) == LENGTH, "the run ended before the outage did"
    assert all(Status(s).failed for s, _, _ in window)
    chosen = [None] * LENGTH if plans is None else plans[START:START + LENGTH]
    escaped, gap, applied = False, None, None
    for (_, u, x), made in zip(window, chosen):
        kind = None if made is None else made[0].kind
        if kind == Fallback.ESCAPE:   # only where standing fails the check, and clearer than it
            stop = [c for c in made[1] if c.kind == Fallback.STOP]
            assert stop and not stop[0].safe and made[0].clearance > stop[0].clearance
            escaped = True
        elif escaped and kind == Fallback.SHIFT:   # the escape's manoeuvre carried on
            np.testing.assert_allclose(u, applied[1], atol=1e-9)
        elif escaped:   # braking after it: each input nearer the stop input
            assert np.all(np.abs(u - system.stop_input(x)) <= gap + 1e-9)
        gap, applied = np.abs(u - system.stop_input(x)), None if made is None else made[0].inputs
    if escaped:   # the last manoeuvre ends at rest within the horizon
        np.testing.assert_allclose(applied[-1], system.stop_input(window[-1][2]), atol=1e-9)
    for _, u, x in ([] if escaped else window[-5:]):  # stopped: the stop input at the measured state
        np.testing.assert_allclose(u, system.stop_input(x), atol=1e-9)
    assert result.collision_steps == 0, f"min clearance {result.min_clearance:.3f} m"
    assert result.reached_all and result.termination == "reached"
    assert not any(Status(s).failed for s, _, _ in log[START + LENGTH:])  # solves resumed


def test_outage_on_an_example_brakes_to_a_stop_and_resumes(unicycle_bilinear, outage_solver, planned):
    scenario = load_scenario(example_path("dynamic_sequence"))
    plans: list = []
    result, log = run_with_outage(scenario, unicycle_bilinear, 0.05, plans=plans)
    check_outage(scenario, result, log, plans)
    # once the last good plan's own inputs are used up (a horizon into the outage), every
    # candidate brakes: never speeding up, until an escape (checked by check_outage) starts
    kinds = [None if made is None else made[0].kind for made in plans[START:START + LENGTH]]
    end = next((k for k, kind in enumerate(kinds) if kind == Fallback.ESCAPE), LENGTH)
    speeds = [abs(u[0]) for _, u, _ in log[START + 10:START + end]]
    assert all(b <= a + 1e-12 for a, b in zip(speeds, speeds[1:]))


def test_an_outage_with_a_mover_approaching_follows_the_shifted_plan(unicycle_bilinear, outage_solver,
                                                                     monkeypatch):
    """A circle heads for the robot at 1 m/s; the solver fails from the 11th step, while the
    last good plan is swerving round it. Braking or stopping there leaves the robot in the
    circle's way (collision steps, checked by running the same outage with the shifted-plan
    candidate withheld); the shifted plan, checked against the tightened rows and applied when
    braking is not safe, carries the swerve on: no collision step (the same run with neither
    the shifted plan nor the escapes has collision steps)."""
    from kcpmpc.control.fallback import BrakingFallback
    from kcpmpc.world.scenario import parse_scenario
    scenario = parse_scenario({
        "name": "oncoming", "system": {"name": "unicycle", "dt": 0.1}, "start": [-2.0, 0.0, 0.0],
        "targets": [[2.0, 0.0]], "max_steps": 40,
        "obstacles": [{"shape": "circle", "center": [1.0, 0.05], "radius": 0.25, "velocity": [-1.0, 0.0]}]})
    plan, kinds, withheld = BrakingFallback.plan, [], {"on": False}

    def recorded(self, x, u_prev, margin, clearance, lead, previous=None, **kw):
        escapes = self.escape_inputs
        if withheld["on"]:   # braking and stopping only: no shifted plan, no escapes
            self.escape_inputs = escapes[:0]
        try:
            chosen, candidates = plan(self, x, u_prev, margin, clearance, lead,
                                      None if withheld["on"] else previous, **kw)
        finally:
            self.escape_inputs = escapes
        kinds.append(chosen.kind)
        return chosen, candidates

    monkeypatch.setattr(BrakingFallback, "plan", recorded)
    plain = {"evade_within": None}   # the reference's swerve, not its evasive hold (``ReferenceGenerator``)
    result, log = run_with_outage(scenario, unicycle_bilinear, 0.05, plain)
    assert result.collision_steps == 0, f"min clearance {result.min_clearance:.3f} m"
    assert Fallback.SHIFT in kinds and all(Status(s).failed for s, _, _ in log[START:START + LENGTH])
    withheld["on"], kinds[:] = True, []
    without, _ = run_with_outage(scenario, unicycle_bilinear, 0.05, plain)
    assert without.collision_steps > 0 and Fallback.SHIFT not in kinds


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
    assert second.fallback in (Fallback.BRAKE, Fallback.SHIFT, Fallback.STOP) and second.failed
    assert np.all(np.isfinite(second.plan))  # the manoeuvre's predicted positions


@pytest.mark.parametrize("ahead, region", [(None, 0.0), (0.7, 0.0), (0.7, 0.7), (0.02, 0.0)])
def test_the_fallback_checks_the_forecast_obstacles_grown_by_their_regions(
        unicycle_bilinear, caplog, ahead, region):
    """The braking check sees the obstacles where the MPC's constraints do: a forecast's
    positions (here a circle forecast to sit ``ahead`` metres before the robot, while its
    measured/built place is far off) grown by the region radii R_jk. Whether the fallback
    reports its manoeuvre as keeping the tightened constraints agrees with the exact clearance
    of the applied manoeuvre's positions, ||p_k - c_k|| - r - R_jk - Delta_k >= 0."""
    import logging
    from kcpmpc.control.mpc import MPC
    from kcpmpc.world.obstacles import Circle
    from kcpmpc.world.systems import Unicycle
    system, r, delta = Unicycle(), 0.2, 0.05
    mpc = MPC(unicycle_bilinear, system, [Circle([3.0, 3.0], r)], None, 0.0, delta,
              MPCSettings(solver="daqp", standstill_iterations=0))
    x, ref = np.array([-1.0, 0.0, 0.0]), np.array([2.0, 0.0])
    for k in range(6):  # moving toward the reference: the braking starts at speed
        step = mpc.step(x, ref, 0.1 * k)
        assert step.status.ok
        x = system.step(x, step.u)
    N = mpc.N
    if ahead is None:
        forecast = {}
        centres = np.tile([3.0, 3.0], (N, 1))
    else:
        centres = np.tile(x[:2] + [ahead + r, 0.0], (N, 1))
        forecast = dict(predicted=centres[None], radii=np.full((1, N), region))
    mpc.settings.deadline_ms = 1e-9  # this step falls back
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        step = mpc.step(x, ref, 0.6, **forecast)
    assert step.status == Status.FALLBACK_DEADLINE
    message = caplog.records[-1].getMessage()
    reported_safe = "does not keep" not in message
    P = step.plan[1:]
    exact = np.linalg.norm(P - centres, axis=1) - r - region - delta
    assert reported_safe is bool(exact.min() >= 0.0), (message, exact.min())
    assert reported_safe is (ahead is None or (ahead, region) == (0.7, 0.0))


@pytest.mark.slow
@pytest.mark.parametrize("name", list_examples())
def test_every_example_survives_a_20_step_solver_outage(name, outage_solver, planned):
    from kcpmpc.pipeline.calibration import default_model, margin_for
    scenario = load_scenario(example_path(name))
    model, calibration = default_model(scenario, progress=False, confidence=0.98)
    plans: list = []
    result, log = run_with_outage(scenario, model, margin_for(calibration, 0.98), plans=plans)
    check_outage(scenario, result, log, plans)


# -- answers judged before use: no applied answer cuts into the tightened rows ------------------
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402


@pytest.fixture(scope="module")
def shaped_mpcs():
    """One MPC per back-end, the shape of the deployment MPC (N = 10, a circle and a square),
    without the standstill probes (so each step solves exactly ``qp_data``'s QP)."""
    from kcpmpc.control.mpc import MPC
    from kcpmpc.control.qp import qp_solver_names
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model
    from kcpmpc.world.obstacles import Circle, Polygon, Workspace
    from kcpmpc.world.systems import Unicycle
    system = Unicycle()
    model = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 40, 40, seed=3))
    obstacles = [Circle([0.0, 0.0], 0.3), Polygon([[0.8, -0.4], [1.2, -0.4], [1.2, 0.0], [0.8, 0.0]])]
    return system, {name: MPC(model, system, obstacles, Workspace([-2, -2], [2, 2]), 0.0, 0.05,
                              MPCSettings(solver=name, standstill_iterations=0))
                    for name in qp_solver_names() if name in ("daqp", "osqp", "piqp")}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(start=st.tuples(st.floats(-1.8, 1.8), st.floats(-1.8, 1.8), st.floats(-3.1, 3.1)),
       goal=st.tuples(st.floats(-1.8, 1.8), st.floats(-1.8, 1.8)),
       warm=st.integers(0, 3))
def test_no_applied_answer_violates_the_tightened_safety_rows(shaped_mpcs, start, goal, warm):
    """Random QPs of the MPC's shape (random states, references, previous plans): on every
    back-end an applied answer keeps the tightened safety rows (the QP's rows before the
    back-end's own tightening) to 1e-6, checked on ``qp_data`` independently of the MPC's
    check; a failed step applies no answer."""
    system, mpcs = shaped_mpcs
    for name, mpc in mpcs.items():
        mpc.reset()
        x, ref = np.array(start), np.array(goal)
        for k in range(warm + 1):  # a few steps: the QP linearised along a previous plan
            qp = mpc.qp_data(x, ref, 0.1 * k)
            step = mpc.step(x, ref, 0.1 * k)
            if not step.failed:
                w = mpc.solution
                rows = mpc.safety_rows
                tol = float(getattr(mpc.backend, "tolerance", 0.0))
                Aw = qp.A @ w
                assert np.min(Aw[rows] - (qp.l[rows] - tol)) >= -1e-6, name
            x = system.step(x, step.u)


# -- a deadline per control step ----------------------------------------------------------------
@pytest.mark.parametrize("solver", ["daqp", "osqp", "piqp"])
def test_a_spent_deadline_brakes_and_is_counted_and_a_generous_one_changes_nothing(
        unicycle_bilinear, solver):
    scenario = load_scenario(example_path("single_obstacle"))
    tight = run_scenario(scenario, unicycle_bilinear, "rg", delta=0.05, seed=0, max_steps=20,
                         settings=MPCSettings(solver=solver, deadline_ms=1e-9))
    assert tight.deadline_misses == tight.steps == 20 and tight.solver_failures == 20
    assert tight.to_dict()["deadline_misses"] == 20
    # the budget counts from the control step's start: the reference generator spent it
    assert tight.to_dict()["deadline_causes"] == {"reference": 20}
    assert np.allclose(tight.trajectory[-1], tight.trajectory[0])  # it never moved off
    free = run_scenario(scenario, unicycle_bilinear, "rg", delta=0.05, seed=0,
                        settings=MPCSettings(solver=solver, deadline_ms=1e4))
    plain = run_scenario(scenario, unicycle_bilinear, "rg", delta=0.05, seed=0,
                         settings=MPCSettings(solver=solver))
    assert free.deadline_misses == 0 and free.reached_all
    np.testing.assert_allclose(free.trajectory, plain.trajectory, atol=1e-9)


def test_the_nlp_deadline_is_ipopts_wall_time_and_its_limit_brakes(unicycle_bilinear, caplog):
    """The NLP's deadline_ms is IPOPT's max_wall_time: a 1.5 ms budget (a cold IPOPT solve takes more)
    stops every solve, mapped to fallback_deadline, counted, braking from rest (the robot stays);
    a generous one changes nothing. (The standstill probe off: its solves, each with IPOPT's
    whole limit, would spend the budget before the step's own solve.)"""
    import logging
    scenario = load_scenario(example_path("single_obstacle"))
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        tight = run_scenario(scenario, unicycle_bilinear, "nlp", delta=0.05, seed=0, max_steps=8,
                             settings=MPCSettings(deadline_ms=1.5, standstill_iterations=0))
    assert tight.deadline_misses == tight.steps == 8
    assert any("Maximum_WallTime_Exceeded" in r.getMessage() for r in caplog.records)
    assert np.allclose(tight.trajectory[-1], tight.trajectory[0])
    free = run_scenario(scenario, unicycle_bilinear, "nlp", delta=0.05, seed=0, max_steps=8,
                        settings=MPCSettings(deadline_ms=1e4))
    plain = run_scenario(scenario, unicycle_bilinear, "nlp", delta=0.05, seed=0, max_steps=8)
    assert free.deadline_misses == 0
    np.testing.assert_allclose(free.trajectory, plain.trajectory, atol=1e-9)


def test_osqp_time_limit_is_its_own_max_iter_status():
    from kcpmpc.control.qp import OSQPBackend
    import scipy.sparse as sp
    n = 40
    rng = np.random.default_rng(0)
    M = rng.normal(size=(n, n))
    P = sp.csc_matrix(np.triu(M @ M.T + np.eye(n)))
    A = sp.csc_matrix(rng.normal(size=(2 * n, n)))
    backend = OSQPBackend(eps_abs=1e-12, eps_rel=1e-12)
    backend.setup(P, rng.normal(size=n), A, -np.ones(2 * n), np.ones(2 * n))
    backend.limit(10**6, 1e-7)
    assert backend.solve().status == Status.FALLBACK_MAX_ITER


def test_piqp_cap_is_the_iteration_cap_given():
    """PIQP has no time limit: ``limit`` sets its ``max_iter`` to the MPC's iteration cap (the
    time model is ``SolveCost``'s). A solve capped below the iterations it needs stops there as
    ``fallback_max_iter``; the next ``limit`` lifts the cap and the same problem is solved."""
    from kcpmpc.control.qp import PIQPBackend
    import scipy.sparse as sp
    n = 40
    rng = np.random.default_rng(0)
    M = rng.normal(size=(n, n))
    P = sp.csc_matrix(np.triu(M @ M.T + np.eye(n)))
    A = sp.csc_matrix(rng.normal(size=(2 * n, n)))
    backend = PIQPBackend()
    backend.setup(P, rng.normal(size=n), A, -np.ones(2 * n), np.ones(2 * n))
    first = backend.solve()
    assert first.status == Status.SOLVED and first.iterations > 4
    backend.limit(3, 1e-9)     # the seconds do not refuse the solve: the cap is the iterations
    capped = backend.solve()
    assert (capped.status, capped.iterations) == (Status.FALLBACK_MAX_ITER, 3)
    backend.limit(10**6, 1e-9)
    again = backend.solve()
    assert (again.status, again.iterations) == (Status.SOLVED, first.iterations)
    np.testing.assert_allclose(again.x, first.x, atol=1e-9)


@pytest.mark.parametrize("solver", ["daqp", "osqp", "piqp"])
def test_no_applied_answer_violates_the_tightened_rows_in_captured_closed_loops(
        unicycle_bilinear, solver):
    """QPs captured from closed loops on shipped examples (moving circles and polygons, a robot
    radius, a head-on mover): before each step its QP is taken (``qp_data``, the standstill
    probe off so that it is the QP the step solves); every applied answer keeps that QP's
    safety rows, before the back-end's own tightening, to 1e-6."""
    captured = []
    for name in ("dynamic_sequence", "fast_head_on", "robot_radius"):
        scenario = load_scenario(example_path(name))
        made = make_controller("rg", scenario, unicycle_bilinear, 0.05,
                               MPCSettings(solver=solver, standstill_iterations=0))
        mpc, step = made.mpc, made.mpc.step
        tol = float(getattr(mpc.backend, "tolerance", 0.0))

        def capture(x, waypoint, t, obstacles=None, mpc=mpc, step=step, tol=tol, **forecast):
            qp = mpc.qp_data(x, waypoint, t, obstacles,
                         **{k: v for k, v in forecast.items() if k != "started"})
            s = step(x, waypoint, t, obstacles=obstacles, **forecast)
            if not s.failed:
                rows = mpc.safety_rows
                captured.append(float(np.min((qp.A @ mpc.solution)[rows] - (qp.l[rows] - tol))))
            return s

        mpc.step = capture
        run_scenario(scenario, unicycle_bilinear, "rg", delta=0.05, seed=0, max_steps=40,
                     controller_objects=made)
    assert len(captured) >= 100  # most steps solved and applied
    assert min(captured) >= -1e-6, min(captured)


def test_a_deadline_miss_names_its_cause(unicycle_bilinear):
    """``started`` long ago: the budget was spent before the MPC step (its reference); from the
    MPC step's own entry a budget too small for anything: spent before the solve."""
    import time

    scenario = load_scenario(example_path("single_obstacle"))
    made = make_controller("rg", scenario, unicycle_bilinear, 0.05,
                           MPCSettings(solver="daqp", deadline_ms=1.0))
    x, target = np.asarray(scenario.start, float), np.asarray(scenario.targets[0], float)
    backend, updates = made.mpc.backend, []
    for name in ("update", "update_layout"):  # the back-end's data update: the MPC's setup
        method = getattr(backend, name)
        setattr(backend, name, lambda *a, method=method, **kw: updates.append(1) or method(*a, **kw))
    late = made.mpc.step(x, target, started=time.perf_counter() - 1.0)
    assert late.status == Status.FALLBACK_DEADLINE and late.deadline_cause == "reference"
    assert not updates and set(late.parts_ms) == {"fallback"}  # no setup past the deadline
    made.mpc.settings.deadline_ms = 1e-6  # a nanosecond: above perf_counter's resolution
    spent = made.mpc.step(x, target)
    assert spent.status == Status.FALLBACK_DEADLINE and spent.deadline_cause == "setup"
    made.mpc.settings.deadline_ms = 1e4
    solved = made.mpc.step(x, target)
    assert solved.status.ok and solved.deadline_cause is None


def test_the_standstill_probes_get_their_share_of_the_deadline(unicycle_bilinear):
    """standstill_share 0: no probe fits in the probes' part, so every step is the ordinary
    solve, as with the probes off; a generous budget's default share runs them as without one."""
    scenario = load_scenario(example_path("single_obstacle"))
    run = lambda **kw: run_scenario(scenario, unicycle_bilinear, "rg", delta=0.05, seed=0,
                                    max_steps=40, settings=MPCSettings(solver="daqp", **kw))
    no_share = run(deadline_ms=1e4, standstill_share=0.0)
    off = run(standstill_iterations=0)
    np.testing.assert_allclose(no_share.trajectory, off.trajectory, atol=1e-9)
    probing = run()
    assert not np.allclose(probing.trajectory[:len(off.trajectory)][-1], off.trajectory[-1])


class StoppedBackend(DAQPBackend):
    """DAQP whose every solve reports that its cap stopped it, with DAQP's answer (``exact``) or
    with that answer moved far outside the rows."""

    iterate = "exact"

    def solve(self):
        res = super().solve()
        x = np.array(res.x, dtype=float)
        if StoppedBackend.iterate == "outside":
            x += 10.0
        elif StoppedBackend.iterate == "slack":  # the shared slack raised: the rows still hold
            x[-(self._n_slacks + 1)] += 0.3
        return QPResult(Status.FALLBACK_MAX_ITER, res.iterations, x, res.y)


@pytest.mark.parametrize("iterate", ["exact", "outside", "slack"])
def test_a_capped_solves_iterate_is_applied_only_if_it_keeps_the_rows(unicycle_bilinear, iterate):
    """The deadline stopped the solve: an iterate that passes the answer check with no slack
    active is applied (``solved_inaccurate``, not a miss); one outside the rows, or one that
    leans on a slack, brakes with ``fallback_deadline``, cause ``solve``. Without a deadline the
    same status is an ordinary ``fallback_max_iter``."""
    register_qp_solver("stopped", StoppedBackend)
    StoppedBackend.iterate = iterate
    try:
        scenario = load_scenario(example_path("single_obstacle"))
        x, target = np.asarray(scenario.start, float), np.asarray(scenario.targets[0], float)
        made = make_controller("rg", scenario, unicycle_bilinear, 0.05,
                               MPCSettings(solver="stopped", deadline_ms=1e4, standstill_iterations=0))
        StoppedBackend._n_slacks = 1   # w = [inputs, eps_s, eps_0]: one slack after the shared one
        step = made.mpc.step(x, target)
        if iterate == "exact":
            assert step.status == Status.SOLVED_INACCURATE and step.fallback == Fallback.NONE
        else:
            assert step.status == Status.FALLBACK_DEADLINE and step.deadline_cause == "solve"
        plain = make_controller("rg", scenario, unicycle_bilinear, 0.05,
                                MPCSettings(solver="stopped", standstill_iterations=0))
        assert plain.mpc.step(x, target).status == Status.FALLBACK_MAX_ITER
    finally:
        unregister_qp_solver("stopped")


def test_a_deadline_miss_follows_the_shifted_plan_and_a_failure_brakes(unicycle_bilinear, outage_solver):
    """Driving in the open, a step that misses its deadline applies the last good plan shifted
    by one step (its next input; the plan's tail brakes to rest within the horizon, so the check
    covers its whole stopping distance, as braking's does); a failed solve at the same point
    brakes. Both candidates keep the tightened rows here."""
    from kcpmpc.control.mpc import MPC
    from kcpmpc.world.obstacles import Circle
    from kcpmpc.world.systems import Unicycle
    system = Unicycle()
    outcomes = {}
    for case in ("deadline", "failure"):
        mpc = MPC(unicycle_bilinear, system, [Circle([3.0, 3.0], 0.2)], None, 0.0, 0.05,
                  MPCSettings(solver="outage", standstill_iterations=0))
        x, ref = np.array([-1.0, 0.0, 0.0]), np.array([2.0, 0.0])
        for k in range(6):
            step = mpc.step(x, ref, 0.1 * k)
            assert step.status.ok
            x = system.step(x, step.u)
        plan = step.inputs
        if case == "deadline":
            mpc.settings.deadline_ms = 1e-9
        OUTAGE["on"] = case == "failure"
        try:
            outcomes[case] = mpc.step(x, ref, 0.6)
        finally:
            OUTAGE["on"] = False
        missed = outcomes[case]
        assert missed.failed and np.all(np.isfinite(missed.plan))
        np.testing.assert_allclose(missed.inputs[-1], system.stop_input(x), atol=1e-9)  # at rest by the end
        if case == "deadline":
            assert missed.status == Status.FALLBACK_DEADLINE and missed.fallback == Fallback.SHIFT
            np.testing.assert_allclose(missed.u, plan[1], atol=1e-12)  # the plan's next input
        else:
            assert missed.status == Status.FALLBACK_INFEASIBLE and missed.fallback == Fallback.BRAKE


class _NumpyUnicycle:
    """A unicycle whose dynamics convert to float arrays: numpy steps it, CasADi cannot."""

    @staticmethod
    def make():
        from kcpmpc.world.systems import Unicycle

        class NumpyUnicycle(Unicycle):
            def dynamics(self, x, u, m):
                px, py, th = x
                v, w = (np.asarray(c, dtype=float) for c in u)
                return [px + self.dt * v * m.cos(th), py + self.dt * v * m.sin(th), th + self.dt * w]
        return NumpyUnicycle()


@pytest.mark.parametrize("name", ["unicycle", "bicycle", "numpy_unicycle"])
def test_every_candidates_positions_are_the_systems_own_steps_of_its_inputs(name):
    """The candidates are rolled out in one batch (a unicycle: one CasADi evaluation; a car: step
    by step at each predicted speed; dynamics CasADi cannot build: batched numpy steps); the oracle is
    ``System.step`` applied to each candidate's own inputs, one step at a time."""
    from kcpmpc.control.fallback import BrakingFallback, system_rollout
    from kcpmpc.world.systems import make_system
    system = _NumpyUnicycle.make() if name == "numpy_unicycle" else make_system(name)
    rng = np.random.default_rng(3)
    fb = BrakingFallback(system, 10, 1.0, system_rollout(system, None))
    free = lambda P, lead, headings: np.full(P.shape[:-1], 1.0)  # noqa: E731  # nothing near
    for _ in range(5):
        x = rng.uniform(system.sample_lower, system.sample_upper)
        u_prev = rng.uniform(system.u_lower, system.u_upper)
        previous = rng.uniform(system.u_lower, system.u_upper, size=(10, system.n_u))
        _, plans = fb.plan(x, u_prev, np.zeros(10), free, np.arange(1, 11) * system.dt, previous)
        assert {p.kind for p in plans} <= {Fallback.BRAKE, Fallback.SHIFT, Fallback.STOP} and plans
        for p in plans:
            states = [x]
            for u in p.inputs:
                states.append(system.step(states[-1], u))
            np.testing.assert_allclose(p.positions, np.array(states)[:, :2], rtol=0, atol=1e-12)


class _TickClock:
    """A clock that advances 1 ms at every reading (``time.perf_counter`` and, for the solves'
    cost, ``time.process_time`` in kcpmpc.control.mpc)."""

    def __init__(self):
        self.now = 0.0

    def perf_counter(self):
        self.now += 1e-3
        return self.now

    process_time = perf_counter


def test_the_solves_cap_keeps_back_room_for_the_read_out_that_follows_it(unicycle_bilinear, monkeypatch):
    """On a clock where every reading costs 1 ms, what follows a solve (answer check and
    read-out) takes time, so from the second step on the cap given to the back-end (its
    ``limit`` seconds) is less than what is left of the budget when the solve starts, by at most
    D / 4; before any solve or fallback has run there is nothing to keep back."""
    import kcpmpc.control.mpc as mpc_module

    clock = _TickClock()
    scenario = load_scenario(example_path("single_obstacle"))
    made = make_controller("rg", scenario, unicycle_bilinear, 0.05,
                           MPCSettings(solver="daqp", deadline_ms=1e4, standstill_iterations=0))
    backend, kept = made.mpc.backend, []
    limit = backend.limit

    def recording(iterations, seconds, started):
        kept.append(1e3 * (started + 10.0 - clock.now - seconds))   # ms left at the cap, less the cap
        limit(iterations, seconds)

    x, target = np.asarray(scenario.start, float), np.asarray(scenario.targets[0], float)
    monkeypatch.setattr(mpc_module, "time", clock)
    for _ in range(3):
        started = clock.perf_counter()
        backend.limit = lambda i, s, started=started: recording(i, s, started)
        step = made.mpc.step(x, target, started=started)
        assert step.status.ok
    assert kept[0] == pytest.approx(0.0, abs=1e-6)
    assert 0.0 < kept[1] < kept[2] <= 0.25 * 1e4


def test_a_step_that_solved_more_than_once_reports_its_whole_time(unicycle_bilinear, monkeypatch):
    """``MPCStep.total_ms`` is the whole ``MPC.step``, also when the answer returned is not the
    last solve: a standstill step whose earlier probe answer is the step (the later probe's
    rollout refused) counts the later probes too. On a clock where every reading costs 1 ms,
    total_ms is every reading from the step's first to its last."""
    import kcpmpc.control.mpc as mpc_module

    clock = _TickClock()
    scenario = load_scenario(example_path("single_obstacle"))
    made = make_controller("rg", scenario, unicycle_bilinear, 0.05,
                           MPCSettings(solver="daqp", standstill_iterations=3))
    mpc, checks = made.mpc, []

    def keeps(x, U):   # the last probe's answer refused, the one before it kept
        checks.append(U)
        return len(checks) == 2
    mpc._rollout_keeps = keeps
    x, target = np.asarray(scenario.start, float), np.asarray(scenario.targets[0], float)
    monkeypatch.setattr(mpc_module, "time", clock)
    before = clock.now
    step = mpc.step(x, target)
    assert step.status.ok and len(checks) == 2
    assert step.total_ms == pytest.approx(1e3 * (clock.now - before) - 1.0)


# -- the fallback's check against the present step's constraints, escapes, the solve's cap -------
def _shapely_clearance(P, lead, mover, delta, workspace):
    """Independent oracle: each step k's smallest clearance beyond Delta_k of the positions
    P (N, 2) (a point robot) from ``mover`` (a Circle moving with its velocity, at its time
    lead_k) and from the workspace boundary, by shapely."""
    from shapely.geometry import Point, box
    inside = box(*workspace.lower, *workspace.upper)
    out = []
    for p, t, d in zip(P, lead, delta):
        disc = Point(mover.center + t * mover.velocity).buffer(mover.radius, 1024)
        wall = inside.exterior.distance(Point(p)) * (1.0 if inside.contains(Point(p)) else -1.0)
        out.append(min(Point(p).distance(disc) if not disc.contains(Point(p)) else -disc.exterior.distance(Point(p)),
                       wall) - d)
    return min(out)


def _checked_mpc(model, recorded, monkeypatch):
    """An MPC of the unicycle (point robot) with one circle and a workspace; every
    ``BrakingFallback.plan`` call's candidates go into ``recorded``."""
    from kcpmpc.control.fallback import BrakingFallback
    from kcpmpc.control.mpc import MPC
    from kcpmpc.world.obstacles import Circle, Workspace
    from kcpmpc.world.systems import Unicycle
    plan = BrakingFallback.plan

    def recording(self, *args, **kw):
        chosen, candidates = plan(self, *args, **kw)
        recorded.append((chosen, candidates))
        return chosen, candidates

    monkeypatch.setattr(BrakingFallback, "plan", recording)
    ws = Workspace([-3.0, -3.0], [3.0, 3.0])
    mpc = MPC(model, Unicycle(), [Circle([2.5, 2.5], 0.2)], ws, 0.0, 0.05,
              MPCSettings(solver="daqp", standstill_iterations=0))
    return mpc, ws


def test_a_mover_onto_the_shifted_plan_after_its_solve_is_not_driven_into(unicycle_bilinear, monkeypatch):
    """The robot drives along its solved plan; before the next step a circle comes onto that
    plan (4 steps ahead, moving at the robot), and the step misses its deadline before any data
    is built. The shifted plan (good for the rows it was solved with) would drive into the
    circle; the fallback checks every candidate against the present step's constraints (the
    circle where it is measured now, moving with its velocity), so it does not apply it, and the
    applied manoeuvre, stepped by the system, keeps clear of the circle at every step (shapely).
    Each candidate's reported clearance equals shapely's evaluation of the same constraints."""
    from kcpmpc.world.obstacles import Circle
    recorded: list = []
    mpc, ws = _checked_mpc(unicycle_bilinear, recorded, monkeypatch)
    system, far = mpc.system, [Circle([2.5, 2.5], 0.2)]
    x, ref = np.array([-1.5, 0.0, 0.0]), np.array([2.0, 0.0])
    for k in range(6):
        step = mpc.step(x, ref, 0.1 * k, obstacles=far)
        assert step.status.ok
        x = system.step(x, step.u)
    mover = Circle(step.plan[5], 0.2, velocity=[-0.2, 0.0])   # on the plan, 4 steps from here
    lead, delta = mpc.dt * np.arange(1, mpc.N + 1), mpc.delta
    shifted = step.plan[2:]   # the shifted plan's positions, as solved
    assert _shapely_clearance(shifted, lead[:len(shifted)], mover, delta, ws) < -0.1   # it drives in
    mpc.settings.deadline_ms = 1.0   # the step began a second ago: its budget is spent before
    miss = mpc.step(x, ref, 0.6, obstacles=[mover], started=time.perf_counter() - 1.0)   # the MPC step
    assert miss.status == Status.FALLBACK_DEADLINE and miss.deadline_cause == "reference"
    chosen, candidates = recorded[-1]
    assert miss.fallback == chosen.kind != Fallback.SHIFT
    assert Fallback.SHIFT in [c.kind for c in candidates]
    for c in candidates:   # the check is the constraints' independent evaluation
        assert c.clearance == pytest.approx(_shapely_clearance(c.positions[1:], lead, mover, delta, ws), abs=1e-5)
    X = [x]
    for u in miss.inputs:   # the applied manoeuvre by the system's own steps
        X.append(system.step(X[-1], u))
    assert chosen.safe and _shapely_clearance(np.array(X)[1:, :2], lead, mover, delta, ws) >= -1e-9


def test_a_standing_robot_escapes_a_mover_before_any_plan(unicycle_bilinear, monkeypatch):
    """No plan yet and no data (every step misses its deadline at once): braking and stopping
    are one candidate, the stop, and a circle comes at the standing robot at 0.8 m/s, so the
    stop fails the check; the escapes are checked too and the safest is applied. Over 25 such
    steps the robot keeps clear of the circle (shapely, true positions), where applying the
    stop (the escapes withheld) is hit; every escape's clearance is shapely's."""
    from shapely.geometry import Point
    from kcpmpc.world.obstacles import Circle

    def run(escapes: bool):
        recorded: list = []
        mpc, ws = _checked_mpc(unicycle_bilinear, recorded, monkeypatch)
        if not escapes:
            mpc._braking.escape_inputs = mpc._braking.escape_inputs[:0]
        mpc.settings.deadline_ms = 1e-9
        mover = Circle([0.6, 0.0], 0.2, velocity=[-0.8, 0.0])
        x, least = np.array([0.0, 0.0, 0.0]), np.inf
        for k in range(25):
            now = Circle(mover.center + 0.1 * k * mover.velocity, 0.2, velocity=mover.velocity)
            step = mpc.step(x, np.array([2.0, 0.0]), 0.1 * k, obstacles=[now])
            x = mpc.system.step(x, step.u)
            least = min(least, Point(x[:2]).distance(Point(now.center + 0.1 * now.velocity)) - 0.2)
            if k == 0:
                first = (step, recorded[-1], now, ws, mpc)
        return least, first

    least, (step, (chosen, candidates), now, ws, mpc) = run(True)
    assert step.fallback == Fallback.ESCAPE == chosen.kind and chosen.safe
    assert [c.kind for c in candidates][0] == Fallback.STOP and not candidates[0].safe
    lead = mpc.dt * np.arange(1, mpc.N + 1)
    for c in candidates:
        assert c.clearance == pytest.approx(_shapely_clearance(c.positions[1:], lead, now, mpc.delta, ws), abs=1e-5)
    assert least > 0.0
    assert run(False)[0] < 0.0


def test_the_solves_cap_fits_a_solve_of_any_fixed_and_per_iteration_cost():
    """``SolveCost``: solves of c0 + c1 n ms (the split between the fixed cost and the
    iterations unknown to it, n varying about its mean) teach it the averages; every cap it
    then gives for a budget ends within that budget at that cost, or it refuses; a budget of
    several usual solves gets a cap, also after a solve that was preempted; a solve refused in a
    room just short of its average time is tried again after a few refusals."""
    import copy
    from kcpmpc.control.fallback import SolveCost
    rng = np.random.default_rng(0)
    for c0, c1, n_mean in [(0.05, 0.01, 2), (0.0, 0.02, 3), (0.3, 0.001, 20), (0.01, 0.05, 1)]:
        cost = SolveCost()
        for _ in range(200):
            n = int(rng.integers(max(1, n_mean - 1), n_mean + 2))
            cost.update(c0 + c1 * n, n)
        usual = c0 + c1 * n_mean
        for budget in np.linspace(0.0, 10 * usual, 60):
            n_cap = copy.copy(cost).iterations_within(budget)
            assert n_cap is None or c0 + c1 * n_cap <= budget + 1e-12, (c0, c1, budget, n_cap)
        assert cost.iterations_within(5 * usual) is not None
        cost.update(100 * usual, n_mean)   # one solve preempted: the next ones still get caps
        assert cost.iterations_within(5 * usual) is not None
        room = 0.8 * cost.ms     # just short of the (preempted) average solve
        refused, most = 0, np.ceil(np.log(1.0 / 0.8) / -np.log(1.0 - cost.gain))
        while cost.iterations_within(room) is None:
            refused += 1
            assert refused <= most
        assert refused > 0


def test_a_run_of_refusals_does_not_shrink_the_solves_cost():
    """Steps whose room is short refuse many solves in a row. Each refusal discounts the time the
    next fit is judged by, not the average itself, and never below half of it: a room under half
    a usual solve is refused however long the run of refusals, one just over half is tried.
    Once that solve has run at its usual cost, every cap fits its budget at that cost. (With the
    average itself shrunk, 100 refusals left it a ten-thousandth of a solve's time, the solve's
    time entered it as twice that, and the caps then overran their budgets.)"""
    import copy
    from kcpmpc.control.fallback import SolveCost
    c0, c1, n_usual = 0.3, 0.05, 10
    usual = c0 + c1 * n_usual
    cost = SolveCost()
    for _ in range(200):
        cost.update(usual, n_usual)
    for _ in range(100):            # never tried in a room under half its usual time
        assert cost.iterations_within(0.45 * usual) is None
    refused = 0
    while cost.iterations_within(0.55 * usual) is None:   # refused until a solve is tried again
        refused += 1
    assert refused == 0             # the discount is already at its floor
    cost.update(usual, n_usual)     # that solve ran at its usual cost
    for budget in np.linspace(0.0, 4 * usual, 41):
        n_cap = copy.copy(cost).iterations_within(budget)
        assert n_cap is None or c0 + c1 * n_cap <= budget + 1e-12, (budget, n_cap)
    assert cost.iterations_within(2 * usual) is not None


def test_the_solves_cost_is_learnt_from_the_first_solves_not_grown_from_its_prior():
    """The prior (0.02 ms) holds only before the first solve: the first 1 / gain solves set the
    average as their plain mean, so a back-end whose solves take 0.7 ms is capped by its own
    time from the first solve on (grown from the prior by the twice-T rule, T took about 36
    solves to get there, and every cap on the way overran its budget)."""
    from kcpmpc.control.fallback import SolveCost
    cost = SolveCost()
    cost.update(0.9, 10)            # a cold first solve
    assert cost.ms == pytest.approx(0.9)
    for _ in range(9):
        cost.update(0.7, 10)
    assert cost.ms == pytest.approx(0.72)   # the mean of the ten
    assert cost.iterations_within(0.5) is None
    for _ in range(40):
        cost.update(0.7, 10)
    assert cost.ms == pytest.approx(0.7, abs=1e-3)
    cost.update(70.0, 10)           # a preempted solve, past the first ten: enters as twice T
    assert cost.ms == pytest.approx(0.77, abs=2e-3)


class WaitingBackend(DAQPBackend):
    """DAQP whose every solve also waits 4 ms without using the CPU, as a solve does while other
    processes hold the CPU."""

    def solve(self):
        time.sleep(0.004)
        return super().solve()


def test_a_solve_kept_from_the_cpu_is_not_judged_to_cost_that_time(unicycle_bilinear):
    """``SolveCost`` learns a solve's CPU time, not its wall time: a back-end whose solves wait
    4 ms off the CPU (longer than the 2 ms deadline) keeps getting its solves, capped by their
    own cost, instead of being refused at every step once the wait has entered the average (the
    wall clock's model: every step's room under half a usual solve, cause ``setup``)."""
    from kcpmpc.control.mpc import MPC
    from kcpmpc.world.obstacles import Circle
    from kcpmpc.world.systems import Unicycle
    register_qp_solver("waiting", WaitingBackend)
    try:
        system = Unicycle()
        mpc = MPC(unicycle_bilinear, system, [Circle([3.0, 3.0], 0.2)], None, 0.0, 0.05,
                  MPCSettings(solver="waiting", standstill_iterations=0, deadline_ms=2.0))
        x, ref = np.array([-1.0, 0.0, 0.0]), np.array([2.0, 0.0])
        causes = []
        for k in range(30):
            step = mpc.step(x, ref, 0.1 * k)
            causes.append(step.deadline_cause)
            x = system.step(x, step.u)
        assert "setup" not in causes[10:], causes
        assert all(c in (None, "solve", "finish") for c in causes), causes
    finally:
        unregister_qp_solver("waiting")
