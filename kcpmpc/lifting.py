"""Koopman lifts z = g(x) and lifted models z+ = A z + B u (+ sum_i u_i H_i z), fitted by EDMDc.

* ``StateRBFLift``: the EDMD dictionary of the paper, g(x) = [x, cos/sin of the angles, RBFs]
  with thin-plate or Gaussian radial basis functions centred by k-means (a scikit-learn transformer).
* ``KoopmanModel``: ridge least squares for the linear model (EDMDc, Korda & Mezic 2018) or the
  bilinear one (Bruder et al. 2021). The raw state is the first block of z, so the read-out
  x_hat = C z is a selection and constraints on the position stay linear in z.

Why the bilinear model: a control-affine linear lift cannot express that the unicycle's forward
input moves it along its heading (x+ = x + dt v cos th); with cos th and sin th in z, the bilinear
term v * cos th is exact. Both lifts and the models export CasADi ``Function``s for the MPC.
"""
from __future__ import annotations

import types
from pathlib import Path
from typing import Dict, Optional, Sequence

import casadi as ca
import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin, clone
from sklearn.cluster import KMeans

from .data import Trajectories, check_finite, collect_random
from .modelfile import load_model, register_model_class, save_model

__all__ = ["StateRBFLift", "KoopmanModel", "make_model", "save_model", "load_model", "evaluate_model",
           "LIFT_NAMES"]

_NP = types.SimpleNamespace(cos=np.cos, sin=np.sin, log=np.log, exp=np.exp, sqrt=np.sqrt)
_CA = types.SimpleNamespace(cos=ca.cos, sin=ca.sin, log=ca.log, exp=ca.exp, sqrt=ca.sqrt)
_TINY = 1e-300  # r^2 log r at r = 0: 0 * log(tiny) = 0 in numpy and CasADi alike


def angle_trig(cols: list, angle_indices: Sequence[int], m) -> tuple:
    """cos and sin of the angle components (sorted), as lists of columns (numpy or CasADi)."""
    angles = sorted(int(i) for i in angle_indices)
    return [m.cos(cols[i]) for i in angles], [m.sin(cols[i]) for i in angles]


def embedded_state(cols: list, angle_indices: Sequence[int], m, trig: Optional[tuple] = None) -> list:
    """e(x) = [x without its angles, cos x_a, sin x_a]: the state where distances mean something
    (the RBFs and the MLP encoder read it). ``trig`` reuses an ``angle_trig`` already computed."""
    cos, sin = trig if trig is not None else angle_trig(cols, angle_indices, m)
    angles = {int(i) for i in angle_indices}
    return [c for i, c in enumerate(cols) if i not in angles] + cos + sin


