"""Tests of kcpmpc.control.mpc: the half-space QP against an independent IPOPT solve of the same problem,
the QP against the exact-distance NLP, the tightening margin, the slacks, the fallbacks, the
models, the workspace, moving obstacles, settings validation and both formulations."""
import dataclasses
import logging

import casadi as ca
import numpy as np
import pytest

from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.core import Fallback
from kcpmpc.control.mpc import MPC, MPCSettings, Status
from kcpmpc.control.qp import OSQPBackend, QPResult, reference_solution
from kcpmpc.world.obstacles import Circle, Polygon, Workspace
from kcpmpc.world.systems import Unicycle

# scaling on: without it OSQP does not reach 1e-9 on the EDMD model's QP in 1e5 iterations
TIGHT_OSQP = dict(eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=100000, scaling=10)
TIGHT_IPOPT = {"tol": 1e-10, "acceptable_tol": 1e-9, "max_iter": 500}


@pytest.fixture(scope="module")
def system():
    return Unicycle()


@pytest.fixture(scope="module")
def models(system):
    data = collect_random(system, 60, 40)
    return {kind: make_model(kind, system, 11).fit_trajectories(data) for kind in ("edmd", "bilinear")}


@pytest.fixture(scope="module")
def bilinear(models):
    return models["bilinear"]


def make_mpc(model, system, obstacles=(), workspace=None, radius=0.0, delta=0.0, **settings):
    # these tests check the QP/NLP at the linearisation along the shifted previous plan (zero
    # inputs on a first step), so the probing linearisation of a standing plan is off here
    settings.setdefault("standstill_iterations", 0)
    if settings.get("constraint", "halfspace") == "halfspace":  # OSQP at a tight tolerance
        settings.setdefault("solver", "osqp")
        settings.setdefault("solver_options", dict(TIGHT_OSQP))
    else:
        settings.setdefault("ipopt", dict(TIGHT_IPOPT))
    return MPC(model, system, obstacles, workspace, radius, delta, MPCSettings(**settings))


# the "pressing" situation: heading straight at a circle, the reference behind it
CIRCLE = Circle([0.0, 0.0], 0.3)
X_PRESS = np.array([-0.45, 0.0, 0.0])  # close enough that even the EDMD plan gets there
REF_BEHIND = np.array([1.0, 0.0])


def independent_qp_solution(model, system, x, reference, obstacles, delta, settings):
    """The first step's half-space problem written anew from the module docstring, solved by IPOPT.

    First step: the previous plan is zero inputs, u_{-1} = 0 (and the proximal term's ubar = 0),
    so the linearisation of
    z+ = A z + B u + sum_i u_i H_i z along the zero-input rollout zbar_k is
    z+ = A z + (B + [H_1 zbar_k, H_2 zbar_k]) u; the half-spaces are taken at the positions of
    that rollout (exact for a linear model, where H = 0). With monomials of u of degree 2 in the
    lifted input, only the degree-1 ones (the first m columns of B and the first m H_j) have a
    derivative at u = 0.
    """
    N, m, dt = settings.horizon, model.n_u_, system.dt
    zbar = [model.lift_state(x[None])[0]]
    for _ in range(N):
        zbar.append(model.A_ @ zbar[-1])
    zbar = np.array(zbar)
    pbar = zbar[1:, :2]
    # each obstacle's half-space at step k against the rollout, the obstacle at t = (k + 1) dt
    # (static or constant-velocity obstacles: as the MPC extrapolates from t = 0)
    halves = [[ob.halfspace(pbar[k], t=(k + 1) * dt) for ob in obstacles] for k in range(N)]
    Ah = np.array([[a for a, _ in row] for row in halves]).reshape(N, len(obstacles), 2)
    ch = np.array([[c for _, c in row] for row in halves]).reshape(N, len(obstacles))

    opti = ca.Opti()
    U = opti.variable(m, N)
    eps_s, eps_0 = opti.variable(), opti.variable()
    R = np.broadcast_to(np.asarray(settings.input_weight, float), (m,))
    Rd = np.broadcast_to(np.asarray(settings.rate_weight, float), (m,))
    Rp = np.broadcast_to(np.asarray(settings.proximal_weight, float), (m,))
    h = (system.u_upper - system.u_lower) / 2   # the cost's units: each input by its half range
    L = settings.length_scale
    z, J = ca.DM(zbar[0]), 0
    u_prev = ca.DM.zeros(m)
    positions = []
    for k in range(N):
        Bk = model.B_[:, :m] + np.stack([model.H_[i] @ zbar[k] for i in range(m)], axis=1)
        z = ca.mtimes(ca.DM(model.A_), z) + ca.mtimes(ca.DM(Bk), U[:, k])
        p = z[:2]
        positions.append(p)
        w = settings.terminal_weight if k == N - 1 else settings.position_weight
        J += w * ca.sumsqr((p - reference) / L) + ca.sumsqr(np.sqrt(R) / h * U[:, k])
        J += ca.sumsqr(np.sqrt(Rd) / h * (U[:, k] - u_prev))
        J += ca.sumsqr(np.sqrt(Rp) / h * U[:, k])   # the proximal term, ubar = 0 on a first step
        u_prev = U[:, k]
        # the first step's rows: their own slack; the later ones the shared slack
        e_k = eps_0 if k == 0 else eps_s
        for j in range(len(obstacles)):
            opti.subject_to(ca.dot(ca.DM(Ah[k, j]), p) + ch[k, j] + e_k >= delta)
    J += settings.slack_quadratic * (eps_s ** 2 + eps_0 ** 2) + settings.slack_linear * (eps_s + eps_0)
    opti.minimize(J)
    opti.subject_to(opti.bounded(np.tile(system.u_lower, (N, 1)).T, U, np.tile(system.u_upper, (N, 1)).T))
    if settings.terminal:  # the plan ends at rest: the unicycle's stop input, zero
        opti.subject_to(U[:, N - 1] == 0)
    opti.subject_to(opti.bounded(0, eps_s, settings.slack_max))
    opti.subject_to(opti.bounded(0, eps_0, settings.slack_max))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-12,
                                                  "max_iter": 1000})
    sol = opti.solve()
    inputs = np.asarray(sol.value(U)).reshape(m, N).T
    plan = np.array([np.asarray(sol.value(p)).ravel() for p in positions])
    return inputs, plan, pbar, Ah, ch


