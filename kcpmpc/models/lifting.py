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

import importlib
import math
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import casadi as ca
import numpy as np
from sklearn.base import BaseEstimator, clone

from .data import Trajectories, check_finite, collect_random
from .dictionary import (BLOCKS, CASADI, NUMPY, RBF, Components, Dictionary, Inputs, Map, Product,
                         RateLimit, Saturation, free_features, monomials, state_blocks)
from .modelfile import load_model, register_model_class, save_model
from ..core import one_thread, check_number
from ..core import names
from ..world import KinematicBicycle, System, Unicycle, system_class

__all__ = ["StateRBFLift", "KoopmanModel", "make_model", "fit_model", "save_model", "load_model",
           "evaluate_model", "horizon_position_errors", "select_ridge", "RIDGE_PATH",
           "RIDGE_PATH_LIFTS", "RIDGE_SLACK", "register_input_dictionary", "LIFT_NAMES",
           "AUTO_CANDIDATES", "register_lift", "lift_names", "lifted_input", "state_structure", "rbf_model",
           "LIFTS", "saturation_model", "input_delay", "INPUT_DICTIONARIES", "unicycle_inputs", "bicycle_inputs", "ackermann_inputs",
           "rate_limited_diff_inputs", "rate_limited_acker_inputs"]


class StateRBFLift(Dictionary):
    """EDMD dictionary g(x) = [x, cos(x_a), sin(x_a), x_s^d cos(x_a), x_s^d sin(x_a), psi_1(x), ..., psi_k(x)].

    A preset of ``Dictionary``: the blocks ``State()``, ``Trig(angles)``, for each speed x_s
    ``Product([Polynomial((s,), product_degree), Trig(angles)])`` and ``RBF(k)``, with k the
    remaining dimension. ``x_a`` are the angle components; psi_j are radial basis functions of
    the embedded state e(x) = [x without angles, cos x_a, sin x_a] around k-means centres c_j:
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
        + ...).
    length_scale : RBF scale s; ``None`` uses the median distance between centres.
    random_state : seed for k-means.
    """

    KERNELS = RBF.KERNELS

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

    inputs = False

    def _make_blocks(self, n_x: int) -> list:
        if self.kernel not in self.KERNELS:
            raise ValueError(f"kernel must be one of {self.KERNELS}, got {self.kernel!r}")
        for label, idx in (("angle_indices", self.angle_indices), ("product_indices", self.product_indices)):
            bad = [i for i in idx if not 0 <= int(i) < n_x]
            if bad:
                raise ValueError(f"{label} {bad} out of range for a state of dimension {n_x}")
        n_rbf = free_features(self.n_features, n_x, self.angle_indices, self.product_indices,
                              self.product_degree)
        return state_blocks(self.angle_indices, self.product_indices, self.product_degree) + [
            RBF(n_rbf, self.kernel, tuple(self.angle_indices), self.length_scale,
                self.random_state)]


