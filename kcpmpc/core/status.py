"""The one vocabulary of outcomes of a control step and of a QP back-end (``Status``).

It sits in the core layer because everything above speaks it: a QP back-end's result
(``kcpmpc.control.qp``), an MPC step (``kcpmpc.control.mpc``), any controller's ``ControlStep``
(``kcpmpc.core.protocols``) and the closed loop's termination (``kcpmpc.loop.closedloop``).
"""
from __future__ import annotations

import enum

__all__ = ["Status", "Fallback"]


class Status(str, enum.Enum):
    """The one vocabulary of outcomes, for a QP back-end's result, an MPC step and any
    controller's step (``kcpmpc.core.protocols.ControlStep``).

    A back-end returns ``SOLVED``, ``SOLVED_INACCURATE`` or one of the ``FALLBACK_*`` reasons; on
    any of the latter the MPC applies its fallback input and the step carries that status. The
    MPC adds ``FALLBACK_NAN_INPUT`` (a non-finite state or reference), ``FALLBACK_REJECTED`` (the
    back-end's answer failed the MPC's own check of its rows, ``kcpmpc.control.answer``),
    ``FALLBACK_DEADLINE`` (the step's ``deadline_ms`` ran out before an answer) and ``STOP_INFINITE_MARGIN``
    (the margin is infinite: the stop input, not a failure) and ``SOLVED_RELAXED`` (solved with
    a slack active: a constraint was relaxed, the result JSON counts such steps). Members compare equal to their
    string values (``Status.SOLVED == "solved"``) and are written as them in JSON. A controller
    without a solver reports ``SOLVED``; a failed step (``failed``) is counted in
    ``RunResult.solver_failures``.
    """

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    SOLVED_RELAXED = "solved_relaxed"
    FALLBACK_INFEASIBLE = "fallback_infeasible"
    FALLBACK_MAX_ITER = "fallback_max_iter"
    FALLBACK_NUMERICAL = "fallback_numerical"
    FALLBACK_NAN_INPUT = "fallback_nan_input"
    FALLBACK_REJECTED = "fallback_rejected"
    FALLBACK_DEADLINE = "fallback_deadline"
    STOP_INFINITE_MARGIN = "stop_infinite_margin"

    @property
    def ok(self) -> bool:
        return self in (Status.SOLVED, Status.SOLVED_INACCURATE, Status.SOLVED_RELAXED)

    @property
    def failed(self) -> bool:
        return self.value.startswith("fallback_")

    def __str__(self) -> str:
        return self.value


class Fallback(str, enum.Enum):
    """Which fallback a control step ran (``kcpmpc.control.fallback``): ``NONE`` (the solution
    was applied), ``BRAKE`` (the rate-limited braking manoeuvre toward the stop input),
    ``SHIFT`` (the last applied plan shifted by one step, its tail braking), ``STOP`` (the
    stop input at once) or ``ESCAPE`` (none of those keeps the tightened constraints: the
    precomputed escape input that keeps them best, held, then braking). The step's ``Status``
    says why it fell back."""

    NONE = "none"
    BRAKE = "brake"
    STOP = "stop"
    SHIFT = "shift"
    ESCAPE = "escape"

    def __str__(self) -> str:
        return self.value