def halfspace_distance(plan, Ah, ch):
    """min over steps and obstacles of a_kj' p_k + c_kj for the plan's predicted positions."""
    return float(np.min(np.einsum("kjd,kd->kj", Ah, plan) + ch))


# -- the QP is the half-space problem it claims to be --------------------------------------------
@pytest.mark.parametrize("kind", ["edmd", "bilinear"])
def test_qp_matches_ipopt_on_the_same_halfspace_problem(models, system, kind):
    model = models[kind]
    mpc = make_mpc(model, system, [CIRCLE], delta=0.05)
    step = mpc.step(X_PRESS, REF_BEHIND, 0.0)
    assert step.status == "solved"
    inputs, plan, pbar, Ah, ch = independent_qp_solution(model, system, X_PRESS, REF_BEHIND, [CIRCLE],
                                                         0.05, mpc.settings)
    # the situation really has an active half-space: the plan presses against it
    assert halfspace_distance(plan, Ah, ch) == pytest.approx(0.05, abs=1e-6)
    np.testing.assert_allclose(step.inputs, inputs, atol=1e-4)
    np.testing.assert_allclose(step.u, inputs[0], atol=1e-4)
    np.testing.assert_allclose(step.plan[1:], plan, atol=1e-4)
    np.testing.assert_allclose(step.plan[0], X_PRESS[:2])


def test_scaled_cost_with_per_input_weights_matches_ipopt(bilinear):
    """The cost is on normalised quantities: positions over ``length_scale``, each input over its
    half range (asymmetric bounds here), per-input R, Rd and Rp; the independent solve writes it out."""
    system = Unicycle(u_lower=[-0.5, -3.0], u_upper=[1.0, 1.0])
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05, length_scale=2.0,
                   input_weight=[0.2, 0.01], rate_weight=[0.1, 2.0], proximal_weight=[3.0, 0.5])
    step = mpc.step(X_PRESS, REF_BEHIND, 0.0)
    inputs, plan, *_ = independent_qp_solution(bilinear, system, X_PRESS, REF_BEHIND, [CIRCLE],
                                               0.05, mpc.settings)
    np.testing.assert_allclose(step.inputs, inputs, atol=1e-4)
    np.testing.assert_allclose(step.plan[1:], plan, atol=1e-4)


def test_per_input_weights_must_match_the_inputs(bilinear, system):
    with pytest.raises(ValueError, match="rate_weight: needs one number or one per input"):
        make_mpc(bilinear, system, [CIRCLE], rate_weight=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="proximal_weight: needs one number or one per input"):
        make_mpc(bilinear, system, [CIRCLE], proximal_weight=[0.1, 0.2, 0.3])


def test_qp_data_solved_by_ipopt_gives_osqps_solution(bilinear, system):
    """The numbers the MPC hands its back-end (``qp_data``: P, q, A, l, u), solved again by IPOPT."""
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05)
    mpc.step(X_PRESS, REF_BEHIND, 0.0)
    x1 = X_PRESS + [0.02, 0.0, 0.0]  # a warm-started, shifted step
    P, q, A, l, u = mpc.qp_data(x1, REF_BEHIND, 0.1)
    step = mpc.step(x1, REF_BEHIND, 0.1)
    w_ipopt = ipopt_qp(P, q, A, l, u)
    np.testing.assert_allclose(step.inputs.ravel(), w_ipopt[:mpc.m * mpc.N], atol=1e-4)


def ipopt_qp(P, q, A, l, u):
    w = reference_solution(P, q, A, l, u)
    assert w is not None
    return w


def test_qp_and_nlp_agree_in_free_space(bilinear, system):
    far = [Circle([3.0, 3.0], 0.3)]
    x, ref = np.array([0.0, 0.0, 0.3]), np.array([0.6, 0.4])
    qp = make_mpc(bilinear, system, far, delta=0.05)
    nlp = make_mpc(bilinear, system, far, delta=0.05, constraint="nonlinear")
    for k in range(3):
        sq, sn = qp.step(x, ref, 0.1 * k), nlp.step(x, ref, 0.1 * k)
        assert sq.status == sn.status == "solved"
        np.testing.assert_allclose(sq.u, sn.u, atol=1e-3)
        np.testing.assert_allclose(sq.plan, sn.plan, atol=1e-3)
        x = system.step(x, sq.u)


def test_qp_and_nlp_both_respect_the_obstacle_when_pressing(bilinear, system):
    """Where the exact constraint is active the NLP may get closer than the conservative
    half-space, but both keep the exact distance >= Delta (the half-space is a lower bound)."""
    for constraint in ("halfspace", "nonlinear"):
        mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05, constraint=constraint)
        step = mpc.step(X_PRESS, REF_BEHIND, 0.0)
        assert step.status == "solved"
        assert CIRCLE.signed_distance(step.plan[1:]).min() >= 0.05 - 1e-4
        assert step.slack_shared < 1e-4 and step.slacks.max() < 1e-4


# -- the tightening margin ------------------------------------------------------------------------
def test_larger_delta_increases_clearance_by_delta(bilinear, system):
    dist_h, dist_exact = {}, {}
    for delta in (0.0, 0.1):
        mpc = make_mpc(bilinear, system, [CIRCLE], delta=delta)
        step = mpc.step(X_PRESS, REF_BEHIND, 0.0)
        assert step.status == "solved" and not step.slack_active
        _, _, _, Ah, ch = independent_qp_solution(bilinear, system, X_PRESS, REF_BEHIND, [CIRCLE],
                                                  delta, mpc.settings)
        dist_h[delta] = halfspace_distance(step.plan[1:], Ah, ch)
        dist_exact[delta] = float(CIRCLE.signed_distance(step.plan[1:]).min())
    assert dist_h[0.0] == pytest.approx(0.0, abs=1e-4)  # pressed against the constraint
    assert dist_h[0.1] - dist_h[0.0] == pytest.approx(0.1, abs=1e-3)
    assert dist_exact[0.1] - dist_exact[0.0] >= 0.1 - 1e-3


