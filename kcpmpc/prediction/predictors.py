"""Predictors of other agents' positions over the horizon (``kcpmpc.core.protocols.Predictor``).

Each is a scikit-learn style estimator: ``fit(tracks, dt)`` on recorded tracks (arrays (T_i, 2)
of one agent's positions every ``dt`` seconds), then ``predict(history, horizon)`` on the
histories (M, W, 2) of M agents at once (vectorised across agents, no loop over them):

* ``ConstantVelocity`` (``cv``): p_k = p_0 + k d, d the last displacement per step (the MPC's
  behaviour without a predictor, which takes the measured velocity instead);
* ``ConstantTurnRate`` (``ctrv``): constant turn rate and speed (Schubert et al. 2008, "Comparison
  and evaluation of advanced motion models for vehicle tracking"), in its discrete form: every
  step's displacement is the previous one rotated by the turn per step omega (the mean of the
  last ``turns`` turns), p_k = p_0 + sum_{i=1..k} R(i omega) d;
* ``LinearPredictor`` (``learned``): a linear (or, with a richer lift, Koopman) model of the
  agent's recent displacements x_t = [d_t, d_{t-1}, ..., d_{t-W+2}], x_{t+1} = A g(x_t) + b,
  fitted by ``kcpmpc.models.KoopmanModel`` (EDMDc by ridge least squares, with the affine term b
  as its input held at 1) and rolled out over the horizon; positions are the cumulative sums of
  the predicted displacements.

A user's predictor (anything with the protocol's ``fit``/``predict`` and ``window_``) is added
by name with ``register_predictor(name, factory)``, as a QP back-end is
(``kcpmpc.control.qp.register_qp_solver``); ``make_predictor`` resolves a name.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence, Tuple

import numpy as np
from sklearn.base import BaseEstimator

from ..core import Predictor, Registry, callable_factory, check_array, check_is_fitted, check_number
from ..models import Dictionary, KoopmanModel, State, register_model_class

__all__ = ["ConstantVelocity", "ConstantTurnRate", "LinearPredictor", "register_predictor", "unregister_predictor",
           "predictor_names", "make_predictor", "check_tracks", "check_history", "track_windows",
           "padded_history"]


def check_tracks(tracks: Any, min_length: int = 2) -> list:
    """Recorded tracks as a list of float arrays (T_i, 2), each finite with at least
    ``min_length`` positions; one line naming the first bad one."""
    if isinstance(tracks, np.ndarray) and tracks.ndim == 3:
        tracks = list(tracks)
    if not isinstance(tracks, (list, tuple)) or not tracks:
        raise ValueError("tracks: must be a non-empty list of arrays (T, 2) of positions")
    out = []
    for i, t in enumerate(tracks):
        a = check_array(f"tracks[{i}]", t, ndim=2, width=2)
        if len(a) < min_length:
            raise ValueError(f"tracks[{i}]: needs at least {min_length} positions, got {len(a)}")
        out.append(a)
    return out


def check_history(history: Any) -> np.ndarray:
    """Histories (M, W, 2) of positions, W >= 1, finite."""
    h = check_array("history", history, ndim=3, width=2, allow_empty=True)
    if h.shape[1] < 1:
        raise ValueError(f"history: needs at least one position per agent, got shape {h.shape}")
    return h


def padded_history(history: np.ndarray, window: int) -> np.ndarray:
    """The last ``window`` positions of each history (M, window, 2), a shorter one padded at
    its start with its first position (an agent at rest before its track began)."""
    W = history.shape[1]
    if W >= window:
        return history[:, W - window:]
    pad = np.repeat(history[:, :1], window - W, axis=1)
    return np.concatenate([pad, history], axis=1)


def track_windows(tracks: Sequence[np.ndarray], window: int, horizon: int, padded: bool = False
                  ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (history, future) pair of the tracks: at each time t of a track with ``window``
    positions up to t and ``horizon`` after it, the history (window, 2) ending at t and the
    future positions (horizon, 2) at t + 1..t + horizon. With ``padded`` also the times
    t = 1..window - 2 of a track's start, their histories padded with its first position
    (``padded_history``), as an ``AgentForecaster`` issues them before a track is ``window``
    long. Returns (histories (n, window, 2), futures (n, horizon, 2), groups (n,): the track
    of each pair, for the conformal scores' episodes)."""
    hs, fs, gs = [], [], []
    first = 1 if padded else window - 1   # the earliest time t with a history
    for i, tr in enumerate(tracks):
        t = np.arange(first, len(tr) - horizon)
        if t.size == 0:
            continue
        hs.append(tr[np.maximum(t[:, None] - window + 1 + np.arange(window), 0)])
        fs.append(tr[t[:, None] + 1 + np.arange(horizon)])
        gs.append(np.full(t.size, i))
    if not hs:
        raise ValueError(f"tracks: none is long enough for a history of {window} positions and "
                         f"{horizon} steps ahead ({window + horizon} positions)")
    return np.concatenate(hs), np.concatenate(fs), np.concatenate(gs)


