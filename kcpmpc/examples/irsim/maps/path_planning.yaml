# IR-SIM's usage/20path_planning world (its seeded Perlin map, 30 x 20 m, 0.1 m cells; its start
# and goal) with a robot that fits the map's passages, and a lidar added:
# - as written (a 0.3 m disc) it cannot be run clean: the disc's free space splits into 350
#   pieces and the start's and the goal's are different ones (no collision-free path exists;
#   the largest disc whose start and goal are connected is 0.180 m, exact geometry: shapely);
#   its start touches the map (0.300 m from the occupied cells) and no collision-free position
#   lies within IR-SIM's goal threshold (0.1 m) of the goal: the nearest is 0.111 m away;
# - here the robot is a 0.05 m disc (kcpmpc's planner keeps one map cell of margin and a distance
#   bound up to a cell diagonal conservative: 0.1 m does not connect on its grid), IR-SIM's
#   'dash' behaviour is removed (kcpmpc drives) and a 360-beam lidar2d of 5 m is added.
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
