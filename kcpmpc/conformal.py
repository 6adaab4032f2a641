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
"""
from __future__ import annotations

import math
import numbers
from fractions import Fraction
from typing import Any, Dict, Sequence

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_is_fitted

__all__ = [
    "split_quantile",
    "weighted_quantile",
    "geometric_weights",
    "nonconformity_scores",
    "ConformalCalibrator",
    "HorizonCalibrator",
    "AdaptiveConformal",
]

_HORIZON_METHODS = ("union", "max")
_SCALE_RULES = ("median", "std")


# -- validation ---------------------------------------------------------------------------------


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _exact_level(value: Any, name: str) -> Fraction:
    """``value`` in [0, 1] as an exact Fraction (floats via their shortest decimal ``repr``)."""
    if not _is_real(value):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    if isinstance(value, numbers.Rational):
        level = Fraction(value.numerator, value.denominator)
    else:
        x = float(value)
        if not math.isfinite(x):
            raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
        level = Fraction(repr(x))
    if not 0 <= level <= 1:
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}")
    return level


def _check_scalar(value: Any, name: str, *, positive: bool = False) -> float:
    """A finite real number that is >= 0 (or > 0 with ``positive``)."""
    if not _is_real(value) or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    x = float(value)
    if x < 0 or (positive and x == 0):
        raise ValueError(f"{name} must be {'> 0' if positive else '>= 0'}, got {value!r}")
    return x


def _check_int(value: Any, name: str, minimum: int) -> int:
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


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
    ok = all(isinstance(i, numbers.Integral) and not isinstance(i, bool) and 0 <= i < n_x for i in idx)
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


def min_samples(level: Fraction) -> int | None:
    """The fewest scores n for which the split quantile at ``level`` is finite:
    ceil((n + 1) level) <= n  <=>  n >= level / (1 - level); None at level 1 (never finite)."""
    return None if level >= 1 else max(math.ceil(level / (1 - level)), 0)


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
    n = _check_int(n, "n", 0)
    rho = _check_scalar(rho, "rho", positive=True)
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


class _CalibratorMixin:
    """Shared by the calibrators: ``fit`` from states, ``nonconformity`` and ``to_dict`` /
    ``from_dict`` with plain lists and floats (the constructor parameters and the calibration
    scores, from which ``fit_scores`` rebuilds every learned attribute).

    Subclasses set ``_state_axes``, the axes of their state arrays, and implement ``fit_scores``.
    """

    _state_axes: tuple = ("n", "n_x")

    def fit(self, x_true: Any, x_pred: Any = None):
        """Calibrate on true and predicted states (shape ``_state_axes``: (n, n_x) for
        ``ConformalCalibrator``, (n, N, n_x) for ``HorizonCalibrator``); returns self.

        With ``x_pred`` None, ``x_true`` is taken as the scores themselves (as ``fit_scores``).
        """
        if x_pred is None:
            return self.fit_scores(x_true)
        return self.fit_scores(self.nonconformity(x_true, x_pred))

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
        return {"class": type(self).__name__, "params": params, "scores": self.scores_.tolist()}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]):
        """Rebuild a fitted calibrator from ``to_dict`` output (read from files: anything else is
        a ``ValueError`` naming the problem)."""
        if not isinstance(d, dict) or d.get("class") != cls.__name__:
            raise ValueError(f"d must be a dict written by {cls.__name__}.to_dict")
        params = d.get("params", {})
        known = cls._get_param_names()
        if not isinstance(params, dict) or not set(params) <= set(known):
            raise ValueError(f"{cls.__name__} params must be an object with keys among {', '.join(known)}")
        params = dict(params)
        if isinstance(params.get("norm_indices"), list):
            params["norm_indices"] = tuple(params["norm_indices"])
        return cls(**params).fit_scores(d.get("scores"))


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

    Attributes: ``scores_`` (n,), ``n_samples_``.
    """

    def __init__(self, norm_indices: Sequence[int] | None = (0, 1), eps: float = 1e-3,
                 rho: float | None = None):
        self.norm_indices = norm_indices
        self.eps = eps
        self.rho = rho

    def fit_scores(self, scores: Any) -> "ConformalCalibrator":
        """Calibrate on precomputed scores (n,)."""
        _check_scalar(self.eps, "eps")
        if self.rho is not None:
            geometric_weights(1, self.rho)  # validates rho
        self.scores_ = _check_scores(scores).copy()
        self.n_samples_ = int(self.scores_.size)
        return self

    def quantile(self, confidence: float, weights: Any = None) -> float:
        """Conformal quantile Q at ``confidence`` = 1 - alpha (split, or weighted if weights/rho)."""
        check_is_fitted(self, "scores_")
        level = _exact_level(confidence, "confidence")
        if weights is None and self.rho is not None:
            weights = geometric_weights(self.n_samples_, self.rho)
        if weights is None:
            return _split_quantile_level(self.scores_, level)
        return _weighted_quantile_level(self.scores_, level, _check_weights(weights, self.n_samples_))

    def min_samples(self, confidence: float) -> int | None:
        """Scores needed for a finite split quantile at ``confidence`` (``min_samples``)."""
        return min_samples(_exact_level(confidence, "confidence"))

    def margin(self, confidence: float, lipschitz: float = 1.0, eps: float | None = None,
               weights: Any = None) -> float:
        """Constraint tightening L * Q + eps of Theorem 1; 0.0 at confidence 0 (not even eps)."""
        lipschitz = _check_scalar(lipschitz, "lipschitz", positive=True)
        eps = _check_scalar(self.eps if eps is None else eps, "eps")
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

    At confidence 0 both give zeros (no tightening).  Attributes: ``scores_`` (n, N),
    ``scales_`` (N,), ``n_samples_``.
    """

    _state_axes = ("n", "N", "n_x")

    def __init__(self, horizon: int, method: str = "union",
                 norm_indices: Sequence[int] | None = (0, 1), scales: Any = None,
                 eps: float = 1e-3):
        self.horizon = horizon
        self.method = method
        self.norm_indices = norm_indices
        self.scales = scales
        self.eps = eps

    def fit_scores(self, scores: Any) -> "HorizonCalibrator":
        """Calibrate on precomputed scores (n, N): row j holds sample j's 1..N-step errors."""
        horizon = _check_int(self.horizon, "horizon", 1)
        if self.method not in _HORIZON_METHODS:
            raise ValueError(f"method must be one of {_HORIZON_METHODS}, got {self.method!r}")
        _check_scalar(self.eps, "eps")
        s = _check_scores(scores, "scores", ndim=2)
        if s.shape[1] != horizon:
            raise ValueError(f"scores must have horizon = {horizon} columns, got shape {s.shape}")
        self.scales_ = self._fit_scales(s)
        self.scores_ = s.copy()
        self.n_samples_ = int(s.shape[0])
        return self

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
        n_steps = self.scores_.shape[1]
        if level == 0:
            return np.zeros(n_steps)
        if self.method == "union":
            step_level = 1 - (1 - level) / n_steps
            return np.array([_split_quantile_level(self.scores_[:, i], step_level)
                             for i in range(n_steps)])
        q = _split_quantile_level(np.max(self.scores_ / self.scales_, axis=1), level)
        return self.scales_ * q

    def min_samples(self, confidence: float) -> int | None:
        """Score rows needed for finite quantiles at ``confidence`` (``min_samples`` at the
        per-step level 1 - alpha / N of ``union``, at 1 - alpha for ``max``)."""
        level = _exact_level(confidence, "confidence")
        if self.method == "union":
            level = 1 - (1 - level) / _check_int(self.horizon, "horizon", 1)
        return min_samples(level)

    def margins(self, confidence: float, lipschitz: float = 1.0, eps: float | None = None
                ) -> np.ndarray:
        """Per-step tightenings L * q_i + eps (N,); zeros at confidence 0."""
        lipschitz = _check_scalar(lipschitz, "lipschitz", positive=True)
        eps = _check_scalar(self.eps if eps is None else eps, "eps")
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
        _check_scalar(self.gamma, "gamma", positive=True)
        if self.window is not None:
            _check_int(self.window, "window", 1)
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
        lipschitz = _check_scalar(lipschitz, "lipschitz", positive=True)
        eps = _check_scalar(eps, "eps")
        q = self.quantile()
        return 0.0 if self.alpha_t >= 1 else _margin(q, lipschitz, eps)

    def update(self, score: float) -> bool:
        """Observe s_t: record err_t, step alpha_t and append s_t to the history; returns err_t."""
        if not _is_real(score) or not math.isfinite(float(score)):
            raise ValueError(f"score must be a finite number, got {score!r}")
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