def test_set_delta_per_step_and_validation(bilinear, system):
    mpc = make_mpc(bilinear, system, [CIRCLE])
    mpc.set_delta(np.linspace(0.0, 0.1, mpc.N))
    step = mpc.step(X_PRESS, REF_BEHIND, 0.0)
    assert step.status == "solved"
    for bad in (-0.1, np.nan, np.zeros(mpc.N + 1)):
        with pytest.raises(ValueError, match="delta"):
            mpc.set_delta(bad)


# -- slacks --------------------------------------------------------------------------------------
def test_slacks_zero_when_feasible(bilinear, system):
    free = make_mpc(bilinear, system, [Circle([3.0, 3.0], 0.3)], delta=0.1)
    press = make_mpc(bilinear, system, [CIRCLE], delta=0.1)
    for mpc, x in ((free, np.array([0.0, 0.0, 0.0])), (press, X_PRESS)):
        step = mpc.step(x, REF_BEHIND, 0.0)
        assert step.status == "solved"
        assert step.slack_shared < 1e-4 and step.slacks.max() < 1e-4
        assert not step.slack_active


@pytest.mark.parametrize("constraint", ["halfspace", "nonlinear"])
def test_slacks_positive_when_tightened_set_unreachable(bilinear, system, constraint):
    # 0.02 from the circle, heading along its tangent: one step (at most 0.1 m, no turn yet)
    # cannot reach distance 0.1, so the first constraint must be softened
    x = np.array([-0.32, 0.0, np.pi / 2])
    # default solver settings (OSQP at 1e-9 does not converge once the slack is active)
    mpc = MPC(bilinear, system, [CIRCLE], None, 0.0, 0.1,
              MPCSettings(constraint=constraint, solver="osqp"))
    step = mpc.step(x, REF_BEHIND, 0.0)
    assert step.status == Status.SOLVED_RELAXED and step.status.ok  # solved, a constraint relaxed
    assert step.u.shape == (2,) and np.all(np.isfinite(step.u))
    assert step.slack_active
    # the softening needed at step 1 is at least Delta minus the best reachable distance
    # (the first step's own slack: the shared one relaxes steps 2..N)
    assert step.slacks[0] >= 0.1 - CIRCLE.signed_distance(step.plan[1]) - 1e-3
    assert step.slacks[0] > 0.05
    assert max(step.slack_shared, step.slacks.max()) <= mpc.settings.slack_max + 1e-6


def test_a_standstill_step_that_needs_the_slack_is_the_ordinary_step(bilinear, system):
    # the case above from a standstill (a first step): the probe's half-spaces, taken along a
    # plan driving into the circle, let its QP drive on at full speed with the slack; that result
    # is not applied: the step is the one linearised along the standing plan, as with the probe
    # off (to the active-set solver's precision on this degenerate, slack-bound problem)
    x = np.array([-0.32, 0.0, np.pi / 2])
    probe, plain = (MPC(bilinear, system, [CIRCLE], None, 0.0, 0.1,
                        MPCSettings(standstill_iterations=n)) for n in (3, 0))
    step, oracle = probe.step(x, REF_BEHIND, 0.0), plain.step(x, REF_BEHIND, 0.0)
    assert step.slack_active and oracle.slack_active and not step.failed
    assert abs(step.u[0]) < 0.01
    np.testing.assert_allclose(step.u, oracle.u, atol=1e-2)
    np.testing.assert_allclose(step.plan, oracle.plan, atol=1e-2)


def test_a_standstill_step_whose_probes_are_all_rejected_starts_from_the_state_before_them(bilinear, system):
    # every probe answer rejected (its rollout said to leave the constraints): the ordinary step
    # that follows starts from the solve state before the probes, the NLP's bound multipliers
    # too (its warm start: v at its bound, whose multiplier depends on the plan), so it is the
    # step the MPC takes with the probes off
    x, ref = np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.5])
    settings = MPCSettings(constraint="nonlinear", horizon=5, standstill_iterations=2)
    probed, plain = (MPC(bilinear, system, [Circle([0.6, 0.6], 0.2)], None, 0.0, 0.05, settings)
                     for _ in range(2))
    for mpc in (probed, plain):
        mpc.step(x, ref, 0.0)
    plain.settings = dataclasses.replace(settings, standstill_iterations=0)
    probed._stands_still = lambda x: True
    probed._rollout_keeps = lambda x, U: False
    x1 = np.array([0.02, 0.0, 0.1])
    step, oracle = probed.step(x1, ref, 0.1), plain.step(x1, ref, 0.1)
    assert not step.failed
    np.testing.assert_array_equal(step.inputs, oracle.inputs)
    np.testing.assert_array_equal(probed.solution, plain.solution)


@pytest.mark.parametrize("constraint", ["halfspace", "nonlinear"])
@pytest.mark.parametrize("start", [[-0.32, 0.0, 0.0], [-0.25, 0.0, 0.0], [0.0, 0.0, 1.0]])
def test_start_inside_tightened_set_or_obstacle_gives_an_input(bilinear, system, constraint, start):
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.1, constraint=constraint)
    x = np.array(start)
    for k in range(3):
        step = mpc.step(x, REF_BEHIND, 0.1 * k)
        # the slacks keep it feasible; a step that needed them says so
        assert step.status == (Status.SOLVED_RELAXED if step.slack_active else Status.SOLVED)
        assert not step.failed
        assert np.all(np.isfinite(step.u))
        assert np.all(step.u >= system.u_lower - 1e-9) and np.all(step.u <= system.u_upper + 1e-9)
        x = system.step(x, step.u)


# -- stop and fallback ---------------------------------------------------------------------------
@pytest.mark.parametrize("constraint", ["halfspace", "nonlinear"])
def test_infinite_delta_stops(bilinear, system, constraint):
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=np.inf, constraint=constraint)
    x = np.array([-1.0, 0.0, 0.0])
    step = mpc.step(x, REF_BEHIND, 0.0)
    assert step.status == Status.STOP_INFINITE_MARGIN and not step.failed
    np.testing.assert_array_equal(step.u, system.stop_input(x))
    assert mpc.failures == 0


