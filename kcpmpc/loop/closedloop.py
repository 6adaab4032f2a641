"""The one closed loop: any ``Controller`` on any ``Plant`` gives a ``RunResult``.

Every control step the loop reads the measured state and the obstacles as measured now from the
plant, hands them to the controller as an ``Observation`` (with the current target of the task),
applies the input of the ``ControlStep`` it returns and records the run: states, inputs, the exact
clearance to the measured obstacles and to the workspace boundary, the plant's own collision
verdict, and what the controller reports (status, plan, waypoint, slack, margin, wall time). A
target counts as reached when the true position comes within the task's tolerance; the run ends
when every target is reached, after ``max_steps``, or after ``stall_time`` seconds without
progress (``kcpmpc.core.progress.ProgressMonitor``; the steps a controller reports waiting for a
moving obstacle to pass do not count). The result keeps why the run ended (``termination``) and
the steps spent waiting and following an escape from a pocket (``ControlStep.waiting``,
``ControlStep.escaping``).

With Algorithm 1's MPC as the controller this is lines 6 to 12 of the paper; with a random-input
controller and no targets it records training data (``kcpmpc.models.data``). The loop knows no model:
one-step predictions (for calibration and for the online margin) come from an optional
``predictor(X, U) -> X_next`` (a ``Model``'s ``predict``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Protocol, Sequence, Union

import numpy as np
from tqdm.auto import tqdm

from ..world import Workspace, min_signed_distance, Scenario, System
from ..core import format_number, ProgressMonitor, Controller, MarginController, Observation, Plant, Status

__all__ = ["RunResult", "Task", "OnlineMargin", "run"]

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]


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
    relaxed_steps: int = 0               # steps solved with a constraint relaxed (``solved_relaxed``)
    deadline_misses: int = 0             # steps whose deadline ran out (``ControlStep.deadline_cause``)
    deadline_causes: dict = field(default_factory=dict)  # those steps by cause (``ControlStep.deadline_cause``)
    waiting_steps: int = 0               # steps the controller waited for a moving obstacle
    escape_steps: int = 0                # steps it followed an escape from a pocket
    escapes: int = 0                     # escapes begun

    def __repr__(self) -> str:
        """One line of the run's outcome (the arrays stay out of it: see ``to_dict``)."""
        return (f"RunResult(scenario={self.scenario!r}, controller={self.controller!r}, "
                f"confidence={format_number(self.confidence)}, delta={self.delta:.4g}, "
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
            "relaxed_steps": int(self.relaxed_steps),
            "deadline_misses": int(self.deadline_misses),
            "deadline_causes": {str(k): int(v) for k, v in sorted(self.deadline_causes.items())},
            "solver_failures": int(self.solver_failures),
            "termination": self.termination,
            "steps_without_progress": int(self.steps_without_progress),
            "max_steps_without_progress": int(self.max_steps_without_progress),
            "waiting_steps": int(self.waiting_steps), "escape_steps": int(self.escape_steps),
            "escapes": int(self.escapes),
            "step_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                         "max": float(ms.max())},
            "trajectory": self.trajectory.tolist(),
        }



@dataclass(frozen=True)
class Task:
    """What a run is for: the ``system`` (its position and input sizes), the ``start`` state
    (None: the plant's own), the ordered ``targets`` (k, 2) with their ``tolerance`` [m] (k = 0:
    no targets, the run lasts ``max_steps``), the robot's ``radius`` and ``workspace`` for the
    clearances, and the ``name`` the result carries. ``from_scenario`` gives a scenario's."""

    name: str
    system: System
    start: Optional[np.ndarray] = None
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tolerance: float = 0.1
    max_steps: int = 1000
    radius: float = 0.0
    workspace: Optional[Workspace] = None

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "Task":
        return cls(scenario.name, scenario.system, np.asarray(scenario.start, dtype=float),
                   np.asarray(scenario.targets, dtype=float).reshape(-1, 2), float(scenario.tolerance),
                   int(scenario.max_steps), float(scenario.agent_radius), scenario.workspace)


class OnlineMargin(Protocol):
    """What ``run(..., online=...)`` needs of an online margin: ``margin()`` the margin for the
    next step (``inf``: stop), ``update(score)`` after every step with a finite one-step position
    error. ``kcpmpc.control.controllers.run_scenario`` adapts ``kcpmpc.safety.conformal.AdaptiveConformal``."""

    def margin(self) -> float: ...

    def update(self, score: float) -> object: ...


