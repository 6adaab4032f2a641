"""The closed loop of Algorithm 1 and its closed-loop conformal calibration (lines 3 to 5).

The loop talks to a plant (``kcpmpc.protocols.Plant``), never to the equations. Each control
step: read the measured state and the obstacles as measured now (their positions and velocities),
ask the reference generator for a local waypoint (line 9), solve the MPC (line 10), apply the first
input to the plant. The default plant, ``kcpmpc.plant.SystemPlant``, is the scenario's system with
its disturbance (noise on the applied input and on the state, drawn from the run's seed) and its
moving obstacles.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import inspect
import json
import logging
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import numpy as np
from sklearn.base import clone
from tqdm.auto import tqdm

from . import __version__
from .conformal import EPS, PAC_DELTA, AdaptiveConformal, ConformalCalibrator, HorizonCalibrator
from .data import collect_random
from .atomic import OutputError, check_writable, clean_stale, exclusive
from .data import Trajectories
from .lifting import LIFT_NAMES, fit_model
from .modelfile import load_model, save_model
from .mpc import MPC, MPCSettings
from .obstacles import ObstacleSet, Slots, merge_slots, min_signed_distance
from .parallel import parallel_map
from .plant import SystemPlant
from .protocols import Plant
from .progress import ProgressMonitor
from .qp import Status
from .car_reference import CarReference, car_reference_options
from .reference import ReferenceGenerator, TargetOnlyReference
from .scenario import DEFAULT_BOX, Scenario, random_scenario
from .systems import System

__all__ = ["CONTROLLERS", "RunResult", "Calibration", "DeployedCalibration", "make_controller",
           "run_scenario", "calibrate", "calibrate_deployed", "calibrate_from_data",
           "calibration_episode", "calibration_task", "horizon_errors", "training_scenarios",
           "default_model", "margin_for", "cache_dir", "cached_model", "common_slots", "episode_groups"]

log = logging.getLogger(__name__)
CONTROLLERS = ("rg", "soft", "nlp")
CALIBRATION_STEPS = 300   # the step limit of a calibration episode (and of its training task)


def _collisions(clearance: np.ndarray, workspace_clearance: np.ndarray) -> np.ndarray:
    return (clearance[1:] < 0) | (workspace_clearance[1:] < 0)


@dataclass(repr=False)
class RunResult:
    """One closed-loop run. ``to_dict`` is the result file of the scenario format; the arrays
    beside it (clearance, waypoints, slacks, obstacle positions, one-step predictions) feed the
    figures and the calibration."""

    scenario: str
    controller: str
    confidence: float
    delta: float
    dt: float
    reached_all: bool
    targets_reached: int
    steps: int
    collision_steps: int
    min_clearance: float
    slack_active_steps: int
    solver_failures: int
    step_ms: List[float]              # wall time of each control step (reference + MPC) [ms]
    trajectory: np.ndarray               # (steps + 1, n_x), the start first
    inputs: np.ndarray                   # (steps, n_u) commanded
    predictions: np.ndarray              # (steps, n_x) one-step model prediction of trajectory[1:]
    clearance: np.ndarray                # (steps + 1,) true signed distance to the nearest obstacle
    workspace_clearance: np.ndarray      # (steps + 1,) to the workspace boundary (inf without one)
    slack_active: np.ndarray             # (steps,) bool
    waypoints: np.ndarray                # (steps, 2)
    plans: np.ndarray                    # (steps, N + 1, 2) predicted positions
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    deltas: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (steps,) first-step margin
    # (steps,) bool: collisions in the plant's own judgement (``Plant.collided``)
    plant_collided: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    termination: str = "max_steps"       # why the run ended: one of progress.TERMINATIONS
    steps_without_progress: int = 0      # at the end of the run (progress.ProgressMonitor)
    max_steps_without_progress: int = 0  # the longest such stretch of the run

    def __repr__(self) -> str:
        """One line of the run's outcome (the arrays stay out of it: see ``to_dict``)."""
        return (f"RunResult(scenario={self.scenario!r}, controller={self.controller!r}, "
                f"confidence={self.confidence:g}, delta={self.delta:.4g}, "
                f"targets={self.targets_reached}/{len(self.targets)}, reached_all={self.reached_all}, "
                f"steps={self.steps}, time_s={self.steps * self.dt:.4g}, "
                f"termination={self.termination!r}, collision_steps={self.collision_steps}, "
                f"min_clearance={self.min_clearance:.4g}, solver_failures={self.solver_failures})")

    @property
    def collisions(self) -> np.ndarray:
        """Per step k = 1..steps: the true robot overlapped an obstacle or left the workspace."""
        return _collisions(self.clearance, self.workspace_clearance)

    def to_dict(self) -> dict:
        """The result file. JSON has no infinity: an infinite margin (online adaptation) or the
        clearance of a run without obstacles is written as null."""
        ms = np.asarray(self.step_ms) if len(self.step_ms) else np.zeros(1)
        finite = lambda v: float(v) if np.isfinite(v) else None
        return {
            "scenario": self.scenario, "controller": self.controller,
            "confidence": float(self.confidence), "delta": finite(self.delta),
            "reached_all": bool(self.reached_all), "targets_reached": int(self.targets_reached),
            "steps": int(self.steps), "time_s": float(self.steps * self.dt),
            "collision_steps": int(self.collision_steps),
            "min_clearance": finite(self.min_clearance),
            "slack_active_steps": int(self.slack_active_steps),
            "solver_failures": int(self.solver_failures),
            "termination": self.termination,
            "steps_without_progress": int(self.steps_without_progress),
            "max_steps_without_progress": int(self.max_steps_without_progress),
            "step_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                         "max": float(ms.max())},
            "trajectory": self.trajectory.tolist(),
        }


