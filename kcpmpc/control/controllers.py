"""The controllers of the closed loop (``kcpmpc.core.protocols.Controller``) and their registry.

* ``rg``: Algorithm 1's MPC (QP, half-space constraints) steered by the reference generator
  (line 9; ``CarReference`` for a robot that cannot turn in place);
* ``soft``: the QP tracking the target directly, soft constraints only (the paper's baseline);
* ``nlp``: the reference generator with the nonlinear-constraint NLP;
* ``cbf``: the distance-based CBF-QP safety filter (``kcpmpc.control.cbf.CBFQP``) over a goal-seeking
  command; it needs no model.

``register_controller(name, factory)`` adds a user's controller: ``make_controller``, ``run_scenario``
and ``kcpmpc run SCENARIO --controller NAME`` then take its name, as do the names an installed
package declares in the entry point group ``kcpmpc.controllers`` (loaded when first asked for;
the entry point names the factory, and a factory with the attribute ``needs_model = False`` is
given no model).
IR-SIM's own behaviours register themselves from ``kcpmpc.integrations.irsim_run`` when IR-SIM is installed.

``run_scenario`` is the convenient API: the controller by name, on the scenario's simulated
system (or any plant), through the one closed loop ``kcpmpc.loop.closedloop.run``.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, List, Optional, Sequence, Tuple, Union

import numpy as np

from .cbf import CBFQP
from ..planning import CarReference, car_reference_options, ReferenceGenerator, TargetOnlyReference
from ..prediction import AgentForecaster, track_ids
from ..loop import OnlineMargin, RunResult, run
from ..safety import EPS, AdaptiveConformal
from .mpc import MPC, MPCSettings, task_settings
from ..world import SystemPlant, Scenario, KinematicBicycle, System, Unicycle
from ..core import (ControlStep, Controller, MarginController, Model, Observation, Plant, Reference, Status,
                    Registry, check_model_fits)
from ..core import names

__all__ = ["MPC_CONTROLLERS", "ENTRY_POINT_GROUP", "MPCController", "CBFController",
           "ControllerFactory", "register_controller", "unregister_controller", "controller_names",
           "controller_needs_model", "make_controller", "run_scenario"]

#: the MPC controllers of the paper (a reference generator, or none, and the MPC)
MPC_CONTROLLERS = names.MPC_CONTROLLERS   # defined in kcpmpc.core.names for the parser
ENTRY_POINT_GROUP = names.CONTROLLER_ENTRY_POINTS

#: with ``MPCSettings.deadline_ms``: the part of it a replan's search may take (the reference
#: generator's ``budget_ms``, unless given); the MPC's budget counts the reference's time
REFERENCE_SHARE = 0.4

#: ``factory(scenario, model, delta=..., settings=..., **options) -> Controller``
ControllerFactory = Callable[..., Controller]


class MPCController:
    """Algorithm 1, lines 9 and 10: the waypoint of ``reference`` (a ``Reference``) from the
    measured position, the current target and the obstacles as measured now, at the first step's
    margin (horizon-wise margins grow), then the MPC's input toward it. A reference with
    ``uses_heading`` is also given the heading. A non-finite measured state gets the MPC's safe
    fallback input, with the target as its waypoint. ``set_margin`` sets the MPC's margin
    Delta (``MPC.set_delta``).

    ``forecaster``: an ``kcpmpc.prediction.AgentForecaster`` (None: the obstacles move with their
    measured velocity, no regions). It keeps every obstacle's track from the observations and
    gives the MPC each one's predicted positions and region radii R_jk over the horizon
    (``MPC.step``'s ``predicted`` and ``radii``); the reference generator then sees every
    obstacle grown by the largest first-step radius (its margin Delta_1 + max_j R_j1: the
    inflation the MPC's first step applies, as one number for the generator's one margin)."""

    def __init__(self, mpc: MPC, reference: Reference, system: System, radius: float = 0.0,
                 forecaster: Optional[AgentForecaster] = None):
        self.mpc = mpc
        self.reference = reference
        self.radius = float(radius)
        self.forecaster = forecaster
        self._pos = list(system.position_indices)
        uses_heading = bool(getattr(type(reference), "uses_heading", False))
        self._heading = system.heading_index if uses_heading else None

    def set_margin(self, delta: Union[float, np.ndarray]) -> None:
        self.mpc.set_delta(delta)

    def reset(self) -> None:
        self.mpc.reset()
        self.reference.reset()
        if self.forecaster is not None:
            self.forecaster.reset()

    def step(self, observation: Observation) -> ControlStep:
        started = time.perf_counter()  # the MPC's deadline counts from here (the reference's time too)
        x = observation.x
        delta = self.mpc.delta.copy()
        extra = {} if self._heading is None else {"heading": float(x[self._heading])}
        predicted = radii = None
        grow = 0.0
        if self.forecaster is not None and len(observation.obstacles):
            now = np.array([o.reference_point for o in observation.obstacles], dtype=float)
            predicted, radii = self.forecaster.observe(now, track_ids(observation.obstacles))
            grow = float(radii[:, 0].max())
        t_reference = time.perf_counter()
        if all(map(math.isfinite, x.tolist())):   # np.isfinite's answer at a tenth of its cost
            # snapshots are queried at time 0 (their present)
            waypoint = self.reference(x[self._pos], observation.target, observation.obstacles, 0.0,
                                      float(delta[0]) + grow, self.radius, **extra)
        else:
            waypoint = np.asarray(observation.target, dtype=float)
        before = self.mpc.failures
        forecast = {} if predicted is None else {"predicted": predicted, "radii": radii}
        t_mpc = time.perf_counter()
        step = self.mpc.step(x, waypoint, observation.t, obstacles=observation.obstacles,
                             started=started, **forecast)
        # the whole step on the clock the deadline counts on ("step"), and where it is judged
        elapsed = 1e3 * (time.perf_counter() - started)
        timing = {"setup": step.setup_ms, "solve": step.solve_ms, "total": step.total_ms,
                  "reference": 1e3 * (t_mpc - t_reference), "mpc_start": 1e3 * (t_mpc - started),
                  "step": elapsed}
        cause = step.deadline_cause
        deadline = self.mpc.settings.deadline_ms
        if deadline is not None and cause is None and elapsed > deadline:
            # an input applied after the deadline is a miss too: its solve ended late, or what
            # followed it (the plan's read-out, the fallback, this bookkeeping)
            solved_by = timing["mpc_start"] + step.setup_ms + step.solve_ms
            cause = "solve" if step.solve_ms > 0.0 and solved_by > deadline else "finish"
        return ControlStep(u=step.u, status=step.status, plan=step.plan, waypoint=waypoint,
                           slack_active=step.slack_active, delta=delta, timing=timing,
                           failures=self.mpc.failures - before,
                           waiting=bool(getattr(self.reference, "waiting_", False)),
                           escaping=bool(getattr(self.reference, "escaping_", False)),
                           deadline_cause=cause)


class CBFController:
    """The CBF-QP filter (``kcpmpc.control.cbf.CBFQP``) as a controller: the filtered goal-seeking input
    toward the current target (its waypoint), with the previous command as the acceleration
    window's centre. A step whose QP is infeasible applies the filter's braking input and has
    status ``FALLBACK_INFEASIBLE``.

    ``speed_index``: for a car driven by acceleration (kcpmpc's ``bicycle``: input (accel,
    steer)), the state component of its speed; the filter then commands (speed, steer) as for
    IR-SIM's car and the input is the acceleration (v - speed) / dt within its bounds.
    ``aim_centre``: the filter steers its look-ahead point (``CBFQP.point``) to the target, which
    leaves the robot's position ``CBFQP.lookahead`` short of it, as far as a scenario's tolerance;
    with ``aim_centre`` the point aims that far beyond the target along the heading, so the
    position itself arrives (kcpmpc's scenarios; the IR-SIM harness aims the point as before).
    """

    needs_model = False

    def __init__(self, cbf: CBFQP, system: System, speed_index: Optional[int] = None,
                 aim_centre: bool = False):
        self.cbf = cbf
        self.system = system
        self.speed_index = speed_index
        self.aim_centre = aim_centre
        self._u_prev: Optional[np.ndarray] = None

    @classmethod
    def for_scenario(cls, scenario: Scenario, model: Optional[Model] = None,
                     delta: Union[float, np.ndarray] = 0.0, settings: Optional[MPCSettings] = None,
                     **options: Any) -> "CBFController":
        """The filter for a scenario's unicycle (a diff drive) or bicycle (a car); it uses no
        model, margin or MPC settings; ``options`` go to ``CBFQP`` (``alpha``, ``lookahead``,
        ``gain``, ``margin``)."""
        system = scenario.system
        if isinstance(system, Unicycle):
            cbf = CBFQP("diff", system.u_lower.tolist(), system.u_upper.tolist(),
                        scenario.agent_radius, system.dt, **options)
            return cls(cbf, system, aim_centre=True)
        if isinstance(system, KinematicBicycle):
            lo, hi = -system.max_reverse, system.max_speed
            accel = max(abs(float(system.u_lower[0])), abs(float(system.u_upper[0])))
            cbf = CBFQP("acker", [lo, float(system.u_lower[1])], [hi, float(system.u_upper[1])],
                        scenario.agent_radius, system.dt, acce=[accel, math.inf],
                        wheelbase=system.wheelbase, **options)
            return cls(cbf, system, speed_index=3, aim_centre=True)
        raise ValueError(f"controller cbf: no CBF-QP for the system {system.name!r} (it filters a "
                         f"unicycle, a bicycle or an IR-SIM robot)")

    def reset(self) -> None:
        self._u_prev = None

    def step(self, observation: Observation) -> ControlStep:
        x = observation.x
        before = self.cbf.infeasible
        u_prev = self._u_prev
        if self.speed_index is not None:
            steer = 0.0 if u_prev is None else float(u_prev[1])
            u_prev = np.array([float(x[self.speed_index]), steer])
        target = np.asarray(observation.target, dtype=float)
        aim = target
        if self.aim_centre and self.cbf.lookahead > 0.0:
            aim = target + self.cbf.lookahead * np.array([math.cos(x[2]), math.sin(x[2])])
        u = self.cbf(x, aim, observation.obstacles, u_prev=u_prev)
        self._u_prev = u
        if self.speed_index is not None:
            accel = (u[0] - float(x[self.speed_index])) / self.system.dt
            u = np.array([accel, u[1]])
        u = self.system.clip_input(u)
        status = Status.FALLBACK_INFEASIBLE if self.cbf.infeasible > before else Status.SOLVED
        return ControlStep(u=u, status=status, waypoint=aim)


# -- the registry ---------------------------------------------------------------------------------
def _mpc_factory(name: str) -> ControllerFactory:
    def factory(scenario: Scenario, model: Model, delta: Union[float, np.ndarray] = 0.0,
                settings: Optional[MPCSettings] = None,
                reference_options: Optional[dict] = None,
                forecaster: Optional[AgentForecaster] = None) -> MPCController:
        return _mpc_controller(name, scenario, model, delta, settings, reference_options, forecaster)
    factory.__doc__ = f"The {name!r} MPC controller of a scenario (``MPCController``)."
    return factory


def _check_controller(name: str, entry: Any) -> Tuple[ControllerFactory, bool]:
    factory, needs_model = entry
    if not callable(factory):
        raise ValueError(f"the controller {name!r} needs a callable factory, got {factory!r}")
    return factory, bool(needs_model)


#: the controllers by name: (factory, needs a model) (``kcpmpc.core.Registry``); an entry point's
#: factory says whether it needs a model by its attribute ``needs_model`` (default True)
_CONTROLLERS: Registry[Tuple[ControllerFactory, bool]] = Registry(
    "controller", {**{name: (_mpc_factory(name), True) for name in MPC_CONTROLLERS},
                   "cbf": (CBFController.for_scenario, False)},
    ENTRY_POINT_GROUP, check=_check_controller,
    adapt=lambda name, factory: (factory, getattr(factory, "needs_model", True)))


def register_controller(name: str, factory: ControllerFactory, needs_model: bool = True,
                        replace: bool = False) -> None:
    """Make ``factory(scenario, model, delta=..., settings=..., **options)`` (returning a
    ``Controller``) known as ``name`` to ``make_controller``, ``run_scenario`` and ``kcpmpc run
    --controller``. ``delta`` is the margin of the run and ``settings`` the ``MPCSettings`` or
    None (a factory may ignore both). ``needs_model=False``: the factory is given ``model=None``
    and the command line trains no model for it. A name taken by another factory needs
    ``replace=True``."""
    _CONTROLLERS.register(name, (factory, needs_model), replace)


def unregister_controller(name: str) -> None:
    """Forget a registered controller (``KeyError`` for an unknown name; a built-in one is
    restored)."""
    if name not in _CONTROLLERS:
        raise KeyError(name)
    _CONTROLLERS.unregister(name)


def _lookup(name: str) -> Tuple[ControllerFactory, bool]:
    return _CONTROLLERS.get(name)


def controller_names() -> List[str]:
    """The registered controllers (in registration order), then those installed packages
    declare in the entry point group ``kcpmpc.controllers`` (not loaded)."""
    return _CONTROLLERS.names()


def controller_needs_model(name: str) -> bool:
    """Whether the controller ``name`` needs a model (``register_controller``'s ``needs_model``)."""
    return _lookup(name)[1]


def make_controller(name: str, scenario: Scenario, model: Optional[Model] = None,
                    delta: Union[float, np.ndarray] = 0.0, settings: Optional[MPCSettings] = None,
                    **options: Any) -> Controller:
    """The controller ``name`` for ``scenario``: ``rg``, ``soft`` and ``nlp`` are
    ``MPCController`` s of the model (``reference_options`` go to the reference generator),
    ``cbf`` a ``CBFController`` (no model), any other name a registered factory's."""
    factory, needs_model = _lookup(name)
    if needs_model and model is None:
        raise ValueError(f"controller {name!r} needs a model")
    return factory(scenario, model if needs_model else None, delta=delta, settings=settings, **options)


def _mpc_controller(name: str, scenario: Scenario, model: Model, delta: Union[float, np.ndarray],
                    settings: Optional[MPCSettings], reference_options: Optional[dict],
                    forecaster: Optional[AgentForecaster] = None) -> MPCController:
    """The MPC and the reference of ``rg``, ``soft`` or ``nlp``, with the task's settings
    (``task_settings``: the system's ``mpc_defaults`` and the scenario's ``mpc`` over
    ``settings``). The reference generator of a
    system with a turning radius is ``CarReference`` (``car_reference_options``), planning round
    each moving obstacle's sweep over the MPC's horizon. ``forecaster``: the other agents'
    predictions and regions (``MPCController``); its horizon must be the MPC's."""
    check_model_fits(model, scenario.system)
    settings = dataclasses.replace(task_settings(scenario.system, scenario.mpc, settings),
                                   constraint="nonlinear" if name == "nlp" else "halfspace")
    if forecaster is not None and forecaster.horizon != settings.horizon:
        raise ValueError(f"forecaster: its horizon {forecaster.horizon} is not the MPC's "
                         f"{settings.horizon}")
    if forecaster is not None and not math.isclose(forecaster.dt, scenario.system.dt, rel_tol=1e-6):
        raise ValueError(f"forecaster: its tracks' period {forecaster.dt} s is not the control "
                         f"period {scenario.system.dt} s")
    footprint = scenario.footprint
    mpc = MPC(model, scenario.system, scenario.obstacles, scenario.workspace,
              radius=scenario.agent_radius, delta=delta, settings=settings, footprint=footprint)
    reference: Reference
    planned_radius = scenario.agent_radius
    if name == "soft":
        reference = TargetOnlyReference()
    else:
        car = car_reference_options(scenario.system)   # a robot that cannot turn in place
        if car is not None:   # it cannot sidestep: plan round the moving obstacles' sweep
            car["prediction_horizon"] = settings.horizon * scenario.system.dt
            if footprint is not None:   # Hybrid A* checks the covering discs of its poses
                car["footprint_offsets"] = tuple(footprint.offsets.tolist())
                planned_radius = footprint.disc_radius
        opts = {"workspace": scenario.workspace, **(car or {}), **(reference_options or {})}
        if settings.deadline_ms is not None:  # a replan's search gets its part of the step's budget
            opts.setdefault("budget_ms", REFERENCE_SHARE * settings.deadline_ms)
        reference = CarReference(**opts) if car is not None else ReferenceGenerator(**opts)
    return MPCController(mpc, reference, scenario.system, planned_radius, forecaster)


class _AdaptiveMargin:
    """``AdaptiveConformal`` as the closed loop's ``OnlineMargin``: L Q_t + eps (Theorem 1)."""

    def __init__(self, online: AdaptiveConformal, eps: float = EPS):
        self.online, self.eps = online, eps

    def margin(self) -> float:
        return self.online.margin(eps=self.eps)

    def update(self, score: float) -> bool:
        return self.online.update(score)


def run_scenario(scenario: Scenario, model: Optional[Model] = None, controller: str = "rg",
                 delta: Union[float, np.ndarray] = 0.0, confidence: float = 0.0, seed: int = 0,
                 max_steps: Optional[int] = None, settings: Optional[MPCSettings] = None,
                 progress: bool = False,
                 controller_objects: Union[Controller, Sequence[Any], None] = None,
                 online: Union[AdaptiveConformal, OnlineMargin, None] = None,
                 plant: Optional[Plant] = None, stall_time: Optional[float] = 10.0) -> RunResult:
    """Run Algorithm 1 (lines 6 to 12) on ``scenario`` with controller ``controller`` (a name of
    ``controller_names``) at tightening margin ``delta``, through ``kcpmpc.loop.closedloop.run``.

    The loop talks to ``plant`` (default: ``SystemPlant.from_scenario``, the scenario's system
    with its disturbance and moving obstacles), reset to the scenario's start with ``seed``.
    ``controller_objects``: a ready ``Controller`` (``make_controller``), or an (MPC, reference)
    pair, instead of building one by name. The model's one-step predictions are recorded (none
    for a controller without a model).

    The run ends when every target is reached, after ``max_steps`` (the scenario's by default), or
    after ``stall_time`` seconds without progress (``progress.ProgressMonitor``; None: never);
    the result's ``termination`` says which.

    ``online``: a fitted ``AdaptiveConformal`` (Gibbs & Candes 2021) that sets the margin at
    every step from the scores seen so far (calibration scores first, then the run's own one-step
    position errors); ``delta`` is then only the first step's. An infinite margin (alpha_t <= 0)
    stops the robot. The result's ``delta`` is the largest margin used. Any other
    ``kcpmpc.loop.OnlineMargin`` (``kcpmpc.safety.ShiftGuard``: the deployed margin watched by a
    calibration-health monitor) is used as it is.
    """
    ctrl: Controller
    if controller_objects is None:
        ctrl = make_controller(controller, scenario, model, delta, settings)
    elif isinstance(controller_objects, Controller):
        ctrl = controller_objects
    else:
        mpc, reference = controller_objects
        ctrl = MPCController(mpc, reference, scenario.system, scenario.agent_radius)
    if isinstance(ctrl, MarginController):
        ctrl.set_margin(delta)
    the_plant: Plant = SystemPlant.from_scenario(scenario) if plant is None else plant
    return run(ctrl, the_plant, scenario, seed=seed, max_steps=max_steps,
               predictor=None if model is None else model.predict,
               online=_AdaptiveMargin(online) if isinstance(online, AdaptiveConformal) else online,
               stall_time=stall_time, progress=progress, name=controller, confidence=confidence)
