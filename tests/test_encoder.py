import numpy as np
import pytest
from sklearn.base import clone

from kcpmpc.models.data import Trajectories, collect_random
from kcpmpc.models.encoder import MLPKoopman, MLPLift
from kcpmpc.models.lifting import load_model, make_model
from kcpmpc.world.systems import Unicycle

FAST = dict(hidden=(8, 8), window=5, epochs=40, batch_size=64, learning_rate=1e-2, progress=False)


def quadratic_system(n_episodes=12, steps=20, seed=0):
    """x1+ = 0.9 x1, x2+ = 0.5 x2 + 0.31 x1^2 + 0.1 u: linear in z = [x1, x2, x1^2] (Lusch et al.)."""
    rng = np.random.default_rng(seed)
    data = Trajectories()
    for _ in range(n_episodes):
        x = rng.uniform(-1, 1, 2)
        xs, us = [x], []
        for _k in range(steps):
            u = rng.uniform(-1, 1, 1)
            x = np.array([0.9 * x[0], 0.5 * x[1] + (0.81 - 0.5) * x[0] ** 2 + 0.1 * u[0]])
            xs.append(x)
            us.append(u)
        data.append(np.array(xs), np.array(us))
    return data


@pytest.fixture(scope="module")
def quadratic_model():
    return MLPKoopman(n_features=3, **FAST).fit_trajectories(quadratic_system())


@pytest.fixture(scope="module")
def unicycle_data():
    return collect_random(Unicycle(), 8, 15, seed=0)


@pytest.fixture(scope="module")
def unicycle_model(unicycle_data):
    return make_model("mlp", Unicycle(), 9, **{**FAST, "epochs": 5}).fit_trajectories(unicycle_data)


def test_training_learns_the_missing_feature(quadratic_model):
    m = quadratic_model
    assert m.kind == "mlp"
    assert len(m.val_loss_) == len(m.train_loss_) == m.n_epochs_ + 1
    assert m.val_loss_[m.best_epoch_] < 0.3 * m.val_loss_[0]
    X, U, Xn = quadratic_system(4, 20, seed=1).pairs()
    assert np.sqrt(np.mean((m.predict(X, U) - Xn) ** 2)) < 0.02
    assert m.A_.shape == (3, 3) and m.B_.shape == (3, 1) and m.H_.shape == (1, 3, 3)
    assert np.array_equal(m.C_, np.eye(2, 3))


def test_training_is_deterministic_for_a_seed(quadratic_model):
    data = quadratic_system()
    again = MLPKoopman(n_features=3, **FAST).fit_trajectories(data)
    other = MLPKoopman(n_features=3, **FAST, random_state=1).fit_trajectories(data)
    assert np.array_equal(again.A_, quadratic_model.A_)
    assert np.array_equal(again.lift_.W0_, quadratic_model.lift_.W0_)
    assert not np.allclose(other.A_, quadratic_model.A_)


def test_casadi_lift_and_predict_match_numpy(unicycle_model):
    m = unicycle_model
    rng = np.random.default_rng(3)
    X = rng.uniform([-3, -3, -4], [3, 3, 4], size=(20, 3))
    U = rng.uniform([-1, -2], [1, 2], size=(20, 2))
    g = m.lift_.casadi_function()
    Z = m.lift_.transform(X)
    assert Z.shape == (20, 9)
    assert np.allclose(Z[:, :3], X) and np.allclose(Z[:, 3:5], np.c_[np.cos(X[:, 2]), np.sin(X[:, 2])])
    assert np.abs(np.array(g(X.T)).T - Z).max() < 1e-10
    assert m.lift_.transform(X.reshape(4, 5, 3)).shape == (4, 5, 9)
    fns = m.casadi_functions()
    assert np.abs(np.array(fns["predict"](X.T, U.T)).T - m.predict(X, U)).max() < 1e-10


def test_save_load_round_trip(unicycle_model, unicycle_data, tmp_path):
    path = tmp_path / "mlp.zip"
    unicycle_model.save(path, extra={"note": "x"})
    loaded, extra = load_model(path)
    assert isinstance(loaded, MLPKoopman) and isinstance(loaded.lift_, MLPLift) and extra == {"note": "x"}
    assert loaded.kind == "mlp"
    X, U, _ = unicycle_data.pairs()
    assert np.array_equal(loaded.predict(X, U), unicycle_model.predict(X, U))
    assert np.array_equal(loaded.rollout(X[0], U[:7]), unicycle_model.rollout(X[0], U[:7]))
    assert np.array_equal(loaded.val_loss_, unicycle_model.val_loss_)
    g = loaded.casadi_functions()["lift"]
    assert np.abs(np.array(g(X[:5].T)).T - unicycle_model.lift_state(X[:5])).max() < 1e-12
    # a loaded model can be trained again (its lift parameter is an MLPLift of the same shape)
    loaded.set_params(epochs=1).fit_trajectories(unicycle_data)


