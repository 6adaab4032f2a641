"""What the robot moves in: systems, obstacle kinds, scenarios and plants.

Modules: systems, obstacles, scenario, plant, lidar, occupancy.
"""
from .systems import (ENTRY_POINT_GROUP, KinematicBicycle, System, Unicycle, UnknownDynamicsError, layout_mismatch,
                      make_system, register_system, steering_radius, system_class, system_from_description,
                      system_names)
from .obstacles import (Circle, INERT_AT, KindGroup, OBSTACLE_ENTRY_POINTS, Obstacle, ObstacleKind, ObstacleSet,
                        Polygon, Slots, Wall, Workspace, check_slots, is_registered, merge_slots,
                        min_signed_distance, obstacle_from_dict, obstacle_kind, obstacle_kind_names,
                        register_obstacle_kind, travel, unregister_obstacle_kind)
from .scenario import (DENSE_LAYOUTS, Disturbance, Scenario, ScenarioError, dense_scenario, example_path,
                       list_examples, load_scenario, parse_scenario, random_scenario)
from .plant import (SystemPlant, snapshot)
from .lidar import (Lidar, RING_POINTS)
from .occupancy import (MAX_MAP_BYTES, MAX_MAP_CELLS, MapPlant, OccupancyMap, map_from_dict, read_map_yaml)

__all__ = ['ENTRY_POINT_GROUP', 'KinematicBicycle', 'System', 'Unicycle', 'UnknownDynamicsError',
           'layout_mismatch', 'make_system', 'register_system', 'steering_radius', 'system_class',
           'system_from_description', 'system_names', 'Circle', 'INERT_AT', 'KindGroup',
           'OBSTACLE_ENTRY_POINTS', 'Obstacle', 'ObstacleKind', 'ObstacleSet', 'Polygon', 'Slots', 'Wall',
           'Workspace', 'check_slots', 'is_registered', 'merge_slots', 'min_signed_distance',
           'obstacle_from_dict', 'obstacle_kind', 'obstacle_kind_names', 'register_obstacle_kind', 'travel',
           'unregister_obstacle_kind', 'DENSE_LAYOUTS', 'Disturbance', 'Scenario', 'ScenarioError',
           'dense_scenario', 'example_path', 'list_examples', 'load_scenario', 'parse_scenario',
           'random_scenario', 'SystemPlant', 'snapshot', 'Lidar', 'RING_POINTS',
           'OccupancyMap', 'MapPlant', 'read_map_yaml', 'map_from_dict', 'MAX_MAP_BYTES', 'MAX_MAP_CELLS']
