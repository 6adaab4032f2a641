import inspect

import numpy as np
import pytest
from sklearn.base import clone

from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import (LIFTS, KoopmanModel, StateRBFLift, fit_model, lift_names, load_model, make_model,
                            rbf_model, register_lift)
from kcpmpc.world.systems import Unicycle, make_system


@pytest.fixture(scope="module")
def unicycle_data():
    return collect_random(Unicycle(), 60, 40, seed=0).split(0.25, seed=0)


def test_edmd_recovers_known_linear_system():
    rng = np.random.default_rng(0)
    A = np.array([[0.9, 0.1, 0.0], [0.0, 0.95, 0.05], [0.02, 0.0, 0.8]])
    B = np.array([[0.0, 0.1], [0.1, 0.0], [0.05, 0.05]])
    X = rng.normal(size=(500, 3))
    U = rng.normal(size=(500, 2))
    model = KoopmanModel(lift=StateRBFLift(n_features=3)).fit(X, U, X @ A.T + U @ B.T)
    assert np.abs(model.A_ - A).max() < 1e-8
    assert np.abs(model.B_ - B).max() < 1e-8


def test_bilinear_is_exact_on_unicycle_position_linear_is_not(unicycle_data):
    train, val = unicycle_data
    X, U, Xn = val.pairs()
    bil = make_model("bilinear", Unicycle(), 11).fit_trajectories(train)
    lin = make_model("edmd", Unicycle(), 11).fit_trajectories(train)
    err_b = np.linalg.norm(bil.predict(X, U)[:, :2] - Xn[:, :2], axis=1)
    err_l = np.linalg.norm(lin.predict(X, U)[:, :2] - Xn[:, :2], axis=1)
    step = np.linalg.norm(Xn[:, :2] - X[:, :2], axis=1)
    assert err_b.max() < 1e-6
    assert np.median(err_l) > 0.5 * np.median(step)  # the linear lift misses v cos(theta)
    assert bil.lift_dim_ == 11 and bil.A_.shape == (11, 11) and bil.H_.shape == (5, 11, 11)  # v, w, v^2, v w, w^2


@pytest.mark.parametrize("lift", ["edmd", "bilinear"])
@pytest.mark.parametrize("kernel", ["thin_plate", "gaussian"])
def test_casadi_exports_equal_numpy_and_round_trip(tmp_path, unicycle_data, lift, kernel):
    train, val = unicycle_data
    model = make_model(lift, Unicycle(), 11)
    model.lift.kernel = kernel
    model.fit_trajectories(train)
    rng = np.random.default_rng(1)
    X = rng.uniform([-3, -3, -np.pi], [3, 3, np.pi], (25, 3))
    U = rng.uniform([-1, -2], [1, 2], (25, 2))
    fns = model.casadi_functions()
    Z = model.lift_state(X)
    for x, u, z in zip(X, U, Z):
        assert np.abs(np.asarray(fns["lift"](x)).ravel() - z).max() < 1e-10
        zn = model.step_lifted(z[None], u[None])[0]
        assert np.abs(np.asarray(fns["step"](z, u)).ravel() - zn).max() < 1e-10
        assert np.abs(np.asarray(fns["readout"](z)).ravel() - model.decode(z[None])[0]).max() < 1e-10
    path = tmp_path / "m.kcp"
    model.save(path, extra={"note": "x"})
    loaded, extra = load_model(path)
    assert extra == {"note": "x"}
    assert np.array_equal(loaded.predict(X, U), model.predict(X, U))
    assert np.array_equal(loaded.rollout(X[0], U[:5]), model.rollout(X[0], U[:5]))
    g = loaded.casadi_functions()["lift"]
    assert np.abs(np.asarray(g(X[0])).ravel() - Z[0]).max() < 1e-10


def test_rollout_matches_repeated_lifted_steps(unicycle_data):
    train, _ = unicycle_data
    model = make_model("bilinear", Unicycle(), 11).fit_trajectories(train)
    U = np.tile([0.5, 0.3], (10, 1))
    x0 = np.array([0.0, 0.0, 0.2])
    traj = model.rollout(x0, U)
    batch = model.rollout_batch(x0[None], U[None])[0]
    assert traj.shape == (11, 3) and np.allclose(traj, batch)
    x = x0
    for u in U:  # the true unicycle: position error stays small over 10 steps
        x = Unicycle().step(x, u)
    assert np.linalg.norm(traj[-1, :2] - x[:2]) < 0.05


