"""The MPC on a varying list of measured obstacles (what a sensor perceives: any number, any
outlines, every step): against the fixed-obstacle path with the same obstacles, and with more
obstacles than slots against an MPC built with exactly the nearest ones."""
import numpy as np
import pytest

from kcpmpc.control.mpc import MPC, MPCSettings
from kcpmpc.world.obstacles import Circle, Polygon, Wall
from kcpmpc.world.plant import snapshot
from kcpmpc.world.systems import Unicycle

SYSTEM = Unicycle(dt=0.1)
OBSTACLES = [Circle([0.5, 0.2], 0.2, velocity=[-0.1, 0.05]),
             Polygon([[0.8, -0.6], [1.2, -0.6], [1.0, -0.2]], velocity=[0.0, 0.1]),
             Wall([[0.0, 0.8], [1.0, 0.9], [1.8, 0.7]], 0.1)]
CAPACITY = {"circle": (1, 0), "polygon": (1, 3), "wall": (1, 2)}


@pytest.fixture(scope="module")
def model():
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model
    return make_model("bilinear", SYSTEM, 11).fit_trajectories(collect_random(SYSTEM, 40, 30, seed=0))


def settings(**kw):
    return MPCSettings(solver="daqp", standstill_iterations=0, **kw)


def test_a_varying_list_of_the_same_obstacles_gives_the_fixed_paths_qp_and_inputs(model):
    """An MPC built without obstacles (capacity from min_slots) given the snapshots each step
    builds the same QP, hence takes the same inputs, as one built with the obstacles."""
    fixed = MPC(model, SYSTEM, OBSTACLES, delta=0.05, settings=settings(min_slots=CAPACITY))
    varying = MPC(model, SYSTEM, (), delta=0.05, settings=settings(min_slots=CAPACITY))
    assert varying.problem is fixed.problem
    x = np.array([-0.5, 0.0, 0.0])
    for k in range(12):
        t = 0.1 * k
        seen = [snapshot(o, t) for o in OBSTACLES]
        qa, qb = fixed.qp_data(x, [1.5, 0.0], t, seen), varying.qp_data(x, [1.5, 0.0], t, seen)
        for a, b in zip(qa, qb):
            a, b = (a.toarray(), b.toarray()) if hasattr(a, "toarray") else (a, b)
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9)
        a, b = fixed.step(x, [1.5, 0.0], t, obstacles=seen), varying.step(x, [1.5, 0.0], t, obstacles=seen)
        np.testing.assert_allclose(b.u, a.u, atol=1e-8)
        assert a.status == b.status
        x = SYSTEM.step(x, a.u)


def test_the_list_may_change_length_and_outlines_every_step_and_back(model):
    """Steps with none, some and all of the obstacles (smaller outlines padded to the slots),
    interleaved with steps from the built motion model: each equals an MPC built for that list."""
    mpc = MPC(model, SYSTEM, OBSTACLES, delta=0.05, settings=settings(min_slots=CAPACITY))
    small_wall = Wall([[0.2, 0.7], [0.9, 0.8]], 0.05)
    x = np.array([-0.5, 0.0, 0.0])
    for seen in ([], OBSTACLES[:1], [small_wall, OBSTACLES[0]], None, OBSTACLES, []):
        mpc.reset()
        ours = mpc.qp_data(x, [1.5, 0.0], 0.0, seen)
        built = OBSTACLES if seen is None else seen
        alone = MPC(model, SYSTEM, built, delta=0.05, settings=settings(min_slots=CAPACITY))
        for a, b in zip(alone.qp_data(x, [1.5, 0.0], 0.0), ours):
            a, b = (a.toarray(), b.toarray()) if hasattr(a, "toarray") else (a, b)
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9)


def test_more_obstacles_than_slots_takes_the_nearest_of_each_kind(model):
    """Ten circles on a line into two slots: the same inputs as an MPC built with the two
    nearest only (the others are far beyond one horizon's reach)."""
    circles = [Circle([0.6 + 1.5 * i, 0.1 * (-1) ** i], 0.2) for i in range(10)][::-1]
    mpc = MPC(model, SYSTEM, (), delta=0.05, settings=settings(min_slots={"circle": (2, 0)}))
    nearest = MPC(model, SYSTEM, circles[-2:], delta=0.05, settings=settings())
    x = np.array([-0.5, 0.0, 0.0])
    for k in range(8):
        a = nearest.step(x, [1.5, 0.0], 0.1 * k)
        b = mpc.step(x, [1.5, 0.0], 0.1 * k, obstacles=circles)
        np.testing.assert_allclose(b.u, a.u, atol=1e-8)
        x = SYSTEM.step(x, a.u)


def test_a_kind_without_slots_or_an_outline_larger_than_its_slots_is_one_line(model):
    mpc = MPC(model, SYSTEM, (), settings=settings(min_slots={"polygon": (2, 3)}))
    x = np.array([-0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="measured obstacles of circle, for which the MPC has no slots"):
        mpc.step(x, [1.0, 0.0], obstacles=[Circle([0, 1], 0.1)])
    square = Polygon([[0, 1], [1, 1], [1, 2], [0, 2]])
    with pytest.raises(ValueError, match="a measured polygon of size 4, the MPC's slots hold size 3"):
        mpc.step(x, [1.0, 0.0], obstacles=[square])
