import numpy as np
import pytest

from kcpmpc.models.data import Trajectories, collect_closed_loop, collect_random
from kcpmpc.world.systems import KinematicBicycle, Unicycle, make_system, system_names


@pytest.mark.parametrize("name", ["unicycle", "bicycle"])
def test_casadi_step_equals_numpy(name):
    system = make_system(name)
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (20, system.n_x))
    U = rng.uniform(system.u_lower, system.u_upper, (20, system.n_u))
    f = system.casadi_step()
    batch = system.step(X, U)
    for x, u, xn in zip(X, U, batch):
        assert np.allclose(np.asarray(f(x, u)).ravel(), xn, atol=1e-12)


def test_unicycle_matches_paper():
    s = Unicycle(dt=0.1)
    xn = s.step(np.array([1.0, 2.0, np.pi / 2]), np.array([1.0, 0.5]))
    assert np.allclose(xn, [1.0, 2.1, np.pi / 2 + 0.05])
    assert s.n_x == 3 and s.n_u == 2
    assert np.allclose(s.u_lower, [-1, -2]) and np.allclose(s.u_upper, [1, 2])


def test_bicycle_turns_with_steering_and_speed():
    s = KinematicBicycle(dt=0.1, wheelbase=0.5)
    xn = s.step(np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.0, 0.3]))
    assert xn[2] == pytest.approx(0.1 * np.tan(0.3) / 0.5)
    assert xn[3] == 1.0
    assert np.allclose(s.stop_input(np.array([0, 0, 0, 0.1])), [-1.0, 0.0])


def test_registry_errors_list_known_names():
    assert system_names() == ["bicycle", "unicycle"]
    with pytest.raises(ValueError, match="known: bicycle, unicycle"):
        make_system("segway")
    with pytest.raises(ValueError, match="dt"):
        make_system("unicycle", dt=-0.1)
    with pytest.raises(ValueError, match="mass: unknown parameter of system 'unicycle'; "
                       "valid: dt, u_lower, u_upper"):
        make_system("unicycle", mass=3.0)
    with pytest.raises(ValueError, match="did you mean 'wheelbase'"):
        make_system("bicycle", wheelbse=3.0)
    with pytest.raises(ValueError, match="lower < upper"):
        Unicycle(u_lower=[1, 1], u_upper=[0, 2])


def test_collect_random_is_seeded_and_split_by_episode(tmp_path):
    s = Unicycle()
    a = collect_random(s, 10, 20, seed=3)
    b = collect_random(s, 10, 20, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(a.states, b.states))
    assert a.n_samples == 200
    assert np.all(a.inputs[0] >= s.u_lower) and np.all(a.inputs[0] <= s.u_upper)
    train, val = a.split(0.3, seed=0)
    assert train.n_episodes == 7 and val.n_episodes == 3
    ids = {id(x) for x in train.states} & {id(x) for x in val.states}
    assert not ids
    a.save(tmp_path / "d.npz", s)
    c = Trajectories.load(tmp_path / "d.npz", s)
    assert all(np.array_equal(x, y) for x, y in zip(a.states, c.states))
    X, W = a.windows(5)
    assert X.shape == (10 * 16, 6, 3) and W.shape == (160, 5, 2)


def test_collect_closed_loop_uses_controller_and_noise():
    s = Unicycle()
    data = collect_closed_loop(s, lambda x, k: np.array([1.0, 0.0]), [np.zeros(3)], steps=10)
    assert np.allclose(data.states[0][-1], [1.0, 0.0, 0.0])
    noisy = collect_closed_loop(s, lambda x, k: np.array([1.0, 0.0]), [np.zeros(3)], steps=10,
                                process_std=[0.01, 0.01, 0.01], seed=1)
    assert not np.allclose(noisy.states[0][-1], [1.0, 0.0, 0.0])
    assert np.allclose(noisy.inputs[0], [1.0, 0.0])  # commanded input is recorded
