"""Conformal prediction of model error: split, weighted, horizon-wise and adaptive.

The paper tightens the safety constraint h(x) >= 0 of the MPC to h(x_hat) >= L * Q + eps, where
x_hat is the Koopman prediction, L the Lipschitz constant of h and Q the conformal quantile of
the prediction-error scores s = ||x - x_hat|| (Theorem 1): then h(x) >= 0 holds with probability
at least 1 - alpha.  This module provides

* ``split_quantile``: the split-conformal quantile (Vovk et al. 2005; Lei et al. 2018);
* ``weighted_quantile`` / ``geometric_weights``: weighted conformal prediction under covariate
  shift (Tibshirani et al. 2019) or drift (Barber et al. 2023);
* ``ConformalCalibrator``: scores from calibration pairs, quantile, margin and coverage;
* ``HorizonCalibrator``: joint coverage over the N steps of the MPC horizon (beyond the paper);
* ``AdaptiveConformal``: adaptive conformal inference for online use (Gibbs & Candes 2021).

Exact ranks.  The split quantile is the k-th smallest score with k = ceil((n + 1)(1 - alpha)).
Float arithmetic gets k wrong when (n + 1)(1 - alpha) is an integer in exact arithmetic
(n = 999, alpha = 0.059 gives 941.0000000000001, hence k = 942).  Every level is therefore turned
into a ``fractions.Fraction`` through ``repr`` of the float, i.e. the shortest decimal that rounds
to it (0.059 -> 59/1000, what the caller typed), and ranks and weight comparisons are done in
exact rational/integer arithmetic; a ``Fraction`` argument is used as it is.  A level computed by
float subtraction (alpha = 1 - 0.9 = 0.09999999999999998) is taken at its face value, which can
only move k up by one (conservative), never down; the calibrators take the confidence 1 - alpha
itself, so they never subtract in floats.

Two guarantees (the calibrators' ``guarantee``).  ``"marginal"``: the split rank above, P(s_{n+1}
<= Q) >= 1 - alpha on average over calibration sets (Proposition 1); conditionally on one set
the coverage F(Q) scatters around 1 - alpha (at n = 1900, alpha = 0.02 by +-0.003) and is below
it for about half of the sets.  ``"pac"`` (calibration-conditional, "training-conditional"
validity; Vovk 2012, "Conditional validity of inductive conformal predictors", ACML, Prop. 2a;
the exact binomial bound for a 0-1 loss in Bates et al. 2021, "Distribution-free,
risk-controlling prediction sets"): for i.i.d. continuous scores the coverage F(s_(k)) of the k-th
smallest of n scores is Beta(k, n + 1 - k) distributed, and

    P(F(s_(k)) >= 1 - alpha) = P(Beta(k, n + 1 - k) >= 1 - alpha) = P(Binomial(n, 1 - alpha) < k),

so k = the smallest rank with P(Binomial(n, 1 - alpha) < k) >= 1 - delta gives, with
probability at least 1 - delta over the calibration set, coverage at least 1 - alpha (ties only
raise F(s_(k))).  Equivalently k = n - e with e the largest count of calibration scores above Q
such that P(Binomial(n, alpha) <= e) <= delta; when even e = 0 fails ((1 - alpha)^n > delta)
Q = +inf (``min_samples``).  The tail sum_{i <= e} C(n, i) a^i (b - a)^(n - i) / b^n at the exact
alpha = a / b is computed in integers, like the split rank (``pac_rank``).

The exchangeable unit.  Calibration scores are time series, one per closed-loop episode
(``groups``): episodes are i.i.d., steps within one are not.  The count X of calibration scores
above the true (1 - alpha)-quantile then has variance tau n alpha (1 - alpha), tau the design
effect (integrated autocorrelation time) of those indicators, and the PAC rank takes X ~ tau Binomial(m, alpha) with
the effective sample size m = floor(n / tau): e = ceil(n (e_m + 1) / m) - 1 from the count e_m of
m i.i.d. scores (e = e_m at tau = 1, exact there, an approximation otherwise).  tau is estimated
as the integrated autocorrelation time of the scores themselves, pooled within episodes about
the common mean (so an episode-level offset counts as correlation), with Sokal's automatic
window (``integrated_autocorrelation_time``), and never taken below 1.  The scores' tau and not
the indicators': it is estimated from every score, not from the few above a 0.99-quantile, and
for Gaussian-like dependence the indicators of one tail are less correlated than the scores
(|corr(1[X > c], 1[Y > c])| <= |corr(X, Y)|), so it errs on the safe side.  Not the episode
count: 30 episodes cannot bound a 0.99-coverage at all ((0.99)^30 > delta), and the one-step
scores measured on the ``dynamic_sequence`` class are uncorrelated within an episode (tau 0.89
over 1892 scores from 30 episodes, lag-1 autocorrelation 0.00: their error is the process
noise), where m = n is the right answer; its i-step-ahead errors, whose windows overlap, are not
(tau 1.3 at i = 2 growing to 5.7 at i = 10: 1622 rows weigh as 285 independent ones).
"""
from __future__ import annotations

