"""``SystemPlant``: a system with known equations as the plant of the closed loop (``kcpmpc.core.protocols.Plant``).

The closed loop, data collection and calibration talk to a plant, never to the equations. This one
simulates a ``System``'s true step with Gaussian noise on the applied input and on the state (the
scenario's disturbance), and moves the scenario's obstacles with their motion model. A simulator
whose equations kcpmpc does not know, or a robot driver, is another plant with the same methods.
"""
from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np

from .obstacles import Obstacle
from .systems import System, UnknownDynamicsError

__all__ = ["SystemPlant", "snapshot"]


def snapshot(obstacle: Obstacle, t: float) -> Obstacle:
    """The obstacle as measured at time t: its geometry where it is, its velocity as it moves now,
    no motion model (``at(0)`` is the present). A static obstacle is its own snapshot."""
    if not obstacle.moving:
        return obstacle
    now = obstacle.at(t)
    now.velocity = np.asarray(obstacle.velocity_at(float(t)), dtype=float).reshape(2)
    return now


class SystemPlant:
    """A ``System`` simulated by its own step: x+ = f(x, u + w_u) + w_x, w ~ N(0, diag(std^2)).

    ``obstacles`` move with their motion model (``Obstacle.displacement``); ``obstacles()``
    returns their snapshots at the plant's time. ``collided()`` is always False: kcpmpc judges
    collisions itself from the exact signed distances.
    """

    def __init__(self, system: System, obstacles: Sequence[Obstacle] = (),
                 process_std: Optional[Sequence[float]] = None,
                 input_std: Optional[Sequence[float]] = None,
                 start: Optional[Sequence[float]] = None):
        if not system.has_dynamics:
            raise UnknownDynamicsError(
                f"system {system.name!r} has no known equations: it runs on a plant that simulates "
                f"or drives it (a Plant), not on kcpmpc's SystemPlant")
        self.system = system
        self.dt = system.dt
        self._obstacles = list(obstacles)
        self._process_std = None if process_std is None else np.asarray(process_std, dtype=float)
        self._input_std = None if input_std is None else np.asarray(input_std, dtype=float)
        self._start = None if start is None else np.asarray(start, dtype=float)
        self._x: Optional[np.ndarray] = None
        self._k = 0
        self._rng = np.random.default_rng(0)

    @classmethod
    def from_scenario(cls, scenario) -> "SystemPlant":
        """The plant of a scenario: its system, obstacles, disturbance and start."""
        d = scenario.disturbance
        return cls(scenario.system, scenario.obstacles, d.process_std, d.input_std, scenario.start)

    @property
    def t(self) -> float:
        return self._k * self.dt

    def reset(self, x0: Optional[np.ndarray] = None, seed=None) -> np.ndarray:
        """Put the plant at ``x0`` (else its start) at time 0. ``seed`` is a seed or a numpy
        ``Generator`` (used as is: its draws interleave with the caller's)."""
        x0 = self._start if x0 is None else x0
        if x0 is None:
            raise ValueError("SystemPlant.reset: needs a state (no start was given)")
        x = np.asarray(x0, dtype=float)
        if x.shape != (self.system.n_x,):
            raise ValueError(f"SystemPlant.reset: the state must have shape ({self.system.n_x},), "
                             f"got {x.shape}")
        self._x = x.copy()
        self._k = 0
        self._rng = np.random.default_rng(seed)
        return self._x.copy()

    def apply(self, u: np.ndarray) -> np.ndarray:
        if self._x is None:
            raise ValueError("SystemPlant.apply: call reset first")
        applied = np.asarray(u, dtype=float)
        if self._input_std is not None:
            applied = applied + self._rng.normal(size=self.system.n_u) * self._input_std
        x = self.system.step(self._x, applied)
        if self._process_std is not None:
            x = x + self._rng.normal(size=self.system.n_x) * self._process_std
        self._x = x
        self._k += 1
        return x.copy()

    def obstacles(self) -> List[Obstacle]:
        t = self.t
        return [snapshot(ob, t) for ob in self._obstacles]

    def collided(self) -> bool:
        return False
