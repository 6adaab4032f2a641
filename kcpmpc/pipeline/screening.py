"""Screening of closed-loop calibration episodes: divergence found, reported and handled by rule.

A calibration episode *diverges* at step k when, from k on, the true state, the model's
one-step prediction or an i-step-ahead error of the window starting at k is not finite (a
model whose rollout overflows, a plant that returned NaN). ``screen_episodes`` applies one
documented rule to the per-episode arrays before any calibrator sees them:

* a diverged episode keeps its scores before step k and loses those from k on; it is reported
  (which episode, from which step, why: one log line each) and counted;
* if more than ``MAX_DIVERGED_FRACTION`` of the episodes diverge, the calibration is refused
  with one line (``ValueError``): the model is then not a model of the closed loop it would
  calibrate, and no margin computed from the rest would mean anything.

Leaving out the steps after a divergence is the exchangeability argument's exception: a
deployment run that diverged would not be protected by the margin either, and a deployment
whose model diverges is stopped by the MPC's own checks (a non-finite state or prediction is a
fallback). The rule is valid when divergence is rare, hence the refusal threshold.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["MAX_DIVERGED_FRACTION", "Divergence", "first_divergence", "screen_episodes"]

log = logging.getLogger(__name__)

#: the largest fraction of calibration episodes that may diverge before the calibration is refused
MAX_DIVERGED_FRACTION = 0.1


@dataclass(frozen=True)
class Divergence:
    """Episode ``episode`` diverged from step ``step`` because ``reason``."""

    episode: int
    step: int
    reason: str

    def to_dict(self) -> dict:
        return {"episode": int(self.episode), "step": int(self.step), "reason": self.reason}

    def __str__(self) -> str:
        return f"episode {self.episode} from step {self.step}: {self.reason}"


def _first_bad_row(a: np.ndarray) -> Optional[int]:
    bad = np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))
    return int(bad[0]) if bad.size else None


def first_divergence(x_true: np.ndarray, predictions: np.ndarray,
                     multi: Optional[np.ndarray] = None) -> Optional[Tuple[int, str]]:
    """(step, reason) of the first step whose true next state, one-step prediction or
    i-step-ahead errors (the window starting at that step) is not finite; None if none is."""
    found = []
    for arr, what in ((x_true, "non-finite true state"), (predictions, "non-finite one-step prediction"),
                      (multi, "non-finite i-step-ahead prediction")):
        if arr is not None and len(arr):
            k = _first_bad_row(np.asarray(arr, dtype=float))
            if k is not None:
                found.append((k, what))
    return min(found) if found else None


def screen_episodes(x_true: Sequence[np.ndarray], predictions: Sequence[np.ndarray],
                    multi: Optional[Sequence[np.ndarray]] = None,
                    max_fraction: float = MAX_DIVERGED_FRACTION
                    ) -> Tuple[List[np.ndarray], List[np.ndarray], Optional[List[np.ndarray]],
                               List[Divergence]]:
    """The per-episode arrays (true next states, one-step predictions, i-step-ahead errors or
    None) cut at each episode's divergence (the module's rule), and the divergences found.
    Raises ``ValueError`` (one line, naming the first divergences) when more than
    ``max_fraction`` of the episodes diverged."""
    xs, ps = [], []
    ms: Optional[List[np.ndarray]] = None if multi is None else []
    found: List[Divergence] = []
    for i, (x, p) in enumerate(zip(x_true, predictions)):
        m = None if multi is None else multi[i]
        hit = first_divergence(x, p, m)
        k = len(x) if hit is None else hit[0]
        if hit is not None:
            found.append(Divergence(i, k, hit[1]))
            log.warning("calibration %s; its scores from that step on are left out", found[-1])
        xs.append(np.asarray(x)[:k])
        ps.append(np.asarray(p)[:k])
        if ms is not None and m is not None:
            ms.append(np.asarray(m)[:k])
    n = len(xs)
    if found and len(found) > max_fraction * n:
        shown = "; ".join(map(str, found[:3])) + ("; ..." if len(found) > 3 else "")
        raise ValueError(f"calibration: {len(found)} of {n} episodes diverged ({shown}), more than "
                         f"{max_fraction:.0%}: the model does not describe this closed loop "
                         f"(more or less noisy training data, another lift)")
    if not sum(map(len, xs)):
        raise ValueError("calibration: no finite score in any episode")
    return xs, ps, ms, found
