"""kcpmpc and its peers on IR-SIM worlds: the learned model of a world's robot, its closed-loop
calibration on random IR-SIM worlds, IR-SIM's own behaviours as controllers, and one harness that
runs every controller on a world with IR-SIM as the judge.

Controllers: kcpmpc's ``rg``, ``soft`` and ``nlp``, the distance-based CBF-QP filter ``cbf``
(``kcpmpc.control.controllers``), and IR-SIM's own behaviours ``dash`` and ``rvo`` (``IRSimBehaviour``:
IR-SIM's functions computing the command from what the controller observes), every one run by
the one closed loop (``kcpmpc.loop.closedloop.run``) on an ``IRSimPlant``. Every run of a world starts
from the same IR-SIM world with the same seed, and every result is judged the same way: a step
collides when IR-SIM flags a collision, the exact clearance of the robot disc to an obstacle's
current shape is negative, or the disc leaves the world box.

With IR-SIM installed, ``dash`` and ``rvo`` are also registered controllers
(``kcpmpc.control.controllers.register_controller``) for kcpmpc's scenarios where their kinematics fit:
a unicycle scenario is IR-SIM's diff drive; a bicycle scenario is refused (its input is an
acceleration, IR-SIM's car takes a speed).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import math
from typing import Any, List, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike
from tqdm.auto import tqdm

from .. import __version__
from ..pipeline import (cached_model, code_fingerprint, model_key, CALIBRATION_STEPS, Calibration,
                        calibrators, common_slots, horizon_errors, screen_episodes)
from ..loop import RunResult, run
from ..control import (map_options, map_reach, MPC_CONTROLLERS, CBFController, controller_names, make_controller, register_controller,
                       CBFQP, MPCSettings)
from .irsim import IRSimPlant, IRSimWorld, random_world_spec, record_data, world_from_dict
from ..models.lifting import LIFT_NAMES, fit_model, load_model
from ..core import ControlStep, Controller, Model, Observation, check_model_fits
from ..core.archive import ModelArchive
from ..planning import ReferenceGenerator, car_reference_options
from ..world import MapPlant, Scenario, merge_slots
from ..perception import LidarPlant, MappingPerception, Perception, ScanMap

__all__ = ["PEERS", "ALL_CONTROLLERS", "IRSimBehaviour", "peer_applies", "world_controller",
           "world_model", "model_from_file", "calibrate_world", "calibration_worlds", "run_world",
           "result_dict", "scan_map_for", "scan_map_options", "SCAN_MAP_RESOLUTION"]

PEERS = ("cbf", "dash", "rvo")
ALL_CONTROLLERS = MPC_CONTROLLERS + PEERS
_BEHAVIOURS = {"dash": ("diff", "omni", "acker"), "rvo": ("diff", "omni")}  # IR-SIM's registry
#: the reference generator's look-ahead in seconds of the robot's top speed: its default 0.8 m
#: is for 1 m/s, an omni robot goes sqrt(2) m/s diagonally (one quick model on omni_moving:
#: 12.7 s to the goal with 0.8 m, 8.2 s with 1.4 m; diff_static: 9.6 s with 0.8 m, 10.0 s with 1 m)
LOOKAHEAD_S = 0.8
#: the reference's evasion of a mover whose straight course covers the robot or its waypoint
#: within this many seconds (``ReferenceGenerator.evade_within``) for a robot that can turn in
#: place: IR-SIM's dashers keep their course whatever the robot does, and the harness runs
#: without a deadline (see ``run_world``)
EVADE_S = 1.0
#: the cell side [m] of the map ``--obstacles lidar`` builds on a world with an ``obstacle_map``
#: (``scan_map_for``; coarser on a box of more than ``kcpmpc.perception.MAX_SCAN_MAP_CELLS`` cells)
SCAN_MAP_RESOLUTION = 0.1
#: IR-SIM's ``radius_extend``: the disc of an object in its RVO is its radius plus this [m]
RVO_EXTEND = 0.1


def peer_applies(world: IRSimWorld, controller: str) -> bool:
    """Whether a controller can drive the world's robot (IR-SIM has no ``rvo`` for a car)."""
    return world.kinematics in _BEHAVIOURS.get(controller, (world.kinematics,))