def make_controller(scenario: Scenario, model, controller: str = "rg", delta=0.0,
                    settings: Optional[MPCSettings] = None, reference_options: dict | None = None):
    """The MPC and the reference of a controller name: ``rg`` (reference generator + QP),
    ``soft`` (QP tracking the target directly: the paper's soft-constraints-only baseline) or
    ``nlp`` (reference generator + the nonlinear-constraint NLP). The reference generator of a
    system with a turning radius is ``CarReference`` (``car_reference_options``), planning
    round each moving obstacle's sweep over the MPC's horizon."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; known: {', '.join(CONTROLLERS)}")
    if model.n_x_ != scenario.system.n_x or model.n_u_ != scenario.system.n_u:
        raise ValueError(f"the model is for a state of {model.n_x_} and an input of {model.n_u_}, "
                         f"the scenario's {scenario.system.name} has {scenario.system.n_x} and "
                         f"{scenario.system.n_u}")
    settings = dataclasses.replace(settings or MPCSettings(),
                                   constraint="nonlinear" if controller == "nlp" else "halfspace")
    mpc = MPC(model, scenario.system, scenario.obstacles, scenario.workspace,
              radius=scenario.agent_radius, delta=delta, settings=settings)
    if controller == "soft":
        reference = TargetOnlyReference()
    else:
        car = car_reference_options(scenario.system)   # a robot that cannot turn in place
        if car is not None:   # it cannot sidestep: plan round the moving obstacles' sweep
            car["prediction_horizon"] = settings.horizon * scenario.system.dt
        opts = {"workspace": scenario.workspace, **(car or {}), **(reference_options or {})}
        reference = CarReference(**opts) if car is not None else ReferenceGenerator(**opts)
    return mpc, reference


def run_scenario(scenario: Scenario, model, controller: str = "rg", delta: float = 0.0,
                 confidence: float = 0.0, seed: int = 0, max_steps: Optional[int] = None,
                 settings: Optional[MPCSettings] = None, progress: bool = False,
                 controller_objects=None, online: Optional[AdaptiveConformal] = None,
                 plant: Optional[Plant] = None, stall_time: Optional[float] = 10.0) -> RunResult:
    """Run Algorithm 1 (lines 6 to 12) on ``scenario`` with tightening margin ``delta``.

    The loop talks to ``plant`` (default: ``SystemPlant.from_scenario``, the scenario's system
    with its disturbance and moving obstacles), reset to the scenario's start with ``seed``:
    every step it reads the measured state and the obstacles as measured now, asks the reference
    for a waypoint, solves the MPC and applies its input. The clearance is the exact signed
    distance to the measured obstacles.

    The run ends when every target is reached, after ``max_steps`` (the scenario's by default), or
    after ``stall_time`` seconds without progress (``progress.ProgressMonitor``; None: never);
    the result's ``termination`` says which.

    ``online``: a fitted ``AdaptiveConformal`` (Gibbs & Candes 2021) that sets the margin at
    every step from the scores seen so far (calibration scores first, then the run's own one-step
    position errors); ``delta`` is then only the first step's. An infinite margin (alpha_t <= 0)
    stops the robot. The result's ``delta`` is the largest margin used.
    """
    system = scenario.system
    mpc, reference = controller_objects or make_controller(scenario, model, controller, delta, settings)
    mpc.set_delta(delta)
    mpc.reset()
    if hasattr(reference, "reset"):
        reference.reset()
    plant = SystemPlant.from_scenario(scenario) if plant is None else plant
    pos = list(system.position_indices)
    heading = system.heading_index if getattr(reference, "uses_heading", False) else None
    steps_max = scenario.max_steps if max_steps is None else int(max_steps)

    def clearance(x, obstacles):
        return float(min_signed_distance(obstacles, x[pos], 0.0, scenario.agent_radius))

    def wall(x):
        if scenario.workspace is None:
            return np.inf
        return float(scenario.workspace.signed_distance(x[pos], scenario.agent_radius))

    x = plant.reset(scenario.start, seed)
    measured = plant.obstacles()
    traj, inputs, preds, clear, wclear = [x], [], [], [clearance(x, measured)], [wall(x)]
    slack, waypoints, plans, times, deltas, judged = [], [], [], [], [], []
    target_index = 0
    n_targets = len(scenario.targets)
    monitor = ProgressMonitor(system.dt, stall_time)
    monitor.start(x[pos], scenario.targets[0])
    termination = "max_steps"
    bar = tqdm(range(steps_max), disable=not progress, desc=f"{scenario.name}:{controller}", leave=False)
    for k in bar:
        t0 = time.perf_counter()
        if online is not None and k > 0:
            mpc.set_delta(online.margin(eps=EPS))
        deltas.append(float(mpc.delta[0]))
        target = scenario.targets[target_index]
        # the waypoint is near: the reference keeps the first step's margin (horizon-wise margins
        # grow); snapshots are queried at time 0 (their present). A non-finite measured state
        # gets the MPC's safe fallback input and no waypoint, prediction or score of its own.
        finite = bool(np.all(np.isfinite(x)))
        extra = {} if heading is None else {"heading": float(x[heading])}
        waypoint = (reference(x[pos], target, measured, 0.0, float(mpc.delta[0]), scenario.agent_radius,
                              **extra) if finite else np.asarray(target, dtype=float))
        step = mpc.step(x, waypoint, plant.t, obstacles=measured)
        times.append(1e3 * (time.perf_counter() - t0))
        u = step.u
        preds.append(model.predict(x[None], u[None])[0] if finite else np.full(system.n_x, np.nan))
        x = plant.apply(u)
        measured = plant.obstacles()
        judged.append(bool(plant.collided()))
        traj.append(x)
        inputs.append(u)
        score = float(np.linalg.norm(x[pos] - preds[-1][pos]))
        if online is not None and np.isfinite(score):
            online.update(score)
        clear.append(clearance(x, measured))
        wclear.append(wall(x))
        slack.append(step.slack_active)
        waypoints.append(waypoint)
        plans.append(step.plan)
        if np.linalg.norm(x[pos] - target) <= scenario.tolerance:
            target_index += 1
            if target_index == n_targets:
                termination = "reached"
                break
        monitor.update(x[pos], scenario.targets[target_index], target_index)
        if monitor.stalled:
            termination = "stopped" if step.status == Status.STOP_INFINITE_MARGIN else "stalled"
            break
    clear_arr, wall_arr = np.array(clear), np.array(wclear)
    collisions = _collisions(clear_arr, wall_arr)
    return RunResult(
        scenario=scenario.name, controller=controller, confidence=confidence,
        delta=float(max(np.max(mpc.delta), max(deltas, default=0.0))), dt=plant.dt,
        reached_all=target_index == n_targets, targets_reached=target_index, steps=len(inputs),
        collision_steps=int(collisions.sum()), min_clearance=float(clear_arr.min()),
        slack_active_steps=int(np.sum(slack)), solver_failures=mpc.failures, step_ms=times,
        trajectory=np.array(traj), inputs=np.array(inputs).reshape(-1, system.n_u),
        predictions=np.array(preds).reshape(-1, system.n_x), clearance=clear_arr,
        workspace_clearance=wall_arr, slack_active=np.array(slack, dtype=bool),
        waypoints=np.array(waypoints).reshape(-1, 2), plans=np.array(plans),
        targets=np.asarray(scenario.targets), deltas=np.array(deltas),
        plant_collided=np.array(judged, dtype=bool), termination=termination,
        steps_without_progress=monitor.steps_without_progress,
        max_steps_without_progress=monitor.max_steps_without_progress)


# -- closed-loop calibration (Algorithm 1, lines 3 to 5) --------------------------------------------
def training_scenarios(like: Scenario, n: int, seed: int) -> List[Scenario]:
    """Random tasks with the same system, dt, disturbance, radius and workspace as ``like``."""
    ws = like.workspace
    box = (ws.lower.tolist(), ws.upper.tolist()) if ws is not None else DEFAULT_BOX
    dist = like.disturbance.to_dict() if like.disturbance.active else None
    out = []
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s = random_scenario(rng, system=like.system.name, dt=like.dt, disturbance=dist, workspace=box,
                            agent_radius=like.agent_radius)
        s.system = like.system  # same parameters and input bounds as the task
        s.max_steps = CALIBRATION_STEPS
        out.append(s)
    return out


def _deployed_key(confidence: float, calibrator: ConformalCalibrator) -> str:
    """Where ``Calibration.deployed`` keeps the calibration at ``confidence`` for the guarantee
    of ``calibrator`` (its ``guarantee`` and ``pac_delta``): a PAC margin is another margin."""
    key = repr(float(confidence))
    return key if calibrator.guarantee == "marginal" else f"{key} pac {calibrator.pac_delta!r}"


@dataclass
class DeployedCalibration:
    """The calibration at one confidence, collected in closed loop at the margin it deploys.

    ``delta`` is the deployed margin and ``calibrator`` was fitted on runs that used it, with
    ``calibrator.margin(confidence) <= delta`` when ``converged``. ``iterations`` lists, per
    calibration pass, (margin the runs used, margin their scores give).
    """

    confidence: float
    delta: float
    calibrator: ConformalCalibrator
    iterations: List[tuple]
    converged: bool

    def to_dict(self) -> dict:
        return {"confidence": float(self.confidence), "delta": float(self.delta),
                "calibrator": self.calibrator.to_dict(),
                "iterations": [[float(a), float(b)] for a, b in self.iterations],
                "converged": bool(self.converged)}

    @classmethod
    def from_dict(cls, d: dict) -> "DeployedCalibration":
        return cls(float(d["confidence"]), float(d["delta"]),
                   ConformalCalibrator.from_dict(d["calibrator"]),
                   [tuple(map(float, it)) for it in d["iterations"]], bool(d["converged"]))


@dataclass
class Calibration:
    """The calibration of a model: the paper's one-step calibrator (in closed loop at the nominal
    collection margin ``runs["delta"]``, or from recorded logs) and, beyond the paper, the
    horizon-wise one (i-step-ahead errors, i = 1..N, Bonferroni over the horizon); ``deployed``
    holds, per confidence and guarantee, the calibration at the deployed margin
    (``calibrate_deployed``), which ``margin_for`` uses; the guarantee is the one of
    ``one_step`` (``one_step.set_params(guarantee="pac")`` selects the calibration-conditional
    margins, ``default_model(guarantee=...)`` does it); ``obtained`` says how it was obtained (JSON; ``method`` is
    ``closed_loop`` with the ``task`` it was run for, or ``recorded_data`` with the file's name
    and hash).

    Attribute access falls through to ``one_step`` (``quantile``, ``margin``, ``n_samples_``...).
    """

    one_step: ConformalCalibrator
    horizon: Optional[HorizonCalibrator] = None
    runs: dict = field(default_factory=dict)
    deployed: dict = field(default_factory=dict)
    obtained: dict = field(default_factory=dict)

    def __getattr__(self, name):
        if name in ("one_step", "horizon", "runs", "deployed", "obtained"):
            raise AttributeError(name)
        return getattr(self.one_step, name)

    def at(self, confidence: float) -> Optional[DeployedCalibration]:
        """The calibration at the deployed margin for ``confidence`` and the guarantee of
        ``one_step``, if it was computed."""
        return self.deployed.get(_deployed_key(confidence, self.one_step))

    def margins(self, confidence: float, lipschitz: float = 1.0) -> np.ndarray:
        """Per-horizon-step margins Delta_i = L q_i + eps with joint coverage >= confidence."""
        if self.horizon is None:
            raise ValueError("this calibration has no horizon-wise part")
        return self.horizon.margins(confidence, lipschitz=lipschitz)

    def to_dict(self) -> dict:
        """The one-step calibrator's dict (so ``ConformalCalibrator.from_dict`` reads it too) with
        the horizon-wise calibrator under ``"horizon"``, the collection settings under ``"runs"``,
        the deployed calibrations under ``"deployed"`` and the provenance under ``"obtained"``."""
        return {**self.one_step.to_dict(),
                "horizon": None if self.horizon is None else self.horizon.to_dict(),
                "runs": dict(self.runs),
                "deployed": [d.to_dict() for d in self.deployed.values()],
                "obtained": self.obtained}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        if not isinstance(d, dict):
            raise ValueError(f"a calibration must be an object written by Calibration.to_dict, "
                             f"got {type(d).__name__}")
        h = d.get("horizon")
        deployed = [DeployedCalibration.from_dict(e) for e in d.get("deployed", [])]
        obtained = d.get("obtained")
        return cls(ConformalCalibrator.from_dict(d), None if h is None else HorizonCalibrator.from_dict(h),
                   runs=dict(d.get("runs", {})),
                   deployed={_deployed_key(e.confidence, e.calibrator): e for e in deployed},
                   obtained=obtained if isinstance(obtained, dict) else {})


def horizon_errors(model, states: np.ndarray, inputs: np.ndarray, horizon: int,
                   position_indices=(0, 1)) -> np.ndarray:
    """i-step-ahead position errors, i = 1..N, of the model rolled out (in the lifted space) from
    every recorded state with the inputs that were actually commanded: (n, N)."""
    T = len(inputs)
    if T < horizon:
        return np.zeros((0, horizon))
    starts = np.arange(T - horizon + 1)
    U = np.stack([inputs[s:s + horizon] for s in starts])
    roll = model.rollout_batch(states[starts], U)[:, 1:]
    true = np.stack([states[s + 1:s + horizon + 1] for s in starts])
    pos = list(position_indices)
    return np.linalg.norm(roll[..., pos] - true[..., pos], axis=-1)


def calibration_episode(model, scenario: Scenario, controller: str, delta: float, seed: int,
                        max_steps: int, horizon: Optional[int], plant: Optional[Plant] = None,
                        settings: Optional[MPCSettings] = None) -> tuple:
    """One calibration run: (true next states, one-step predictions, i-step-ahead errors or None).

    A function of (model, scenario, margin, seed) only, so episodes run in any order or process.
    ``settings``: the MPC's (default ``MPCSettings()``; ``calibrate`` only pads its slots)."""
    res = run_scenario(scenario, model, controller, delta=delta, seed=seed, max_steps=max_steps,
                       plant=plant, settings=settings)
    pos = list(scenario.system.position_indices)
    multi = None if not horizon else horizon_errors(model, res.trajectory, res.inputs, horizon, pos)
    return res.trajectory[1:], res.predictions, multi


