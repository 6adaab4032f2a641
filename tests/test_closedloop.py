"""The one closed loop (kcpmpc.loop.closedloop.run) and the controller registry (kcpmpc.control.controllers):
any controller on any plant, the recorders through the same loop, a user's controller from the
command line, the CBF-QP on kcpmpc's scenarios without a model."""
import importlib.metadata as metadata
import json

import numpy as np
import pytest
from shapely.geometry import Point

from kcpmpc import pipeline
from kcpmpc.pipeline import calibration
from kcpmpc.app.cli import main
from kcpmpc.loop.closedloop import Task, run
from kcpmpc.control.controllers import (controller_names, controller_needs_model, make_controller,
                                register_controller, run_scenario, unregister_controller)
from kcpmpc.models.data import collect_closed_loop, collect_random
from kcpmpc.world.plant import SystemPlant
from kcpmpc.core.protocols import ControlStep, Observation
from kcpmpc.world.scenario import example_path, load_scenario, parse_scenario
from kcpmpc.core.status import Status
from kcpmpc.world.systems import KinematicBicycle, Unicycle


class Towards:
    """A throwaway controller: full speed toward the target, turning onto it (a unicycle)."""

    def __init__(self, scenario=None, model=None, **options):
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def step(self, observation: Observation) -> ControlStep:
        x, d = observation.x, observation.target - observation.x[:2]
        turn = np.arctan2(d[1], d[0]) - x[2]
        turn = np.arctan2(np.sin(turn), np.cos(turn))
        return ControlStep(u=np.array([np.clip(np.linalg.norm(d) * 2, 0, 1) * np.cos(turn), 4 * turn]),
                           waypoint=observation.target)


@pytest.fixture
def towards():
    register_controller("towards", Towards, needs_model=False)
    yield "towards"
    unregister_controller("towards")
    assert "towards" not in controller_names()


