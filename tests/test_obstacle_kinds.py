"""Obstacle kinds carry their own maths: every kind's numpy and CasADi distances agree, its
half-spaces are lower bounds, its scenario objects round-trip; the wall against shapely; and a
kind defined here, outside kcpmpc, runs through the MPC, the reference generator and the plot."""
import json
from typing import Any, List, Tuple

import casadi as ca
import numpy as np
import pytest

from kcpmpc.world.obstacles import (INERT_AT, Circle, Obstacle, ObstacleSet, Polygon, Wall,
                              obstacle_from_dict, obstacle_kind_names, register_obstacle_kind,
                              unregister_obstacle_kind)
from kcpmpc.world.obstacles.base import read_keys
from kcpmpc.core.validation import check_vector


class AABox(Obstacle):
    """An axis-aligned box: ``center`` and ``half`` (half-sizes), exact signed distance
    ||max(|q| - h, 0)|| outside, max(|q| - h) inside (q = p - centre)."""

    shape = "aabox"

    def __init__(self, center, half, velocity=(0.0, 0.0), reverse_every=None):
        self.center = check_vector("center", center, 2)
        self.half = check_vector("half", half, 2)
        if np.any(self.half <= 0):
            raise ValueError("half: must be > 0")
        super().__init__(velocity, reverse_every)

    @property
    def reference_point(self) -> np.ndarray:
        return self.center

    @property
    def anchor(self) -> np.ndarray:
        return self.center

    @classmethod
    def param_count(cls, size: int) -> int:
        return 2

    def pack(self, size: int) -> np.ndarray:
        return self.half.copy()

    @classmethod
    def inert(cls, size: int) -> Tuple[np.ndarray, np.ndarray]:
        return np.full(2, 1e-3), np.full(2, INERT_AT)

    @classmethod
    def stacked_distance(cls, p: np.ndarray, params: np.ndarray, size: int) -> np.ndarray:
        q = np.abs(p) - params
        outside = np.hypot(np.maximum(q[..., 0], 0.0), np.maximum(q[..., 1], 0.0))
        return np.where(np.max(q, axis=-1) > 0, outside, np.max(q, axis=-1))

    @classmethod
    def casadi_distance(cls, p: Any, params: Any, size: int) -> Any:
        qx, qy = ca.fabs(p[0]) - params[0], ca.fabs(p[1]) - params[1]
        inside = ca.fmax(qx, qy)
        outside = ca.sqrt(ca.fmax(qx, 0) ** 2 + ca.fmax(qy, 0) ** 2 + 1e-16)
        return ca.if_else(inside > 0, outside, inside)

    def static_halfspaces(self, p: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        q = p - self.center
        nearest = np.clip(q, -self.half, self.half)
        d = q - nearest
        dist = np.hypot(d[:, 0], d[:, 1])
        face = np.argmax(np.abs(q) - self.half, axis=1)
        normal = np.zeros_like(q)
        normal[np.arange(len(q)), face] = np.sign(q[np.arange(len(q)), face]) + (q[np.arange(len(q)), face] == 0)
        a = np.where((dist > 1e-12)[:, None], d / np.where(dist > 1e-12, dist, 1.0)[:, None], normal)
        corner = self.center + np.where(dist[:, None] > 1e-12, nearest, normal * self.half)
        return a[:, None, :], -(a * corner).sum(axis=1)[:, None]

    def bounding_circle(self):
        return self.center, float(np.hypot(*self.half))

    def outline(self, t, grow=0.0, n=96) -> List[np.ndarray]:
        from kcpmpc.world.obstacles.base import support_outline
        c = self.center_at(t)
        corners = c + self.half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])
        return [support_outline(corners, grow, n) if grow > 0 else corners]

    def patch(self, t=0.0, **kw):
        from matplotlib import patches
        return patches.Polygon(self.outline(t)[0], closed=True, **kw)

    def move_patch(self, patch, t):
        patch.set_xy(self.outline(t)[0])

    def translated(self, offset):
        return AABox(self.center + offset, self.half)

    def shape_dict(self) -> dict:
        return {"center": self.center.tolist(), "half": self.half.tolist()}

    @classmethod
    def from_dict(cls, d):
        motion = read_keys(d, cls.shape, {"center", "half"}, set())
        return cls(d["center"], d["half"], **motion)