def test_fallback_without_previous_plan_is_the_stop_input(bilinear, system, caplog):
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05,
                   solver_options=dict(max_iter=1, check_termination=1, warm_starting=False))
    x = np.array([-1.0, 0.0, 0.0])
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        step = mpc.step(x, REF_BEHIND, 0.0)
    assert step.failed and step.status == Status.FALLBACK_MAX_ITER
    np.testing.assert_array_equal(step.u, system.stop_input(x))
    assert mpc.failures == 1 and step.fallback == Fallback.STOP and step.iterations == 1
    assert sum("stop fallback" in r.getMessage() for r in caplog.records) == 1


class FailingAfter(OSQPBackend):
    """OSQP whose solves from the ``ok + 1``-th on report an infeasible problem."""

    def __init__(self, ok=1, **options):
        super().__init__(**options)
        self.ok, self.calls = ok, 0

    def solve(self):
        self.calls += 1
        res = super().solve()
        if self.calls <= self.ok:
            return res
        return QPResult(Status.FALLBACK_INFEASIBLE, 7, np.full_like(res.x, np.nan), res.y)


class Raising(OSQPBackend):
    def solve(self):
        raise RuntimeError("the solver crashed")


def test_fallback_brakes_from_the_last_applied_input_within_its_rate(bilinear, system, caplog):
    """Failed steps never repeat the stale plan: each moves every input toward the stop input
    by at most the braking rate, (u_upper - u_lower) dt / brake_time, and says so."""
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05, solver=FailingAfter)
    x = np.array([-1.0, 0.0, 0.0])
    first = mpc.step(x, REF_BEHIND, 0.0)
    assert first.status == Status.SOLVED and first.u[0] > 0.5
    rate = (system.u_upper - system.u_lower) * system.dt / mpc.settings.brake_time
    stop = system.stop_input(x)
    x, u = system.step(x, first.u), first.u
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        for k in range(1, 6):
            step = mpc.step(x, REF_BEHIND, 0.1 * k)
            assert step.status == Status.FALLBACK_INFEASIBLE
            # braking until the stop input is within one step's rate, then the stop
            assert step.fallback == (Fallback.STOP if np.all(np.abs(u - stop) <= rate) else Fallback.BRAKE)
            assert step.iterations == 7  # the failed solve's own count
            assert np.all(np.abs(step.u - u) <= rate + 1e-12)
            assert np.all(np.abs(step.u - stop) <= np.abs(u - stop) + 1e-12)
            x, u = system.step(x, step.u), step.u
    np.testing.assert_allclose(u, stop)  # stopped after brake_time
    assert mpc.failures == 5 and mpc.backend.calls == 6
    assert sum("fallback" in r.getMessage() for r in caplog.records) == 5


def test_a_raising_backend_object_falls_back(bilinear, system, caplog):
    """A back-end given as an object (each MPC gets a copy) that raises: a logged fallback."""
    mpc = MPC(bilinear, system, [CIRCLE], None, 0.0, 0.05, MPCSettings(solver=Raising()))
    x = np.array([-1.0, 0.0, 0.0])
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        step = mpc.step(x, REF_BEHIND, 0.0)
    assert step.status == Status.FALLBACK_NUMERICAL and step.failed
    np.testing.assert_array_equal(step.u, system.stop_input(x))
    assert any("the solver crashed" in r.getMessage() for r in caplog.records)


def test_nlp_fallback_counts_and_never_raises(bilinear, system, caplog):
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05, constraint="nonlinear",
                   ipopt={"max_iter": 1, "acceptable_iter": 0})
    x = np.array([-1.0, 0.0, 0.0])
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        step = mpc.step(x, REF_BEHIND, 0.0)
    assert step.failed
    np.testing.assert_array_equal(step.u, system.stop_input(x))
    assert mpc.failures == 1 and caplog.records


def test_nan_state_falls_back(bilinear, system):
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05)
    step = mpc.step(np.array([np.nan, 0.0, 0.0]), REF_BEHIND, 0.0)
    assert step.status == Status.FALLBACK_NAN_INPUT and step.failed and mpc.failures == 1
    assert np.all(np.isfinite(step.u))


# -- models ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["edmd", "bilinear"])
def test_linear_and_bilinear_models_drive_toward_the_reference(models, system, kind):
    mpc = make_mpc(models[kind], system, [Circle([3.0, 3.0], 0.3)], delta=0.05,
                   solver_options={})  # the default OSQP settings
    x, ref = np.array([0.0, 0.0, 0.0]), np.array([0.8, 0.0])
    for k in range(30):
        step = mpc.step(x, ref, 0.1 * k)
        assert step.status == "solved"
        x = system.step(x, step.u)
    assert np.linalg.norm(x[:2] - ref) < 0.1


def test_bilinear_plan_predicts_the_true_trajectory(bilinear, system):
    mpc = make_mpc(bilinear, system, [CIRCLE], delta=0.05)
    x, ref = np.array([-1.0, -0.2, 0.5]), REF_BEHIND
    for k in range(8):  # let the linearisation settle on the previous plan
        step = mpc.step(x, ref, 0.1 * k)
        assert step.status == "solved"
        x = system.step(x, step.u)
    step = mpc.step(x, ref, 0.8)
    true = [x]
    for u in step.inputs:
        true.append(system.step(true[-1], u))
    err = np.linalg.norm(np.array(true)[:, :2] - step.plan, axis=1)
    assert err.max() < 0.05, err  # linearised lifted rollout vs the true unicycle
    assert np.linalg.norm(step.plan[-1] - step.plan[0]) > 0.3  # a plan that actually moves