def run(controller: Controller, plant: Plant, task: Union[Task, Scenario],
        seed: Union[int, np.random.Generator, None] = None,
        x0: Optional[np.ndarray] = None, max_steps: Optional[int] = None,
        predictor: Optional[Predictor] = None, online: Optional[OnlineMargin] = None,
        stall_time: Optional[float] = 10.0, progress: bool = False,
        name: Optional[str] = None, confidence: float = 0.0) -> RunResult:
    """Run ``controller`` on ``plant`` for ``task`` (a ``Task`` or a ``Scenario``).

    The controller is reset, the plant reset to ``x0`` (default the task's start) with ``seed``
    (an int or a numpy ``Generator``, as ``Plant.reset`` takes); then every step: observe,
    ``controller.step``, ``plant.apply``. ``predictor(X, U)`` (batched, a ``Model``'s
    ``predict``) gives the one-step prediction of every finite state (NaN without it).

    ``online``: an ``OnlineMargin`` that sets the margin of a ``MarginController`` before every
    step but the first, and is updated with the one-step position error of the prediction (needs
    ``predictor``). ``max_steps`` defaults to the task's; ``stall_time`` None never ends a run
    for lack of progress (a run without targets has none). ``name`` is the result's controller
    name (default the controller's class name); ``confidence`` is recorded as given.
    """
    task = task if isinstance(task, Task) else Task.from_scenario(task)
    adaptive: Optional[MarginController] = None
    if online is not None:
        if not isinstance(controller, MarginController):
            raise ValueError(f"online: the controller {type(controller).__name__} has no set_margin")
        if predictor is None:
            raise ValueError("online: the online margin needs a predictor of the next state")
        adaptive = controller
    system = task.system
    pos = list(system.position_indices)
    steps_max = task.max_steps if max_steps is None else int(max_steps)
    targets = np.asarray(task.targets, dtype=float).reshape(-1, 2)
    n_targets = len(targets)

    def clearance(x: np.ndarray, obstacles: Sequence) -> float:
        if not len(obstacles):
            return np.inf
        return float(min_signed_distance(obstacles, x[pos], 0.0, task.radius))

    def wall(x: np.ndarray) -> float:
        if task.workspace is None:
            return np.inf
        return float(task.workspace.signed_distance(x[pos], task.radius))

    controller.reset()
    x = plant.reset(task.start if x0 is None else x0, seed)
    measured = plant.obstacles()
    traj, inputs, preds, clear, wclear = [x], [], [], [clearance(x, measured)], [wall(x)]
    slack, waypoints, plans, times, deltas, judged = [], [], [], [], [], []
    margin_max, failures, relaxed, misses = 0.0, 0, 0, 0
    causes: dict = {}
    escape_steps, escapes, escaping = 0, 0, False
    no_target = np.full(2, np.nan)
    target_index = 0
    monitor = ProgressMonitor(plant.dt, stall_time if n_targets else None)
    if n_targets:
        monitor.start(x[pos], targets[0])
    termination = "max_steps"
    label = type(controller).__name__ if name is None else name
    # the bar counts targets (the step limit is a budget, not the length of the run), on a terminal only
    bar = tqdm(total=n_targets, disable=None if progress and n_targets else True,
               desc=f"{task.name}:{label}", unit="target", leave=False)
    for k in range(steps_max):
        if adaptive is not None and online is not None and k > 0:
            adaptive.set_margin(online.margin())
        target = targets[target_index] if n_targets else no_target
        observation = Observation(plant.t, x, measured, target, target_index, targets)
        t0 = time.perf_counter()
        step = controller.step(observation)
        times.append(1e3 * (time.perf_counter() - t0))
        u = step.u
        finite = bool(np.all(np.isfinite(x)))
        preds.append(predictor(x[None], u[None])[0] if predictor is not None and finite
                     else np.full(system.n_x, np.nan))
        x = plant.apply(u)
        measured = plant.obstacles()
        judged.append(bool(plant.collided()))
        traj.append(x)
        inputs.append(u)
        if online is not None:
            score = float(np.linalg.norm(x[pos] - preds[-1][pos]))
            if np.isfinite(score):
                online.update(score)
        clear.append(clearance(x, measured))
        wclear.append(wall(x))
        delta = np.asarray(step.delta, dtype=float).ravel()
        deltas.append(float(delta[0]) if delta.size else 0.0)
        margin_max = max(margin_max, float(delta.max(initial=0.0)))
        failures += Status(step.status).failed if step.failures is None else step.failures
        relaxed += step.status == Status.SOLVED_RELAXED
        if step.status == Status.FALLBACK_DEADLINE or step.deadline_cause is not None:
            misses += 1
            cause = step.deadline_cause or "unknown"
            causes[cause] = causes.get(cause, 0) + 1
        slack.append(bool(step.slack_active))
        escapes += step.escaping and not escaping
        escaping = bool(step.escaping)
        escape_steps += escaping
        waypoints.append(no_target if step.waypoint is None else step.waypoint)
        plans.append(step.plan)
        if not n_targets:
            continue
        if np.linalg.norm(x[pos] - target) <= task.tolerance:
            target_index += 1
            bar.update()
            if target_index == n_targets:
                termination = "reached"
                break
        monitor.update(x[pos], targets[target_index], target_index, waiting=bool(step.waiting))
        if monitor.stalled:
            termination = "stopped" if step.status == Status.STOP_INFINITE_MARGIN else "stalled"
            break
    bar.close()
    clear_arr, wall_arr = np.array(clear), np.array(wclear)
    collisions = _collisions(clear_arr, wall_arr)
    planned = plans and all(p is not None for p in plans)
    return RunResult(
        scenario=task.name, controller=label, confidence=float(confidence), delta=margin_max,
        dt=plant.dt, reached_all=n_targets > 0 and target_index == n_targets,
        targets_reached=target_index, steps=len(inputs),
        collision_steps=int(collisions.sum()), min_clearance=float(clear_arr.min()),
        slack_active_steps=int(np.sum(slack)), solver_failures=int(failures), step_ms=times,
        trajectory=np.array(traj), inputs=np.array(inputs).reshape(-1, system.n_u),
        predictions=np.array(preds).reshape(-1, system.n_x), clearance=clear_arr,
        workspace_clearance=wall_arr, slack_active=np.array(slack, dtype=bool),
        waypoints=np.array(waypoints, dtype=float).reshape(-1, 2),
        plans=np.array(plans, dtype=float) if planned else np.zeros((0, 1, 2)),
        targets=targets.copy(), deltas=np.array(deltas),
        plant_collided=np.array(judged, dtype=bool), termination=termination,
        steps_without_progress=monitor.steps_without_progress,
        max_steps_without_progress=monitor.max_steps_without_progress, relaxed_steps=int(relaxed),
        deadline_misses=int(misses), deadline_causes=causes, waiting_steps=monitor.waiting_steps,
        escape_steps=int(escape_steps), escapes=int(escapes))
