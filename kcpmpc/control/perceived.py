"""A scenario run from what a lidar perceives (``kcpmpc run SCENARIO --obstacles lidar``).

``run_perceived`` is ``run_scenario`` on ``kcpmpc.perception.LidarPlant`` round the scenario's
own plant, with the scenario's ``"lidar"`` block (``Lidar()``'s defaults without one): the
controller is built without obstacles and with MPC slots for the perceived kinds
(``ShapeSettings.slots``: every step the nearest perceived polygons and walls fill them), so it
sees nothing but the tracks; the run's clearance and collision steps are then judged on the
scenario's true obstacles at each step's time (their motion model), not on what was perceived.
A scenario's map is seen by the lidar (its blocked cells' outline, ``OccupancyMap.boundary``)
and judged by its exact cell distances (``OccupancyMap.signed_distance``); as with IR-SIM's
``--obstacles lidar``, neither the MPC nor the reference generator is given the map.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional, Tuple

import numpy as np

from ..loop import RunResult
from ..perception import LidarPlant, Perception
from ..world import Lidar, Scenario, SystemPlant, merge_slots
from .controllers import run_scenario
from .mpc import MPCSettings

__all__ = ["run_perceived"]


def run_perceived(scenario: Scenario, model: Any = None, controller: str = "rg",
                  settings: Optional[MPCSettings] = None, perception: Optional[Perception] = None,
                  **options: Any) -> Tuple[RunResult, dict]:
    """The run (see the module) and the result file's perception fields (``LidarPlant.record``);
    ``options`` go to ``run_scenario`` (delta, confidence, seed, max_steps, online, ...)."""
    perception = perception or Perception()
    settings = settings or MPCSettings()
    settings = dataclasses.replace(settings, min_slots=merge_slots(settings.min_slots, perception.shapes.slots))
    lidar = scenario.lidar or Lidar()
    occupancy = scenario.occupancy
    plant = LidarPlant(SystemPlant.from_scenario(scenario), scenario.system, lidar, perception, occupancy)
    res = run_scenario(dataclasses.replace(scenario, obstacles=[], occupancy=None), model, controller,
                       settings=settings, plant=plant, **options)
    k = np.arange(len(res.trajectory))
    P = scenario.system.position(res.trajectory)
    truth = np.asarray(scenario.obstacle_set.min_signed_distance(P, t=scenario.dt * k, radius=scenario.agent_radius))
    if occupancy is not None:
        truth = np.minimum(truth, occupancy.signed_distance(P) - scenario.agent_radius)
    collisions = (truth[1:] < 0) | (res.workspace_clearance[1:] < 0)
    res = dataclasses.replace(res, clearance=truth, min_clearance=float(truth.min()),
                              collision_steps=int(collisions.sum()))
    return res, plant.record()