import inspect
import math
import numbers
from fractions import Fraction
from typing import Any, Dict, Sequence

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_is_fitted

from ..core import check_choice, check_number, is_number

__all__ = [
    "EPS",
    "split_quantile",
    "quantile_interval",
    "pac_rank",
    "integrated_autocorrelation_time",
    "weighted_quantile",
    "geometric_weights",
    "nonconformity_scores",
    "ConformalCalibrator",
    "HorizonCalibrator",
    "AdaptiveConformal",
]

EPS = 1e-3   # the extra margin eps of Theorem 1 [m]: Delta = L Q + eps
_HORIZON_METHODS = ("union", "max")
_SCALE_RULES = ("median", "std")
GUARANTEES = ("marginal", "pac")
PAC_DELTA = 0.1       # the default 1 - (probability over calibration sets) of the "pac" guarantee
SOKAL_WINDOW = 5      # Sokal's c: the autocorrelation sum stops at the first lag M >= c tau(M)


# -- validation ---------------------------------------------------------------------------------


def _exact_level(value: Any, name: str) -> Fraction:
    """``value`` in [0, 1] as an exact Fraction (floats via their shortest decimal ``repr``)."""
    if not is_number(value):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    if isinstance(value, numbers.Rational):
        level = Fraction(int(value.numerator), int(value.denominator))
    else:
        x = float(value)
        if not math.isfinite(x):
            raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        level = Fraction(repr(x))
    if not 0 <= level <= 1:
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    return level


