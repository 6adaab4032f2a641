"""Systems with unknown dynamics x+ = f(x, u): the "true" plants that kcpmpc learns and controls.

Every system exposes the same small interface (state and input sizes, ``dt``, input bounds, which
state components are the position and which are angles) and its step twice: in numpy, for the
simulator and data collection, and as a CasADi ``Function``, for the nonlinear baseline and tests.
The dynamics are written once (``_dynamics``) against a tiny math namespace so both paths agree.
"""
from __future__ import annotations

import math
import types
from typing import Callable, Dict, Sequence, Tuple

import casadi as ca
import numpy as np

__all__ = ["System", "Unicycle", "KinematicBicycle", "SYSTEMS", "make_system", "system_names"]

_NUMPY_MATH = types.SimpleNamespace(cos=np.cos, sin=np.sin, tan=np.tan, clip=np.clip)
_CASADI_MATH = types.SimpleNamespace(cos=ca.cos, sin=ca.sin, tan=ca.tan,
                                     clip=lambda v, lo, hi: ca.fmin(ca.fmax(v, lo), hi))


def _check_positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


class System:
    """Discrete-time system x+ = f(x, u) with box input bounds.

    Subclasses set the class attributes and implement ``_dynamics`` on lists of components.
    """

    name: str = "system"
    state_names: Tuple[str, ...] = ()
    input_names: Tuple[str, ...] = ()
    position_indices: Tuple[int, ...] = (0, 1)
    angle_indices: Tuple[int, ...] = ()
    default_u_lower: Tuple[float, ...] = ()
    default_u_upper: Tuple[float, ...] = ()
    #: box of initial states for random data collection (positions in metres, angles in radians)
    sample_lower: Tuple[float, ...] = ()
    sample_upper: Tuple[float, ...] = ()

    def __init__(self, dt: float = 0.1, u_lower: Sequence[float] | None = None,
                 u_upper: Sequence[float] | None = None):
        self.dt = _check_positive("dt", dt)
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

    # -- sizes -------------------------------------------------------------------------------
    @property
    def n_x(self) -> int:
        return len(self.state_names)

    @property
    def n_u(self) -> int:
        return len(self.input_names)

    def params(self) -> Dict[str, float]:
        """Parameters that, with ``name``, rebuild this system (used as a cache key and in files)."""
        return {"dt": self.dt, "u_lower": self.u_lower.tolist(), "u_upper": self.u_upper.tolist()}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dt={self.dt})"

    # -- dynamics ----------------------------------------------------------------------------
    def _dynamics(self, x: list, u: list, m: types.SimpleNamespace) -> list:
        raise NotImplementedError

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x+ = f(x, u) in numpy; broadcasts over leading axes (``x`` is (..., n_x))."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape[-1:] != (self.n_x,) or u.shape[-1:] != (self.n_u,):
            raise ValueError(f"{self.name}.step needs x (..., {self.n_x}) and u (..., {self.n_u}), "
                             f"got {x.shape} and {u.shape}")
        out = self._dynamics([x[..., i] for i in range(self.n_x)],
                             [u[..., j] for j in range(self.n_u)], _NUMPY_MATH)
        return np.stack(np.broadcast_arrays(*out), axis=-1)

    def casadi_step(self) -> ca.Function:
        """The same step as a CasADi ``Function`` ``f(x, u) -> x_next`` (built once, cached)."""
        if self._casadi_step is None:
            x = ca.SX.sym("x", self.n_x)
            u = ca.SX.sym("u", self.n_u)
            out = self._dynamics([x[i] for i in range(self.n_x)], [u[j] for j in range(self.n_u)],
                                 _CASADI_MATH)
            self._casadi_step = ca.Function("f", [x, u], [ca.vertcat(*out)], ["x", "u"], ["x_next"])
        return self._casadi_step

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.u_lower, self.u_upper)

    def position(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., list(self.position_indices)]

    def heading(self, x: np.ndarray) -> np.ndarray:
        """Heading angle, used by the simulator and plots (first angle component)."""
        return np.asarray(x)[..., self.angle_indices[0]]

    def stop_input(self, x: np.ndarray) -> np.ndarray:
        """The input that brings the system to rest fastest; the MPC's last-resort fallback."""
        return np.clip(np.zeros(self.n_u), self.u_lower, self.u_upper)

    def wrap_state(self, x: np.ndarray) -> np.ndarray:
        """Wrap angle components to (-pi, pi]."""
        x = np.array(x, dtype=float)
        for i in self.angle_indices:
            x[..., i] = np.arctan2(np.sin(x[..., i]), np.cos(x[..., i]))
        return x


class Unicycle(System):
    """Unicycle, forward Euler as in the paper: x+ = x + dt [v cos th, v sin th, omega]."""

    name = "unicycle"
    state_names = ("x", "y", "theta")
    input_names = ("v", "omega")
    position_indices = (0, 1)
    angle_indices = (2,)
    default_u_lower = (-1.0, -2.0)
    default_u_upper = (1.0, 2.0)
    sample_lower = (-3.0, -3.0, -np.pi)
    sample_upper = (3.0, 3.0, np.pi)

    def _dynamics(self, x, u, m):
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
    default_u_lower = (-2.0, -0.6)
    default_u_upper = (2.0, 0.6)
    sample_lower = (-3.0, -3.0, -np.pi, -0.5)
    sample_upper = (3.0, 3.0, np.pi, 1.5)

    def __init__(self, dt: float = 0.1, wheelbase: float = 0.3, max_speed: float = 1.5,
                 max_reverse: float = 0.5, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.wheelbase = _check_positive("wheelbase", wheelbase)
        self.max_speed = _check_positive("max_speed", max_speed)
        self.max_reverse = _check_positive("max_reverse", max_reverse)
        self.sample_lower = (-3.0, -3.0, -np.pi, -self.max_reverse)
        self.sample_upper = (3.0, 3.0, np.pi, self.max_speed)

    def params(self):
        return {**super().params(), "wheelbase": self.wheelbase, "max_speed": self.max_speed,
                "max_reverse": self.max_reverse}

    def _dynamics(self, x, u, m):
        px, py, th, v = x
        a, delta = u
        dt = self.dt
        return [px + dt * v * m.cos(th), py + dt * v * m.sin(th),
                th + dt * v * m.tan(delta) / self.wheelbase,
                m.clip(v + dt * a, -self.max_reverse, self.max_speed)]

    def stop_input(self, x):
        # brake toward zero speed without overshooting it in one step
        # (an unknown, non-finite speed: no acceleration, the wheels straight)
        speed = float(np.asarray(x)[3])
        a = np.clip(-speed / self.dt, self.u_lower[0], self.u_upper[0]) if math.isfinite(speed) else 0.0
        return np.clip(np.array([a, 0.0]), self.u_lower, self.u_upper)


SYSTEMS: Dict[str, Callable[..., System]] = {"unicycle": Unicycle, "bicycle": KinematicBicycle}


def system_names() -> list:
    return sorted(SYSTEMS)


def make_system(name: str, **params) -> System:
    """Build a registered system by name; unknown names or parameters raise ``ValueError``."""
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; known systems: {', '.join(system_names())}")
    try:
        return SYSTEMS[name](**params)
    except TypeError as exc:  # an unexpected keyword
        raise ValueError(f"bad parameter for system {name!r}: {exc}") from None
