"""Koopman MPC for one task: the problem of ``kcpmpc.control.problem`` solved at every control step.

``MPC.step`` lifts the measured state, evaluates the problem's data at this step's parameters
(the shifted previous plan, the reference, the margin, the obstacles' predicted motion) and
solves it:

* ``halfspace``: the convex QP, on a QP back-end (``kcpmpc.control.qp``: OSQP, DAQP, PIQP or a user's,
  ``MPCSettings(solver=...)``). The sparse data (P, q, A, l, u) and their sparsity are derived
  from the CasADi expressions once; each step evaluates their numbers into preallocated buffers
  (``Function.buffer``, optionally compiled to C), hands them to the back-end's ``update`` and
  warm-starts it from the shifted previous solution. ``qp_data`` returns the same numbers.
* ``nonlinear``: the exact-distance NLP, solved by IPOPT through ``nlpsol``, built in SX and
  warm-started from the shifted previous solution.

A failed step never raises: it applies a braking manoeuvre checked against the tightened
constraints (``kcpmpc.control.fallback``), is counted and logged once, and carries a ``Status``
naming why and a ``Fallback`` naming which manoeuvre ran. A solved step whose slack is active
reports ``solved_relaxed``.

The settings are ``kcpmpc.control.settings``', what a step returns ``kcpmpc.control.steps``', the
obstacle part of the parameters ``kcpmpc.control.slots``' and the QP's data ``kcpmpc.control.qpdata``'s.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import replace
from typing import Any, Dict, NamedTuple, Optional, Sequence, Tuple

import casadi as ca
import numpy as np

from ..world import Footprint, ObstacleSet, Workspace, disc_centres
from .problem import CONSTRAINT_FORMS, FORMULATIONS, shared_problem
from .compiled import buffered, compiled, compiling
from .fallback import BrakingFallback, SolveCost, system_rollout
from .qp import Status, make_qp_solver
from .settings import MPCSettings, task_settings
from .qpdata import QPEvaluator
from .slots import ObstacleSlots
from .steps import DEADLINE_CAUSES, SLACK_ACTIVE, MPCStep, QPData, slack_active
from ..core import Fallback, check_is_fitted

__all__ = ["MPCSettings", "task_settings", "MPCStep", "MPC", "QPData", "Status", "CONSTRAINT_FORMS",
           "DEADLINE_CAUSES"]

log = logging.getLogger(__name__)
_PARTS = ("parameters", "data", "update", "solve", "plan")
_OK = frozenset(s for s in Status if s.ok)   # ``Status.ok``, looked up in a set
_SUM = np.add.reduce   # ``ndarray.sum`` without its Python wrapper (the same sum)


_NLP_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")  # IPOPT's
_IPOPT_STATUS = {"Solve_Succeeded": Status.SOLVED, "Solved_To_Acceptable_Level": Status.SOLVED_INACCURATE,
                 "Infeasible_Problem_Detected": Status.FALLBACK_INFEASIBLE,
                 "Maximum_Iterations_Exceeded": Status.FALLBACK_MAX_ITER,
                 # IPOPT's max_wall_time / max_cpu_time: the step's deadline (``_build_nlp``)
                 "Maximum_WallTime_Exceeded": Status.FALLBACK_DEADLINE,
                 "Maximum_CpuTime_Exceeded": Status.FALLBACK_DEADLINE}


class _SolveState(NamedTuple):
    """What a solve changes and the next step starts from: the solution w, its duals y, the NLP's
    bound multipliers, the input applied (the rate penalty's), the plan's positions and inputs
    applied (the fallback's). Its arrays are replaced by each solve, never written in place (a
    tuple, quicker to make than a dataclass: one is taken at every step)."""

    w: Any
    y: Any
    lam_x: Any
    u_prev: np.ndarray
    plan: Any
    applied: Optional[np.ndarray]


class MPC:
    """Koopman MPC for one task: a model, the obstacles' shapes, the workspace and a robot radius.

    ``step(x, reference, t)`` is the one call per control step; it never raises on a solver
    problem: it falls back (``kcpmpc.control.fallback``: a checked braking manoeuvre, the last
    plan shifted, or the stop input) and counts it.
    ``delta`` is the tightening margin Delta, a number or one per horizon step; an infinite margin
    means "stop safely". ``backend`` is the QP back-end (None for the NLP).
    ``footprint`` (``kcpmpc.world.Footprint``): a long robot's body, kept clear by its covering
    discs (``MPCProblem``); ``radius`` is then the discs'.
    """

    def __init__(self, model, system, obstacles: Sequence = (), workspace: Optional[Workspace] = None,
                 radius: float = 0.0, delta=0.0, settings: Optional[MPCSettings] = None,
                 footprint: Optional[Footprint] = None):
        check_is_fitted(model, name="model")
        if (model.n_x_, model.n_u_) != (system.n_x, system.n_u):
            raise ValueError(f"model has state/input sizes ({model.n_x_}, {model.n_u_}), the system "
                             f"{system.name} ({system.n_x}, {system.n_u})")
        if not (np.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius must be a finite number >= 0, got {radius!r}")
        self.model, self.system = model, system
        self.settings = s = settings or MPCSettings()
        for key in ("input_weight", "rate_weight", "proximal_weight"):
            n = np.size(getattr(s, key))
            if n not in (1, model.n_u_):
                raise ValueError(f"{key}: needs one number or one per input ({model.n_u_} for "
                                 f"{system.name}), got {n}")
        self.obstacles = list(obstacles)
        self.obstacle_set = ObstacleSet(self.obstacles)
        self.workspace = workspace
        # a long robot: its footprint's covering discs, each kept clear as a disc robot
        self.footprint = footprint
        self.radius = float(radius) if footprint is None else footprint.disc_radius
        self._offsets = footprint.offsets if footprint is not None and footprint.turns else None
        self._direction = np.array([1.0, 0.0])   # the heading's unit vector at the last fallback
        self.dt = system.dt
        N, p, m = s.horizon, model.lift_dim_, model.n_u_
        self.N, self.p, self.m = N, p, m
        self.qp = s.constraint == "halfspace"
        self.backend: Any = make_qp_solver(s.solver, s.solver_options) if self.qp else None
        self._warm_start = bool(getattr(self.backend, "uses_warm_start", True))
        self.formulation = s.formulation or (getattr(self.backend, "formulation", "sparse")
                                             if self.qp else "sparse")
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"the QP solver's formulation must be one of {FORMULATIONS}, "
                             f"got {self.formulation!r}")
        self.condensed = self.formulation == "condensed"
        self._pos: Any = list(system.position_indices)
        self._xy = (self._pos[0], self._pos[1])   # the position's two indices into the state
        if self._pos == [self._pos[0], self._pos[0] + 1]:  # adjacent: a slice, no index copy
            self._pos = slice(self._pos[0], self._pos[0] + 2)
        self._lead = self.dt * np.arange(1, N + 1)
        # where in w the shifted previous inputs are: steps 2..N, the last one repeated (``_theta``)
        self._shifted_inputs = np.concatenate([np.arange(m, m * N), np.arange(m * (N - 1), m * N)])
        self._slots = ObstacleSlots(self.obstacles, self.obstacle_set, s.obstacle_slots, s.min_slots, N,
                                    self._lead, self._pos)
        self.problem = shared_problem(model, system, self._slots.groups, workspace,
                                      self.radius, s, s.constraint, self.condensed, footprint)
        self.n_w = self.problem.n_w
        self._zero_slacks = np.zeros(2)
        self._slacks = np.zeros(N)   # a step's own slacks: the first step's, none in the tail
        self._plan_fn: Any = None if self.qp else buffered(self.problem.plan)
        self._x_shape, self._ref_shapes = (model.n_x_,), ((2,), (N, 2))
        ends = np.cumsum([0, model.n_x_, N * m, 2 * N, m, N, self.problem.n_theta])
        self._theta_at = [slice(a, b) for a, b in zip(ends[:-1], ends[1:])]
        self.set_delta(delta)
        if self.qp:
            self._qp_form = QPEvaluator(self.problem, self.backend, s.compile)
            self._theta_buf = self._qp_form.theta  # the parameters are written where CasADi reads
        else:
            self._build_nlp()
            self._theta_buf = np.zeros(self.problem.n_theta)
        self._build_undamped(model, system, workspace, footprint)
        # views of the parameters x, ubar, the reference (N, 2), u_prev and delta (``_theta``)
        self._theta_views = [self._theta_buf[at] for at in self._theta_at[:5]]
        self._theta_views[2] = self._theta_views[2].reshape(N, 2)
        self._theta_views[4][:] = self.delta
        self._slots.attach(self._theta_buf, self._theta_at[5])
        self._braking = BrakingFallback(system, N, s.brake_time, system_rollout(system, model))
        self._probing = False  # inside the standstill probe: its failures are not the step's
        self._now: Tuple[float, Optional[Sequence]] = (0.0, None)
        self._solves = SolveCost()  # the deadline's model of a solve's time (``_cap``), updated
        self._ms_per_solve = 0.0  # and of a solve's (``_solve``), for the probes' budget
        self._ms_fallback = 0.0  # and of the fallback's (``_fallback``), kept out of the solve's cap
        self._ms_finish = 0.0  # and of the answer check and read-out after a solve (``_result``), likewise
        self._budget_end: Optional[float] = None  # perf_counter time the step's budget ends
        self._late = False  # the budget was spent when the step began
        self.reset()

    # -- settings that change between steps ------------------------------------------------
    def set_delta(self, delta) -> None:
        d = np.asarray(delta, dtype=float)
        if d.ndim == 0:
            d = np.full(self.N, float(d))
        if d.shape != (self.N,) or np.any(np.isnan(d)) or np.any(d < 0):
            raise ValueError(f"delta must be a number >= 0 or {self.N} of them, got {delta!r}")
        self.delta = d
        self._delta_finite = bool(np.isfinite(d).all())
        views = getattr(self, "_theta_views", None)
        if views is not None:   # the parameters' delta (``_theta``), written when it changes
            views[4][:] = d

    def reset(self) -> None:
        """Forget the previous plan and the solver's adapted state (the QP back-end is set up
        anew): a new run starts as a fresh controller would, whether or not the MPC is reused."""
        self._w: Any = None       # the previous solution, None before the first step
        self._y: Any = None       # its duals
        self._lam_x: Any = None   # the NLP's bound multipliers
        self._u_prev = np.zeros(self.m)
        self._applied: Optional[np.ndarray] = None  # the inputs of the plan applied last (a fallback's too)
        self._plan: Any = None    # the positions (N, 2) of the plan applied last
        self.failures = 0
        if self.qp:
            self._qp_form.setup(self.backend)
            if self._undamped is not None:
                self._undamped[0].setup(self._undamped[1])

    # -- the two forms ----------------------------------------------------------------------------
    def _build_nlp(self) -> None:
        _, self._lbg, self._ubg, self._lbw, self._ubw = self.problem.nlp()
        # tuned for the warm-started MPC (measured on dynamic_sequence: mu_init 1e-5 took 3.8 ms
        # per step at the median, 1e-3 7.2 ms, adaptive mu 7.1 ms; tol 1e-4 changed nothing)
        opts: Dict[str, Any] = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "ipopt.max_iter": 200,
                "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.mu_init": 1e-5,
                "ipopt.linear_solver": "mumps"}
        if self.settings.deadline_ms is not None:  # IPOPT stops at its wall-clock limit
            opts["ipopt.max_wall_time"] = 1e-3 * self.settings.deadline_ms
        opts.update({k if k.startswith("ipopt.") else f"ipopt.{k}": v for k, v in self.settings.ipopt.items()})
        self._nlp_opts = opts
        self._nlp = self._nlp_solver(self.problem)

    def _nlp_solver(self, problem) -> Any:
        """``problem``'s IPOPT solver with this MPC's options; its functions compiled and cached
        like the QP's data when ``compile`` says so (the same solutions, IPOPT's own work left)."""
        opts = self._nlp_opts
        nlp = problem.nlp_solver(opts)
        if compiling(self.settings.compile, nlp=True):
            functions = [nlp.oracle()] + [nlp.get_function(f) for f in _NLP_FUNCTIONS]
            nlp = compiled("mpc_nlp", functions, lambda path: ca.nlpsol("mpc_nlp", "ipopt", path, opts), nlp)
        return nlp

    def _build_undamped(self, model, system, workspace, footprint) -> None:
        """The probes' problem (``_step_standstill``): this one without the proximal term, whose
        centre there, the probe, is no plan to stay near; with its own QP back-end (each problem
        keeps its constant Hessian) or IPOPT solver. None when the term is off."""
        s = self.settings
        self._undamped: Optional[Tuple[Any, Any]] = None
        self._active: Tuple[Any, Any] = (self._qp_form, self.backend) if self.qp else (self._nlp, None)
        if not np.any(np.asarray(s.proximal_weight, dtype=float) > 0):
            return
        problem = shared_problem(model, system, self._slots.groups, workspace, self.radius,
                                 replace(s, proximal_weight=0.0), s.constraint, self.condensed, footprint)
        if self.qp:
            backend = make_qp_solver(s.solver, s.solver_options)
            self._undamped = (QPEvaluator(problem, backend, s.compile), backend)
        else:
            self._undamped = (self._nlp_solver(problem), None)

    # -- one control step ------------------------------------------------------------------------
    def _unpack(self, w):
        """Inputs (N, m), lifted states (N, p) or (0, p) when condensed, eps_s (the tail's
        slack), eps_0 (the first step's)."""
        N, m = self.N, self.m
        U = w[:m * N].reshape(N, m)
        Z = w[m * N:-2].reshape(-1, self.p)
        return U, Z, float(w[-2]), float(w[-1])

    def _inputs(self, x, reference):
        """Checked state and reference ((2,) or (N, 2), as given); raises on wrong shapes."""
        x = np.asarray(x, dtype=float)
        ref = np.asarray(reference, dtype=float)
        if x.shape != self._x_shape or ref.shape not in self._ref_shapes:
            raise ValueError(f"step needs x of shape ({self.model.n_x_},) and a reference of shape "
                             f"(2,) or ({self.N}, 2), got {x.shape} and {ref.shape}")
        return x, ref

    def _theta(self, x, ref, t, obstacles=None, ubar=None) -> Tuple[np.ndarray, np.ndarray]:
        """The inputs to linearise along (``ubar``, by default the shifted previous ones) and the
        parameters, stacked as CasADi's column-major ``vec``: a row-major (N, n) array ravelled
        equals vec of its (n, N) transpose. Obstacles move with their measured velocity over the
        horizon. Both are views of one preallocated vector (the QP data function's input
        buffer), valid until the next call."""
        theta = self._theta_buf
        x_now, ub, r, u_prev, _ = self._theta_views
        x_now[:] = x
        if ubar is not None:
            ub[:] = ubar
        elif self._w is None:
            ub[:] = 0.0
        else:  # the previous inputs shifted one step, the last one repeated
            self._w.take(self._shifted_inputs, out=ub)
        r[:] = ref
        u_prev[:] = self._u_prev
        self._slots.write(x, t, obstacles, None if self._w is None else self._plan)
        return ub, theta

    def qp_data(self, x: np.ndarray, reference: np.ndarray, t: float = 0.0,
                obstacles: Optional[Sequence] = None, predicted: Optional[np.ndarray] = None,
                radii: Optional[np.ndarray] = None) -> QPData:
        """The QP that ``step(x, reference, t, obstacles)`` would hand the back-end now (after
        the same tightening), without solving it or changing the controller's state: the one
        linearised along the shifted previous plan (from a standing plan the step solves
        ``standstill_iterations`` QPs linearised along a probe instead, ``_step_standstill``)."""
        if not self.qp:
            raise ValueError("qp_data needs the halfspace (QP) form")
        x, ref = self._inputs(x, reference)
        self._slots.set_forecast(predicted, radii, obstacles)
        self._slots.new_step()
        return self._qp_form.read_out(self._theta(x, ref, t, obstacles)[1])

    def step(self, x: np.ndarray, reference: np.ndarray, t: float = 0.0,
             obstacles: Optional[Sequence] = None, predicted: Optional[np.ndarray] = None,
             radii: Optional[np.ndarray] = None, started: Optional[float] = None) -> MPCStep:
        """Solve the MPC at state ``x`` toward ``reference`` ((2,) or (N, 2)) at time ``t``.

        ``obstacles``: the obstacles as measured now (a ``Plant``'s snapshots, in the order and
        with the shapes the MPC was built with); their positions and velocities replace the
        built-in motion model evaluated at ``t``. A varying list (what a sensor perceives: given
        to an MPC built without obstacles, or of another length than the built list) may hold
        any number of obstacles of the kinds the MPC has slots for (``min_slots``), each at most
        its kind's slot size: every step the nearest of each kind fill the slots. ``predicted``
        (M, N, 2): each obstacle's predicted reference point (``Obstacle.reference_point``) at
        steps 1..N instead of its constant-velocity extrapolation, and ``radii`` (M, N) its region
        radius R_jk there (None: 0): the constraint of obstacle j at step k is then
        h_j + slack >= Delta_k + R_jk (``kcpmpc.prediction``). ``started``: the
        ``time.perf_counter()`` at which the control step began (before its reference was
        computed), from which ``deadline_ms`` counts (None: now)."""
        t_start = time.perf_counter()
        deadline = self.settings.deadline_ms
        self._budget_end = None if deadline is None else (
            (t_start if started is None else min(float(started), t_start)) + 1e-3 * deadline)
        self._late = self._budget_end is not None and t_start >= self._budget_end  # reference's fault
        x, ref = self._inputs(x, reference)
        self._slots.set_forecast(predicted, radii, obstacles)
        self._now = (t, obstacles)  # where the fallback checks its manoeuvre
        self._slots.new_step()  # a list may change between steps (in place, too)
        if not self._delta_finite:
            return self._stop(x, Status.STOP_INFINITE_MARGIN, t_start)
        if not math.isfinite(_SUM(x) + _SUM(ref, None)):  # a NaN or infinity (or values too large to add)
            return self._fallback(x, Status.FALLBACK_NAN_INPUT, "a non-finite state or reference",
                                  t_start, 0.0)
        if self._late:  # no setup past the deadline: only the fallback's time goes beyond it
            return self._fallback(x, Status.FALLBACK_DEADLINE, "the step's deadline passed before "
                                  "the MPC step", t_start, 0.0)
        if self.settings.standstill_iterations and self._stands_still(x):
            step = self._step_standstill(x, ref, t, obstacles, t_start)
        else:
            step = self._solve_damped(x, *self._theta(x, ref, t, obstacles), t_start)
        # the whole step: the answer returned may be one of several solves (a probe, the damped
        # answer of a step solved again undamped), timed when it was solved
        step.total_ms = 1e3 * (time.perf_counter() - t_start)
        return step

    def _snapshot(self) -> _SolveState:
        """The solve state (``_SolveState``) as it is now."""
        return _SolveState(self._w, self._y, self._lam_x, self._u_prev, self._plan, self._applied)

    def _restore(self, state: _SolveState) -> None:
        """The solve state set back to a ``_snapshot``."""
        self._w, self._y, self._lam_x = state.w, state.y, state.lam_x
        self._u_prev, self._plan, self._applied = state.u_prev, state.plan, state.applied

    def _solve(self, x, ubar, theta, t_start=0.0) -> MPCStep:
        t0 = self._t_parameters = self._t_data = time.perf_counter()
        step = self._step_qp(x, theta, t_start) if self.qp else self._step_nlp(x, ubar, theta, t_start)
        # the moving average of a solve's time, failed ones included (the probes' budget)
        self._ms_per_solve += 0.1 * (1e3 * (time.perf_counter() - t0) - self._ms_per_solve)
        return step

    def _solve_damped(self, x, ubar, theta, t_start) -> MPCStep:
        """The step linearised along the shifted previous plan, damped by the proximal term; when
        that answer relaxes the constraints, the plan it is damped toward is no longer one to stay
        near (the trust region of sequential convex programming is then widened): the same QP
        without the term (``_build_undamped``) is solved too, and the answer with the smaller
        slack (the first step's, then the tail's) is the step."""
        before = self._snapshot()
        step = self._solve(x, ubar, theta, t_start)
        if self._undamped is None or step.status is not Status.SOLVED_RELAXED:
            return step
        damped = self._snapshot()
        self._restore(before)
        kept, self._active = self._active, self._undamped
        self._probing = True  # its failure is not the step's: the damped answer stands
        try:
            wide = self._solve(x, ubar, theta, t_start)
        finally:
            self._active, self._probing = kept, False
        if not wide.failed and (wide.slacks[0], wide.slack_shared) < (step.slacks[0], step.slack_shared):
            return wide
        self._restore(damped)
        return step

    def _stands_still(self, x) -> bool:
        """No previous plan, or one that keeps every position within ``standstill`` of x."""
        if self._w is None:
            return True
        s, (i, j), plan = self.settings.standstill, self._xy, self._plan
        # a coordinate of the plan's last position this far: a position this far (the common case)
        if abs(plan.item(-1, 0) - x.item(i)) >= s or abs(plan.item(-1, 1) - x.item(j)) >= s:
            return False
        d = np.abs(plan - x[self._pos])
        if d.max() >= s:
            return False
        return bool(np.hypot(d[:, 0], d[:, 1]).max() < s)

    def _step_standstill(self, x, ref, t, obstacles, t_start) -> MPCStep:
        """The step from a standing plan: a few sequential QPs from a probing linearisation.

        Linearised along a plan that stands still, the bilinear model z+ = A z + B u +
        sum_i u_i H_i z loses the products of inputs: d z+ = (A + sum_i ubar_i H_i) dz + (B +
        [H_i zbar]) du has no term du_i H_i dz, so turning (omega) has no predicted effect on
        where driving (v) takes the robot. Wherever driving straight ahead or back does not bring
        the robot nearer its waypoint (wedged beside an obstacle, the waypoint to the side), the
        QP's optimum is then to stand, step after step: a deadlock without a collision, a slack
        or a solver failure (measured on a 10 x 5 grid of circles: 1,200 steps standing 2 mm from a
        circle). So: linearise along a probing plan that moves (``standstill_probe``), solve,
        re-linearise along the solution at the same state, ``standstill_iterations`` solves in
        all; the last one is the step. Plans that move are linearised along as before.

        The probe's half-spaces are taken along the probing plan, which may run into an obstacle
        (a car at low speed beside a circle, the probe driving forward): the sequential QPs can
        then buy their way through with the slacks (measured on random dense grids, bicycle,
        ``benchmarks/dense.py``: 3 of 8 static grids brushed a circle by 2-4 cm with the slack
        active, none with the standstill iterations off). So a result that uses the slack (or a
        failed solve) is not applied; a relaxed answer is still linearised along by the next
        probe. The first probe solves the problem without the proximal term (the probe is no
        plan to stay near, ``_build_undamped``), the later ones are damped toward the answer
        before them. The step is the last answer that relaxes nothing and whose inputs' rollout
        keeps the tightened constraints (``_rollout_keeps``: a probe's plan is the model
        linearised along another plan); without one it is the ordinary step, linearised along
        the shifted previous plan."""
        s, N = self.settings, self.N
        lo, hi = self.system.u_lower, self.system.u_upper
        ubar = np.tile((lo + hi) / 2 + s.standstill_probe * (hi - lo) / 2, N)
        before = self._snapshot()
        budget_end = self._budget_end
        if budget_end is not None:  # the probes' part of the budget (standstill_share)
            self._budget_end = budget_end - (1.0 - s.standstill_share) * 1e-3 * float(s.deadline_ms or 0.0)
        self._probing = True  # a failed probe is not applied, counted or logged
        damped = self._active
        self._active = self._undamped or damped  # the probe is no plan to damp the step from
        kept: list = []   # the answers that relax nothing, with the MPC's state after each
        try:
            for _ in range(s.standstill_iterations):
                if self._budget_end is not None and \
                        time.perf_counter() + 1e-3 * self._ms_per_solve > self._budget_end:
                    break  # the next probe would not fit in the probes' part
                self._u_prev = before.u_prev  # each solve's rate penalty is against the applied input
                step = self._solve(x, *self._theta(x, ref, t, obstacles, ubar), t_start)
                self._active = damped  # the later probes are damped toward the answer before
                if step.failed:
                    break
                ubar = step.inputs.ravel()
                if not step.slack_active:
                    kept.append((step, self._snapshot()))
            for step, state in reversed(kept):  # the last probe answer that keeps the constraints is the step
                if self._rollout_keeps(x, step.inputs):
                    self._restore(state)
                    return step
        finally:
            self._probing = False
            self._active = damped
            self._budget_end = budget_end
        self._restore(before)
        return self._solve_damped(x, *self._theta(x, ref, t, obstacles), t_start)

    def _rollout_keeps(self, x, U) -> bool:
        """Whether the predicted states under the inputs U (``BrakingFallback.rollout``, the
        fallback's prediction) keep every step's tightened constraint within ``SLACK_ACTIVE``,
        checked as the fallback checks its manoeuvres (``_clearance``): a probe's answer is
        solved along the probe and may not be where its own inputs lead."""
        X = self._braking.rollout(x, U)[1:]
        headings = None if self._offsets is None else X[None, :, self.system.heading_index]
        clearance = self._clearance(X[None, :, self._pos], self._lead, headings)[0]
        return bool(np.all(clearance >= self.delta - SLACK_ACTIVE))

    def _step_qp(self, x, theta, t_start) -> MPCStep:
        qp, backend = self._active
        if qp.theta is not theta:  # the probes' problem (``_build_undamped``) reads its own buffer
            qp.theta[:] = theta
        qp.evaluate()  # theta is the function's input buffer (``_theta``)
        self._t_data = time.perf_counter()
        qp.update(backend)
        if self._w is not None and self._warm_start:
            backend.warm_start(self._shift_w(self._w), self._y)
        t_setup = time.perf_counter()
        capped = self._cap(backend, t_setup)
        if capped is None:
            return self._fallback(x, Status.FALLBACK_DEADLINE, "what is left of the step's deadline "
                                  "does not fit a solve", t_start, 0.0, t_setup)
        cpu_started = time.process_time() if capped else 0.0
        try:
            res = backend.solve()
            status = res.status if type(res.status) is Status else Status(res.status)
            w = np.array(res.x, dtype=float)
        except Exception as exc:  # a user's back-end may raise anything: fall back, never raise
            res, status, w = None, Status.FALLBACK_NUMERICAL, None
            detail = f"{type(exc).__name__}: {exc}"
        t_solve = time.perf_counter()
        if capped and res is not None and res.iterations > 0:  # the solve's CPU time, for the cap
            self._solves.update(1e3 * (time.process_time() - cpu_started), res.iterations)
        stopped = capped and status == Status.FALLBACK_MAX_ITER  # the deadline stopped the solve
        if stopped:  # its iterate is applied (solved_inaccurate) only if it keeps the rows (below)
            status, detail = Status.SOLVED_INACCURATE, "the capped solve ran out of the deadline"
        if w is not None and status in _OK:  # (w is None exactly when res is)
            worst = qp.violation(w)   # infinite where w is not finite
            if worst > 0.0 and not np.isfinite(w).all():
                status = Status.FALLBACK_DEADLINE if stopped else Status.FALLBACK_NUMERICAL
            elif stopped and self._relaxes(w):  # an unfinished iterate may lean on the slacks
                status, detail = Status.FALLBACK_DEADLINE, f"{detail}; its iterate relaxes the constraints"
            elif worst > 0.0:
                status = Status.FALLBACK_DEADLINE if stopped else Status.FALLBACK_REJECTED
                detail = (f"{detail}; its iterate violates its rows by {worst:.3g}" if stopped else
                          f"the {res.status} answer violates its rows by {worst:.3g} beyond the tolerance")
        if status not in _OK:
            detail = detail if res is None or stopped or status == Status.FALLBACK_REJECTED else \
                f"QP solver status {status.value}"
            return self._fallback(x, status, detail, t_start, 1e3 * (t_solve - t_setup), t_setup,
                                  0 if res is None else int(res.iterations))
        self._w, self._y = w, np.array(res.y, dtype=float)
        return self._result(x, theta, status, int(res.iterations), t_start, t_setup, t_solve)

    def _relaxes(self, w: np.ndarray) -> bool:
        """Whether the solution w uses its slacks beyond ``SLACK_ACTIVE`` (``MPCStep.slack_active``)."""
        _, _, eps_s, eps_0 = self._unpack(w)
        return slack_active(max(eps_s, 0.0), np.array([max(eps_0, 0.0)]))

    def _cap(self, backend, now: float) -> Optional[bool]:
        """With ``deadline_ms``: cap the solve at what is left of the budget (True), or None
        when nothing is left; False without a deadline (or a back-end without ``limit``)."""
        limit = getattr(backend, "limit", None)
        if self._budget_end is None or limit is None:
            return False
        # room kept back for what follows the solve: the larger of the fallback's and the answer
        # check + read-out's moving averages, at most a quarter of the budget
        reserve = min(max(self._ms_fallback, self._ms_finish), 0.25 * float(self.settings.deadline_ms or 0.0))
        left = 1e3 * (self._budget_end - now) - reserve
        iterations = self._solves.iterations_within(left)
        if iterations is None:  # not even a solve of the usual length fits: no solve
            return None
        limit(iterations, 1e-3 * left)
        return True

    @property
    def solution(self) -> Optional[np.ndarray]:
        """The last solution w (a copy, shifted one step by each fallback since; None before
        the first solved step)."""
        return None if self._w is None else np.array(self._w)

    @property
    def safety_rows(self) -> slice:
        """The QP's safety rows (``qp_data``'s row order)."""
        return self._qp_form.safety_rows

    def _step_nlp(self, x, ubar, theta, t_start) -> MPCStep:
        args = dict(p=theta, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        if self._w is None:  # first step: start from the rolled-out plan
            zbar = np.asarray(self.problem.rollout(x, ubar.reshape(self.N, self.m).T))
            zb = np.zeros(0) if self.condensed else zbar[:, 1:].T.ravel()
            args["x0"] = np.concatenate([ubar, zb, self._zero_slacks])
        else:
            args.update(x0=self._shift_w(self._w), lam_g0=self._y, lam_x0=self._lam_x)
        t_setup = time.perf_counter()
        if self._budget_end is not None and t_setup >= self._budget_end:
            return self._fallback(x, Status.FALLBACK_DEADLINE, "the step's deadline passed before "
                                  "the solve", t_start, 0.0, t_setup)
        try:
            nlp = self._active[0]
            sol = nlp(**args)
            stats = nlp.stats()
            status = _IPOPT_STATUS.get(str(stats.get("return_status")), Status.FALLBACK_NUMERICAL)
            detail = f"IPOPT {stats.get('return_status')}"
            w: Any = np.asarray(sol["x"]).ravel()
        except RuntimeError as exc:  # IPOPT evaluation errors
            status, stats, w, detail = Status.FALLBACK_NUMERICAL, {}, None, f"IPOPT error: {exc}"
        t_solve = time.perf_counter()
        if status.ok and not np.all(np.isfinite(w)):
            status = Status.FALLBACK_NUMERICAL
        if not status.ok:
            return self._fallback(x, status, detail, t_start, 1e3 * (t_solve - t_setup), t_setup,
                                  int(stats.get("iter_count", 0)))
        self._w = w
        self._y = np.asarray(sol["lam_g"]).ravel()
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        return self._result(x, theta, status, int(stats.get("iter_count", 0)), t_start, t_setup, t_solve)

    def _shift_w(self, w):
        """The previous solution shifted one step (the warm start); slacks start at zero."""
        N, p, m = self.N, self.p, self.m
        parts = [w[m:m * N], w[m * (N - 1):m * N]]
        if not self.condensed:
            z = w[m * N:m * N + p * N]
            parts += [z[p:], z[-p:]]
        return np.concatenate(parts + [self._zero_slacks])

    def _result(self, x, theta, status, iterations, t_start, t_setup, t_solve) -> MPCStep:
        N, m, w = self.N, self.m, self._w
        plan = np.empty((N + 1, 2))
        plan[0] = x[self._pos]
        positions = plan.reshape(-1)[2:]
        if self.qp:  # the positions' affine map came with the step's data
            self._active[0].positions(w, positions)
        else:
            (w_arg, theta_arg), (planned,), evaluate, _ = self._plan_fn
            w_arg[:], theta_arg[:] = w, theta
            evaluate()
            positions[:] = planned
        self._plan = plan[1:].copy()
        U = w[:m * N].reshape(N, m).copy()   # the step's and the fallback's (``_applied``)
        eps_s, eps_0, slacks = max(w.item(-2), 0.0), max(w.item(-1), 0.0), self._slacks.copy()
        slacks[0] = eps_0   # the largest of the steps' own slacks: the tail's are 0
        u = self.system.clip_input(U[0])
        self._u_prev, self._applied = u, U
        if status is Status.SOLVED and eps_s + eps_0 > SLACK_ACTIVE:   # slack_active
            status = Status.SOLVED_RELAXED
        t_end = time.perf_counter()
        self._ms_finish += 0.2 * (1e3 * (t_end - t_solve) - self._ms_finish)
        t_parameters, t_data = self._t_parameters, self._t_data
        parts = dict(zip(_PARTS, (1e3 * (t_parameters - t_start), 1e3 * (t_data - t_parameters),
                                  1e3 * (t_setup - t_data), 1e3 * (t_solve - t_setup), 1e3 * (t_end - t_solve))))
        return MPCStep(u=u, plan=plan, inputs=U, slack_shared=eps_s, slacks=slacks, status=status,
                       iterations=iterations, setup_ms=1e3 * (t_setup - t_start),
                       solve_ms=1e3 * (t_solve - t_setup), total_ms=1e3 * (t_end - t_start),
                       parts_ms=parts)

    def _fallback(self, x, status, detail, t_start, solve_ms, t_setup=None,
                  iterations: int = 0) -> MPCStep:
        """The safe fallback (``kcpmpc.control.fallback``): the braking manoeuvre from the last
        applied input, the last applied plan shifted by one step, or the stop input, the first
        that keeps the tightened constraints over the horizon, checked at the obstacles'
        predicted positions. The previous solution is kept,
        shifted, as the next solve's warm start and linearisation."""
        if self._probing:  # a probe's failure: the ordinary step follows (_step_standstill)
            return MPCStep(u=self._u_prev, plan=np.full((self.N + 1, 2), np.nan),
                           inputs=np.tile(self._u_prev, (self.N, 1)), slack_shared=0.0,
                           slacks=np.zeros(self.N), status=status, iterations=iterations,
                           setup_ms=0.0, solve_ms=solve_ms, total_ms=0.0)
        self.failures += 1
        t_fallback = time.perf_counter()
        if self._w is not None:
            self._w = self._shift_w(self._w)
        finite = bool(np.all(np.isfinite(x)))
        if finite and self._offsets is not None:
            th = float(x[self.system.heading_index])
            self._direction = np.array([math.cos(th), math.sin(th)])
        if finite:
            chosen, _ = self._braking.plan(x, self._u_prev, self.delta, self._clearance, self._lead,
                                           self._applied, late=status == Status.FALLBACK_DEADLINE)
            u, U, plan, kind = chosen.inputs[0], chosen.inputs, chosen.positions, chosen.kind
            safe = chosen.safe
        else:  # nothing to roll out from: the stop input
            u = self._braking.stop_input(x)
            U, plan, kind, safe = np.tile(u, (self.N, 1)), np.full((self.N + 1, 2), np.nan), Fallback.STOP, False
        log.warning("MPC step failed (%s, %s); applying the %s fallback%s", status.value, detail,
                    kind.value, "" if safe else " (it does not keep the tightened constraints)")
        if self._w is not None and finite:
            self._plan = plan[1:].copy()
        self._u_prev, self._applied = u, U
        t_setup = t_setup or t_fallback  # no setup ran: the time before the fallback
        ms_fallback = 1e3 * (time.perf_counter() - t_fallback)
        self._ms_fallback += 0.2 * (ms_fallback - self._ms_fallback)
        cause = None if status != Status.FALLBACK_DEADLINE else \
            "solve" if solve_ms > 0.0 else "reference" if self._late else "setup"
        return MPCStep(u=u, plan=plan, inputs=U, slack_shared=0.0, slacks=np.zeros(self.N),
                       status=status, iterations=iterations, setup_ms=1e3 * (t_setup - t_start),
                       solve_ms=solve_ms, total_ms=1e3 * (time.perf_counter() - t_start),
                       fallback=kind, deadline_cause=cause, parts_ms={"fallback": ms_fallback})

    def _clearance(self, positions: np.ndarray, lead: np.ndarray,
                   headings: Optional[np.ndarray] = None) -> np.ndarray:
        """Signed distance beyond the robot's radius of predicted positions (..., N, 2) at the
        plan's steps 1..N (``lead`` their times, the MPC's ``dt * (1..N)``) to the obstacles where
        the MPC's constraints put them then (``ObstacleSlots.distance``: a forecast's positions, else the
        measured velocity or the built motion model), each grown by its region radius R_jk as in
        the constraint h_j >= Delta_k + R_jk, and to the workspace: (..., N). A footprint's discs are
        checked at the predicted ``headings`` (..., N) (None: the heading of the fallback's state)."""
        if self._offsets is not None:   # the fallback's check only: a few discs, not the hot path
            direction = self._direction if headings is None else \
                np.stack([np.cos(headings), np.sin(headings)], axis=-1)
            centres = np.stack(disc_centres(positions, direction, self._offsets))
            return self._disc_clearance(centres, lead).min(axis=0)   # every disc in one evaluation
        return self._disc_clearance(positions, lead)

    def _disc_clearance(self, positions: np.ndarray, lead: np.ndarray) -> np.ndarray:
        """``_clearance`` of a disc of the robot's radius at each of ``positions`` (..., N, 2):
        every candidate, step and obstacle of a kind in one evaluation of the kind's
        ``stacked_distance``."""
        d = self._slots.distance(positions, *self._now) - self.radius
        if self.workspace is not None:
            d = np.minimum(d, self.workspace.signed_distance(positions, self.radius))
        return np.asarray(d, dtype=float)

    def _stop(self, x, status, t_start) -> MPCStep:
        u = self._braking.stop_input(x)
        self._u_prev, self._applied = u, None
        self._w = None
        ms = 1e3 * (time.perf_counter() - t_start)
        return MPCStep(u=u, plan=np.full((self.N + 1, 2), np.nan), inputs=np.tile(u, (self.N, 1)),
                       slack_shared=0.0, slacks=np.zeros(self.N), status=status, iterations=0,
                       setup_ms=ms, solve_ms=0.0, total_ms=ms)
