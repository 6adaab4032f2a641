"""IR-SIM's map demo worlds: usage/20path_planning (a disc robot on a seeded Perlin map), refused
because no pose within its goal threshold is clear of the map (IR-SIM's own collision check is
the oracle), and usage/10grid_map (a car in the cave map, kcpmpc/examples/irsim/maps/cave_car.yaml):
the car read as a footprint, planned on the map with its covering discs."""
import json
import math

import numpy as np
import pytest
import yaml

pytest.importorskip("irsim")

from kcpmpc.integrations import load_world  # noqa: E402
from kcpmpc.integrations.irsim import WORLDS_DIR, IRSimError, make_env, variant  # noqa: E402

#: IR-SIM's usage/20path_planning/path_planning.yaml (its world and robot, without the behaviour)
PATH_PLANNING = {
    "world": {"height": 20, "width": 30, "step_time": 0.1, "sample_time": 0.1, "offset": [0, 0],
              "collision_mode": "stop", "control_mode": "auto", "mdownsample": 1,
              "obstacle_map": {"name": "perlin", "resolution": 0.1, "complexity": 0.18, "fill": 0.21,
                               "fractal": 1, "attenuation": 0.5, "seed": 43}},
    "robot": [{"kinematics": {"name": "diff"}, "shape": {"name": "circle", "radius": 0.3},
               "state": [2, 2, 0], "goal": [24, 18, 0]}],
}


@pytest.fixture(scope="module")
def path_planning(tmp_path_factory):
    path = tmp_path_factory.mktemp("irsim") / "path_planning.yaml"
    path.write_text(yaml.safe_dump(PATH_PLANNING))
    return path


def test_path_planning_is_refused_in_one_line_and_irsim_agrees(path_planning, tmp_path):
    """The world's start touches the map (IR-SIM's own check says so) and, from a start moved
    into free space, its goal has no collision-free pose within IR-SIM's goal_threshold: every
    position sampled within the threshold collides by IR-SIM's ``is_collision`` of its robot's
    own geometry, so kcpmpc refuses it before any work, in one line."""
    with pytest.raises(IRSimError, match=r"the start \[2\.0, 2\.0\] touches the obstacle_map") as err:
        load_world(path_planning)
    assert "\n" not in str(err.value)
    env = make_env(path_planning, seed=0)
    robot = env.robot_list[0]
    grid_map = next(o for o in env.obstacle_list if o.shape == "map")
    import shapely.affinity
    assert grid_map.is_collision(robot.geometry)    # the start, as IR-SIM sees it
    threshold = float(robot.goal_threshold)
    assert robot.arrive_mode == "position" and threshold == pytest.approx(0.1)
    free = 0
    for r in np.linspace(0.0, threshold * 0.999, 12):
        for a in np.linspace(0.0, 2 * math.pi, 60, endpoint=False):
            dx, dy = 24 + r * math.cos(a) - 2, 18 + r * math.sin(a) - 2
            free += not grid_map.is_collision(shapely.affinity.translate(robot.geometry, dx, dy))
    assert free == 0
    # a start clear of the map by 0.1 m (IR-SIM's check of the robot grown by it), near (2, 2)
    start = next((2 + dx, 2 + dy) for dx in np.arange(0, 3, 0.25) for dy in np.arange(0, 3, 0.25)
                 if not grid_map.is_collision(shapely.affinity.translate(robot.geometry.buffer(0.1), dx, dy)))
    spec = json.loads(json.dumps(PATH_PLANNING))
    spec["robot"][0]["state"] = [float(start[0]), float(start[1]), 0.0]
    moved = tmp_path / "moved.yaml"
    moved.write_text(yaml.safe_dump(spec))
    with pytest.raises(IRSimError, match=r"goal 0 \[24\.0, 18\.0\] cannot be reached clear of the obstacle_map") as err:
        load_world(moved)
    assert "\n" not in str(err.value)


def test_the_car_is_read_as_its_footprint():
    """IR-SIM's acker rectangle (4.6 x 1.6 m, wheelbase 3: about its rear axle) is a footprint
    whose outline is IR-SIM's geometry of the robot, covered by four discs of 0.985 m instead
    of one 3.88 m bounding disc."""
    import shapely
    world = load_world(WORLDS_DIR / "maps" / "cave_car.yaml")
    fp = world.footprint
    assert fp is not None and fp.count == 4
    assert (fp.length, fp.width, fp.offset) == pytest.approx((4.6, 1.6, 1.5))
    assert world.radius == pytest.approx(fp.bounding_radius)
    robot = make_env(WORLDS_DIR / "maps" / "cave_car.yaml", seed=0).robot_list[0]
    ours = shapely.Polygon(fp.outline(np.asarray(robot.state, float).ravel()[:3]))
    assert ours.symmetric_difference(robot.geometry).area < 1e-9
    # a disc robot has none
    assert load_world(WORLDS_DIR / "maps" / "perlin.yaml").footprint is None


def test_a_car_start_is_checked_by_its_discs():
    """The start check of a car on a map uses its covering discs: a start whose rear axle is
    clear by 2 m but whose nose is in the cave's rock is refused; its bounding disc would have
    refused starts its body is clear at."""
    world = load_world(WORLDS_DIR / "maps" / "cave_car.yaml")
    m, fp = world.occupancy, world.footprint
    free = np.argwhere(~m.blocked)
    centres = m.origin + (free + 0.5) * m.resolution
    d = m.signed_distance(centres)
    rng = np.random.default_rng(0)
    refused = accepted = 0
    for k in rng.permutation(np.flatnonzero((d > 1.2) & (d < 3.5)))[:200]:
        for heading in (0.0, math.pi / 2, math.pi, -math.pi / 2):
            pose = np.array([*centres[k], heading])
            body = m.robot_clearance(pose[None], world.radius, fp)[0]
            path = variant(world, "start", robot={"state": [*pose.tolist(), 0.0]})
            if body > 0.5 and accepted < 3:
                load_world(path)   # clear by its body (and so by its discs, at 0.5 m): accepted
                accepted += 1
            elif body < 0 and refused < 3:
                with pytest.raises(IRSimError, match="touches the obstacle_map"):
                    load_world(path)
                refused += 1
        if refused >= 3 and accepted >= 3:
            break
    assert refused >= 3 and accepted >= 3
