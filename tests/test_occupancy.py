"""Occupancy-grid maps (kcpmpc.world.occupancy): reading the ROS map_server format, the convex
pieces checked against the grid itself with shapely, the distance bounds, the planner on a map."""
import json

import numpy as np
import pytest
import shapely
from PIL import Image
from scipy import ndimage

from kcpmpc.planning import ReferenceGenerator
from kcpmpc.world import MapPlant, OccupancyMap, ScenarioError, SystemPlant, Unicycle, load_scenario, parse_scenario
from kcpmpc.world import occupancy as occ_mod
from kcpmpc.core import formats
from kcpmpc.world.scenario import EXAMPLES_DIR


def _random_map(seed, shape=(60, 50), sigma=3.0, level=0.3, resolution=0.1):
    g = ndimage.gaussian_filter(np.random.default_rng(seed).normal(size=shape), sigma)
    state = np.where(g > level * g.std(), 1, 0)
    state[np.random.default_rng(seed + 1).random(shape) < 0.02] = -1
    return OccupancyMap(state, resolution, [-1.0, 2.0])


def _cell_squares(m, cells):
    return shapely.box(*m.cell_boxes(cells).T)


def test_image_thresholds_and_orientation():
    # ROS trinary: p = 1 - v; p > 0.65 occupied, p < 0.196 free, else unknown; row 0 is the top
    img = np.array([[0, 254, 205],
                    [254, 254, 254]], dtype=np.uint8)
    m = OccupancyMap.from_image(img, 0.5, [1.0, 2.0])
    assert m.shape == (3, 2)
    assert m.state[0, 1] == 1 and m.state[1, 1] == 0 and m.state[2, 1] == -1   # top row: y index 1
    assert (m.state[:, 0] == 0).all()
    neg = OccupancyMap.from_image(img, 0.5, [1.0, 2.0], negate=True)
    assert neg.state[0, 1] == 0 and neg.state[1, 1] == 1
    assert m.blocked[2, 1] and not OccupancyMap(m.state, 0.5, [1, 2], unknown_blocked=False).blocked[2, 1]
    np.testing.assert_allclose(m.cell_boxes([[0, 1]]), [[1.0, 2.5, 1.5, 3.0]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pieces_never_claim_a_blocked_cell_free(seed):
    m = _random_map(seed)
    cells = np.argwhere(m.blocked)
    assert len(cells) > 50
    squares = _cell_squares(m, cells)
    rng = np.random.default_rng(seed)
    for p in rng.uniform(m.origin, m.upper, size=(5, 2)):
        radius = 1.2
        near = m.pieces_near(p, radius)
        union = shapely.union_all([shapely.Polygon(q.vertices) for q in near]).buffer(1e-9)
        within = shapely.distance(squares, shapely.Point(p)) <= radius
        assert within.any()
        assert shapely.covers(union, squares[within]).all()
        # nearest first (by the exact distance, shapely's), and nothing left out within the radius
        gaps = shapely.distance(np.array([shapely.Polygon(q.vertices) for q in near]), shapely.Point(p))
        assert np.all(np.diff(gaps) >= -1e-9) and gaps.max() <= radius + 1e-9
        rest = [q for q in m.pieces if all(q is not r for r in near)]
        assert all(q.signed_distance(p) > radius for q in rest)
    # the pieces are convex and do not swallow much free space: each is filled to ``fill``
    for q in m.pieces:
        poly = shapely.Polygon(q.vertices)
        assert poly.is_valid and abs(poly.convex_hull.area - poly.area) < 1e-9
        inside = shapely.covers(poly.buffer(1e-9), squares)
        assert inside.sum() * m.resolution ** 2 >= m.fill * poly.area - 1e-9 or inside.sum() == 1


def test_distance_is_a_lower_bound_of_the_exact_one():
    m = _random_map(3)
    P = np.random.default_rng(3).uniform(m.origin - 1.0, m.upper + 1.0, size=(400, 2))
    exact = m.signed_distance(P)
    squares = _cell_squares(m, np.argwhere(m.blocked))
    oracle = shapely.distance(shapely.union_all(squares), shapely.points(P))
    free = exact > 0
    np.testing.assert_allclose(exact[free], oracle[free], atol=1e-9)
    assert np.all(oracle[~free] == 0.0)
    assert np.all(m.distance(P) <= np.maximum(exact, 0.0) + 1e-9)
    assert np.median(np.maximum(exact, 0) - m.distance(P)) < 2.0 * m.resolution


def _write_map(tmp_path, img, **fields):
    Image.fromarray(img).save(tmp_path / "m.pgm")
    lines = {"image": "m.pgm", "resolution": 0.1, "origin": [0.0, 0.0, 0.0], **fields}
    (tmp_path / "m.yaml").write_text("\n".join(f"{k}: {json.dumps(v)}" for k, v in lines.items()))
    return tmp_path / "m.yaml"


def test_read_map_yaml_and_scenario_block(tmp_path):
    img = np.full((20, 30), 254, dtype=np.uint8)
    img[5:8, 10:20] = 0
    path = _write_map(tmp_path, img)
    m = occ_mod.read_map_yaml(path)
    assert m.shape == (30, 20) and m.blocked.sum() == 30
    scenario = {"system": {"name": "unicycle"}, "start": [0.5, 0.5, 0.0], "targets": [[2.5, 1.8]],
                "map": {"yaml": "m.yaml"}}
    (tmp_path / "s.json").write_text(json.dumps(scenario))
    s = load_scenario(tmp_path / "s.json")
    assert s.occupancy is not None and s.occupancy.blocked.sum() == 30
    assert s.to_dict()["map"] == {"yaml": "m.yaml"}
    inline = parse_scenario({**scenario, "map": {"image": str(tmp_path / "m.pgm"), "resolution": 0.1,
                                                  "origin": [0, 0, 0]}})
    np.testing.assert_array_equal(inline.occupancy.state, s.occupancy.state)
    with pytest.raises(ScenarioError, match="start: .*not clear of the map"):
        parse_scenario({**scenario, "start": [1.5, 1.3, 0.0]}, source=tmp_path / "s.json")


@pytest.mark.parametrize("block, match", [
    ({"image": "m.pgm", "resolution": 0, "origin": [0, 0, 0]}, r"map\.resolution: must be > 0"),
    ({"image": "m.pgm", "resolution": 0.1}, r"map\.origin: required"),
    ({"image": "m.pgm", "resolution": 0.1, "origin": [0, 0, 0.5]}, r"map\.origin: a rotated map"),
    ({"image": "m.pgm", "resolution": 0.1, "origin": [0, 0, 0], "free_thresh": 0.9}, r"map\.free_thresh"),
    ({"image": "m.pgm", "resolution": 0.1, "origin": [0, 0, 0], "mode": "scale"}, r"map\.mode"),
    ({"image": "m.pgm", "resolution": 0.1, "origin": [0, 0, 0], "negate": 2}, r"map\.negate"),
    ({"image": "nope.pgm", "resolution": 0.1, "origin": [0, 0, 0]}, r"map\.image: .*nope\.pgm: no such file"),
    ({"image": "bad.pgm", "resolution": 0.1, "origin": [0, 0, 0]}, r"map\.image: cannot read .*bad\.pgm"),
    ({"image": "m.pgm", "resolution": 0.1, "origin": [0, 0, 0], "colour": 1}, r"map: unknown key 'colour'"),
    ({"yaml": "bad.yaml"}, r"bad\.yaml: not a YAML map file"),
    ({"yaml": "m.yaml", "image": "m.pgm"}, r"map: give either yaml"),
])
def test_malformed_map_is_one_line(tmp_path, block, match):
    _write_map(tmp_path, np.full((4, 4), 254, dtype=np.uint8))
    (tmp_path / "bad.pgm").write_bytes(b"P5\n not an image")
    (tmp_path / "bad.yaml").write_text("image: [unclosed")
    scenario = {"system": {"name": "unicycle"}, "start": [0.05, 0.05, 0.0], "targets": [[0.3, 0.3]], "map": block}
    (tmp_path / "s.json").write_text(json.dumps(scenario))
    with pytest.raises(ScenarioError, match=match) as err:
        load_scenario(tmp_path / "s.json")
    assert "\n" not in str(err.value) and str(err.value).startswith(str(tmp_path / "s.json"))


def test_size_limits_before_decoding(tmp_path, monkeypatch):
    path = _write_map(tmp_path, np.full((40, 40), 254, dtype=np.uint8))
    monkeypatch.setattr(formats, "MAX_MAP_CELLS", 100)
    with pytest.raises(ValueError, match=r"m\.yaml: map\.image: .*40 x 40 pixels, more than the limit of 100"):
        occ_mod.read_map_yaml(path)
    monkeypatch.setattr(formats, "MAX_MAP_BYTES", 10)
    with pytest.raises(ValueError, match=r"m\.yaml: map\.image: .*m\.pgm: 1613 bytes, more than the limit of 10"):
        occ_mod.read_map_yaml(path)
    monkeypatch.setattr(formats, "MAX_MAP_YAML_BYTES", 10)
    with pytest.raises(ValueError, match=r"map\.yaml: .*m\.yaml: \d+ bytes, more than the limit of 10"):
        occ_mod.read_map_yaml(path)


def test_a_hostile_map_yaml_is_refused_while_parsing(tmp_path):
    laughs = "a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefgh", "bcdefghi"))
    (tmp_path / "laughs.yaml").write_text(laughs)
    with pytest.raises(ValueError, match=r"map\.yaml: .*laughs\.yaml: not a YAML map file \(the YAML expands"):
        occ_mod.read_map_yaml(tmp_path / "laughs.yaml")
    (tmp_path / "deep.yaml").write_text("a: " + "[" * 50 + "]" * 50)
    with pytest.raises(ValueError, match=r"deep\.yaml: not a YAML map file \(line 1: YAML nested more than 8"):
        occ_mod.read_map_yaml(tmp_path / "deep.yaml")


