"""Systems x+ = f(x, u): what kcpmpc needs to know about a robot, and the "true" plants it ships.

A system is a subclass of ``System`` that states its layout as class attributes and, when its
equations are known, its true step::

    class DoubleIntegrator(System):
        name = "double_integrator"
        state_names = ("x", "y", "vx", "vy")
        input_names = ("ax", "ay")
        position_indices = (0, 1)            # which state components are the position (x, y)
        default_u_lower, default_u_upper = (-1.0, -1.0), (1.0, 1.0)
        sample_lower = (-3.0, -3.0, -1.0, -1.0)   # box of initial states for random excitation
        sample_upper = (3.0, 3.0, 1.0, 1.0)

        def step(self, x, u):                # the true step, plain numpy
            return x + self.dt * np.array([x[2], x[3], u[0], u[1]])

Control never needs the equations (the MPC uses the learned model); simulation and random data
collection do. Three levels:

* ``step(x, u)`` overridden: a plain numpy step (one state at a time is enough).
* ``dynamics(x, u, m)`` overridden instead: the step written once on lists of components against
  a math namespace ``m`` (``cos``, ``sin``, ``tan``, ``clip``), which gives both the numpy
  ``step`` (broadcasting over leading axes) and the CasADi ``casadi_step`` (kcpmpc's own systems).
* neither: a system whose equations kcpmpc does not know (a simulator such as IR-SIM, a real
  robot). It can be learned from recorded data and controlled on a ``Plant``; ``step`` raises
  ``UnknownDynamicsError``.

Constructor parameters follow the scikit-learn convention: every ``__init__`` argument is stored
under its own name, so ``params()`` rebuilds the system and files can record it.

Systems are found by name: kcpmpc's own, those added with ``register_system(name, cls)``, and
those of installed packages that declare an entry point in the group ``kcpmpc.systems``
(``name = "package.module:Class"``), loaded when first asked for.
"""
from __future__ import annotations

import hashlib
import inspect
import math
import textwrap
import types
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Type

import casadi as ca
import numpy as np

from ..core import Registry, check_mpc_options, check_number, code_digest, did_you_mean, is_number
from ..core import names

__all__ = ["System", "Unicycle", "KinematicBicycle", "UnknownDynamicsError", "register_system", "unregister_system",
           "system_class", "make_system", "system_names", "system_parameters", "system_from_description",
           "layout_mismatch", "steering_radius", "named_limits", "ENTRY_POINT_GROUP"]

ENTRY_POINT_GROUP = names.SYSTEM_ENTRY_POINTS   # defined in kcpmpc.core.names for the parser

_NUMPY_MATH = types.SimpleNamespace(cos=np.cos, sin=np.sin, tan=np.tan, clip=np.clip)
_CASADI_MATH = types.SimpleNamespace(cos=ca.cos, sin=ca.sin, tan=ca.tan,
                                     clip=lambda v, lo, hi: ca.fmin(ca.fmax(v, lo), hi))


class UnknownDynamicsError(NotImplementedError, ValueError):
    """The system's equations are not known to kcpmpc: it cannot be simulated, only run on a plant."""


#: the longest control period a system accepts [s]: beyond it a step's motion leaves any
#: workspace and the model's least squares are ill-posed
MAX_DT = 60.0


def _check_positive(name: str, value: float) -> float:
    return check_number(name, value, greater_than=0)


def _check_layout(cls) -> None:
    """The class attributes describe a usable system (names, indices, boxes)."""
    where = f"system class {cls.__name__}"
    if not isinstance(cls.name, str) or not cls.name.strip():
        raise ValueError(f"{where}: name must be a non-empty string, got {cls.name!r}")
    for attr in ("state_names", "input_names"):
        names = getattr(cls, attr)
        if (not isinstance(names, (tuple, list)) or not names
                or not all(isinstance(n, str) and n.strip() for n in names)):
            raise ValueError(f"{where}: {attr} must be a non-empty tuple of strings, got {names!r}")
    columns = list(cls.state_names) + list(cls.input_names)
    if "episode" in columns or len(set(columns)) != len(columns):
        raise ValueError(f"{where}: state and input names must be distinct and not 'episode', "
                         f"got {columns}")
    n_x = len(cls.state_names)
    for attr, count in (("position_indices", 2), ("angle_indices", None)):
        idx = getattr(cls, attr)
        ok = (isinstance(idx, (tuple, list)) and all(
            is_number(i) and isinstance(i, (int, np.integer)) and 0 <= i < n_x for i in idx)
            and len(set(idx)) == len(idx) and (count is None or len(idx) == count))
        if not ok:
            size = "two distinct" if count else "distinct"
            raise ValueError(f"{where}: {attr} must be {size} state indices in 0..{n_x - 1}, got {idx!r}")
    if set(cls.position_indices) & set(cls.angle_indices):
        raise ValueError(f"{where}: a state component cannot be both a position and an angle")
    try:
        check_mpc_options("mpc_defaults", cls.mpc_defaults)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if cls.heading_index is not None and cls.heading_index not in cls.angle_indices:
        raise ValueError(f"{where}: heading_index must be None or one of the angle_indices "
                         f"{tuple(cls.angle_indices)}, got {cls.heading_index!r}")