@pytest.fixture
def aabox():
    register_obstacle_kind(AABox)
    yield AABox
    unregister_obstacle_kind("aabox")
    assert "aabox" not in obstacle_kind_names()


def examples():
    return [Circle([0.3, -0.2], 0.4, velocity=[0.1, 0.0]),
            Polygon([[0.0, 0.0], [1.0, 0.2], [0.8, 1.0], [-0.1, 0.7]]),
            Wall([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [2.0, 0.5]], 0.2, velocity=[0.0, -0.1],
                 reverse_every=2.0),
            Wall([[-1.0, 0.5], [1.0, -0.5]], 0.0),
            AABox([0.2, 0.1], [0.5, 0.25])]


def points(n=400, seed=0):
    return np.random.default_rng(seed).uniform(-2.5, 3.0, (n, 2))


@pytest.mark.parametrize("index", range(5))
def test_numpy_and_casadi_distances_agree(aabox, index):
    ob = examples()[index]
    size = ob.slot_size + 2   # padded slots give the same distance
    p, f = ca.SX.sym("p", 2), ca.SX.sym("f", ob.param_count(size))
    h = ca.Function("h", [p, f], [ca.mmin(ob.casadi_distance(p, f, size))])
    P = points()
    expected = ob.signed_distance(P)
    got = np.array([float(h(q - ob.anchor, ob.pack(size))) for q in P])
    np.testing.assert_allclose(got, expected, atol=1e-7)
    stacked = ob.stacked_distance((P - ob.anchor)[:, None], ob.pack(size)[None], size)[:, 0]
    np.testing.assert_allclose(stacked, expected, atol=1e-12)
    # an inert slot is far from everything
    params, move = ob.inert(size)
    far = ob.stacked_distance((P - move)[:, None], params[None], size)
    assert np.all(far > 0.5 * INERT_AT)


@pytest.mark.parametrize("index", range(5))
def test_halfspaces_are_lower_bounds_tight_at_the_reference(aabox, index):
    ob = examples()[index]
    P = points(300, seed=1)
    t = 0.7
    for p_ref in points(40, seed=2):
        A, c = ob.halfspaces(p_ref, t, radius=0.1)
        np.testing.assert_allclose(np.linalg.norm(A, axis=1), 1.0)
        bound = (P @ A.T + c).min(axis=1)
        assert np.all(bound <= ob.signed_distance(P, t, 0.1) + 1e-9)
        sd = ob.signed_distance(p_ref, t, 0.1)
        if sd > 0:
            assert (A @ p_ref + c).min() == pytest.approx(sd, abs=1e-9)


@pytest.mark.parametrize("index", range(5))
def test_scenario_objects_round_trip(aabox, index):
    ob = examples()[index]
    again = obstacle_from_dict(json.loads(json.dumps(ob.to_dict())))
    assert type(again) is type(ob) and again == ob
    np.testing.assert_array_equal(again.signed_distance(points(), 1.3), ob.signed_distance(points(), 1.3))


def test_obstacle_set_stacks_every_kind_as_the_obstacles_do(aabox):
    obs = examples()
    P, t = points(), 0.9
    expected = np.min([ob.signed_distance(P, t) for ob in obs], axis=0)
    np.testing.assert_allclose(ObstacleSet(obs).min_signed_distance(P, t), expected, atol=1e-12)


