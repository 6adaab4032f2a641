"""Answers judged before use: a QP solution is applied only if it keeps the rows it was asked to.

A back-end's status is its own judgement, made with its own tolerances (OSQP stops at a primal
residual eps_abs + eps_rel * max(||Ax||, ||z||); its ``solved_inaccurate`` at ten times more).
The MPC applies a solution only if, checked here on the step's own rows, it satisfies

* the safety rows (the tightened obstacle and workspace half-spaces, slack included) to
  ``SAFETY_TOLERANCE`` (1e-6 m) *below their bounds before any back-end tightening*: the MPC
  tightens these rows for a back-end by its stopping bound (``MPC``: eps_abs, plus eps_rel times
  the largest finite row bound for a back-end with a ``relative_tolerance``), so an answer within
  the back-end's own tolerance passes, and one beyond it does not;
* every other row (dynamics equalities, input and slack bounds) to ``SAFETY_TOLERANCE`` plus the
  back-end's own bound.

``row_violation`` is one sparse matrix-vector product and two comparisons: a few microseconds on
the condensed rows.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["SAFETY_TOLERANCE", "row_violation", "largest_violation"]

#: metres (row units): how far an applied solution may violate a tightened safety row
SAFETY_TOLERANCE = 1e-6


def row_violation(Aw: np.ndarray, l: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Per row, how far Aw lies outside [l, u] (0 inside; infinite bounds never violated;
    +inf where Aw is not finite)."""
    with np.errstate(invalid="ignore"):
        v = np.maximum(np.maximum(l - Aw, Aw - u), 0.0)
    return np.where(np.isfinite(Aw), v, np.inf)


def largest_violation(Aw: np.ndarray, l: np.ndarray, u: np.ndarray) -> float:
    """``row_violation(Aw, l, u).max(initial=0)`` in five array operations: the largest of
    l - Aw and Aw - u, at least 0; +inf where Aw is not finite (judged by its sum, which also
    calls rows of finite values too large to add up, beyond 1e308, a violation)."""
    if Aw.size == 0:
        return 0.0
    if not math.isfinite(np.add.reduce(Aw)):   # ``Aw.sum()`` without its Python wrapper
        return math.inf
    return max(float(np.maximum.reduce(np.maximum(l - Aw, Aw - u))), 0.0)
