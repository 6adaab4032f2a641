"""What an MPC step returns (``MPCStep``) and the QP of one step as a back-end gets it (``QPData``),
with the test of an active slack that both the step and the MPC's answer check use."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np
import scipy.sparse as sp

from ..core import Fallback, Status

__all__ = ["MPCStep", "QPData", "DEADLINE_CAUSES", "SLACK_ACTIVE", "slack_active"]

#: where a step's deadline ran out: the budget was spent when the MPC step began (its reference
#: generator took it), before the solve (parameters, data, the standstill probes), in the solve
DEADLINE_CAUSES = ("reference", "setup", "solve")
SLACK_ACTIVE = 2e-3  # metres: a slack above this counts as "needed" (twice the QP tolerance)


def slack_active(shared: float, slacks: np.ndarray) -> bool:
    """Whether the shared slack plus the largest of the steps' own slacks (all >= 0) exceed
    ``SLACK_ACTIVE``."""
    return shared + float(slacks.max(initial=0.0)) > SLACK_ACTIVE


@dataclass
class MPCStep:
    """What one control step returns. Times in milliseconds (``time.perf_counter``):
    ``setup_ms`` everything before the solver is entered (parameters, data evaluation, the
    back-end's ``update`` and warm start; a fallback before any setup: the time before it),
    ``solve_ms`` the solver call alone, ``total_ms`` the
    whole ``MPC.step`` (setup, solve and the plan read out of the solution). ``parts_ms`` splits a
    solved step's total into ``parameters`` (state checks, the parameter vector, the obstacle
    slots), ``data`` (the QP data function; 0 for the NLP), ``update`` (the back-end's update and
    warm start), ``solve`` and ``plan`` (inputs, plan and slacks read out); a fallback step's
    holds ``fallback``, the fallback's own time (its candidates rolled out and checked)."""

    u: np.ndarray
    plan: np.ndarray            # predicted positions (N + 1, 2), the current one first
    inputs: np.ndarray          # planned inputs (N, n_u)
    slack_shared: float         # eps_s, the slack of steps 2..N's rows
    slacks: np.ndarray          # each step's own slack (N,): the first step's eps_0, then zeros
    status: Status
    iterations: int
    setup_ms: float
    solve_ms: float
    total_ms: float
    parts_ms: dict = field(default_factory=dict)  # a solved step: the parts above; a fallback: "fallback"
    fallback: Fallback = Fallback.NONE  # which fallback ran (``kcpmpc.control.fallback``)
    deadline_cause: Optional[str] = None  # ``fallback_deadline``: one of DEADLINE_CAUSES

    @property
    def slack_active(self) -> bool:
        return slack_active(self.slack_shared, self.slacks)

    @property
    def failed(self) -> bool:
        return Status(self.status).failed


class QPData(NamedTuple):
    """The QP of one step as the back-end gets it: min 1/2 w'Pw + q'w s.t. l <= Aw <= u, with P
    the upper triangle (scipy CSC) and w = [vec(U), vec(Z), eps_s, eps_0]."""

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