class StateRBFLift(TransformerMixin, BaseEstimator):
    """EDMD dictionary g(x) = [x, cos(x_a), sin(x_a), x_s cos(x_a), x_s sin(x_a), psi_1(x), ..., psi_k(x)].

    ``x_a`` are the angle components; psi_j are radial basis functions of the embedded state
    e(x) = [x without angles, cos x_a, sin x_a] around k-means centres c_j:
    thin-plate psi = r^2 log r or Gaussian psi = exp(-(r / length_scale)^2), r = ||e(x) - c_j|| / s.

    Parameters
    ----------
    n_features : total lift dimension p (the paper uses 11); must be at least the state part.
    kernel : ``"thin_plate"`` or ``"gaussian"``.
    angle_indices : state components that are angles.
    product_indices : components x_s (speeds) multiplied by cos/sin of each angle: the velocity
        along the heading, which makes a kinematic vehicle's position update linear in z.
    product_degree : powers x_s^d, d = 1..degree, in those products; 2 also carries the
        first-order effect of turning on the heading velocity (d/dt v cos th = -v^2 tan(delta)/L sin th
        + ...), which halves the 10-step error of the kinematic bicycle.
    length_scale : RBF scale s; ``None`` uses the median distance between centres.
    random_state : seed for k-means.
    """

    KERNELS = ("thin_plate", "gaussian")

    def __init__(self, n_features: int = 11, kernel: str = "thin_plate",
                 angle_indices: Sequence[int] = (), product_indices: Sequence[int] = (),
                 product_degree: int = 1, length_scale: Optional[float] = None,
                 random_state: int = 0):
        self.n_features = n_features
        self.kernel = kernel
        self.angle_indices = angle_indices
        self.product_indices = product_indices
        self.product_degree = product_degree
        self.length_scale = length_scale
        self.random_state = random_state

    # the dictionary, written once for numpy (rows) and CasADi (one column vector)
    def _embed(self, cols: list, m) -> list:
        return embedded_state(cols, self.angle_indices, m)

    def _features(self, cols: list, m) -> list:
        cos, sin = angle_trig(cols, self.angle_indices, m)
        products = [cols[int(s)] ** d * t for d in range(1, int(self.product_degree) + 1)
                    for s in self.product_indices for t in cos + sin]
        out = list(cols) + cos + sin + products
        e = embedded_state(cols, self.angle_indices, m, (cos, sin))
        for c in self.centers_:
            r2 = sum((ej - cj) ** 2 for ej, cj in zip(e, c)) / self.scale_ ** 2
            out.append(0.5 * r2 * m.log(r2 + _TINY) if self.kernel == "thin_plate" else m.exp(-r2))
        return out

    def _check_params(self, n_x: int) -> int:
        if self.kernel not in self.KERNELS:
            raise ValueError(f"kernel must be one of {self.KERNELS}, got {self.kernel!r}")
        for label, idx in (("angle_indices", self.angle_indices), ("product_indices", self.product_indices)):
            bad = [i for i in idx if not 0 <= int(i) < n_x]
            if bad:
                raise ValueError(f"{label} {bad} out of range for a state of dimension {n_x}")
        if isinstance(self.product_degree, bool) or not isinstance(self.product_degree, (int, np.integer)) \
                or self.product_degree < 1:
            raise ValueError(f"product_degree must be an integer >= 1, got {self.product_degree!r}")
        n_state = n_x + 2 * len(self.angle_indices) * (1 + len(self.product_indices) * self.product_degree)
        if isinstance(self.n_features, bool) or int(self.n_features) != self.n_features:
            raise ValueError(f"n_features must be an integer, got {self.n_features!r}")
        if self.n_features < n_state:
            raise ValueError(f"lift dimension n_features={self.n_features} is smaller than the state "
                             f"part of the lift ({n_state}: the state, cos/sin of each angle and "
                             f"their products)")
        return int(self.n_features) - n_state

    def fit(self, X, y=None) -> "StateRBFLift":
        X = check_finite("X", X, ndim=2)
        n_rbf = self._check_params(X.shape[1])
        self.n_features_in_ = X.shape[1]
        E = np.stack(self._embed([X[:, i] for i in range(X.shape[1])], _NP), axis=1)
        if n_rbf == 0:
            self.centers_ = np.zeros((0, E.shape[1]))
        else:
            if len(E) < n_rbf:
                raise ValueError(f"need at least {n_rbf} samples for {n_rbf} RBF centres, got {len(E)}")
            km = KMeans(n_clusters=n_rbf, n_init=4, random_state=self.random_state).fit(E)
            self.centers_ = km.cluster_centers_
        if self.length_scale is not None:
            self.scale_ = float(self.length_scale)
        elif n_rbf >= 2:
            d = np.linalg.norm(self.centers_[:, None] - self.centers_[None], axis=-1)
            self.scale_ = float(np.median(d[np.triu_indices(n_rbf, 1)]))
        else:
            self.scale_ = 1.0
        self.n_features_out_ = int(self.n_features)
        return self

    def transform(self, X) -> np.ndarray:
        X = check_finite("X", X)
        if X.shape[-1] != self.n_features_in_:
            raise ValueError(f"X must have {self.n_features_in_} columns, got shape {X.shape}")
        return np.stack(self._features([X[..., i] for i in range(X.shape[-1])], _NP), axis=-1)

    def casadi_function(self) -> ca.Function:
        """g(x) -> z as a CasADi ``Function`` (SX, so it embeds cheaply in the optimiser)."""
        x = ca.SX.sym("x", self.n_features_in_)
        z = ca.vertcat(*self._features([x[i] for i in range(self.n_features_in_)], _CA))
        return ca.Function("g", [x], [z], ["x"], ["z"])