class System:
    """Discrete-time system x+ = f(x, u) with box input bounds (see the module docstring).

    Class attributes: ``name``; ``state_names``, ``input_names`` (also the columns of recorded
    data files); ``position_indices`` (the two components that are the position x, y) and
    ``angle_indices`` (components that wrap, lifted as cos/sin); ``heading_index`` (the angle
    that is the direction of travel, or None); ``default_u_lower`` / ``default_u_upper`` (input
    bounds); ``sample_lower`` / ``sample_upper`` (box of initial states for random excitation,
    optional); ``mpc_defaults`` (the MPC settings that suit this robot, over kcpmpc's defaults:
    the keys of ``kcpmpc.core.validation.MPC_OPTIONS``, e.g. ``{"length_scale": 2.0}`` for a
    robot that works at the scale of metres; a scenario's ``"mpc"`` and ``--mpc`` override them);
    ``state_limits`` (``{state name: (lower, upper)}``, either side may be +-inf: the speeds or
    the steering angle the robot cannot leave; the MPC keeps its predicted states within them as
    soft constraints, ``kcpmpc.control.problem``; an instance may set its own in ``__init__``);
    ``input_rate_limits`` (``{input name: rate}``, the largest |du/dt| the robot's actuators
    follow, in the input's units per second: an acceleration limit on a speed input, a steering
    rate; the MPC keeps every planned change u_k - u_{k-1} within rate * dt over the horizon, from
    the input applied last, as hard constraints).

    A robot that cannot turn in place says so through ``turning_radius`` (its minimum turning
    radius, 0 by default) and ``speed_range`` (its signed speed bounds); the closed loop then
    plans drivable paths for it (``kcpmpc.planning.car_reference``).
    """

    name: str = "system"
    state_names: Tuple[str, ...] = ()
    input_names: Tuple[str, ...] = ()
    position_indices: Tuple[int, ...] = (0, 1)
    angle_indices: Tuple[int, ...] = ()
    heading_index: Optional[int] = None
    default_u_lower: Tuple[float, ...] = ()
    default_u_upper: Tuple[float, ...] = ()
    sample_lower: Optional[Tuple[float, ...]] = None
    sample_upper: Optional[Tuple[float, ...]] = None
    mpc_defaults: Dict[str, object] = {}
    state_limits: Dict[str, Tuple[float, float]] = {}
    input_rate_limits: Dict[str, float] = {}

    def __init__(self, dt: float = 0.1, u_lower: Sequence[float] | None = None,
                 u_upper: Sequence[float] | None = None):
        _check_layout(type(self))
        self.dt = check_number("dt", dt, greater_than=0, at_most=MAX_DT)
        lower = np.asarray(self.default_u_lower if u_lower is None else u_lower, dtype=float)
        upper = np.asarray(self.default_u_upper if u_upper is None else u_upper, dtype=float)
        for label, b in (("u_lower", lower), ("u_upper", upper)):
            if b.shape != (self.n_u,):
                raise ValueError(f"{label} must have {self.n_u} entries, got shape {b.shape}")
            if not np.all(np.isfinite(b)):
                raise ValueError(f"{label} must be finite, got {b.tolist()}")
        if np.any(lower >= upper):
            raise ValueError(f"input bounds need lower < upper, got {lower.tolist()} and {upper.tolist()}")
        self.u_lower, self.u_upper = lower, upper
        self._casadi_step: ca.Function | None = None
        self._casadi_stop: ca.Function | None = None

    # -- sizes and description ---------------------------------------------------------------
    @property
    def n_x(self) -> int:
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        return len(self.input_names)

    def params(self) -> Dict[str, object]:
        """The constructor's arguments, read from the attributes of the same names
        (scikit-learn's convention): ``make_system(name, **params())`` rebuilds the system."""
        out: Dict[str, object] = {}
        for key, p in inspect.signature(type(self).__init__).parameters.items():
            if key == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                continue
            if not hasattr(self, key):
                raise ValueError(f"{type(self).__name__}.__init__ argument {key!r} is not stored "
                                 f"as self.{key}: params() cannot rebuild the system")
            value = getattr(self, key)
            out[key] = value.tolist() if isinstance(value, np.ndarray) else value
        return out

    def state_bounds(self) -> Tuple[np.ndarray, np.ndarray]:
        """(lower, upper) bounds of every state component from ``state_limits`` (+-inf where a
        component has none); a limit on an unknown state, or one with lower >= upper, raises
        ``ValueError`` naming it (``named_limits``)."""
        lower, upper = np.full(self.n_x, -np.inf), np.full(self.n_x, np.inf)
        for i, (lo, hi) in named_limits("state_limits", self.state_limits, self, "state",
                                        "(lower, upper)", _bound_pair).items():
            lower[i], upper[i] = lo, hi
        return lower, upper

    def input_rate_bounds(self) -> np.ndarray:
        """The largest change of each input in one step, rate * dt, from ``input_rate_limits``
        (+inf where an input has none); a limit on an unknown input, or one that is not > 0,
        raises ``ValueError`` naming it (``named_limits``)."""
        bounds = np.full(self.n_u, np.inf)
        for i, rate in named_limits("input_rate_limits", self.input_rate_limits, self, "input", "rate",
                                    lambda path, r: check_number(path, r, greater_than=0, finite=False)).items():
            bounds[i] = rate * self.dt
        return bounds

    @property
    def turning_radius(self) -> float:
        """The minimum turning radius [m]: 0 for a robot that can turn in place (the default)."""
        return 0.0

    @property
    def speed_range(self) -> Optional[Tuple[float, float]]:
        """(lowest, highest) signed speed along the heading [m/s] (a negative lowest: it can
        reverse), or None when the system does not say."""
        return None

    @property
    def has_dynamics(self) -> bool:
        """Whether kcpmpc knows the true step (``step`` or ``dynamics`` is defined)."""
        cls = type(self)
        return cls.step is not System.step or cls.dynamics is not System.dynamics

    def batch_step(self) -> Optional[Callable[[np.ndarray, np.ndarray, np.ndarray], None]]:
        """``step(X (B, n_x), U (B, n_u), out (B, n_x))``: ``dynamics`` on the components as
        arrays, written into ``out``, without ``step``'s per-call conversions and checks (a
        rollout in a hot loop, ``kcpmpc.control.fallback``); None for a system with its own
        ``step`` or no equations."""
        cls = type(self)
        if cls.step is not System.step or cls.dynamics is System.dynamics:
            return None

        def step(X: np.ndarray, U: np.ndarray, out: np.ndarray) -> None:
            for i, c in enumerate(self.dynamics(list(X.T), list(U.T), _NUMPY_MATH)):
                out[:, i] = c
        return step

    @property
    def state_dependent_stop(self) -> bool:
        """Whether ``stop_input`` depends on the state (it is overridden; the base class's is
        zero clipped to the bounds)."""
        return type(self).stop_input is not System.stop_input

    def dynamics_fingerprint(self) -> Optional[str]:
        """Hash of the code of this system's class and its bases below ``System``
        (``kcpmpc.core.atomic.code_digest``: what it does, not its docstrings or comments), or None
        when the source is not visible (a class built at run time): a changed dynamics changes
        it."""
        h = hashlib.sha256()
        for cls in type(self).__mro__:
            if cls is System or not issubclass(cls, System):
                continue
            try:
                h.update(code_digest(textwrap.dedent(inspect.getsource(cls))).encode())
            except (OSError, TypeError, SyntaxError):
                return None
        return h.hexdigest()[:16]

    def describe(self) -> dict:
        """What a model file records about its system (JSON): name, parameters, dt, state
        layout, input bounds and the dynamics' fingerprint."""
        return {"name": self.name, "params": self.params(), "dt": self.dt,
                "state_names": list(self.state_names), "input_names": list(self.input_names),
                "position_indices": [int(i) for i in self.position_indices],
                "angle_indices": [int(i) for i in self.angle_indices],
                "u_lower": self.u_lower.tolist(), "u_upper": self.u_upper.tolist(),
                "dynamics": self.dynamics_fingerprint()}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dt={self.dt})"

    # -- dynamics ----------------------------------------------------------------------------
    def dynamics(self, x: list, u: list, m: types.SimpleNamespace) -> list:
        """The step on lists of components, against the math namespace ``m`` (numpy or CasADi).
        Override this (or ``step``); the base class has no equations."""
        raise UnknownDynamicsError(
            f"system {self.name!r} has no known equations (neither step nor dynamics is defined): "
            f"kcpmpc can learn it from recorded data and control it on a plant, not simulate it")

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The true step x+ = f(x, u) in numpy; broadcasts over leading axes (``x`` is (..., n_x))."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape[-1:] != (self.n_x,) or u.shape[-1:] != (self.n_u,):
            raise ValueError(f"{self.name}.step needs x (..., {self.n_x}) and u (..., {self.n_u}), "
                             f"got {x.shape} and {u.shape}")
        out = self.dynamics([x[..., i] for i in range(self.n_x)],
                            [u[..., j] for j in range(self.n_u)], _NUMPY_MATH)
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def casadi_step(self) -> ca.Function:
        """The same step as a CasADi ``Function`` ``f(x, u) -> x_next`` (built once, cached);
        needs ``dynamics``."""
        if type(self).dynamics is System.dynamics:
            raise UnknownDynamicsError(f"system {self.name!r} has no CasADi dynamics (only "
                                       f"{'a numpy step' if self.has_dynamics else 'no equations'})")
        if self._casadi_step is None:
            x = ca.SX.sym("x", self.n_x)
            u = ca.SX.sym("u", self.n_u)
            out = self.dynamics([x[i] for i in range(self.n_x)], [u[j] for j in range(self.n_u)],
                                _CASADI_MATH)
            self._casadi_step = ca.Function("f", [x, u], [ca.vertcat(*out)], ["x", "u"], ["x_next"])
        return self._casadi_step

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        # np.minimum/np.maximum: np.clip's Python wrapper costs more than the MPC's solve
        return np.minimum(np.maximum(u, self.u_lower), self.u_upper)

    def position(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., list(self.position_indices)]

    def stop_input(self, x: np.ndarray) -> np.ndarray:
        """The input that brings the system to rest fastest; the MPC's last-resort fallback.
        The default is zero clipped to the bounds (right for velocity inputs)."""
        return np.clip(np.zeros(self.n_u), self.u_lower, self.u_upper)

    def stop_law(self, x: list, m: types.SimpleNamespace) -> Optional[list]:
        """``stop_input`` on the list of state components against the math namespace ``m``
        (numpy or CasADi, as ``dynamics``), for a system whose stop input depends on the state
        (``state_dependent_stop``); None (the default) where it is not written so. It lets the
        fallback roll its braking out in one CasADi evaluation (``casadi_stop``)."""
        return None

    def casadi_stop(self) -> Optional[ca.Function]:
        """``stop_law`` as a CasADi ``Function`` ``stop(x) -> u`` (built once, cached), or None
        when the system has no ``stop_law``."""
        if self._casadi_stop is None:
            x = ca.SX.sym("x", self.n_x)
            law = self.stop_law([x[i] for i in range(self.n_x)], _CASADI_MATH)
            if law is None:
                return None
            self._casadi_stop = ca.Function("stop", [x], [ca.vertcat(*law)], ["x"], ["u"])
        return self._casadi_stop


