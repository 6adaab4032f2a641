"""Faults that must end in one clear line or a safe fallback: scenario limits, fuzzed scenario
files, a non-finite measured state, a confidence the calibration cannot support."""
import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kcpmpc.world import scenario as sc
from kcpmpc.app.cli import main
from kcpmpc.safety.conformal import ConformalCalibrator, HorizonCalibrator
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.models.modelfile import save_model
from kcpmpc.control.mpc import MPC, MPCSettings
from kcpmpc.world.obstacles import Circle
from kcpmpc.world.scenario import ScenarioError, example_path, load_scenario, parse_scenario
from kcpmpc.pipeline.calibration import Calibration, margin_for
from kcpmpc.world.systems import make_system, system_names

BASE = json.loads(example_path("single_obstacle").read_text())


def far_circles(n):
    """n small circles on a grid away from the start and the target."""
    return [{"shape": "circle", "center": [3.0 + 0.2 * (i % 100), 3.0 + 0.2 * (i // 100)], "radius": 0.05}
            for i in range(n)]


# -- limits ----------------------------------------------------------------------------------------
def test_limits_allow_a_thousand_obstacles():
    s = parse_scenario({**BASE, "obstacles": far_circles(sc.MAX_OBSTACLES)})
    assert len(s.obstacles) == sc.MAX_OBSTACLES == 1000


@pytest.mark.parametrize("change,message", [
    (lambda d: d.update(obstacles=far_circles(sc.MAX_OBSTACLES + 1)), "obstacles: 1001 entries, more than the limit of 1000"),
    (lambda d: d.update(obstacles=[{"shape": "polygon", "vertices": [
        [5 + math.cos(a), 5 + math.sin(a)] for a in np.linspace(0, 6.2, sc.MAX_VERTICES + 1)]}]),
     "obstacles[0].vertices: 65 vertices, more than the limit of 64"),
    (lambda d: d.update(targets=[[0.5, 0.0]] * (sc.MAX_TARGETS + 1)), "targets: 1001 entries"),
    (lambda d: d.update(name=json.loads("[" * 40 + "]" * 40)), "nested more than 16 levels"),
    (lambda d: d.update(obstacles=[1] * 10**6), "obstacles: 1000000 entries"),
    (lambda d: d.update(obstacles=1), "obstacles: must be a list"),  # found by the fuzzing below
    (lambda d: d.update(obstacles=[{"shape": []}]), "obstacles[0].shape: must be 'circle', 'polygon' or 'wall'"),
])
def test_each_limit_is_refused_in_one_line(change, message, tmp_path):
    data = copy.deepcopy(BASE)
    change(data)
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_scenario(data)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_file_size_and_nesting_refused_before_parsing(tmp_path, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text('{"name": ' + "[" * 200_000 + "]" * 200_000 + "}")
    big = tmp_path / "big.json"
    with open(big, "w") as f:
        f.write('{"name": "' + " " * (sc.MAX_FILE_BYTES + 10) + '"}')
    for path, message in ((deep, "nested 200001 levels deep, more than the limit of 16"),
                          (big, f"more than the limit of {sc.MAX_FILE_BYTES}")):
        with pytest.raises(ScenarioError, match=message):
            load_scenario(path)
        assert main(["run", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]
    with pytest.raises(ScenarioError, match="not a regular file"):
        load_scenario(tmp_path)


def test_nesting_inside_strings_does_not_count(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({**BASE, "name": "[[[[" * 100 + '\\"{{{'}))
    assert load_scenario(path).name.startswith("[[[[")


# -- fuzzing ---------------------------------------------------------------------------------------
FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
JSON = st.recursive(st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.floats()
                    | st.text(max_size=6),
                    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
                        st.sampled_from(["shape", "center", "radius", "vertices", "velocity", "name",
                                         "dt", "lower", "upper", "x"]), inner, max_size=4),
                    max_leaves=20)
# every field of the format, with a polygon, bounds, a workspace and a disturbance present
RICH = {**BASE, "agent_radius": 0.05,
        "input_bounds": {"lower": [-1.0, -2.0], "upper": [1.0, 2.0]},
        "workspace": {"lower": [-3.0, -3.0], "upper": [3.0, 3.0]},
        "disturbance": {"process_std": [0.01, 0.01, 0.01], "input_std": [0.05, 0.05]},
        "obstacles": BASE["obstacles"] + [{"shape": "polygon", "vertices": [[1.5, 0.5], [2.0, 0.5], [2.0, 1.0]],
                                           "velocity": [-0.1, 0.0], "reverse_every": 2.0}]}
PATHS = [("name",), ("system",), ("system", "name"), ("system", "dt"), ("system", "wheelbase"),
         ("start",), ("start", 0), ("targets",), ("targets", 0), ("targets", 0, 1), ("tolerance",),
         ("max_steps",), ("agent_radius",), ("input_bounds",), ("input_bounds", "lower"),
         ("input_bounds", "upper", 1), ("workspace",), ("workspace", "lower"), ("workspace", "upper", 0),
         ("disturbance",), ("disturbance", "process_std"), ("disturbance", "input_std", 0),
         ("obstacles",), ("obstacles", 0), ("obstacles", 0, "shape"), ("obstacles", 0, "center"),
         ("obstacles", 0, "radius"), ("obstacles", 0, "velocity"), ("obstacles", 1, "vertices"),
         ("obstacles", 1, "vertices", 2), ("obstacles", 1, "reverse_every"), ("obstacles", 1, "shape"),
         ("extra_key",)]


def _set(data, path, value):
    target = data
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value


def _parse_or_error(fn, arg):
    try:
        return fn(arg)
    except ScenarioError as exc:
        assert "\n" not in str(exc)


def test_rich_scenario_is_valid():
    assert len(parse_scenario(RICH).obstacles) == 2


@FUZZ
@given(edits=st.lists(st.tuples(st.sampled_from(PATHS), JSON), min_size=1, max_size=3))
def test_fuzz_parse_scenario(edits):
    data = copy.deepcopy(RICH)
    for path, value in edits:
        try:
            _set(data, path, value)
        except (KeyError, IndexError, TypeError):  # an earlier edit removed the container
            pass
    _parse_or_error(parse_scenario, data)


@FUZZ
@given(edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.sampled_from(
    list('{}[]",:0123456789.-+eEtrufalsnNIy \\') + ["\u00e9", "\udcff"])), min_size=1, max_size=6))
def test_fuzz_load_scenario_text(tmp_path, edits):
    text = list(example_path("dynamic_sequence").read_text())
    for where, char in edits:
        text[int(where * len(text))] = char
    path = tmp_path / "fuzz.json"
    path.write_bytes("".join(text).encode("utf-8", "surrogateescape"))
    _parse_or_error(load_scenario, path)


# -- a non-finite measured state -----------------------------------------------------------------
@pytest.fixture(scope="module", params=system_names())
def controller(request):
    system = make_system(request.param)
    model = make_model("edmd", system, 12)
    model.fit_trajectories(collect_random(system, 15, 30, seed=0))
    return system, MPC(model, system, [Circle([0.0, 0.0], 0.3)], delta=0.05,
                       settings=MPCSettings(horizon=8))


def test_stop_input_is_finite_for_a_non_finite_state():
    for name in system_names():
        system = make_system(name)
        for bad in (np.nan, np.inf, -np.inf):
            u = system.stop_input(np.full(system.n_x, bad))
            assert u.shape == (system.n_u,) and np.all(np.isfinite(u))
            assert np.all(system.u_lower <= u) and np.all(u <= system.u_upper)


def test_non_finite_state_gives_a_safe_input_and_does_not_poison_later_steps(controller):
    system, mpc = controller
    good = np.zeros(system.n_x)
    good[:2] = [-1.0, 0.1]
    for first_bad in (True, False):  # before any plan (stop input) and after one (shifted plan)
        mpc.reset()
        if not first_bad:
            assert mpc.step(good, [1.0, 0.0]).status == "solved"
        for k in range(system.n_x):
            bad = good.copy()
            bad[k] = np.nan
            step = mpc.step(bad, [1.0, 0.0])
            assert step.failed and np.all(np.isfinite(step.u)), (k, step.u)
            assert np.all(system.u_lower <= step.u) and np.all(step.u <= system.u_upper)
        x = good
        for _ in range(3):
            step = mpc.step(x, [1.0, 0.0])
            assert step.status == "solved" and np.all(np.isfinite(step.u))
            x = system.step(x, step.u)


# -- a confidence the calibration cannot support ------------------------------------------------------
def test_margin_for_refuses_an_infinite_margin_with_the_count_it_needs():
    cal = Calibration(ConformalCalibrator().fit_scores(np.linspace(0.0, 0.1, 48)),
                      HorizonCalibrator(5).fit_scores(np.ones((100, 5))))
    with pytest.raises(ValueError, match="confidence 0.98 needs at least 49 calibration scores, "
                                         "the calibration has 48"):
        margin_for(cal, 0.98)
    assert np.isfinite(margin_for(Calibration(ConformalCalibrator().fit_scores(np.ones(49))), 0.98))
    with pytest.raises(ValueError, match="needs at least 249 horizon-wise"):
        margin_for(cal, 0.98, horizon_wise=True)  # Bonferroni: level 1 - 0.02 / 5 per step
    with pytest.raises(ValueError, match="needs at least 9999999999 "):
        margin_for(cal, 0.9999999999)
    assert margin_for(cal, 0.0) == 0.0


def test_cli_refuses_the_confidence_before_the_run(tmp_path, capsys):
    system = make_system("unicycle")
    model = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 10, 20, seed=0))
    cal = Calibration(ConformalCalibrator().fit_scores(np.full(30, 0.01)),
                      obtained={"method": "recorded_data", "file": "log.csv"})
    save_model(model, tmp_path / "m.kcp", extra={"system": system.describe(),
                                                 "calibration": cal.to_dict()})
    out = tmp_path / "result.json"
    assert main(["run", "single_obstacle", "--model", str(tmp_path / "m.kcp"),
                 "--confidence", "0.99", "--out", str(out)]) == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "error" in line]
    assert err == ["kcpmpc: error: confidence 0.99 needs at least 99 calibration scores, the "
                   "calibration has 30: lower the confidence or calibrate on more data"]
    assert not out.exists()


