"""Other simulators: IR-SIM worlds, PyBullet robots, their plants and behaviours.

Modules: irsim, irsim_run, irsim_tracks, bullet, bullet_run.
"""
from .irsim import (IRSimError, IRSimPlant, IRSimSystem, IRSimWorld, KINEMATICS, irsim_system, is_world,
                    list_worlds, load_world, random_world_spec, record_data, replayed_obstacles, require_irsim,
                    world_from_dict, world_path)
from .irsim_run import (ALL_CONTROLLERS, IRSimBehaviour, PEERS, SCAN_MAP_RESOLUTION, calibrate_world,
                        calibration_worlds, model_from_file, peer_applies, result_dict, run_world, scan_map_for,
                        scan_map_options, world_controller, world_model)
from .irsim_tracks import (CROWD_BEHAVIOURS, crowd_world_spec, perceived_run, record_perceived_runs,
                           record_world_tracks)
from .bullet import (AT_BOUNDS, BulletError, BulletHusky, BulletPlant, BulletRacecar, BulletSystem,
                     EXCITATION_HOLD, ExcitationInputs, GROUND_PERIOD, HUSKY_TORQUE, OBSTACLE_HEIGHT, PHYSICS_HZ,
                     PLANT_NAMES, ROBOTS, RobotSpec, bullet_system, measured_turning_radius, parse_plant,
                     record_bullet_data, registered_systems, require_pybullet, skid_inputs)
from .bullet_run import (CALIBRATION_RUNS, bullet_model, bullet_result_dict, bullet_scenario, lidar_plant,
                         robot_footprint, robot_radius, run_bullet)

__all__ = ['IRSimError', 'IRSimPlant', 'IRSimSystem', 'IRSimWorld', 'KINEMATICS', 'irsim_system', 'is_world',
           'list_worlds', 'load_world', 'random_world_spec', 'record_data', 'replayed_obstacles',
           'require_irsim', 'world_from_dict', 'world_path', 'ALL_CONTROLLERS', 'IRSimBehaviour', 'PEERS',
           'SCAN_MAP_RESOLUTION', 'calibrate_world', 'calibration_worlds', 'model_from_file', 'peer_applies',
           'result_dict', 'run_world', 'scan_map_for', 'scan_map_options', 'world_controller', 'world_model',
           'CROWD_BEHAVIOURS', 'crowd_world_spec', 'perceived_run', 'record_perceived_runs',
           'record_world_tracks', 'AT_BOUNDS', 'BulletError', 'BulletHusky', 'BulletPlant', 'BulletRacecar',
           'BulletSystem', 'EXCITATION_HOLD', 'ExcitationInputs', 'GROUND_PERIOD', 'HUSKY_TORQUE',
           'OBSTACLE_HEIGHT', 'PHYSICS_HZ', 'PLANT_NAMES', 'ROBOTS', 'RobotSpec', 'bullet_system',
           'measured_turning_radius', 'parse_plant', 'record_bullet_data', 'registered_systems',
           'require_pybullet', 'skid_inputs', 'CALIBRATION_RUNS', 'bullet_model', 'bullet_result_dict',
           'bullet_scenario', 'lidar_plant', 'robot_footprint', 'robot_radius', 'run_bullet']