class IRSimBehaviour:
    """IR-SIM's behaviour ``dash`` (straight to the goal) or ``rvo`` (reciprocal velocity
    obstacles, van den Berg et al. 2008) as a controller: IR-SIM's own functions
    (``irsim.lib.behavior.behavior_methods``: ``DiffDash``, ``OmniDash``, ``AckerDash``,
    ``DiffRVO``, ``OmniRVO``) with IR-SIM's default parameters, given the measured state, the
    current target and the obstacles as measured now (their bounding discs widened by
    ``RVO_EXTEND``, with their measured velocities), and the command clipped to the velocity
    limits and, with ``acce``, to IR-SIM's acceleration window about the previous command.
    ``kinematics`` is IR-SIM's (``diff``, ``omni``, ``acker``); the input is IR-SIM's velocity
    command."""

    needs_model = False

    def __init__(self, behaviour: str, kinematics: str, u_lower: ArrayLike, u_upper: ArrayLike,
                 radius: float, dt: float, goal_threshold: float, acce: Optional[ArrayLike] = None,
                 angle_tolerance: float = 0.1):
        if kinematics not in _BEHAVIOURS.get(behaviour, ()):
            raise ValueError(f"controller {behaviour}: IR-SIM has no {behaviour!r} behaviour for a "
                             f"{kinematics} robot")
        self.behaviour, self.kinematics = behaviour, kinematics
        self.u_lower, self.u_upper = np.asarray(u_lower, float), np.asarray(u_upper, float)
        self.radius, self.dt, self.goal_threshold = float(radius), float(dt), float(goal_threshold)
        self.acce = None if acce is None or not np.all(np.isfinite(acce)) else np.asarray(acce, float)
        self.angle_tolerance = float(angle_tolerance)
        self._v = np.zeros(2)

    @classmethod
    def for_world(cls, behaviour: str, world: IRSimWorld) -> "IRSimBehaviour":
        return cls(behaviour, world.kinematics, world.system.u_lower, world.system.u_upper,
                   world.radius, world.dt, world.tolerance, acce=world.acce)

    @classmethod
    def for_scenario(cls, behaviour: str, scenario: Scenario) -> "IRSimBehaviour":
        """The behaviour on a kcpmpc scenario: a unicycle is IR-SIM's diff drive (input
        (v, omega)); any other system is refused."""
        system = scenario.system
        if system.name != "unicycle":
            raise ValueError(f"controller {behaviour}: IR-SIM's behaviours drive a unicycle "
                             f"(IR-SIM's diff drive), not the system {system.name!r}")
        return cls(behaviour, "diff", system.u_lower, system.u_upper, scenario.agent_radius,
                   system.dt, scenario.tolerance)

    def reset(self) -> None:
        self._v = np.zeros(2)

    def _rvo(self, x: np.ndarray, goal: np.ndarray, obstacles: Sequence) -> np.ndarray:
        from irsim.lib.behavior.behavior_methods import DiffRVO, OmniRVO
        from irsim.util.util import vel_world2omni

        th = float(x[2])
        c, s = math.cos(th), math.sin(th)
        if self.kinematics == "diff":
            vxy = self._v[0] * np.array([c, s])
            speed = (float(self.u_upper[0]),) * 2
        else:
            vxy = np.array([[c, -s], [s, c]]) @ self._v
            speed = (float(self.u_upper[0]), float(self.u_upper[1]))
        d = goal - x[:2]
        bearing = math.atan2(d[1], d[0])
        far = float(np.linalg.norm(d)) > self.goal_threshold
        desired = (speed[0] * math.cos(bearing), speed[1] * math.sin(bearing)) if far else (0.0, 0.0)
        state = [x[0], x[1], vxy[0], vxy[1], self.radius + RVO_EXTEND, *desired, th]
        neighbours = []
        for ob in obstacles:
            centre, r = ob.bounding   # the kind's disc that contains it, as measured now
            v = np.asarray(ob.velocity_at(0.0), dtype=float)
            neighbours.append([centre[0], centre[1], v[0], v[1], r + RVO_EXTEND])
        if self.kinematics == "diff":
            return DiffRVO(state, neighbours)
        return vel_world2omni(th, OmniRVO(state, neighbours))

    def step(self, observation: Observation) -> ControlStep:
        from irsim.lib.behavior.behavior_methods import AckerDash, DiffDash, OmniDash

        x = np.asarray(observation.x, dtype=float)
        goal = np.asarray(observation.target, dtype=float)
        state, g = x[:3].reshape(3, 1), goal.reshape(2, 1)
        top = np.abs(self.u_upper).reshape(2, 1)
        if self.behaviour == "rvo":
            vel = self._rvo(x, goal, observation.obstacles)
        elif self.kinematics == "diff":
            angular = math.inf if self.acce is None else float(self.acce[1])
            vel = DiffDash(state, g, top, self.goal_threshold, self.angle_tolerance, angular, self.dt)
        elif self.kinematics == "omni":
            vel = OmniDash(state, g, top, self.goal_threshold)
        else:
            vel = AckerDash(state, g, top, self.goal_threshold, self.angle_tolerance)
        lo, hi = self.u_lower, self.u_upper
        if self.acce is not None:
            lo, hi = np.maximum(lo, self._v - self.acce * self.dt), np.minimum(hi, self._v + self.acce * self.dt)
        u = np.clip(np.asarray(vel, dtype=float).ravel(), lo, np.maximum(hi, lo))
        self._v = u
        return ControlStep(u=u, waypoint=goal)


