"""What the robot moves in: systems, obstacle kinds, scenarios and plants.

Modules: systems, obstacles, scenario, plant, footprint, lidar, occupancy.
"""
from .systems import (ENTRY_POINT_GROUP, KinematicBicycle, System, Unicycle, UnknownDynamicsError, layout_mismatch,
                      make_system, named_limits, register_system, steering_radius, system_class,
                      system_from_description, system_names, system_parameters, unregister_system)
from .obstacles import (Circle, INERT_AT, KindGroup, OBSTACLE_ENTRY_POINTS, Obstacle, ObstacleKind, ObstacleSet,
                        Polygon, Slots, Wall, Workspace, anchor_points, check_slots, is_registered, kind_index,
                        merge_slots, min_signed_distance, obstacle_from_dict, obstacle_kind, obstacle_kind_names,
                        register_obstacle_kind, travel, unregister_obstacle_kind)
from .scenario import (CAR_NOISE, DENSE_LAYOUTS, Disturbance, Scenario, ScenarioError, dense_scenario,
                       example_path, list_examples, load_scenario, noisy_car_scenario, parse_scenario,
                       random_scenario, with_system)
from .plant import (SystemPlant, snapshot)
from .footprint import (Footprint, disc_centres)
from .lidar import (Lidar, RING_POINTS, ray_segment_ranges)
from .occupancy import (MAX_MAP_BYTES, MAX_MAP_CELLS, MAX_MAP_YAML_BYTES, MapPlant, OccupancyMap, map_from_dict,
                        read_map_yaml)

__all__ = ['ENTRY_POINT_GROUP', 'KinematicBicycle', 'System', 'Unicycle', 'UnknownDynamicsError',
           'layout_mismatch', 'make_system', 'named_limits', 'register_system', 'steering_radius',
           'system_class', 'system_from_description', 'system_names', 'system_parameters',
           'unregister_system', 'Circle', 'INERT_AT', 'KindGroup', 'OBSTACLE_ENTRY_POINTS', 'Obstacle',
           'ObstacleKind', 'ObstacleSet', 'Polygon', 'Slots', 'Wall', 'Workspace', 'anchor_points',
           'check_slots', 'is_registered', 'kind_index', 'merge_slots', 'min_signed_distance',
           'obstacle_from_dict', 'obstacle_kind', 'obstacle_kind_names', 'register_obstacle_kind', 'travel',
           'unregister_obstacle_kind', 'CAR_NOISE', 'DENSE_LAYOUTS', 'Disturbance', 'Scenario',
           'ScenarioError', 'dense_scenario', 'example_path', 'list_examples', 'load_scenario',
           'noisy_car_scenario', 'parse_scenario', 'random_scenario', 'with_system', 'SystemPlant',
           'snapshot', 'Footprint', 'disc_centres', 'Lidar', 'RING_POINTS', 'ray_segment_ranges',
           'MAX_MAP_BYTES', 'MAX_MAP_CELLS', 'MAX_MAP_YAML_BYTES', 'MapPlant', 'OccupancyMap',
           'map_from_dict', 'read_map_yaml']
