"""Every QP back-end against an independent oracle, the registry, and the fallbacks of a failing
back-end plugged in through ``MPCSettings(solver=...)``."""
import logging

import numpy as np
import pytest

from kcpmpc.core import Fallback
from kcpmpc.control.mpc import MPC, MPCSettings, Status
from kcpmpc.world.obstacles import Circle, Polygon, Workspace
from kcpmpc.control.qp import (DAQPBackend, OSQPBackend, QPResult, make_qp_solver, qp_solver_names,
                       reference_solution, register_qp_solver, unregister_qp_solver)

BACKENDS = ["osqp", "daqp", "piqp"]
OBSTACLES = [Circle([0.0, 0.0], 0.3), Polygon([[0.3, 0.5], [0.8, 0.5], [0.8, 0.9], [0.3, 0.9]]),
             Circle([0.6, -0.5], 0.2, velocity=[0.0, 0.2])]
WORKSPACE = Workspace([-1.5, -1.5], [1.5, 1.5])
REF = np.array([1.0, 0.1])
STARTS = [np.array([-0.45, 0.0, 0.0]), np.array([-0.9, 0.4, -0.3]), np.array([-0.34, 0.0, 1.2])]


@pytest.fixture(scope="module")
def system(unicycle):
    return unicycle


@pytest.fixture(scope="module")
def model(unicycle_bilinear):
    return unicycle_bilinear


def make(model, system, solver, delta=0.05, **kw):
    # every step compared with qp_data: the QP along the shifted plan, so no standstill probe
    kw.setdefault("standstill_iterations", 0)
    return MPC(model, system, OBSTACLES, WORKSPACE, 0.05, delta, MPCSettings(solver=solver, **kw))


def oracle(data):
    """The same QP solved by IPOPT at 1e-12 (independent of every back-end)."""
    w = reference_solution(*data)
    assert w is not None
    return w


def _paired_steps(first, second, system, starts, steps):
    """Both MPCs stepped from each start along the first one's closed loop: yields the pairs of
    steps (the caller compares them before the loop moves on)."""
    for x0 in starts:
        first.reset(), second.reset()
        x = x0.copy()
        for k in range(steps):
            a, b = first.step(x, REF, 0.1 * k), second.step(x, REF, 0.1 * k)
            yield a, b
            x = system.step(x, a.u)


@pytest.mark.parametrize("solver", BACKENDS)
def test_first_input_equals_a_tight_reference_solution(model, system, solver):
    """Over a short closed loop from three starts (pressing on a circle, between obstacles,
    grazing with a slack), every step's first input equals the oracle's on that step's data."""
    # OSQP at 1e-9 (at its default 1e-3 the input differs by up to ~1e-2: benchmarks/timing.py)
    options = dict(eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=100000) if solver == "osqp" else {}
    mpc = make(model, system, solver, solver_options=options)
    for x0 in STARTS:
        mpc.reset()
        x = x0.copy()
        for k in range(4):
            data = mpc.qp_data(x, REF, 0.1 * k)
            step = mpc.step(x, REF, 0.1 * k)
            assert step.status == (Status.SOLVED_RELAXED if step.slack_active else Status.SOLVED), step.status
            w = oracle(data)
            np.testing.assert_allclose(step.inputs[0], w[:mpc.m], atol=1e-5)
            x = system.step(x, step.u)


@pytest.mark.parametrize("solver", BACKENDS)
def test_safety_rows_hold_to_the_backends_tolerance(model, system, solver):
    """The returned plan keeps every tightened row of its own QP (lower bound minus the
    back-end's tolerance, which the MPC added to the row first)."""
    mpc = make(model, system, solver, formulation="condensed")  # w = inputs and slacks only
    x = STARTS[0]
    data = mpc.qp_data(x, REF, 0.0)
    step = mpc.step(x, REF, 0.0)
    w = np.concatenate([step.inputs.ravel(), [step.slack_shared, step.slacks[0]]])
    rows = data.A @ w
    tol = getattr(mpc.backend, "tolerance", 0.0)
    assert np.all(rows >= data.l - tol - 1e-6)
    assert np.all(rows <= data.u + 1e-6)


