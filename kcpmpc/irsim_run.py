"""kcpmpc and its peers on IR-SIM worlds: the learned model of a world's robot, its closed-loop
calibration on random IR-SIM worlds, and one harness that runs every controller on a world with
IR-SIM as the judge.

Controllers: kcpmpc's ``rg``, ``soft`` and ``nlp`` (``kcpmpc.simulation.run_scenario`` on an
``IRSimPlant``), the distance-based CBF-QP filter ``cbf`` (``kcpmpc.cbf``), and IR-SIM's own
behaviours ``dash`` and ``rvo`` driving the robot (where IR-SIM has them for its kinematics).
Every run of a world starts from the same IR-SIM world with the same seed, and every result is
judged the same way: a step collides when IR-SIM flags a collision, the exact clearance of the
robot disc to an obstacle's current shape is negative, or the disc leaves the world box.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
from tqdm.auto import tqdm

from . import __version__
from .cbf import CBFQP
from .irsim import IRSimPlant, IRSimWorld, random_world_spec, record_data, variant, world_from_dict
from .lifting import LIFT_NAMES, fit_model, load_model
from .mpc import MPCSettings
from .reference import ReferenceGenerator
from .simulation import (CALIBRATION_STEPS, CONTROLLERS, Calibration, RunResult, _calibrators,
                         _code_fingerprint, cached_model, common_slots, horizon_errors,
                         make_controller, run_scenario)

__all__ = ["PEERS", "ALL_CONTROLLERS", "peer_applies", "world_model", "model_from_file", "calibrate_world",
           "calibration_worlds", "run_world", "result_dict"]

PEERS = ("cbf", "dash", "rvo")
ALL_CONTROLLERS = CONTROLLERS + PEERS
_BEHAVIOURS = {"dash": ("diff", "omni", "acker"), "rvo": ("diff", "omni")}  # IR-SIM's registry
#: the reference generator's look-ahead in seconds of the robot's top speed: its default 0.8 m
#: is for 1 m/s, an omni robot goes sqrt(2) m/s diagonally (one quick model on omni_moving:
#: 12.7 s to the goal with 0.8 m, 8.2 s with 1.4 m; diff_static: 9.6 s with 0.8 m, 10.0 s with 1 m)
LOOKAHEAD_S = 0.8


def peer_applies(world: IRSimWorld, controller: str) -> bool:
    """Whether a controller can drive the world's robot (IR-SIM has no ``rvo`` for a car)."""
    return world.kinematics in _BEHAVIOURS.get(controller, (world.kinematics,))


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
    the recorded closed loops calibrate the margin (as ``kcpmpc.simulation.calibrate``)."""
    x_true, x_pred, multi = [], [], []
    worlds = calibration_worlds(world, n_worlds, seed)
    settings = MPCSettings(min_slots=common_slots([w.scenario for w in worlds]))  # one problem
    for i, w in enumerate(tqdm(worlds, disable=not progress, desc="calibration runs (IR-SIM)")):
        res = run_world(w, controller, model, delta=delta, seed=seed + i, max_steps=max_steps,
                        settings=settings)
        x_true.append(res.trajectory[1:])
        x_pred.append(res.predictions)
        multi.append(horizon_errors(model, res.trajectory, res.inputs, horizon, (0, 1)))
    return Calibration(*_calibrators(x_true, x_pred, multi, [0, 1], horizon))


def world_model(world: IRSimWorld, lift: str = "bilinear", dim: Optional[int] = None, seed: int = 0,
                n_episodes: int = 100, steps: int = 50, n_calibration: int = 30,
                cache: bool = True, progress: bool = True):
    """The default model of a world's robot, learned from data recorded in IR-SIM
    (``record_data``) and calibrated in closed loop on random IR-SIM worlds like the task.

    Cached like ``kcpmpc.simulation.default_model``, under a key of the robot block as written,
    the step time, the world box, the IR-SIM version, the lift and sizes, the controller's
    settings and the source of the modules involved. Returns (model, calibration)."""
    dim = world.system.lift_dim if dim is None else dim
    here = Path(__file__).parent
    code = hashlib.sha256((_code_fingerprint() + "".join(
        hashlib.sha256((here / f).read_bytes()).hexdigest() for f in ("irsim.py", "irsim_run.py"))
    ).encode()).hexdigest()[:16]
    key = {"version": __version__, "world": world.robot_key(), "lift": lift, "dim": dim,
           "seed": seed, "n_episodes": n_episodes, "steps": steps, "n_calibration": n_calibration,
           "controller": repr(MPCSettings()) + repr(ReferenceGenerator()), "code": code}

    def build():
        data = record_data(world, n_episodes, steps, seed=seed)
        options = {name: {"progress": progress} if name.startswith("mlp") else {} for name in LIFT_NAMES}
        model, report = fit_model(lift, world.system, data, dim, seed=seed, options=options)
        calibration = calibrate_world(model, world, n_calibration, seed=seed + 1000, progress=progress)
        return model, calibration, {"system": world.system.describe(),
                                    "n_train": data.n_samples, "selection": report}

    return cached_model(f"{world.system.name}-{lift}", key, build, cache)


def model_from_file(path, world: IRSimWorld):
    """(model, calibration) from a model file for this world's robot: the file's calibration,
    or one made now on random IR-SIM worlds like the task."""
    model, extra = load_model(path)
    system = world.system
    if (model.n_x_, model.n_u_) != (system.n_x, system.n_u):
        raise ValueError(f"{path}: a model of a {model.n_x_}-state, {model.n_u_}-input system; the "
                         f"world's {system.name} robot has {system.n_x} and {system.n_u}")
    if "calibration" in extra:
        return model, Calibration.from_dict(extra["calibration"])
    return model, calibrate_world(model, world)


# -- one run, any controller, judged by IR-SIM -------------------------------------------------------
def _judged(res: RunResult, plant: IRSimPlant) -> RunResult:
    """The run with IR-SIM's judgement: exact clearances, box clearances, collision flags."""
    judged = np.array(plant.judged[:res.steps + 1], dtype=float).reshape(-1, 3)
    clear, wall, flag = judged[:, 0], judged[:, 1], judged[:, 2] > 0
    collisions = (clear[1:] < 0) | (wall[1:] < 0) | flag[1:]
    return dataclasses.replace(res, clearance=clear, workspace_clearance=wall,
                               collision_steps=int(collisions.sum()),
                               min_clearance=float(clear.min()))


