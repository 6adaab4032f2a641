"""Composable dictionaries of lifting functions (the idea of pykoop, Dahdah & Forbes 2022).

A ``Dictionary`` stacks blocks; each block is a small scikit-learn estimator whose features are
written once, against a tiny math namespace, for numpy (columns of arrays) and CasADi (scalar
symbols), as ``systems.py`` writes the dynamics. A block reads the state x and, in an input
dictionary, the input u:

* ``State()`` the state itself, ``Inputs()`` the input itself, ``Components(state, inputs)`` some of
  them;
* ``Trig(indices)`` cos and sin of angles; ``Map(function, state, inputs)`` a math function of
  components (``tan`` of a steering input, for instance);
* ``Polynomial(state, inputs, degree)`` every monomial of degree 1..degree of chosen components;
* ``Product(factors)`` every product of one feature of each factor (speed x cos heading);
* ``RBF(n, kernel, angle_indices)`` thin-plate or Gaussian radial basis functions of the embedded
  state at k-means centres;
* ``Saturation(state, input)`` clip(x_s + k u_j, lo, hi) with the gain k and the limits fitted
  from transitions: the next value of a state that integrates an input and saturates (a drive);
  ``RateLimit(state, input)`` x_s + clip(u_j - x_s, -r, r): a velocity that follows its command
  under an acceleration limit;
* ``Custom(name)`` a user function registered once with ``register_feature`` (a name, so that
  model files stay data).

A state dictionary ``Dictionary(blocks)`` is the lift z = g(x) of a ``KoopmanModel`` (its first
block must be ``State()`` so that x_hat = C z is a selection); an input dictionary is its lifted
input w = h(x, u), which the model couples with z (see ``KoopmanModel``). Both export CasADi
``Function``s, so the MPC linearises them along its plan like the bilinear terms.
"""
from __future__ import annotations

import itertools
import types
from typing import Callable, Dict, List, Optional, Sequence

import casadi as ca
import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin, clone
from sklearn.cluster import KMeans

from .data import check_finite
from ..core import one_thread, check_number

__all__ = ["NUMPY", "CASADI", "State", "Inputs", "Components", "Trig", "Map", "Polynomial", "Product",
           "RBF", "Saturation", "RateLimit", "Custom", "Dictionary", "register_feature", "FEATURES", "BLOCKS",
           "angle_trig", "embedded_state", "monomials", "state_blocks", "free_features"]

_FUNCTIONS = ("cos", "sin", "tan", "tanh", "exp", "log", "sqrt", "fabs")
NUMPY = types.SimpleNamespace(cos=np.cos, sin=np.sin, tan=np.tan, tanh=np.tanh, exp=np.exp,
                              log=np.log, sqrt=np.sqrt, fabs=np.abs, clip=np.clip)
CASADI = types.SimpleNamespace(cos=ca.cos, sin=ca.sin, tan=ca.tan, tanh=ca.tanh, exp=ca.exp,
                               log=ca.log, sqrt=ca.sqrt, fabs=ca.fabs,
                               clip=lambda v, lo, hi: ca.fmin(ca.fmax(v, lo), hi))
_TINY = 1e-300  # r^2 log r at r = 0: 0 * log(tiny) = 0 in numpy and CasADi alike

#: user feature functions f(x, u, m) -> list of columns (u is None in a state dictionary)
FEATURES: Dict[str, Callable] = {}


