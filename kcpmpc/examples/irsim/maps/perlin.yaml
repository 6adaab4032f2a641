# A Perlin-noise occupancy map (IR-SIM's own generator, seeded), as IR-SIM's
# usage/20path_planning world but smaller, with a lidar: kcpmpc run this --obstacles truth|lidar
world:
  height: 8
  width: 12
  step_time: 0.1
  sample_time: 0.1
  offset: [0, 0]
  collision_mode: 'stop'
  control_mode: 'auto'
  obstacle_map:
    name: perlin
    resolution: 0.1
    complexity: 0.05
    fill: 0.2
    fractal: 1
    attenuation: 0.5
    seed: 7

robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'circle', radius: 0.2}
    state: [1, 1, 0]
    goal: [10, 5.5, 0]
    vel_max: [1.0, 1.5]
    vel_min: [-1.0, -1.5]
    sensors:
      - type: 'lidar2d'
        range_min: 0
        range_max: 5
        angle_range: 6.2832
        number: 360
        noise: False
