"""The car's braking fallback rolled out in one CasADi evaluation (``System.stop_law``): the same
candidates, inputs and choice as the braking stepped one input at a time at each predicted state,
and the braking law itself checked against ``System.stop_input`` and ``System.step``."""
import numpy as np
import pytest

from kcpmpc.control.fallback import BrakingFallback, system_rollout
from kcpmpc.core import Fallback
from kcpmpc.world.systems import KinematicBicycle


class _SteppedBicycle(KinematicBicycle):
    """The same car without its stop law in the math namespace: the fallback steps its braking
    in numpy, one input at a time."""

    def stop_law(self, x, m):
        return None

    def stop_input(self, x):  # the car's stop input written in numpy alone, an independent copy
        speed = float(np.asarray(x)[3])
        a = np.clip(-speed / self.dt, self.u_lower[0], self.u_upper[0]) if np.isfinite(speed) else 0.0
        return np.clip(np.array([a, 0.0]), self.u_lower, self.u_upper)


def test_the_cars_stop_input_from_its_stop_law_is_the_numpy_one():
    car, stepped = KinematicBicycle(), _SteppedBicycle()
    states = [*(x for x, _, _ in _cases(car, 10, 20, seed=5)), np.array([0.0, 0.0, 0.0, np.nan]),
              np.array([0.0, 0.0, 0.0, 0.05]), np.array([0.0, 0.0, 0.0, -1.0])]
    for x in states:
        np.testing.assert_array_equal(car.stop_input(x), stepped.stop_input(x))
    assert car.casadi_stop() is not None and stepped.casadi_stop() is None


def _cases(system, N, n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (rng.uniform(system.sample_lower, system.sample_upper),
               rng.uniform(system.u_lower, system.u_upper),
               rng.uniform(system.u_lower, system.u_upper, size=(N, system.n_u)))


@pytest.mark.parametrize("late", [False, True])
def test_the_cars_batched_braking_gives_the_stepped_braking_s_candidates_and_choice(late):
    N = 10
    car, stepped = KinematicBicycle(), _SteppedBicycle()
    batched = BrakingFallback(car, N, 1.0, system_rollout(car, None))
    reference = BrakingFallback(stepped, N, 1.0, system_rollout(stepped, None))
    assert batched.uses_one_evaluation and not reference.uses_one_evaluation
    lead = np.arange(1, N + 1) * car.dt
    # obstacles: a half-plane x >= 0.5 is blocked, so the choice varies over the cases
    wall = lambda P, lead, headings: 0.5 - P[..., 0]  # noqa: E731
    kinds = set()
    for x, u_prev, previous in _cases(car, N, 40, seed=7):
        for prev in (previous, None):
            got, got_all = batched.plan(x, u_prev, np.zeros(N), wall, lead, prev, late=late)
            want, want_all = reference.plan(x, u_prev, np.zeros(N), wall, lead, prev, late=late)
            assert [p.kind for p in got_all] == [p.kind for p in want_all] and got.kind == want.kind
            for g, w in zip(got_all, want_all):
                np.testing.assert_allclose(g.inputs, w.inputs, rtol=0, atol=1e-12)
                np.testing.assert_allclose(g.positions, w.positions, rtol=0, atol=1e-12)
                assert g.clearance == pytest.approx(w.clearance, abs=1e-12)
            kinds.add(got.kind)
    assert len(kinds) >= 2  # the cases exercise more than one choice


def test_the_cars_braking_moves_each_input_toward_the_stop_input_at_its_state():
    """Oracle: ``System.stop_input`` at each state reached by ``System.step``; every input moves
    toward it by at most the braking rate, within the bounds, and the braking ends at rest."""
    N = 30
    car = KinematicBicycle()
    fb = BrakingFallback(car, N, 1.0, system_rollout(car, None))
    free = lambda P, lead, headings: np.ones(P.shape[:-1])  # noqa: E731
    for x, u_prev, _ in _cases(car, N, 10, seed=11):
        _, plans = fb.plan(x, u_prev, np.zeros(N), free, np.arange(1, N + 1) * car.dt)
        brake = next(p for p in plans if p.kind == Fallback.BRAKE) if \
            any(p.kind == Fallback.BRAKE for p in plans) else None
        if brake is None:  # already at the stop input: the stop
            continue
        state, last = x, u_prev
        for k, u in enumerate(brake.inputs):
            stop = car.stop_input(state)
            want = np.clip(last + np.clip(stop - last, -fb.rate, fb.rate), car.u_lower, car.u_upper)
            np.testing.assert_allclose(u, want, rtol=0, atol=1e-12)
            state, last = car.step(state, u), u
            np.testing.assert_allclose(brake.positions[k + 1], state[:2], rtol=0, atol=1e-12)
        assert abs(state[3]) < 1e-9  # at rest by the horizon's end
