# An omnidirectional robot among static shapes and moving polygons and circles.
world:
  height: 8
  width: 8
  step_time: 0.1
  offset: [0, 0]
  collision_mode: stop

robot:
  - kinematics: {name: omni}
    shape: {name: circle, radius: 0.2}
    state: [1.0, 7.0, 0.0]
    goal: [7.0, 1.0, 0.0]
    goal_threshold: 0.15
    vel_min: [-1.0, -1.0]
    vel_max: [1.0, 1.0]
    acce: [2.0, 2.0]

obstacle:
  - shape: {name: polygon, vertices: [[-0.4, -0.35], [0.45, -0.3], [0.35, 0.35], [-0.3, 0.4]]}
    kinematics: {name: omni}
    behavior: {name: dash}
    state: [1.2, 1.5, 0.0]
    goal: [6.5, 6.4, 0.0]
    vel_min: [-0.3, -0.3]
    vel_max: [0.3, 0.3]
  - shape: {name: circle, radius: 0.3}
    kinematics: {name: omni}
    behavior: {name: dash}
    state: [6.8, 5.0, 0.0]
    goal: [1.0, 4.0, 0.0]
    vel_min: [-0.3, -0.3]
    vel_max: [0.3, 0.3]
  - shape: {name: rectangle, length: 1.3, width: 0.35}
    state: [3.0, 5.0, 0.9]
  - shape: {name: circle, radius: 0.45}
    state: [4.6, 3.6, 0.0]
  - shape: {name: polygon, vertices: [[0.0, 0.0], [0.9, 0.0], [0.9, 0.5]]}
    state: [5.6, 1.8, 0.0]