def test_closed_loop_survives_a_non_finite_measurement():
    """A plant whose measurement is NaN for one step (a sensor glitch): the run goes on, that
    step is one fallback, every input is finite and the task is still done."""
    from kcpmpc.world.plant import SystemPlant
    from kcpmpc.control.controllers import run_scenario

    scenario = load_scenario(example_path("single_obstacle"))
    system = scenario.system
    model = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 20, 30, seed=0))

    class Glitch:
        def __init__(self, plant):
            self.plant, self.k = plant, 0

        def __getattr__(self, name):
            return getattr(self.plant, name)

        def apply(self, u):
            x = self.plant.apply(u)
            self.k += 1
            return np.full_like(x, np.nan) if self.k == 3 else x

    res = run_scenario(scenario, model, "rg", delta=0.05, plant=Glitch(SystemPlant.from_scenario(scenario)))
    assert res.solver_failures == 1 and np.all(np.isfinite(res.inputs))
    assert res.reached_all and res.collision_steps == 0


CAL = Calibration(ConformalCalibrator().fit_scores(np.linspace(0, 0.1, 60)),
                  HorizonCalibrator(3).fit_scores(np.ones((60, 3)))).to_dict()


@FUZZ
@given(key=st.sampled_from(["class", "params", "scores", "horizon", "eps", None]), value=JSON)
def test_fuzz_stored_calibration(key, value):
    """A calibration read from a model file: a valid one or one ValueError, nothing else."""
    d = value if key is None else {**CAL, key: value}
    try:
        cal = Calibration.from_dict(d)
    except ValueError as exc:
        assert "\n" not in str(exc)
    else:
        assert cal.one_step.n_samples_ >= 1