def _factory_episode(model, scenario: Scenario, controller: str, delta: float, seed: int,
                     max_steps: int, horizon: Optional[int],
                     plant_factory: Optional[Callable[[Scenario], Plant]],
                     settings: Optional[MPCSettings] = None) -> tuple:
    """``calibration_episode`` on the plant ``plant_factory(scenario)`` (the simulated system by
    default), built where the episode runs."""
    plant = None if plant_factory is None else plant_factory(scenario)
    return calibration_episode(model, scenario, controller, delta, seed, max_steps, horizon, plant,
                               settings)


def common_slots(scenarios: Sequence[Scenario], most: int = MPCSettings.obstacle_slots) -> Slots:
    """The MPC slots (per obstacle kind: the count and the slot size, a polygon's edges) that fit
    every one of ``scenarios`` (at most ``most`` per kind): as ``MPCSettings.min_slots`` they give
    all of them one shared symbolic problem, built once per process instead of once per obstacle
    count (seconds each)."""
    return merge_slots(*(ObstacleSet(s.obstacles).slots(most) for s in scenarios))


def episode_groups(per_episode: Sequence[np.ndarray]) -> np.ndarray:
    """The episode index of every row of ``np.vstack(per_episode)`` (the calibrators' groups)."""
    return np.repeat(np.arange(len(per_episode)), [len(e) for e in per_episode])


