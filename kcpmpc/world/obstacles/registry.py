"""The registry of obstacle kinds: by ``shape`` name, and by the ``kcpmpc.obstacles`` entry point
group (an installed package declares ``name = "module:Class"``; loaded when the name is asked
for, as systems are in ``kcpmpc.world.systems``)."""
from __future__ import annotations

from typing import Any, Dict, List, Type

from ...core import entry_point_label, entry_points, load_entry_point, show
from .base import Obstacle
from .circle import Circle
from .polygon import Polygon
from .wall import Wall

__all__ = ["OBSTACLE_ENTRY_POINTS", "register_obstacle_kind", "unregister_obstacle_kind",
           "obstacle_kind", "obstacle_kind_names", "obstacle_from_dict", "is_registered"]

OBSTACLE_ENTRY_POINTS = "kcpmpc.obstacles"
_KINDS: Dict[str, Type[Obstacle]] = {cls.shape: cls for cls in (Circle, Polygon, Wall)}
_BUILT_IN = dict(_KINDS)


def register_obstacle_kind(cls: Type[Obstacle], replace: bool = False) -> Type[Obstacle]:
    """Make ``cls`` (an ``Obstacle`` subclass) known by its ``shape`` to scenario files, the MPC
    and the rest. Registering another class under a taken name needs ``replace=True``.
    Returns ``cls`` (usable as a class decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Obstacle)) or cls is Obstacle:
        raise ValueError(f"register_obstacle_kind: needs a subclass of kcpmpc.world.obstacles.Obstacle, "
                         f"got {cls!r}")
    name = cls.shape
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"register_obstacle_kind({cls.__name__}): shape must be a name, got {name!r}")
    old = _KINDS.get(name)
    if old is not None and old is not cls and not replace:
        raise ValueError(f"obstacle kind {name!r} is already registered ({old.__module__}."
                         f"{old.__qualname__}); pass replace=True to replace it")
    _KINDS[name] = cls
    return cls


def unregister_obstacle_kind(name: str) -> None:
    """Forget a registered kind (a built-in one is restored, not removed)."""
    if name in _BUILT_IN:
        _KINDS[name] = _BUILT_IN[name]
    else:
        _KINDS.pop(name, None)


def _load_entry_point(ep: Any) -> Type[Obstacle]:
    where = entry_point_label(ep)
    cls = load_entry_point(ep)
    if getattr(cls, "shape", None) != ep.name:
        raise ValueError(f"the {where} is not a usable obstacle kind: its shape is "
                         f"{getattr(cls, 'shape', None)!r}")
    try:
        return register_obstacle_kind(cls)
    except ValueError as exc:
        raise ValueError(f"the {where} is not a usable obstacle kind: {exc}") from None


def is_registered(obstacle: Any) -> bool:
    """Whether the obstacle's class is the registered kind of its shape (not a subclass that
    overrides some of it): only then is it stacked with its kind's vectorised maths
    (``ObstacleSet``, the MPC's slots, the reference generator's screening)."""
    cls = type(obstacle)
    return cls is _KINDS.get(getattr(cls, "shape", None))  # type: ignore[arg-type]


def obstacle_kind_names() -> List[str]:
    """Names of the registered kinds and of those installed packages declare (not loaded)."""
    return sorted(set(_KINDS) | {ep.name for ep in entry_points(OBSTACLE_ENTRY_POINTS)})


def obstacle_kind(name: str) -> Type[Obstacle]:
    """The class of a kind by its shape name: registered, else an installed package's entry point."""
    if name in _KINDS:
        return _KINDS[name]
    for ep in entry_points(OBSTACLE_ENTRY_POINTS):
        if ep.name == name:
            return _load_entry_point(ep)
    raise ValueError(f"unknown obstacle kind {name!r}; known: {', '.join(obstacle_kind_names())}")


def obstacle_from_dict(d: Any) -> Obstacle:
    """Build an obstacle from a scenario-format object, by its ``shape``; bad input raises
    ValueError "key: problem"."""
    if not isinstance(d, dict):
        raise ValueError(f"must be an object, got {show(d)}")
    shape = d.get("shape")
    if isinstance(shape, str) and shape in _KINDS:  # registered: no entry point scan
        return _KINDS[shape].from_dict(d)
    names = obstacle_kind_names()
    if not isinstance(shape, str) or shape not in names:
        choices = ", ".join(repr(n) for n in names[:-1]) + f" or {names[-1]!r}"
        raise ValueError(f"shape: must be {choices}, got {show(shape)}")
    return obstacle_kind(shape).from_dict(d)
