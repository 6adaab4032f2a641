# A differential-drive robot among static circles, rotated rectangles and polygons.
world:
  height: 8
  width: 8
  step_time: 0.1
  offset: [0, 0]
  collision_mode: stop

robot:
  - kinematics: {name: diff}
    shape: {name: circle, radius: 0.2}
    state: [1.0, 1.2, 0.0]
    goal: [7.0, 6.8, 0.0]
    goal_threshold: 0.15
    vel_min: [-1.0, -2.0]
    vel_max: [1.0, 2.0]
    acce: [2.0, 4.0]

obstacle:
  - shape: {name: circle, radius: 0.45}
    state: [3.0, 2.6, 0.0]
  - shape: {name: rectangle, length: 1.4, width: 0.3}
    state: [4.6, 4.3, 0.8]
  - shape: {name: polygon, vertices: [[-0.4, -0.3], [0.45, -0.35], [0.3, 0.4], [-0.3, 0.45]]}
    state: [2.4, 5.0, 0.3]
  - shape: {name: rectangle, length: 0.9, width: 0.5}
    state: [6.0, 2.5, -0.4]
  - shape: {name: circle, radius: 0.35}
    state: [5.8, 5.6, 0.0]
  - shape: {name: polygon, vertices: [[0.0, 0.0], [0.8, 0.1], [0.3, 0.7]]}
    state: [1.2, 3.4, 0.0]
  - shape: {name: circle, radius: 0.3}
    state: [6.8, 4.0, 0.0]
    unobstructed: true   # drawn by IR-SIM, ignored by collisions and by kcpmpc
