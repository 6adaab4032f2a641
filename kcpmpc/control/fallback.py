"""The MPC's fallback when no acceptable solution exists: a braking manoeuvre, checked.

A failed control step (the QP or NLP failed, or its answer was not acceptable) never repeats a
stale plan's input: that input was planned for a state that is no longer the robot's, and once
the shifted plan runs out its last input (full speed, typically) would be repeated for good.
Instead ``BrakingFallback.plan`` computes, at every failed step from the measured state, up to
three candidate manoeuvres over the MPC's horizon:

* ``brake``: from the last applied input (the last good plan's, or the braking already under
  way) toward the system's stop input (``System.stop_input`` at each predicted state) at a
  bounded rate: each input moves by at most (u_upper - u_lower) dt / ``brake_time`` per step
  (and at most its declared rate limit times dt, ``System.input_rate_bounds``), and stays within
  the input bounds;
* ``shift``: the plan applied last (the last good solution's inputs, or the fallback's own
  manoeuvre of the step before) shifted by one step, kept up to the last input from which the
  braking above reaches the stop input by the horizon's end, then that braking: the standard
  recursive-feasibility candidate of MPC (Mayne et al., "Constrained model predictive control:
  stability and optimality", Automatica 36, 2000: the shifted optimal sequence with a terminal
  control law, here the braking to rest). It ends at rest within the horizon, so its check
  covers its whole stopping distance, as the braking manoeuvre's does. The last good plan was
  solved with the obstacles' predicted motion, so it swerves round a mover where braking would
  stop in its way; over consecutive failed steps its kept part runs out and it is the braking;
* ``stop``: the system's stop input at once (the hardest stop the bounds allow).

All are rolled out together, as one batch, with the system's own equations (the model's lifted
rollout for a system without them; a system written as ``System.dynamics`` with a stop input that
does not depend on the state is rolled out by one evaluation of its ``System.casadi_step``
accumulated over the horizon and mapped over the candidates, ``_BatchRollout``; with a
state-dependent stop input written in the math namespace, ``System.stop_law`` (a car's), each
braking input is computed at its predicted state inside one such evaluation, ``_BrakingRollout``;
with any other it is stepped on its components directly, without ``System.step``'s per-call
checks) from the measured state, and
checked in one evaluation against the tightened constraints: the predicted positions of all,
(B, N, 2), keep a signed distance of at least the margin Delta_k (plus the robot's radius) from
every obstacle at its predicted position (per obstacle kind, the kind's ``stacked_distance`` over
every step and obstacle at once), and stay in the workspace. The first that passes is applied,
in the order brake, shift, stop after a failed solve (``plan``'s ``late`` False), and shift,
brake, stop after a missed deadline (``late``: the last plan was good and is one step old; its
next input is what it planned, where braking at every miss would slow a robot on a busy
computer to a crawl); if none passes, the one with the largest smallest clearance is (logged).
A shifted plan equal to the braking or the stop is that one. The policy for "no plan
yet" (the first step failed, or every step so far) is the braking and the stop from the input
the MPC starts with (zero: no motion for a velocity-controlled robot, no acceleration for a car),
so the robot brakes or stands; the step's ``fallback`` says which ran.

Escapes: when none of the three keeps the tightened constraints (a mover coming at a robot that
stands, or one left within the margin), a few precomputed escape inputs (every combination of
each input's bounds and no motion, ``BrakingFallback.escape_inputs``), each approached at the
braking rate, held and then braked from, are rolled out and checked in one more batch, and the
candidate with the largest smallest clearance of all is applied (``Fallback.ESCAPE`` when it is
an escape). A robot at rest beside an obstacle coming at it moves out of its way instead of
waiting to be hit.

``SolveCost`` is the deadline's model of a capped solve's time: the iteration cap the MPC gives
a back-end so that its solve ends within what is left of the budget (``MPC``'s ``_cap``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

import casadi as ca
import numpy as np

from ..core import Fallback
from .compiled import buffered

__all__ = ["BrakingFallback", "FallbackPlan", "SolveCost", "system_rollout"]


@dataclass(frozen=True)
class FallbackPlan:
    """A fallback manoeuvre: ``kind`` (``Fallback.BRAKE``, ``SHIFT`` or ``STOP``), its inputs
    (N, n_u), predicted positions (N + 1, 2, the current one first), its smallest clearance
    beyond the margin over the horizon (>= 0: it keeps the tightened constraints) and whether it
    does."""

    kind: Fallback
    inputs: np.ndarray
    positions: np.ndarray
    clearance: float

    @property
    def safe(self) -> bool:
        return bool(self.clearance >= 0.0)


def system_rollout(system, model) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``rollout(x, U) -> (len(U) + 1, n_x)``: the states under inputs U by the system's own
    equations (``System.step``), or by the model's lifted rollout for a system without them."""
    if system.has_dynamics:
        def rollout(x, U):
            X = [np.asarray(x, dtype=float)]
            for u in U:
                X.append(np.asarray(system.step(X[-1], u), dtype=float))
            return np.array(X)
        return rollout
    return lambda x, U: model.rollout_batch(np.asarray(x, float)[None], np.asarray(U, float)[None])[0]