def _check_fit(est: BaseEstimator, tracks: Any, dt: Any, min_length: int = 2) -> list:
    est.dt_ = check_number("dt", dt, greater_than=0)
    return check_tracks(tracks, min_length)


def _check_predict(est: BaseEstimator, history: Any, horizon: Any) -> Tuple[np.ndarray, int]:
    check_is_fitted(est, "dt_", name=type(est).__name__)
    n = check_number("horizon", horizon, integer=True, at_least=1)
    return padded_history(check_history(history), est.window_), int(n)


class ConstantVelocity(BaseEstimator):
    """p_k = p_0 + k (p_0 - p_-1): the last displacement per step held over the horizon."""

    def fit(self, tracks: Sequence[np.ndarray], dt: float) -> "ConstantVelocity":
        _check_fit(self, tracks, dt)
        self.window_ = 2
        return self

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        h, n = _check_predict(self, history, horizon)
        d = h[:, -1] - h[:, -2]
        return h[:, -1, None] + np.arange(1, n + 1)[None, :, None] * d[:, None]


class ConstantTurnRate(BaseEstimator):
    """Constant turn rate and speed, discrete: each step's displacement is the previous one
    rotated by omega, the mean turn per step of the last ``turns`` displacement pairs (each pair's
    turn the wrapped angle between them; 0 where either displacement is below ``still`` metres,
    an agent at rest, whose heading is undefined)."""

    def __init__(self, turns: int = 1, still: float = 1e-6):
        self.turns = turns
        self.still = still

    def fit(self, tracks: Sequence[np.ndarray], dt: float) -> "ConstantTurnRate":
        check_number("turns", self.turns, integer=True, at_least=1)
        check_number("still", self.still, at_least=0)
        _check_fit(self, tracks, dt)
        self.window_ = int(self.turns) + 2
        return self

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        h, n = _check_predict(self, history, horizon)
        d = np.diff(h, axis=1)                                   # (M, turns + 1, 2)
        a, b = d[:, :-1], d[:, 1:]
        cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        dot = np.einsum("mti,mti->mt", a, b)
        moving = (np.hypot(a[..., 0], a[..., 1]) > self.still) & (np.hypot(b[..., 0], b[..., 1]) > self.still)
        omega = np.where(moving, np.arctan2(cross, dot), 0.0).mean(axis=1)   # (M,)
        angles = omega[:, None] * np.arange(1, n + 1)                        # (M, N)
        c, s = np.cos(angles), np.sin(angles)
        last = d[:, -1]
        steps = np.stack([c * last[:, None, 0] - s * last[:, None, 1],
                          s * last[:, None, 0] + c * last[:, None, 1]], axis=-1)
        return h[:, -1, None] + np.cumsum(steps, axis=1)