def register_feature(name: str, function: Optional[Callable] = None):
    """Register f(x, u, m) -> list of feature columns under ``name`` for ``Custom(name)``.

    ``x`` and ``u`` are lists of columns (numpy arrays or CasADi scalars; ``u`` is None in a state
    dictionary) and ``m`` the math namespace (``m.cos``, ``m.tan``, ``m.clip``...), so one
    definition serves numpy and CasADi. Usable as a decorator: ``@register_feature("turn")``.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a feature name must be a non-empty string, got {name!r}")

    def add(fn):
        if not callable(fn):
            raise ValueError(f"feature {name!r} must be callable, got {fn!r}")
        FEATURES[name] = fn
        return fn
    return add if function is None else add(function)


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


def monomials(cols: list, degree: int) -> list:
    """Every monomial of degree 1..degree of the columns, in graded lexicographic order."""
    out = []
    for d in range(1, int(degree) + 1):
        for combo in itertools.combinations_with_replacement(range(len(cols)), d):
            term = cols[combo[0]]
            for i in combo[1:]:
                term = term * cols[i]
            out.append(term)
    return out


def _indices(label: str, idx: Sequence[int], n: Optional[int]) -> List[int]:
    out = []
    for i in idx:
        out.append(check_number(label, i, integer=True))
    if n is None and out:
        raise ValueError(f"{label} {out}: a state dictionary has no input")
    bad = [i for i in out if n is not None and not 0 <= i < n]
    if bad:
        raise ValueError(f"{label} {bad} out of range for a dimension of {n}")
    return out


class Block(BaseEstimator):
    """A block of features: ``fit(X, U=None, X_next=None)`` checks and learns what it needs,
    ``features(x, u, m)`` returns its columns (x, u lists of columns; u None without input)."""

    def fit(self, X, U=None, X_next=None) -> "Block":
        self.n_x_ = int(X.shape[1])
        self.n_u_ = None if U is None else int(U.shape[1])
        self._check(self.n_x_, self.n_u_)
        return self

    def _check(self, n_x: int, n_u: Optional[int]) -> None:
        pass

    def features(self, x: list, u: Optional[list], m) -> list:
        raise NotImplementedError


class State(Block):
    """The state x itself."""

    def features(self, x, u, m):
        return list(x)


class Inputs(Block):
    """The input u itself (input dictionaries only)."""

    def _check(self, n_x, n_u):
        if n_u is None:
            raise ValueError("Inputs() belongs to an input dictionary, not to a state dictionary")

    def features(self, x, u, m):
        return list(u)


class Components(Block):
    """Chosen state components, then chosen input components."""

    def __init__(self, state: Sequence[int] = (), inputs: Sequence[int] = ()):
        self.state = state
        self.inputs = inputs

    def _check(self, n_x, n_u):
        _indices("state", self.state, n_x)
        _indices("inputs", self.inputs, n_u)

    def features(self, x, u, m):
        return [x[int(i)] for i in self.state] + [u[int(j)] for j in self.inputs]


class Trig(Block):
    """cos of the angles, then sin of the angles (sorted)."""

    def __init__(self, indices: Sequence[int] = ()):
        self.indices = indices

    def _check(self, n_x, n_u):
        _indices("angle indices", self.indices, n_x)

    def features(self, x, u, m):
        cos, sin = angle_trig(x, self.indices, m)
        return cos + sin


class Map(Components):
    """``function`` (cos, sin, tan, tanh, exp, log, sqrt, fabs) of chosen components."""

    def __init__(self, function: str = "tan", state: Sequence[int] = (), inputs: Sequence[int] = ()):
        super().__init__(state, inputs)
        self.function = function

    def _check(self, n_x, n_u):
        if self.function not in _FUNCTIONS:
            raise ValueError(f"function must be one of {_FUNCTIONS}, got {self.function!r}")
        super()._check(n_x, n_u)

    def features(self, x, u, m):
        f = getattr(m, self.function)
        return [f(c) for c in super().features(x, u, m)]


class Polynomial(Components):
    """Every monomial of degree 1..degree of chosen components (cross products included)."""

    def __init__(self, state: Sequence[int] = (), inputs: Sequence[int] = (), degree: int = 2):
        super().__init__(state, inputs)
        self.degree = degree

    def _check(self, n_x, n_u):
        check_number("degree", self.degree, integer=True, at_least=1)
        super()._check(n_x, n_u)

    def features(self, x, u, m):
        return monomials(super().features(x, u, m), self.degree)


class Product(Block):
    """Every product f_1 * f_2 * ... with f_i a feature of ``factors[i]`` (last factor fastest)."""

    def __init__(self, factors: Sequence[Block] = ()):
        self.factors = factors

    def fit(self, X, U=None, X_next=None):
        if len(self.factors) < 2:
            raise ValueError(f"Product needs at least two factors, got {len(self.factors)}")
        self.factors_ = [clone(f).fit(X, U, X_next) for f in self.factors]
        return super().fit(X, U, X_next)

    def features(self, x, u, m):
        out = []
        for combo in itertools.product(*(f.features(x, u, m) for f in self.factors_)):
            term = combo[0]
            for c in combo[1:]:
                term = term * c
            out.append(term)
        return out


class RBF(Block):
    """``n`` radial basis functions of the embedded state e(x) = [x without angles, cos x_a, sin x_a]
    around k-means centres c_j: thin-plate 0.5 r^2 log r^2 or Gaussian exp(-r^2),
    r = ||e(x) - c_j|| / s, with s = ``length_scale`` or the median distance between centres."""

    KERNELS = ("thin_plate", "gaussian")

    def __init__(self, n: int = 4, kernel: str = "thin_plate", angle_indices: Sequence[int] = (),
                 length_scale: Optional[float] = None, random_state: int = 0):
        self.n = n
        self.kernel = kernel
        self.angle_indices = angle_indices
        self.length_scale = length_scale
        self.random_state = random_state

    def fit(self, X, U=None, X_next=None):
        if self.kernel not in self.KERNELS:
            raise ValueError(f"kernel must be one of {self.KERNELS}, got {self.kernel!r}")
        check_number("n (the number of RBFs)", self.n, integer=True, at_least=0)
        _indices("angle_indices", self.angle_indices, X.shape[1])
        n = int(self.n)
        E = np.stack(embedded_state([X[:, i] for i in range(X.shape[1])], self.angle_indices, NUMPY), axis=1)
        if n == 0:
            self.centers_ = np.zeros((0, E.shape[1]))
        else:
            if len(E) < n:
                raise ValueError(f"need at least {n} samples for {n} RBF centres, got {len(E)}")
            with one_thread():
                kmeans = KMeans(n_clusters=n, n_init=4, random_state=self.random_state).fit(E)
            self.centers_ = kmeans.cluster_centers_
        if self.length_scale is not None:
            self.scale_ = float(self.length_scale)
        elif n >= 2:
            d = np.linalg.norm(self.centers_[:, None] - self.centers_[None], axis=-1)
            self.scale_ = float(np.median(d[np.triu_indices(n, 1)]))
        else:
            self.scale_ = 1.0
        return super().fit(X, U, X_next)

    def features(self, x, u, m):
        e = embedded_state(x, self.angle_indices, m)
        out = []
        for c in self.centers_:
            r2 = sum((ej - cj) ** 2 for ej, cj in zip(e, c)) / self.scale_ ** 2
            out.append(0.5 * r2 * m.log(r2 + _TINY) if self.kernel == "thin_plate" else m.exp(-r2))
        return out


class Saturation(Block):
    """clip(x_s + k u_j, lo, hi): the next value of a state that integrates an input and saturates.

    Fitted from transitions (X, U, X_next): lo and hi are the extremes of x_s in the data, k the
    least-squares gain of x_s+ - x_s on u_j over the transitions that end strictly inside them.
    With it a saturating drive is in the span of the lifted input (a linear model of the speed
    overshoots the limit by up to dt * accel per step).
    """

    def __init__(self, state: int = 0, input: int = 0):
        self.state = state
        self.input = input

    def fit(self, X, U=None, X_next=None):
        if U is None or X_next is None:
            raise ValueError("Saturation belongs to an input dictionary and is fitted on transitions")
        s, j = _indices("Saturation state", [self.state], X.shape[1])[0], _indices("Saturation input", [self.input], U.shape[1])[0]
        v, vn, a = X[:, s], X_next[:, s], U[:, j]
        lo, hi = float(min(v.min(), vn.min())), float(max(v.max(), vn.max()))
        tol = 1e-9 * max(1.0, hi - lo)
        inside = (vn > lo + tol) & (vn < hi - tol)
        denom = float(a[inside] @ a[inside]) if inside.any() else 0.0
        self.gain_ = float(a[inside] @ (vn - v)[inside]) / denom if denom > 0 else 0.0
        self.lower_, self.upper_ = lo, hi
        return super().fit(X, U, X_next)

    def features(self, x, u, m):
        return [m.clip(x[int(self.state)] + self.gain_ * u[int(self.input)], self.lower_, self.upper_)]


class RateLimit(Block):
    """x_s + clip(u_j - x_s, -r, r): the next value of a state that follows an input at a bounded
    rate (a velocity under an acceleration limit, IR-SIM's ``acce``). r is fitted from
    transitions (X, U, X_next) as the largest |x_s+ - x_s| in the data."""

    def __init__(self, state: int = 0, input: int = 0):
        self.state = state
        self.input = input

    def fit(self, X, U=None, X_next=None):
        if U is None or X_next is None:
            raise ValueError("RateLimit belongs to an input dictionary and is fitted on transitions")
        s = _indices("RateLimit state", [self.state], X.shape[1])[0]
        _indices("RateLimit input", [self.input], U.shape[1])
        self.rate_ = float(np.max(np.abs(X_next[:, s] - X[:, s])))
        return super().fit(X, U, X_next)

    def features(self, x, u, m):
        v = x[int(self.state)]
        return [v + m.clip(u[int(self.input)] - v, -self.rate_, self.rate_)]


class Custom(Block):
    """The user function registered as ``name`` (see ``register_feature``)."""

    def __init__(self, name: str = ""):
        self.name = name

    def fit(self, X, U=None, X_next=None):
        if self.name not in FEATURES:
            known = ", ".join(sorted(FEATURES)) or "none"
            raise ValueError(f"unknown feature {self.name!r}; registered features: {known}")
        super().fit(X, U, X_next)
        x = [X[:2, i] for i in range(X.shape[1])]
        u = None if U is None else [U[:2, j] for j in range(U.shape[1])]
        self.n_out_ = len(self.features(x, u, NUMPY))
        return self

    def features(self, x, u, m):
        return list(FEATURES[self.name](x, u, m))


class Dictionary(TransformerMixin, BaseEstimator):
    """A stack of blocks: g(x) (a state dictionary, fitted on states) or h(x, u) (an input
    dictionary, ``inputs=True``, fitted on transitions).

    ``fit(X, U=None, X_next=None)`` fits a clone of every block (``blocks_``); ``transform(X)`` or
    ``transform(X, U)`` returns the features (..., n_features_out_); ``casadi_function()`` is the
    same map as a CasADi ``Function`` g(x) -> z or h(x, u) -> w.
    """

    def __init__(self, blocks: Sequence[Block] = (), inputs: bool = False):
        self.blocks = blocks
        self.inputs = inputs

    def features(self, x: list, u: Optional[list], m) -> list:
        """The fitted blocks' features of symbols or arrays ``x`` (one per state), ``u``, in the
        back-end ``m`` (``NUMPY`` or ``CASADI``): the map g written once for both."""
        return [f for b in self.blocks_ for f in b.features(x, u, m)]

    def _make_blocks(self, n_x: int) -> Sequence[Block]:
        """The blocks to fit (a preset such as ``StateRBFLift`` builds them from its parameters)."""
        if not self.blocks:
            raise ValueError("a dictionary needs at least one block")
        return self.blocks

    def fit(self, X, U=None, X_next=None) -> "Dictionary":
        X = check_finite("X", X, ndim=2)
        if self.inputs:
            if U is None or X_next is None:
                raise ValueError("an input dictionary is fitted on transitions (X, U, X_next)")
            U = check_finite("U", U, ndim=2)
            X_next = check_finite("X_next", X_next, ndim=2, width=X.shape[1])
        else:
            U = X_next = None
        self.blocks_ = [clone(b).fit(X, U, X_next) for b in self._make_blocks(X.shape[1])]
        self.n_features_in_ = int(X.shape[1])
        self.n_inputs_in_ = None if U is None else int(U.shape[1])
        self.n_features_out_ = int(self.transform(X[:1], None if U is None else U[:1]).shape[-1])
        return self

    def transform(self, X, U=None) -> np.ndarray:
        X = check_finite("X", X)
        if X.shape[-1] != self.n_features_in_:
            raise ValueError(f"X must have {self.n_features_in_} columns, got shape {X.shape}")
        u = None
        if self.inputs:
            U = check_finite("U", U)
            if U.shape[-1] != self.n_inputs_in_:
                raise ValueError(f"U must have {self.n_inputs_in_} columns, got shape {U.shape}")
            u = [U[..., j] for j in range(U.shape[-1])]
        cols = self.features([X[..., i] for i in range(X.shape[-1])], u, NUMPY)
        return np.stack(np.broadcast_arrays(*cols), axis=-1)

    def symbolic(self, x, u=None) -> ca.SX:
        """The features of CasADi column vectors x (and u) as one column."""
        xs = [x[i] for i in range(x.shape[0])]
        us = None if u is None else [u[j] for j in range(u.shape[0])]
        return ca.vertcat(*self.features(xs, us, CASADI))

    def casadi_function(self) -> ca.Function:
        """g(x) -> z, or h(x, u) -> w for an input dictionary, as a CasADi ``Function`` (SX)."""
        x = ca.SX.sym("x", self.n_features_in_)
        if self.n_inputs_in_ is None:  # a state dictionary
            return ca.Function("g", [x], [self.symbolic(x)], ["x"], ["z"])
        u = ca.SX.sym("u", self.n_inputs_in_)
        return ca.Function("h", [x, u], [self.symbolic(x, u)], ["x", "u"], ["w"])


def state_blocks(angle_indices: Sequence[int] = (), product_indices: Sequence[int] = (),
                 product_degree: int = 1) -> list:
    """The fixed state part of kcpmpc's lifts: ``State()``, ``Trig(angles)`` and, for each speed
    x_s, ``Product([Polynomial((s,), product_degree), Trig(angles)])`` (x_s^d cos/sin x_a)."""
    angles = tuple(int(i) for i in angle_indices)
    if not angles:
        return [State()]
    return [State(), Trig(angles)] + [Product([Polynomial((int(s),), degree=int(product_degree)), Trig(angles)])
                                      for s in product_indices]


def free_features(n_features: int, n_x: int, angle_indices: Sequence[int] = (),
                  product_indices: Sequence[int] = (), product_degree: int = 1, label: str = "n_features") -> int:
    """The lift dimension left after the state part of ``state_blocks`` for a state of dimension
    ``n_x``: ``n_features - (n_x + 2 a (1 + s d))`` with a angles, s speeds and degree d (no
    products without angles). A ValueError naming ``label`` if the state part does not fit."""
    check_number(label, n_features, integer=True)
    check_number("product_degree", product_degree, integer=True, at_least=1)
    n_angles = len(angle_indices)
    n_state = n_x + 2 * n_angles * (1 + len(product_indices) * int(product_degree))
    if n_features < n_state:
        raise ValueError(f"{label}: lift dimension {n_features} is smaller than the state part of the "
                         f"lift ({n_state}: the state, cos/sin of each angle and their products with "
                         f"the speeds)")
    return int(n_features) - n_state


#: every block class by name (for model files)
BLOCKS: Dict[str, type] = {c.__name__: c for c in (State, Inputs, Components, Trig, Map, Polynomial,
                                                    Product, RBF, Saturation, RateLimit, Custom, Dictionary)}