def _fit_calibration(model, episodes: Trajectories, predictions: List[np.ndarray], pos, horizon: int,
                     obtained: dict) -> Calibration:
    """Conformal scores of recorded episodes: the one-step position errors of ``predictions``
    (one array per episode) and the i-step-ahead errors of the model rolled out along them."""
    multi = [horizon_errors(model, x, u, horizon, pos) for x, u in zip(episodes.states, episodes.inputs)]
    one, hor = _calibrators([x[1:] for x in episodes.states], predictions, multi, pos, horizon)
    return Calibration(one, hor, obtained=obtained)


def _calibrators(x_true: Sequence[np.ndarray], predictions: Sequence[np.ndarray],
                 multi: Optional[Sequence[np.ndarray]], pos, horizon: Optional[int]):
    """The one-step and the horizon-wise calibrator (None without horizon errors) fitted on
    per-episode arrays: true next states, one-step predictions, i-step-ahead errors; the episode
    is each score's group (the calibrators' effective sample size)."""
    one = ConformalCalibrator(norm_indices=pos).fit(np.vstack(x_true), np.vstack(predictions),
                                                    groups=episode_groups(predictions))
    hor = None
    if horizon and multi is not None and sum(map(len, multi)):
        hor = HorizonCalibrator(horizon, method="union", norm_indices=pos).fit_scores(
            np.vstack(multi), groups=episode_groups(multi))
    return one, hor