def test_exact_backend_needs_no_tightening(model, system):
    """DAQP's rows are its QP's exactly (tolerance 0); OSQP's safety rows are raised by eps_abs."""
    d = make(model, system, "daqp").qp_data(STARTS[0], REF, 0.0)
    o = make(model, system, "osqp", formulation="condensed").qp_data(STARTS[0], REF, 0.0)
    finite = np.isfinite(d.l)
    np.testing.assert_array_equal(np.isfinite(o.l), finite)
    lifted = o.l[finite] - d.l[finite]
    assert np.allclose(lifted[lifted != 0], OSQPBackend().tolerance)
    assert np.count_nonzero(lifted) == 10 * (len(OBSTACLES) + 4)  # every safety row, only them
    assert DAQPBackend.tolerance == 0.0


class DAQPWithoutLayout(DAQPBackend):
    """DAQP through the generic ``update`` (a back-end without ``layout``)."""

    layout = None


def test_layout_gives_the_generic_updates_steps(model, system):
    """DAQP's arrays computed in the data function (``layout``: bounds from the bound rows,
    equalities, moving obstacles, the workspace) give the steps of its generic ``update``: the
    same inputs, plans, slacks, duals and iterations along a closed loop with the standstill
    probe on."""
    fast = MPC(model, system, OBSTACLES, WORKSPACE, 0.05, 0.05, MPCSettings(solver="daqp"))
    plain = MPC(model, system, OBSTACLES, WORKSPACE, 0.05, 0.05,
                MPCSettings(solver=DAQPWithoutLayout))
    assert callable(fast.backend.layout) and plain.backend.layout is None
    for a, b in _paired_steps(fast, plain, system, STARTS, 6):
        assert a.status == b.status and a.status.ok
        np.testing.assert_allclose(a.inputs, b.inputs, rtol=0, atol=1e-10)
        np.testing.assert_allclose(a.plan, b.plan, rtol=0, atol=1e-10)
        np.testing.assert_allclose(a.slacks, b.slacks, rtol=0, atol=1e-10)
        assert a.iterations == b.iterations
    fast_res, plain_res = fast.backend.solve(), plain.backend.solve()
    np.testing.assert_allclose(fast_res.y, plain_res.y, rtol=0, atol=1e-8)


def test_a_layout_with_a_sparse_output_is_refused_by_name(model, system):
    import casadi as ca

    class SparseLayout(DAQPBackend):
        def layout(self, P, A, l, u):
            q, Px = ca.MX.sym("q", P.size1()), ca.MX.sym("P", P)
            return ca.Function("bad", [q, ca.MX.sym("A", A), ca.MX.sym("g", A.size1()), Px],
                               [2 * Px], ["q", "A", "g", "P"], ["H_sparse"])
    with pytest.raises(ValueError, match="'H_sparse' must be dense"):
        make(model, system, SparseLayout)


def small_qp():
    """A QP with general rows, bound rows of entries -2 (pressed by q) and 0.5, an equality."""
    import scipy.sparse as sp
    rng = np.random.default_rng(5)
    n = 5
    M = rng.normal(size=(n, n))
    P = sp.csc_matrix(np.triu(M @ M.T + n * np.eye(n)))
    A = sp.csc_matrix(np.vstack([rng.normal(size=(3, n)),            # general rows
                                 np.eye(n)[[0]] * -2.0, np.eye(n)[[2]] * 0.5,  # bound rows
                                 rng.normal(size=(1, n))]))           # an equality
    l = np.array([-1.0, -np.inf, -0.5, -0.4, -1.0, 0.3])
    u = np.array([1.0, 0.8, np.inf, 0.6, 1.0, 0.3])
    q = rng.normal(size=n) + np.array([-30.0, 0.0, 0.0, 0.0, 0.0])
    return P, q, A, l, u


def assert_kkt(P, q, A, l, u, res, tol):
    """Stationarity P x + q + A'y = 0 (P symmetric) and OSQP's dual signs: y > 0 only at an upper
    bound, y < 0 only at a lower one; the row of entry -2 is active, so the check is not vacuous."""
    import scipy.sparse as sp
    assert res.status == Status.SOLVED
    rows = A @ res.x
    assert np.all(rows >= l - tol) and np.all(rows <= u + tol)
    H = (P + sp.triu(P, 1).T).toarray()
    np.testing.assert_allclose(H @ res.x + q + A.T @ res.y, 0.0, atol=100 * tol)
    assert np.all((res.y <= 100 * tol) | np.isclose(rows, u, atol=tol))
    assert np.all((res.y >= -100 * tol) | np.isclose(rows, l, atol=tol))
    assert abs(res.y[3]) > 1e-3


