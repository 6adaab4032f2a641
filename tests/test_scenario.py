"""Tests for kcpmpc.world.scenario: every rule of the scenario format, files, examples, random tasks."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from kcpmpc.world.obstacles import Circle, Polygon, Workspace
from kcpmpc.world.scenario import (Scenario, ScenarioError, example_path, list_examples, load_scenario,
                             parse_scenario, random_scenario)

# the example of the format document, using every field
BASE = {
    "name": "single-obstacle",
    "system": {"name": "unicycle", "dt": 0.1},
    "start": [-1.0, 0.0, 0.0],
    "targets": [[0.5, 0.0]],
    "tolerance": 0.1,
    "max_steps": 400,
    "agent_radius": 0.0,
    "input_bounds": {"lower": [-1.0, -2.0], "upper": [1.0, 2.0]},
    "workspace": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0]},
    "disturbance": {"process_std": [0.01, 0.01, 0.01], "input_std": [0.05, 0.05]},
    "obstacles": [
        {"shape": "circle", "center": [-0.25, 0.0], "radius": 0.2},
        {"shape": "circle", "center": [1.0, -1.0], "radius": 0.3,
         "velocity": [0.0, 0.2], "reverse_every": 4.0},
        {"shape": "polygon", "vertices": [[1.5, 0.5], [2.0, 0.5], [2.0, 1.0], [1.5, 1.0]],
         "velocity": [-0.1, 0.0]},
    ],
}

EXPECTED_EXAMPLES = {"corridor", "crossing", "dense_static", "dt_005", "dynamic_sequence", "gap",
                     "head_on", "noisy_crossing", "reversed_heading", "robot_radius",
                     "single_obstacle", "symmetric", "tight_workspace", "wall_opening"}


def broken(path, value):
    """BASE with the field at ``path`` (keys / indices) set to ``value`` (or deleted: DELETE)."""
    data = copy.deepcopy(BASE)
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


DELETE = object()


def test_base_is_valid():
    s = parse_scenario(BASE)
    assert s.name == "single-obstacle"
    assert s.system.name == "unicycle" and s.dt == 0.1
    np.testing.assert_array_equal(s.start, [-1.0, 0.0, 0.0])
    assert s.targets.shape == (1, 2)
    assert (s.tolerance, s.max_steps, s.agent_radius) == (0.1, 400, 0.0)
    assert isinstance(s.workspace, Workspace)
    np.testing.assert_array_equal(s.disturbance.input_std, [0.05, 0.05])
    assert [type(o) for o in s.obstacles] == [Circle, Circle, Polygon]
    assert s.obstacles[1].reverse_every == 4.0


def test_defaults():
    s = parse_scenario({"system": {"name": "unicycle"}, "start": [0, 0, 0], "targets": [[1, 1]]})
    assert (s.tolerance, s.max_steps, s.agent_radius) == (0.1, 1000, 0.0)
    assert s.input_bounds is None and s.workspace is None and s.obstacles == []
    assert not s.disturbance.active and s.disturbance.process_std.shape == (3,)
    np.testing.assert_array_equal(s.system.u_upper, [1.0, 2.0])  # the system's own bounds


def test_input_bounds_are_applied_to_the_system():
    s = parse_scenario(broken(("input_bounds",), {"lower": [-0.5, -1.0], "upper": [0.5, 1.0]}))
    np.testing.assert_array_equal(s.system.u_lower, [-0.5, -1.0])
    np.testing.assert_array_equal(s.system.u_upper, [0.5, 1.0])


def test_system_parameters():
    s = parse_scenario({"system": {"name": "bicycle", "dt": 0.05, "wheelbase": 0.5},
                        "start": [0, 0, 0, 0], "targets": [[1, 1]],
                        "input_bounds": {"lower": [-1, -0.3], "upper": [1, 0.3]}})
    assert s.system.wheelbase == 0.5 and s.system.dt == 0.05 and s.system.n_x == 4


# one case per rule: (path, bad value, text the one-line message must contain)
RULES = [
    # numbers: finite JSON numbers, not booleans or strings
    (("system", "dt"), True, "system.dt: must be a number, got true"),
    (("system", "dt"), "0.1", "system.dt: must be a number"),
    (("tolerance",), False, "tolerance: must be a number"),
    (("start", 0), "1", "start[0]: must be a number"),
    (("targets", 0, 1), True, "targets[0][1]: must be a number"),
    (("obstacles", 0, "radius"), True, "obstacles[0].radius: must be a number"),
    (("obstacles", 1, "velocity", 0), None, "obstacles[1].velocity[0]: must be a number"),
    (("start", 1), float("nan"), "start[1]: must be finite"),
    (("obstacles", 0, "center", 0), float("inf"), "obstacles[0].center[0]: must be finite"),
    # vector lengths
    (("start",), [0.0, 0.0], "start: needs 3 numbers (unicycle state), got 2"),
    (("start",), 1.0, "start: must be a list of 3 numbers"),
    (("targets", 0), [0.5, 0.0, 1.0], "targets[0]: needs 2 numbers, got 3"),
    (("obstacles", 0, "center"), [0.0], "obstacles[0].center: needs 2 numbers, got 1"),
    (("obstacles", 1, "velocity"), [0.0, 0.2, 0.0], "obstacles[1].velocity: needs 2 numbers"),
    (("input_bounds", "lower"), [-1.0], "input_bounds.lower: needs 2 numbers"),
    (("input_bounds", "upper"), [1.0, 2.0, 3.0], "input_bounds.upper: needs 2 numbers"),
    (("disturbance", "process_std"), [0.01, 0.01], "disturbance.process_std: needs 3 numbers"),
    (("disturbance", "input_std"), [0.05], "disturbance.input_std: needs 2 numbers"),
    (("workspace", "lower"), [-3.0, -3.0, 0.0], "workspace.lower: needs 2 numbers"),
    # system
    (("system",), "unicycle", "system: must be an object"),
    (("system",), {"dt": 0.1}, "system.name: required"),
    (("system", "name"), ["unicycle"], "system.name: unknown system [\"unicycle\"]"),
    (("system", "name"), "tricycle", "system.name: unknown system \"tricycle\"; known systems: bicycle, unicycle"),
    (("system", "dt"), 0.0, "system.dt: must be > 0, got 0"),
    (("system", "dt"), -0.1, "system.dt: must be > 0"),
    (("system", "dtt"), 0.1, "system.dtt: unknown parameter of system 'unicycle' (did you mean 'dt'?)"),
    (("system", "u_lower"), [-1, -1], "input bounds go in input_bounds"),
    # targets, tolerance, max_steps, agent_radius
    (("targets",), [], "targets: needs at least 1 point, got 0"),
    (("targets",), [0.5, 0.0], "targets[0]: must be a list of 2 numbers"),
    (("targets",), {"x": 1}, "targets: must be a list"),
    (("tolerance",), 0.0, "tolerance: must be > 0"),
    (("tolerance",), -1, "tolerance: must be > 0"),
    (("max_steps",), 0, "max_steps: must be a positive integer, got 0"),
    (("max_steps",), -5, "max_steps: must be a positive integer"),
    (("max_steps",), 3.5, "max_steps: must be a positive integer, got 3.5"),
    (("max_steps",), 400.0, "max_steps: must be a positive integer, got 400.0"),
    (("max_steps",), True, "max_steps: must be a positive integer, got true"),
    (("agent_radius",), -0.1, "agent_radius: must be >= 0"),
    # bounds
    (("input_bounds", "lower"), [1.0, -2.0], "input_bounds: needs lower < upper component by component"),
    (("input_bounds", "upper"), [1.0, -2.0], "lower[1] = -2 >= upper[1] = -2"),
    (("workspace", "upper"), [3.0, -3.0], "workspace: needs lower < upper"),
    (("workspace",), [[-3, -3], [3, 3]], "workspace: must be an object"),
    (("workspace", "upper"), DELETE, "workspace.upper: required"),
    (("input_bounds", "lower"), DELETE, "input_bounds.lower: required"),
    # obstacles
    (("obstacles",), {"shape": "circle"}, "obstacles: must be a list"),
    (("obstacles", 0), "circle", "obstacles[0]: must be an object"),
    (("obstacles", 0, "shape"), "square", "obstacles[0].shape: must be 'circle', 'polygon' or 'wall'"),
    (("obstacles", 0, "shape"), DELETE, "obstacles[0].shape: must be"),
    (("obstacles", 0, "radius"), 0.0, "obstacles[0].radius: must be > 0, got 0"),
    (("obstacles", 0, "radius"), -1, "obstacles[0].radius: must be > 0, got -1"),
    (("obstacles", 0, "radius"), DELETE, "obstacles[0].radius: required"),
    (("obstacles", 2, "vertices"), [[1.5, 0.5], [2.0, 0.5]], "obstacles[2].vertices: needs at least 3"),
    (("obstacles", 2, "vertices"), [[1.5, 0.5], [2.0, 0.5], [1.7, 0.6], [1.5, 1.0]],
     "obstacles[2].vertices: the polygon is not convex"),
    (("obstacles", 2, "vertices"), [[1.5, 0.5], [2.0, 0.5], [2.5, 0.5]], "obstacles[2].vertices: the polygon has zero area"),
    (("obstacles", 2, "vertices", 1), [2.0], "obstacles[2].vertices[1]: needs 2 numbers"),
    (("obstacles", 1, "reverse_every"), 0.0, "obstacles[1].reverse_every: must be > 0"),
    (("obstacles", 1, "reverse_every"), -4.0, "obstacles[1].reverse_every: must be > 0"),
    (("obstacles", 1, "reverse_every"), None, "obstacles[1].reverse_every: must be a number, got null"),
    # disturbance
    (("disturbance", "process_std", 2), -0.01, "disturbance.process_std[2]: must be >= 0"),
    (("disturbance", "input_std", 0), -1.0, "disturbance.input_std[0]: must be >= 0"),
    (("disturbance",), [0.01], "disturbance: must be an object"),
    # name
    (("name",), 3, "name: must be a string"),
    # required top-level keys
    (("start",), DELETE, "start: required"),
    (("targets",), DELETE, "targets: required"),
    (("system",), DELETE, "system: required"),
    # unknown keys at every level
    (("obstcles",), [], "unknown key 'obstcles' (did you mean 'obstacles'?)"),
    (("input_bounds", "lowr"), [0, 0], "unknown key 'lowr' in input_bounds (did you mean 'lower'?)"),
    (("workspace", "min"), [0, 0], "unknown key 'min' in workspace"),
    (("disturbance", "proces_std"), [0, 0, 0], "unknown key 'proces_std' in disturbance (did you mean 'process_std'?)"),
    (("obstacles", 0, "velocty"), [0, 0], "obstacles[0]: unknown key 'velocty' for a circle (did you mean 'velocity'?)"),
    (("obstacles", 2, "radius"), 0.2, "obstacles[2]: unknown key 'radius' for a polygon"),
    (("system", "wheelbase"), 0.3, "system.wheelbase: unknown parameter of system 'unicycle'"),
]


@pytest.mark.parametrize("path, value, message", RULES,
                         ids=[".".join(map(str, r[0])) + ("=<deleted>" if r[1] is DELETE else f"={r[1]!r}"[:30])
                              for r in RULES])
def test_rule_is_enforced(path, value, message):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(broken(path, value))
    text = str(info.value)
    assert message in text
    assert "\n" not in text
    assert isinstance(info.value, ValueError)


def test_not_an_object():
    for data in ([], "scenario", 3, None):
        with pytest.raises(ScenarioError, match="scenario: must be one JSON object"):
            parse_scenario(data)


def test_bicycle_parameter_checked_by_the_system():
    data = {"system": {"name": "bicycle", "wheelbase": -0.3}, "start": [0, 0, 0, 0], "targets": [[1, 1]]}
    with pytest.raises(ScenarioError, match=r"^system.wheelbase: must be"):
        parse_scenario(data)
    data = {"system": {"name": "bicycle"}, "start": [0, 0, 0], "targets": [[1, 1]]}
    with pytest.raises(ScenarioError, match=r"start: needs 4 numbers \(bicycle state\), got 3"):
        parse_scenario(data)


# -- start clear of obstacles and inside the workspace ------------------------------------------
def test_start_inside_an_obstacle():
    with pytest.raises(ScenarioError, match=r"^start: .* not clear of obstacles\[0\]"):
        parse_scenario(broken(("start",), [-0.25, 0.05, 0.0]))
    with pytest.raises(ScenarioError, match=r"not clear of obstacles\[2\]"):
        parse_scenario(broken(("start",), [1.75, 0.75, 0.0]))  # inside the polygon


def test_start_touching_an_obstacle_is_rejected():
    with pytest.raises(ScenarioError, match="not clear of obstacles"):
        parse_scenario(broken(("start",), [-0.45, 0.0, 0.0]))  # on the circle's boundary


def test_start_inside_an_obstacle_by_agent_radius_only():
    # the start is 0.75 m from the centre of a 0.2 m circle: clear by 0.55 m
    parse_scenario(broken(("agent_radius",), 0.5))
    with pytest.raises(ScenarioError, match=r"not clear of obstacles\[0\] by agent_radius 0.6"):
        parse_scenario(broken(("agent_radius",), 0.6))


def test_start_outside_the_workspace():
    with pytest.raises(ScenarioError, match=r"^start: .* outside the workspace"):
        parse_scenario(broken(("start",), [3.5, 0.0, 0.0]))
    near_edge = broken(("start",), [-2.9, -2.0, 0.0])
    parse_scenario(near_edge)
    near_edge["agent_radius"] = 0.2  # the disc pokes out of the box
    with pytest.raises(ScenarioError, match="outside the workspace"):
        parse_scenario(near_edge)


def test_moving_obstacles_are_checked_at_t0_only():
    # the obstacle will reach the start later; only t = 0 is a rule of the format
    parse_scenario(broken(("obstacles", 1, "center"), [-1.0, -1.0]))


# -- files ----------------------------------------------------------------------------------------
def _write(tmp_path, text):
    path = tmp_path / "s.json"
    path.write_text(text)
    return path


@pytest.mark.parametrize("literal, field", [("NaN", "start[1]"), ("Infinity", "start[1]"),
                                            ("-Infinity", "start[1]"), ("1e999", "start[1]")])
def test_nan_and_infinity_in_a_file(tmp_path, literal, field):
    text = json.dumps(BASE).replace('"start": [-1.0, 0.0, 0.0]', f'"start": [-1.0, {literal}, 0.0]')
    assert literal in text
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, text))
    assert f"{field}: must be finite" in str(info.value)
    assert str(info.value).startswith(str(tmp_path / "s.json"))


def test_nan_radius_in_a_file(tmp_path):
    text = json.dumps(BASE).replace('"radius": 0.2', '"radius": NaN')
    with pytest.raises(ScenarioError, match=r"obstacles\[0\].radius: must be finite, got NaN"):
        load_scenario(_write(tmp_path, text))


def test_bad_files(tmp_path):
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario(tmp_path / "missing.json")
    with pytest.raises(ScenarioError, match=r"not valid JSON: .*line 1"):
        load_scenario(_write(tmp_path, '{"system": '))
    with pytest.raises(ScenarioError, match="scenario: must be one JSON object"):
        load_scenario(_write(tmp_path, "[1, 2]"))
    with pytest.raises(ScenarioError, match="duplicate key 'start'"):
        load_scenario(_write(tmp_path, '{"start": [0, 0, 0], "start": [1, 1, 1]}'))
    text = json.dumps(broken(("obstacles", 0, "radius"), -1))
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, text))
    assert str(info.value) == f"{tmp_path / 's.json'}: obstacles[0].radius: must be > 0, got -1"


def test_name_defaults_to_the_file_stem(tmp_path):
    data = broken(("name",), DELETE)
    assert load_scenario(_write(tmp_path, json.dumps(data))).name == "s"


# -- examples, round trip, random tasks -----------------------------------------------------------
def test_examples_are_listed():
    assert EXPECTED_EXAMPLES <= set(list_examples())
    assert example_path("gap") == example_path("gap.json")
    with pytest.raises(ValueError, match="unknown example 'nope'"):
        example_path("nope")


@pytest.mark.parametrize("name", sorted(EXPECTED_EXAMPLES))
def test_every_example_loads_and_round_trips(name):
    s = load_scenario(example_path(name))
    assert parse_scenario(s.to_dict()) == s
    assert parse_scenario(json.loads(json.dumps(s.to_dict()))) == s
    # start and targets keep clear of every obstacle's whole path over the run
    points = np.vstack([s.start_position, s.targets])
    for ob in s.obstacles:
        times = np.linspace(0.0, ob.reverse_every or s.max_steps * s.dt, 300)
        assert ob.signed_distance(points[:, None, :], times[None, :], s.agent_radius).min() > 0.2
    if s.workspace is not None:
        assert np.all(s.workspace.signed_distance(s.targets, s.agent_radius) > 0.2)


def test_example_specifics():
    assert load_scenario(example_path("robot_radius")).agent_radius == 0.15
    assert load_scenario(example_path("dt_005")).dt == 0.05
    assert 8 <= len(load_scenario(example_path("dense_static")).obstacles) <= 12
    noisy = load_scenario(example_path("noisy_crossing"))
    np.testing.assert_array_equal(noisy.disturbance.process_std, [0.01, 0.01, 0.01])
    np.testing.assert_array_equal(noisy.disturbance.input_std, [0.05, 0.05])
    sym = load_scenario(example_path("symmetric"))
    assert sym.start[1] == 0.0 and sym.targets[0, 1] == 0.0 and sym.obstacles[0].center[1] == 0.0
    tight = load_scenario(example_path("tight_workspace")).workspace
    assert tight.to_dict() == {"lower": [-1.5, -1.0], "upper": [1.5, 1.0]}


def test_round_trip_of_the_full_format():
    s = parse_scenario(BASE)
    d = s.to_dict()
    assert d == BASE
    assert parse_scenario(d) == s
    other = parse_scenario(broken(("tolerance",), 0.2))
    assert other != s


@pytest.mark.parametrize("seed", range(8))
def test_random_scenario_is_valid_and_clear(seed):
    s = random_scenario(np.random.default_rng(seed))
    assert isinstance(s, Scenario)
    assert parse_scenario(s.to_dict()) == s
    assert 1 <= len(s.targets) <= 3 and len(s.obstacles) <= 5
    points = np.vstack([s.start_position, s.targets])
    for ob in s.obstacles:
        times = np.linspace(0.0, ob.reverse_every or 0.0, 200)
        assert ob.signed_distance(points[:, None, :], times[None, :]).min() >= 0.29
    assert np.all(s.workspace.signed_distance(points) > 0)


def test_random_scenario_is_deterministic_per_seed():
    a = random_scenario(np.random.default_rng(42))
    assert a == random_scenario(np.random.default_rng(42))
    assert a != random_scenario(np.random.default_rng(43))


def test_random_scenario_options():
    s = random_scenario(np.random.default_rng(0), system="bicycle", n_obstacles=4, moving=False,
                        dt=0.05, disturbance={"process_std": [0.01] * 4, "input_std": [0.1, 0.0]},
                        workspace=None, n_targets=2, agent_radius=0.1)
    assert s.system.name == "bicycle" and s.dt == 0.05 and s.workspace is None
    assert len(s.targets) == 2 and s.agent_radius == 0.1
    assert all(not ob.moving for ob in s.obstacles)
    assert s.disturbance.active
    counts = [len(random_scenario(np.random.default_rng(i), n_obstacles=(2, 5)).obstacles)
              for i in range(10)]
    assert max(counts) >= 3


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["grid", "scatter"])
@pytest.mark.parametrize("seed", [0, 1])
def test_dense_scenario_keeps_its_lanes(layout, seed):
    from kcpmpc.world.scenario import dense_scenario
    s = dense_scenario(seed, layout=layout, agent_radius=0.1, moving=0.3)
    if seed == 0:   # the same field from the same seed (a scatter field costs seconds to draw)
        assert s == dense_scenario(seed, layout=layout, agent_radius=0.1, moving=0.3)
    assert 30 <= len(s.obstacles) <= 100 and any(ob.moving for ob in s.obstacles)
    # every pair of circles keeps >= 2 robot widths (grid: 3/4 of its lane while moving) at
    # every time, checked on a fine time grid, independently of the generator's own sampling
    t = np.linspace(0.0, 60.0, 601)
    centers = np.stack([ob.center_at(t) for ob in s.obstacles])          # (n, T, 2)
    radii = np.array([ob.radius for ob in s.obstacles])
    gaps = np.linalg.norm(centers[:, None] - centers[None, :], axis=-1) - (radii[:, None] + radii[None, :])[..., None]
    gaps[np.arange(len(radii)), np.arange(len(radii))] = np.inf
    assert gaps.min() >= (0.75 if layout == "grid" else 1.0) * 2 * 2 * 0.1 - 1e-9
    for p in (s.start_position, s.targets[0]):
        assert s.obstacle_set.min_signed_distance(p, 0.0, 0.1) >= 0.3
    assert s.start_position[0] < min(ob.center[0] for ob in s.obstacles) < s.targets[0][0]
