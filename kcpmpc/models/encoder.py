"""A learned Koopman lift: a small MLP encoder trained with the losses of Lusch et al. 2018.

Lusch, Kutz & Brunton, "Deep learning for universal linear embeddings of nonlinear dynamics",
Nature Communications 9, 4950 (2018), adapted to control and to this package's convention that the
raw state is the first block of z:

    z = g(x) = [x, cos(x_a), sin(x_a), phi_theta(e(x))],   z+ = A z + B u,   x_hat = C z,

with ``x_a`` the angle components, e(x) = [x without angles, cos x_a, sin x_a] the embedded state
and phi_theta a tanh MLP. ``mlp-bilinear`` (``bilinear=True``) couples the input with z as the
bilinear model does, z+ = A z + B m(w) + sum_j m_j(w) H_j z with the lifted input w = h(C z, u)
of ``KoopmanModel`` (u itself, or an input dictionary): Lusch's model is linear in u, so it cannot
express that a vehicle's forward input moves it along its heading, and reaches no example in
closed loop; with the coupling it can. A, B and H are trained with the weights. Because the decoder is the fixed read-out C, Lusch's reconstruction loss
||x - C g(x)|| vanishes by construction; its place is taken by the one-step state prediction error.
The training loss, on windows of ``window`` steps (all errors of the state divided by the standard
deviation of the one-step state increments, so that position and heading count alike):

* ``reconstruction``: mean squared one-step state error x_{k+1} - C (A g(x_k) + B u_k), every k;
* ``linear dynamics``: g(x_{k+1}) - (A g(x_k) + B u_k) in the lifted space, every k, each feature
  divided by the batch variance of its own increments, so that shrinking phi does not lower it
  (otherwise phi collapses to a constant);
* ``prediction``: mean squared state error of the open-loop rollout in the lifted space from the
  first state of each window, x_{k+i} - C (A^i g(x_k) + sum_j A^(i-1-j) B u_{k+j}), i = 1..window;
* ``infinity``: the largest absolute one-step or rollout state error in the batch (Lusch's L_inf);
* plus ``l2`` times the squared MLP weights (biases, A and B are not penalised).

The loss is one CasADi MX graph in the parameter vector theta = [MLP weights, vec A, vec B] and a
minibatch given as matrices (columns are samples), so the graph does not grow with the batch size;
it and its exact reverse-mode gradient are built once per batch size and evaluated per minibatch.
Adam updates theta; A and B start from the EDMDc least-squares solution for the initial random
features; early stopping keeps the parameters of the best validation loss. Finally A and B are
refitted by least squares on the learned features, and the refit is kept only if it does not raise
the validation loss (``refit_`` says which). The result is an ordinary ``KoopmanModel``: predict,
rollout, the CasADi exports and save/load work unchanged.
"""
from __future__ import annotations

import time
from typing import List, Sequence, Tuple

import casadi as ca
import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin
from tqdm.auto import tqdm

from .data import Trajectories, check_finite
from .dictionary import CASADI, Dictionary, embedded_state, free_features, monomials, state_blocks
from .lifting import KoopmanModel, lifted_input, register_lift, register_model, state_structure
from ..core import check_number

__all__ = ["MLPLift", "MLPKoopman", "mlp_model", "mlp_bilinear_model"]


