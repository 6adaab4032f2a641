"""A scenario run on its occupancy map (``kcpmpc run SCENARIO`` with a ``"map"`` block).

``run_mapped`` is ``run_scenario`` on ``kcpmpc.world.MapPlant`` round the scenario's own plant:
each step the plant adds the map's convex pieces near the robot (``OccupancyMap.pieces_near``
within ``radius``, by default the MPC's reach over its horizon at the largest input speed plus
1 m) to the obstacles it measures, and the MPC, built without obstacles and with polygon slots
for the pieces (``map_slots``), keeps the nearest of the varying list to its predicted plan. The
reference generator plans on the whole map (``ReferenceGenerator.static_map``: the cells within
Delta + radius + margin of a blocked cell are blocked), on a grid of the map's resolution over
the scenario's workspace (the map's extent and the targets without one). The run's clearance and
collision steps are judged on the scenario's obstacles and the map's exact cell distances
(``OccupancyMap.signed_distance``), not on the pieces.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional, Tuple

import numpy as np

from ..loop import RunResult
from ..world import MapPlant, Scenario, SystemPlant, merge_slots
from .controllers import make_controller, run_scenario
from .mpc import MPCSettings

__all__ = ["run_mapped", "map_slots", "map_options", "map_reach"]


def map_slots(scenario: Scenario, count: int = 8) -> dict:
    """The MPC's slots for a mapped scenario: its own obstacles' and ``count`` polygons of the
    map's largest piece size."""
    if scenario.occupancy is None:
        raise ValueError("map: the scenario has no map block")
    size = max([4, *(len(p.vertices) for p in scenario.occupancy.pieces)])
    return merge_slots(scenario.obstacle_set.slots(), {"polygon": (count, size)})


def map_reach(scenario: Scenario, settings: MPCSettings) -> float:
    """The default radius of the map's pieces given each step: the MPC's reach over its horizon
    at the largest input speed, plus 1 m."""
    bounds = np.concatenate([scenario.system.u_upper, scenario.system.u_lower])
    speed = float(np.max(np.abs(bounds[np.isfinite(bounds)]), initial=1.0))
    return settings.horizon * scenario.dt * speed + 1.0


def map_options(scenario: Scenario, settings: Optional[MPCSettings] = None,
                radius: Optional[float] = None) -> Tuple[MPCSettings, dict, float]:
    """For a mapped scenario (see the module): the MPC settings with the map's slots, the
    reference generator's options (the map, the box, the map's resolution as its grid's and
    margin) and the query radius of ``MapPlant`` (``radius``, by default the MPC's reach)."""
    occupancy = scenario.occupancy
    if occupancy is None:
        raise ValueError("map: the scenario has no map block")
    settings = settings or MPCSettings()
    settings = dataclasses.replace(settings, min_slots=merge_slots(settings.min_slots, map_slots(scenario)))
    if scenario.workspace is not None:
        box = (scenario.workspace.lower, scenario.workspace.upper)
    else:
        pts = np.vstack([occupancy.origin, occupancy.upper, scenario.targets, scenario.start_position[None]])
        box = (pts.min(axis=0), pts.max(axis=0))
    reference = {"static_map": occupancy, "workspace": box,
                 "resolution": occupancy.resolution, "margin": occupancy.resolution}
    return settings, reference, map_reach(scenario, settings) if radius is None else float(radius)


def run_mapped(scenario: Scenario, model: Any = None, controller: str = "rg",
               settings: Optional[MPCSettings] = None, radius: Optional[float] = None,
               delta: Any = 0.0, **options: Any) -> Tuple[RunResult, dict]:
    """The run (see the module) and the result file's map fields (``MapPlant.record``);
    ``options`` go to ``run_scenario`` (confidence, seed, max_steps, online, ...)."""
    settings, reference, radius = map_options(scenario, settings, radius)
    occupancy = scenario.occupancy
    assert occupancy is not None   # map_options checked it
    plant = MapPlant(SystemPlant.from_scenario(scenario), scenario.system, occupancy, radius)
    bare = dataclasses.replace(scenario, obstacles=[])
    ctrl = options.pop("controller_objects", None)
    if ctrl is None and model is not None:
        ctrl = make_controller(controller, bare, model, delta, settings, reference_options=reference)
    res = run_scenario(bare, model, controller, delta=delta, settings=settings, plant=plant,
                       controller_objects=ctrl, **options)
    P = scenario.system.position(res.trajectory)
    k = np.arange(len(res.trajectory))
    truth = occupancy.signed_distance(P) - scenario.agent_radius
    if scenario.obstacles:
        truth = np.minimum(truth, np.asarray(scenario.obstacle_set.min_signed_distance(
            P, t=scenario.dt * k, radius=scenario.agent_radius)))
    collisions = (truth[1:] < 0) | (res.workspace_clearance[1:] < 0)
    res = dataclasses.replace(res, clearance=truth, min_clearance=float(truth.min()),
                              collision_steps=int(collisions.sum()))
    return res, plant.record()
