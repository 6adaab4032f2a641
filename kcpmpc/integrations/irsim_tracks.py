"""Other agents' tracks recorded in IR-SIM, and reactive crowds to record them in.

``record_world_tracks`` runs worlds of the same kind as a task (its file with each moving
obstacle's start and goal moved by up to ``jitter`` metres, a fresh IR-SIM seed each) with the
robot present and moving (driven by IR-SIM's ``dash`` behaviour toward its goal: reactive agents,
``rvo`` and ``sfm``, respond to it as they would to kcpmpc's robot), and records every moving
obstacle's measured reference point at each step: the tracks ``kcpmpc.prediction`` fits and
calibrates on. ``crowd_world_spec`` writes a reactive crowd: walkers (omni discs) with IR-SIM's
``rvo`` or ``sfm`` behaviour crossing the robot's path, some wandering to random goals.
"""
from __future__ import annotations

import copy
import logging
import math
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .irsim import IRSimPlant, IRSimWorld, variant, world_from_dict
from ..core import check_number
from ..perception import LidarPlant, Perception
from ..prediction import PerceivedRun

__all__ = ["record_world_tracks", "record_perceived_runs", "perceived_run", "crowd_world_spec", "CROWD_BEHAVIOURS"]

CROWD_BEHAVIOURS = ("rvo", "sfm")
log = logging.getLogger(__name__)
_STILL = 1e-6   # metres: a track that moved less is a static obstacle's


def _jittered(spec: dict, rng: np.random.Generator, jitter: float) -> dict:
    """The spec with each moving obstacle's start and goal moved by up to ``jitter``."""
    out = copy.deepcopy(spec)
    lo = np.asarray((out.get("world") or {}).get("offset", [0.0, 0.0]), dtype=float)
    size = np.array([float((out.get("world") or {}).get(k, 10.0)) for k in ("width", "height")])
    for ob in out.get("obstacle") or []:
        if not isinstance(ob, dict) or not ob.get("behavior"):
            continue
        for key in ("state", "goal"):
            v = ob.get(key)
            if isinstance(v, list) and len(v) >= 2 and all(isinstance(c, (int, float)) for c in v[:2]):
                moved = np.clip(np.asarray(v[:2], float) + rng.uniform(-jitter, jitter, 2), lo, lo + size)
                ob[key] = [round(float(moved[0]), 3), round(float(moved[1]), 3), *v[2:]]
    return out


def record_world_tracks(world: IRSimWorld, n_worlds: int = 20, seed: int = 1000,
                        steps: Optional[int] = None, jitter: float = 0.5) -> List[np.ndarray]:
    """The moving obstacles' tracks (arrays (T, 2), sampled every ``world.dt``) of ``n_worlds``
    jittered copies of ``world`` (module docstring), ``steps`` steps each (default the world's
    ``max_steps``), IR-SIM seeds ``seed``, ``seed + 1``, ... (keep them apart from a run's)."""
    n = int(check_number("n_worlds", n_worlds, integer=True, at_least=1))
    check_number("jitter", jitter, at_least=0)
    T = int(world.max_steps if steps is None else check_number("steps", steps, integer=True, at_least=2))
    rng = np.random.default_rng(seed)
    tracks: List[np.ndarray] = []
    for i in range(n):
        copy_of = world_from_dict(_jittered(world.spec, rng, jitter), f"{world.name}-tracks-{seed}-{i}")
        path = variant(copy_of, f"{world.name}-tracks-{seed}-{i}-dash", robot={"behavior": {"name": "dash"}})
        plant = IRSimPlant(copy_of, path)
        plant.reset(seed=int(seed) + i)
        positions = [[o.reference_point for o in plant.obstacles()]]
        for _ in range(T - 1):
            plant.apply(None)
            positions.append([o.reference_point for o in plant.obstacles()])
        P = np.asarray(positions, dtype=float).reshape(T, -1, 2)   # (T, M, 2)
        moved = np.hypot(*(P - P[:1]).transpose(2, 0, 1)).max(axis=0) > _STILL
        tracks += [P[:, j].copy() for j in np.flatnonzero(moved)]
        log.info("recorded %d moving obstacles in %s", int(moved.sum()), copy_of.name)
    if not tracks:
        raise ValueError(f"world {world.name}: no obstacle moved in {n} recorded worlds; "
                         f"nothing to predict")
    return tracks


def perceived_run(plant: IRSimPlant, perceived: Sequence[Sequence[Any]], robot: Any) -> PerceivedRun:
    """The ``PerceivedRun`` of an IR-SIM run: the obstacles perceived at each step beside the
    plant's recorded true centres, the bounding radii of its exact obstacles and the robot's
    positions ``robot`` (T, 2)."""
    radii = [ob.bounding[1] for ob in plant.exact_obstacles()]
    centres = np.asarray(plant.track, dtype=float).reshape(len(plant.track), len(radii), 2)
    return PerceivedRun(perceived, centres[:len(perceived)], radii, robot)