def _behaviour_factory(behaviour: str):
    def factory(scenario: Scenario, model: Optional[Model] = None, **options: Any) -> IRSimBehaviour:
        return IRSimBehaviour.for_scenario(behaviour, scenario)
    factory.__doc__ = f"IR-SIM's {behaviour!r} behaviour on a kcpmpc scenario (``IRSimBehaviour``)."
    return factory


if importlib.util.find_spec("irsim") is not None:  # IR-SIM's behaviours, where it is installed
    for _name in ("dash", "rvo"):
        register_controller(_name, _behaviour_factory(_name), needs_model=False)


def world_controller(world: IRSimWorld, controller: str, model: Optional[Model] = None,
                     delta=0.0, settings: Optional[MPCSettings] = None, forecaster=None,
                     reference_options: Optional[dict] = None) -> Controller:
    """The controller ``controller`` for the world's robot: the CBF-QP with the robot's limits,
    acceleration window and wheelbase, IR-SIM's behaviour, kcpmpc's MPC controllers with a
    reference looking ``LOOKAHEAD_S`` seconds of the top speed ahead and, for a robot that can
    turn in place, evading movers ``EVADE_S`` seconds off (see ``run_world``), or a
    registered controller of the world's scenario. kcpmpc's MPC controllers plan in the world's
    box shrunk by the robot's braking distance (``IRSimWorld.braking_workspace``). ``forecaster`` (an MPC controller's): the
    other agents' predictions and regions (``kcpmpc.prediction.AgentForecaster``);
    ``reference_options`` more options of the MPC's reference (a map's: ``map_options``)."""
    if not peer_applies(world, controller):
        raise ValueError(f"IR-SIM has no {controller!r} behaviour for a {world.kinematics} robot")
    if controller == "cbf":
        wheelbase = world.wheelbase if world.kinematics == "acker" else 1.0
        acce = world.acce if np.all(np.isfinite(world.acce)) else None
        return CBFController(CBFQP(world.kinematics, world.system.u_lower.tolist(),
                                   world.system.u_upper.tolist(), world.radius, world.dt,
                                   acce=None if acce is None else acce.tolist(), wheelbase=wheelbase),
                             world.system)
    if controller in ("dash", "rvo"):
        return IRSimBehaviour.for_world(controller, world)
    options = {}
    if controller in MPC_CONTROLLERS:
        horizon = (settings or MPCSettings()).horizon * world.dt
        # the evasion holds or steps sideways: not for a robot that cannot turn in place (a car)
        evade = None if car_reference_options(world.system) is not None else EVADE_S
        options["reference_options"] = {"lookahead": LOOKAHEAD_S * world.max_speed,
                                        "prediction_horizon": horizon, "evade_within": evade,
                                        **(reference_options or {})}
        if forecaster is not None:
            options["forecaster"] = forecaster
        scenario = dataclasses.replace(world.scenario, workspace=world.braking_workspace())
        return make_controller(controller, scenario, model, delta, settings, **options)
    return make_controller(controller, world.scenario, model, delta, settings, **options)