def test_clone_and_get_params():
    lift = MLPLift(n_features=7, angle_indices=(2,), hidden=(4, 4), random_state=2)
    assert clone(lift).get_params() == lift.get_params()
    lift.fit(np.random.default_rng(0).normal(size=(30, 3)))
    assert not hasattr(clone(lift), "W0_")
    assert lift.W0_.shape == (4, 4) and lift.W2_.shape == (2, 4) and lift.std_.shape == (4,)
    model = MLPKoopman(n_features=7, angle_indices=(2,), hidden=(4, 4), epochs=3, lift=lift)
    params = model.get_params()
    assert params["epochs"] == 3 and params["weights"] == (1.0, 1.0, 0.3, 1e-3) and params["lift"] is lift
    copy = clone(model)
    assert copy.get_params(deep=False).keys() == model.get_params(deep=False).keys()
    assert copy.epochs == 3 and copy.lift is not lift and not hasattr(copy, "A_")


def test_bad_input_raises(unicycle_data):
    bad = Trajectories([x.copy() for x in unicycle_data.states], list(unicycle_data.inputs))
    bad.states[2][4, 1] = np.nan
    with pytest.raises(ValueError, match="states of episode 2: must be finite"):
        MLPKoopman(angle_indices=(2,), n_features=9, **FAST).fit_trajectories(bad)
    with pytest.raises(ValueError, match="smaller than the state part"):
        MLPKoopman(angle_indices=(2,), n_features=4, **FAST).fit_trajectories(unicycle_data)
    with pytest.raises(ValueError, match="smaller than the state part"):
        MLPLift(n_features=4, angle_indices=(2,)).fit(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="fit_trajectories"):
        MLPKoopman().fit(*unicycle_data.pairs())
    with pytest.raises(ValueError, match="window"):
        MLPKoopman(angle_indices=(2,), n_features=9, **{**FAST, "window": 0}).fit_trajectories(unicycle_data)
    with pytest.raises(ValueError, match="no episode is 30 steps long"):
        MLPKoopman(angle_indices=(2,), n_features=9, **{**FAST, "window": 30}).fit_trajectories(unicycle_data)


@pytest.fixture(scope="module")
def bilinear_model(unicycle_data):
    return make_model("mlp-bilinear", Unicycle(), 9, **{**FAST, "epochs": 5}).fit_trajectories(unicycle_data)


def test_mlp_bilinear_couples_the_input_and_exports_it(bilinear_model, unicycle_model, unicycle_data, tmp_path):
    """z+ = A z + B m(u) + sum_j m_j(u) H_j z with the MLP lift: v cos th is in the span, so one
    step ahead it is exact where Lusch's linear-in-u model is not (unicycle: m(u) = u and its
    degree-2 monomials)."""
    m = bilinear_model
    assert m.kind == "mlp-bilinear" and m.H_.shape == (5, 9, 9) and np.abs(m.H_).max() > 0
    X, U, Xn = collect_random(Unicycle(), 4, 15, seed=5).pairs()
    err = lambda model: np.linalg.norm(model.predict(X, U)[:, :2] - Xn[:, :2], axis=1).max()
    assert err(m) < 1e-6 < 0.01 < err(unicycle_model)
    fns = m.casadi_functions()
    Z = m.lift_state(X[:10])
    assert np.abs(np.array(fns["step"](Z.T, U[:10].T)).T - m.step_lifted(Z, U[:10])).max() < 1e-10
    path = tmp_path / "mlp-bilinear.kcp"
    m.save(path)
    loaded, _ = load_model(path)
    assert loaded.kind == "mlp-bilinear" and np.array_equal(loaded.predict(X, U), m.predict(X, U))


def test_mlp_input_learns_the_input_map_too(unicycle_data, tmp_path):
    """``mlp-input``: two learned input features psi(x, u) join the lifted input; the model's
    numpy step, its CasADi export and a stored copy agree, and psi is part of the step (changing
    its weights changes the prediction)."""
    m = make_model("mlp-input", Unicycle(), 9, **{**FAST, "epochs": 3}).fit_trajectories(unicycle_data)
    assert m.kind == "mlp-input" and m.B_.shape == (9, 14)  # (v, w, psi_1, psi_2) to degree 2
    X, U, _ = unicycle_data.pairs()
    fns = m.casadi_functions()
    Z = m.lift_state(X[:10])
    assert np.abs(np.array(fns["step"](Z.T, U[:10].T)).T - m.step_lifted(Z, U[:10])).max() < 1e-10
    path = tmp_path / "mlp-input.kcp"
    m.save(path)
    loaded, _ = load_model(path)
    assert loaded.kind == "mlp-input" and np.array_equal(loaded.predict(X, U), m.predict(X, U))
    loaded.Wi1_ = loaded.Wi1_ + 1.0
    assert not np.allclose(loaded.predict(X, U), m.predict(X, U))
    with pytest.raises(ValueError, match="learned_inputs"):
        MLPKoopman(angle_indices=(2,), n_features=9, learned_inputs=-1, **FAST).fit_trajectories(unicycle_data)
