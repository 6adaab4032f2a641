"""The MPC's settings (``MPCSettings``, checked when set) and a task's settings from its system's
declared defaults and a scenario's or the command line's options (``task_settings``)."""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Union

import numpy as np

from ..world import Slots, check_slots, obstacle_kind
from .problem import CONSTRAINT_FORMS, FORMULATIONS
from .qp import qp_solver_names
from ..core import MPC_OPTIONS, QPBackend, check_mpc_options, check_number

__all__ = ["MPCSettings", "task_settings"]


@dataclass
class MPCSettings:
    """Settings of the MPC with their defaults; checked when set (acados style).

    horizon: N steps. The cost is written on normalised quantities (the scaling of acados and
    do-mpc), so the same weights suit a robot driven by body speeds, wheel speeds,
    accelerations or a steering angle: positions in units of ``length_scale`` [m] and each input
    in units of its half range h_i = (u_upper_i - u_lower_i) / 2 (the system's input bounds).
    position_weight / terminal_weight: w_k on ||(p_k - r_k) / length_scale||^2 (k < N, k = N).
    input_weight: diagonal R on (u_k / h)^2 (one per input, or one number for all). rate_weight:
    Rd on ((u_k - u_{k-1}) / h)^2 (the same). proximal_weight: Rp on ((u_k - ubar_k) / h)^2 (one
    per input, or one number for all), ubar the inputs the model is linearised along (the previous
    plan shifted by one step): the proximal term of sequential convex programming (the damping
    of Liu et al.'s convex feasible set algorithm, 2018), which keeps each QP's answer near the
    plan it was linearised along, so that successive plans cannot answer each other in a cycle
    (a right turn linearised along a left one and back, the applied input alternating); a
    constant weight keeps the QP's Hessian constant. The first standstill probe solves the
    problem without it, and a damped answer that relaxes the constraints is solved again without
    it (``MPC._step_standstill``, ``MPC._solve_damped``). The NLP has the same term in its cost (a
    penalty on revising the previous plan), so the two forms still differ only in the safety
    function. These, the horizon and ``length_scale`` are the
    settings of ``kcpmpc.core.validation.MPC_OPTIONS`` that a scenario file (``"mpc"``), the
    command line (``--mpc``) and a system (``System.mpc_defaults``) set (``task_settings``).
    slack_quadratic S, slack_linear rho (an exact penalty: above the constraint multipliers,
    slacks stay zero whenever the tightened problem is feasible; a multiplier is at most about
    the tracking cost's gradient 2 sum_k w_k ||p_k - r_k|| / length_scale^2, 280 per metre of
    reference distance with the default weights, so the default 3e3 holds for references up to
    about 10 length scales away), slack_max eps_max (each slack's bound).
    The first step's rows (those of the position the applied input reaches) have a slack of their
    own, the later steps' one shared slack: a tail that cannot be kept is relaxed without
    relaxing the step that is applied.
    terminal: the plan ends at rest (True, the default): its last input is the system's stop
    input (``kcpmpc.control.problem.terminal_input``), which makes the MPC recursively feasible
    for static obstacles; it must be reachable within the input and rate limits over the horizon
    (checked, one line). A system whose stop input depends on its state (an acceleration input)
    has no terminal condition. Also a setting of a scenario's ``"mpc"`` and ``--mpc``.
    constraint: ``halfspace`` (QP) or ``nonlinear`` (NLP, IPOPT).
    solver: the QP back-end: a registered name (``kcpmpc.control.qp.qp_solver_names()``: ``osqp``,
    ``daqp``, ``piqp``), a class or factory called with ``solver_options``, or an object with
    the ``kcpmpc.core.protocols.QPBackend`` calls (each MPC gets its own copy).
    solver_options: the back-end's own settings (e.g. OSQP's ``eps_abs``).
    formulation: ``condensed`` (the lifted states eliminated: few variables, dense small blocks)
    or ``sparse`` (states kept as variables with the dynamics as equalities: better for long
    horizons). ``None`` takes the back-end's ``formulation`` (OSQP and PIQP: sparse, whose CasADi
    data function is four times cheaper to evaluate at N = 10; DAQP, a dense solver: condensed);
    the NLP: sparse.
    compile: generate C code for the QP's data function (the NLP: IPOPT's functions) and
    compile it with the system's C compiler (``$CC`` or ``cc``; the QP's data at -O3, the NLP's
    functions at -O1), cached on disk by the code's hash and the level (``$KCPMPC_CACHE/compiled``,
    verified before it is loaded: see ``kcpmpc.control.compiled``): the first build of a problem costs seconds,
    every step is then faster. ``True``: the QP's
    data or the NLP's functions, with a warning and CasADi's virtual machine when no compiler
    works. ``None`` (the default): the QP's data function compiled when a C compiler is found,
    else the virtual machine (logged once), without waiting for a first build (the virtual
    machine runs until the library is in the cache: ``compiled``); the NLP (whose functions take a minute to build)
    stays on the virtual machine; the environment variable ``KCPMPC_COMPILE=0`` makes ``None``
    mean ``False`` (the test suite does). ``False``: the virtual machine.
    obstacle_slots: the obstacles of each kind (circles, convex polygons, walls, a user's) in the
    problem: with more, every step takes the nearest ones (to the robot and its previous plan),
    so a scene of 1,000 obstacles costs what one of 16 does. An obstacle outside the slots is not
    constrained: keep the slots more than the obstacles within reach of one horizon.
    min_slots: ``kcpmpc.world.obstacles.Slots``, per kind name at least (count, size) slots (the slots
    beyond the obstacles hold inert ones): tasks padded alike share one symbolic problem
    (``kcpmpc.pipeline.calibration.common_slots``); an MPC built without obstacles takes a
    varying list of measured ones at every step into these slots (``MPC.step``).
    standstill, standstill_probe, standstill_iterations: when the previous plan keeps every
    position within ``standstill`` metres of the robot, the model is linearised along a probing
    plan instead (every input at ``standstill_probe`` of its half range from the middle of its
    bounds) and re-linearised along each solution, ``standstill_iterations`` solves in all (a
    sequential QP; see ``MPC._step_standstill``); ``standstill_iterations`` 0 turns it off.
    standstill_share: with ``deadline_ms``, the part of the budget the probing solves may use
    (0.5): a probe starts only while the moving average of a solve's time fits in what is left
    of that part, and is capped at it; the ordinary solve keeps the rest of the budget.
    ipopt: extra IPOPT options.
    brake_time: seconds the fallback's braking takes to move an input across its whole range
    (``kcpmpc.control.fallback``: the rate limit of the braking manoeuvre).
    deadline_ms: a budget of the control step (None: none), counted from ``MPC.step``'s
    ``started`` (the controller's clock before its reference generator ran; by default the MPC
    step's entry). The QP: what is left of it when the solver is entered, less a reserve for the
    fallback (the moving average of its time, at most a quarter of the budget), caps the solve
    (the back-end's ``limit``: an iteration cap from the measured cost of an iteration, a moving
    average over the run's solves, and OSQP's time limit). The NLP: IPOPT's ``max_wall_time`` is
    the budget (IPOPT's options are fixed when its solver is built, so the time before the solve
    is not taken off). A step whose budget is spent before the solve, or whose capped solve stops
    with an iterate that fails the answer check (``kcpmpc.control.answer``; the NLP: any
    unfinished solve), falls back with ``fallback_deadline`` and its ``deadline_cause``
    (``DEADLINE_CAUSES``); a capped QP solve's iterate that passes the check with no slack
    active is applied as ``solved_inaccurate``. The overshoot bound is in docs/guide/safety.md.
    state_margins: {state name: margin >= 0}, how much the declared state limits
    (``System.state_limits``) are tightened on each side, in the state's units: the calibrated
    one-step error of that state (``kcpmpc.pipeline.Calibration.state_margins``), as Delta is
    the position's (``kcpmpc.control.problem.limit_bounds``).
    """

    horizon: int = 10
    position_weight: float = 10.0
    terminal_weight: float = 50.0
    input_weight: object = 0.05
    rate_weight: object = 0.5
    proximal_weight: object = 2.0
    length_scale: float = 1.0
    terminal: bool = True
    slack_quadratic: float = 1e4
    slack_linear: float = 3e3
    slack_max: float = 0.5
    constraint: str = "halfspace"
    solver: Union[str, Callable[..., QPBackend], QPBackend] = "daqp"
    solver_options: dict = field(default_factory=dict)
    formulation: Optional[str] = None
    compile: Optional[bool] = None
    obstacle_slots: int = 16
    min_slots: Slots = field(default_factory=dict)
    standstill: float = 0.02
    standstill_probe: float = 0.1
    standstill_iterations: int = 3
    standstill_share: float = 0.5
    ipopt: dict = field(default_factory=dict)
    brake_time: float = 0.5
    deadline_ms: Optional[float] = None
    state_margins: dict = field(default_factory=dict)

    def __post_init__(self):
        check_mpc_options("", {k: getattr(self, k) for k in MPC_OPTIONS})
        for f in ("slack_quadratic", "slack_linear", "slack_max", "standstill", "standstill_probe"):
            check_number(f, getattr(self, f), at_least=0)
        check_number("standstill_share", self.standstill_share, at_least=0, at_most=1)
        check_number("brake_time", self.brake_time, greater_than=0)
        if self.compile is not None and not isinstance(self.compile, (bool, np.bool_)):
            raise ValueError(f"compile must be True, False or None (compile where a C compiler "
                             f"is found), got {self.compile!r}")
        if self.deadline_ms is not None:
            check_number("deadline_ms", self.deadline_ms, greater_than=0)
        n = self.standstill_iterations
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"standstill_iterations must be an integer >= 0, got {n!r}")
        if self.constraint not in CONSTRAINT_FORMS:
            raise ValueError(f"constraint must be one of {CONSTRAINT_FORMS}, got {self.constraint!r}")
        if isinstance(self.solver, str) and self.solver not in qp_solver_names():
            raise ValueError(f"solver {self.solver!r} is unknown; known: {', '.join(qp_solver_names())}")
        check_number("obstacle_slots", self.obstacle_slots, integer=True, at_least=1)
        self.min_slots = check_slots("min_slots", self.min_slots)
        for kind in self.min_slots:
            obstacle_kind(kind)  # an unknown kind: one line naming the known ones
        if not isinstance(self.solver_options, dict):
            raise ValueError(f"solver_options must be a dict, got {self.solver_options!r}")
        if not isinstance(self.state_margins, dict):
            raise ValueError(f"state_margins must be a dict of state name: margin, got {self.state_margins!r}")
        for name, m in self.state_margins.items():
            check_number(f"state_margins.{name}", m, at_least=0)
        if self.formulation is not None and self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {self.formulation!r}")


def task_settings(system, options: Optional[dict] = None,
                  base: Optional[MPCSettings] = None) -> MPCSettings:
    """The MPC settings of a task: ``base`` (default ``MPCSettings()``) with the system's
    declared defaults (``System.mpc_defaults``) and then ``options`` (a scenario's ``"mpc"``
    object, with the command line's ``--mpc`` merged in) applied on top, each checked by
    ``check_mpc_options``."""
    chosen = {**check_mpc_options(f"system {system.name!r} mpc_defaults",
                                  dict(getattr(system, "mpc_defaults", {}))),
              **check_mpc_options("mpc", dict(options or {}))}
    return replace(base or MPCSettings(), **chosen)
