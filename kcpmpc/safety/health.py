"""Runtime monitoring of a calibration: are the online one-step errors still the calibrated ones?

A conformal quantile Q at confidence 1 - alpha covers a fresh score with probability >= 1 - alpha
when the fresh score is exchangeable with the calibration scores (Proposition 1). Deployment
under the calibration's conditions gives such scores, so a miss (score > Q) has probability at
most alpha and the misses M among the last w scores are stochastically at most Binomial(w,
alpha). ``CalibrationHealth`` counts them over a sliding window and reports a **shift** when the
one-sided binomial test rejects that bound: p = P(Binomial(w, alpha) >= M) < ``level``, checked
after every score (the test is exact for any w: at alpha = 0.02 and the default level, two misses
in the first two scores, 4 in 20, 8 in 100 are a shift). The level is per check; the
checks of a run of T steps overlap, so the chance of a false report in the whole run is at most
T * level (union bound; 0.1 for T = 100 at the default 1e-3, far less in practice because
overlapping windows are strongly dependent).

``ShiftGuard`` is the closed loop's online margin (``kcpmpc.loop.OnlineMargin``) around the
deployed margin: it feeds every one-step position error to the health monitor and, once a shift
is reported, acts as told: ``warn`` logs it and keeps the margin, ``stop`` makes the margin
infinite (the controller brakes to a stop, status ``stop_infinite_margin``; against moving
obstacles braking is not always safe), ``adapt`` switches on adaptive conformal inference
(``AdaptiveConformal``, Gibbs & Candes 2021) over the run's own scores (the window's, the
shifted ones) and deploys max(deployed margin, L Q_t + eps): never less than the calibrated
margin. Where ACI's quantile is infinite (fewer than (1 - alpha) / alpha scores since the shift,
or alpha_t <= 0) the largest score of the window stands for it (the conformal quantile of n
scores at level n / (n + 1)): the margin grows with the shifted errors at once and stays finite,
so the robot keeps avoiding moving obstacles instead of braking in their way.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any, Deque, Optional, Union

import numpy as np
from ..core import check_number
from ..core import names
from .conformal import EPS, AdaptiveConformal

__all__ = ["CalibrationHealth", "ShiftGuard", "SHIFT_ACTIONS", "HEALTH_WINDOW", "HEALTH_LEVEL"]

log = logging.getLogger(__name__)

SHIFT_ACTIONS = names.SHIFT_ACTIONS   # defined in kcpmpc.core.names for the parser
HEALTH_WINDOW = 100      # scores in the sliding window
HEALTH_LEVEL = 1e-3      # the binomial test's level per check


class CalibrationHealth:
    """Misses of the calibrated one-step quantile ``quantile`` (Q at 1 - ``alpha``) over the last
    ``window`` online scores, tested against Binomial(w, alpha) at ``level`` (module docstring).

    ``update(score) -> bool`` records one score (True: a miss); ``shift_detected`` and
    ``detected_at`` (the 0-based index of the score at which it was first reported) follow;
    ``report()`` is the result file's ``calibration_health``."""

    def __init__(self, quantile: float, alpha: float, window: int = HEALTH_WINDOW,
                 level: float = HEALTH_LEVEL):
        self.quantile = check_number("quantile", quantile, at_least=0)
        self.alpha = check_number("alpha", alpha, greater_than=0, less_than=1)
        self.window = check_number("window", window, integer=True, at_least=1)
        self.level = check_number("level", level, greater_than=0, less_than=1)
        self.recent: Deque[float] = deque(maxlen=self.window)
        self.misses: Deque[bool] = deque(maxlen=self.window)
        self.total_scores = 0
        self.total_misses = 0
        self.p_value = 1.0
        self.min_p_value = 1.0
        self.detected_at: Optional[int] = None

    @property
    def shift_detected(self) -> bool:
        return self.detected_at is not None

    def p_value_of(self, misses: int, n: int) -> float:
        """P(Binomial(n, alpha) >= misses): the one-sided binomial test's p-value."""
        from scipy.stats import binom   # here: scipy.stats costs a third of a second to import

        return 1.0 if misses <= 0 else float(binom.sf(misses - 1, n, self.alpha))

    def update(self, score: float) -> bool:
        """Record one online score; returns whether it missed the quantile."""
        score = check_number("score", score, at_least=0)
        miss = bool(score > self.quantile)
        self.recent.append(score)
        self.misses.append(miss)
        self.total_scores += 1
        self.total_misses += miss
        self.p_value = self.p_value_of(sum(self.misses), len(self.misses))
        self.min_p_value = min(self.min_p_value, self.p_value)
        if self.detected_at is None and self.p_value < self.level:
            self.detected_at = self.total_scores - 1
        return miss

    def report(self) -> dict:
        """The window's misses, its size and the misses expected under the calibration
        (alpha w), the test's p-value (now and the smallest seen), the totals, and whether (at
        which score) a shift was reported."""
        n = len(self.misses)
        return {"quantile": float(self.quantile), "alpha": float(self.alpha), "window": int(self.window),
                "level": float(self.level), "misses": int(sum(self.misses)), "scores": n,
                "expected": float(self.alpha * n), "p_value": float(self.p_value),
                "min_p_value": float(self.min_p_value), "total_misses": int(self.total_misses),
                "total_scores": int(self.total_scores), "miss_rate": (
                    float(self.total_misses / self.total_scores) if self.total_scores else None),
                "shift_detected": self.shift_detected, "detected_at_step": self.detected_at}