# -- the model of a world's robot ----------------------------------------------------------------------
def calibration_worlds(world: IRSimWorld, n: int, seed: int) -> List[IRSimWorld]:
    """Random IR-SIM worlds like the task: its robot block, world box and step time, random
    start, goal and obstacles (``random_world_spec``); never the task itself."""
    rng = np.random.default_rng(seed)
    box = {k: v for k, v in (world.spec.get("world") or {}).items()
           if k in ("height", "width", "step_time", "offset", "collision_mode")}
    return [world_from_dict(random_world_spec(rng, world.robot_spec, box, radius=world.radius),
                            f"{world.name}-calibration-{seed}-{i}") for i in range(n)]


def calibrate_world(model, world: IRSimWorld, n_worlds: int = 30, seed: int = 1000,
                    controller: str = "rg", delta: float = 0.05, max_steps: int = CALIBRATION_STEPS,
                    horizon: int = 10, progress: bool = True) -> Calibration:
    """Algorithm 1, lines 3 to 5, on IR-SIM: the learned model under the deployment controller
    on ``n_worlds`` random worlds like the task; the one-step and i-step-ahead position errors of
    the recorded closed loops calibrate the margin (as ``kcpmpc.pipeline.calibration.calibrate``)."""
    x_true, x_pred, multi = [], [], []
    worlds = calibration_worlds(world, n_worlds, seed)
    settings = MPCSettings(min_slots=common_slots([w.scenario for w in worlds]))  # one problem
    for i, w in enumerate(tqdm(worlds, disable=None if progress else True, desc="calibration runs (IR-SIM)")):
        res = run_world(w, controller, model, delta=delta, seed=seed + i, max_steps=max_steps,
                        settings=settings)
        x_true.append(res.trajectory[1:])
        x_pred.append(res.predictions)
        multi.append(horizon_errors(model, res.trajectory, res.inputs, horizon, (0, 1)))
    x_true, x_pred, screened, diverged = screen_episodes(x_true, x_pred, multi)  # as ``calibrate``
    cal = Calibration(*calibrators(x_true, x_pred, screened, [0, 1], horizon))
    cal.runs["diverged"] = [d.to_dict() for d in diverged]
    return cal


def world_model(world: IRSimWorld, lift: str = "bilinear", dim: Optional[int] = None, seed: int = 0,
                n_episodes: int = 100, steps: int = 50, n_calibration: int = 30,
                cache: bool = True, progress: bool = True):
    """The default model of a world's robot, learned from data recorded in IR-SIM
    (``record_data``) and calibrated in closed loop on random IR-SIM worlds like the task.

    Cached like ``kcpmpc.pipeline.calibration.default_model`` (``kcpmpc.pipeline.cache``), under a key of the
    robot block as written, the step time, the world box, the IR-SIM version, the lift and sizes,
    the controller's settings and the code's fingerprint. Returns (model, calibration)."""
    dim = world.system.lift_dim if dim is None else dim
    task = {"version": __version__, "world": world.robot_key(), "n_calibration": n_calibration,
            "controller": repr(MPCSettings()) + repr(ReferenceGenerator()), "code": code_fingerprint()}
    key = model_key(task, lift, dim, seed, n_episodes, steps)

    def build():
        data = record_data(world, n_episodes, steps, seed=seed)
        options = {name: {"progress": progress} if name.startswith("mlp") else {} for name in LIFT_NAMES}
        model, report = fit_model(lift, world.system, data, dim, seed=seed, options=options)
        calibration = calibrate_world(model, world, n_calibration, seed=seed + 1000, progress=progress)
        return model, calibration, {"system": world.system.describe(),
                                    "n_train": data.n_samples, "selection": report}

    return cached_model(f"{world.system.name}-{lift}", key, build, Calibration.from_dict, cache)