@pytest.mark.parametrize("solver", BACKENDS)
def test_row_duals_satisfy_the_kkt_conditions(solver):
    """Every back-end's duals (through the generic setup/update/solve) on a QP with negative and
    non-unit bound rows and an equality, against the KKT conditions of that QP."""
    P, q, A, l, u = small_qp()
    options = dict(eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=100000) if solver == "osqp" else {}
    backend = make_qp_solver(solver, options)
    backend.setup(P, np.zeros_like(q), A, l, u)
    backend.update(q=q, l=l, u=u, Px=P.data, Ax=A.data)
    assert_kkt(P, q, A, l, u, backend.solve(), 1e-7)


def test_osqp_direct_route_reaches_the_compiled_solver_and_matches_the_public_interface():
    """``OSQPBackend(direct=True)`` calls OSQP's compiled solver, the private ``_solver`` of
    osqp's Python interface (no public route in osqp 1.x): this fails when osqp renames or
    reshapes it, which would otherwise fall back silently to the slower public interface. Both
    routes give the same iterates, step after step with warm starts and matrix updates."""
    P, q, A, l, u = small_qp()
    direct, public = OSQPBackend(), OSQPBackend(direct=False)
    for backend in (direct, public):
        backend.setup(P, np.zeros_like(q), A, l, u)
    assert direct.uses_compiled_solver and not public.uses_compiled_solver
    for k in range(3):
        results = []
        for backend in (direct, public):
            backend.update(q=q * (1 + 0.1 * k), l=l, u=u, Px=P.data, Ax=A.data * (1 + 0.01 * k))
            res = backend.solve()
            backend.warm_start(res.x, res.y)
            results.append(res)
        a, b = results
        assert a.status == b.status == Status.SOLVED and a.iterations == b.iterations > 0
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.y, b.y)


def test_layout_on_negative_bound_rows_and_equalities_matches_ipopt():
    """``layout`` + ``update_layout`` on ``small_qp``: DAQP's solution equals IPOPT's
    (``reference_solution``) and its duals satisfy the KKT conditions."""
    import casadi as ca
    P, q, A, l, u = small_qp()
    backend = DAQPBackend()
    backend.setup(P, q, A, l, u)
    A_sp = ca.Sparsity(A.shape[0], A.shape[1], A.indptr.tolist(), A.indices.tolist())
    P_sp = ca.Sparsity(P.shape[0], P.shape[1], P.indptr.tolist(), P.indices.tolist())
    lay = backend.layout(P_sp, A_sp, l, u)
    # the MPC's bounds are l + minus_g0: here minus_g0 shifts every row by 0.1
    shift = np.full(len(l), 0.1)
    outs = lay(q, ca.DM(A_sp, A.data), shift, ca.DM(P_sp, P.data))
    backend.update_layout(*[np.asarray(o.full()) if o.size2() > 1 else np.asarray(o).ravel()
                            for o in outs])
    res = backend.solve()
    np.testing.assert_allclose(res.x, reference_solution(P, q, A, l + shift, u + shift), atol=1e-7)
    assert_kkt(P, q, A, l + shift, u + shift, res, 1e-7)


@pytest.mark.parametrize("solver", BACKENDS)
def test_failing_backend_falls_back_on_every_backend(model, system, solver, caplog):
    """The back-end's class wrapped so that its second solve fails: the step brakes from the
    applied input (``kcpmpc.control.fallback``) and says why."""
    base = type(make_qp_solver(solver))

    class FailsSecond(base):
        calls = 0

        def solve(self):
            type(self).calls += 1
            res = super().solve()
            if type(self).calls == 2:
                return QPResult(Status.FALLBACK_MAX_ITER, 1, res.x, res.y)
            return res

    mpc = make(model, system, FailsSecond)
    x = STARTS[1]
    first = mpc.step(x, REF, 0.0)
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        second = mpc.step(system.step(x, first.u), REF, 0.1)
    assert second.status == Status.FALLBACK_MAX_ITER and second.failed and mpc.failures == 1
    rate = (system.u_upper - system.u_lower) * system.dt / mpc.settings.brake_time
    assert second.fallback in (Fallback.BRAKE, Fallback.STOP) and second.iterations == 1
    assert np.all(np.abs(second.u - first.u) <= rate + 1e-12)  # braking from the applied input
    stop = system.stop_input(system.step(x, first.u))
    assert np.all(np.abs(second.u - stop) <= np.abs(first.u - stop) + 1e-12)
    assert "fallback_max_iter" in caplog.text