# -- workspace and moving obstacles -----------------------------------------------------------
def test_workspace_keeps_the_plan_inside(bilinear, system):
    ws = Workspace([-1.0, -1.0], [1.0, 1.0])
    radius = 0.1
    mpc = make_mpc(bilinear, system, [Circle([-0.5, 0.6], 0.2)], workspace=ws, radius=radius,
                   delta=0.05, solver="daqp")  # an active-set solver: exact on the box's rows
    x, ref = np.array([0.0, 0.0, 0.2]), np.array([2.0, 0.5])  # outside the box
    for k in range(30):
        step = mpc.step(x, ref, 0.1 * k)
        assert step.status == "solved" and not step.slack_active
        assert np.all(ws.signed_distance(step.plan[1:], radius) >= 0.05 - 1e-3)
        x = system.step(x, step.u)
    assert x[0] == pytest.approx(1.0 - radius - 0.05, abs=0.02)  # pressed against the wall


def test_moving_obstacle_halfspaces_move_with_the_measured_velocity(bilinear, system):
    delta, t = 0.05, 0.0
    ob = Circle([1.0, 0.0], 0.3, velocity=[-0.5, 0.0])
    x = np.array([0.3, 0.0, 0.0])
    mpc = make_mpc(bilinear, system, [ob], delta=delta)
    for k in range(3):
        step = mpc.step(x, x[:2], t)  # the reference is "stay here"
        assert step.status == "solved" and not step.slack_active
        for j, p in enumerate(step.plan[1:], start=1):
            centre = ob.center_at(t) + j * system.dt * ob.velocity_at(t)
            assert np.linalg.norm(p - centre) - ob.radius >= delta - 1e-4
        x, t = system.step(x, step.u), t + system.dt
    # the obstacle at its measured position alone would allow staying: the plan retreats
    assert step.plan[-1][0] < 0.3 - 0.1
    # and it retreats because of the prediction: the same start with a static obstacle stays put
    static = make_mpc(bilinear, system, [Circle([1.0, 0.0], 0.3)], delta=delta)
    s = static.step(np.array([0.3, 0.0, 0.0]), np.array([0.3, 0.0]), 0.0)
    assert np.abs(s.plan[:, 0] - 0.3).max() < 1e-3


# -- settings and formulations -------------------------------------------------------------------
@pytest.mark.parametrize("field, value", [
    ("horizon", 0), ("horizon", -3), ("horizon", 2.5), ("horizon", True),
    ("constraint", "exact"), ("formulation", "dense"),
    ("position_weight", -1.0), ("terminal_weight", np.inf), ("rate_weight", -0.1),
    ("slack_quadratic", -1.0), ("slack_linear", float("nan")), ("slack_max", -0.5),
    ("input_weight", -0.05), ("input_weight", [0.1, -1.0]), ("rate_weight", [0.1, "a"]),
    ("length_scale", 0.0), ("input_weight", []), ("proximal_weight", -1.0),
    ("proximal_weight", [[1.0]]),
])
def test_settings_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        MPCSettings(**{field: value})


def test_default_settings_solve_the_condensed_qp_on_daqp(bilinear, system):
    """The default MPC is the documented one: DAQP on the condensed QP (its back-end's form), and
    the NLP takes the sparse form."""
    from kcpmpc.control.qp import DAQPBackend

    mpc = MPC(bilinear, system, [CIRCLE], None, 0.0, 0.0, MPCSettings())
    assert isinstance(mpc.backend, DAQPBackend) and mpc.condensed and mpc.N == 10
    step = mpc.step(np.array([-0.8, 0.1, 0.1]), np.array([1.0, 0.0]))
    assert step.status == "solved" and step.plan.shape == (11, 2)
    nlp = MPC(bilinear, system, [CIRCLE], None, 0.0, 0.0, MPCSettings(constraint="nonlinear"))
    assert nlp.backend is None and not nlp.condensed


@pytest.mark.parametrize("constraint", ["halfspace", "nonlinear"])
def test_condensed_and_sparse_give_the_same_solution(bilinear, system, constraint):
    ws = Workspace([-2.0, -2.0], [2.0, 2.0])
    mpcs = [make_mpc(bilinear, system, [CIRCLE, Circle([0.4, 0.5], 0.2)], workspace=ws, delta=0.05,
                     constraint=constraint, formulation=f) for f in ("condensed", "sparse")]
    x = np.array([-0.8, 0.1, 0.1])
    for k in range(3):
        a, b = (m.step(x, REF_BEHIND, 0.1 * k) for m in mpcs)
        assert a.status == b.status == "solved"
        np.testing.assert_allclose(a.u, b.u, atol=1e-3)
        np.testing.assert_allclose(a.plan, b.plan, atol=1e-3)
        np.testing.assert_allclose(a.slacks, b.slacks, atol=1e-3)
        x = system.step(x, a.u)


def test_bad_model_or_radius_is_named(bilinear):
    from kcpmpc.world.systems import KinematicBicycle
    with pytest.raises(ValueError, match="not fitted"):
        MPC(make_model("bilinear", Unicycle(), 11), Unicycle())
    with pytest.raises(ValueError, match="bicycle"):
        MPC(bilinear, KinematicBicycle())
    with pytest.raises(ValueError, match="radius"):
        MPC(bilinear, Unicycle(), radius=-0.1)


def test_condensed_data_is_the_jacobians_of_the_rolled_out_problem(bilinear, system):
    """The condensed QP's data (built from the condensing's structure, ``_condensed_data``) against
    CasADi's Jacobians of the problem's own rolled-out cost and safety expressions, at random
    parameters (a circle, a moving polygon and the workspace: every kind of safety row)."""
    obstacles = [CIRCLE, Polygon([[0.4, 0.3], [0.8, 0.3], [0.6, 0.7]], velocity=[0.0, -0.2])]
    mpc = make_mpc(bilinear, system, obstacles, Workspace([-2, -2], [2, 2]), radius=0.1,
                   solver="daqp", solver_options={})
    pr = mpc.problem
    assert pr.condensed
    w, bounded = pr.w, np.flatnonzero(np.isfinite(pr.lbw) | np.isfinite(pr.ubw))
    g = ca.vertcat(pr.g_safe, w[bounded.tolist()])
    zero = ca.DM.zeros(pr.n_w)
    oracle = ca.Function("oracle", [pr.theta], [
        ca.substitute(ca.gradient(pr.J, w), w, zero), ca.jacobian(g, w), -ca.substitute(g, w, zero),
        ca.triu(ca.hessian(pr.J, w)[0]), ca.jacobian(pr.positions, w),
        ca.substitute(pr.positions, w, zero)])
    qp = pr.qp_data()
    rng = np.random.default_rng(3)
    for _ in range(5):
        theta = rng.normal(size=pr.n_theta)
        want = [ca.densify(v).full() for v in oracle(theta)]
        for fn in (qp.data, qp.codegen):
            got = [ca.densify(v).full() for v in fn(theta)]
            for name, a, b in zip(["q", "A", "minus_g0", "P", "G", "g"], got, want):
                scale = max(1.0, np.abs(b).max())
                assert np.abs(a - b).max() <= 1e-12 * scale, name