def model_from_file(path, world: IRSimWorld, archive: Optional[ModelArchive] = None,
                    n_calibration: int = 30):
    """(model, calibration) from a model file for this world's robot: the file's calibration,
    or one made now on ``n_calibration`` random IR-SIM worlds like the task. ``archive``: the
    file's ``kcpmpc.core.archive.read_model_archive``, if already read."""
    model, extra = load_model(path, archive)
    check_model_fits(model, world.system, str(path))
    if "calibration" in extra:
        try:
            return model, Calibration.from_dict(extra["calibration"])
        except ValueError as exc:
            raise ValueError(f"--model {path}: {exc}") from None
    return model, calibrate_world(model, world, n_calibration)


# -- one run, any controller, judged by IR-SIM -------------------------------------------------------
def _judged(res: RunResult, plant: IRSimPlant, world: Optional[IRSimWorld] = None) -> RunResult:
    """The run with IR-SIM's judgement: exact clearances, box clearances, collision flags; with
    the ``world``'s map, the clearance also to its blocked cells (``OccupancyMap.signed_distance``
    of the robot disc)."""
    judged = np.array(plant.judged[:res.steps + 1], dtype=float).reshape(-1, 3)
    clear, wall, flag = judged[:, 0], judged[:, 1], judged[:, 2] > 0
    if world is not None and world.occupancy is not None:
        clear = np.minimum(clear, world.occupancy.robot_clearance(res.trajectory[:len(clear)], world.radius,
                                                                  world.footprint))
    collisions = (clear[1:] < 0) | (wall[1:] < 0) | flag[1:]
    return dataclasses.replace(res, clearance=clear, workspace_clearance=wall,
                               collision_steps=int(collisions.sum()),
                               min_clearance=float(clear.min()))


def run_world(world: IRSimWorld, controller: str = "rg", model=None, delta=0.0,
              confidence: float = 0.0, seed: int = 0, max_steps: Optional[int] = None,
              settings: Optional[MPCSettings] = None, progress: bool = False,
              return_plant: bool = False, forecaster=None, obstacles: str = "truth",
              perception: Optional[Perception] = None):
    """Run one controller on one IR-SIM world (``ALL_CONTROLLERS``) from IR-SIM seed ``seed``;
    the result is judged by IR-SIM (see the module docstring). kcpmpc's controllers need the
    ``model`` and the margin ``delta``; their reference looks ``LOOKAHEAD_S`` seconds of the
    robot's top speed ahead and plans around each moving obstacle's sweep over the MPC's horizon
    (``ReferenceGenerator.prediction_horizon``: IR-SIM's obstacles dash along their own straight
    paths and ignore the robot, and a car, which cannot sidestep, must choose its way around
    before it gets there. Measured with the MPC's 1 s: the shipped acker world and three random
    acker worlds 4 of 4 clean with the sweep, 2 of 4 without; ``omni_moving`` 10.8 s instead of
    15.7 s (without it the robot waited beside a dasher); four random omni and three diff worlds
    unchanged within 1.6 s). That sweep covers only the horizon, and every plan of the MPC ends at
    rest there: a route round it can lead in front of a dasher, and a robot that has slowed inside
    a dasher's course (turning toward a waypoint behind it) is left standing at the sweep's edge,
    each plan ending Delta from where the dasher will be, until it is hit. So the reference of a
    robot that can turn in place (not a car: ``CarReference``) also evades a mover whose straight
    course covers the robot or its waypoint within ``EVADE_S`` seconds
    (``ReferenceGenerator.evade_within``: it holds outside the course, or leads out of it
    sideways, which a car cannot follow: its Hybrid A* manoeuvre is broken off); a caller's
    ``evade_within`` in ``reference_options`` overrides it. With ``return_plant`` returns (result, plant). ``forecaster``: the
    other agents' predictions and regions for an MPC controller (``world_controller``).

    ``obstacles="lidar"``: the controller is given only what the robot's lidar2d perceives
    (``kcpmpc.perception.LidarPlant`` on the IR-SIM plant, built without obstacles and with slots
    for the perceived kinds); IR-SIM still judges with its ground truth; the plant returned is
    then the ``LidarPlant`` (its ``plant`` the IR-SIM one, its ``record()`` the perception's);
    ``perception`` the perception layer to run (default ``Perception()``; on a world with an
    ``obstacle_map``, a ``MappingPerception`` that also builds a map from the scans,
    ``scan_map_for``, which the reference plans on, ``scan_map_options``)."""
    if controller not in ALL_CONTROLLERS and controller not in controller_names():
        raise ValueError(f"unknown controller {controller!r}; known: {', '.join(ALL_CONTROLLERS)}")
    if obstacles not in ("truth", "lidar"):
        raise ValueError(f"obstacles: must be 'truth' or 'lidar', got {obstacles!r}")
    plant = IRSimPlant(world)
    loop_plant: Any = plant
    judge = world
    reference = None
    if obstacles == "lidar":
        world.check_lidar()
        settings = settings or MPCSettings()
        if perception is None:   # a world of static structure: remember what the lidar has seen
            perception = (Perception() if world.occupancy is None else
                          MappingPerception(scan_map_for(world), radius=map_reach(world.scenario, settings)))
        settings = dataclasses.replace(settings, min_slots=merge_slots(settings.min_slots, perception.slots))
        loop_plant = LidarPlant(plant, world.system, None, perception)
        world = dataclasses.replace(world, obstacles=[], occupancy=None)
        if isinstance(perception, MappingPerception):
            reference = scan_map_options(perception.map)
    if world.occupancy is not None:   # its convex pieces near the robot each step, planned on whole
        settings, reference, radius = map_options(world.scenario, settings)
        loop_plant = MapPlant(plant, world.system, world.occupancy, radius)
    ctrl = world_controller(world, controller, model, delta, settings, forecaster, reference)
    res = run(ctrl, loop_plant, world.scenario, seed=seed,
              max_steps=world.max_steps if max_steps is None else int(max_steps),
              predictor=None if model is None else model.predict, progress=progress,
              name=controller, confidence=confidence)
    res = _judged(res, plant, judge)
    return (res, loop_plant) if return_plant else res


