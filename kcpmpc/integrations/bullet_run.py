"""kcpmpc on PyBullet's robots: any scenario with its robot replaced by a PyBullet robot, the
robot's model learned from data recorded on PyBullet, calibrated in closed loop on PyBullet,
and the run judged by PyBullet (``kcpmpc run SCENARIO --plant pybullet:husky``).

``bullet_scenario`` keeps the scenario's start position and heading (the robot at rest), its
targets, tolerance, step limit, workspace and obstacles, and gives it the robot's system and its
bounding disc about the base link as the radius (at least the scenario's own), a car also its
body's footprint (``robot_footprint``: the MPC and the reference keep its covering discs clear,
the judge its rectangle inside the workspace). The model
(``bullet_model``) is fitted to random excitation on the empty plane (``record_bullet_data``, a
share of its commands at the input bounds, where an MPC drives) and
calibrated on random training scenarios like the task (``kcpmpc.pipeline.calibration.calibrate``
with the PyBullet plant of each), at the deployed margin when a confidence is given. A run's
clearances, box clearances and collisions are PyBullet's (``BulletPlant.judged``).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Optional, Tuple, Union

import numpy as np

from .. import __version__
from ..control import MPCSettings, run_scenario
from ..loop import RunResult
from ..models.data import Trajectories
from ..models.lifting import LIFT_NAMES, fit_model, lifted_input
from ..pipeline import (CALIBRATION_TOLERANCE, Calibration, cached_model, calibrate, calibrate_deployed,
                        calibration_task, model_key)
from ..perception import LidarPlant, Perception
from ..world import Footprint, Lidar, Scenario, merge_slots, parse_scenario
from .bullet import (AT_BOUNDS, EXCITATION_HOLD, BulletPlant, BulletSystem, bullet_system, record_bullet_data, registered_systems,
                     require_pybullet)

__all__ = ["robot_radius", "robot_footprint", "bullet_scenario", "bullet_model", "run_bullet", "lidar_plant", "bullet_result_dict",
           "CALIBRATION_RUNS"]

#: closed-loop calibration runs of a PyBullet robot's model by default (each physics step is
#: costly: a run of 300 control steps is 7200 physics steps)
CALIBRATION_RUNS = 20


@functools.lru_cache(maxsize=None)
def _geometry(robot: str, scale: float) -> Tuple[float, Footprint]:
    plant = BulletPlant(bullet_system(robot, scale=scale))
    try:
        return plant.radius, plant.body_footprint
    finally:
        plant.close()


def robot_radius(system: BulletSystem) -> float:
    """The radius of the robot's bounding disc about its base link (its links' footprint)."""
    return _geometry(system.robot, float(system.scale))[0]


def robot_footprint(system: BulletSystem) -> Optional[Footprint]:
    """A steered robot's body rectangle (``BulletPlant.body_footprint``), None for one that turns
    in place. A car's base is its rear axle: its bounding disc about it (``robot_radius``) is
    about twice its body's half length, so a disc-robot MPC and reference would keep the car a
    body length from every wall and obstacle and find no room to turn where the body has it
    (the tightened gap between an obstacle and the workspace's wall a strip of a few cells). The
    Husky's base is its centre, its disc its half diagonal: it stays a disc."""
    return _geometry(system.robot, float(system.scale))[1] if system.spec.steering else None


def bullet_scenario(scenario: Scenario, robot: str, scale: Optional[float] = None) -> Scenario:
    """The scenario with its robot replaced by the PyBullet robot ``robot`` (see the module), a
    car with its body's footprint (``robot_footprint``); a start the robot's disc overlaps is
    refused as the scenario format refuses it."""
    system = bullet_system(robot, dt=scenario.dt, scale=scale)
    heading_index = scenario.system.heading_index
    start = np.zeros(system.n_x)
    start[:2] = scenario.start_position
    start[2] = 0.0 if heading_index is None else float(scenario.start[heading_index])
    data = {**scenario.to_dict(), "name": f"{scenario.name}@pybullet:{robot}",
            "system": {"name": system.name, "dt": system.dt, "scale": system.scale},
            "start": start.tolist(),
            "agent_radius": max(float(scenario.agent_radius), robot_radius(system))}
    data.pop("input_bounds", None)
    data.pop("disturbance", None)
    with registered_systems():
        parsed = parse_scenario(data, scenario.source)
    return dataclasses.replace(parsed, footprint=robot_footprint(system))


def _plant(scenario: Scenario) -> BulletPlant:
    return BulletPlant.from_scenario(scenario)


def bullet_model(like: Scenario, lift: str = "bilinear", dim: Optional[int] = None, seed: int = 0,
                 n_episodes: int = 60, steps: int = 50, n_calibration: int = CALIBRATION_RUNS,
                 confidence: Optional[float] = None, cache: bool = True, progress: bool = True,
                 tolerance: Optional[float] = CALIBRATION_TOLERANCE, recording: Optional[Trajectories] = None):
    """(model, calibration) of the PyBullet robot of ``like`` (a ``bullet_scenario``): fitted to
    ``n_episodes`` random episodes on PyBullet (``record_bullet_data``), calibrated in closed loop on
    up to ``n_calibration`` random training scenarios on PyBullet, and with ``confidence`` at the
    deployed margin (``calibrate_deployed``). With ``confidence`` and ``tolerance`` [m] the
    calibration stops early once a batch of runs moved the quantile at that confidence by at most
    the tolerance (``calibrate``'s stopping rule; the deployed passes then run the same, fewer,
    tasks); ``tolerance`` None runs all ``n_calibration``. The calibration's MPCs are not compiled
    (``calibrate``'s ``compile``): a physics step costs milliseconds, the compiled QP data saves
    a fraction of one, and a fresh problem's compilation costs seconds of the C compiler. Cached like ``default_model`` under the
    calibration's task, the PyBullet API version, the robot's lifted input (``lifted_input``: one
    registered at run time changes it), the recording's share of commands at the input bounds
    and the commands' hold (``AT_BOUNDS``, ``EXCITATION_HOLD``), the lift, the sizes and the stopping rule.
    ``recording``: the training recording when the caller has made it already, which must be
    ``record_bullet_data(system, n_episodes, steps, seed=seed)``'s (the key names those; its number
    of episodes is checked); recorded here otherwise, when the model is not cached."""
    p, _ = require_pybullet()
    system = like.system
    if not isinstance(system, BulletSystem):
        raise ValueError(f"scenario {like.name!r}: its system {system.name!r} is not a PyBullet robot")
    if recording is not None and recording.n_episodes != n_episodes:
        raise ValueError(f"recording: {recording.n_episodes} episodes, the model's key names n_episodes={n_episodes}")
    dim = system.lift_dim if dim is None else dim
    task = {**calibration_task(like, n_calibration, seed + 1000), "pybullet": p.getAPIVersion(),
            "version": __version__, "inputs": repr(lifted_input(system)), "excitation": [AT_BOUNDS, *EXCITATION_HOLD]}
    early = None if confidence is None or tolerance is None else [confidence, tolerance]
    key = model_key(task, lift, dim, seed, n_episodes, steps, early_stop=early)

    def build():
        data = recording if recording is not None else record_bullet_data(system, n_episodes, steps, seed=seed,
                                                                            progress=progress)
        options = {name: {"progress": progress} if name.startswith("mlp") else {} for name in LIFT_NAMES}
        model, report = fit_model(lift, system, data, dim, seed=seed, options=options)
        calibration = calibrate(model, like, n_scenarios=n_calibration, seed=seed + 1000,
                                progress=progress, plant_factory=_plant, jobs=1,
                                confidence=confidence, tolerance=tolerance, compile=False)
        return model, calibration, {"system": system.describe(), "n_train": data.n_samples,
                                    "selection": report}

    def deploy(model, calibration) -> bool:
        if confidence is None or calibration.at(confidence) is not None:
            return False
        calibrate_deployed(model, like, calibration, confidence, progress=progress, plant_factory=_plant,
                           compile=False)
        return True

    with registered_systems():  # the calibration draws random scenarios of the robot
        return cached_model(f"{system.name}-{lift}", key, build, Calibration.from_dict, cache, update=deploy)


def lidar_plant(scenario: Scenario, perception: Optional[Perception] = None) -> LidarPlant:
    """The PyBullet plant of a ``bullet_scenario`` seen through its own lidar: ``LidarPlant``
    round ``BulletPlant.scan`` (``rayTestBatch``), with the scenario's ``"lidar"`` block's beams,
    range and noise (``Lidar()``'s defaults without one; the scan covers 360 degrees)."""
    lidar = scenario.lidar or Lidar()
    plant = BulletPlant.from_scenario(scenario, n_beams=lidar.beams, range_max=lidar.range_max,
                                      noise_std=lidar.noise_std)
    return LidarPlant(plant, scenario.system, None, perception or Perception())


def run_bullet(scenario: Scenario, model=None, controller: str = "rg", delta=0.0,
               confidence: float = 0.0, seed: int = 0, max_steps: Optional[int] = None,
               settings: Optional[MPCSettings] = None, progress: bool = False,
               obstacles: str = "truth", perception: Optional[Perception] = None
               ) -> Tuple[RunResult, Union[BulletPlant, LidarPlant]]:
    """Run one controller on a ``bullet_scenario`` on PyBullet; the result's clearances, box
    clearances and collision steps are PyBullet's (a step collides when the robot touched an
    obstacle within it, or its disc left the workspace). ``obstacles`` "lidar": the controller
    is built without the scenario's obstacles and sees only what the plant's lidar perceives
    (``lidar_plant``; MPC slots for the perceived kinds, as ``kcpmpc.control.run_perceived``),
    while PyBullet still judges against the true bodies. Returns (result, plant): the
    ``BulletPlant``, or with a lidar the ``LidarPlant`` round it (``.plant``; ``.record()`` the
    result file's perception fields). The MPC is not compiled unless ``settings.compile`` says
    so (its default None means False here, as in the calibration)."""
    if obstacles not in ("truth", "lidar"):
        raise ValueError(f"obstacles: must be 'truth' or 'lidar', got {obstacles!r}")
    plant: Union[BulletPlant, LidarPlant]
    settings = settings or MPCSettings()
    if settings.compile is None:   # as the calibration's runs (see bullet_model): not compiled
        settings = dataclasses.replace(settings, compile=False)
    if obstacles == "lidar":
        plant = lidar_plant(scenario, perception)
        settings = dataclasses.replace(settings, min_slots=merge_slots(settings.min_slots,
                                                                       plant.perception.shapes.slots))
        scenario = dataclasses.replace(scenario, obstacles=[])
    else:
        plant = _plant(scenario)
    res = run_scenario(scenario, model, controller, delta=delta, confidence=confidence, seed=seed,
                       max_steps=max_steps, settings=settings, progress=progress, plant=plant)
    bullet = plant.plant if isinstance(plant, LidarPlant) else plant
    assert isinstance(bullet, BulletPlant)
    judged = np.array(bullet.judged[:res.steps + 1], dtype=float).reshape(-1, 3)
    clear, box, contact = judged[:, 0], judged[:, 1], judged[:, 2] > 0
    collisions = (clear[1:] < 0) | (box[1:] < 0) | contact[1:]
    res = dataclasses.replace(res, clearance=clear, workspace_clearance=box,
                              collision_steps=int(collisions.sum()), min_clearance=float(clear.min()))
    return res, plant


def bullet_result_dict(res: RunResult, scenario: Scenario) -> dict:
    """The result file: the scenario format's result with the plant that judged it."""
    p, _ = require_pybullet()
    system = scenario.system
    if not isinstance(system, BulletSystem):
        raise ValueError(f"scenario {scenario.name!r}: its system {system.name!r} is not a PyBullet robot")
    return {**res.to_dict(), "plant": f"pybullet:{system.robot}", "pybullet_api": p.getAPIVersion(),
            "robot_scale": float(system.scale), "agent_radius": float(scenario.agent_radius),
            "scenario_file": scenario.source}