def calibration_task(like: Scenario, n_scenarios: int = 30, seed: int = 1000, controller: str = "rg",
                     delta: float = 0.05, max_steps: int = 300, horizon: int = 10) -> dict:
    """Everything a closed-loop calibration's numbers depend on (JSON): the task's system
    (``System.describe``: parameters, layout, dynamics' fingerprint), disturbance, radius and
    workspace, the calibration's settings, the deployment controller's settings, the code."""
    return {"system": like.system.describe(), "disturbance": like.disturbance.to_dict(),
            "radius": like.agent_radius,
            "workspace": like.workspace.to_dict() if like.workspace is not None else None,
            "n_scenarios": n_scenarios, "seed": seed, "controller": controller, "delta": delta,
            "max_steps": max_steps, "horizon": horizon,
            "settings": repr(MPCSettings()) + repr(ReferenceGenerator()),
            "version": __version__, "code": _code_fingerprint()}


def calibrate(model, like: Scenario, n_scenarios: int = 30, seed: int = 1000, controller: str = "rg",
              delta: float = 0.05, max_steps: int = CALIBRATION_STEPS, horizon: Optional[int] = 10,
              progress: bool = True,
              plant_factory: Optional[Callable[[Scenario], Plant]] = None,
              jobs: Optional[int] = None) -> Calibration:
    """Algorithm 1, lines 3 to 5: run the learned model under the deployment controller on random
    training scenarios (never the evaluation ones) with the task's system, dt, disturbance, radius
    and workspace; collect (x_true, x_pred) one-step pairs and the i-step-ahead errors (none with
    ``horizon`` None); fit the calibrators on the position error. ``delta`` is the margin the
    runs use (a nominal one; ``calibrate_deployed`` recalibrates at the deployed margin).
    ``plant_factory(scenario)`` gives the plant of each training scenario (default
    ``SystemPlant.from_scenario``). The result records ``calibration_task`` as ``obtained`` and
    the runs' settings as ``runs``, the MPC slots every task was padded to (``common_slots``) among
    them.

    The episodes run through ``parallel_map`` over ``jobs`` workers (or the cluster of an
    enclosing ``joblib.parallel_config``); episode i has seed ``seed + i``, so the result does not
    depend on ``jobs``. By default (``jobs=None``) every core for the simulated plant, and one
    episode after another in this process with a ``plant_factory`` (a real robot or a stateful
    simulator is one plant, built where the caller is)."""
    if jobs is None:
        jobs = 1 if plant_factory is not None else -1
    pos = list(like.system.position_indices)
    log.info("calibrating in closed loop on %d random training scenarios", n_scenarios)
    scenarios = training_scenarios(like, n_scenarios, seed)
    settings = MPCSettings(min_slots=common_slots(scenarios))
    tasks = [(model, s, controller, delta, seed + i, max_steps, horizon, plant_factory, settings)
             for i, s in enumerate(scenarios)]
    episodes = parallel_map(_factory_episode, tasks, jobs, desc="calibration runs", progress=progress)
    one, hor = _calibrators([e[0] for e in episodes], [e[1] for e in episodes],
                            [e[2] for e in episodes] if horizon else None, pos, horizon)
    runs = {"n_scenarios": int(n_scenarios), "seed": int(seed), "controller": controller,
            "delta": float(delta), "max_steps": int(max_steps), "slots": {k: list(v) for k, v in settings.min_slots.items()}}
    task = calibration_task(like, n_scenarios, seed, controller, delta, max_steps, horizon)
    return Calibration(one, hor, runs=runs, obtained={"method": "closed_loop", "task": task})


