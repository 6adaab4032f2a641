# A short world for the tests: a diff drive past a rotated rectangle and a moving circle.
world:
  height: 4
  width: 4
  step_time: 0.1
  offset: [0, 0]
  collision_mode: stop

robot:
  - kinematics: {name: diff}
    shape: {name: circle, radius: 0.15}
    state: [0.6, 0.8, 0.0]
    goal: [3.3, 3.0, 0.0]
    goal_threshold: 0.15
    vel_min: [-1.0, -2.0]
    vel_max: [1.0, 2.0]

obstacle:
  - shape: {name: rectangle, length: 0.9, width: 0.3}
    state: [1.9, 1.8, 0.7]
  - shape: {name: circle, radius: 0.25}
    kinematics: {name: omni}
    behavior: {name: dash}
    state: [3.2, 1.0, 0.0]
    goal: [1.0, 3.2, 0.0]
    vel_min: [-0.2, -0.2]
    vel_max: [0.2, 0.2]