def test_wall_distance_is_shapely_buffer():
    """Outside, the distance to the buffered polyline; inside, negative, and the deepest
    capsule's depth: the union's depth away from the joints, at most it near one."""
    shapely = pytest.importorskip("shapely")
    vertices = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [2.0, 0.3]]
    wall = Wall(vertices, 0.3)
    region = shapely.LineString(vertices).buffer(0.15, quad_segs=256)
    rng = np.random.default_rng(3)
    P = np.vstack([points(500, seed=3), rng.uniform([-0.2, -0.2], [2.1, 1.1], (1500, 2))])
    sd = wall.signed_distance(P)
    inside = np.array([region.contains(shapely.Point(p)) for p in P])
    outside_d = np.array([region.distance(shapely.Point(p)) for p in P[~inside]])
    np.testing.assert_allclose(sd[~inside], outside_d, atol=1e-4)
    depth = np.array([region.exterior.distance(shapely.Point(p)) for p in P[inside]])
    joints = np.array(vertices[1:-1])
    single = np.linalg.norm(P[inside][:, None] - joints, axis=-1).min(axis=1) > 0.45
    assert inside.sum() > 100 and single.sum() > 50 and np.all(sd[inside] < 0)
    np.testing.assert_allclose(sd[inside][single], -depth[single], atol=1e-4)
    assert np.all(sd[inside] >= -depth - 1e-4)


def test_wall_input_errors_are_one_line():
    with pytest.raises(ValueError, match="vertices: vertex 1 and the next one coincide"):
        Wall([[0, 0], [1, 0], [1, 0]], 0.1)
    with pytest.raises(ValueError, match="thickness"):
        Wall([[0, 0], [1, 0]], -0.1)
    with pytest.raises(ValueError, match=r"unknown key 'thicknes' for a wall \(did you mean 'thickness'\?\)"):
        obstacle_from_dict({"shape": "wall", "vertices": [[0, 0], [1, 0]], "thicknes": 0.1})
    with pytest.raises(ValueError, match="vertices: required for a wall"):
        obstacle_from_dict({"shape": "wall"})


def test_registry_refuses_a_taken_name_and_unknown_kinds(aabox):
    class Other(AABox):
        pass
    with pytest.raises(ValueError, match="already registered"):
        register_obstacle_kind(Other)
    with pytest.raises(ValueError, match="shape: must be .*'aabox'"):
        obstacle_from_dict({"shape": "ellipse"})


def wall_scenario():
    from kcpmpc.world.scenario import parse_scenario
    return parse_scenario({
        "name": "wall", "system": {"name": "unicycle"}, "start": [-1.5, 0.0, 0.0],
        "targets": [[1.5, 0.0]], "agent_radius": 0.1, "max_steps": 120,
        "workspace": {"lower": [-2.5, -2.0], "upper": [2.5, 2.0]},
        "obstacles": [{"shape": "wall", "vertices": [[0.0, -0.6], [0.0, 0.4], [0.4, 0.8]],
                       "thickness": 0.1}]})


def test_wall_scenario_file_round_trip(tmp_path):
    from kcpmpc.world.scenario import load_scenario
    scenario = wall_scenario()
    path = tmp_path / "wall.json"
    path.write_text(json.dumps(scenario.to_dict()))
    again = load_scenario(path)
    assert again == scenario
    assert again.obstacles[0] == Wall([[0.0, -0.6], [0.0, 0.4], [0.4, 0.8]], 0.1)
    assert json.loads(path.read_text())["obstacles"][0] == {
        "shape": "wall", "vertices": [[0.0, -0.6], [0.0, 0.4], [0.4, 0.8]], "thickness": 0.1}


def closed_loop(model, system, obstacles, steps=60):
    """The MPC (DAQP) with the reference generator from (-1.5, 0) toward (1.5, 0): the clearance
    of every step, and the final position."""
    from kcpmpc.control.mpc import MPC, MPCSettings
    from kcpmpc.planning.reference import ReferenceGenerator
    mpc = MPC(model, system, obstacles, radius=0.1, delta=0.05, settings=MPCSettings(solver="daqp"))
    ref = ReferenceGenerator(workspace=((-2.5, -2.0), (2.5, 2.0)))
    x = np.array([-1.5, 0.05, 0.0])
    target = np.array([1.5, 0.0])
    clearance = []
    for k in range(steps):
        waypoint = ref(x[:2], target, obstacles, 0.1 * k, 0.05, 0.1)
        step = mpc.step(x, waypoint, t=0.1 * k)
        assert not step.failed
        x = system.step(x, step.u)
        clearance.append(ObstacleSet(obstacles).min_signed_distance(x[:2], 0.1 * (k + 1), 0.1))
    return np.array(clearance), x