def record_perceived_runs(world: IRSimWorld, n_worlds: int = 20, seed: int = 1000,
                          steps: Optional[int] = None, jitter: float = 0.5) -> List[PerceivedRun]:
    """The perception layer's view of ``n_worlds`` jittered copies of ``world`` (as
    ``record_world_tracks``: the robot driven by IR-SIM's ``dash``, IR-SIM seeds ``seed``, ...):
    at every step the obstacles ``kcpmpc.perception`` perceives through the robot's lidar2d
    (``LidarPlant``, as ``run_world(obstacles="lidar")`` gives them to the controller) beside
    IR-SIM's true obstacles, one ``PerceivedRun`` per copy (what
    ``ObstacleRegions.fit_perceived`` calibrates on)."""
    n = int(check_number("n_worlds", n_worlds, integer=True, at_least=1))
    check_number("jitter", jitter, at_least=0)
    world.check_lidar()
    T = int(world.max_steps if steps is None else check_number("steps", steps, integer=True, at_least=2))
    rng = np.random.default_rng(seed)
    runs: List[PerceivedRun] = []
    for i in range(n):
        copy_of = world_from_dict(_jittered(world.spec, rng, jitter), f"{world.name}-perceived-{seed}-{i}")
        path = variant(copy_of, f"{world.name}-perceived-{seed}-{i}-dash", robot={"behavior": {"name": "dash"}})
        plant = IRSimPlant(copy_of, path)
        seen = LidarPlant(plant, copy_of.system, None, Perception())
        robot = [copy_of.system.position(seen.reset(seed=int(seed) + i))]
        perceived = [seen.obstacles()]
        for _ in range(T - 1):
            robot.append(copy_of.system.position(seen.apply(None)))  # type: ignore[arg-type]  # None: IR-SIM steps its own behaviour
            perceived.append(seen.obstacles())
        runs.append(perceived_run(plant, perceived, robot))
        log.info("recorded %d perceived tracks in %s", len(runs[-1].tracks), copy_of.name)
    return runs


def crowd_world_spec(rng: Any, robot: dict, n_agents: int = 8, behaviours: Sequence[str] = CROWD_BEHAVIOURS,
                     wander: float = 0.25, size: float = 10.0, speed=(0.3, 0.6),
                     agent_radius=(0.18, 0.3)) -> dict:
    """A reactive crowd (an IR-SIM world mapping): the robot (``robot``, its block as in a world
    file; start and goal drawn here) crosses a ``size`` x ``size`` box from one side to the other;
    ``n_agents`` omni discs with a behaviour drawn from ``behaviours`` walk from one side of its
    path to the other (their goals across the robot's line), a fraction ``wander`` of them to
    random goals, again and again (IR-SIM's ``wander``). Deterministic in ``rng``."""
    for b in behaviours:
        if b not in CROWD_BEHAVIOURS:
            raise ValueError(f"behaviours: must be among {', '.join(CROWD_BEHAVIOURS)}, got {b!r}")
    rng = np.random.default_rng(rng)
    a = rng.uniform(-math.pi, math.pi)
    u = np.array([math.cos(a), math.sin(a)])        # the robot's direction
    nrm = np.array([-u[1], u[0]])
    c = np.full(2, size / 2)
    start, goal = c - 0.4 * size * u, c + 0.4 * size * u
    block = copy.deepcopy(robot)
    state = [float(start[0]), float(start[1]), float(a)]
    if (block.get("kinematics") or {}).get("name") == "acker":
        state.append(0.0)
    block.update({"state": [round(v, 3) for v in state],
                  "goal": [round(float(goal[0]), 3), round(float(goal[1]), 3), 0.0]})
    agents: List[Dict[str, Any]] = []
    placed: List[np.ndarray] = []
    for _ in range(int(n_agents)):
        for _try in range(100):
            along = rng.uniform(-0.25, 0.3) * size
            side = rng.choice([-1.0, 1.0])
            p0 = c + along * u + side * rng.uniform(0.15, 0.4) * size * nrm
            p1 = c + (along + rng.uniform(-0.1, 0.1) * size) * u - side * rng.uniform(0.15, 0.4) * size * nrm
            if np.linalg.norm(p0 - start) < 1.5 or any(np.linalg.norm(p0 - q) < 0.8 for q in placed):
                continue
            break
        placed.append(p0)
        r = round(float(rng.uniform(*agent_radius)), 3)
        v = round(float(rng.uniform(*speed)), 3)
        behaviour: Dict[str, Any] = {"name": str(rng.choice(list(behaviours)))}
        if rng.random() < wander:
            behaviour.update({"wander": True, "range_low": [0.5, 0.5, -math.pi],
                              "range_high": [size - 0.5, size - 0.5, math.pi]})
        agents.append({"shape": {"name": "circle", "radius": r}, "kinematics": {"name": "omni"},
                       "behavior": behaviour,
                       "state": [round(float(p0[0]), 3), round(float(p0[1]), 3), 0.0],
                       "goal": [round(float(np.clip(p1[0], 0.5, size - 0.5)), 3),
                                round(float(np.clip(p1[1], 0.5, size - 0.5)), 3), 0.0],
                       "vel_min": [-v, -v], "vel_max": [v, v]})
    world = {"height": size, "width": size, "step_time": 0.1, "offset": [0, 0], "collision_mode": "unobstructed"}
    return {"world": world, "robot": [block], "obstacle": agents}