class Unicycle(System):
    """Unicycle, forward Euler as in the paper: x+ = x + dt [v cos th, v sin th, omega]."""

    name = "unicycle"
    state_names = ("x", "y", "theta")
    input_names = ("v", "omega")
    position_indices = (0, 1)
    angle_indices = (2,)
    heading_index = 2
    default_u_lower = (-1.0, -2.0)
    default_u_upper = (1.0, 2.0)
    sample_lower = (-3.0, -3.0, -np.pi)
    sample_upper = (3.0, 3.0, np.pi)

    def dynamics(self, x, u, m):
        px, py, th = x
        v, w = u
        dt = self.dt
        return [px + dt * v * m.cos(th), py + dt * v * m.sin(th), th + dt * w]


class KinematicBicycle(System):
    """Kinematic bicycle (rear-axle reference), forward Euler.

    State (x, y, heading, speed), input (acceleration, steering angle):
    x+ = x + dt v cos th, y+ = y + dt v sin th, th+ = th + dt v tan(delta) / L,
    v+ = clip(v + dt a, -max_reverse, max_speed): the drive saturates (1.5 m/s forward and
    0.5 m/s in reverse by default), as a real one does.
    """

    name = "bicycle"
    state_names = ("x", "y", "theta", "speed")
    input_names = ("accel", "steer")
    position_indices = (0, 1)
    angle_indices = (2,)
    heading_index = 2
    default_u_lower = (-2.0, -0.6)
    default_u_upper = (2.0, 0.6)

    def __init__(self, dt: float = 0.1, wheelbase: float = 0.3, max_speed: float = 1.5,
                 max_reverse: float = 0.5, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.wheelbase = _check_positive("wheelbase", wheelbase)
        self.max_speed = _check_positive("max_speed", max_speed)
        self.max_reverse = _check_positive("max_reverse", max_reverse)
        self.sample_lower = (-3.0, -3.0, -np.pi, -self.max_reverse)
        self.sample_upper = (3.0, 3.0, np.pi, self.max_speed)

    def dynamics(self, x, u, m):
        px, py, th, v = x
        a, delta = u
        dt = self.dt
        return [px + dt * v * m.cos(th), py + dt * v * m.sin(th),
                th + dt * v * m.tan(delta) / self.wheelbase,
                m.clip(v + dt * a, -self.max_reverse, self.max_speed)]

    @property
    def turning_radius(self) -> float:
        """wheelbase / tan of the steering bound (the smaller side)."""
        return steering_radius(self.wheelbase, min(-self.u_lower[1], self.u_upper[1]))

    @property
    def speed_range(self) -> Tuple[float, float]:
        return -self.max_reverse, self.max_speed

    def stop_law(self, x, m):
        # brake toward zero speed without overshooting it in one step, the wheels straight
        return [m.clip(-x[3] / self.dt, self.u_lower[0], self.u_upper[0]),
                m.clip(0.0, self.u_lower[1], self.u_upper[1])]

    def stop_input(self, x):
        # (an unknown, non-finite speed: no acceleration, the wheels straight)
        x = np.asarray(x, dtype=float)
        if not math.isfinite(float(x[3])):
            return np.clip(np.zeros(2), self.u_lower, self.u_upper)
        return np.array([float(c) for c in self.stop_law(list(x), _NUMPY_MATH)])



def named_limits(field: str, limits: Any, system: "System", kind: str, entry: str,
                 parse: Callable[[str, Any], Any]) -> Dict[int, Any]:
    """The entries of a per-component limits dict ``{name: value}`` of ``system`` (its
    ``state_limits``, ``input_rate_limits``, or the MPC's ``state_margins``) by component index,
    each value read by ``parse(path, value)`` (``path`` is ``field.name``, for its message).
    ``kind`` is ``"state"`` or ``"input"``, the names ``system.state_names`` or
    ``system.input_names``; ``entry`` says what a value is, for the message of a non-dict. A
    non-dict, or a name that is not one of the system's (with a did-you-mean and the valid
    names), raises ``ValueError`` naming the field."""
    names = list(system.state_names if kind == "state" else system.input_names)
    if not isinstance(limits, dict):
        raise ValueError(f"{system.name}: {field} must be a dict of {kind} name: {entry}, got {limits!r}")
    out: Dict[int, Any] = {}
    for key, value in limits.items():
        if key not in names:
            article = "an" if kind[0] in "aeiou" else "a"
            raise ValueError(f"{field}.{key}: not {article} {kind} of {system.name}"
                             f"{did_you_mean(str(key), names)}; {kind}s: {', '.join(names)}")
        out[names.index(key)] = parse(f"{field}.{key}", value)
    return out


def _bound_pair(path: str, bounds: Any) -> Tuple[float, float]:
    """(lower, upper) of one state limit, lower < upper (either may be infinite)."""
    if not (isinstance(bounds, (tuple, list)) and len(bounds) == 2):
        raise ValueError(f"{path}: must be (lower, upper), got {bounds!r}")
    lo, hi = (check_number(path, b, finite=False) for b in bounds)
    if not lo < hi:
        raise ValueError(f"{path}: needs lower < upper, got ({lo:g}, {hi:g})")
    return lo, hi

def steering_radius(wheelbase: float, max_steer: float) -> float:
    """The turning radius wheelbase / tan(max_steer) of a kinematic car (0 when the steering
    reaches pi/2 or more: it turns in place; inf when it cannot steer)."""
    if max_steer >= math.pi / 2:
        return 0.0
    return wheelbase / math.tan(max_steer) if max_steer > 0 else math.inf


# -- the registry -----------------------------------------------------------------------------------
def _check_system(name: str, cls: Any) -> Type[System]:
    if not (isinstance(cls, type) and issubclass(cls, System)):
        raise ValueError(f"register_system({name!r}, ...): needs a subclass of kcpmpc.world.systems.System, "
                         f"got {cls!r}")
    _check_layout(cls)
    if cls.name != name:
        raise ValueError(f"register_system({name!r}, {cls.__name__}): the class's name is {cls.name!r}")
    return cls


#: the systems by name: kcpmpc's, registered ones, installed packages' (``kcpmpc.core.Registry``)
_SYSTEMS: Registry[Type[System]] = Registry("system", {"bicycle": KinematicBicycle, "unicycle": Unicycle},
                                           ENTRY_POINT_GROUP, check=_check_system)


def register_system(name: str, cls: Type[System], replace: bool = False) -> Type[System]:
    """Make ``cls`` (a ``System`` subclass whose ``name`` is ``name``) known to ``make_system``,
    scenario files and the command line. Registering another class under a taken name needs
    ``replace=True``. Returns ``cls``."""
    return _SYSTEMS.register(name, cls, replace)


def unregister_system(name: str) -> None:
    """Forget a registered system (the built-in unicycle and bicycle are restored, not removed)."""
    _SYSTEMS.unregister(name)


def system_class(name: str) -> Type[System]:
    """The class of a system by name: registered, else from an installed package's entry point."""
    return _SYSTEMS.get(name)


def system_names() -> List[str]:
    """Names of the registered systems and of those installed packages declare (not loaded)."""
    return sorted(_SYSTEMS.names())


def system_parameters(name: str) -> List[str]:
    """The constructor parameters of the system ``name`` (what ``--param`` and a scenario's
    ``system`` object may set), ``u_lower`` and ``u_upper`` included."""
    return [p.name for p in inspect.signature(system_class(name)).parameters.values()
            if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def make_system(name: str, **params) -> System:
    """Build a system by name; an unknown name, or a parameter its constructor does not take
    (named with a did-you-mean and the valid ones), raises ``ValueError``."""
    cls = system_class(name)
    takes_any = any(p.kind is p.VAR_KEYWORD for p in inspect.signature(cls).parameters.values())
    known = system_parameters(name)
    for key in params:
        if key not in known and not takes_any:
            raise ValueError(f"{key}: unknown parameter of system {name!r}"
                             f"{did_you_mean(key, known)}; valid: {', '.join(known)}")
    try:
        return cls(**params)
    except TypeError as exc:  # an unexpected keyword
        raise ValueError(f"bad parameter for system {name!r}: {exc}") from None


def system_from_description(record) -> System:
    """Rebuild the system of a ``System.describe`` record (a model file's ``"system"``)."""
    if not (isinstance(record, dict) and isinstance(record.get("name"), str)
            and isinstance(record.get("params"), dict)):
        raise ValueError("the system record must be an object with a name and params (System.describe)")
    return make_system(record["name"], **record["params"])


_LAYOUT = ("name", "state_names", "input_names", "position_indices", "angle_indices", "dt")


def layout_mismatch(record, system: System) -> Optional[str]:
    """How a ``System.describe`` record differs from ``system`` in name, state layout or dt (the
    first difference, as a phrase), or None when they match."""
    mine = system.describe()
    record = record if isinstance(record, dict) else {}
    for key in _LAYOUT:
        if record.get(key) != mine[key]:
            return f"{key} {record.get(key)!r}, not {mine[key]!r}"
    return None