class MLPLift(TransformerMixin, BaseEstimator):
    """Lift g(x) = [s(x), phi(e(x))]: the fixed state part s(x) = [x, cos(x_a), sin(x_a),
    x_s^d cos(x_a), x_s^d sin(x_a)] (``kcpmpc.models.dictionary.state_blocks``, as in ``StateRBFLift``)
    and phi a tanh MLP with a linear output layer.

    Parameters
    ----------
    n_features : total lift dimension p; at least the state part.
    angle_indices : state components that are angles.
    hidden : widths of the hidden layers (tanh).
    random_state : seed of the Xavier initialisation done by ``fit``.
    product_indices, product_degree : the speeds x_s and the powers d of the state part.

    ``fit(X)`` only sets the input normalisation (mean and standard deviation of e(x)) and draws the
    initial weights; the weights are trained by ``MLPKoopman``. Learned attributes, all numpy arrays
    so that ``save_model`` stores them: ``W0_, b0_, ..., W{L}_, b{L}_`` (L = len(hidden)),
    ``mean_``, ``std_``; plus ``state_part_`` (the fitted ``Dictionary`` of s), ``n_features_in_``
    and ``n_features_out_``.
    """

    def __init__(self, n_features: int = 11, angle_indices: Sequence[int] = (),
                 hidden: Sequence[int] = (32, 32), random_state: int = 0,
                 product_indices: Sequence[int] = (), product_degree: int = 1):
        self.n_features = n_features
        self.angle_indices = angle_indices
        self.hidden = hidden
        self.random_state = random_state
        self.product_indices = product_indices
        self.product_degree = product_degree

    # -- structure -------------------------------------------------------------------------
    def _check_params(self, n_x: int) -> int:
        """Validate the settings for a state of dimension ``n_x``; returns the MLP output size."""
        bad = [i for i in self.angle_indices if not 0 <= int(i) < n_x]
        if bad:
            raise ValueError(f"angle_indices {bad} out of range for a state of dimension {n_x}")
        bad = [i for i in self.product_indices if not 0 <= int(i) < n_x]
        if bad:
            raise ValueError(f"product_indices {bad} out of range for a state of dimension {n_x}")
        n_free = free_features(self.n_features, n_x, self.angle_indices, self.product_indices,
                               self.product_degree)
        if (len(self.hidden) == 0 or
                any(isinstance(h, bool) or int(h) != h or h < 1 for h in self.hidden)):
            raise ValueError(f"hidden must be a non-empty sequence of positive integers, got {self.hidden!r}")
        return n_free

    def _layer_sizes(self, n_x: int) -> List[int]:
        return [n_x + len(self.angle_indices), *(int(h) for h in self.hidden), self._check_params(n_x)]

    def _shapes(self) -> List[Tuple[str, Tuple[int, ...]]]:
        sizes = self._layer_sizes(self.n_features_in_)
        out = []
        for i in range(len(sizes) - 1):
            out += [(f"W{i}_", (sizes[i + 1], sizes[i])), (f"b{i}_", (sizes[i + 1],))]
        return out

    def n_params(self) -> int:
        """The number of weights (the length of ``get_theta``)."""
        return int(sum(np.prod(s) for _, s in self._shapes()))

    def get_theta(self) -> np.ndarray:
        """The weights as one vector (matrices column-major, as CasADi reshapes them)."""
        return np.concatenate([getattr(self, k).ravel(order="F") for k, _ in self._shapes()])

    def set_theta(self, theta: np.ndarray) -> "MLPLift":
        theta = np.asarray(theta, dtype=float)
        pos = 0
        for k, shape in self._shapes():
            n = int(np.prod(shape))
            setattr(self, k, np.ascontiguousarray(theta[pos:pos + n].reshape(shape, order="F")))
            pos += n
        return self

    # -- fitting and evaluation --------------------------------------------------------------
    def _embed(self, cols: list, m) -> list:
        return embedded_state(cols, self.angle_indices, m)

    def fit(self, X, y=None) -> "MLPLift":
        """Input normalisation from X and a seeded Xavier initialisation of the weights."""
        X = check_finite("X", X, ndim=2)
        self._check_params(X.shape[1])
        self.n_features_in_ = int(X.shape[1])
        self.n_features_out_ = int(self.n_features)
        self.state_part_ = Dictionary(state_blocks(self.angle_indices, self.product_indices,
                                                   self.product_degree)).fit(X)
        E = np.stack(self._embed([X[:, i] for i in range(X.shape[1])], np), axis=1)
        std = E.std(axis=0)
        self.mean_ = E.mean(axis=0)
        self.std_ = np.where(std > 1e-12, std, 1.0)
        rng = np.random.default_rng(self.random_state)
        for k, shape in self._shapes():
            if k.startswith("W"):
                a = np.sqrt(6.0 / (shape[0] + shape[1]))
                setattr(self, k, rng.uniform(-a, a, size=shape))
            else:
                setattr(self, k, np.zeros(shape))
        return self

    def _weights(self) -> List[Tuple[np.ndarray, np.ndarray]]:
        n = len(self._shapes()) // 2
        return [(getattr(self, f"W{i}_"), getattr(self, f"b{i}_")) for i in range(n)]

    def transform(self, X) -> np.ndarray:
        """g(x) for X of shape (..., n_x) -> (..., n_features)."""
        X = check_finite("X", X)
        if X.shape[-1] != self.n_features_in_:
            raise ValueError(f"X must have {self.n_features_in_} columns, got shape {X.shape}")
        cols = [X[..., i] for i in range(X.shape[-1])]
        h = (np.stack(self._embed(cols, np), axis=-1) - self.mean_) / self.std_
        layers = self._weights()
        for W, b in layers[:-1]:
            h = np.tanh(h @ W.T + b)
        phi = h @ layers[-1][0].T + layers[-1][1]
        return np.concatenate([self.state_part_.transform(X), phi], axis=-1)

    def symbolic(self, X, layers=None):
        """g applied to the columns of a CasADi matrix X (n_x, N); ``layers`` are the (W, b) pairs,
        symbolic or numeric (default: the fitted weights)."""
        layers = [(ca.DM(W), ca.DM(b)) for W, b in self._weights()] if layers is None else layers
        n = X.shape[1]
        rows = [X[i, :] for i in range(X.shape[0])]
        E = ca.vertcat(*self._embed(rows, ca))
        h = (E - ca.repmat(ca.DM(self.mean_), 1, n)) / ca.repmat(ca.DM(self.std_), 1, n)
        for W, b in layers[:-1]:
            h = ca.tanh(ca.mtimes(W, h) + ca.repmat(b, 1, n))
        phi = ca.mtimes(layers[-1][0], h) + ca.repmat(layers[-1][1], 1, n)
        return ca.vertcat(*self.state_part_.features(rows, None, CASADI), phi)

    def symbolic_layers(self, theta) -> list:
        """Split a symbolic weight vector (layout of ``get_theta``) into (W, b) pairs."""
        mats, pos = [], 0
        for _, shape in self._shapes():
            n = int(np.prod(shape))
            mats.append(ca.reshape(theta[pos:pos + n], shape[0], shape[1] if len(shape) > 1 else 1))
            pos += n
        return list(zip(mats[0::2], mats[1::2]))

    def casadi_function(self) -> ca.Function:
        """g(x) -> z as a CasADi ``Function`` (SX), equal to ``transform``."""
        x = ca.SX.sym("x", self.n_features_in_)
        return ca.Function("g", [x], [self.symbolic(x)], ["x"], ["z"])