def test_clone_and_get_params():
    given = dict(n_features=9, kernel="gaussian", angle_indices=(2,), random_state=4)
    lift = StateRBFLift(**given)
    params = lift.get_params()
    # scikit-learn's contract: the parameters are the constructor's arguments, as given
    assert set(params) == set(inspect.signature(StateRBFLift).parameters)
    assert {k: params[k] for k in given} == given
    twin = clone(lift)
    assert twin.get_params() == params and not hasattr(twin, "centers_")
    assert lift.fit(np.random.default_rng(0).normal(size=(100, 3))) is lift
    assert lift.blocks_[-1].centers_.shape == (4, 4)  # the RBF block: 9 - 3 - 2 centres


def test_bad_input_is_named():
    X = np.zeros((10, 3))
    X[2, 1] = np.nan
    with pytest.raises(ValueError, match="X: must be finite"):
        StateRBFLift(angle_indices=(2,)).fit(X)
    with pytest.raises(ValueError, match="smaller than the state"):
        StateRBFLift(n_features=4, angle_indices=(2,)).fit(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="smaller than the state"):
        make_model("edmd", Unicycle(), 2)
    with pytest.raises(ValueError, match="unknown lift 'deep'"):
        make_model("deep", Unicycle())
    with pytest.raises(ValueError, match="X_next: must have 3 columns"):
        KoopmanModel().fit(np.zeros((10, 3)), np.zeros((10, 2)), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="same number of rows"):
        KoopmanModel().fit(np.zeros((10, 3)), np.zeros((9, 2)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="kernel"):
        StateRBFLift(kernel="cubic").fit(np.ones((20, 2)))


def test_bicycle_lift_works():
    s = make_system("bicycle")
    data = collect_random(s, 20, 30, seed=0)
    model = make_model("bilinear", s, 14).fit_trajectories(data)  # speed x cos/sin heading in z
    X, U, Xn = data.pairs()
    assert np.linalg.norm(model.predict(X, U)[:, :2] - Xn[:, :2], axis=1).max() < 1e-6


@pytest.fixture
def user_lift():
    """A user's lift ``thin-edmd`` (EDMDc on a Gaussian RBF lift) for one test, forgotten after it."""
    def factory(system, dim, seed, **options):
        model = rbf_model(system, dim, seed, **options)
        model.lift.set_params(kernel="gaussian")
        return model

    register_lift("gauss-edmd", factory)
    yield factory
    del LIFTS["gauss-edmd"]


def test_a_registered_lift_is_made_and_chosen_by_name(user_lift, unicycle_data):
    assert lift_names() == ("edmd", "bilinear", "saturation", "mlp", "mlp-bilinear", "mlp-input", "gauss-edmd")
    model = make_model("gauss-edmd", Unicycle(), 11, seed=3, ridge=1e-9)
    assert (model.lift.kernel, model.lift.random_state, model.ridge, model.bilinear) == ("gaussian", 3, 1e-9, False)
    with pytest.raises(ValueError, match="dim: lift dimension 4 is smaller than the state part"):
        make_model("gauss-edmd", Unicycle(), 4)
    train, _ = unicycle_data
    chosen, report = fit_model("auto", Unicycle(), train, candidates=("gauss-edmd", "bilinear"))
    assert set(report["validation"]) == {"gauss-edmd", "bilinear"} and report["lift"] == "bilinear"
    with pytest.raises(ValueError, match="must be callable"):
        register_lift("broken", 42)


def test_mlp_lifts_are_registered_by_the_encoder_and_built_with_the_systems_structure():
    from kcpmpc.models.encoder import MLPKoopman
    bicycle = make_system("bicycle")
    for name, bilinear, learned in (("mlp", False, 0), ("mlp-bilinear", True, 0), ("mlp-input", True, 2)):
        model = make_model(name, bicycle, 20, seed=2)
        assert type(model) is MLPKoopman and model.kind == name
        assert (model.bilinear, model.learned_inputs, model.random_state) == (bilinear, learned, 2)
        assert (model.angle_indices, model.product_indices, model.product_degree) == ((2,), (3,), 2)
        assert (model.inputs is not None) == bilinear  # the bicycle's lifted input