@pytest.fixture
def mine():
    """A user's back-end registered as ``mine`` for one test, and forgotten after it."""
    class Mine(OSQPBackend):
        pass

    register_qp_solver("mine", Mine)
    yield Mine
    unregister_qp_solver("mine")


def test_registry_takes_a_users_backend_by_name(mine):
    assert qp_solver_names() == ("osqp", "daqp", "piqp", "mine")
    made = make_qp_solver("mine", {"eps_abs": 1e-4})
    assert type(made) is mine and made.tolerance == 1e-4 and made.options["eps_abs"] == 1e-4
    assert MPCSettings(solver="mine").solver == "mine"
    with pytest.raises(ValueError, match="known: osqp, daqp, piqp, mine"):
        MPCSettings(solver="nope")
    with pytest.raises(ValueError, match="solver"):
        make_qp_solver(42)


def test_unregistering_forgets_a_users_backend_and_keeps_the_builtin_ones():
    register_qp_solver("gone", OSQPBackend)
    unregister_qp_solver("gone")
    assert qp_solver_names() == ("osqp", "daqp", "piqp")
    with pytest.raises(ValueError, match="unknown QP solver 'gone'"):
        make_qp_solver("gone")
    for name in ("gone", "daqp"):
        with pytest.raises(ValueError, match="not a registered QP solver of the user's; registered: none"):
            unregister_qp_solver(name)


@pytest.mark.parametrize("solver", ["daqp", "piqp"])
def test_backends_agree_with_osqp_in_closed_loop(model, system, solver):
    """Ten closed-loop steps: the same trajectory as OSQP at a tight tolerance (to 1e-4)."""
    tight = dict(eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=100000, scaling=10)
    a = make(model, system, "osqp", solver_options=tight)
    b = make(model, system, solver)
    xa = xb = STARTS[1]
    for k in range(10):
        sa, sb = a.step(xa, REF, 0.1 * k), b.step(xb, REF, 0.1 * k)
        xa, xb = system.step(xa, sa.u), system.step(xb, sb.u)
    np.testing.assert_allclose(xa, xb, atol=1e-4)


def boxed_qp(seed):
    """A random QP with box bounds (and a slack-like variable in [0, inf)) as bound rows, and 24
    general rows: half far outside the box's reach, half within it (all kept by a point x0 of the
    box), some on the slack."""
    import scipy.sparse as sp
    rng = np.random.default_rng(seed)
    n = 8
    M = rng.normal(size=(n, n))
    P = sp.csc_matrix(np.triu(M @ M.T + np.eye(n)))
    G = rng.normal(size=(24, n))
    G[:, -1] = np.where(rng.random(24) < 0.3, 1.0, 0.0)   # the slack enters some rows
    reach = np.abs(G[:, :-1]).sum(axis=1)                  # the box [-1, 1]^(n-1) moves a row this far
    far = np.arange(24) % 2 == 0
    at_x0 = G @ np.concatenate([rng.uniform(-0.8, 0.8, n - 1), [0.0]])
    lower = np.where(far, -reach - rng.uniform(1e-3, 1.0, 24), at_x0 - rng.uniform(0.0, 0.3, 24))
    upper = np.where(np.arange(24) % 4 == 1, at_x0 + rng.uniform(0.0, 0.3, 24), np.inf)
    A = sp.csc_matrix(np.vstack([G, np.eye(n)]))
    l = np.concatenate([lower, -np.ones(n - 1), [0.0]])
    u = np.concatenate([upper, np.ones(n - 1), [np.inf]])
    q = 5.0 * rng.normal(size=n)
    return P, q, A, l, u


