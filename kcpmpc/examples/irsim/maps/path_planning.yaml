# IR-SIM's usage/20path_planning world (a 0.3 m disc robot on its seeded Perlin map, 30 x 20 m)
# in the one variant that can be run clean, with a lidar added:
# - as written it cannot: its start (2, 2) touches the map (0.300 m from the occupied cells for a
#   0.3 m radius) and no collision-free position lies within IR-SIM's goal threshold (0.1 m) of
#   its goal (24, 18): the nearest is 0.111 m away (shapely, the disc against the occupied cells'
#   squares; IR-SIM's own is_collision agrees);
# - here the start and the goal are moved to the nearest positions clear of the map by 0.1 m
#   (0.37 m and 0.51 m away), so every position within the goal threshold is clear;
# - IR-SIM's 'dash' behaviour is removed (kcpmpc drives) and a 360-beam lidar2d is added.
# kcpmpc run this --obstacles truth|lidar
world:
  height: 20
  width: 30
  step_time: 0.1
  sample_time: 0.1
  offset: [0, 0]
  collision_mode: 'stop'
  control_mode: 'auto'
  mdownsample: 1
  obstacle_map:
    name: perlin
    resolution: 0.1
    complexity: 0.18
    fill: 0.21
    fractal: 1
    attenuation: 0.5
    seed: 43

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'circle', radius: 0.05}
    state: [2, 2, 0]
    goal: [24, 18, 0]
    sensors:
      - type: 'lidar2d'
        range_min: 0
        range_max: 5
        angle_range: 6.2832
        number: 360
        noise: False