class BrakingFallback:
    """The braking manoeuvre of a system (see the module), over ``horizon`` steps.

    ``clearance(positions (B, N, 2), times (N,), headings (B, N) or None) -> (B, N)`` gives the
    signed distance beyond the robot's radius (a long robot: its footprint's, at the predicted
    heading) of each predicted position to the obstacles (and the workspace boundary) at the
    time it is reached; ``rollout(x, U) -> (N + 1, n_x)`` predicts the states."""

    def __init__(self, system, horizon: int, brake_time: float,
                 rollout: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.system = system
        self.N = int(horizon)
        span = np.asarray(system.u_upper, float) - np.asarray(system.u_lower, float)
        self.rate = np.minimum(np.where(np.isfinite(span), span, 1.0) * system.dt
                               / max(float(brake_time), system.dt), system.input_rate_bounds())
        self.rollout = rollout
        # 1 / rate (0 for an unbounded rate; a huge step count for none: an input that cannot move)
        self._per_rate = np.where(self.rate > 0, 1.0 / np.maximum(self.rate, 1e-300), 1e300)
        self._kept = np.arange(self.N)                            # inputs kept before braking
        self._braking_steps = np.arange(1, self.N + 1)[:, None] * self.rate  # k rate, k = 1..N
        i, j = system.position_indices   # a slice (a view, not a copy) where they are adjacent
        self._pos = slice(i, i + 2) if j == i + 1 else [i, j]
        self._heading = system.heading_index
        self._step = system.batch_step()
        # the base class's stop input does not depend on the state: computed once per plan
        self._constant_stop = not system.state_dependent_stop
        self._batch = _BatchRollout.of(system, self.N) if self._step is not None and \
            self._constant_stop else None
        # a state-dependent stop input written in the math namespace: the braking in one evaluation
        self._closed_loop = None if self._step is None or self._constant_stop else \
            _BrakingRollout.of(system, self.N, self.rate)
        self.escape_inputs, self.escape_hold = self._escapes(span)

    def _escapes(self, span: np.ndarray) -> Tuple[np.ndarray, int]:
        """The escape inputs (E, n_u): every combination of each input's lower bound, no motion
        (0, within the bounds) and upper bound (the finite ones), less no motion itself; and how
        many steps an escape holds its input before braking: the horizon less the braking
        steps that reach the stop input from anywhere within the bounds (none when that leaves
        no step: then there are no escapes)."""
        system, n_u = self.system, self.system.n_u
        lo, hi = np.asarray(system.u_lower, float), np.asarray(system.u_upper, float)
        rest = system.clip_input(np.zeros(n_u))
        levels = [np.unique([v for v in (lo[i], rest[i], hi[i]) if np.isfinite(v)]) for i in range(n_u)]
        grid = np.stack(np.meshgrid(*levels, indexing="ij"), axis=-1).reshape(-1, n_u)
        grid = grid[np.abs(grid - rest).max(axis=1) > 0]
        finite = np.isfinite(span)
        need = int(np.ceil(np.max(span[finite] * self._per_rate[finite], initial=0.0) - 1e-9))
        hold = self.N - need
        if hold < 1 or not len(grid):
            return np.zeros((0, n_u)), 0
        return grid, hold

    @property
    def uses_one_evaluation(self) -> bool:
        """Whether the candidates are rolled out by one CasADi evaluation (a state-independent
        stop input, or a state-dependent one written as ``System.stop_law``), not stepped."""
        return self._batch is not None or self._closed_loop is not None

    def stop_input(self, x: np.ndarray) -> np.ndarray:
        """``System.stop_input``, or no motion clipped to the bounds when it is not finite."""
        try:
            u = np.asarray(self.system.stop_input(x), dtype=float)
        except (ValueError, TypeError, ArithmeticError):
            u = np.full(self.system.n_u, np.nan)
        if u.shape != (self.system.n_u,) or not np.all(np.isfinite(u)):
            u = self.system.clip_input(np.zeros(self.system.n_u))
        return u

    def _candidates(self, x: np.ndarray, u_prev: np.ndarray,
                    previous: Optional[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
        """The inputs (B, N, n_u) and states (B, N + 1, n_x) of the braking manoeuvre (first),
        the stop (second) and, given ``previous``, the shifted plan (third), rolled out together.
        The braking moves each input toward the stop input at the predicted state (e.g. a car's
        speed) by at most ``rate`` a step; the shifted plan is ``previous[1:]`` up to the last
        step from which that braking reaches the stop input by the horizon's end, then braking
        (``_shift_length``)."""
        N, n_u = self.N, self.system.n_u
        stop = self.stop_input(x)
        U = np.empty((2 if previous is None else 3, N, n_u))
        U[1] = stop
        brakes = np.zeros((len(U), N), dtype=bool)   # the inputs braking at their predicted state
        brakes[0] = True
        m = 0
        if previous is not None:
            m = self._shift_length(u_prev, previous, stop)
            U[2, :m] = previous[1:m + 1]
            brakes[2, m:] = True
        u = np.asarray(u_prev, float)
        if self._constant_stop:  # the braking in closed form: an input moved toward the stop
            k = self._braking_steps
            U[0] = self._toward(u, stop, k)
            if previous is not None:
                U[2, m:] = self._toward(U[2, m - 1] if m else u, stop, k[:N - m])
        return self._roll(x, u, U, brakes)

    def _escape_candidates(self, x: np.ndarray, u_prev: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """The inputs (E, N, n_u) and states (E, N + 1, n_x) of the escape manoeuvres: from
        ``u_prev`` toward each escape input (``escape_inputs``) by at most ``rate`` a step for
        ``escape_hold`` steps, then braking toward the stop input as the braking manoeuvre does,
        rolled out together. The hold leaves the braking the steps it needs from anywhere
        within the input bounds, so each ends at rest within the horizon (a constant stop input)."""
        E, N, h = len(self.escape_inputs), self.N, self.escape_hold
        u = np.asarray(u_prev, float)
        k = self._braking_steps
        U = np.zeros((E, N, self.system.n_u))
        U[:, :h] = self._toward(u, self.escape_inputs[:, None], k[:h])
        brakes = np.zeros((E, N), dtype=bool)
        brakes[:, h:] = True
        if self._constant_stop:
            U[:, h:] = self._toward(U[:, h - 1:h], self.stop_input(x), k[:N - h])
        return self._roll(x, u, U, brakes)

    def _roll(self, x: np.ndarray, u_prev: np.ndarray, U: np.ndarray,
              brakes: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Candidates' inputs U (B, N, n_u) and states (B, N + 1, n_x) from ``x``: where
        ``brakes`` (B, N) and the stop input depends on the state, the input is the one before
        it (``u_prev`` first) moved toward the stop input at the predicted state (filled into
        U); the other inputs are U's. One CasADi evaluation where the system allows it
        (``uses_one_evaluation``), else stepped (the system's batch step, or ``rollout``)."""
        if self._batch is not None:  # the inputs are known: every candidate in one evaluation
            return U, self._batch(x, U)
        if self._closed_loop is not None:  # each braking input at its predicted state, in one evaluation
            return self._closed_loop(x, u_prev, U, brakes)
        B, N = len(U), self.N
        braking = not self._constant_stop
        if self._step is None and not braking:  # a system with its own step, or a model's rollout
            return U, np.array([self.rollout(x, Ub) for Ub in U])
        X = np.empty((B, N + 1, len(x)))
        X[:, 0] = x
        for k in range(N):
            if braking:  # each braking input at its predicted state
                for i in np.flatnonzero(brakes[:, k]):
                    U[i, k] = self._toward(U[i, k - 1] if k else u_prev, self.stop_input(X[i, k]))
            if self._step is None:
                for j in range(B):
                    X[j, k + 1] = self.rollout(X[j, k], U[j, k][None])[-1]
            else:
                self._step(X[:, k], U[:, k], X[:, k + 1])
        return U, X

    def _shift_length(self, u_prev: np.ndarray, previous: np.ndarray, stop: np.ndarray) -> int:
        """How many of the shifted plan's inputs ``previous[1:]`` the shifted candidate keeps:
        the most, m, such that braking from the last kept one (``u_prev`` for none) reaches the
        stop input (at the current state) within the N - m steps left, each input moving by at
        most ``rate`` a step. The candidate then ends at rest within the horizon, so its check
        covers its whole stopping distance, as the braking manoeuvre's does."""
        # (N, n_u): braking steps from each start, u_prev then previous[1:]
        steps = np.abs(stop - previous) * self._per_rate
        steps[0] = np.abs(stop - u_prev) * self._per_rate
        need = np.ceil(steps.max(axis=1) - 1e-9)
        fits = np.flatnonzero(self._kept + need <= self.N)
        return int(fits[-1]) if fits.size else 0

    def _toward(self, u: np.ndarray, stop: np.ndarray, most: Optional[np.ndarray] = None) -> np.ndarray:
        """``u`` moved toward ``stop`` by at most ``most`` (default ``rate``: one braking step;
        (K, n_u) rows: K steps at once), within the input bounds."""
        most = self.rate if most is None else most
        step = np.minimum(np.maximum(stop - u, -most), most)  # np.clip's wrapper costs more
        return np.minimum(np.maximum(u + step, self.system.u_lower), self.system.u_upper)

    def plan(self, x: np.ndarray, u_prev: np.ndarray, margin: np.ndarray,
             clearance: Callable[[np.ndarray, np.ndarray, Optional[np.ndarray]], np.ndarray],
             lead: np.ndarray, previous: Optional[np.ndarray] = None, late: bool = False
             ) -> Tuple[FallbackPlan, Tuple[FallbackPlan, ...]]:
        """The manoeuvre to apply and every candidate, in the order of preference: brake, the
        shifted ``previous`` plan (the inputs (N, n_u) of the plan applied last, a solution's or a
        fallback's; None: no such candidate), stop; with ``late`` (the step missed its deadline)
        the shifted plan first. The first that keeps the tightened constraints is applied; if
        none does, the escapes (``_escape_candidates``) are rolled out and checked too, and the
        candidate with the largest smallest clearance of all is applied (the earlier on a tie):
        an escape that keeps the constraints, or the least unsafe. ``clearance(positions (B, N,
        2), lead, headings (B, N) or None) -> (B, N)`` checks a batch at once (a long robot's
        discs at the predicted headings)."""
        if previous is not None:
            previous = np.asarray(previous, float)
            if previous.shape != (self.N, self.system.n_u) or not np.isfinite(previous).all():
                previous = None
        U, X = self._candidates(x, u_prev, previous)
        P, worst = self._judged(X, margin, clearance, lead)
        # braking that is the stop input at once (already at it: no plan yet, a standing robot)
        # is the stop; a shifted plan that is the braking or the stop is that one
        brake = [] if _same(U[0], U[1]) else [0]
        shift = [2 for _ in U[2:] if not (_same(U[2], U[0]) or _same(U[2], U[1]))]
        rows = (shift + brake if late else brake + shift) + [1]
        plans = [FallbackPlan(_KINDS[i], U[i], P[i], float(worst[i])) for i in rows]
        safe = [j for j, i in enumerate(rows) if worst[i] >= 0.0]
        if safe:
            return plans[safe[0]], tuple(plans)
        if len(self.escape_inputs):  # none keeps the rows: the escapes too, the best of all applied
            Ue, Xe = self._escape_candidates(x, u_prev)
            Pe, we = self._judged(Xe, margin, clearance, lead)
            plans += [FallbackPlan(Fallback.ESCAPE, Ue[i], Pe[i], float(we[i])) for i in range(len(Ue))]
        best = max(range(len(plans)), key=lambda j: plans[j].clearance)  # max: the first on a tie
        return plans[best], tuple(plans)

    def _judged(self, X: np.ndarray, margin: np.ndarray, clearance: Callable, lead: np.ndarray
                ) -> Tuple[np.ndarray, np.ndarray]:
        """Candidates' positions (B, N + 1, 2) from their states X and each one's smallest
        clearance beyond the margin over steps 1..N (-inf for a non-finite rollout): (B,)."""
        P = X[:, :, self._pos]
        headings = None if self._heading is None else X[:, 1:, self._heading]
        c = np.asarray(clearance(P[:, 1:], lead, headings), float) - margin
        finite = np.isfinite(P).all(axis=(1, 2))
        return P, np.where(finite, c.min(axis=1), -np.inf)


class SolveCost:
    """The deadline's model of a capped solve's time, from the run's solves (``update``: each
    solve's time and iterations; the MPC gives the process's CPU time of the solve, so the time
    other processes hold the CPU, which is not the solve's cost, does not enter). A solve of n
    iterations takes c0 + c1 n (a fixed cost and one per iteration, both >= 0, unknown); with T
    and n_mean the moving averages of the time and the iterations, c0 + c1 n <= T for
    n <= n_mean and <= n T / n_mean beyond, whatever the split. So ``iterations_within(ms)``
    caps at the most iterations n with max(T, n T / n_mean) <= ms, and refuses when a solve of
    the usual length does not fit: an iteration count from the moving average of the time per
    iteration alone leaves out the fixed cost, so a solve capped at a few iterations overran its
    cap.

    The averages start at ``ms`` and ``iterations`` (a prior for the caps before any solve).
    The first 1 / ``gain`` solves set them as their plain mean, so the prior is gone after the
    first solve and the first, cold, solve's weight falls as the others come in. After them, a
    time more than twice T (a solve slowed by cold caches) enters the average as twice T, so one
    outlier does not make the next solves look dear, while a lasting change of the cost is
    followed within a few solves.

    The average moves only with the solves that run, so each refusal takes ``gain`` off the time
    the next fit is judged by (``discount``, T's factor, not T itself; it ends with the next
    solve): a solve whose usual length just misses the room is tried again after a few refusals,
    rather than refused for good. The discount stops at ``floor``: a solve is tried in a room of
    at least half its usual time (which undoes up to seven outliers, each raising T by at most
    ``gain``: 1.1^7 < 2), never in a room far shorter than any solve takes."""

    floor = 0.5

    def __init__(self, ms: float = 0.02, iterations: float = 1.0, gain: float = 0.1):
        self.ms, self.iterations, self.gain = float(ms), float(iterations), float(gain)
        self.discount = 1.0
        self.solves = 0

    def update(self, ms: float, iterations: int) -> None:
        """One solve's time (ms) and iterations (> 0); the refusals' discount ends."""
        self.solves += 1
        g = max(self.gain, 1.0 / self.solves)
        if g == self.gain:  # past the plain mean of the first solves
            ms = min(ms, 2.0 * self.ms)
        self.ms += g * (ms - self.ms)
        self.iterations += g * (iterations - self.iterations)
        self.discount = 1.0

    def iterations_within(self, ms: float) -> Optional[int]:
        """The iteration cap of a solve that is to end within ``ms``, or None when not even a
        solve of the usual length, T times ``discount``, fits (``discount`` then shrinks by
        ``gain``)."""
        usual = self.ms * self.discount
        if ms < usual:
            self.discount = max(self.discount * (1.0 - self.gain), self.floor)
            return None
        return max(1, int(ms * self.iterations / usual))


class _BatchRollout:
    """``rollout(x (n_x,), U (B, N, n_u)) -> (B, N + 1, n_x)``: B input sequences from one state
    by the system's ``casadi_step`` accumulated over N steps (``Function.mapaccum``) and mapped
    over B (``Function.map``), evaluated into numpy buffers (``Function.buffer``: no conversion
    per call). The same Euler steps as ``System.batch_step``'s; ``of`` checks that they agree."""

    def __init__(self, system, horizon: int):
        self.n_x, self.N = system.n_x, int(horizon)
        self._accumulated = system.casadi_step().mapaccum(self.N)
        self._maps: Dict[int, tuple] = {}

    @classmethod
    def of(cls, system, horizon: int) -> Optional["_BatchRollout"]:
        """The rollout of ``system``, or None when its dynamics do not build as CasADi
        expressions or the built steps differ from ``System.batch_step``'s at a test point."""
        try:
            roll = cls(system, horizon)
            rng = np.random.default_rng(0)
            lo, hi = system.sample_lower, system.sample_upper
            x = rng.uniform(np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0))
            u_lo, u_hi = np.asarray(system.u_lower, float), np.asarray(system.u_upper, float)
            U = rng.uniform(np.where(np.isfinite(u_lo), u_lo, -1.0), np.where(np.isfinite(u_hi), u_hi, 1.0),
                            size=(2, roll.N, system.n_u))
            got = roll(x, U)
        except Exception:  # a dynamics written with numpy calls, not the math namespace
            return None
        want = np.empty_like(got)
        want[:, 0] = x
        step = system.batch_step()
        for k in range(roll.N):
            step(want[:, k], U[:, k], want[:, k + 1])
        return roll if np.allclose(got, want, rtol=1e-9, atol=1e-9) else None

    def __call__(self, x: np.ndarray, U: np.ndarray) -> np.ndarray:
        B = len(U)
        if B not in self._maps:
            (x0, u), (out,), evaluate, buf = buffered(self._accumulated.map(B))
            self._maps[B] = (buf, evaluate, x0, u, out)
        _, evaluate, x0, u, out = self._maps[B]
        x0.reshape(B, self.n_x)[:] = x      # column-major (n_x, B): the state once per candidate
        u[:] = U.ravel()                    # (n_u, B N) column-major: candidate, step, input
        evaluate()
        X = np.empty((B, self.N + 1, self.n_x))
        X[:, 0] = x
        X[:, 1:] = out.reshape(B, self.N, self.n_x)
        return X


class _BrakingRollout:
    """``rollout(x (n_x,), u_prev (n_u,), U (B, N, n_u), brakes (B, N)) -> (U, X (B, N + 1, n_x))``:
    B candidates from one state, each step's input ``U[b, k]`` as given, or where ``brakes[b, k]``
    the input before it (``u_prev`` at k = 0) moved toward the system's stop input at the step's
    state (``System.casadi_stop``) by at most ``rate``, within the bounds (``BrakingFallback._toward``);
    then the system's step. One CasADi function: the step accumulated over N steps
    (``Function.mapaccum``, carrying the state and the last input) and mapped over B
    (``Function.map``), evaluated into numpy buffers (``compiled.buffered``); ``U`` is filled
    with the inputs applied. ``of`` checks it against the same law stepped in numpy."""

    def __init__(self, system, horizon: int, rate: np.ndarray):
        stop, step = system.casadi_stop(), system.casadi_step()
        n_x, n_u = self.n_x, self.n_u = system.n_x, system.n_u
        self.N = int(horizon)
        carry, given, brake = ca.SX.sym("xu", n_x + n_u), ca.SX.sym("u", n_u), ca.SX.sym("brake")
        x, last = carry[:n_x], carry[n_x:]
        lo, hi, r = (ca.DM(np.asarray(v, float)) for v in (system.u_lower, system.u_upper, rate))
        toward = ca.fmin(ca.fmax(last + ca.fmin(ca.fmax(stop(x) - last, -r), r), lo), hi)
        u = ca.if_else(brake, toward, given)
        one = ca.Function("brake_step", [carry, given, brake], [ca.vertcat(step(x, u), u)])
        self._accumulated = one.mapaccum(self.N)
        self._maps: Dict[int, tuple] = {}

    @classmethod
    def of(cls, system, horizon: int, rate: np.ndarray) -> Optional["_BrakingRollout"]:
        """The rollout of ``system``, or None when it has no ``stop_law``, its dynamics do not
        build as CasADi expressions, or the built law differs at a test point from the same law
        stepped in numpy (``System.stop_input``, ``System.batch_step``)."""
        try:
            if system.casadi_stop() is None:
                return None
            roll = cls(system, horizon, rate)
            rng = np.random.default_rng(0)
            finite = lambda lo, hi, **kw: rng.uniform(np.where(np.isfinite(lo), lo, -1.0),  # noqa: E731
                                                      np.where(np.isfinite(hi), hi, 1.0), **kw)
            x = finite(system.sample_lower, system.sample_upper)
            u_lo, u_hi = np.asarray(system.u_lower, float), np.asarray(system.u_upper, float)
            u_prev = finite(u_lo, u_hi)
            U = finite(u_lo, u_hi, size=(2, roll.N, system.n_u))
            brakes = np.zeros((2, roll.N), dtype=bool)
            brakes[0], brakes[1, roll.N // 2:] = True, True
            got_u, got = roll(x, u_prev, U.copy(), brakes)
        except Exception:  # a dynamics or stop law written with numpy calls, not the math namespace
            return None
        want, want_u = np.empty_like(got), U.copy()
        want[:, 0] = x
        step = system.batch_step()
        for k in range(roll.N):
            for b in np.flatnonzero(brakes[:, k]):
                last = want_u[b, k - 1] if k else u_prev
                move = np.clip(system.stop_input(want[b, k]) - last, -rate, rate)
                want_u[b, k] = np.clip(last + move, u_lo, u_hi)
            step(want[:, k], want_u[:, k], want[:, k + 1])
        same = np.allclose(got, want, rtol=1e-9, atol=1e-9) and np.allclose(got_u, want_u, rtol=1e-9, atol=1e-9)
        return roll if same else None

    def __call__(self, x: np.ndarray, u_prev: np.ndarray, U: np.ndarray,
                 brakes: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        B, n_x, n_u = len(U), self.n_x, self.n_u
        if B not in self._maps:
            self._maps[B] = buffered(self._accumulated.map(B))
        (carry, given, brake), (out,), evaluate, _ = self._maps[B]
        start = carry.reshape(B, n_x + n_u)   # column-major (n_x + n_u, B): one column a candidate
        start[:, :n_x], start[:, n_x:] = x, u_prev
        given[:] = U.ravel()                  # (n_u, B N) column-major: candidate, step, input
        brake[:] = brakes.ravel()
        evaluate()
        steps = out.reshape(B, self.N, n_x + n_u)
        X = np.empty((B, self.N + 1, n_x))
        X[:, 0] = x
        X[:, 1:] = steps[:, :, :n_x]
        U[:] = steps[:, :, n_x:]
        return U, X


_KINDS = (Fallback.BRAKE, Fallback.STOP, Fallback.SHIFT)  # the candidates' rows in _candidates


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """np.allclose(a, b), cheaper."""
    return bool((np.abs(a - b) <= 1e-8 + 1e-5 * np.abs(b)).all())