#: metres: a calibration pass whose margin exceeds the margin its runs used by no more than this
#: has converged (a micrometre moves the closed loop by rounding, not by a rank of the quantile)
MARGIN_TOLERANCE = 1e-6


def calibrate_deployed(model, like: Scenario, calibration: Calibration, confidence: float,
                       max_iter: int = 5, progress: bool = True,
                       plant_factory: Optional[Callable[[Scenario], Plant]] = None
                       ) -> DeployedCalibration:
    """Calibrate at the margin that will be deployed: a monotone fixed point (stored in
    ``calibration.deployed`` and returned).

    Proposition 1 needs the calibration scores and the deployment score to be exchangeable, i.e.
    drawn from one closed loop; a calibration collected at a nominal margin is not (a larger
    margin keeps the robot farther from obstacles, where it turns and brakes less). So: D_1 =
    the nominal calibration's margin at ``confidence``; pass i runs the *same* training tasks and
    noise seeds as the nominal calibration (common random numbers: D -> margin(D) is a
    deterministic map) at D_i and gives m_i = L Q_i + eps; stop at the first i with m_i <= D_i
    (up to ``MARGIN_TOLERANCE``: the passes' rounding), else D_{i+1} = m_i. The deployed margin is
    max(D_i, m_i): at least its own calibration's margin, and deployment runs the same controller
    (the calibration runs only pad its obstacle slots, ``common_slots``, which changes no step) at
    the same margin on tasks of the same distribution as the calibration runs, so their scores
    are exchangeable (up to the choice of D_i from the calibration data itself, which moves it by
    less than one rank of the quantile).
    A fixed point, and not "calibrate once at a guess", because the margin moves the closed loop
    that makes the scores. Without convergence in ``max_iter`` passes the largest margin seen is
    deployed (``converged`` False, logged). A confidence whose margin is infinite (too few scores)
    raises ``ValueError`` as ``margin_for`` does. Every pass's calibrator takes the parameters of
    ``calibration.one_step``, its guarantee with them (a "pac" one gives the fixed point of the
    calibration-conditional margin, stored beside the marginal one).
    """
    runs = calibration.runs
    if not 0.0 <= confidence < 1.0:
        raise ValueError(f"confidence must be in [0, 1), got {confidence}")
    if confidence == 0 or not runs:  # no tightening, or a calibration of unknown runs: as it is
        entry = DeployedCalibration(confidence, margin_for(calibration.one_step, confidence),
                                    calibration.one_step, [], bool(confidence == 0))
        calibration.deployed[_deployed_key(confidence, calibration.one_step)] = entry
        return entry
    d = float(calibration.one_step.margin(confidence))
    if not np.isfinite(d):  # checked before any run
        raise ValueError(_too_few_scores(calibration.one_step, confidence))
    iterations, converged, cal = [], False, calibration.one_step
    for _ in range(max_iter):
        if not np.isfinite(d):
            raise ValueError(_too_few_scores(cal, confidence))
        fresh = calibrate(model, like, runs["n_scenarios"], runs["seed"], runs["controller"], d,
                          runs["max_steps"], horizon=None, progress=progress,
                          plant_factory=plant_factory).one_step
        cal = clone(calibration.one_step).fit_scores(fresh.scores_, fresh.groups_)
        m = float(cal.margin(confidence))
        iterations.append((d, m))
        if m <= d + MARGIN_TOLERANCE:
            converged, d = True, max(d, m)
            break
        d = m
    if not converged:
        d = max([d] + [m for _, m in iterations])
        log.warning("calibration at the deployed margin did not converge in %d passes at "
                    "confidence %g; deploying the largest margin seen, %.4g", max_iter, confidence, d)
    entry = DeployedCalibration(float(confidence), d, cal, iterations, converged)
    calibration.deployed[_deployed_key(confidence, calibration.one_step)] = entry
    return entry


