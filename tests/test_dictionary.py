"""Composable dictionaries: blocks written once for numpy and CasADi, fitted blocks, user features
registered by name, nested estimators in model files, and the lifted inputs that make the
kinematic bicycle accurate over the horizon."""
import numpy as np
import pytest
from sklearn.base import clone

from kcpmpc.models.data import collect_random
from kcpmpc.models.dictionary import (RBF, Components, Custom, Dictionary, Inputs, Map, Polynomial, Product,
                               Saturation, State, Trig, register_feature)
from kcpmpc.models.lifting import KoopmanModel, evaluate_model, fit_model, load_model, make_model
from kcpmpc.world.systems import make_system


@register_feature("test_speed_turn")
def speed_turn(x, u, m):
    return [x[3] * m.tan(u[1]), m.cos(x[2]) * u[0]]


@pytest.fixture(scope="module")
def bicycle():
    system = make_system("bicycle")
    return system, collect_random(system, 60, 40, seed=0)


def test_blocks_equal_their_definition_in_numpy_and_casadi(bicycle):
    system, data = bicycle
    X, U, Xn = data.pairs()
    state = Dictionary([State(), Trig((2,)), Product([Polynomial((3,), degree=2), Trig((2,))]),
                        Polynomial((0, 1), degree=2), RBF(3, "gaussian", (2,))]).fit(X)
    Z = state.transform(X)
    x, y, th, v = X.T
    c, s = np.cos(th), np.sin(th)
    expected = np.c_[X, c, s, v * c, v * s, v ** 2 * c, v ** 2 * s, x, y, x * x, x * y, y * y]
    assert Z.shape == (len(X), 18) and np.allclose(Z[:, :15], expected)
    assert np.all((Z[:, 15:] > 0) & (Z[:, 15:] <= 1))  # Gaussians
    g = state.casadi_function()
    assert np.abs(np.array(g(X[:20].T)).T - Z[:20]).max() < 1e-12
    assert state.transform(X.reshape(2, -1, 4)).shape == (2, len(X) // 2, 18)

    inputs = Dictionary([Inputs(), Map("tan", inputs=(1,)), Components(state=(3,), inputs=(0,)),
                         Custom("test_speed_turn")], inputs=True).fit(X, U, Xn)
    W = inputs.transform(X, U)
    assert np.allclose(W, np.c_[U, np.tan(U[:, 1]), v, U[:, 0], v * np.tan(U[:, 1]), c * U[:, 0]])
    h = inputs.casadi_function()
    assert np.abs(np.array(h(X[:20].T, U[:20].T)).T - W[:20]).max() < 1e-12


def test_saturation_recovers_the_drive(bicycle):
    system, data = bicycle
    X, U, Xn = data.pairs()
    sat = Saturation(state=3, input=0).fit(X, U, Xn)
    assert sat.gain_ == pytest.approx(system.dt, rel=1e-9)
    assert (sat.lower_, sat.upper_) == pytest.approx((-system.max_reverse, system.max_speed))
    w = Dictionary([sat], inputs=True).fit(X, U, Xn).transform(X, U)[:, 0]
    assert np.abs(w - Xn[:, 3]).max() < 1e-12


def test_bad_blocks_are_named(bicycle):
    _, data = bicycle
    X, U, Xn = data.pairs()
    with pytest.raises(ValueError, match="unknown feature 'nope'"):
        Dictionary([State(), Custom("nope")]).fit(X)
    with pytest.raises(ValueError, match="no input"):
        Dictionary([State(), Map("tan", inputs=(1,))]).fit(X)
    with pytest.raises(ValueError, match="out of range"):
        Dictionary([Components(state=(7,))]).fit(X)
    with pytest.raises(ValueError, match="function must be one of"):
        Dictionary([Map("erf", state=(0,))]).fit(X)
    with pytest.raises(ValueError, match="start with the raw state"):
        KoopmanModel(lift=Dictionary([Trig((2,)), State()])).fit(X, U, Xn)
    with pytest.raises(ValueError, match="input dictionary"):
        KoopmanModel(inputs=Dictionary([Inputs()])).fit(X, U, Xn)


def test_bicycle_is_accurate_over_the_horizon_and_round_trips(bicycle, tmp_path):
    """The issue's target on the bicycle: 10-step position error <= 0.01 m median, 0.05 m q98
    (the raw-input bilinear model of the same dictionary: 0.058 m and 0.20 m)."""
    system, data = bicycle
    model = make_model("bilinear", system, 11).fit_trajectories(data)
    ev = evaluate_model(model, system, seed=1, n_episodes=20)
    assert ev["horizon_position_error"]["median"] <= 0.01
    assert ev["horizon_position_error"]["q98"] <= 0.05
    raw = clone(model).set_params(inputs=None, input_degree=1).fit_trajectories(data)
    assert evaluate_model(raw, system, seed=1, n_episodes=20)["horizon_position_error"]["median"] > 0.03

    X, U, _ = data.pairs()
    fns = model.casadi_functions()
    Z = model.lift_state(X[:30])
    assert np.abs(np.array(fns["step"](Z.T, U[:30].T)).T - model.step_lifted(Z, U[:30])).max() < 1e-10
    path = tmp_path / "bicycle.kcp"
    model.save(path)
    loaded, _ = load_model(path)
    assert np.array_equal(loaded.predict(X, U), model.predict(X, U))
    assert loaded.get_params()["inputs__blocks"][3].get_params() == {"state": 3, "input": 0}


def test_auto_picks_the_smallest_held_out_horizon_error_and_refits_it(bicycle):
    system, data = bicycle
    model, report = fit_model("auto", system, data, 11, seed=0, candidates=("edmd", "bilinear"))
    val = report["validation"]
    assert set(val) == {"edmd", "bilinear"} and report["lift"] == "bilinear" == model.kind
    assert val["bilinear"]["q98"] < 0.1 * val["edmd"]["q98"]
    assert report["validation_episodes"] == 12 and report["horizon"] == 10
    # the choice refitted on all the episodes: the model `--lift bilinear` gives
    same, _ = fit_model("bilinear", system, data, 11, seed=0)
    X, U, _ = data.pairs()
    assert np.array_equal(model.predict(X, U), same.predict(X, U))
    with pytest.raises(ValueError, match="auto candidates"):
        fit_model("auto", system, data, candidates=("auto",))


@pytest.mark.parametrize("world_name, system_name, q98", [("diff_static", "irsim-diff-v", 0.005),
                                                         ("acker_mixed", "irsim-acker-v", 0.15)])
def test_rate_limited_inputs_fit_irsim_robots_with_acceleration_limits(world_name, system_name, q98):
    """Real IR-SIM data (the irsim extra): the applied speed follows its command at a bounded
    rate; with ``RateLimit`` in the lifted input the median 10-step error is a tenth of the raw
    input's or less (the diff drive: sub-millimetre at q98; the car, whose steering is
    rate-limited too and not in w: 4 mm median on this little data, 7 cm raw)."""
    irsim = pytest.importorskip("irsim")  # noqa: F841
    from pathlib import Path

    import kcpmpc
    from kcpmpc.integrations.irsim import load_world, record_data
    from kcpmpc.models.lifting import horizon_position_errors

    world = load_world(Path(kcpmpc.__file__).parent / "examples" / "irsim" / f"{world_name}.yaml")
    assert world.system.name == system_name
    train, val = record_data(world, 30, 40, seed=0).split(0.25, seed=0)
    model = make_model("bilinear", world.system, world.system.lift_dim).fit_trajectories(train)
    raw = clone(model).set_params(inputs=None, input_degree=1).fit_trajectories(train)
    err = horizon_position_errors(model, val, (0, 1), 10)
    raw_err = horizon_position_errors(raw, val, (0, 1), 10)
    assert np.quantile(err, 0.98) < min(q98, np.quantile(raw_err, 0.98))
    assert 10 * np.median(err) < np.median(raw_err)