@pytest.mark.parametrize("kind, varies", [("edmd", False), ("bilinear", True)])
def test_the_condensed_hessian_varies_only_with_a_time_varying_model(models, system, kind, varies):
    """A linear model's condensed Hessian is constant (the back-end is given it once), a bilinear
    one's changes with the plan it is linearised along."""
    mpc = make_mpc(models[kind], system, [CIRCLE], solver="daqp", solver_options={})
    qp = mpc.problem.qp_data()
    assert qp.p_varies is varies
    rng = np.random.default_rng(0)
    P = [np.asarray(ca.densify(qp.data(rng.normal(size=mpc.problem.n_theta))[3]).full()) for _ in range(2)]
    assert bool(np.abs(P[0] - P[1]).max() > 1e-9) is varies


def test_the_proximal_term_is_a_constant_hessian_and_a_pull_to_the_linearisation_plan(models, system):
    """The proximal term w_p ||(U - Ubar) / h||^2 adds 2 w_p / h_i^2 to the inputs' diagonal of
    P (a constant: the Hessian of a linear model stays constant) and -2 w_p ubar_ik / h_i^2 to
    their q, at random parameters; nothing else of the QP changes."""
    wp = 1.5
    pair = [make_mpc(models["edmd"], system, [CIRCLE], solver="daqp", solver_options={},
                     proximal_weight=v) for v in (0.0, wp)]
    assert not pair[1].problem.qp_data().p_varies
    m, N, nx = pair[0].m, pair[0].N, system.n_x
    h2 = np.tile(((np.asarray(system.u_upper) - np.asarray(system.u_lower)) / 2) ** 2, N)
    rng = np.random.default_rng(4)
    theta = rng.normal(size=pair[0].problem.n_theta)
    (q0, A0, _, P0, _, _), (q1, A1, _, P1, _, _) = (
        [np.asarray(ca.densify(v).full()) for v in mpc.problem.qp_data().data(theta)] for mpc in pair)
    dP, dq = P1 - P0, (q1 - q0).ravel()
    np.testing.assert_allclose(np.diag(dP)[:m * N], 2 * wp / h2, rtol=1e-12)
    np.testing.assert_allclose(dP - np.diag(np.diag(dP)), 0.0, atol=1e-12)
    np.testing.assert_allclose(dq[:m * N], -2 * wp * theta[nx:nx + m * N] / h2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(dq[m * N:], 0.0, atol=1e-12)
    np.testing.assert_array_equal(A0, A1)


@pytest.mark.parametrize("kind", ["edmd", "bilinear"])
def test_daqp_is_given_the_hessian_only_when_it_varies(models, system, kind, monkeypatch):
    """A linear model's constant Hessian reaches DAQP once (setup): its updates carry H=None, so
    DAQP keeps its factorisation; a bilinear model's is updated every step. Either way every
    step's answer is the exact solution of that step's QP (``qp_data``, solved by IPOPT)."""
    import daqp
    calls = []
    update = daqp.Model.update

    class Spy(daqp.Model):
        def update(self, *args, **kwargs):
            calls.append(kwargs.get("H") is not None)
            return update(self, *args, **kwargs)

    monkeypatch.setattr(daqp, "Model", Spy)
    # without the proximal term: a relaxed damped step is solved again without it
    # (``MPC._solve_damped``), and each step here is to solve exactly qp_data's QP
    mpc = make_mpc(models[kind], system, [CIRCLE], delta=0.05, solver="daqp", solver_options={},
                   proximal_weight=0.0)
    x = X_PRESS.copy()
    for k in range(6):
        qp = mpc.qp_data(x, REF_BEHIND, t=k * system.dt)
        want = ipopt_qp(qp.P, qp.q, qp.A, qp.l, qp.u)
        step = mpc.step(x, REF_BEHIND, t=k * system.dt)
        assert step.status.ok
        np.testing.assert_allclose(mpc.solution[:2 * mpc.N], want[:2 * mpc.N], atol=1e-5)
        x = system.step(x, step.u)
    assert len(calls) == 6 and all(calls) is (kind == "bilinear") and any(calls) is (kind == "bilinear")


@pytest.mark.slow
@pytest.mark.parametrize("solver, formulation", [("osqp", "sparse"), ("daqp", "condensed")])
def test_compiled_data_function_gives_the_same_steps(bilinear, system, tmp_path, monkeypatch,
                                                     solver, formulation):
    import shutil
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path))
    obstacles = [CIRCLE, Circle([0.5, 0.6], 0.2, velocity=[0.0, -0.1])]
    opts = {} if solver == "daqp" else dict(TIGHT_OSQP)
    # a 5-step horizon: the same generated code, half of it to compile (the C build is the cost)
    vm = make_mpc(bilinear, system, obstacles, delta=0.05, solver=solver, solver_options=opts,
                  compile=False, horizon=5)
    cc = make_mpc(bilinear, system, obstacles, delta=0.05, solver=solver, solver_options=opts,
                  compile=True, horizon=5)
    assert vm.formulation == cc.formulation == formulation
    assert list(tmp_path.glob("compiled/qp_data_*.so"))
    x = X_PRESS.copy()
    for k in range(5):
        a, b = vm.step(x, REF_BEHIND, 0.1 * k), cc.step(x, REF_BEHIND, 0.1 * k)
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-9)
        x = system.step(x, a.u)