def calibrate_from_data(model, data: Trajectories, system: System, horizon: int = 10,
                        obtained: Optional[dict] = None) -> Calibration:
    """Conformal calibration from recorded closed-loop logs (the robot under the deployment
    controller): the scores are the model's one-step position errors along the recorded
    episodes and its i-step-ahead errors rolled out with the recorded inputs. ``obtained``
    describes the data (default ``{"method": "recorded_data"}``)."""
    if data.n_samples == 0:
        raise ValueError("no transitions to calibrate on")
    predictions = [model.predict(x[:-1], u) for x, u in zip(data.states, data.inputs)]
    return _fit_calibration(model, data, predictions, list(system.position_indices), horizon,
                            {"method": "recorded_data", **(obtained or {})})


def margin_for(calibrator, confidence: float, lipschitz: float = 1.0, horizon_wise: bool = False):
    """Delta = L * Q + eps (Theorem 1); 0 at confidence 0 (no tightening). A ``Calibration``
    with a calibration at the deployed margin for ``confidence`` (``calibrate_deployed``) gives
    that deployed margin. With ``horizon_wise`` one margin per horizon step from the horizon-wise
    calibration (an array).

    A confidence the calibration cannot support (Q = +inf: fewer scores than its
    ``min_samples``, ceil(c / (1 - c)) for the marginal guarantee, about
    tau log(pac_delta) / log(c) for "pac"; a robot that would never move) raises ``ValueError``
    saying how many scores it needs."""
    if not 0.0 <= confidence < 1.0:
        raise ValueError(f"confidence must be in [0, 1), got {confidence}")
    if horizon_wise:
        if getattr(calibrator, "horizon", None) is None:
            raise ValueError("this calibration has no horizon-wise part")
        part = calibrator.horizon
        delta = calibrator.margins(confidence, lipschitz=lipschitz)
    else:
        part = calibrator
        entry = calibrator.at(confidence) if isinstance(calibrator, Calibration) else None
        if entry is not None and lipschitz == 1.0:
            delta = float(entry.delta)
        else:
            delta = float(calibrator.margin(confidence, lipschitz=lipschitz))
    if not np.all(np.isfinite(delta)):
        raise ValueError(_too_few_scores(part, confidence, horizon_wise))
    return delta


def _too_few_scores(part, confidence: float, horizon_wise: bool = False) -> str:
    return (f"confidence {confidence:g} needs at least {part.min_samples(confidence)} "
            f"{'horizon-wise ' if horizon_wise else ''}calibration scores, the calibration has "
            f"{part.n_samples_}: lower the confidence or calibrate on more data")


# -- the default model, trained, calibrated and cached -----------------------------------------------
_NOT_IN_THE_NUMBERS = ("__init__.py", "__main__.py", "cli.py", "plotting.py")


