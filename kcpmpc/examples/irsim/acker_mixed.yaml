# A car-like (Ackermann) robot among rotated rectangles, a polygon and a moving circle.
world:
  height: 8
  width: 8
  step_time: 0.1
  offset: [0, 0]
  collision_mode: stop

robot:
  - kinematics: {name: acker}
    shape: {name: rectangle, length: 0.5, width: 0.26, wheelbase: 0.34}
    state: [1.0, 1.0, 0.6, 0.0]
    goal: [7.0, 6.8, 0.0]
    goal_threshold: 0.25
    vel_min: [-0.5, -0.6]
    vel_max: [1.0, 0.6]
    acce: [2.0, 2.0]

obstacle:
  - shape: {name: rectangle, length: 1.4, width: 0.35}
    state: [3.2, 3.4, -0.7]
  - shape: {name: polygon, vertices: [[-0.45, -0.3], [0.4, -0.4], [0.35, 0.3], [-0.3, 0.45]]}
    state: [5.2, 4.6, 0.2]
  - shape: {name: rectangle, length: 0.9, width: 0.5}
    state: [2.0, 5.8, 0.4]
  - shape: {name: circle, radius: 0.3}
    kinematics: {name: omni}
    behavior: {name: dash}
    state: [6.8, 2.0, 0.0]
    goal: [3.0, 6.8, 0.0]
    vel_min: [-0.25, -0.25]
    vel_max: [0.25, 0.25]
