"""Many obstacles stacked by kind, and the MPC's slots (``Slots``: kind -> (count, size))."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Iterable, List, Mapping, Sequence, Tuple, Type

import numpy as np

from ...core import check_number
from .base import Obstacle, as_points, travel
from .registry import is_registered

__all__ = ["ObstacleSet", "KindGroup", "Slots", "check_slots", "merge_slots", "min_signed_distance", "kind_index",
           "anchor_points"]

#: the MPC's obstacle slots: a kind's shape name -> (slots, slot size), the size the kind's
#: ``slot_size`` key (a polygon's edge count, a wall's segment count; 0 for a circle)
Slots = Dict[str, Tuple[int, int]]


def check_slots(name: str, value: Any) -> Slots:
    """``value`` as ``Slots``: a mapping of kind names to (count, size) pairs of integers >= 0."""
    if not isinstance(value, Mapping):
        raise ValueError(f"{name}: must be a mapping of obstacle kinds to (count, size), got {value!r}")
    out: Slots = {}
    for kind, pair in value.items():
        if not isinstance(kind, str):
            raise ValueError(f"{name}: keys must be obstacle kind names, got {kind!r}")
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise ValueError(f"{name}[{kind!r}]: must be (count, size), got {pair!r}")
        out[kind] = (int(check_number(f"{name}[{kind!r}] count", pair[0], integer=True, at_least=0)),
                     int(check_number(f"{name}[{kind!r}] size", pair[1], integer=True, at_least=0)))
    return out


def merge_slots(*slots: Mapping[str, Tuple[int, int]]) -> Slots:
    """The slots that fit each of ``slots``: per kind the largest count and the largest size."""
    out: Slots = {}
    for s in slots:
        for kind, (count, size) in s.items():
            old = out.get(kind, (0, 0))
            out[kind] = (max(old[0], int(count)), max(old[1], int(size)))
    return dict(sorted(out.items()))


def kind_index(obstacles: Sequence[Obstacle]) -> Tuple[Dict[Type[Obstacle], np.ndarray], List[int]]:
    """The positions of ``obstacles`` per registered kind (in list order), and the positions of
    the others (subclasses that are not registered kinds); anything not an ``Obstacle`` is refused."""
    by_type: Dict[type, List[int]] = {}
    for i, ob in enumerate(obstacles):   # grouped by class, then each class checked once
        by_type.setdefault(type(ob), []).append(i)
    by_kind: Dict[Type[Obstacle], np.ndarray] = {}
    others: List[int] = []
    for cls, index in by_type.items():
        if not issubclass(cls, Obstacle):
            raise ValueError(f"obstacles[{index[0]}]: must be an Obstacle, got {cls.__name__}")
        if is_registered(obstacles[index[0]]):   # a property of the class
            by_kind[cls] = np.array(index, dtype=int)
        else:
            others += index
    return by_kind, sorted(others)


def anchor_points(obstacles: Sequence[Obstacle]) -> np.ndarray:
    """The obstacles' ``anchor`` points stacked (M, 2) (the kind's ``anchors`` when they are all
    of one kind)."""
    kinds = {type(o) for o in obstacles}
    if len(kinds) == 1:
        return kinds.pop().anchors(obstacles)
    return np.array([o.anchor for o in obstacles], dtype=float).reshape(-1, 2)


@dataclass(frozen=True)
class KindGroup:
    """The obstacles of one kind in an ``ObstacleSet``, stacked: their positions in the set
    (``index``), the common slot ``size``, their parameters (M, kind.param_count(size)), anchors
    (M, 2), velocities (M, 2) and reversal periods (M,)."""

    kind: Type[Obstacle]
    index: np.ndarray
    size: int
    params: np.ndarray
    anchors: np.ndarray
    velocity: np.ndarray
    period: np.ndarray

    def offsets(self, t: Any, lead: Any = 0.0) -> np.ndarray:
        """Displacements (..., M, 2): at time t, plus ``lead`` seconds of measured velocity."""
        s, sign = travel(t, self.period)
        return s[..., None] * self.velocity + np.asarray(lead)[..., None, None] * (sign[..., None] * self.velocity)


class ObstacleSet:
    """A fixed list of obstacles stacked by kind (each kind's parameters padded to a common slot
    size) so per-step queries are one numpy call per kind.

    Build it once per run and query it every control step (``min_signed_distance``,
    ``predicted_offsets``); the module function ``min_signed_distance`` accepts a plain list too
    (and builds one on the fly). Obstacles whose class is not a registered kind (a subclass that
    overrides its motion or distance) are kept apart (``others``) and evaluated one by one.
    """

    def __init__(self, obstacles: Iterable[Obstacle]):
        self.obstacles = list(obstacles)
        by_kind, self.others = kind_index(self.obstacles)
        self.velocities = np.array([o.velocity for o in self.obstacles], dtype=float).reshape(-1, 2)
        self.periods = np.array([o.period for o in self.obstacles], dtype=float)
        self.groups: List[KindGroup] = []
        for kind in sorted(by_kind, key=lambda k: k.shape):
            idx = by_kind[kind]
            members = [self.obstacles[i] for i in idx]
            size = max(o.slot_size for o in members)
            self.groups.append(KindGroup(kind, idx, size, kind.stack(members, size), anchor_points(members),
                                         self.velocities[idx], self.periods[idx]))
        names = [g.kind.shape for g in self.groups]
        if len(set(names)) != len(names):
            raise ValueError(f"obstacles: two kinds share the shape name {names!r}")

    def __len__(self) -> int:
        return len(self.obstacles)

    @property
    def reference_points(self) -> np.ndarray:
        """Every obstacle's ``reference_point`` (M, 2), in order."""
        return np.array([o.reference_point for o in self.obstacles], dtype=float).reshape(-1, 2)

    def slots(self, most: int = 2 ** 31) -> Slots:
        """Per kind (count, size) of these obstacles, the count at most ``most``."""
        return {g.kind.shape: (min(len(g.index), most), g.size) for g in self.groups}

    def predicted_offsets(self, t: float, lead: Any) -> np.ndarray:
        """Displacements (K, M, 2) from the initial positions, in obstacle order, predicted
        ``lead`` (K,) seconds ahead of time t with the velocity measured at t (constant over the
        horizon, as the controller sees it): displacement(t) + lead * velocity_at(t)."""
        s, sign = travel(float(t), self.periods)
        now = s[:, None] * self.velocities
        return now + np.asarray(lead, dtype=float)[:, None, None] * (sign[:, None] * self.velocities)

    def min_signed_distance(self, p: Any, t: Any = 0.0, radius: float = 0.0) -> Any:
        """Smallest signed distance from p ((2,) or (K, 2)) to any obstacle at time t; +inf for none.

        ``t`` is a scalar or one time per point.
        """
        p, single = as_points(p)
        best = np.full(p.shape[:-1], np.inf)
        t = np.asarray(t, dtype=float)[..., None]  # broadcast against the obstacle axis
        for g in self.groups:
            rel = p[..., None, :] - (g.anchors + g.offsets(t))
            best = np.minimum(best, g.kind.stacked_distance(rel, g.params, g.size).min(axis=-1))
        for i in self.others:
            best = np.minimum(best, self.obstacles[i].signed_distance(p, t[..., 0]))
        best = best - radius
        return float(best) if single else best


def _as_set(obstacles: Any) -> ObstacleSet:
    return obstacles if isinstance(obstacles, ObstacleSet) else ObstacleSet(obstacles)


def min_signed_distance(obstacles: Any, p: Any, t: Any = 0.0, radius: float = 0.0) -> Any:
    """min over obstacles of signed_distance(p, t, radius); +inf with no obstacles. Vectorised over p.

    ``obstacles`` is a list of ``Obstacle`` or an ``ObstacleSet`` (faster when reused).
    """
    return _as_set(obstacles).min_signed_distance(p, t, radius)
