"""Obstacles and the workspace: exact signed distances and the half-spaces that convexify them.

One class per kind of obstacle (``Circle``, ``Polygon``, ``Wall``, or a user's subclass of
``Obstacle`` registered with ``register_obstacle_kind`` or the ``kcpmpc.obstacles`` entry point
group) carries all of its maths: see ``kcpmpc.world.obstacles.base`` for the API. ``ObstacleSet``
stacks many obstacles by kind; ``Slots`` are the MPC's obstacle slots per kind.
"""
from .base import INERT_AT, Obstacle, ObstacleKind, travel
from .circle import Circle
from .obstacle_set import (KindGroup, ObstacleSet, Slots, anchor_points, check_slots, kind_index, merge_slots,
                           min_signed_distance)
from .polygon import Polygon
from .registry import (OBSTACLE_ENTRY_POINTS, is_registered, obstacle_from_dict, obstacle_kind, obstacle_kind_names,
                       register_obstacle_kind, unregister_obstacle_kind)
from .wall import Wall
from .workspace import Workspace

__all__ = ["Obstacle", "ObstacleKind", "Circle", "Polygon", "Wall", "Workspace", "ObstacleSet",
           "KindGroup", "Slots", "check_slots", "merge_slots", "obstacle_from_dict",
           "min_signed_distance", "register_obstacle_kind", "unregister_obstacle_kind",
           "obstacle_kind", "obstacle_kind_names", "is_registered", "OBSTACLE_ENTRY_POINTS", "INERT_AT", "travel",
           "kind_index", "anchor_points"]
