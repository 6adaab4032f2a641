# A differential-drive robot crossing the paths of obstacles that dash toward their own goals.
world:
  height: 8
  width: 8
  step_time: 0.1
  offset: [0, 0]
  collision_mode: stop

robot:
  - kinematics: {name: diff}
    shape: {name: circle, radius: 0.2}
    state: [0.8, 4.0, 0.0]
    goal: [7.2, 4.2, 0.0]
    goal_threshold: 0.15
    vel_min: [-1.0, -2.0]
    vel_max: [1.0, 2.0]
    acce: [2.0, 4.0]

obstacle:
  - shape: {name: circle, radius: 0.35}
    kinematics: {name: omni}
    behavior: {name: dash}
    state: [3.0, 7.2, 0.0]
    goal: [3.4, 0.6, 0.0]
    vel_min: [-0.35, -0.35]
    vel_max: [0.35, 0.35]
  - shape: {name: rectangle, length: 0.8, width: 0.35}
    kinematics: {name: omni}
    behavior: {name: dash}
    state: [5.2, 0.8, 0.5]
    goal: [4.6, 7.2, 0.0]
    vel_min: [-0.3, -0.3]
    vel_max: [0.3, 0.3]
  - shape: {name: polygon, vertices: [[-0.35, -0.3], [0.4, -0.25], [0.0, 0.4]]}
    kinematics: {name: omni}
    behavior: {name: dash}
    state: [6.6, 6.8, 0.0]
    goal: [1.8, 1.8, 0.0]
    vel_min: [-0.25, -0.25]
    vel_max: [0.25, 0.25]
  - shape: {name: circle, radius: 0.4}
    state: [4.0, 3.2, 0.0]
  - shape: {name: rectangle, length: 1.2, width: 0.3}
    state: [2.0, 5.4, -0.6]