def _old_collect_random(system, n_episodes, steps, seed, hold, process_std, input_std):
    """Random excitation written as a plain loop over the system's equations (the recorder
    before the closed loop drove it): the oracle of the recorded numbers."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(system.sample_lower, float), np.asarray(system.sample_upper, float)
    out = []
    for _ in range(n_episodes):
        x = rng.uniform(lo, hi)
        xs, us, u, left = [x], [], None, 0
        for _k in range(steps):
            if left == 0:
                u = rng.uniform(system.u_lower, system.u_upper)
                left = int(rng.integers(hold[0], hold[1] + 1))
            left -= 1
            applied = u + rng.normal(size=system.n_u) * np.asarray(input_std)
            x = system.step(x, applied) + rng.normal(size=system.n_x) * np.asarray(process_std)
            xs.append(x)
            us.append(u.copy())
        out.append((np.array(xs), np.array(us)))
    return out


@pytest.mark.parametrize("system", [Unicycle(), KinematicBicycle()])
def test_random_recording_through_the_loop_is_bit_identical_to_a_plain_loop(system):
    noise = dict(process_std=[0.01] * system.n_x, input_std=[0.03] * system.n_u)
    data = collect_random(system, 5, 17, seed=4, hold=(1, 4), **noise)
    expected = _old_collect_random(system, 5, 17, 4, (1, 4), **noise)
    assert data.n_episodes == 5
    for (xs, us), x, u in zip(expected, data.states, data.inputs):
        assert np.array_equal(xs, x) and np.array_equal(us, u)


def test_feedback_recording_clips_the_law_and_counts_its_steps():
    system = Unicycle()
    data = collect_closed_loop(system, lambda x, k: np.array([5.0, 0.1 * k]), [np.zeros(3)], 6)
    np.testing.assert_array_equal(data.inputs[0][:, 0], 1.0)  # clipped to the bound
    np.testing.assert_allclose(data.inputs[0][:, 1], 0.1 * np.arange(6))


def test_the_loop_runs_a_user_controller_to_its_targets_with_the_exact_clearance():
    sc = parse_scenario({"system": {"name": "unicycle"}, "start": [0, 0, 0], "targets": [[1, 0], [1, 1]],
                         "obstacles": [{"shape": "circle", "center": [2.0, 0.5], "radius": 0.3}]})
    ctrl = Towards()
    res = run(ctrl, SystemPlant.from_scenario(sc), sc, seed=0, name="towards")
    assert ctrl.resets == 1 and res.reached_all and res.termination == "reached"
    assert res.targets_reached == 2 and res.controller == "towards"
    circle = Point(2.0, 0.5).buffer(0.3, 256)
    exact = [Point(*p).distance(circle) for p in res.trajectory[:, :2]]
    np.testing.assert_allclose(res.clearance, exact, atol=1e-4)
    assert res.waypoints.shape == (res.steps, 2) and res.plans.shape == (0, 1, 2)
    assert np.isnan(res.predictions).all() and res.solver_failures == 0


def test_online_margin_needs_a_controller_that_takes_one():
    sc = parse_scenario({"system": {"name": "unicycle"}, "start": [0, 0, 0], "targets": [[1, 0]]})

    class Margin:
        def margin(self):
            return 0.1

        def update(self, score):
            return False

    with pytest.raises(ValueError, match="online: the controller Towards has no set_margin"):
        run(Towards(), SystemPlant.from_scenario(sc), sc, online=Margin(), predictor=lambda x, u: x)


def test_a_failed_step_is_counted_and_a_recording_has_no_targets():
    class Failing(Towards):
        def step(self, observation):
            return ControlStep(u=np.zeros(2), status=Status.FALLBACK_INFEASIBLE)

    res = run(Failing(), SystemPlant(Unicycle()), Task("rec", Unicycle(), np.zeros(3)), max_steps=7)
    assert res.steps == 7 and res.solver_failures == 7 and not res.reached_all
    assert res.termination == "max_steps" and np.isnan(res.waypoints).all()


def test_a_registered_controller_runs_from_the_cli_without_a_model(towards, tmp_path, monkeypatch):
    def no_model(*args, **kwargs):
        raise AssertionError("a model was trained for a controller that needs none")

    for where in (pipeline, calibration):   # the command line looks it up on the layer's surface
        monkeypatch.setattr(where, "default_model", no_model)
    assert not controller_needs_model(towards)
    out = tmp_path / "r.json"
    assert main(["run", "single_obstacle", "--controller", towards, "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["controller"] == "towards" and result["delta"] == 0.0
    assert len(result["trajectory"]) == result["steps"] + 1


PLUGIN = '''
from kcpmpc.control.controllers import CBFController


def factory(scenario, model=None, **options):
    return CBFController.for_scenario(scenario)


factory.needs_model = False
'''


def test_a_controller_declared_by_an_entry_point_is_found_and_loaded(tmp_path, monkeypatch):
    (tmp_path / "cbf_plugin_module.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    ep = metadata.EntryPoint("cbf_plugin", "cbf_plugin_module:factory", "kcpmpc.controllers")
    real = metadata.entry_points
    monkeypatch.setattr(metadata, "entry_points",
                        lambda **kw: [ep] if kw.get("group") == "kcpmpc.controllers" else real(**kw))
    try:
        assert "cbf_plugin" in controller_names()
        sc = load_scenario(example_path("single_obstacle"))
        ctrl = make_controller("cbf_plugin", sc)
        assert not controller_needs_model("cbf_plugin")
        assert run(ctrl, SystemPlant.from_scenario(sc), sc, max_steps=5).steps == 5
    finally:
        unregister_controller("cbf_plugin")


def test_unknown_and_misfitting_controllers_are_one_line():
    sc = load_scenario(example_path("single_obstacle"))
    with pytest.raises(ValueError, match="unknown controller 'nope'; known: rg, soft, nlp, cbf"):
        make_controller("nope", sc)
    with pytest.raises(ValueError, match="controller 'rg' needs a model"):
        make_controller("rg", sc)


@pytest.mark.parametrize("name", ["single_obstacle", "bicycle", "moving_polygon"])
def test_the_cbf_runs_on_shipped_scenarios_from_the_cli(name, tmp_path, monkeypatch):
    for where in (pipeline, calibration):   # the command line looks it up on the layer's surface
        monkeypatch.setattr(where, "default_model", lambda *a, **k: pytest.fail("trained a model"))
    out = tmp_path / "r.json"
    assert main(["run", name, "--controller", "cbf", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    sc = load_scenario(example_path(name))
    res = run_scenario(sc, None, "cbf")
    assert result["controller"] == "cbf" and result["steps"] == res.steps
    assert set(result) == set(res.to_dict())
    assert result["collision_steps"] == 0  # the filter keeps every barrier on these tasks


def test_the_cbf_drives_a_bicycle_by_acceleration_within_its_bounds():
    sc = load_scenario(example_path("bicycle"))
    res = run_scenario(sc, None, "cbf", max_steps=40)
    lo, hi = sc.system.u_lower, sc.system.u_upper
    assert np.all(res.inputs >= lo - 1e-12) and np.all(res.inputs <= hi + 1e-12)
    assert res.trajectory[:, 3].max() > 0.3  # it accelerated toward the target ...
    assert res.collision_steps == 0 and res.clearance.min() > 0  # ... and braked before the circle


def test_irsim_behaviours_run_on_a_unicycle_scenario_and_refuse_a_bicycle():
    pytest.importorskip("irsim")
    import kcpmpc.integrations.irsim_run  # noqa: F401  (registers dash and rvo)

    sc = parse_scenario({"system": {"name": "unicycle"}, "start": [0, 0, 0], "targets": [[2, 0.5]],
                         "obstacles": [{"shape": "circle", "center": [1.0, 0.2], "radius": 0.2,
                                        "velocity": [0.0, 0.1]}]})
    for name in ("dash", "rvo"):
        res = run_scenario(sc, None, name)
        assert res.steps > 0 and res.targets_reached == 1 and res.controller == name
    with pytest.raises(ValueError, match="IR-SIM's behaviours drive a unicycle"):
        make_controller("rvo", load_scenario(example_path("bicycle")))



def test_irsim_recording_through_the_loop_is_bit_identical_to_a_plain_loop():
    pytest.importorskip("irsim")
    from kcpmpc.integrations.irsim import IRSimPlant, load_world, record_data, variant, world_path

    world = load_world(world_path("omni_moving"))
    data = record_data(world, 3, 12, seed=2, hold=(1, 3))
    # the oracle: the same draws in a plain loop over IR-SIM's plant
    path = variant(world, f"{world.name}-record", robot={"behavior": None, "sensors": None},
                   obstacles=False, world_keys={"collision_mode": "unobstructed"})
    plant, system, rng = IRSimPlant(world, path), world.system, np.random.default_rng(2)
    plant.reset(seed=2)
    for xs_got, us_got in zip(data.states, data.inputs):
        xs, us, left = [plant.reset(rng.uniform(system.sample_lower, system.sample_upper), seed=2)], [], 0
        for _ in range(12):
            if left == 0:
                u = rng.uniform(system.u_lower, system.u_upper)
                left = int(rng.integers(1, 4))
            left -= 1
            xs.append(plant.apply(u))
            us.append(u.copy())
        assert np.array_equal(np.array(xs), xs_got) and np.array_equal(np.array(us), us_got)


@pytest.mark.slow
def test_mypy_catches_a_controller_or_plant_with_a_wrong_return_type(tmp_path):
    api = pytest.importorskip("mypy.api")
    (tmp_path / "wrong.py").write_text(
        "import numpy as np\n"
        "from kcpmpc.loop.closedloop import Task, run\n"
        "from kcpmpc.world.plant import SystemPlant\n"
        "from kcpmpc.core.protocols import ControlStep, Observation\n"
        "from kcpmpc.world.systems import Unicycle\n\n\n"
        "class Raw:\n"
        "    def reset(self) -> None: ...\n\n"
        "    def step(self, observation: Observation) -> np.ndarray:\n"
        "        return np.zeros(2)\n\n\n"
        "class Good:\n"
        "    def reset(self) -> None: ...\n\n"
        "    def step(self, observation: Observation) -> ControlStep:\n"
        "        return ControlStep(u=np.zeros(2))\n\n\n"
        "class NoState:\n"
        "    dt = 0.1\n"
        "    t = 0.0\n\n"
        "    def reset(self, x0=None, seed=None) -> np.ndarray:\n"
        "        return np.zeros(3)\n\n"
        "    def apply(self, u: np.ndarray) -> None: ...\n\n"
        "    def obstacles(self) -> list:\n"
        "        return []\n\n"
        "    def collided(self) -> bool:\n"
        "        return False\n\n\n"
        "run(Good(), SystemPlant(Unicycle()), Task('ok', Unicycle()))\n"
        "run(Raw(), SystemPlant(Unicycle()), Task('raw', Unicycle()))\n"
        "run(Good(), NoState(), Task('plant', Unicycle()))\n")
    out, _, status = api.run(["--ignore-missing-imports", "--follow-imports=silent",
                              "--cache-dir", str(tmp_path / ".mypy"), str(tmp_path / "wrong.py")])
    errors = [line for line in out.splitlines() if ": error:" in line]
    assert status == 1 and len(errors) == 2, out
    assert 'Argument 1 to "run" has incompatible type "Raw"' in errors[0]
    assert 'Argument 2 to "run" has incompatible type "NoState"' in errors[1]
