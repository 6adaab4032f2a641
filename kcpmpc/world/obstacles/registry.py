"""The registry of obstacle kinds: by ``shape`` name, and by the ``kcpmpc.obstacles`` entry point
group (an installed package declares ``name = "module:Class"``; loaded when the name is asked
for, as systems are in ``kcpmpc.world.systems``)."""
from __future__ import annotations

from typing import Any, List, Type

from ...core import Registry, show
from .base import Obstacle
from .circle import Circle
from .polygon import Polygon
from .wall import Wall

__all__ = ["OBSTACLE_ENTRY_POINTS", "register_obstacle_kind", "unregister_obstacle_kind",
           "obstacle_kind", "obstacle_kind_names", "obstacle_from_dict", "is_registered"]

OBSTACLE_ENTRY_POINTS = "kcpmpc.obstacles"
def _check_kind(name: str, cls: Any) -> Type[Obstacle]:
    if not (isinstance(cls, type) and issubclass(cls, Obstacle)) or cls is Obstacle:
        raise ValueError(f"register_obstacle_kind: needs a subclass of kcpmpc.world.obstacles.Obstacle, "
                         f"got {cls!r}")
    if not isinstance(cls.shape, str) or not cls.shape.isidentifier():
        raise ValueError(f"register_obstacle_kind({cls.__name__}): shape must be a name, got {cls.shape!r}")
    if cls.shape != name:
        raise ValueError(f"its shape is {cls.shape!r}")
    return cls


#: the obstacle kinds by shape name (``kcpmpc.core.Registry``)
_KINDS: Registry[Type[Obstacle]] = Registry("obstacle kind", {cls.shape: cls for cls in (Circle, Polygon, Wall)},
                                            OBSTACLE_ENTRY_POINTS, check=_check_kind)


def register_obstacle_kind(cls: Type[Obstacle], replace: bool = False) -> Type[Obstacle]:
    """Make ``cls`` (an ``Obstacle`` subclass) known by its ``shape`` to scenario files, the MPC
    and the rest. Registering another class under a taken name needs ``replace=True``.
    Returns ``cls`` (usable as a class decorator)."""
    return _KINDS.register(getattr(cls, "shape", None), cls, replace)  # type: ignore[arg-type]


def unregister_obstacle_kind(name: str) -> None:
    """Forget a registered kind (a built-in one is restored, not removed)."""
    _KINDS.unregister(name)


def is_registered(obstacle: Any) -> bool:
    """Whether the obstacle's class is the registered kind of its shape (not a subclass that
    overrides some of it): only then is it stacked with its kind's vectorised maths
    (``ObstacleSet``, the MPC's slots, the reference generator's screening)."""
    cls = type(obstacle)
    shape = getattr(cls, "shape", None)
    return isinstance(shape, str) and shape in _KINDS and cls is _KINDS.get(shape)


def obstacle_kind_names() -> List[str]:
    """Names of the registered kinds and of those installed packages declare (not loaded)."""
    return sorted(_KINDS.names())


def obstacle_kind(name: str) -> Type[Obstacle]:
    """The class of a kind by its shape name: registered, else an installed package's entry point."""
    return _KINDS.get(name)


def obstacle_from_dict(d: Any) -> Obstacle:
    """Build an obstacle from a scenario-format object, by its ``shape``; bad input raises
    ValueError "key: problem"."""
    if not isinstance(d, dict):
        raise ValueError(f"must be an object, got {show(d)}")
    shape = d.get("shape")
    if isinstance(shape, str) and shape in _KINDS:  # registered: no entry point scan
        return _KINDS.get(shape).from_dict(d)
    names = obstacle_kind_names()
    if not isinstance(shape, str) or shape not in names:
        choices = ", ".join(repr(n) for n in names[:-1]) + f" or {names[-1]!r}"
        raise ValueError(f"shape: must be {choices}, got {show(shape)}")
    return obstacle_kind(shape).from_dict(d)
