"""Progress of a closed-loop run toward its targets, and why the run ended.

A robot wedged beside an obstacle can stand still for thousands of steps with no collision, no
slack and no solver failure: nothing in the per-step records says it is stuck. ``ProgressMonitor``
watches the true position and counts the steps without progress, where progress is any of

* a target reached (the current target changes);
* the distance to the current target below its best so far by ``distance_tol``;
* the position farther than ``radius`` from where the last progress happened (the robot goes
  somewhere new: a detour around a trap that first leads away from the target is progress).

A run whose count reaches ``stall_time`` seconds ends there. ``termination`` names why a run
ended, one of ``TERMINATIONS``:

* ``reached``: every target reached;
* ``stalled``: no progress for ``stall_time`` while the controller kept commanding motion or
  standing still on its own (a deadlock); steps the controller spends waiting for a moving
  obstacle to pass (``ControlStep.waiting``) do not count;
* ``stopped``: no progress for ``stall_time`` while the controller deliberately commanded the stop
  (an infinite conformal margin, i.e. the adaptive level asked for no risk at all);
* ``max_steps``: the step budget ran out while the robot was still making progress.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

__all__ = ["TERMINATIONS", "ProgressMonitor"]

TERMINATIONS = ("reached", "max_steps", "stalled", "stopped")


class ProgressMonitor:
    """Counts the control steps without progress (see the module docstring).

    ``stall_time`` in seconds (None: never ends a run); ``distance_tol`` and ``radius`` in metres.
    """

    def __init__(self, dt: float, stall_time: Optional[float] = 10.0, distance_tol: float = 0.05,
                 radius: float = 0.25):
        if stall_time is not None and not (math.isfinite(stall_time) and stall_time > 0):
            raise ValueError(f"stall_time must be a number of seconds > 0 or None, got {stall_time!r}")
        self.stall_steps = None if stall_time is None else max(1, math.ceil(stall_time / dt - 1e-9))
        self.distance_tol = float(distance_tol)
        self.radius = float(radius)
        self.steps_without_progress = 0
        self.max_steps_without_progress = 0
        self.waiting_steps = 0
        self._anchor: Optional[np.ndarray] = None
        self._best = math.inf
        self._target = -1

    def _progress(self, position: np.ndarray, distance: float, target_index: int) -> None:
        self._anchor, self._best, self._target = position.copy(), distance, target_index
        self.steps_without_progress = 0

    def update(self, position, target, target_index: int, waiting: bool = False) -> int:
        """Record the true ``position`` after a step, with the current ``target`` (2,) and its
        index; returns the steps without progress so far. A step ``waiting`` (the controller
        waits for a moving obstacle to pass, ``ControlStep.waiting``) resets the count on
        progress as any other, but is not counted as a step without progress: it is counted in
        ``waiting_steps``."""
        px, py = float(position[0]), float(position[1])   # floats: called every control step
        distance = math.hypot(px - float(target[0]), py - float(target[1]))
        self.waiting_steps += bool(waiting)
        anchor = self._anchor
        if (target_index != self._target or distance < self._best - self.distance_tol
                or anchor is None or math.hypot(px - anchor[0], py - anchor[1]) > self.radius):
            self._progress(np.array([px, py]), distance, target_index)
        elif not waiting:
            self.steps_without_progress += 1
        self.max_steps_without_progress = max(self.max_steps_without_progress,
                                              self.steps_without_progress)
        return self.steps_without_progress

    def start(self, position, target) -> None:
        """The run's start: the reference point of the first progress test."""
        p = np.asarray(position, dtype=float)
        self._progress(p, float(np.linalg.norm(p - np.asarray(target, dtype=float))), 0)
        self.max_steps_without_progress = 0

    @property
    def stalled(self) -> bool:
        """True once the steps without progress reach ``stall_time``."""
        return self.stall_steps is not None and self.steps_without_progress >= self.stall_steps