@pytest.mark.slow
def test_compiled_nlp_and_its_probes_give_the_same_steps(bilinear, system, tmp_path, monkeypatch):
    """The NLP with compile=True (its IPOPT functions and its standstill probes' undamped
    problem's, compiled and cached) steps as the virtual machine's from rest, probes included."""
    import shutil
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path))
    settings = dict(constraint="nonlinear", horizon=3, standstill_iterations=2)
    vm = make_mpc(bilinear, system, [CIRCLE], delta=0.05, compile=False, **settings)
    cc = make_mpc(bilinear, system, [CIRCLE], delta=0.05, compile=True, **settings)
    assert len(list(tmp_path.glob("compiled/mpc_nlp_*.so"))) == 2   # the problem and the probes'
    x = np.array([-1.0, 0.1, 0.0])
    for k in range(4):
        a, b = vm.step(x, REF_BEHIND, 0.1 * k), cc.step(x, REF_BEHIND, 0.1 * k)
        assert a.status == b.status
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-6)
        x = system.step(x, a.u)


@pytest.mark.parametrize("environment, compiler, attempted", [
    ({}, True, True), ({}, False, False), ({"KCPMPC_COMPILE": "0"}, True, False)])
def test_compile_by_default_where_a_compiler_exists(bilinear, system, tmp_path, monkeypatch, caplog,
                                                    environment, compiler, attempted):
    """MPCSettings(compile=None), the default: the QP's data function goes to the C compiler
    when one is found (here a stand-in that records its call and fails, so the MPC logs the
    failure and keeps the virtual machine, with the same steps); without a compiler, or with
    KCPMPC_COMPILE=0, nothing is built and the virtual machine runs."""
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("KCPMPC_COMPILE", raising=False)
    for k, v in environment.items():
        monkeypatch.setenv(k, v)
    called = tmp_path / "called"
    fake = tmp_path / "fakecc"
    fake.write_text(f"#!/bin/sh\n: > {called}\necho 'fakecc: no' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # no cc or gcc on the path
    if compiler:
        monkeypatch.setenv("CC", str(fake))
    else:
        monkeypatch.delenv("CC", raising=False)
    assert MPCSettings().compile is None
    with caplog.at_level(logging.INFO, logger="kcpmpc.control.mpc"):
        auto = make_mpc(bilinear, system, [CIRCLE], delta=0.05, solver="daqp", solver_options={})
        join_background_builds()
    assert called.exists() is attempted
    assert any("compiling qp_data" in r.getMessage() and r.levelno == logging.WARNING
               for r in caplog.records) is attempted
    vm = make_mpc(bilinear, system, [CIRCLE], delta=0.05, solver="daqp", solver_options={},
                  compile=False)
    a, b = auto.step(X_PRESS, REF_BEHIND), vm.step(X_PRESS, REF_BEHIND)
    np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-12)
    with pytest.raises(ValueError, match="compile"):
        MPCSettings(compile="yes")


def test_direct_osqp_calls_match_the_public_interface(bilinear, system):
    obstacles = [CIRCLE, Circle([0.5, 0.6], 0.2, velocity=[0.0, -0.1])]
    direct = make_mpc(bilinear, system, obstacles, delta=0.05, solver_options={})
    public = make_mpc(bilinear, system, obstacles, delta=0.05, solver_options={"direct": False})
    x = X_PRESS.copy()
    for k in range(6):
        a, b = direct.step(x, REF_BEHIND, 0.1 * k), public.step(x, REF_BEHIND, 0.1 * k)
        assert a.status == b.status == Status.SOLVED and a.iterations == b.iterations
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-12)
        x = system.step(x, a.u)


def test_equal_problems_are_built_once_and_keep_no_run_state(system, models):
    """``shared_problem``: an MPC of the same model, obstacles and settings reuses the symbolic
    problem and its QP data function; a second MPC started where the first was started gives the
    first's inputs after the first has run on; another radius, model or form is another problem."""
    bilinear = models["bilinear"]
    obstacles = [Circle([0.0, 0.0], 0.3)]
    first = make_mpc(bilinear, system, obstacles, delta=0.05)
    x0, x, inputs = np.array([-1.0, 0.1, 0.0]), np.array([-1.0, 0.1, 0.0]), []
    for _ in range(4):
        step = first.step(x, [1.0, 0.0])
        inputs.append(step.u)
        x = system.step(x, step.u)
    second = make_mpc(bilinear, system, obstacles, delta=0.05)
    assert second.problem is first.problem
    x = x0
    for u in inputs:
        step = second.step(x, [1.0, 0.0])
        np.testing.assert_allclose(step.u, u, atol=1e-12)
        x = system.step(x, step.u)
    refit = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 20, 30, seed=5))
    others = [make_mpc(bilinear, system, obstacles, radius=0.1), make_mpc(refit, system, obstacles),
              make_mpc(models["edmd"], system, obstacles), make_mpc(bilinear, system, obstacles, horizon=5),
              make_mpc(bilinear, system, obstacles, constraint="nonlinear")]
    assert len({id(m.problem) for m in others} | {id(first.problem)}) == 6


@pytest.mark.parametrize("slots, min_slots", [(16, {"circle": (4, 0), "polygon": (2, 6)}),
                                              (2, {"circle": (2, 0), "polygon": (2, 6)})])