def test_a_kind_defined_outside_kcpmpc_runs_the_mpc_reference_and_plot(aabox, unicycle, unicycle_bilinear, tmp_path):
    from kcpmpc.app.plotting import plot_trajectory
    from kcpmpc.world.scenario import parse_scenario
    from kcpmpc.control.controllers import run_scenario
    box = AABox([0.0, 0.0], [0.3, 0.5])
    clearance, x = closed_loop(unicycle_bilinear, unicycle, [box])
    assert clearance.min() >= 0.0
    assert x[0] > 0.3                                   # went past the box
    scenario = parse_scenario({
        "name": "box", "system": {"name": "unicycle"}, "start": [-1.5, 0.05, 0.0],
        "targets": [[1.5, 0.0]], "agent_radius": 0.1, "max_steps": 150,
        "obstacles": [box.to_dict(), {"shape": "aabox", "center": [0.8, 1.2], "half": [0.2, 0.2],
                                      "velocity": [0.0, -0.2], "reverse_every": 3.0}]})
    result = run_scenario(scenario, unicycle_bilinear, "rg", delta=0.05, max_steps=150)
    assert result.min_clearance >= 0.0 and result.reached_all
    fig = plot_trajectory(scenario, result, n_snapshots=3)
    drawn = [p for p in fig.axes[0].patches if p.get_gid() == "obstacle"]
    assert len(drawn) == 1 + 3
    np.testing.assert_allclose(drawn[0].get_xy()[:4], box.outline(0.0)[0])
    fig.savefig(tmp_path / "box.png")
    assert (tmp_path / "box.png").stat().st_size > 1000


def test_mpc_keeps_clear_of_a_wall(unicycle, unicycle_bilinear):
    wall = wall_scenario().obstacles[0]
    clearance, x = closed_loop(unicycle_bilinear, unicycle, [wall], steps=80)
    assert clearance.min() >= 0.0
    assert x[0] > 0.1


IRSIM_WALL_WORLD = """
world: {height: 10, width: 10, step_time: 0.1, sample_time: 0.1, offset: [0, 0]}
robot:
  - kinematics: {name: 'diff'}
    shape: {name: 'circle', radius: 0.2}
    state: [1, 1, 0]
    goal: [9, 9, 0]
    behavior: {name: 'dash'}
    sensors:
      - {type: 'lidar2d', range_min: 0, range_max: 5, angle_range: 3.14, number: 20}
obstacle:
  - shape: {name: 'circle', radius: 1.0}
    state: [5, 5, 0]
  - shape: {name: 'linestring', vertices: [[10, 5], [4, 0], [6, 7]]}
    state: [0, 0, 0]
"""


def test_irsim_linestrings_are_walls(tmp_path):
    pytest.importorskip("irsim")
    from kcpmpc.integrations.irsim import IRSimPlant, load_world
    path = tmp_path / "walls.yaml"
    path.write_text(IRSIM_WALL_WORLD)
    world = load_world(path)
    wall = world.obstacles[1]
    assert wall == Wall([[10, 5], [4, 0], [6, 7]], 0.0)
    plant = IRSimPlant(world)
    plant.reset()
    # the judge's clearance is the distance to the polyline less the robot's radius
    expected = min(ob.signed_distance(np.array([1.0, 1.0]), 0.0, 0.2) for ob in world.obstacles)
    assert plant.clearance()[0] == pytest.approx(expected)
    assert not plant.collided()


