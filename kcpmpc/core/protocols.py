"""The small contracts the pipeline relies on, in one place (PEP 544 protocols).

Anything that has these methods can be plugged in: kcpmpc's own classes satisfy them, and so can a
user's, without subclassing. Names (``"bilinear"``, ``"osqp"``, ``"unicycle"``) are resolved to
objects at the edge (command line, scenario files, entry points); below that the pipeline takes
objects.

Data flow of Algorithm 1: a ``Plant`` is driven to record data; a ``Lift`` and a ``Model`` are fitted
to it; a ``Reference`` proposes a waypoint; the MPC (whose QP goes to a ``QPBackend``) returns the
input that is applied to the ``Plant``. The closed loop (``kcpmpc.loop.closedloop.run``) drives any
``Controller`` on any ``Plant``: every step it hands the controller an ``Observation`` and applies
the input of the ``ControlStep`` it gets back.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Protocol, Sequence, Union, runtime_checkable

import numpy as np

from .status import Status
from .validation import check_number, check_vector

__all__ = ["Lift", "Model", "Reference", "Plant", "QPBackend", "QPResult", "Observation", "ControlStep",
           "Controller", "MarginController", "LaserScan", "ScanningPlant", "Predictor"]


@runtime_checkable
class Lift(Protocol):
    """A dictionary z = g(x) (scikit-learn transformer) whose output starts with the raw state,
    so the read-out x_hat = C z is a selection. ``casadi_function`` is the same map as a CasADi
    ``Function`` g(x) -> z for the optimiser."""

    def fit(self, X: np.ndarray, y: None = None) -> "Lift": ...

    def transform(self, X: np.ndarray) -> np.ndarray: ...

    def casadi_function(self): ...


@runtime_checkable
class Model(Protocol):
    """A fitted lifted model: sizes ``n_x_``, ``n_u_``, ``lift_dim_``, the read-out ``C_`` (n_x, p),
    numpy prediction and rollouts, and CasADi functions ``lift`` g(x) -> z, ``step``
    F(z, u) -> z+, ``readout`` C z, ``predict`` (x, u) -> x_hat+ that the MPC linearises."""

    n_x_: int
    n_u_: int
    lift_dim_: int
    C_: np.ndarray

    def fit(self, X: np.ndarray, U: np.ndarray, X_next: np.ndarray) -> "Model": ...

    def predict(self, X: np.ndarray, U: np.ndarray) -> np.ndarray: ...

    def rollout_batch(self, X0: np.ndarray, U: np.ndarray) -> np.ndarray: ...

    def casadi_functions(self) -> Dict[str, object]: ...


@runtime_checkable
class Reference(Protocol):
    """Algorithm 1, line 9: a local waypoint (2,) for the MPC from the robot's position, the
    current target, the obstacles, the time ``t`` at which to query them (the closed loop passes
    a ``Plant``'s snapshots and t = 0, their present), the margin and the robot radius.
    ``reset`` forgets everything between episodes. A reference with a class attribute
    ``uses_heading = True`` is also passed ``heading=`` (the state's ``System.heading_index``
    component) by the closed loop, as ``kcpmpc.planning.car_reference.CarReference`` is."""

    def reset(self) -> None: ...

    def __call__(self, position: np.ndarray, target: np.ndarray, obstacles: Sequence,
                 t: float, delta: float, radius: float = 0.0) -> np.ndarray: ...


@runtime_checkable
class Plant(Protocol):
    """What the closed loop talks to: a simulator with known equations, one whose equations
    kcpmpc does not know (IR-SIM), or a robot driver.

    ``dt`` is the control period [s]. ``reset(x0, seed)`` puts the plant at state ``x0`` (or its
    own initial state when None) at time 0 with its noise drawn from ``seed`` (an int, or a numpy
    ``Generator`` to draw from, as ``np.random.default_rng`` accepts) and returns the measured
    state. ``apply(u)`` applies the input for one period and returns the measured state after it.
    ``obstacles()`` returns the obstacles as measured now: a list of ``kcpmpc.world.obstacles.Obstacle``
    whose geometry is at its measured pose and whose ``velocity`` is its measured velocity (a
    snapshot: ``at(0)`` is the present), in a fixed order with fixed shapes (the MPC is built
    with the shapes and offsets them by the measured positions). ``collided()`` says whether the
    last step collided in the plant's own judgement (False when the plant has none). ``t`` is
    the plant's time [s]. ``kcpmpc.world.plant.SystemPlant`` is the plant of a system with known
    equations.
    """

    @property
    def dt(self) -> float: ...

    @property
    def t(self) -> float: ...

    def reset(self, x0: Optional[np.ndarray] = None, seed=None) -> np.ndarray: ...

    def apply(self, u: np.ndarray) -> np.ndarray: ...

    def obstacles(self) -> List: ...

    def collided(self) -> bool: ...


@runtime_checkable
class QPBackend(Protocol):
    """A QP solver for the MPC, OSQP style: min 1/2 x'Px + q'x s.t. l <= Ax <= u.

    ``setup`` is called once per run with the sparsity (P the upper triangle and A as scipy CSC
    matrices whose stored entries, structural zeros included, are every entry that will ever
    change) and the constant bounds (rows with l == u are equalities for good); ``update`` then
    gives new numbers (any argument may be None: unchanged; ``Px``/``Ax`` are the nonzeros in
    the setup's storage order), ``warm_start`` the shifted previous solution and duals, and
    ``solve`` returns a ``QPResult`` (status from ``kcpmpc.core.status.Status``, iterations,
    x, y). Optional attributes: ``tolerance`` (how far a solution may violate a row; the MPC
    tightens its safety rows by it; 0 when absent), ``formulation`` (``"condensed"`` or
    ``"sparse"``, the problem form the solver prefers) and ``uses_warm_start`` (False: the MPC
    does not call ``warm_start``; True when absent). ``solve`` may fail or raise: the MPC
    then applies its fallback.

    Optionally, ``layout(P, A, l, u)`` (CasADi sparsities of P and A, the constant row bounds)
    returns a CasADi ``Function`` of (q, A, minus_g0, P) computing the solver's own dense arrays
    from a step's data (row bounds l + minus_g0, u + minus_g0); the MPC then evaluates it within
    its data function (compiled with it) and calls ``update_layout(*outputs)`` (CasADi's
    column-major matrices, views of the output buffers, valid until the next step) instead of
    ``update``, with None for the first (the Hessian) when P is constant (a linear model's: the
    numbers given at ``setup`` hold), as ``update`` gets ``Px=None``. DAQP's back-end does; it saves
    the copies and index operations in Python."""

    def setup(self, P, q: np.ndarray, A, l: np.ndarray, u: np.ndarray) -> None: ...

    def update(self, q: Optional[np.ndarray] = None, l: Optional[np.ndarray] = None,
               u: Optional[np.ndarray] = None, Px: Optional[np.ndarray] = None,
               Ax: Optional[np.ndarray] = None) -> None: ...

    def warm_start(self, x: Optional[np.ndarray] = None, y: Optional[np.ndarray] = None) -> None: ...

    def solve(self) -> QPResult: ...


@dataclass
class QPResult:
    """A back-end's answer: status, iterations, primal x (n,) and dual y (m,) (OSQP's signs:
    y > 0 at an upper bound, y < 0 at a lower one)."""

    status: Status
    iterations: int
    x: np.ndarray
    y: np.ndarray


@dataclass(frozen=True)
class Observation:
    """What a controller sees at one control step: the plant's time ``t`` [s], the measured
    state ``x`` (n_x,), the obstacles as measured now (``Plant.obstacles``: snapshots whose
    ``at(0)`` is the present), the current ``target`` (2,) with its index ``target_index`` in
    ``targets`` (k, 2), the task's targets in order (k = 0 for a run without targets, as a
    recording is)."""

    t: float
    x: np.ndarray
    obstacles: Sequence
    target: np.ndarray
    target_index: int = 0
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))


@dataclass
class ControlStep:
    """What a controller returns for one step: the input ``u`` (n_u,) to apply, the ``status``
    (``Status``; a failed one is counted as a solver failure), and for the record and the
    figures: the planned positions ``plan`` (N + 1, 2) (None: no plan), the ``waypoint`` (2,)
    it steered to (None: none), whether a soft constraint's slack was active, the margin
    ``delta`` used (a number, or one per horizon step, the first step's first), ``timing``
    (named parts of the step in milliseconds, e.g. the MPC's ``solve``) and ``failures``, the
    solver failures within the step (None: one if the status failed; the MPC counts at most
    one per step: a failed standstill probe is not counted); ``waiting``: the controller is
    waiting for a moving obstacle to pass (the progress monitor does not count the step as one
    without progress); ``escaping``: it follows an escape from a pocket it was stuck in
    (``kcpmpc.planning.ReferenceGenerator``'s ``waiting_`` and ``escaping_``); ``deadline_cause``:
    for a step whose deadline ran out, where (the MPC's: ``reference``, ``setup``, ``solve``; a
    step that applied its input after the deadline: ``solve``, its solve ended after it, or
    ``finish``, what followed the solve or replaced it); the loop counts every such step as a
    deadline miss."""

    u: np.ndarray
    status: Status = Status.SOLVED
    plan: Optional[np.ndarray] = None
    waypoint: Optional[np.ndarray] = None
    slack_active: bool = False
    delta: Union[float, np.ndarray] = 0.0
    timing: Mapping[str, float] = field(default_factory=dict)
    failures: Optional[int] = None
    waiting: bool = False
    escaping: bool = False
    deadline_cause: Optional[str] = None  # a ``fallback_deadline`` step: what used the budget


@runtime_checkable
class Controller(Protocol):
    """A controller of the closed loop: ``reset()`` forgets everything between runs (the loop
    calls it before the first step), ``step(observation)`` returns the ``ControlStep`` whose
    input is applied. kcpmpc's MPC with its reference generator, the CBF-QP, IR-SIM's behaviours
    and the random-input recorder are controllers (``kcpmpc.control.controllers`` registers them by
    name); so is anything else with these two methods.

    A controller whose margin can change during a run (the online adaptive conformal margin of
    ``kcpmpc.loop.closedloop.run(..., online=...)``) is a ``MarginController``."""

    def reset(self) -> None: ...

    def step(self, observation: Observation) -> ControlStep: ...


@runtime_checkable
class MarginController(Controller, Protocol):
    """A ``Controller`` that also takes ``set_margin(delta)``: the tightening margin Delta
    (a number >= 0, or one per horizon step; +inf stops the robot) for its next steps. The
    closed loop calls it before every step but the first when it adapts the margin online."""

    def set_margin(self, delta: Union[float, np.ndarray]) -> None: ...


@dataclass(frozen=True)
class LaserScan:
    """A planar range scan with the fields of ROS ``sensor_msgs/LaserScan``: beam i points at
    ``angle_min + i * angle_increment`` [rad] in the sensor's frame and returned ``ranges[i]`` [m];
    a return is valid when it is finite and within ``[range_min, range_max)``, anything else
    (NaN, +-inf, out of range) is "no return" (nothing seen on that beam up to ``range_max``, not
    free space beyond it). ``pose`` is the sensor's pose (x, y, heading) in the world frame at
    time ``t`` [s]; ``noise_std`` the documented standard deviation of a range [m] (0: exact)."""

    angle_min: float
    angle_increment: float
    ranges: np.ndarray
    range_min: float
    range_max: float
    pose: np.ndarray
    t: float = 0.0
    noise_std: float = 0.0

    def __post_init__(self):
        check_number("scan.angle_min", self.angle_min)
        check_number("scan.angle_increment", self.angle_increment, greater_than=0.0)
        check_number("scan.range_min", self.range_min, at_least=0.0)
        check_number("scan.range_max", self.range_max, greater_than=self.range_min)
        check_number("scan.t", self.t)
        check_number("scan.noise_std", self.noise_std, at_least=0.0)
        try:  # NaN and +-inf are "no return" (ROS's convention), so not check_array's rules
            ranges = np.asarray(self.ranges, dtype=float)
        except (TypeError, ValueError):
            raise ValueError("scan.ranges: must be an array of numbers") from None
        if ranges.ndim != 1 or ranges.size == 0:
            raise ValueError(f"scan.ranges: must be a non-empty 1-dimensional array, got shape {ranges.shape}")
        object.__setattr__(self, "ranges", ranges)
        object.__setattr__(self, "pose", check_vector("scan.pose", self.pose, 3))

    @property
    def angles(self) -> np.ndarray:
        """Each beam's angle in the sensor's frame (n,) [rad]."""
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))

    @property
    def valid(self) -> np.ndarray:
        """Which beams returned (n,) bool: finite and within [range_min, range_max)."""
        r = self.ranges
        with np.errstate(invalid="ignore"):
            return np.isfinite(r) & (r >= self.range_min) & (r < self.range_max)

    def points(self) -> np.ndarray:
        """The valid returns as points in the world frame (k, 2), in beam order."""
        ok = self.valid
        a = self.angles[ok] + self.pose[2]
        r = self.ranges[ok]
        return self.pose[:2] + r[:, None] * np.column_stack([np.cos(a), np.sin(a)])


@runtime_checkable
class ScanningPlant(Plant, Protocol):
    """A ``Plant`` with a planar range sensor: ``scan()`` returns the ``LaserScan`` taken at the
    measured state after the last ``reset``/``apply`` (IR-SIM's ``lidar2d``, a simulated scan in
    kcpmpc's own simulator, a physics engine's ray casts, a robot driver's /scan)."""

    def scan(self) -> LaserScan: ...


@runtime_checkable
class Predictor(Protocol):
    """Other agents' future positions from their track histories (scikit-learn conventions).

    ``fit(tracks, dt)`` learns from recorded tracks: a sequence of arrays (T_i, 2), one agent's
    positions sampled every ``dt`` seconds each (a predictor with nothing to learn only checks and
    keeps ``dt``). After it, ``window_`` is the number of past positions ``predict`` reads and
    ``dt_`` the sampling period. ``predict(history, horizon)`` takes the histories (M, W, 2) of M
    agents at that period, oldest first, the last row the present (W >= 1; a predictor reads the
    last ``window_`` rows, and a history shorter than that is padded at its start with its first
    position: an agent at rest before), and returns the predicted positions (M, horizon, 2) at
    steps k = 1..horizon. ``kcpmpc.prediction`` holds constant velocity, constant turn rate and
    speed, and a learned linear model, registered by name (``register_predictor``)."""

    def fit(self, tracks: Sequence[np.ndarray], dt: float) -> "Predictor": ...

    def predict(self, history: np.ndarray, horizon: int) -> np.ndarray: ...