class KoopmanModel(BaseEstimator):
    """Lifted model z+ = A z + B m(w) [+ sum_j m_j(w) H_j z], x_hat = C z, fitted by ridge least squares.

    w = h(x_hat, u) is the lifted input: u itself when ``inputs`` is None, else the features of the
    input dictionary ``inputs`` (a ``Dictionary(..., inputs=True)``: tan of a steering input, a
    speed times it, a saturating drive), evaluated at the read-out x_hat = C z so that the model
    stays a map of (z, u). m(w) are the monomials of w of degree 1..``input_degree`` (just w at
    degree 1). EDMDc (Korda & Mezic 2018) when ``bilinear=False``; the bilinear Koopman
    realisation of Bruder et al. 2021 when ``bilinear=True`` (every m_j(w) times z is a
    regressor). ``ridge`` is the Tikhonov weight on the normalised normal equations. ``lift`` is
    any fitted-or-unfitted transformer whose output starts with the raw state (``StateRBFLift``
    by default; a ``Dictionary`` starting with ``State()``).
    """

    def __init__(self, lift=None, bilinear: bool = False, ridge: float = 1e-12, inputs=None,
                 input_degree: int = 1):
        self.lift = lift
        self.bilinear = bilinear
        self.ridge = ridge
        self.inputs = inputs
        self.input_degree = input_degree

    @property
    def kind(self) -> str:
        """The lift's name on the command line: ``edmd`` or ``bilinear``."""
        return "bilinear" if self.bilinear else "edmd"

    # -- fitting -------------------------------------------------------------------------
    def _input_features(self, x: list, u: list, m) -> list:
        """w = h(x_hat, u) for the columns of x_hat and u (numpy arrays or CasADi scalars)."""
        h = getattr(self, "inputs_", None)
        return list(u) if h is None else h.features(x, u, m)

    def _lifted_input(self, x: list, u: list, m) -> list:
        """m(w): the monomials of w of degree 1..input_degree."""
        return monomials(self._input_features(x, u, m), self.input_degree)

    def _input_matrix(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        cols = self._lifted_input([X[:, i] for i in range(X.shape[1])],
                                  [U[:, j] for j in range(U.shape[1])], NUMPY)
        return np.stack(np.broadcast_arrays(*cols), axis=1)

    def _regressors(self, Z: np.ndarray, W: np.ndarray) -> np.ndarray:
        blocks = [Z, W]
        if self.bilinear:
            blocks.append((W[:, :, None] * Z[:, None, :]).reshape(len(Z), -1))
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

    def _fit_inputs(self, X, U, X_next) -> None:
        d = self.input_degree
        check_number("input_degree", d, integer=True, at_least=1)
        if self.inputs is not None and not getattr(self.inputs, "inputs", False):
            raise ValueError("inputs must be an input dictionary (Dictionary(blocks, inputs=True))")
        self.inputs_ = None if self.inputs is None else clone(self.inputs).fit(X, U, X_next)

    def fit(self, X, U, X_next) -> "KoopmanModel":
        """Fit on transitions (X, U, X_next); see ``fit_trajectories`` for recorded episodes."""
        X, U, X_next = self._check_xu(X, U, X_next)
        if self.ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {self.ridge}")
        lift = StateRBFLift() if self.lift is None else clone(self.lift)
        self.lift_ = lift.fit(np.vstack([X, X_next]))
        self.n_x_, self.n_u_ = X.shape[1], U.shape[1]
        self._fit_inputs(X, U, X_next)
        Z, Zn = self.lift_.transform(X), self.lift_.transform(X_next)
        if Z.shape[1] < self.n_x_ or not np.allclose(Z[:, :self.n_x_], X):
            raise ValueError("the lift's output must start with the raw state (its first block State())")
        self._fit_matrices(Z, U, Zn)
        return self

    def fit_trajectories(self, data: Trajectories) -> "KoopmanModel":
        return self.fit(*data.pairs())

    def _fit_matrices(self, Z, U, Zn):
        p = Z.shape[1]
        W = self._input_matrix(Z[:, :self.n_x_], U)
        q = W.shape[1]
        Phi = self._regressors(Z, W)
        # ridge as an augmented least-squares problem: better conditioned than normal equations
        reg = np.sqrt(self.ridge * len(Phi)) * np.eye(Phi.shape[1])
        with one_thread():
            K = np.linalg.lstsq(np.vstack([Phi, reg]), np.vstack([Zn, np.zeros((len(reg), p))]),
                                rcond=None)[0].T
        self.A_ = np.ascontiguousarray(K[:, :p])
        self.B_ = np.ascontiguousarray(K[:, p:p + q])
        self.H_ = (np.ascontiguousarray(K[:, p + q:].reshape(p, q, p).transpose(1, 0, 2))
                   if self.bilinear else np.zeros((q, p, p)))
        self.C_ = np.eye(self.n_x_, p)
        self.lift_dim_ = p
        resid = Zn - self.step_lifted(Z, U)
        self.train_rmse_ = float(np.sqrt(np.mean(resid[:, : self.n_x_] ** 2)))

    # -- prediction ------------------------------------------------------------------------
    def lift_state(self, X) -> np.ndarray:
        return self.lift_.transform(X)

    def step_lifted(self, Z: np.ndarray, U: np.ndarray) -> np.ndarray:
        """z+ = A z + B m(w) + sum_j m_j(w) H_j z, w = h(C z, u), row-wise."""
        W = self._input_matrix(Z[:, :self.n_x_], U)
        Zn = Z @ self.A_.T + W @ self.B_.T
        if self.bilinear:
            Zn = Zn + np.einsum("ni,ipq,nq->np", W, self.H_, Z)
        return Zn

    def decode(self, Z: np.ndarray) -> np.ndarray:
        return Z @ self.C_.T

    def predict(self, X, U) -> np.ndarray:
        """One-step prediction x_hat+ = C (A g(x) + B m(w) + ...)."""
        X, U, _ = self._check_xu(X, U)
        return self.decode(self.step_lifted(self.lift_state(X), U))

    def rollout(self, x0, U) -> np.ndarray:
        """Open-loop N-step prediction in the lifted space (no re-lifting): (N + 1, n_x)."""
        x0 = check_finite("x0", x0, ndim=1, width=self.n_x_)
        U = check_finite("U", U, ndim=2, width=self.n_u_)
        return self.rollout_batch(x0[None], U[None])[0]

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
        w = self._lifted_input([z[i] for i in range(self.n_x_)], [u[j] for j in range(m)], CASADI)
        zn = ca.mtimes(ca.DM(self.A_), z) + ca.mtimes(ca.DM(self.B_), ca.vertcat(*w))
        if self.bilinear:
            for j, wj in enumerate(w):
                zn = zn + wj * ca.mtimes(ca.DM(self.H_[j]), z)
        g = self.lift_.casadi_function()
        step = ca.Function("F", [z, u], [zn], ["z", "u"], ["z_next"])
        readout = ca.Function("C", [z], [ca.mtimes(ca.DM(self.C_), z)], ["z"], ["x"])
        x = ca.SX.sym("x", self.n_x_)
        predict = ca.Function("predict", [x, u], [readout(step(g(x), u))], ["x", "u"], ["x_next"])
        return {"lift": g, "step": step, "readout": readout, "predict": predict}

    # -- persistence -------------------------------------------------------------------------
    def save(self, path: str | Path, extra: Optional[dict] = None) -> None:
        save_model(self, path, extra)


for _cls in (StateRBFLift, KoopmanModel, *BLOCKS.values()):
    register_model_class(_cls)


def register_model(cls: type, lift_cls: type | None = None) -> type:
    """Make a model class and its lift class storable in model files
    (``kcpmpc.models.modelfile.register_model_class`` for each)."""
    if lift_cls is not None:
        register_model_class(lift_cls)
    return register_model_class(cls)


#: the built-in lifts' names (the command line's choices; ``auto`` chooses among the others),
#: defined in ``kcpmpc.core.names`` for the parser
LIFT_NAMES = names.LIFT_NAMES


def bicycle_inputs() -> tuple:
    """The kinematic bicycle's lifted input (accel, steer) -> w = [accel, steer, tan(steer),
    speed * tan(steer), clip(speed + k accel, lo, hi)], with degree-2 monomials.

    The heading rate v tan(delta) / L is one feature, and v+ = clip(v + dt a) another, so the
    speed and the heading are exact; the products of w and its squares with cos/sin of the heading
    and the speed's products with them carry the rotation of the velocity (v cos th)+ =
    v+ cos(th + dt v tan(delta) / L) to second order in the turn per step.
    """
    tan = Map("tan", inputs=(1,))
    blocks = [Inputs(), tan, Product([Components(state=(3,)), tan]), Saturation(state=3, input=0)]
    return Dictionary(blocks, inputs=True), 2


def unicycle_inputs() -> tuple:
    """The unicycle's lifted input: the raw (v, omega) with degree-2 monomials. v cos th is exact
    at degree 1; omega^2 and v omega times cos/sin th carry the rotation of the heading
    cos(th + dt omega) to second order: the 10-step error falls from 3e-3 m to 1e-4 m."""
    return None, 2


def ackermann_inputs() -> tuple:
    """Ackermann kinematics with the steering angle in the state (IR-SIM's ``acker``: state
    (x, y, theta, psi), input (v, psi command), theta+ = theta + dt v tan(psi) / L, psi+ = the
    command): w = [v, psi command, cos and sin of the command, v tan(psi)] with degree-2
    monomials, so the heading and cos/sin of the next steering angle are exact and the rotation of
    the velocity is carried to second order as for the bicycle (without cos/sin of the command
    the rollout diverges: q98 of the 10-step error 260 m)."""
    blocks = [Inputs(), Map("cos", inputs=(1,)), Map("sin", inputs=(1,)),
              Product([Components(inputs=(0,)), Map("tan", state=(3,))])]
    return Dictionary(blocks, inputs=True), 2


def rate_limited_diff_inputs() -> tuple:
    """IR-SIM's differential drive with acceleration limits (``irsim-diff-v``: the applied
    velocity (v, omega) in the state, each following its command at a bounded rate):
    w = [v command, omega command, v+, omega+] with v+ = v + clip(v_cmd - v, -r, r) (``RateLimit``),
    degree 2. Measured on IR-SIM data: 10-step position error 3e-6 m median, 3e-5 m q98 (the raw
    input: 0.10 m and 0.28 m)."""
    return Dictionary([Inputs(), RateLimit(3, 0), RateLimit(4, 1)], inputs=True), 2


def rate_limited_acker_inputs() -> tuple:
    """IR-SIM's car with acceleration limits (``irsim-acker-v``: state (x, y, theta, psi, the
    applied speed v), the steering psi kept as a number, see ``kcpmpc.integrations.irsim``): w = [v command,
    psi command, v+] with v+ = v + clip(v_cmd - v, -r, r) (``RateLimit``), degree 2. Measured on
    IR-SIM data (``acker_mixed``'s robot, 100 x 50 steps, 30 held-out episodes): 10-step position
    error 1.8e-3 m median, 3.0e-2 m q98 (the raw input with psi as an angle: 7.3e-2 m and
    0.23 m); v+ tan(psi) in w as well made the rollout diverge."""
    return Dictionary([Inputs(), RateLimit(4, 0)], inputs=True), 2


#: the lifted input of a system by its class: a factory () -> (input Dictionary or None for the raw
#: input, input_degree); a system gets the entry of the nearest class in its method resolution
#: order, other systems the raw input at degree 1. Keyed by class, not by name: a user's system
#: that shares a name with one of these (``ackermann``, ``unicycle``) is not given its input.
#: IR-SIM's robot classes register theirs when they are made (``kcpmpc.integrations.irsim``).
INPUT_DICTIONARIES: Dict[type, Callable[[], tuple]] = {Unicycle: unicycle_inputs,
                                                        KinematicBicycle: bicycle_inputs}


def register_input_dictionary(system, factory) -> None:
    """Use ``factory() -> (Dictionary(..., inputs=True), input_degree)`` as the lifted input of the
    ``bilinear``, ``mlp-bilinear`` and ``mlp-input`` models of ``system``: a ``System`` subclass,
    or a system's registered name (``kcpmpc.world.systems.system_class``), kept by its class."""
    if not callable(factory):
        raise ValueError(f"the input dictionary of {system!r} must be a factory, got {factory!r}")
    cls = system_class(system) if isinstance(system, str) else system
    if not (isinstance(cls, type) and issubclass(cls, System)):
        raise ValueError(f"register_input_dictionary: expected a System subclass or a system's name, "
                         f"got {system!r}")
    INPUT_DICTIONARIES[cls] = factory


def lifted_input(system) -> tuple:
    """(input Dictionary or None for the raw input, input_degree) of ``system``: the entry of
    ``INPUT_DICTIONARIES`` for its class or the nearest base that has one, else the raw input,
    at degree 2 for a robot that declares a turning radius (``System.turning_radius`` > 0: its
    heading rate is its speed times a function of its steering, v tan(delta) / L for a
    kinematic car, a product of two inputs that no model linear in the monomials of degree 1
    represents; the degree-2 monomials carry v delta, the sign of the turn in reverse included),
    at degree 1 for any other."""
    factory = next((INPUT_DICTIONARIES[c] for c in type(system).__mro__ if c in INPUT_DICTIONARIES), None)
    if factory is not None:
        return factory()
    radius = float(getattr(system, "turning_radius", 0.0) or 0.0)
    return (None, 2) if 0.0 < radius < math.inf else (None, 1)


def state_structure(system) -> dict:
    """The state part of a system's lift (``state_blocks``' settings): its angles, its speeds (the
    components that are neither positions nor angles, multiplied by cos/sin of the angles) and
    the speeds' degree (2 if there are speeds, else 1)."""
    speeds = tuple(i for i in range(system.n_x)
                   if i not in system.position_indices and i not in system.angle_indices)
    return {"angle_indices": tuple(system.angle_indices), "product_indices": speeds,
            "product_degree": 2 if speeds else 1}


def rbf_model(system, dim: int, seed: int, bilinear: bool = False, **options) -> KoopmanModel:
    """The ``edmd`` (``bilinear=False``: raw input) or ``bilinear`` (the system's lifted input)
    model on the thin-plate ``StateRBFLift`` of the system's state structure."""
    inputs, input_degree = lifted_input(system) if bilinear else (None, 1)
    rbf = StateRBFLift(n_features=dim, kernel="thin_plate", random_state=seed, **state_structure(system))
    return KoopmanModel(lift=rbf, bilinear=bilinear, inputs=inputs, input_degree=input_degree, **options)


#: lift name -> factory(system, dim, seed, **options) -> an unfitted model (``register_lift``)
def saturation_model(system, dim: int, seed: int, **options) -> KoopmanModel:
    """The ``saturation`` lift: EDMDc on the thin-plate ``StateRBFLift`` whose lifted input is
    w = [u, clip(x_s + k u_j, lo, hi) for every state s with declared limits
    (``System.state_limits``) and every input j] (``Saturation``: lo, hi and the gain k fitted on
    the transitions; the pairs where u_j does not drive x_s get k ~ 0). A speed that integrates an
    acceleration and saturates at its limit is then in the span of w, which no polynomial or RBF
    of the state reaches (a linear model overshoots the limit by up to dt * accel per step). A
    system without state limits gets the raw input, i.e. ``edmd``."""
    lower, upper = system.state_bounds()
    limited = np.flatnonzero(np.isfinite(lower) | np.isfinite(upper))
    blocks = [Saturation(state=int(i), input=j) for i in limited for j in range(system.n_u)]
    inputs = Dictionary([Inputs(), *blocks], inputs=True) if blocks else None
    rbf = StateRBFLift(n_features=dim, kernel="thin_plate", random_state=seed, **state_structure(system))
    return KoopmanModel(lift=rbf, bilinear=False, inputs=inputs, input_degree=1, **options)


LIFTS: Dict[str, Callable[..., KoopmanModel]] = {
    "edmd": rbf_model,
    "bilinear": lambda system, dim, seed, **options: rbf_model(system, dim, seed, True, **options),
    "saturation": saturation_model}
#: modules that register the other built-in lifts (``kcpmpc.models.encoder``: the MLP lifts), imported by
#: name when a lift is first looked up, as ``kcpmpc.models.modelfile`` loads its built-in classes: the
#: encoder builds on this module, so this module never imports it
LIFT_MODULES = ("kcpmpc.models.encoder",)


def register_lift(name: str, factory: Callable[..., KoopmanModel]) -> None:
    """Make ``make_model(name, system, dim, seed, **options)`` call
    ``factory(system, dim, seed, **options)``; ``lifted_input`` and ``state_structure`` give a
    system's lifted input and state part."""
    if not callable(factory):
        raise ValueError(f"lift {name!r}: the factory must be callable, got {factory!r}")
    LIFTS[name] = factory


def lift_names() -> tuple:
    """Every lift ``make_model`` knows (the built-in ``LIFT_NAMES`` and registered ones, without
    ``auto``)."""
    for module in LIFT_MODULES:
        importlib.import_module(module)
    return tuple(LIFTS)


def make_model(lift: str, system, dim: int = 11, seed: int = 0, **options) -> KoopmanModel:
    """An unfitted model by name: ``edmd`` (linear EDMDc on the raw input), ``bilinear`` (the
    system's lifted input, see ``INPUT_DICTIONARIES``), ``mlp`` (Lusch et al. 2018, linear in u)
    ``mlp-bilinear`` (the MLP lift with the bilinear input coupling) or ``mlp-input``
    (``mlp-bilinear`` that learns two more input features psi(x, u) as well), or a lift added with
    ``register_lift``. ``auto`` is a choice among them, made by ``fit_model``.

    ``options`` go to the model (``ridge``; for the MLP lifts the training settings, see
    ``kcpmpc.models.encoder``).
    """
    if lift == "auto":
        raise ValueError("lift 'auto' is a choice among the others: use fit_model")
    names = lift_names()
    if lift not in names:
        raise ValueError(f"unknown lift {lift!r}; known lifts: {', '.join(names + ('auto',))}")
    structure = state_structure(system)
    free_features(dim, system.n_x, label="dim", **structure)
    return LIFTS[lift](system, dim, seed, **options)


AUTO_CANDIDATES = ("edmd", "bilinear", "mlp", "mlp-bilinear")


def horizon_position_errors(model, data: Trajectories, position_indices: Sequence[int],
                            horizon: int = 10) -> np.ndarray:
    """Position error after ``horizon`` steps of the open-loop rollout (in the lifted space) from
    every window of the episodes in ``data``."""
    pos = list(position_indices)
    xs, us = data.windows(horizon)
    roll = model.rollout_batch(xs[:, 0], us)
    return np.linalg.norm(roll[:, -1][:, pos] - xs[:, -1][:, pos], axis=1)


def input_delay(model, system, n_states: int = 16, seed: int = 0, ratio: float = 0.5) -> int:
    """How many steps the model's input takes to move the position: 1 when the first predicted
    position depends on the input (a robot commanded by velocities, wheel speeds or a car's
    speed), 2 when only the second does (commanded by accelerations: the first position is set by
    the velocity already in the state). Read off the model's CasADi step at ``n_states`` seeded
    states of the system's sampling box (the origin without one) and mid-range inputs: the delay
    is 2 where the largest |d p_1 / d u_0| is below ``ratio`` times the largest |d p_2 / d u_0|
    (about 1 for a velocity input, whose first step moves the position as much as the second;
    0 for an acceleration input, to the leak of a fit on noisy data, about 0.1 at 1 cm of
    process noise)."""
    fns = model.casadi_functions()
    F, C = fns["step"], np.asarray(model.C_, float)[list(system.position_indices)]
    x, u0, u1 = ca.SX.sym("x", model.n_x_), ca.SX.sym("u0", model.n_u_), ca.SX.sym("u1", model.n_u_)
    z1 = F(fns["lift"](x), u0)
    p1, p2 = ca.mtimes(ca.DM(C), z1), ca.mtimes(ca.DM(C), F(z1, u1))
    jac = ca.Function("delay", [x, u0, u1], [ca.jacobian(p1, u0), ca.jacobian(p2, u0)])
    rng = np.random.default_rng(seed)
    if system.sample_lower is not None and system.sample_upper is not None:
        lo, hi = np.asarray(system.sample_lower, float), np.asarray(system.sample_upper, float)
        states = rng.uniform(lo, hi, (n_states, len(lo)))
    else:
        states = np.zeros((1, model.n_x_))
    u_mid = (np.asarray(system.u_lower, float) + np.asarray(system.u_upper, float)) / 2
    first = second = 0.0
    for xs in states:
        j1, j2 = (np.abs(np.asarray(j, float)).max() for j in jac(xs, u_mid, u_mid))
        first, second = max(first, j1), max(second, j2)
    return 2 if first < ratio * second else 1


#: the ridge weights ``fit_model`` chooses among for the closed-form lifts (``RIDGE_PATH_LIFTS``)
RIDGE_PATH = (1e-12, 1e-6, 1e-4)
#: how much larger than the best weight's held-out q98 the chosen (smallest) weight's may be
RIDGE_SLACK = 0.1
#: the lifts fitted in closed form (one least-squares solve each), whose ridge ``fit_model`` selects
RIDGE_PATH_LIFTS = ("edmd", "bilinear", "saturation")


def select_ridge(lift: str, system, data: Trajectories, dim: int, seed: int, horizon: int = 10,
                 validation_fraction: float = 0.2, options: Optional[dict] = None,
                 ridges: Sequence[float] = RIDGE_PATH) -> tuple:
    """The smallest ridge weight of ``ridges`` whose model, fitted on the training episodes of a
    seeded split by episode, has a q98 of the ``horizon``-step position error on the held-out ones
    within ``RIDGE_SLACK`` of the best weight's (a rollout that diverges is never chosen), and the
    table of (ridge, median, q98) per weight (None where it diverged). The smallest such weight,
    not the best: where the least-regularised fit already generalises, it is kept (the noise-free
    models stay exact to rounding), and a larger weight is taken only where it is needed.

    Why: the bilinear model has hundreds of nearly collinear regressors (tan and the steering
    angle, a saturating speed and the speed itself, times every lifted state). On exact data the
    least squares fits them to rounding at any weight; with process noise the noise is fitted in
    the collinear directions, and at the default weight 1e-12 the lifted dynamics can be unstable
    off the data's manifold (the noisy bicycle: |eig A| 9.6, the 10-step rollout overflowing), so
    every closed-loop QP built on it is ill-posed and the horizon-wise scores are not finite.
    Choosing the weight by held-out rollouts (as ``sklearn.linear_model.RidgeCV`` does by
    held-out one-step error) keeps the models the default fits well at 1e-12 and regularises the
    ones it makes diverge.
    """
    train, val = data.split(validation_fraction, seed=seed)
    rows: List[list] = []
    ok: List[Tuple[float, float]] = []  # (ridge, q98) where the rollout stays finite
    for ridge in ridges:
        model = make_model(lift, system, dim, seed=seed, **{**(options or {}), "ridge": ridge})
        with np.errstate(all="ignore"):
            e = horizon_position_errors(model.fit_trajectories(train), val, system.position_indices,
                                        horizon)
        finite = bool(e.size and np.all(np.isfinite(e)))
        rows.append([float(ridge), float(np.median(e)) if finite else None,
                     float(np.quantile(e, 0.98)) if finite else None])
        if finite:
            ok.append((float(ridge), float(np.quantile(e, 0.98))))
    if not ok:
        raise ValueError(f"lift {lift!r}: the model diverges on the validation episodes at every "
                         f"ridge weight of {list(ridges)}")
    best = min(q98 for _, q98 in ok)
    return min(ridge for ridge, q98 in ok if q98 <= (1.0 + RIDGE_SLACK) * best), rows


def fit_model(lift: str, system, data: Trajectories, dim: int = 11, seed: int = 0,
              candidates: Sequence[str] = AUTO_CANDIDATES, horizon: int = 10,
              validation_fraction: float = 0.2, options: Optional[Dict[str, dict]] = None):
    """Fit the model of a lift name; returns (model, report).

    ``auto`` fits every lift of ``candidates`` (and ``saturation`` for a system with declared
    state limits: a saturating speed) on the training episodes of a seeded split by
    episode, measures the ``horizon``-step position error on the held-out episodes, picks the
    lift with the smallest q98 of that error (the tail is what a conformal margin pays for; the
    median breaks ties) and refits it on all the data, so the result equals ``--lift`` of the
    choice. ``report`` holds ``lift`` (the fitted one), ``fit_seconds`` and, for ``auto``,
    ``validation``: per candidate the median and q98 of the held-out error and the fit time,
    and ``reason``: why that lift (its q98 against the runner-up's).
    ``options`` maps a lift name to the keyword options of ``make_model``. A lift of
    ``RIDGE_PATH_LIFTS`` without a ``ridge`` option gets its ridge weight by ``select_ridge``
    (reported as ``ridge`` and ``ridge_validation``).
    """
    import time

    options = options or {}
    if lift != "auto":
        t0 = time.perf_counter()
        own = dict(options.get(lift, {}))
        report: dict = {"lift": lift}
        if lift in RIDGE_PATH_LIFTS and "ridge" not in own and data.n_episodes >= 2:
            own["ridge"], report["ridge_validation"] = select_ridge(
                lift, system, data, dim, seed, horizon, validation_fraction, own)
            report["ridge"] = own["ridge"]
        model = make_model(lift, system, dim, seed=seed, **own).fit_trajectories(data)
        return model, {**report, "fit_seconds": time.perf_counter() - t0}
    unknown = [c for c in candidates if c not in lift_names()]
    if unknown or not candidates:
        raise ValueError(f"auto candidates must be lifts other than auto, got {list(candidates)!r}")
    if np.isfinite(np.concatenate(system.state_bounds())).any() and "saturation" not in candidates:
        candidates = (*candidates, "saturation")
    train, val = data.split(validation_fraction, seed=seed)
    rows = {}
    for name in candidates:
        t0 = time.perf_counter()
        model = make_model(name, system, dim, seed=seed, **options.get(name, {})).fit_trajectories(train)
        seconds = time.perf_counter() - t0
        e = horizon_position_errors(model, val, system.position_indices, horizon)
        finite = bool(np.all(np.isfinite(e)))
        rows[name] = {"median": float(np.median(e)) if finite else None,
                      "q98": float(np.quantile(e, 0.98)) if finite else None, "fit_seconds": seconds}
    ok = [n for n in candidates if rows[n]["q98"] is not None]
    if not ok:
        raise ValueError("every candidate lift diverged on the validation episodes")
    ranked = sorted(ok, key=lambda n: (rows[n]["q98"], rows[n]["median"]))
    best = ranked[0]
    reason = (f"{best}: the smallest q98 of the {horizon}-step position error on {val.n_episodes} held-out "
              f"episodes: {rows[best]['q98']:.3g} m")
    if len(ranked) > 1:
        reason += f" against {rows[ranked[1]]['q98']:.3g} m for {ranked[1]}"
    model, report = fit_model(best, system, data, dim, seed, options=options)
    return model, {**report, "validation": rows, "horizon": horizon,
                   "validation_episodes": val.n_episodes, "reason": reason}


def evaluate_model(model, system, seed: int = 1, n_episodes: int = 50, steps: int = 50,
                   horizon: int = 10, process_std=None, input_std=None,
                   data: Optional[Trajectories] = None) -> dict:
    """Held-out accuracy on ``data`` (recorded episodes) or else on fresh random-excitation
    data: one-step position error and the ``horizon``-step open-loop position error (rolled out
    in the lifted space), median and q98."""
    if data is None:
        data = collect_random(system, n_episodes, steps, seed=seed, process_std=process_std,
                              input_std=input_std)
    pos = list(system.position_indices)
    X, U, Xn = data.pairs()
    one = np.linalg.norm(model.predict(X, U)[:, pos] - Xn[:, pos], axis=1)
    multi = horizon_position_errors(model, data, pos, horizon)
    stats = lambda e: {"median": float(np.median(e)), "q98": float(np.quantile(e, 0.98))}
    return {"one_step_position_error": stats(one), "horizon_position_error": stats(multi),
            "horizon": horizon, "lift": model.kind, "dim": int(model.lift_dim_)}