def test_reference_plans_on_the_whole_map():
    s = load_scenario(EXAMPLES_DIR / "maps" / "cave.json")
    m = s.occupancy
    box = (s.workspace.lower, s.workspace.upper)
    delta, radius = 0.05, s.agent_radius
    rg = ReferenceGenerator(workspace=box, static_map=m, resolution=m.resolution, margin=m.resolution)
    rg(s.start_position, s.targets[0], [], 0.0, delta, radius)
    np.testing.assert_allclose(rg.goal_, s.targets[0])
    path = rg.path_
    s_ = np.linspace(0, 1, 50)[:, None]
    samples = np.vstack([a + s_ * (b - a) for a, b in zip(path[:-1], path[1:])])
    assert m.signed_distance(samples).min() >= delta + radius - 1e-9
    # the map's own pieces among the obstacles (MapPlant's) change nothing: planned on already
    again = ReferenceGenerator(workspace=box, static_map=m, resolution=m.resolution, margin=m.resolution)
    again(s.start_position, s.targets[0], m.pieces_near(s.start_position, 2.0), 0.0, delta, radius)
    np.testing.assert_array_equal(again.path_, path)
    # without the map the straight line crosses blocked cells
    line = s.start_position + s_ * (s.targets[0] - s.start_position)
    assert m.signed_distance(line).min() < 0