class LinearPredictor(BaseEstimator):
    """A learned model of the last ``window - 1`` displacements, x_t = [d_t, ..., d_{t-W+2}]
    (d_t = p_t - p_{t-1}, newest first), x_{t+1} = A g(x_t) + b: ``kcpmpc.models.KoopmanModel``
    with the lift ``lift`` (None: the linear one, ``Dictionary([State()])``, an autoregressive
    model; a ``StateRBFLift`` gives a Koopman model), ridge weight ``ridge``, and one input held
    at 1 whose column B is the affine term b. ``predict`` rolls the lifted model out over the
    horizon (with the linear lift through the rollouts' affine map, ``_affine``) and sums the
    predicted displacements onto the present position.

    Learned: ``model_`` (the fitted ``KoopmanModel``), ``dt_``, ``window_``."""

    def __init__(self, window: int = 4, ridge: float = 1e-6, lift: Any = None):
        self.window = window
        self.ridge = ridge
        self.lift = lift

    def fit(self, tracks: Sequence[np.ndarray], dt: float) -> "LinearPredictor":
        w = check_number("window", self.window, integer=True, at_least=2)
        check_number("ridge", self.ridge, at_least=0)
        tracks = _check_fit(self, tracks, dt, min_length=w + 1)
        H, F, _ = track_windows(tracks, w, 1)
        X = self._state(H)
        X_next = self._state(np.concatenate([H[:, 1:], F], axis=1))
        lift = Dictionary([State()]) if self.lift is None else self.lift
        self.model_ = KoopmanModel(lift=lift, ridge=float(self.ridge)).fit(X, np.ones((len(X), 1)), X_next)
        self.window_ = int(w)
        self.__dict__.pop("_maps", None)
        return self

    @staticmethod
    def _state(history: np.ndarray) -> np.ndarray:
        """[d_t, d_{t-1}, ...] (M, 2 (W - 1)) of histories (M, W, 2), newest first."""
        d = np.diff(history, axis=1)[:, ::-1]
        return d.reshape(len(history), -1)

    def _rollout(self, X0: np.ndarray, n: int) -> np.ndarray:
        """The model's displacements (M, n, 2) from the states X0, rolled out n steps."""
        return self.model_.rollout_batch(X0, np.ones((len(X0), n, 1)))[:, 1:, :2]

    def _affine(self, n: int) -> Tuple[np.ndarray, np.ndarray]:
        """With the linear lift the n-step displacements are affine in the state, D = X0 G + g:
        G and g from the model's own rollouts of the zero state and the unit states (computed
        once per horizon), so a step costs one matrix product for all agents."""
        maps = self.__dict__.setdefault("_maps", {})
        if n not in maps:
            dim = 2 * (self.window_ - 1)
            D = self._rollout(np.vstack([np.zeros(dim), np.eye(dim)]), n).reshape(dim + 1, -1)
            maps[n] = (D[1:] - D[0], D[0])
        return maps[n]

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray:
        h, n = _check_predict(self, history, horizon)
        check_is_fitted(self, "model_", name="LinearPredictor")
        X0 = self._state(h)
        if self.lift is None:
            G, g = self._affine(n)
            steps = (X0 @ G + g).reshape(len(h), n, 2)
        else:
            steps = self._rollout(X0, n)
        return h[:, -1, None] + np.cumsum(steps, axis=1)


for _cls in (ConstantVelocity, ConstantTurnRate, LinearPredictor):
    register_model_class(_cls)

#: the predictors by name (``kcpmpc.core.Registry``)
_PREDICTORS: Registry[Callable[..., Predictor]] = Registry(
    "predictor", {"cv": ConstantVelocity, "ctrv": ConstantTurnRate, "learned": LinearPredictor},
    check=callable_factory("predictor"))


def register_predictor(name: str, factory: Callable[..., Predictor], replace: bool = False) -> None:
    """Make ``factory(**options)`` (a class or a function returning a ``Predictor``) known as
    ``name`` to ``make_predictor`` and ``kcpmpc run --predictor``; a name taken by another
    factory needs ``replace=True``."""
    _PREDICTORS.register(name, factory, replace)


def unregister_predictor(name: str) -> None:
    """Forget a registered predictor (a built-in one is restored, not removed)."""
    _PREDICTORS.unregister(name)


def predictor_names() -> Tuple[str, ...]:
    """The registered predictor names, in registration order."""
    return tuple(_PREDICTORS.names())


def make_predictor(name: str, **options: Any) -> Predictor:
    """A fresh (unfitted) predictor of a registered name with ``options``."""
    try:
        factory = _PREDICTORS.get(name)
    except ValueError as exc:
        raise ValueError(f"predictor: {exc}") from None
    predictor = factory(**options)
    if not isinstance(predictor, Predictor):
        raise ValueError(f"predictor {name!r}: its factory did not return a Predictor (fit, predict)")
    return predictor