def _code_fingerprint() -> str:
    """Hash of the source of every kcpmpc module but the command line and the figures (so a
    module added later is covered too): a changed controller, model, scenario generator or
    calibration never reuses a model calibrated by an older one."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        if path.name not in _NOT_IN_THE_NUMBERS:
            h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def _system_code(system: System) -> Optional[str]:
    """Hash of the code of a system's dynamics: its class's source and, for a system defined
    outside kcpmpc, the whole file that defines it (helpers beside the class); None when the
    source is not visible."""
    fingerprint = system.dynamics_fingerprint()
    if fingerprint is None:
        return None
    h = hashlib.sha256(fingerprint.encode())
    try:
        source = Path(inspect.getsourcefile(type(system)) or "")
        if source.is_file() and source.parent != Path(__file__).parent:
            h.update(source.read_bytes())
    except (OSError, TypeError):
        return None
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    return Path(os.environ.get("KCPMPC_CACHE", Path.home() / ".cache" / "kcpmpc"))


_WARNED: set = set()


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _usable_cache(directory: Path) -> bool:
    """Whether new models can be written to the cache: created if missing, written to (a probe
    file), its stale temporary files removed. An unwritable cache is warned about once and
    bypassed (entries already in it are still read)."""
    try:
        check_writable(directory, directory=True)
    except OutputError as exc:
        _warn_once(f"model cache bypassed: {exc}")
        return False
    clean_stale(directory)
    return True


def cached_model(name: str, key: dict, build, cache: bool = True, update=None):
    """(model, calibration) from the model cache file ``<name>-<hash of key>.kcp``, else
    ``build() -> (model, calibration, extra)``, stored there atomically with the calibration,
    the key and ``extra``. A cache that cannot be written is warned about once and bypassed;
    an entry that cannot be read (corrupt, hostile, an older format) is warned about and rebuilt.
    ``update(model, calibration) -> bool`` completes a loaded or built calibration in place (a
    calibration at a deployed margin); when it changed something the entry is rewritten.
    Processes sharing a cache hold the entry's lock (``atomic.exclusive``) from the look-up to
    the write, so a second one waits for the first's model instead of training it again."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    path = cache_dir() / f"{name}-{digest}.kcp"
    writable = cache and _usable_cache(path.parent)
    # processes sharing the cache build an entry once; the others wait and load it
    with exclusive(path) if writable else contextlib.nullcontext():
        loaded = None
        if cache and os.path.lexists(path):
            try:
                model, extra = load_model(path)
                loaded = model, Calibration.from_dict(extra["calibration"]), extra
            except (ValueError, KeyError, TypeError, AttributeError) as exc:  # a corrupt entry is rebuilt
                _warn_once(f"rebuilding the unreadable cached model: {exc}")
        changed = loaded is None
        model, calibration, extra = loaded or build()
        if update is not None:
            changed = update(model, calibration) or changed
        if writable and changed:
            try:
                save_model(model, path, extra={**extra, "calibration": calibration.to_dict(), "key": key})
            except OutputError as exc:
                _warn_once(f"cannot write the model cache: {exc}; the model is not cached")
    return model, calibration


def default_model(like: Scenario, lift: str = "bilinear", dim: int = 11, seed: int = 0,
                  n_episodes: int = 100, steps: int = 50, n_calibration: int = 30,
                  cache: bool = True, progress: bool = True, options: dict | None = None,
                  confidence: Optional[float] = None, jobs: Optional[int] = -1,
                  guarantee: str = "marginal", pac_delta: float = PAC_DELTA):
    """Train and calibrate the default model for a scenario's system, dt and disturbance.

    Cached on disk under a key of everything the numbers depend on: the calibration's task
    (``calibration_task``: the system with its parameters, layout and dynamics' fingerprint, the
    disturbance, radius, workspace, the controller's settings, the package version and the
    source of every kcpmpc module that training and calibration use, ``scenario.py`` included),
    the code of the system's dynamics (its class and, for a user's system, its file), the lift
    and its options, dimension, seed and the data and calibration sizes. A system whose source
    is not visible is never cached. The cache is ``$KCPMPC_CACHE`` or ``~/.cache/kcpmpc``; one
    that cannot be written is warned about once and bypassed, and an entry that cannot be read is
    warned about and rebuilt (``cached_model``). Returns (model, calibration). ``lift`` is any
    name of ``LIFT_NAMES`` (``auto`` chooses by validation, see ``fit_model``); ``options`` maps a
    lift name to its ``make_model`` options (the MLP's training settings, for instance).
    With ``confidence`` the calibration at the deployed margin for it is computed when missing
    (``calibrate_deployed``) and stored in the cached file, so ``margin_for(calibrator,
    confidence)`` gives the deployed margin. ``guarantee`` and ``pac_delta`` are set on the
    one-step calibrator (``ConformalCalibrator``: "marginal" or the calibration-conditional
    "pac"), so the margins are those of that guarantee. ``jobs``: workers of the calibration runs
    (``calibrate``; not part of the key, the result does not depend on it).
    """
    system_code = _system_code(like.system)
    if cache and system_code is None:
        log.warning("system %r: the source of its dynamics is not visible; the model is not cached",
                    like.system.name)
        cache = False
    key = {"task": calibration_task(like, n_calibration, seed + 1000), "system_code": system_code,
           "lift": lift, "options": options or {}, "dim": dim, "seed": seed,
           "n_episodes": n_episodes, "steps": steps}

    def build():
        system = like.system
        data = collect_random(system, n_episodes, steps, seed=seed, process_std=like.disturbance.process_std,
                              input_std=like.disturbance.input_std)
        fit_options = {name: ({"progress": progress} if name.startswith("mlp") else {})
                       | (options or {}).get(name, {}) for name in LIFT_NAMES}
        model, report = fit_model(lift, system, data, dim, seed=seed, options=fit_options)
        calibrator = calibrate(model, like, n_scenarios=n_calibration, seed=seed + 1000, progress=progress,
                               jobs=jobs)
        return model, calibrator, {"system": system.describe(), "n_train": data.n_samples,
                                   "selection": report}

    def deploy(model, calibration) -> bool:
        for part in (calibration.one_step, calibration.horizon):
            if part is not None:
                part.set_params(guarantee=guarantee, pac_delta=pac_delta)
        if confidence is None or calibration.at(confidence) is not None:
            return False
        calibrate_deployed(model, like, calibration, confidence, progress=progress)
        return True

    return cached_model(f"{like.system.name}-{lift}", key, build, cache, update=deploy)