def scan_map_for(world: IRSimWorld, resolution: float = SCAN_MAP_RESOLUTION) -> ScanMap:
    """The map ``--obstacles lidar`` builds on a world with an ``obstacle_map``: a ``ScanMap``
    of the world's box at ``resolution`` (coarser on a large box, ``ScanMap.for_box``). Only
    the box is taken from the world: the map starts unknown and holds what the scans show."""
    ws = world.scenario.workspace
    if ws is None:
        raise ValueError(f"{world.path}: a map built from scans needs the world's box")
    return ScanMap.for_box(ws.lower, ws.upper, resolution)


def scan_map_options(scan_map: ScanMap) -> dict:
    """The reference generator's options planning on a map built from scans: the map (its
    unknown cells free, ``kcpmpc.perception.mapping``), its box, its cell as the grid's
    resolution and half its cell as the grid's margin.

    Half a cell, not the whole cell of a given map (``kcpmpc.control.map_options``): a route
    through unknown cells cannot tell that the margin closes the passages out of the robot's
    region until the scans have shown every cell round it, so the planner's fallback for a
    target out of reach of the free region (planning without the margin after an escape,
    ``ReferenceGenerator``) comes only after the whole region has been explored. With half a
    cell the grid's free cells still keep ``Delta + radius`` plus half a cell from the occupied
    cells (the map's distance is a lower bound), and the shortcut segments between them can come
    up to about half a cell closer (``kcpmpc.planning.replans``: a whole cell keeps them exact);
    the MPC's constraints on the map's pieces keep the clearance itself."""
    return {"static_map": scan_map, "workspace": (scan_map.lower, scan_map.lower + scan_map.resolution *
                                                  np.array(scan_map.shape)),
            "resolution": scan_map.resolution, "margin": 0.5 * scan_map.resolution}


def result_dict(res: RunResult, world: IRSimWorld) -> dict:
    """The result file: the scenario format's result with the world's name, its file and the
    IR-SIM version that judged it."""
    return {**res.to_dict(), "world": world.name, "world_file": str(world.path),
            "irsim_version": world.irsim_version}