def _batch_matrices(Xw: np.ndarray, Uw: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Windows (N, L + 1, n_x), (N, L, n_u) -> time-major column blocks (n_x, (L + 1) N), (n_u, L N)."""
    return (np.ascontiguousarray(Xw.transpose(1, 0, 2).reshape(-1, Xw.shape[2]).T),
            np.ascontiguousarray(Uw.transpose(1, 0, 2).reshape(-1, Uw.shape[2]).T))


class MLPKoopman(KoopmanModel):
    """Koopman model z+ = A z + B u (or, bilinear, + sum_j m_j(w) H_j z) with a learned MLP lift
    (``MLPLift``), trained end to end.

    Parameters
    ----------
    n_features, angle_indices, hidden, product_indices, product_degree : the lift (see ``MLPLift``).
    window : steps of the multi-step prediction loss (episodes shorter than this are not used).
    epochs, batch_size, learning_rate : Adam over shuffled minibatches of windows.
    weights : (reconstruction, linear dynamics, multi-step prediction, infinity norm) loss weights.
    l2 : weight decay on the MLP weights.
    patience : early stopping after this many epochs without a better validation loss.
    validation_fraction : share of the episodes held out for validation (split by episode).
    random_state : seed of the initialisation, the split and the shuffling (fits are deterministic
        unless ``max_seconds`` cuts the training).
    progress : show a tqdm bar with the train and validation losses.
    max_seconds : wall-clock limit of the fit (checked after every minibatch).
    lift, bilinear, ridge, inputs, input_degree : as in ``KoopmanModel``; ``lift`` is only accepted
        so that ``load_model`` can rebuild the model (the fitted lift is always
        ``MLPLift`` of the same settings); ``bilinear`` couples the lifted input
        with z (z+ = A z + B m(w) + sum_j m_j(w) H_j z: ``mlp-bilinear``; H is trained with A and
        B), ``inputs`` and ``input_degree`` lift the input, ``ridge`` regularises the
        least-squares A, B, H.
    learned_inputs : r > 0 learns the input map as well (``mlp-input``): r features
        psi_theta(x_hat, u) (one tanh layer of ``hidden[0]`` units on the normalised embedded
        state and input) join the lifted input w before its monomials, trained with the rest.

    Use ``fit_trajectories(data)``: the multi-step loss needs episodes. ``fit(X, U, X_next)`` raises.
    After fitting: ``A_, B_, H_`` (zeros), ``C_``, ``lift_``, ``lift_dim_``, ``n_x_``, ``n_u_``,
    ``train_rmse_`` (one-step state RMSE on the training transitions), ``train_loss_`` and
    ``val_loss_`` (per epoch; index 0 is before training, evaluated on the whole sets; the training
    loss of later epochs is the mean over the epoch's minibatches), ``best_epoch_``, ``n_epochs_``,
    ``refit_``, ``fit_seconds_``.
    """

    def __init__(self, n_features: int = 11, angle_indices: Sequence[int] = (),
                 hidden: Sequence[int] = (32, 32), window: int = 10, epochs: int = 200,
                 batch_size: int = 256, learning_rate: float = 1e-3,
                 weights: Sequence[float] = (1.0, 1.0, 0.3, 1e-3), l2: float = 1e-6,
                 patience: int = 20, validation_fraction: float = 0.2, random_state: int = 0,
                 progress: bool = True, max_seconds: float = 60.0, lift=None,
                 bilinear: bool = False, ridge: float = 1e-12, inputs=None, input_degree: int = 1,
                 product_indices: Sequence[int] = (), product_degree: int = 1, learned_inputs: int = 0):
        super().__init__(lift=lift, bilinear=bilinear, ridge=ridge, inputs=inputs,
                         input_degree=input_degree)
        self.product_indices = product_indices
        self.product_degree = product_degree
        self.learned_inputs = learned_inputs
        self.n_features = n_features
        self.angle_indices = angle_indices
        self.hidden = hidden
        self.window = window
        self.epochs = epochs
        self.batch_size = batch_size
        self.learning_rate = learning_rate
        self.weights = weights
        self.l2 = l2
        self.patience = patience
        self.validation_fraction = validation_fraction
        self.random_state = random_state
        self.progress = progress
        self.max_seconds = max_seconds

    @property
    def kind(self) -> str:
        if self.learned_inputs:
            return "mlp-input"
        return "mlp-bilinear" if self.bilinear else "mlp"

    # -- the learned input map -----------------------------------------------------------------
    def _net_shapes(self) -> List[Tuple[str, Tuple[int, int]]]:
        n_in, width, r = len(self.in_mean_), int(self.hidden[0]), int(self.learned_inputs)
        return [("Wi0_", (width, n_in)), ("bi0_", (width, 1)), ("Wi1_", (r, width)), ("bi1_", (r, 1))]

    def _net_vector(self) -> np.ndarray:
        if not self.learned_inputs:
            return np.zeros(0)
        return np.concatenate([getattr(self, k).ravel(order="F") for k, _ in self._net_shapes()])

    def _set_net(self, vector: np.ndarray) -> None:
        pos = 0
        for k, shape in (self._net_shapes() if self.learned_inputs else ()):
            n = shape[0] * shape[1]
            setattr(self, k, np.ascontiguousarray(vector[pos:pos + n].reshape(shape, order="F")))
            pos += n

    def _input_net(self, x: list, u: list, m, net=None) -> list:
        """psi(x_hat, u): a one-hidden-layer tanh network of the normalised embedded state and
        input (``hidden[0]`` units), ``learned_inputs`` outputs; ``net`` are symbolic weights
        (W0, b0, W1, b1) during training, else the fitted ones."""
        W0, b0, W1, b1 = net if net is not None else [getattr(self, k) for k, _ in self._net_shapes()]
        h0 = [(c - mu) / sd for c, mu, sd in zip(embedded_state(x, self.angle_indices, m) + list(u),
                                                 self.in_mean_, self.in_std_)]
        hid = [m.tanh(sum(W0[k, i] * h0[i] for i in range(len(h0))) + b0[k, 0]) for k in range(W0.shape[0])]
        return [sum(W1[r, k] * hid[k] for k in range(len(hid))) + b1[r, 0] for r in range(W1.shape[0])]

    def _lifted_input(self, x: list, u: list, m, net=None) -> list:
        w = self._input_features(x, u, m)
        if self.learned_inputs:
            w = w + self._input_net(x, u, m, net)
        return monomials(w, self.input_degree)

    # -- checks ------------------------------------------------------------------------------
    def _check_settings(self) -> None:
        for name in ("window", "epochs", "batch_size", "patience"):
            check_number(name, getattr(self, name), integer=True, at_least=1)
        check_number("learned_inputs", self.learned_inputs, integer=True, at_least=0)
        for name in ("learning_rate", "max_seconds"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)!r}")
        for name in ("l2", "ridge"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        w = np.asarray(self.weights, dtype=float)
        if w.shape != (4,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w[[0, 2]] > 0):
            raise ValueError("weights must be 4 finite numbers >= 0 (reconstruction, linear dynamics, "
                             "prediction, infinity norm) with a positive reconstruction or prediction "
                             f"weight, got {self.weights!r}")
        if self.lift is not None:
            own = self._new_lift().get_params()
            other = self.lift.get_params() if isinstance(self.lift, MLPLift) else None
            norm = lambda p: {k: (tuple(v) if isinstance(v, (list, tuple)) else v)
                              for k, v in p.items() if k != "random_state"}
            if other is None or norm(own) != norm(other):
                raise ValueError("lift must be None or an MLPLift with the model's n_features, "
                                 f"angle_indices and hidden, got {self.lift!r}")

    def _new_lift(self) -> MLPLift:
        return MLPLift(n_features=self.n_features, angle_indices=tuple(self.angle_indices),
                       hidden=tuple(self.hidden), random_state=self.random_state,
                       product_indices=tuple(self.product_indices), product_degree=self.product_degree)

    # -- fitting -----------------------------------------------------------------------------
    def fit(self, X, U, X_next):
        raise ValueError("MLPKoopman is trained on whole episodes (its multi-step loss needs windows "
                         "and the validation split is by episode): use fit_trajectories(data)")

    def _loss_function(self, n: int) -> ca.Function:
        """loss(theta, X, U) -> (loss, gradient, [reconstruction, linear, prediction, infinity])
        for ``n`` windows given as time-major column blocks (see ``_batch_matrices``)."""
        cache = self.__dict__.setdefault("_loss_cache", {})
        if n in cache:
            return cache[n]
        lift, L = self._lift, int(self.window)
        nx, nu, p, nw, q = self._nx, self._nu, int(self.n_features), lift.n_params(), self._nq
        nh = q * p * p if self.bilinear else 0
        nn = self._net_vector().size
        theta = ca.MX.sym("theta", nw + p * p + p * q + nh + nn)
        X = ca.MX.sym("X", nx, (L + 1) * n)
        U = ca.MX.sym("U", nu, L * n)
        layers = lift.symbolic_layers(theta[:nw])
        A = ca.reshape(theta[nw:nw + p * p], p, p)
        B = ca.reshape(theta[nw + p * p:nw + p * p + p * q], p, q)
        Hs = ca.reshape(theta[nw + p * p + p * q:nw + p * p + p * q + nh], q * p, p) if self.bilinear else None
        net, pos = [], nw + p * p + p * q + nh
        for _, (r, c) in (self._net_shapes() if nn else ()):
            net.append(ca.reshape(theta[pos:pos + r * c], r, c))
            pos += r * c

        def step(Z, Uk):  # z+ = A z + B m(w) + sum_j m_j(w) H_j z, w = h(C z, u), column-wise
            M = self._lifted_input([Z[i, :] for i in range(nx)], [Uk[j, :] for j in range(nu)], CASADI,
                                   net or None)
            out = ca.mtimes(A, Z) + ca.mtimes(B, ca.vertcat(*M))
            if Hs is not None:
                Y = ca.mtimes(Hs, Z)
                for j, mj in enumerate(M):
                    out = out + Y[j * p:(j + 1) * p, :] * ca.repmat(mj, p, 1)
            return out

        scale = ca.repmat(ca.DM(1.0 / self._dx_scale), 1, L * n)
        G = lift.symbolic(X, layers)
        Z0, Z1 = G[:, :L * n], G[:, n:]
        Zp = step(Z0, U)
        E1 = (X[:, n:] - Zp[:nx, :]) * scale
        rec = ca.sumsqr(E1) / (nx * L * n)
        inc = ca.sum2((Z1 - Z0) ** 2)
        lin = ca.sum1(ca.sum2((Z1 - Zp) ** 2) / (inc + 1e-12 * (1 + ca.sum1(inc)))) / p
        z, errs = G[:, :n], []
        for i in range(L):
            z = step(z, U[:, i * n:(i + 1) * n])
            errs.append(X[:, (i + 1) * n:(i + 2) * n] - z[:nx, :])
        Ek = ca.horzcat(*errs) * scale
        pred = ca.sumsqr(Ek) / (nx * L * n)
        inf = ca.fmax(ca.mmax(ca.fabs(E1)), ca.mmax(ca.fabs(Ek)))
        reg = sum(ca.sumsqr(W) for W, _ in layers)
        w = [float(v) for v in self.weights]
        loss = w[0] * rec + w[1] * lin + w[2] * pred + w[3] * inf + float(self.l2) * reg
        fn = ca.Function("loss", [theta, X, U], [loss, ca.gradient(loss, theta), ca.vertcat(rec, lin, pred, inf)],
                         ["theta", "X", "U"], ["loss", "grad", "parts"])
        cache[n] = fn
        return fn

    def _matrices(self) -> np.ndarray:
        """vec A, vec B, (bilinear) vec [H_1; ...; H_q] and the learned input map's weights,
        column-major: the tail of theta."""
        parts = [self.A_.ravel(order="F"), self.B_.ravel(order="F")]
        if self.bilinear:
            parts.append(self.H_.reshape(-1, self.H_.shape[2]).ravel(order="F"))
        return np.concatenate(parts + [self._net_vector()])

    def _loss(self, theta, batch, grad: bool = False):
        Xb, Ub = batch
        out = self._loss_function(Xb.shape[1] // (int(self.window) + 1))(theta, Xb, Ub)
        return (float(out[0]), np.asarray(out[1]).ravel()) if grad else float(out[0])

    def _init_net(self, X: np.ndarray, U: np.ndarray) -> None:
        """Normalisation of the learned input map's inputs and a seeded Xavier initialisation."""
        if not self.learned_inputs:
            return
        E = np.stack(embedded_state([X[:, i] for i in range(X.shape[1])], self.angle_indices, np), axis=1)
        EU = np.hstack([E, U])
        std = EU.std(axis=0)
        self.in_mean_, self.in_std_ = EU.mean(axis=0), np.where(std > 1e-12, std, 1.0)
        rng = np.random.default_rng([self.random_state, 1])
        for k, shape in self._net_shapes():
            a = np.sqrt(6.0 / (shape[0] + shape[1])) if k.startswith("W") else 0.0
            setattr(self, k, rng.uniform(-a, a, size=shape))

    def fit_trajectories(self, data: Trajectories) -> "MLPKoopman":
        """Train on recorded episodes, split by episode into training and validation sets."""
        if not isinstance(data, Trajectories):
            raise ValueError(f"data must be Trajectories, got {type(data).__name__}")
        self._check_settings()
        for i, (x, u) in enumerate(zip(data.states, data.inputs)):
            check_finite(f"states of episode {i}", x, ndim=2)
            check_finite(f"inputs of episode {i}", u, ndim=2)
        start = time.perf_counter()
        train, val = data.split(self.validation_fraction, seed=self.random_state)
        L = int(self.window)
        tr_w, va_w = train.windows(L), val.windows(L)
        X, U, Xn = train.pairs()
        self._nx, self._nu = X.shape[1], U.shape[1]
        self._lift = self._new_lift().fit(np.concatenate(train.states))
        dx = (Xn - X).std(axis=0)
        self._dx_scale = np.where(dx > 1e-12, dx, 1.0)
        self.__dict__.pop("_loss_cache", None)

        # A, B of EDMDc for the initial random features
        self.n_x_, self.n_u_ = self._nx, self._nu
        Z, Zn = self._lift.transform(X), self._lift.transform(Xn)
        self._fit_inputs(X, U, Xn)
        self._init_net(X, U)
        self._nq = self._input_matrix(X[:1], U[:1]).shape[1]
        self._fit_matrices(Z, U, Zn)
        theta = np.concatenate([self._lift.get_theta(), self._matrices()])

        val_batch = _batch_matrices(*va_w)
        train_loss = [self._loss(theta, _batch_matrices(*tr_w))]
        val_loss = [self._loss(theta, val_batch)]
        best, best_epoch = theta.copy(), 0
        rng = np.random.default_rng(self.random_state)
        m, v, t = np.zeros_like(theta), np.zeros_like(theta), 0
        b1, b2, eps, lr = 0.9, 0.999, 1e-8, float(self.learning_rate)
        n_win, bs = len(tr_w[0]), int(self.batch_size)
        out_of_time = False
        bar = tqdm(range(1, int(self.epochs) + 1), disable=None if self.progress else True, desc="MLP Koopman", leave=False)
        for epoch in bar:
            order = rng.permutation(n_win)
            losses = []
            for s in range(0, n_win, bs):
                idx = order[s:s + bs]
                value, g = self._loss(theta, _batch_matrices(tr_w[0][idx], tr_w[1][idx]), grad=True)
                t += 1  # Adam (Kingma & Ba 2015)
                m = b1 * m + (1 - b1) * g
                v = b2 * v + (1 - b2) * g * g
                theta = theta - lr * (m / (1 - b1 ** t)) / (np.sqrt(v / (1 - b2 ** t)) + eps)
                losses.append(value)
                if time.perf_counter() - start > self.max_seconds:
                    out_of_time = True
                    break
            train_loss.append(float(np.mean(losses)))
            val_loss.append(self._loss(theta, val_batch))
            if not np.isfinite(val_loss[-1]):
                break
            if val_loss[-1] < val_loss[best_epoch]:
                best, best_epoch = theta.copy(), epoch
            bar.set_postfix(train=f"{train_loss[-1]:.4g}", val=f"{val_loss[-1]:.4g}", best=best_epoch)
            if out_of_time or epoch - best_epoch >= self.patience:
                break
        bar.close()

        # best parameters, then A, B refitted by least squares if that does not hurt validation
        nw, p = self._lift.n_params(), int(self.n_features)
        q = self._nq
        nh = q * p * p if self.bilinear else 0
        self._lift.set_theta(best[:nw])
        self._set_net(best[nw + p * p + p * q + nh:])
        Z, Zn = self._lift.transform(X), self._lift.transform(Xn)
        self._fit_matrices(Z, U, Zn)
        refit = np.concatenate([best[:nw], self._matrices()])
        self.refit_ = bool(self._loss(refit, val_batch) <= val_loss[best_epoch])
        if not self.refit_:
            self.A_ = best[nw:nw + p * p].reshape(p, p, order="F").copy()
            self.B_ = best[nw + p * p:nw + p * p + p * q].reshape(p, q, order="F").copy()
            if self.bilinear:
                self.H_ = (best[nw + p * p + p * q:nw + p * p + p * q + nh]
                           .reshape(q * p, p, order="F").reshape(q, p, p).copy())
            resid = Zn - self.step_lifted(Z, U)
            self.train_rmse_ = float(np.sqrt(np.mean(resid[:, :self.n_x_] ** 2)))
        self.lift_ = self._lift
        self.train_loss_ = np.array(train_loss)
        self.val_loss_ = np.array(val_loss)
        self.best_epoch_ = int(best_epoch)
        self.n_epochs_ = len(train_loss) - 1
        self.fit_seconds_ = float(time.perf_counter() - start)
        for k in ("_lift", "_loss_cache", "_nx", "_nu", "_nq", "_dx_scale"):
            self.__dict__.pop(k, None)
        return self


register_model(MLPKoopman, MLPLift)


def mlp_model(system, dim: int, seed: int, **options) -> MLPKoopman:
    """The ``mlp`` model of a system: the MLP lift of its state structure, linear in u."""
    return MLPKoopman(n_features=dim, random_state=seed, **state_structure(system), **options)


def mlp_bilinear_model(system, dim: int, seed: int, **options) -> MLPKoopman:
    """The ``mlp-bilinear`` model of a system: ``mlp`` with the system's lifted input coupled with
    z (``mlp-input``: with ``learned_inputs=2`` learned input features as well)."""
    inputs, input_degree = lifted_input(system)
    return mlp_model(system, dim, seed, **{"bilinear": True, "inputs": inputs, "input_degree": input_degree,
                                           **options})


register_lift("mlp", mlp_model)
register_lift("mlp-bilinear", mlp_bilinear_model)
register_lift("mlp-input", lambda system, dim, seed, **o: mlp_bilinear_model(system, dim, seed,
                                                                             **{"learned_inputs": 2, **o}))