def test_screened_daqp_gives_the_unscreened_solution_and_leaves_out_only_redundant_rows():
    """On random QPs, DAQP with the redundant rows left out (``screen``) returns the solution of
    DAQP given every row and of IPOPT; every row it left out is redundant, checked by an LP
    (scipy's HiGHS: the row's least and largest value over the box keep its bounds); and it leaves
    rows out (the far ones) but not all of them."""
    from scipy.optimize import linprog
    left = kept = 0
    for seed in range(12):
        P, q, A, l, u = boxed_qp(seed)
        screened, full = DAQPBackend(screen=True), DAQPBackend(screen=False)
        for backend in (screened, full):
            backend.setup(P, q, A, l, u)
        a, b = screened.solve(), full.solve()
        assert a.status == b.status == Status.SOLVED
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.y, b.y, rtol=0, atol=1e-7)
        if seed % 4 == 0:
            np.testing.assert_allclose(a.x, oracle((P, q, A, l, u)), atol=1e-6)
        out = screened.left_out
        assert len(full.left_out) == 0
        bounds = list(zip(l[24:], np.where(np.isfinite(u[24:]), u[24:], None)))
        for r in out:
            row = A[[r]].toarray().ravel()
            low = linprog(row, bounds=bounds)
            assert low.status == 0 and low.fun >= l[r]
            if np.isfinite(u[r]):
                high = linprog(-row, bounds=bounds)
                assert high.status == 0 and -high.fun <= u[r]
        left, kept = left + len(out), kept + 24 - len(out)
    assert left > 0 and kept > 0
    # by default only a problem whose update (rows x n^2) is large enough is screened
    assert not DAQPBackend().screens(31, 90) and DAQPBackend().screens(91, 270)
    assert DAQPBackend(screen=True).screens(31, 90) and not DAQPBackend(screen=False).screens(91, 270)


def test_screened_daqp_gives_the_unscreened_steps_in_closed_loop(model, system):
    """The MPC on DAQP with and without ``screen``: the same steps along closed loops (the rows
    left out at each step computed in the data function), with rows left out at every step."""
    screened, full = (make(model, system, DAQPBackend, solver_options=dict(screen=s)) for s in (True, False))
    for a, b in _paired_steps(screened, full, system, STARTS[:2], 3):
        assert a.status == b.status and a.status.ok
        np.testing.assert_allclose(a.inputs, b.inputs, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.slacks, b.slacks, rtol=0, atol=1e-9)
        assert len(screened.backend.left_out) > 0 and len(full.backend.left_out) == 0


def test_screened_daqp_solves_when_every_general_row_is_left_out(model, system):
    """In open space (no obstacle, a workspace far away) the screen leaves out every general
    row (the slacks are simple bounds): DAQP is given no rows at all, step after step, and
    solves as DAQP given every row does."""
    far = Workspace([-50.0, -50.0], [50.0, 50.0])
    screened, full = (MPC(model, system, [], far, 0.05, 0.05,
                          MPCSettings(solver=DAQPBackend, solver_options=dict(screen=s), standstill_iterations=0))
                      for s in (True, False))
    x = STARTS[0]
    for _ in range(3):
        a, b = screened.step(x, REF, 0.0), full.step(x, REF, 0.0)
        assert a.status == b.status == Status.SOLVED
        np.testing.assert_allclose(a.inputs, b.inputs, rtol=0, atol=1e-9)
        assert len(screened.backend.left_out) == 4 * screened.N   # the box's rows, every step's
        x = system.step(x, a.u)


def test_largest_violation_is_the_largest_row_violation():
    """``largest_violation`` (the answer check's five operations) equals the maximum of
    ``row_violation`` (0 inside) on random rows with infinite bounds and non-finite values."""
    from kcpmpc.control.answer import largest_violation, row_violation
    rng = np.random.default_rng(3)
    for _ in range(500):
        Aw, l = rng.normal(size=6), rng.normal(size=6) - 1.0
        u = l + rng.uniform(0.0, 3.0, 6)
        l[rng.random(6) < 0.3], u[rng.random(6) < 0.3] = -np.inf, np.inf
        if rng.random() < 0.2:
            Aw[rng.integers(6)] = rng.choice([np.nan, np.inf, -np.inf])
        assert largest_violation(Aw, l, u) == row_violation(Aw, l, u).max(initial=0.0)