def _as_float_array(value: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers") from None
    return arr


def _check_scores(scores: Any, name: str = "scores", ndim: int = 1) -> np.ndarray:
    """Finite, non-empty scores with ``ndim`` dimensions (returned as a float array)."""
    arr = _as_float_array(scores, name)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-dimensional, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} must not be empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _check_weights(weights: Any, n: int) -> np.ndarray:
    arr = _as_float_array(weights, "weights")
    if arr.shape != (n + 1,):
        raise ValueError(f"weights must have n + 1 = {n + 1} entries (the last for the test point), "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("weights must be finite")
    if np.any(arr < 0):
        raise ValueError("weights must be >= 0")
    if not np.any(arr > 0):
        raise ValueError("weights must not all be zero")
    return arr


def _check_norm_indices(norm_indices: Any, n_x: int) -> np.ndarray | slice:
    if norm_indices is None:
        return slice(None)
    try:
        idx = list(norm_indices)
    except TypeError:
        raise ValueError(f"norm_indices must be None or a sequence of state indices, "
                         f"got {norm_indices!r}") from None
    ok = all(is_number(i) and isinstance(i, numbers.Integral) and 0 <= int(i) < n_x for i in idx)
    if not idx or not ok or len(set(idx)) != len(idx):
        raise ValueError(f"norm_indices must be distinct indices in [0, {n_x}) (or None), "
                         f"got {norm_indices!r}")
    return np.asarray(idx, dtype=int)


# -- quantiles ----------------------------------------------------------------------------------


def _split_quantile_level(scores: np.ndarray, level: Fraction) -> float:
    """k-th smallest of scores and +inf, k = ceil((n + 1) * level), exactly; 0.0 at level 0."""
    n = scores.size
    k = math.ceil((n + 1) * level)
    if k <= 0:
        return 0.0
    if k > n:
        return math.inf
    return float(np.partition(scores, k - 1)[k - 1])


def _exact_integer_weights(weights: np.ndarray) -> list:
    """The float weights times one common power of two: exact Python integers, same ratios."""
    ratios = [float(w).as_integer_ratio() for w in weights]
    scale = max(den for _, den in ratios)
    return [num * (scale // den) for num, den in ratios]


def min_samples(level: Fraction, guarantee: str = "marginal", delta: Fraction = Fraction(1, 10),
                tau: float = 1.0) -> int | None:
    """The fewest scores n for which the quantile at ``level`` is finite; None at level 1 (never).

    marginal: ceil((n + 1) level) <= n  <=>  n >= level / (1 - level).  pac: the effective size
    m = floor(n / tau) needs (1 - alpha)^m <= delta (e = 0 allowed), i.e. n >= m_min tau.
    """
    if level >= 1:
        return None
    if guarantee == "marginal":
        return max(math.ceil(level / (1 - level)), 0)
    if level == 0:
        return 0
    return math.ceil(_pac_min_size(1 - level, delta) * _tau_fraction(tau))


def _tau_fraction(tau: float) -> Fraction:
    """The autocorrelation time the PAC rank uses: the estimate, never below 1, exactly."""
    return max(Fraction(1), Fraction(float(tau)))


def _pac_min_size(alpha: Fraction, delta: Fraction) -> int:
    """The smallest m with (1 - alpha)^m <= delta, exactly (0 < alpha <= 1, 0 < delta < 1)."""
    b, c = alpha.denominator, alpha.denominator - alpha.numerator
    if c == 0:
        return 1
    m = max(int(math.log(delta) / math.log(c / b)) - 2, 1)  # a float guess, then exact steps
    while m > 1 and c ** (m - 1) * delta.denominator <= delta.numerator * b ** (m - 1):
        m -= 1
    while c ** m * delta.denominator > delta.numerator * b ** m:
        m += 1
    return m


def _binomial_excess(m: int, alpha: Fraction, delta: Fraction) -> int:
    """The largest e with P(Binomial(m, alpha) <= e) <= delta, -1 if none; exact integers:
    the terms C(m, i) a^i (b - a)^(m - i) of the tail times b^m, alpha = a / b in (0, 1)."""
    a, b = alpha.numerator, alpha.denominator
    c = b - a
    bound = delta.numerator * b ** m        # P(...) <= delta  <=>  tail * den <= num * b^m
    term, tail = c ** m, 0
    for i in range(m + 1):
        tail += term
        if tail * delta.denominator > bound:
            return i - 1
        term = term * (m - i) * a // ((i + 1) * c)  # exact: it is the next integer term
    return m


def _pac_rank(n: int, level: Fraction, delta: Fraction, tau: float = 1.0) -> int:
    """The PAC rank k in 0..n + 1 (0: Q = 0 at level 0; n + 1: Q = +inf); see the module
    docstring: k = n - e, e = ceil(n (e_m + 1) / m) - 1 from e_m of the effective size m."""
    if level == 0:
        return 0
    if level == 1:
        return n + 1
    m = math.floor(n / _tau_fraction(tau))
    if m == 0:
        return n + 1
    e_m = _binomial_excess(m, 1 - level, delta)
    excess = -((-n * (e_m + 1)) // m) - 1
    return n - excess


def pac_rank(n: int, confidence: float, delta: float = PAC_DELTA, tau: float = 1.0) -> int:
    """The calibration-conditional rank (module docstring; Vovk 2012, Prop. 2a): the k-th
    smallest of n scores has coverage >= ``confidence`` with probability >= 1 - ``delta`` over
    i.i.d. calibration sets; ``tau`` > 1 (an autocorrelation time) shrinks the sample to
    floor(n / tau) effective scores.  0 at confidence 0 (Q = 0), n + 1 when no rank suffices
    (Q = +inf)."""
    n = check_number("n", n, integer=True, at_least=0)
    delta_level = _exact_level(delta, "delta")
    if not 0 < delta_level < 1:
        raise ValueError(f"delta: must be > 0 and < 1, got {delta!r}")
    check_number("tau", tau, greater_than=0)
    return _pac_rank(n, _exact_level(confidence, "confidence"), delta_level, tau)


def _check_groups(groups: Any, n: int) -> np.ndarray | None:
    """None, or integer codes (n,) of the episode labels ``groups`` (numbers or strings)."""
    if groups is None:
        return None
    arr = np.asarray(groups)
    if arr.shape != (n,) or arr.dtype.kind not in "iufUS" or (arr.dtype.kind == "f"
                                                               and not np.all(np.isfinite(arr))):
        raise ValueError(f"groups: must be one episode label (number or string) per score, "
                         f"{n} in all, got shape {arr.shape}")
    return np.unique(arr, return_inverse=True)[1].astype(int).reshape(n)


def integrated_autocorrelation_time(scores: Any, groups: Any = None,
                                    window: float = SOKAL_WINDOW) -> float:
    """tau = 1 + 2 sum_{t=1}^{M} rho_t of a score series (Sokal 1997, automatic window: the
    first M >= ``window`` tau(M)); 1 for uncorrelated scores, about n / (effective sample size).

    ``groups`` labels the episode of each score (each one a time series in fit order; None: one
    series).  rho_t sums the lag-t products within episodes about the common mean (so
    differences between episodes count as correlation) and divides by n var, not by the number
    of pairs: with the sum over all lags, tau is then the design effect
    Var(s_1 + ... + s_n) / (n var) of n scores in finite episodes.  Constant scores give 1.
    """
    s = _check_scores(scores)
    codes = _check_groups(groups, s.size)
    if np.ptp(s) == 0:  # constant (its float variance need not be exactly 0)
        return 1.0
    d = s - s.mean()
    var = float(np.mean(d * d))
    series = [d] if codes is None else [d[codes == g] for g in range(int(codes.max()) + 1)]
    tau = 1.0
    for lag in range(1, max(map(len, series))):
        tau += 2 * sum(float(x[:-lag] @ x[lag:]) for x in series if len(x) > lag) / (s.size * var)
        if lag >= window * tau:
            break
    return float(tau)


def _rank_quantile(scores: np.ndarray, level: Fraction, guarantee: str, delta: Fraction,
                   tau: float) -> float:
    """The quantile of ``guarantee``: the split rank (marginal) or the PAC rank."""
    if guarantee == "marginal":
        return _split_quantile_level(scores, level)
    k = _pac_rank(scores.size, level, delta, tau)
    if k <= 0:
        return 0.0
    if k > scores.size:
        return math.inf
    return float(np.partition(scores, k - 1)[k - 1])


def _weighted_quantile_level(scores: np.ndarray, level: Fraction, weights: np.ndarray) -> float:
    """inf{q : sum_{i<=n} p_i 1[s_i <= q] >= level} with p = weights / sum(weights), exactly."""
    if level == 0:
        return 0.0
    ints = _exact_integer_weights(weights)
    # cum / total >= num / den  <=>  cum * den >= num * total  (all integers: no rounding).
    target = level.numerator * sum(ints)
    cumulative = 0
    for i in np.argsort(scores, kind="stable"):
        cumulative += ints[i]
        if cumulative * level.denominator >= target:
            return float(scores[i])
    return math.inf


def split_quantile(scores: Any, alpha: float) -> float:
    """Split-conformal quantile (Vovk et al. 2005; Lei et al. 2018; Theorem 1 of the paper).

    Q is the k-th smallest of {s_1, ..., s_n, +inf} with k = ceil((n + 1)(1 - alpha)), so that
    P(s_{n+1} <= Q) >= 1 - alpha for exchangeable scores; +inf when k > n, 0.0 at alpha = 1
    (confidence 0: no tightening).  k is computed exactly (see the module docstring).
    """
    s = _check_scores(scores)
    return _split_quantile_level(s, 1 - _exact_level(alpha, "alpha"))


def quantile_interval(scores: Any, confidence: float, coverage: float = 0.95,
                      tau: float = 1.0) -> tuple:
    """A distribution-free interval [s_(l), s_(u)] of order statistics that holds the population
    quantile at ``confidence`` with probability >= ``coverage`` (the binomial order-statistic
    interval: the count of scores below that quantile is Binomial(n, confidence); l and u are its
    (1 - coverage) / 2 and (1 + coverage) / 2 quantiles, on the effective sample size
    m = floor(n / tau) for scores correlated within episodes and mapped back to ranks of n as
    the "pac" rank is). (+inf, +inf)-ended when n is too small for the upper rank."""
    from scipy.stats import binom   # here: scipy.stats costs a third of a second to import

    s = np.sort(_check_scores(scores))
    n = s.size
    confidence = check_number("confidence", confidence, greater_than=0, less_than=1)
    coverage = check_number("coverage", coverage, greater_than=0, less_than=1)
    m = max(1, math.floor(n / max(1.0, float(tau))))
    lo_m = binom.ppf((1 - coverage) / 2, m, confidence)
    hi_m = binom.ppf((1 + coverage) / 2, m, confidence) + 1
    lo = max(1, math.floor(lo_m * n / m))
    hi = math.ceil(hi_m * n / m)
    return float(s[lo - 1]), (float(s[hi - 1]) if hi <= n else math.inf)


def weighted_quantile(scores: Any, alpha: float, weights: Any) -> float:
    """Weighted conformal quantile (Tibshirani et al. 2019, eq. (8); Barber et al. 2023).

    ``weights`` has n + 1 non-negative entries, the last for the test point, whose mass sits at
    +inf; they are normalised here.  Q = inf{q : sum_{i<=n} p_i 1[s_i <= q] >= 1 - alpha}, +inf
    when never reached, 0.0 at alpha = 1.  The comparison is exact (float weights are dyadic
    rationals), so equal weights give exactly ``split_quantile``.
    """
    s = _check_scores(scores)
    level = 1 - _exact_level(alpha, "alpha")
    return _weighted_quantile_level(s, level, _check_weights(weights, s.size))


def geometric_weights(n: int, rho: float) -> np.ndarray:
    """Weights w_i = rho^(n + 1 - i), i = 1..n + 1, for drift (Barber et al. 2023, Sec. 4.4).

    Score i is the i-th oldest; the test point gets rho^0 = 1.  ``rho`` in (0, 1]; rho = 1 is
    ordinary split conformal prediction.
    """
    n = check_number("n", n, integer=True, at_least=0)
    rho = check_number("rho", rho, greater_than=0)
    if rho > 1:
        raise ValueError(f"rho must be in (0, 1], got {rho!r}")
    return rho ** np.arange(n, -1, -1, dtype=float)


def nonconformity_scores(x_true: Any, x_pred: Any, norm_indices: Sequence[int] | None = (0, 1)
                         ) -> np.ndarray:
    """Scores s = ||x[norm_indices] - x_hat[norm_indices]||_2 over the last axis (the paper's score).

    ``norm_indices`` are the state components the safety function depends on (the position by
    default); None uses the full state.  Arrays of shape (..., n_x) give scores of shape (...).
    """
    xt, xp = _as_float_array(x_true, "x_true"), _as_float_array(x_pred, "x_pred")
    if xt.ndim == 0:
        raise ValueError(f"x_true must have a state axis, got shape {xt.shape}")
    if xp.shape != xt.shape:
        raise ValueError(f"x_pred must have the shape of x_true {xt.shape}, got {xp.shape}")
    for name, arr in (("x_true", xt), ("x_pred", xp)):
        if arr.size == 0 or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be non-empty and finite")
    idx = _check_norm_indices(norm_indices, xt.shape[-1])
    return np.linalg.norm(xt[..., idx] - xp[..., idx], axis=-1)


def _margin(q: float, lipschitz: float, eps: float) -> float:
    """L * Q + eps (Theorem 1), kept at +inf when Q is."""
    return math.inf if math.isinf(q) else lipschitz * q + eps


# -- calibrators --------------------------------------------------------------------------------


class _CalibratorMixin(BaseEstimator):
    """Shared by the calibrators: ``fit`` from states, ``nonconformity`` and ``to_dict`` /
    ``from_dict`` with plain lists and floats (the constructor parameters and the calibration
    scores, from which ``fit_scores`` rebuilds every learned attribute).

    Subclasses set ``_state_axes``, the axes of their state arrays, and implement ``fit_scores``.
    """

    _state_axes: tuple = ("n", "n_x")
    guarantee: str
    pac_delta: float
    norm_indices: Sequence[int] | None
    scores_: np.ndarray
    groups_: np.ndarray | None

    def fit_scores(self, scores: Any, groups: Any = None) -> Any:
        """Calibrate on nonconformity scores (each subclass's own shapes); returns self."""
        raise NotImplementedError

    def fit(self, x_true: Any, x_pred: Any = None, groups: Any = None):
        """Calibrate on true and predicted states (shape ``_state_axes``: (n, n_x) for
        ``ConformalCalibrator``, (n, N, n_x) for ``HorizonCalibrator``); returns self.

        With ``x_pred`` None, ``x_true`` is taken as the scores themselves (as ``fit_scores``).
        ``groups`` (n,): the episode of each sample (as ``fit_scores``).
        """
        if x_pred is None:
            return self.fit_scores(x_true, groups)
        return self.fit_scores(self.nonconformity(x_true, x_pred), groups)

    def _check_guarantee(self) -> Fraction:
        """Validate ``guarantee`` and ``pac_delta``; the exact delta."""
        check_choice("guarantee", self.guarantee, GUARANTEES)
        check_number("pac_delta", self.pac_delta, greater_than=0, less_than=1)
        return _exact_level(self.pac_delta, "pac_delta")

    def nonconformity(self, x_true: Any, x_pred: Any) -> np.ndarray:
        """Scores of fresh state arrays (shape ``_state_axes``) with this ``norm_indices``."""
        xt = _as_float_array(x_true, "x_true")
        if xt.ndim != len(self._state_axes):
            raise ValueError(f"x_true must have shape ({', '.join(self._state_axes)}), "
                             f"got {xt.shape}")
        return nonconformity_scores(xt, x_pred, self.norm_indices)

    def to_dict(self) -> Dict[str, Any]:
        """JSON-serialisable description: class name, parameters and calibration scores."""
        check_is_fitted(self, "scores_")
        params = {k: (np.asarray(v).tolist() if isinstance(v, (tuple, list, np.ndarray)) else v)
                  for k, v in self.get_params().items()}
        groups = None if self.groups_ is None else self.groups_.tolist()
        return {"class": type(self).__name__, "params": params, "scores": self.scores_.tolist(),
                "groups": groups}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]):
        """Rebuild a fitted calibrator from ``to_dict`` output (read from files: anything else is
        a ``ValueError`` naming the problem)."""
        if not isinstance(d, dict) or d.get("class") != cls.__name__:
            raise ValueError(f"d must be a dict written by {cls.__name__}.to_dict")
        params = d.get("params", {})
        known = list(inspect.signature(cls).parameters)
        if not isinstance(params, dict) or not set(params) <= set(known):
            raise ValueError(f"{cls.__name__} params must be an object with keys among {', '.join(known)}")
        params = dict(params)
        if isinstance(params.get("norm_indices"), list):
            params["norm_indices"] = tuple(params["norm_indices"])
        return cls(**params).fit_scores(d.get("scores"), d.get("groups"))


class ConformalCalibrator(_CalibratorMixin, BaseEstimator):
    """Split conformal calibration of a one-step (or fixed-step) predictor (Theorem 1).

    Parameters
    ----------
    norm_indices : state components of the score norm (default the position (0, 1); None = all).
    eps : the small extra margin eps of Theorem 1 (>= 0).
    rho : None for split CP; a value in (0, 1] uses ``geometric_weights(n, rho)`` with the scores
        in fit order (oldest first), i.e. weighted CP for drift.  A ``weights`` argument to
        ``quantile``/``margin``/``coverage`` (n + 1 entries, last for the test point; e.g. a
        likelihood ratio under covariate shift) overrides it.
    guarantee : "marginal" (the split rank: coverage >= 1 - alpha on average over calibration
        sets) or "pac" (the calibration-conditional rank: coverage >= 1 - alpha with probability
        >= 1 - ``pac_delta`` over calibration sets, with the effective sample size of the
        scores' autocorrelation; module docstring).  "pac" is for split CP: no rho, no weights.
    pac_delta : in (0, 1), the probability the "pac" guarantee may fail (default 0.1).

    Attributes: ``scores_`` (n,), ``groups_`` (n,) episode codes or None, ``n_samples_``,
    ``autocorrelation_time_`` (``integrated_autocorrelation_time`` within episodes) and
    ``effective_n_`` = floor(n / max(1, tau)), the sample size the "pac" rank uses.
    """

    def __init__(self, norm_indices: Sequence[int] | None = (0, 1), eps: float = EPS,
                 rho: float | None = None, guarantee: str = "marginal",
                 pac_delta: float = PAC_DELTA):
        self.norm_indices = norm_indices
        self.eps = eps
        self.rho = rho
        self.guarantee = guarantee
        self.pac_delta = pac_delta

    def fit_scores(self, scores: Any, groups: Any = None) -> "ConformalCalibrator":
        """Calibrate on precomputed scores (n,); ``groups`` (n,) labels the episode of each score
        (scores of one episode in time order; None: one series in fit order)."""
        check_number("eps", self.eps, at_least=0)
        if self.rho is not None:
            geometric_weights(1, self.rho)  # validates rho
        self._check_guarantee()
        if self.guarantee == "pac" and self.rho is not None:
            raise ValueError("rho: the 'pac' guarantee is for split CP, rho must be None")
        self.scores_ = _check_scores(scores).copy()
        self.groups_ = _check_groups(groups, self.scores_.size)
        self.n_samples_ = int(self.scores_.size)
        self._taus: float | None = None
        return self

    @property
    def autocorrelation_time_(self) -> float:
        """``integrated_autocorrelation_time`` of the scores within their episodes (computed on
        first use: only the "pac" rank needs it)."""
        check_is_fitted(self, "scores_")
        if self._taus is None:
            self._taus = integrated_autocorrelation_time(self.scores_, self.groups_)
        return self._taus

    @property
    def effective_n_(self) -> int:
        """floor(n / max(1, tau)): the sample size the "pac" rank uses."""
        return math.floor(self.n_samples_ / _tau_fraction(self.autocorrelation_time_))

    def quantile(self, confidence: float, weights: Any = None) -> float:
        """Conformal quantile Q at ``confidence`` = 1 - alpha (split, or weighted if weights/rho;
        the PAC rank with ``guarantee="pac"``)."""
        check_is_fitted(self, "scores_")
        level = _exact_level(confidence, "confidence")
        delta = self._check_guarantee()
        if self.guarantee == "pac":
            if weights is not None:
                raise ValueError("weights: the 'pac' guarantee is for split CP, without weights")
            return _rank_quantile(self.scores_, level, "pac", delta, self.autocorrelation_time_)
        if weights is None and self.rho is not None:
            weights = geometric_weights(self.n_samples_, self.rho)
        if weights is None:
            return _split_quantile_level(self.scores_, level)
        return _weighted_quantile_level(self.scores_, level, _check_weights(weights, self.n_samples_))

    def min_samples(self, confidence: float) -> int | None:
        """Scores needed for a finite quantile at ``confidence`` (``min_samples``; for "pac"
        with the fitted autocorrelation time, 1 before ``fit``)."""
        delta = self._check_guarantee()
        tau = self.autocorrelation_time_ if hasattr(self, "scores_") else 1.0
        return min_samples(_exact_level(confidence, "confidence"), self.guarantee, delta, tau)

    def margin(self, confidence: float, lipschitz: float = 1.0, eps: float | None = None,
               weights: Any = None) -> float:
        """Constraint tightening L * Q + eps of Theorem 1; 0.0 at confidence 0 (not even eps)."""
        lipschitz = check_number("lipschitz", lipschitz, greater_than=0)
        eps = check_number("eps", self.eps if eps is None else eps, at_least=0)
        if _exact_level(confidence, "confidence") == 0:
            return 0.0
        return _margin(self.quantile(confidence, weights), lipschitz, eps)

    def coverage(self, x_true: Any, x_pred: Any, confidence: float, weights: Any = None) -> float:
        """Fraction of fresh scores (pairs (n, n_x)) that are <= Q."""
        q = self.quantile(confidence, weights)
        return float(np.mean(self.nonconformity(x_true, x_pred) <= q))


class HorizonCalibrator(_CalibratorMixin, BaseEstimator):
    """Joint calibration of the i-step-ahead errors, i = 1..N, of the MPC horizon.

    Beyond the paper, which calibrates one score: here P(s_i <= q_i for all i) >= 1 - alpha.

    method="union": q_i is the split quantile of step i at alpha / N (Bonferroni).
    method="max": q_i = sigma_i * Q with Q the split quantile of m_j = max_i s_ji / sigma_i.  This
        is exactly valid when the normalisers sigma are data-independent: ``scales`` None
        (sigma_i = 1) or an array (N,) chosen in advance.  ``scales`` "median" or "std" estimates
        sigma_i from the same calibration scores, which breaks exchangeability slightly (valid only
        approximately; fit them on separate data and pass the array for exact validity).

    ``guarantee`` / ``pac_delta`` as for ``ConformalCalibrator``; "pac" with "union" takes each
    step at alpha / N and pac_delta / N (the union bound holds for the calibration-conditional
    event too), each step with the autocorrelation time of its own column (rows of one episode
    overlap, so they are strongly correlated); with "max", the time of the row maxima.

    At confidence 0 both give zeros (no tightening).  Attributes: ``scores_`` (n, N),
    ``scales_`` (N,), ``groups_``, ``n_samples_``, ``autocorrelation_times_`` ((N,) for
    "union", (1,) for "max").
    """

    _state_axes = ("n", "N", "n_x")

    def __init__(self, horizon: int, method: str = "union",
                 norm_indices: Sequence[int] | None = (0, 1), scales: Any = None,
                 eps: float = EPS, guarantee: str = "marginal", pac_delta: float = PAC_DELTA):
        self.horizon = horizon
        self.method = method
        self.norm_indices = norm_indices
        self.scales = scales
        self.eps = eps
        self.guarantee = guarantee
        self.pac_delta = pac_delta

    def fit_scores(self, scores: Any, groups: Any = None) -> "HorizonCalibrator":
        """Calibrate on precomputed scores (n, N): row j holds sample j's 1..N-step errors;
        ``groups`` (n,) the episode of each row (as ``ConformalCalibrator.fit_scores``)."""
        horizon = check_number("horizon", self.horizon, integer=True, at_least=1)
        if self.method not in _HORIZON_METHODS:
            raise ValueError(f"method must be one of {_HORIZON_METHODS}, got {self.method!r}")
        check_number("eps", self.eps, at_least=0)
        self._check_guarantee()
        s = _check_scores(scores, "scores", ndim=2)
        if s.shape[1] != horizon:
            raise ValueError(f"scores must have horizon = {horizon} columns, got shape {s.shape}")
        self.scales_ = self._fit_scales(s)
        self.scores_ = s.copy()
        self.groups_ = _check_groups(groups, s.shape[0])
        self.n_samples_ = int(s.shape[0])
        self._taus: np.ndarray | None = None
        return self

    @property
    def autocorrelation_times_(self) -> np.ndarray:
        """The autocorrelation time of each step's scores ("union", (N,)) or of the row maxima
        ("max", (1,)), within episodes (computed on first use: only "pac" needs them)."""
        check_is_fitted(self, "scores_")
        if self._taus is None:
            series = (self.scores_.T if self.method == "union"
                      else [np.max(self.scores_ / self.scales_, axis=1)])
            self._taus = np.array([integrated_autocorrelation_time(x, self.groups_) for x in series])
        return self._taus

    def _fit_scales(self, s: np.ndarray) -> np.ndarray:
        if self.scales is None:
            return np.ones(s.shape[1])
        if isinstance(self.scales, str):
            if self.scales not in _SCALE_RULES:
                raise ValueError(f"scales must be None, an array or one of {_SCALE_RULES}, "
                                 f"got {self.scales!r}")
            sigma = np.median(s, axis=0) if self.scales == "median" else np.std(s, axis=0)
        else:
            sigma = _as_float_array(self.scales, "scales")
            if sigma.shape != (s.shape[1],):
                raise ValueError(f"scales must have horizon = {s.shape[1]} entries, got {sigma.shape}")
        if not np.all(np.isfinite(sigma) & (sigma > 0)):
            raise ValueError(f"scales must be finite and > 0 at every step, got {sigma.tolist()}")
        return sigma

    def quantiles(self, confidence: float) -> np.ndarray:
        """Per-step quantiles q_i (N,) with joint coverage >= ``confidence``."""
        check_is_fitted(self, "scores_")
        level = _exact_level(confidence, "confidence")
        delta = self._check_guarantee()
        n_steps = self.scores_.shape[1]
        if level == 0:
            return np.zeros(n_steps)
        taus = self.autocorrelation_times_ if self.guarantee == "pac" else np.ones(n_steps)
        if self.method == "union":
            step_level = 1 - (1 - level) / n_steps
            return np.array([_rank_quantile(self.scores_[:, i], step_level, self.guarantee,
                                            delta / n_steps, taus[i]) for i in range(n_steps)])
        q = _rank_quantile(np.max(self.scores_ / self.scales_, axis=1), level, self.guarantee,
                           delta, taus[0])
        return self.scales_ * q

    def min_samples(self, confidence: float) -> int | None:
        """Score rows needed for finite quantiles at ``confidence`` (``min_samples`` at the
        per-step level 1 - alpha / N and pac_delta / N of ``union``, at 1 - alpha for ``max``;
        "pac" with the largest fitted autocorrelation time, 1 before ``fit``)."""
        level = _exact_level(confidence, "confidence")
        delta = self._check_guarantee()
        if self.method == "union":
            steps = check_number("horizon", self.horizon, integer=True, at_least=1)
            level, delta = 1 - (1 - level) / steps, delta / steps
        taus = self.autocorrelation_times_ if hasattr(self, "scores_") else np.ones(1)
        return min_samples(level, self.guarantee, delta, float(np.max(taus)))

    def margins(self, confidence: float, lipschitz: float = 1.0, eps: float | None = None
                ) -> np.ndarray:
        """Per-step tightenings L * q_i + eps (N,); zeros at confidence 0."""
        lipschitz = check_number("lipschitz", lipschitz, greater_than=0)
        eps = check_number("eps", self.eps if eps is None else eps, at_least=0)
        q = self.quantiles(confidence)
        if _exact_level(confidence, "confidence") == 0:
            return q
        return np.array([_margin(float(qi), lipschitz, eps) for qi in q])

    def joint_coverage(self, errors: Any, confidence: float) -> float:
        """Fraction of fresh score rows (n, N) with s_i <= q_i at every step."""
        q = self.quantiles(confidence)
        e = _check_scores(errors, "errors", ndim=2)
        if e.shape[1] != q.size:
            raise ValueError(f"errors must have {q.size} columns, got shape {e.shape}")
        return float(np.mean(np.all(e <= q, axis=1)))


class AdaptiveConformal(BaseEstimator):
    """Adaptive conformal inference, online (Gibbs & Candes 2021, eq. (2)).

    Q_t is the split quantile of the past scores at level alpha_t; after observing s_t,
    err_t = 1[s_t > Q_t] and alpha_{t+1} = alpha_t + gamma (alpha - err_t).  alpha_t <= 0 gives
    Q_t = +inf (infinite margin: maximally conservative) and err_t = 0; alpha_t >= 1 gives the
    empty prediction set, reported as Q_t = 0.0 (no tightening) and counted as err_t = 1 whatever
    the score (otherwise a run of zero scores would push alpha_t up without bound).  Hence
    alpha_t stays in [-gamma, 1 + gamma] and, on every sequence of T scores (Prop. 4.1),
    |mean(err) - alpha| <= (max(alpha_1, 1 - alpha_1) + gamma) / (gamma T).

    Parameters: ``alpha`` target miscoverage, ``gamma`` > 0 step size, ``window`` None (all past
    scores) or the number of most recent scores used for Q_t.
    Attributes after ``fit``/``update``: ``alpha_t`` (current level), ``scores_``, ``errors_``
    and ``alphas_`` (the alpha_t used at each update).
    """

    def __init__(self, alpha: float = 0.1, gamma: float = 0.005, window: int | None = None):
        self.alpha = alpha
        self.gamma = gamma
        self.window = window

    def fit(self, scores: Any = None) -> "AdaptiveConformal":
        """Reset the online state; ``scores`` (optional, (n,)) are initial calibration scores."""
        alpha = float(_exact_level(self.alpha, "alpha"))
        check_number("gamma", self.gamma, greater_than=0)
        if self.window is not None:
            check_number("window", self.window, integer=True, at_least=1)
        self.scores_ = [] if scores is None else _check_scores(scores).tolist()
        self.alpha_t = alpha
        self.errors_: list = []
        self.alphas_: list = []
        return self

    def _history(self) -> np.ndarray:
        past = self.scores_ if self.window is None else self.scores_[-self.window:]
        return np.asarray(past, dtype=float)

    def quantile(self) -> float:
        """Q_t: split quantile of the past scores at the current alpha_t."""
        if not hasattr(self, "alpha_t"):
            self.fit()
        if self.alpha_t <= 0:
            return math.inf
        if self.alpha_t >= 1:
            return 0.0
        past = self._history()
        if past.size == 0:
            return math.inf
        return _split_quantile_level(past, 1 - _exact_level(self.alpha_t, "alpha_t"))

    def margin(self, lipschitz: float = 1.0, eps: float = 0.0) -> float:
        """Current tightening L * Q_t + eps; 0.0 when alpha_t >= 1 (no tightening)."""
        lipschitz = check_number("lipschitz", lipschitz, greater_than=0)
        eps = check_number("eps", eps, at_least=0)
        q = self.quantile()
        return 0.0 if self.alpha_t >= 1 else _margin(q, lipschitz, eps)

    def update(self, score: float) -> bool:
        """Observe s_t: record err_t, step alpha_t and append s_t to the history; returns err_t."""
        check_number("score", score)
        q = self.quantile()
        err = bool(self.alpha_t >= 1 or float(score) > q)
        self.alphas_.append(self.alpha_t)
        self.errors_.append(err)
        self.alpha_t = self.alpha_t + float(self.gamma) * (float(self.alpha) - err)
        self.scores_.append(float(score))
        return err

    def miscoverage_bound(self) -> float:
        """(max(alpha_1, 1 - alpha_1) + gamma) / (gamma T) for the T updates so far."""
        if not getattr(self, "errors_", None):
            return math.inf
        a1 = self.alphas_[0]
        return (max(a1, 1 - a1) + self.gamma) / (self.gamma * len(self.errors_))