def test_padded_slots_step_as_the_unpadded_problem_and_share_one_problem(system, models, slots,
                                                                          min_slots):
    """``min_slots``: slots beyond the obstacles hold inert ones, so the padded MPC takes the
    unpadded one's inputs (DAQP: exact) whether every obstacle has its own slot (16) or the
    nearest circles are chosen (2); tasks of other obstacle counts padded alike share one problem."""
    from kcpmpc.world.obstacles import Polygon
    from kcpmpc.world.scenario import parse_scenario
    from kcpmpc.pipeline.calibration import common_slots
    bilinear = models["bilinear"]
    obstacles = [Circle([0.0, 0.05], 0.25), Circle([0.6, 0.6], 0.2, velocity=[0.0, -0.2]),
                 Circle([1.5, -0.3], 0.2), Polygon([[0.3, -0.5], [0.7, -0.4], [0.5, -0.1]])]
    padded = dict(solver="daqp", obstacle_slots=slots, min_slots=min_slots)
    plain = make_mpc(bilinear, system, obstacles, delta=0.05, solver="daqp", obstacle_slots=slots)
    pad = make_mpc(bilinear, system, obstacles, delta=0.05, **padded)
    assert pad.problem is not plain.problem
    x = np.array([-1.0, 0.1, 0.0])
    for k in range(15):
        a, b = plain.step(x, [1.0, 0.0], t=0.1 * k), pad.step(x, [1.0, 0.0], t=0.1 * k)
        np.testing.assert_allclose(b.u, a.u, atol=1e-8)
        x = system.step(x, a.u)
    fewer = make_mpc(bilinear, system, obstacles[:1], delta=0.05, **padded)
    assert fewer.problem is pad.problem
    tasks = [parse_scenario({"name": f"t{n}", "system": {"name": "unicycle"}, "start": [-1, 0, 0],
                             "targets": [[1, 1]], "obstacles": [o.to_dict() for o in obstacles[-n:]]})
             for n in (1, 4)]
    assert common_slots(tasks) == {"circle": (3, 0), "polygon": (1, 3)}
    assert common_slots(tasks, most=2) == {"circle": (2, 0), "polygon": (1, 3)}


def join_background_builds():
    import threading
    for t in threading.enumerate():
        if t.name.startswith("kcpmpc-build"):
            t.join()


def test_the_default_does_not_wait_for_a_first_build(tmp_path, monkeypatch):
    """``MPCSettings(compile=None)``: a library not in the cache yet is built by a background
    thread while the virtual machine runs (``compiled(..., wait=False)`` returns the fallback at
    once); the next use loads the built library; one build per library at a time."""
    import shutil
    import casadi as ca
    from kcpmpc.control.compiled import compiled
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path))
    x = ca.SX.sym("x", 2)
    fn = ca.Function("test_twice", [x], [2 * x])
    loaded = []

    def load(path):
        loaded.append(path)
        return ca.external("test_twice", path)

    assert compiled("test_twice", [fn], load, "vm", wait=False) == "vm"
    assert compiled("test_twice", [fn], load, "vm", wait=False) == "vm"   # no second build
    assert len(list(tmp_path.glob("compiled/.*.building"))) == 1
    join_background_builds()
    assert not list(tmp_path.glob("compiled/.*.building")) and not loaded
    ext = compiled("test_twice", [fn], load, "vm", wait=False)
    assert len(loaded) == 1 and np.allclose(np.asarray(ext(np.array([1.0, 3.0]))).ravel(), [2.0, 6.0])


# -- DAQP's read-out and answer check on its own arrays, against independent evaluations ----------
def _moving_scene_steps(model, system, solver, steps=4):
    """A few steps of a DAQP MPC among moving snapshots (fixed slots): (state, the step's QP
    taken before it, the step, the solution it applied or None)."""
    from kcpmpc.world.plant import snapshot
    obstacles = [Circle([0.6, 0.25], 0.2, velocity=[-0.2, 0.0]),
                 Polygon([[0.9, -0.6], [1.3, -0.6], [1.1, -0.2]], velocity=[0.0, 0.15])]
    mpc = MPC(model, system, obstacles, Workspace([-2, -2], [2, 2]), 0.05, 0.05,
              MPCSettings(solver=solver, standstill_iterations=0))
    x, out = np.array([-0.5, 0.0, 0.0]), []
    for k in range(steps):
        seen = [snapshot(o, 0.1 * k) for o in obstacles]
        qp = mpc.qp_data(x, [1.5, 0.1], 0.1 * k, seen)
        step = mpc.step(x, [1.5, 0.1], 0.1 * k, obstacles=seen)
        out.append((x, qp, step, None if step.failed else mpc.solution))
        x = system.step(x, out[-1][2].u)
    return out


def test_daqp_plan_is_the_linear_models_rollout_of_the_planned_inputs(models, system):
    """The plan is read out of the solution by the condensed positions' affine map; for a
    linear lift (the linearisation exact) it must equal the model's own numpy rollout of the
    step's planned inputs from the measured state."""
    model = models["edmd"]
    for x, _, step, _ in _moving_scene_steps(model, system, "daqp"):
        assert step.status.ok
        np.testing.assert_allclose(step.plan, model.rollout(x, step.inputs)[:, :2], atol=1e-9, rtol=0)


class _PushedDAQP:
    """DAQP whose answers are moved by ``push`` along every variable (a wrong answer of a known
    size); ``answers`` keeps each one handed to the MPC."""

    push = 0.0
    answers: list = []

    def __init__(self, **options):
        from kcpmpc.control.qp import DAQPBackend
        self.inner = DAQPBackend(**options)
        for name in ("formulation", "tolerance", "uses_warm_start", "setup", "update", "limit",
                     "warm_start", "layout", "update_layout"):
            setattr(self, name, getattr(self.inner, name))

    def solve(self):
        res = self.inner.solve()
        self.answers.append(res.x + self.push)
        return QPResult(res.status, res.iterations, self.answers[-1], res.y)


@pytest.mark.parametrize("push", [1e-9, 1e-2])
def test_daqp_answer_check_on_its_arrays_agrees_with_the_qps_rows(bilinear, system, push):
    """The answer check runs on DAQP's own arrays (bounds and general rows, one evaluation);
    a pushed answer is rejected exactly when ``qp_data``'s sparse rows, evaluated here, say it
    violates them by more than 1e-6."""
    from kcpmpc.control.answer import row_violation
    _PushedDAQP.push, _PushedDAQP.answers = push, []
    steps = _moving_scene_steps(bilinear, system, _PushedDAQP)
    assert len(_PushedDAQP.answers) == len(steps)  # one solve per step
    rejected = []
    for (_, qp, step, _), w in zip(steps, _PushedDAQP.answers):
        assert step.status in (Status.SOLVED, Status.SOLVED_RELAXED, Status.FALLBACK_REJECTED)
        worst = row_violation(qp.A @ w, qp.l, qp.u).max()
        assert (step.status == Status.FALLBACK_REJECTED) == (worst > 1e-6), (step.status, worst)
        rejected.append(step.status == Status.FALLBACK_REJECTED)
    assert all(rejected) == any(rejected) == (push > 1e-6)