def test_a_kind_from_an_entry_point_is_loaded_by_name(monkeypatch):
    """An installed package's ``kcpmpc.obstacles`` entry point is loaded when its name is read."""
    from importlib import metadata

    import kcpmpc.world.obstacles.registry as registry
    ep = metadata.EntryPoint(name="aabox", value=f"{__name__}:AABox", group=registry.OBSTACLE_ENTRY_POINTS)
    broken = metadata.EntryPoint(name="broken", value=f"{__name__}:Missing", group=registry.OBSTACLE_ENTRY_POINTS)
    real = metadata.entry_points
    monkeypatch.setattr(metadata, "entry_points", lambda **kw: [ep, broken]
                        if kw.get("group") == registry.OBSTACLE_ENTRY_POINTS else real(**kw))
    try:
        assert {"aabox", "broken"} <= set(obstacle_kind_names())
        box = obstacle_from_dict({"shape": "aabox", "center": [0, 0], "half": [1, 2]})
        assert type(box) is AABox and box.signed_distance([3.0, 0.0]) == pytest.approx(2.0)
        with pytest.raises(ValueError, match="cannot load the entry point 'broken'"):
            obstacle_from_dict({"shape": "broken"})
    finally:
        unregister_obstacle_kind("aabox")


def test_each_kinds_stack_equals_its_members_packs_at_any_slot_size():
    """``stack`` (one gather per kind) is ``pack`` of every member, stacked, at slot sizes from
    the largest member's up (the varying list's path packs through it)."""
    import numpy as np
    from kcpmpc.world.obstacles import Circle, Polygon, Wall
    rng = np.random.default_rng(3)
    polygons = [Polygon(np.c_[np.cos(a), np.sin(a)] * rng.uniform(0.2, 1.0) + rng.normal(size=2))
                for a in (np.sort(rng.uniform(0, 2 * np.pi, n)) for n in (3, 5, 4, 6))]
    walls = [Wall(rng.normal(size=(n + 1, 2)), rng.uniform(0, 0.3)) for n in (1, 3, 2)]
    circles = [Circle(rng.normal(size=2), r) for r in (0.1, 0.5)]
    for members in (polygons, walls, circles):
        kind = type(members[0])
        for size in range(max(o.slot_size for o in members), 8):
            expected = np.array([o.pack(size) for o in members])
            np.testing.assert_array_equal(kind.stack(members, size), expected)
        assert kind.stack([], 6).shape == (0, kind.param_count(6))
    # the anchors per kind and of a mixed list, and the positions per kind, as the obstacles give them
    from kcpmpc.world.obstacles import anchor_points, kind_index
    mixed = [circles[0], polygons[0], walls[0], polygons[1], circles[1], walls[1]]
    for members in (polygons, walls, circles, mixed):
        np.testing.assert_array_equal(anchor_points(members), np.array([o.anchor for o in members]))
    by_kind, others = kind_index(mixed)
    assert {k: v.tolist() for k, v in by_kind.items()} == {Circle: [0, 4], Polygon: [1, 3], Wall: [2, 5]}
    assert others == []
    # built in one pass: each ring's parameters and each polyline's mean as the constructors give them
    rings = np.stack([Polygon(np.c_[np.cos(a), np.sin(a)] + c).vertices
                      for a, c in ((np.linspace(0, 2 * np.pi, 6, endpoint=False), (1.0, 2.0)),
                                   (np.linspace(0.3, 2 * np.pi + 0.3, 6, endpoint=False), (-1.0, 0.5)))])
    for built in Polygon.from_rings(rings):
        np.testing.assert_allclose(built.params, Polygon(built.vertices).pack(6), atol=1e-12)
    v = rng.normal(size=(6, 2))
    for built, (a, b) in zip(Wall.from_polylines(v, [(0, 3), (2, 6)], 0.2), [(0, 3), (2, 6)]):
        np.testing.assert_allclose(built.reference_point, Wall(v[a:b], 0.2).reference_point, atol=1e-12)
        np.testing.assert_allclose(built.pack(3), Wall(v[a:b], 0.2).pack(3), atol=1e-12)