class KoopmanModel(BaseEstimator):
    """Lifted model z+ = A z + B u [+ sum_i u_i H_i z], x_hat = C z, fitted by ridge least squares.

    EDMDc (Korda & Mezic 2018) when ``bilinear=False``; the bilinear Koopman realisation of
    Bruder et al. 2021 when ``bilinear=True``. ``ridge`` is the Tikhonov weight on the normalised
    normal equations. ``lift`` is any fitted-or-unfitted transformer whose output starts with the
    raw state (``StateRBFLift`` by default).
    """

    def __init__(self, lift=None, bilinear: bool = False, ridge: float = 1e-12):
        self.lift = lift
        self.bilinear = bilinear
        self.ridge = ridge

    @property
    def kind(self) -> str:
        """The lift's name on the command line: ``edmd`` or ``bilinear``."""
        return "bilinear" if self.bilinear else "edmd"

    # -- fitting -------------------------------------------------------------------------
    def _regressors(self, Z: np.ndarray, U: np.ndarray) -> np.ndarray:
        blocks = [Z, U]
        if self.bilinear:
            blocks.append((U[:, :, None] * Z[:, None, :]).reshape(len(Z), -1))
        return np.hstack(blocks)

    def _check_xu(self, X, U, Xn=None):
        X = check_finite("X", X, ndim=2)
        U = check_finite("U", U, ndim=2)
        if len(U) != len(X):
            raise ValueError(f"X and U must have the same number of rows, got {len(X)} and {len(U)}")
        if Xn is not None:
            Xn = check_finite("X_next", Xn, ndim=2, width=X.shape[1])
            if len(Xn) != len(X):
                raise ValueError(f"X_next must have {len(X)} rows, got {len(Xn)}")
        return X, U, Xn

    def fit(self, X, U, X_next) -> "KoopmanModel":
        """Fit on transitions (X, U, X_next); see ``fit_trajectories`` for recorded episodes."""
        X, U, X_next = self._check_xu(X, U, X_next)
        if self.ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {self.ridge}")
        lift = StateRBFLift() if self.lift is None else clone(self.lift)
        self.lift_ = lift.fit(np.vstack([X, X_next]))
        self.n_x_, self.n_u_ = X.shape[1], U.shape[1]
        Z, Zn = self.lift_.transform(X), self.lift_.transform(X_next)
        self._fit_matrices(Z, U, Zn)
        return self

    def fit_trajectories(self, data: Trajectories) -> "KoopmanModel":
        return self.fit(*data.pairs())

    def _fit_matrices(self, Z, U, Zn):
        p, m = Z.shape[1], U.shape[1]
        Phi = self._regressors(Z, U)
        # ridge as an augmented least-squares problem: better conditioned than normal equations
        reg = np.sqrt(self.ridge * len(Phi)) * np.eye(Phi.shape[1])
        W = np.linalg.lstsq(np.vstack([Phi, reg]), np.vstack([Zn, np.zeros((len(reg), p))]),
                            rcond=None)[0].T
        self.A_ = np.ascontiguousarray(W[:, :p])
        self.B_ = np.ascontiguousarray(W[:, p:p + m])
        self.H_ = (np.ascontiguousarray(W[:, p + m:].reshape(p, m, p).transpose(1, 0, 2))
                   if self.bilinear else np.zeros((m, p, p)))
        self.C_ = np.eye(self.n_x_, p)
        self.lift_dim_ = p
        resid = Zn - self.step_lifted(Z, U)
        self.train_rmse_ = float(np.sqrt(np.mean(resid[:, : self.n_x_] ** 2)))

    # -- prediction ------------------------------------------------------------------------
    def lift_state(self, X) -> np.ndarray:
        return self.lift_.transform(X)

    def step_lifted(self, Z: np.ndarray, U: np.ndarray) -> np.ndarray:
        """z+ = A z + B u + sum_i u_i H_i z, row-wise."""
        Zn = Z @ self.A_.T + U @ self.B_.T
        if self.bilinear:
            Zn = Zn + np.einsum("ni,ipq,nq->np", U, self.H_, Z)
        return Zn

    def decode(self, Z: np.ndarray) -> np.ndarray:
        return Z @ self.C_.T

    def predict(self, X, U) -> np.ndarray:
        """One-step prediction x_hat+ = C (A g(x) + B u + ...)."""
        X, U, _ = self._check_xu(X, U)
        return self.decode(self.step_lifted(self.lift_state(X), U))

    def rollout(self, x0, U) -> np.ndarray:
        """Open-loop N-step prediction in the lifted space (no re-lifting): (N + 1, n_x)."""
        x0 = check_finite("x0", x0, ndim=1, width=self.n_x_)
        U = check_finite("U", U, ndim=2, width=self.n_u_)
        z = self.lift_state(x0[None])
        out = [x0]
        for u in U:
            z = self.step_lifted(z, u[None])
            out.append(self.decode(z)[0])
        return np.array(out)

    def rollout_batch(self, X0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Rollouts from many initial states at once: X0 (K, n_x), U (K, N, n_u) -> (K, N + 1, n_x)."""
        z = self.lift_state(X0)
        out = [X0]
        for k in range(U.shape[1]):
            z = self.step_lifted(z, U[:, k])
            out.append(self.decode(z))
        return np.stack(out, axis=1)

    # -- CasADi exports ----------------------------------------------------------------------
    def casadi_functions(self) -> Dict[str, ca.Function]:
        """``lift`` g(x) -> z, ``step`` F(z, u) -> z+, ``readout`` C z -> x_hat, ``predict`` (x, u) -> x_hat+."""
        p, m = self.lift_dim_, self.n_u_
        z, u = ca.SX.sym("z", p), ca.SX.sym("u", m)
        zn = ca.mtimes(ca.DM(self.A_), z) + ca.mtimes(ca.DM(self.B_), u)
        if self.bilinear:
            for i in range(m):
                zn = zn + u[i] * ca.mtimes(ca.DM(self.H_[i]), z)
        g = self.lift_.casadi_function()
        step = ca.Function("F", [z, u], [zn], ["z", "u"], ["z_next"])
        readout = ca.Function("C", [z], [ca.mtimes(ca.DM(self.C_), z)], ["z"], ["x"])
        x = ca.SX.sym("x", self.n_x_)
        predict = ca.Function("predict", [x, u], [readout(step(g(x), u))], ["x", "u"], ["x_next"])
        return {"lift": g, "step": step, "readout": readout, "predict": predict}

    # -- persistence -------------------------------------------------------------------------
    def save(self, path: str | Path, extra: Optional[dict] = None) -> None:
        """``kcpmpc.modelfile.save_model``: one data-only file, written atomically."""
        save_model(self, path, extra)


register_model_class(StateRBFLift)
register_model_class(KoopmanModel)


LIFT_NAMES = ("edmd", "bilinear", "mlp")


def make_model(lift: str, system, dim: int = 11, seed: int = 0, **options) -> KoopmanModel:
    """An unfitted model by name: ``edmd`` (linear EDMDc), ``bilinear`` or ``mlp`` (Lusch et al. 2018).

    ``options`` go to the model (``ridge``; for ``mlp`` the training settings, see ``kcpmpc.encoder``).
    """
    if lift not in LIFT_NAMES:
        raise ValueError(f"unknown lift {lift!r}; known lifts: {', '.join(LIFT_NAMES)}")
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)):
        raise ValueError(f"dim must be an integer, got {dim!r}")
    speeds = tuple(i for i in range(system.n_x)
                   if i not in system.position_indices and i not in system.angle_indices)
    degree = 2 if speeds else 1
    n_state = system.n_x + 2 * len(system.angle_indices) * (1 + len(speeds) * degree)
    if dim < n_state:
        raise ValueError(f"lift dimension {dim} is smaller than the state part of the lift "
                         f"({n_state} for {system.name}: the state, cos/sin of each angle and "
                         f"their products with the speeds)")
    if lift == "mlp":
        from .encoder import MLPKoopman
        return MLPKoopman(n_features=dim, angle_indices=tuple(system.angle_indices),
                          random_state=seed, **options)
    rbf = StateRBFLift(n_features=dim, kernel="thin_plate", angle_indices=tuple(system.angle_indices),
                       product_indices=speeds, product_degree=degree, random_state=seed)
    return KoopmanModel(lift=rbf, bilinear=(lift == "bilinear"), **options)


def evaluate_model(model, system, seed: int = 1, n_episodes: int = 50, steps: int = 50,
                   horizon: int = 10, process_std=None, input_std=None) -> dict:
    """Held-out accuracy on fresh random-excitation data: one-step position error and the
    ``horizon``-step open-loop position error (rolled out in the lifted space), median and q98."""
    data = collect_random(system, n_episodes, steps, seed=seed, process_std=process_std,
                          input_std=input_std)
    pos = list(system.position_indices)
    X, U, Xn = data.pairs()
    one = np.linalg.norm(model.predict(X, U)[:, pos] - Xn[:, pos], axis=1)
    xs, us = data.windows(horizon)
    roll = model.rollout_batch(xs[:, 0], us)
    multi = np.linalg.norm(roll[:, -1][:, pos] - xs[:, -1][:, pos], axis=1)
    stats = lambda e: {"median": float(np.median(e)), "q98": float(np.quantile(e, 0.98))}
    return {"one_step_position_error": stats(one), "horizon_position_error": stats(multi),
            "horizon": horizon, "lift": model.kind, "dim": int(model.lift_dim_)}