def _run_peer(world: IRSimWorld, controller: str, seed: int, max_steps: int,
              progress: bool) -> Tuple[RunResult, IRSimPlant]:
    if controller == "cbf":
        plant = IRSimPlant(world)
        wheelbase = world.wheelbase if world.kinematics == "acker" else 1.0
        acce = world.acce if np.all(np.isfinite(world.acce)) else None
        filt = CBFQP(world.kinematics, world.system.u_lower, world.system.u_upper, world.radius,
                     world.dt, acce=acce, wheelbase=wheelbase)
    else:
        plant = IRSimPlant(world, variant(world, f"{world.name}-{controller}",
                                          robot={"behavior": {"name": controller}}))
    x = plant.reset(seed=seed)
    traj, inputs, times = [x], [], []
    target_index, n_targets = 0, len(world.targets)
    for _ in tqdm(range(max_steps), disable=not progress, desc=f"{world.name}:{controller}", leave=False):
        t0 = time.perf_counter()
        if controller == "cbf":
            u = filt(x, world.targets[target_index], plant.obstacles(),
                     u_prev=np.asarray(plant.robot.velocity, float).ravel())
            times.append(1e3 * (time.perf_counter() - t0))
            x = plant.apply(u)
        else:  # IR-SIM's behaviour computes and applies the command inside its step
            x = plant.apply(None)
            times.append(1e3 * (time.perf_counter() - t0))
            u = np.asarray(plant.robot.velocity, float).ravel()
        traj.append(x)
        inputs.append(u)
        if np.linalg.norm(x[:2] - world.targets[target_index]) <= world.tolerance:
            target_index += 1
            if target_index == n_targets:
                break
    n = len(inputs)
    res = RunResult(
        scenario=world.name, controller=controller, confidence=0.0, delta=0.0, dt=world.dt,
        reached_all=target_index == n_targets, targets_reached=target_index, steps=n,
        collision_steps=0, min_clearance=np.inf, slack_active_steps=0,
        solver_failures=getattr(locals().get("filt"), "infeasible", 0), step_ms=times,
        trajectory=np.array(traj), inputs=np.array(inputs).reshape(-1, world.system.n_u),
        predictions=np.zeros((0, world.system.n_x)), clearance=np.zeros(0),
        workspace_clearance=np.zeros(0), slack_active=np.zeros(n, dtype=bool),
        waypoints=np.zeros((0, 2)), plans=np.zeros((0, 1, 2)), targets=world.targets.copy())
    return res, plant


def run_world(world: IRSimWorld, controller: str = "rg", model=None, delta=0.0,
              confidence: float = 0.0, seed: int = 0, max_steps: Optional[int] = None,
              settings: Optional[MPCSettings] = None, progress: bool = False,
              return_plant: bool = False):
    """Run one controller on one IR-SIM world (``ALL_CONTROLLERS``) from IR-SIM seed ``seed``;
    the result is judged by IR-SIM (see the module docstring). kcpmpc's controllers need the
    ``model`` and the margin ``delta``; their reference looks ``LOOKAHEAD_S`` seconds of the
    robot's top speed ahead and plans around each moving obstacle's sweep over the MPC's horizon
    (``ReferenceGenerator.prediction_horizon``: IR-SIM's obstacles dash along their own straight
    paths and ignore the robot, and a car, which cannot sidestep, must choose its way around
    before it gets there. Measured with the MPC's 1 s: the shipped acker world and three random
    acker worlds 4 of 4 clean with the sweep, 2 of 4 without; ``omni_moving`` 10.8 s instead of
    15.7 s (without it the robot waited beside a dasher); four random omni and three diff worlds
    unchanged within 1.6 s). With ``return_plant`` returns (result, plant)."""
    if controller not in ALL_CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; known: {', '.join(ALL_CONTROLLERS)}")
    if not peer_applies(world, controller):
        raise ValueError(f"IR-SIM has no {controller!r} behaviour for a {world.kinematics} robot")
    steps = world.max_steps if max_steps is None else int(max_steps)
    if controller in PEERS:
        res, plant = _run_peer(world, controller, seed, steps, progress)
    else:
        if model is None:
            raise ValueError(f"controller {controller!r} needs a model")
        plant = IRSimPlant(world)
        scenario = world.scenario
        horizon = (settings or MPCSettings()).horizon * world.dt
        objects = make_controller(scenario, model, controller, delta, settings,
                                  reference_options={"lookahead": LOOKAHEAD_S * world.max_speed,
                                                     "prediction_horizon": horizon})
        res = run_scenario(scenario, model, controller, delta=delta, confidence=confidence,
                           seed=seed, max_steps=steps, settings=settings, progress=progress,
                           plant=plant, controller_objects=objects)
    res = _judged(res, plant)
    return (res, plant) if return_plant else res


def result_dict(res: RunResult, world: IRSimWorld) -> dict:
    """The result file: the scenario format's result with the world's name, its file and the
    IR-SIM version that judged it."""
    return {**res.to_dict(), "world": world.name, "world_file": str(world.path),
            "irsim_version": world.irsim_version}
