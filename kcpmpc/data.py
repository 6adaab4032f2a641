"""Recorded trajectories (x, u, x+): random excitation for learning, any controller for calibration.

Data are kept as episodes, because episodes, not single transitions, are the exchangeable unit for
the train/validation split and for conformal calibration (Algorithm 1, line 3 of the paper).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from .plant import SystemPlant
from .protocols import Plant
from .systems import System

__all__ = ["Trajectories", "collect_random", "collect_closed_loop", "check_finite"]


def check_finite(name: str, array, ndim: int | None = None, width: int | None = None) -> np.ndarray:
    """``check_array``-style validation: a float array, finite, of the expected rank and width."""
    try:
        a = np.asarray(array, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric, got {type(array).__name__}") from None
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-dimensional, got shape {a.shape}")
    if width is not None and (a.ndim == 0 or a.shape[-1] != width):
        raise ValueError(f"{name} must have {width} columns, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


@dataclass
class Trajectories:
    """Episodes of states ``states[i]`` (T_i + 1, n_x) and inputs ``inputs[i]`` (T_i, n_u)."""

    states: List[np.ndarray] = field(default_factory=list)
    inputs: List[np.ndarray] = field(default_factory=list)

    def __post_init__(self):
        if len(self.states) != len(self.inputs):
            raise ValueError("states and inputs must hold the same number of episodes")
        for i, (x, u) in enumerate(zip(self.states, self.inputs)):
            if len(x) != len(u) + 1:
                raise ValueError(f"episode {i}: needs one more state than inputs, got {len(x)} and {len(u)}")

    @property
    def n_episodes(self) -> int:
        return len(self.states)

    @property
    def n_samples(self) -> int:
        return int(sum(len(u) for u in self.inputs))

    def append(self, states: np.ndarray, inputs: np.ndarray) -> None:
        self.states.append(np.asarray(states, dtype=float))
        self.inputs.append(np.asarray(inputs, dtype=float))

    def pairs(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All transitions stacked: X (n, n_x), U (n, n_u), X_next (n, n_x)."""
        if not self.states:
            raise ValueError("no episodes recorded")
        X = np.concatenate([x[:-1] for x in self.states])
        U = np.concatenate(self.inputs)
        Xn = np.concatenate([x[1:] for x in self.states])
        return X, U, Xn

    def windows(self, length: int) -> Tuple[np.ndarray, np.ndarray]:
        """All windows of ``length`` steps: states (K, length + 1, n_x), inputs (K, length, n_u)."""
        xs, us = [], []
        for x, u in zip(self.states, self.inputs):
            for s in range(len(u) - length + 1):
                xs.append(x[s:s + length + 1])
                us.append(u[s:s + length])
        if not xs:
            raise ValueError(f"no episode is {length} steps long")
        return np.stack(xs), np.stack(us)

    def split(self, validation_fraction: float = 0.2, seed: int = 0) -> Tuple["Trajectories", "Trajectories"]:
        """Split by episode (never inside one), seeded."""
        if not 0.0 < validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in (0, 1), got {validation_fraction}")
        if self.n_episodes < 2:
            raise ValueError("need at least two episodes to split")
        order = np.random.default_rng(seed).permutation(self.n_episodes)
        n_val = min(max(1, int(round(validation_fraction * self.n_episodes))), self.n_episodes - 1)
        pick = lambda idx: Trajectories([self.states[i] for i in idx], [self.inputs[i] for i in idx])
        return pick(sorted(order[n_val:])), pick(sorted(order[:n_val]))

    def save(self, path: str | Path) -> None:
        arrays = {f"x{i}": x for i, x in enumerate(self.states)}
        arrays.update({f"u{i}": u for i, u in enumerate(self.inputs)})
        np.savez_compressed(path, n_episodes=self.n_episodes, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "Trajectories":
        with np.load(path) as f:
            n = int(f["n_episodes"])
            return cls([f[f"x{i}"] for i in range(n)], [f[f"u{i}"] for i in range(n)])


def collect_random(system: System, n_episodes: int = 100, steps: int = 50, seed: int = 0,
                   hold: Tuple[int, int] = (1, 5), state_lower: Sequence[float] | None = None,
                   state_upper: Sequence[float] | None = None,
                   process_std: Sequence[float] | None = None,
                   input_std: Sequence[float] | None = None,
                   plant: Optional[Plant] = None) -> Trajectories:
    """Random excitation: initial states uniform in a box (default the system's sample box),
    inputs uniform in the bounds, each held for a random number of steps in ``hold`` (zero-order
    hold excites the slow modes too), applied to ``plant`` (default a ``SystemPlant`` of the
    system with the given noise). The plant is reset with this function's generator, so its
    noise draws interleave with the excitation's: one seed gives the whole data set."""
    if n_episodes < 1 or steps < 1:
        raise ValueError(f"n_episodes and steps must be >= 1, got {n_episodes} and {steps}")
    if hold[0] < 1 or hold[1] < hold[0]:
        raise ValueError(f"hold must be (min, max) with 1 <= min <= max, got {hold}")
    box = [system.sample_lower if state_lower is None else state_lower,
           system.sample_upper if state_upper is None else state_upper]
    if box[0] is None or box[1] is None:
        raise ValueError(f"system {system.name!r} has no box of initial states (sample_lower, "
                         f"sample_upper): pass state_lower and state_upper")
    lo, hi = (np.asarray(b, dtype=float) for b in box)
    if lo.shape != (system.n_x,) or hi.shape != (system.n_x,) or np.any(lo > hi):
        raise ValueError(f"state box must be two vectors of {system.n_x} with lower <= upper")
    if plant is None:
        plant = SystemPlant(system, process_std=process_std, input_std=input_std)
    rng = np.random.default_rng(seed)
    data = Trajectories()
    for _ in range(n_episodes):
        x = plant.reset(rng.uniform(lo, hi), seed=rng)
        xs, us = [x], []
        u, left = None, 0
        for _k in range(steps):
            if left == 0:
                u = rng.uniform(system.u_lower, system.u_upper)
                left = int(rng.integers(hold[0], hold[1] + 1))
            left -= 1
            x = plant.apply(u)
            xs.append(x)
            us.append(u.copy())
        data.append(np.array(xs), np.array(us))
    return data


Controller = Callable[[np.ndarray, int], np.ndarray]


def collect_closed_loop(system: System, controller: Controller, initial_states: Sequence[np.ndarray],
                        steps: int, seed: int = 0, process_std: Sequence[float] | None = None,
                        input_std: Sequence[float] | None = None,
                        plant: Optional[Plant] = None) -> Trajectories:
    """Run ``controller(x, k) -> u`` from each initial state on ``plant`` (default a
    ``SystemPlant`` of the system with the given noise) and record it.

    This is the deployment-like data of Algorithm 1, line 3: the recorded input is the commanded
    one (clipped to the bounds), the noise acts on the plant only.
    """
    if plant is None:
        plant = SystemPlant(system, process_std=process_std, input_std=input_std)
    rng = np.random.default_rng(seed)
    data = Trajectories()
    for x0 in initial_states:
        x = plant.reset(check_finite("initial state", x0, ndim=1, width=system.n_x), seed=rng)
        xs, us = [x], []
        for k in range(steps):
            u = system.clip_input(np.asarray(controller(x, k), dtype=float))
            x = plant.apply(u)
            xs.append(x)
            us.append(u)
        data.append(np.array(xs), np.array(us))
    return data