class ShiftGuard:
    """The deployed margin ``delta`` (a number, or one per horizon step) watched by ``health``;
    on a reported shift ``action`` (``SHIFT_ACTIONS``, module docstring) applies; ``gamma`` is the
    step size of ``adapt``'s adaptive margin; ``online`` an ``AdaptiveConformal`` that sets the
    margin from the first step (``--aci``), whatever the health."""

    def __init__(self, delta: Union[float, np.ndarray], health: CalibrationHealth, action: str = "warn",
                 gamma: float = 0.005,
                 online: Optional[AdaptiveConformal] = None, eps: float = EPS):
        if action not in SHIFT_ACTIONS:
            raise ValueError(f"on_shift: must be one of {', '.join(SHIFT_ACTIONS)}, got {action!r}")
        self.delta = delta
        self.health, self.action = health, action
        self.gamma = check_number("gamma", gamma, greater_than=0)
        self.online, self.eps = online, eps
        self.adapted = online is not None

    def margin(self) -> Any:
        """The margin of the next step (module docstring)."""
        shifted = self.health.shift_detected
        if shifted and self.action == "stop":
            return math.inf
        if self.online is None:
            return self.delta
        m = self.online.margin(eps=self.eps)
        if not (shifted and self.action == "adapt"):
            return m   # --aci's own margin
        if not math.isfinite(m):   # the largest recent score: the quantile at level n / (n + 1)
            m = max(self.health.recent) + self.eps
        return np.maximum(self.delta, m)

    def update(self, score: float) -> bool:
        """One online score: to the health monitor (and the adaptive margin once it runs); the
        first reported shift is logged and, with ``adapt``, starts the adaptive margin."""
        was = self.health.shift_detected
        miss = self.health.update(score)
        if self.online is not None:
            self.online.update(score)
        if self.health.shift_detected and not was:
            r = self.health.report()
            log.warning("calibration shift at step %d: %d of the last %d one-step errors exceeded "
                        "the calibrated quantile %.4g m (expected %.2g, binomial p = %.2g); %s",
                        r["detected_at_step"], r["misses"], r["scores"], r["quantile"], r["expected"],
                        r["p_value"], {"warn": "the margin is kept",
                                       "stop": "stopping the robot (infinite margin)",
                                       "adapt": "adapting the margin online (ACI)"}[self.action])
            if self.action == "adapt" and self.online is None:
                self.online = AdaptiveConformal(alpha=self.health.alpha, gamma=self.gamma,
                                                window=self.health.window).fit(
                    np.asarray(self.health.recent, dtype=float))
                self.adapted = True
        return miss

    def report(self) -> dict:
        """``CalibrationHealth.report`` with the action and whether the margin was adapted."""
        return {**self.health.report(), "on_shift": self.action, "adapted": bool(self.adapted)}
