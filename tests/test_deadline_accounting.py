"""Every control step that ends after its deadline is a counted miss with a cause, judged on the
clock the deadline counts on (``MPCController.step``); no wall-clock thresholds: the deadlines
are either far beyond any step or below any."""
from types import SimpleNamespace

import numpy as np
import pytest

from kcpmpc.control.controllers import MPCController
from kcpmpc.core import Status
from kcpmpc.core.protocols import Observation
from kcpmpc.planning.reference import TargetOnlyReference
from kcpmpc.world.systems import Unicycle


class _FakeMPC:
    """An MPC step with given parts (ms) and, optionally, the MPC's own deadline cause."""

    def __init__(self, deadline_ms, solve_ms, cause=None):
        self.settings = SimpleNamespace(deadline_ms=deadline_ms)
        self.delta, self.failures = np.zeros(10), 0
        self.solve_ms, self.cause = solve_ms, cause

    def step(self, x, waypoint, t, obstacles=None, started=None, **kw):
        status = Status.FALLBACK_DEADLINE if self.cause else Status.SOLVED
        return SimpleNamespace(u=np.zeros(2), status=status, plan=None, slack_active=False,
                               setup_ms=0.0, solve_ms=self.solve_ms, total_ms=self.solve_ms,
                               deadline_cause=self.cause)


def _step(mpc):
    ctrl = MPCController(mpc, TargetOnlyReference(), Unicycle())
    return ctrl.step(Observation(0.0, np.zeros(3), [], np.array([1.0, 0.0])))


@pytest.mark.parametrize("solve_ms, want", [(5.0, "solve"), (0.0, "finish")])
def test_an_input_applied_after_the_deadline_is_a_miss_with_its_cause(solve_ms, want):
    # 1e-9 ms: every step ends after it; a solve that ran past it is "solve", else "finish"
    step = _step(_FakeMPC(1e-9, solve_ms))
    assert step.status == Status.SOLVED and step.deadline_cause == want
    t = step.timing
    assert 0 <= t["reference"] <= t["mpc_start"] <= t["step"]


def test_a_step_within_its_deadline_or_without_one_is_no_miss_and_the_mpcs_cause_is_kept():
    assert _step(_FakeMPC(1e9, 5.0)).deadline_cause is None
    assert _step(_FakeMPC(None, 5.0)).deadline_cause is None
    assert _step(_FakeMPC(1e-9, 0.0, cause="reference")).deadline_cause == "reference"
