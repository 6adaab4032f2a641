"""Tests of kcpmpc.world.footprint (a long robot's covering discs) against shapely, of the MPC's
rows per disc against the exact signed distances at the rolled-out poses, and of IR-SIM's
rectangle robots read as footprints."""
import math

import casadi as ca
import numpy as np
import pytest
import shapely

from kcpmpc.control.mpc import MPCSettings
from kcpmpc.control.problem import MPCProblem, SlotGroup
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.world import Circle, Footprint, Polygon, Workspace
from kcpmpc.world.systems import Unicycle

RNG = np.random.default_rng(3)
FOOTPRINTS = [Footprint(4.6, 1.6, 1.5), Footprint(1.0, 1.0), Footprint(3.0, 0.5, -0.4, count=2),
              Footprint(0.6, 2.0, 0.1)]


def random_poses(n):
    return np.column_stack([RNG.uniform(-5, 5, (n, 2)), RNG.uniform(-math.pi, math.pi, n)])


@pytest.mark.parametrize("fp", FOOTPRINTS, ids=lambda f: f"{f.length}x{f.width}+{f.offset}")
def test_discs_cover_the_rectangle(fp):
    """At every pose the union of the discs covers the rectangle: shapely's union of the discs
    (polygonised outside the true discs) covers it, and every point of a dense sample of the
    rectangle (its boundary and corners included) lies within r of a centre."""
    r = fp.disc_radius
    quad = 64
    grow = r / math.cos(math.pi / (4 * quad)) - r   # the polygonised disc contains the true one
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 21))
    local = np.column_stack([fp.offset + fp.length * u.ravel(), fp.width * v.ravel()])
    for pose in random_poses(25):
        rect = shapely.Polygon(fp.outline(pose))
        centres = fp.centres(pose)
        discs = shapely.union_all(shapely.buffer(shapely.points(centres), r + grow, quad_segs=quad))
        assert discs.covers(rect)
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pts = pose[:2] + local @ np.array([[c, s], [-s, c]])
        assert shapely.contains_xy(rect.buffer(1e-9), pts[:, 0], pts[:, 1]).all()
        d = np.linalg.norm(pts[:, None, :] - centres[None], axis=-1).min(axis=1)
        assert d.max() <= r + 1e-12


@pytest.mark.parametrize("fp", FOOTPRINTS, ids=lambda f: f"{f.length}x{f.width}+{f.offset}")
def test_disc_clearance_implies_the_rectangles(fp):
    """The smallest clearance of the discs (the MPC's rows) is a lower bound of the rectangle's
    distance (shapely) to random convex obstacles."""
    checked = 0
    for pose in random_poses(60):
        centre = pose[:2] + RNG.uniform(-4, 4, 2)
        ob = shapely.convex_hull(shapely.multipoints(centre + RNG.uniform(-1, 1, (6, 2))))
        rect = shapely.Polygon(fp.outline(pose))
        discs = shapely.distance(ob, shapely.points(fp.centres(pose))).min() - fp.disc_radius
        body = shapely.distance(ob, rect)
        assert body >= discs - 1e-12
        checked += discs > 0
    assert checked > 5   # some poses are clear by the discs, not all are in contact


def test_default_count_and_radius():
    """The default count is the fewest discs of radius <= 1.25 half widths; the radius is the
    half diagonal of a slice; the bounding radius is about the state point."""
    fp = Footprint(4.6, 1.6, 1.5)
    assert fp.count == 4
    assert fp.disc_radius == pytest.approx(math.hypot(4.6 / 8, 0.8))
    assert fp.disc_radius <= 1.25 * 0.8 < math.hypot(4.6 / 6, 0.8)   # three discs are larger
    assert fp.bounding_radius == pytest.approx(math.hypot(3.8, 0.8))
    np.testing.assert_allclose(fp.offsets, 1.5 + np.array([-1.725, -0.575, 0.575, 1.725]))
    assert Footprint(1.0, 2.0).count == 1 and not Footprint(1.0, 2.0).turns
    with pytest.raises(ValueError, match="footprint.width"):
        Footprint(1.0, 0.0)


@pytest.fixture(scope="module")
def unicycle_model():
    system = Unicycle()
    return system, make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 40, 30))


@pytest.mark.parametrize("constraint", ["nonlinear", "halfspace"])
def test_problem_rows_per_disc(unicycle_model, constraint):
    """The safety rows of a footprint are, per obstacle and disc, the obstacle's signed distance
    at the disc's centre at the model's predicted pose, less the discs' radius and the margin
    (the nonlinear form exactly; the half-space form, the same function's expansion, at its
    expansion point: inputs equal to the shifted plan's), and the box's rows per disc. The
    parameters are written here from the problem's documented layout, not by the MPC."""
    system, model = unicycle_model
    fp, N, delta = Footprint(1.2, 0.4, 0.3), 6, 0.05
    box = Workspace([-3, -3], [3, 3])
    obstacles = [Circle([1.5, 0.4], 0.3), Polygon([[0.5, -1.2], [1.2, -1.0], [0.9, -0.5]])]
    slots = [SlotGroup(type(ob), 1, ob.slot_size) for ob in obstacles]
    problem = MPCProblem(model, system, slots, box, fp.disc_radius, MPCSettings(horizon=N), constraint,
                         True, fp)
    x = np.array([0.0, 0.0, 0.3])
    U = np.column_stack([np.full(N, 0.8), np.linspace(-0.5, 0.5, N)])
    # both forms roll the model out linearised along the shifted plan's inputs: at ubar = U the
    # rollout is the model's own, and the half-space rows are at their expansion point
    parts = [x, U.ravel(), np.tile([2.0, 0.0], N), np.zeros(2), np.full(N, delta)]
    for ob in obstacles:   # its parameters, its anchor as its translation at every step, radius 0
        parts += [ob.pack(ob.slot_size), np.tile(ob.anchor, N), np.zeros(N)]
    theta = np.concatenate(parts)
    assert theta.size == problem.n_theta
    w = np.concatenate([U.ravel(), np.zeros(problem.n_w - U.size)])
    rows = np.asarray(ca.Function("g", [problem.w, problem.theta], [problem.g_safe])(w, theta)).ravel()
    expected = []
    for pose in model.rollout(x, U)[1:]:
        centres = fp.centres(pose)
        for ob in obstacles:
            expected += list(np.asarray(ob.signed_distance(centres)) - fp.disc_radius - delta)
        A, b = box.halfspaces(fp.disc_radius)
        expected += list((centres @ A.T + b - delta).ravel())
    per_step = len(expected) // N
    assert per_step == fp.count * (len(obstacles) + 4)
    np.testing.assert_allclose(rows[:N * per_step], expected, atol=1e-6)