def test_map_plant_adds_the_pieces_near_the_robot():
    s = load_scenario(EXAMPLES_DIR / "maps" / "cave.json")
    plant = MapPlant(SystemPlant(Unicycle()), s.system, s.occupancy, radius=0.8)
    x = plant.reset(s.start)
    assert plant.obstacles() == s.occupancy.pieces_near(s.system.position(x), 0.8)
    plant.apply(np.array([0.5, 0.0]))
    rec = plant.record()
    assert rec["map_pieces_per_step"][-1] == len(plant.obstacles()) > 0
    assert len(rec["map_pieces_per_step"]) == 2 and rec["map_pieces"] == len(s.occupancy.pieces)
    capped = MapPlant(SystemPlant(Unicycle()), s.system, s.occupancy, radius=3.0, max_pieces=5)
    capped.reset(s.start)
    assert capped.obstacles() == s.occupancy.pieces_near(s.start[:2], 3.0)[:5]


def test_cli_refuses_a_bad_map_before_any_work(tmp_path, capsys):
    from kcpmpc.app.cli import main
    cave = EXAMPLES_DIR / "maps" / "cave.json"
    scenario = json.loads(cave.read_text())
    scenario["map"] = {"yaml": str(tmp_path / "missing.yaml")}
    (tmp_path / "s.json").write_text(json.dumps(scenario))
    assert main(["run", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("kcpmpc: error:") and "map.yaml: " in err and "missing.yaml: no such file" in err and "\n" not in err


def test_irsim_obstacle_map_is_read_as_irsim_builds_it():
    pytest.importorskip("irsim")
    from kcpmpc.integrations import load_world
    from kcpmpc.integrations.irsim import WORLDS_DIR, make_env
    path = WORLDS_DIR / "maps" / "perlin.yaml"
    world = load_world(path)
    m = world.occupancy
    assert m is not None and m.resolution == pytest.approx(0.1) and m.shape == (120, 80)
    # IR-SIM's own list of occupied cell centres lies in blocked cells, and only those
    grid = make_env(path, seed=0)._world  # third-party private, as kcpmpc.integrations.irsim reads it
    centres = np.asarray(grid.obstacle_positions, dtype=float).T
    assert len(centres) == m.blocked.sum()
    assert np.all(m.signed_distance(centres) < 0)
    assert all(o.shape != "map" for o in world.obstacles)
    # a start inside the map is refused in one line before any work (IR-SIM would stop the robot)
    from kcpmpc.integrations.irsim import IRSimError, variant
    x, y = centres[0]
    with pytest.raises(IRSimError, match=r"robot: the start .* touches the obstacle_map's occupied cells") as err:
        load_world(variant(world, "inside", robot={"state": [float(x), float(y), 0.0]}))
    assert "\n" not in str(err.value)


def test_irsim_start_touching_the_map_is_refused_in_stop_mode_and_accepted_otherwise(caplog):
    """IR-SIM stops a robot touching its map at reset in collision_mode 'stop' (checked on IR-SIM
    itself), so kcpmpc refuses any contact there; in 'unobstructed' a start overlapping by at
    most half a cell is accepted with a warning, a deeper one refused."""
    pytest.importorskip("irsim")
    import shapely
    from kcpmpc.integrations import load_world
    from kcpmpc.integrations.irsim import WORLDS_DIR, IRSimError, make_env, variant
    caplog.set_level("WARNING", logger="kcpmpc.integrations.irsim")
    world = load_world(WORLDS_DIR / "maps" / "perlin.yaml")
    m, r = world.occupancy, world.radius
    boxes = m.cell_boxes(np.argwhere(m.blocked))
    # a blocked cell inside the world whose left side is the nearest blocked square to a disc 1.2 r out
    left = np.c_[boxes[:, 0] - 1.2 * r, 0.5 * (boxes[:, 1] + boxes[:, 3])]
    ok = (left[:, 0] > m.origin[0] + 2 * r) & np.isclose(m.signed_distance(left), 1.2 * r)
    x0, y0 = boxes[np.flatnonzero(ok)[0], 0], left[np.flatnonzero(ok)[0], 1]
    tree = shapely.STRtree(shapely.box(*boxes.T))
    for mode in ("stop", "unobstructed"):
        for depth, accepted in ((0.0, mode != "stop"), (0.4 * m.resolution, mode != "stop"),
                                (0.6 * m.resolution, False)):
            position = [float(x0 - r + depth), float(y0)]
            exact = float(tree.query_nearest(shapely.Point(position), return_distance=True)[1][0])
            assert exact == pytest.approx(r - depth, abs=1e-9)   # the oracle: shapely's distance
            path = variant(world, f"touch-{mode}-{depth:g}", robot={"state": [*position, 3.14159]},
                           world_keys={"collision_mode": mode})
            if accepted:
                caplog.clear()
                load_world(path)
                assert "touches the obstacle_map's occupied cells" in caplog.text
            else:
                with pytest.raises(IRSimError, match="touches the obstacle_map's occupied cells") as err:
                    load_world(path)
                assert "\n" not in str(err.value)
    # IR-SIM itself: in 'stop' a start overlapping by 1 cm is a collision at reset, and the robot
    # never moves, even away from the map
    env = make_env(variant(world, "touch", robot={"state": [float(x0 - r + 0.01), float(y0), 3.14159]}), seed=0)
    env.reset()
    env.step(np.array([[0.2], [0.0]]))   # forward, heading pi: away from the map
    assert env.robot_list[0].collision and env.robot_list[0].state[0, 0] == pytest.approx(x0 - r + 0.01)


def test_irsim_goal_not_reachable_clear_of_the_map_is_refused():
    pytest.importorskip("irsim")
    from kcpmpc.integrations import load_world
    from kcpmpc.integrations.irsim import WORLDS_DIR, IRSimError, variant
    world = load_world(WORLDS_DIR / "maps" / "perlin.yaml")
    m = world.occupancy
    centre = m.cell_boxes(np.argwhere(m.blocked)[:1])[0]
    goal = [float(centre[0] + 0.05), float(centre[1] + 0.05), 0.0]   # a blocked cell's centre
    with pytest.raises(IRSimError, match=r"robot: goal 0 .* cannot be reached clear of the obstacle_map") as err:
        load_world(variant(world, "blocked-goal", robot={"goal": goal}))
    assert "\n" not in str(err.value)


@pytest.mark.slow
def test_cave_map_run_reaches_without_collision(tmp_path):
    from kcpmpc.app.cli import main
    out = tmp_path / "run.json"
    assert main(["run", str(EXAMPLES_DIR / "maps" / "cave.json"), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["reached_all"] and d["collision_steps"] == 0
    assert len(d["map_pieces_per_step"]) == d["steps"] + 1 and d["map_pieces"] > 10
    s = load_scenario(EXAMPLES_DIR / "maps" / "cave.json")
    exact = s.occupancy.signed_distance(np.array(d["trajectory"])[:, :2]) - s.agent_radius
    assert d["min_clearance"] == pytest.approx(float(exact.min())) and exact.min() > 0


def test_a_lidar_plant_on_a_mapped_scenario_sees_the_maps_cells():
    """The simulated lidar of a mapped scenario returns on the map's blocked cells (within its
    noise of the exact distance, shapely) and the perception makes obstacles of them."""
    import shapely
    from kcpmpc.perception import LidarPlant
    from kcpmpc.world import Lidar, SystemPlant
    s = load_scenario(EXAMPLES_DIR / "maps" / "cave.json")
    bare = SystemPlant.from_scenario(s)
    plant = LidarPlant(bare, s.system, Lidar(noise_std=0.0), occupancy=s.occupancy)
    plant.reset(s.start)
    scan = plant.scan()
    assert scan.valid.sum() > 0.5 * len(scan.ranges) and plant.obstacles()
    cells = shapely.union_all(shapely.box(*s.occupancy.cell_boxes(np.argwhere(s.occupancy.blocked)).T))
    hits = scan.points()
    assert np.all(shapely.distance(cells, shapely.points(hits)) < 1e-6)
    blind = LidarPlant(SystemPlant.from_scenario(s), s.system, Lidar(noise_std=0.0))
    blind.reset(s.start)
    assert not blind.scan().valid.any()   # the cave scenario has no obstacles but its map


@pytest.mark.slow
def test_cave_map_lidar_run_reaches_without_collision(tmp_path):
    """--obstacles lidar on a mapped scenario: the simulated lidar sees the cave's cells, the MPC
    only the perceived obstacles; judged on the map's exact cell distances."""
    from kcpmpc.app.cli import main
    out = tmp_path / "run.json"
    assert main(["run", str(EXAMPLES_DIR / "maps" / "cave.json"), "--obstacles", "lidar", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["obstacle_source"] == "lidar" and d["reached_all"] and d["collision_steps"] == 0
    s = load_scenario(EXAMPLES_DIR / "maps" / "cave.json")
    exact = s.occupancy.signed_distance(np.array(d["trajectory"])[:, :2]) - s.agent_radius
    assert d["min_clearance"] == pytest.approx(float(exact.min())) and exact.min() > 0
