"""A user's robot in its own units (issue 22): the MPC's settings from a scenario's ``"mpc"``, a
system's ``mpc_defaults`` and ``--mpc``, one validation each; a scenario run with another robot
(``with_system``, ``run --system``); ``--param`` errors naming the valid parameters; the
``termination`` column; and a wheel-speed robot that reaches its goal on the default weights."""
import json

import numpy as np
import pytest

from kcpmpc.app.cli import main
from kcpmpc.control import MPCSettings, run_scenario, task_settings
from kcpmpc.core import TERMINATIONS
from kcpmpc.models import collect_random, make_model
from kcpmpc.world import (KinematicBicycle, ScenarioError, System, Unicycle, example_path,
                          load_scenario, parse_scenario, register_system, unregister_system,
                          with_system)


class WheelDrive(System):
    """A differential drive commanded by its wheel speeds in rad/s (5 cm wheels, 30 cm track)."""

    name = "test_wheel_drive"
    state_names = ("x", "y", "theta")
    input_names = ("omega_left", "omega_right")
    angle_indices = (2,)
    default_u_lower = (-20.0, -20.0)
    default_u_upper = (20.0, 20.0)
    sample_lower = (-3.0, -3.0, -np.pi)
    sample_upper = (3.0, 3.0, np.pi)

    def __init__(self, dt=0.1, wheel_radius=0.05, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.wheel_radius = wheel_radius

    def dynamics(self, x, u, m):
        v, w = self.wheel_radius * (u[1] + u[0]) / 2, self.wheel_radius * (u[1] - u[0]) / 0.3
        return [x[0] + self.dt * v * m.cos(x[2]), x[1] + self.dt * v * m.sin(x[2]), x[2] + self.dt * w]


class Point(System):
    """A double integrator whose system declares a longer horizon."""

    name = "test_point"
    state_names = ("x", "y", "vx", "vy")
    input_names = ("ax", "ay")
    default_u_lower = (-1.0, -1.0)
    default_u_upper = (1.0, 1.0)
    mpc_defaults = {"horizon": 14, "length_scale": 2.0}

    def dynamics(self, x, u, m):
        return [x[0] + self.dt * x[2], x[1] + self.dt * x[3], x[2] + self.dt * u[0], x[3] + self.dt * u[1]]


@pytest.fixture(autouse=True)
def registered():
    """The test systems known by name for each test only (other tests list the registry)."""
    for cls in (WheelDrive, Point):
        register_system(cls.name, cls)
    yield
    for cls in (WheelDrive, Point):
        unregister_system(cls.name)


def scenario_dict(**more):
    d = json.loads(example_path("single_obstacle").read_text())
    d.update(more)
    return d


# -- the settings: scenario, system, command line ---------------------------------------------------
def test_scenario_mpc_settings_are_checked_and_round_trip():
    s = parse_scenario(scenario_dict(mpc={"horizon": 12, "input_weight": [0.1, 0.2]}))
    assert s.mpc == {"horizon": 12, "input_weight": [0.1, 0.2]}
    assert parse_scenario(s.to_dict()) == s
    with pytest.raises(ScenarioError, match=r"^mpc\.horizn: unknown MPC setting \(did you mean 'horizon'\?\)"):
        parse_scenario(scenario_dict(mpc={"horizn": 12}))
    with pytest.raises(ScenarioError, match=r"^mpc\.rate_weight\[1\]: must be >= 0, got -1"):
        parse_scenario(scenario_dict(mpc={"rate_weight": [0.1, -1]}))
    with pytest.raises(ScenarioError, match=r"^mpc\.horizon: must be a positive integer, got 2.5"):
        parse_scenario(scenario_dict(mpc={"horizon": 2.5}))


def test_task_settings_layer_system_defaults_under_the_scenario():
    base = MPCSettings(horizon=8, rate_weight=0.9, solver="osqp")
    s = task_settings(Point(), {"length_scale": 0.5}, base)
    assert (s.horizon, s.length_scale, s.rate_weight, s.solver) == (14, 0.5, 0.9, "osqp")
    assert task_settings(Unicycle()) == MPCSettings()


def test_a_system_with_bad_mpc_defaults_is_refused_at_registration():
    bad = type("BadDefaults", (Point,), {"name": "test_bad", "mpc_defaults": {"horizon": 0}})  # refused
    with pytest.raises(ValueError, match=r"system class BadDefaults: mpc_defaults\.horizon: must be a "
                                         r"positive integer"):
        register_system("test_bad", bad)


@pytest.mark.parametrize("text, message", [
    ("horizon=0", "argument --mpc: horizon: must be a positive integer, got 0"),
    ("horizn=3", "argument --mpc: horizn: unknown MPC setting (did you mean 'horizon'?)"),
    ("input_weight=[0.1,x]", "argument --mpc: input_weight: must be a number or a list of numbers"),
    ("proximal_weight=-1", "argument --mpc: proximal_weight: must be >= 0, got -1"),
    ("weights", "argument --mpc: expected KEY=VALUE[,KEY=VALUE...], got 'weights'"),
])
def test_cli_mpc_errors_are_one_line_before_any_work(capsys, text, message):
    assert main(["run", "single_obstacle", "--mpc", text]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kcpmpc: error: " + message) and err.count("\n") == 1


# -- another robot on the task ----------------------------------------------------------------
def test_with_system_maps_the_start_pose_and_keeps_the_task():
    task = load_scenario(example_path("single_obstacle"))
    car, notes = with_system(task, "bicycle", wheelbase=0.4)
    assert isinstance(car.system, KinematicBicycle) and car.system.wheelbase == 0.4
    np.testing.assert_array_equal(car.start, [*task.start, 0.0])  # position, heading, at rest
    point, _ = with_system(task, Point.name)
    np.testing.assert_array_equal(point.start, [*task.start[:2], 0.0, 0.0])
    assert point.obstacles[0].to_dict() == task.obstacles[0].to_dict()
    assert np.array_equal(point.targets, task.targets) and notes == []
    slow = load_scenario(example_path("dt_005"))
    assert with_system(slow, WheelDrive.name)[0].dt == 0.05  # the task's control period


def test_with_system_keeps_the_position_and_heading_noise_only():
    task = parse_scenario(scenario_dict(disturbance={"process_std": [0.01, 0.02, 0.03],
                                                     "input_std": [0.1, 0.0]},
                                        input_bounds={"lower": [-0.5, -1], "upper": [0.5, 1]}))
    car, notes = with_system(task, "bicycle")
    np.testing.assert_array_equal(car.disturbance.process_std, [0.01, 0.02, 0.03, 0.0])
    np.testing.assert_array_equal(car.disturbance.input_std, [0.0, 0.0])
    np.testing.assert_array_equal(car.system.u_upper, KinematicBicycle().u_upper)
    assert len(notes) == 2 and "input bounds" in notes[0] and "input noise" in notes[1]


@pytest.mark.parametrize("argv, message", [
    (["--system", "bicycle", "--param", "wheelbse=0.4"],
     "--system bicycle: wheelbse: unknown parameter of system 'bicycle' (did you mean 'wheelbase'?); "
     "valid: dt, wheelbase, max_speed, max_reverse, u_lower, u_upper"),
    (["--param", "wheelbase=0.4"], "--param needs --system"),
    (["--system", "bicycle", "--param", "wheelbase=-1"], "--system bicycle: wheelbase: must be > 0"),
])
def test_cli_system_and_param_errors(capsys, argv, message):
    assert main(["run", "single_obstacle", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kcpmpc: error: " + message) and err.count("\n") == 1


def test_cli_table_has_a_termination_column(capsys, tmp_path):
    out = tmp_path / "run.json"
    assert main(["run", "single_obstacle", "--controller", "cbf", "--out", str(out)]) == 0
    head, row = capsys.readouterr().out.splitlines()[-2:]
    cells = dict(zip(head.split(), row.split()))
    result = json.loads(out.read_text())
    assert cells["termination"] == result["termination"] in TERMINATIONS
    assert cells["reached"] == str(result["reached_all"])


# -- a wheel-speed robot on the default weights ---------------------------------------------------
def raw_unit_settings(system: System) -> MPCSettings:
    """The default weights as they were before the normalisation: on the raw inputs [(rad/s)^2]."""
    half = (system.u_upper - system.u_lower) / 2
    d = MPCSettings()
    return MPCSettings(input_weight=(d.input_weight * half ** 2).tolist(),
                       rate_weight=(d.rate_weight * half ** 2).tolist(),
                       proximal_weight=(d.proximal_weight * half ** 2).tolist())


def test_a_wheel_speed_robot_reaches_the_goal_on_the_default_weights():
    """The cost in the robot's units: on the default (normalised) weights the wheel-speed drive
    reaches single_obstacle's target; the same weights on raw rad/s (the old cost) stall it."""
    task, _ = with_system(load_scenario(example_path("single_obstacle")), WheelDrive.name)
    model = make_model("bilinear", task.system, 11).fit_trajectories(collect_random(task.system, 100, 50))
    res = run_scenario(task, model, "rg", delta=0.02)
    assert res.termination == "reached" and res.collision_steps == 0
    raw = run_scenario(task, model, "rg", delta=0.02, settings=raw_unit_settings(task.system))
    assert raw.termination != "reached"
    assert res.steps < raw.steps


def test_confidence_zero_runs_no_calibration(monkeypatch, capsys, tmp_path):
    """At confidence 0 the margin is 0: the default model is trained, never calibrated."""
    import kcpmpc.pipeline as pipeline

    def refuse(*args, **kwargs):
        raise AssertionError("a calibration ran at confidence 0")

    for name in ("calibrate", "calibrate_deployed", "default_model"):
        monkeypatch.setattr(pipeline, name, refuse)
    out = tmp_path / "run.json"
    assert main(["run", "single_obstacle", "--confidence", "0", "--out", str(out), "-v"]) == 0
    result = json.loads(out.read_text())
    assert result["delta"] == 0.0 and result["termination"] == "reached"
    assert "no calibration" in capsys.readouterr().err   # said with -v


# -- state limits ---------------------------------------------------------------------------
class SpeedLimited(Point):
    """The double integrator with a 1 m/s speed limit on each axis."""

    name = "test_speed_limited"
    mpc_defaults: dict = {}
    state_limits = {"vx": (-1.0, 1.0), "vy": (-1.0, 1.0)}


@pytest.fixture(scope="module")
def point_model():
    system = SpeedLimited()
    return make_model("edmd", system, 6).fit_trajectories(
        collect_random(system, 30, 30, state_lower=[-2, -2, -1, -1], state_upper=[2, 2, 1, 1]))


@pytest.mark.parametrize("form", [dict(solver="daqp"), dict(solver="osqp", formulation="sparse"),
                                  dict(constraint="nonlinear")])
def test_planned_states_keep_a_binding_speed_limit(point_model, form):
    """Heading for a far target at 0.95 m/s, the plan would speed up past 1 m/s; with the limit
    its speeds (read off the planned positions: p_k+1 = p_k + dt v_k, exact for this linear
    system) stay within it, and without the limit they do not."""
    from kcpmpc.control import MPC

    x0, target = np.array([0.0, 0.0, 0.95, 0.0]), np.array([3.0, 0.0])
    settings = MPCSettings(standstill_iterations=0, **form)
    speeds = {}
    for name, system in (("limited", SpeedLimited()), ("free", Point())):
        mpc = MPC(point_model, system, settings=settings)
        step = mpc.step(x0, target)
        assert step.status == "solved"
        speeds[name] = np.abs(np.diff(step.plan[:, 0]) / system.dt)
    assert speeds["free"].max() > 1.3  # the limit binds
    assert speeds["limited"].max() <= 1.0 + 1e-4
    assert speeds["limited"].max() >= 0.99  # and the plan drives at it


def test_state_limits_name_the_state():
    bad = type("Bad", (Point,), {"name": "test_bad_limits", "state_limits": {"speed": (0, 1)}})
    with pytest.raises(ValueError, match=r"state_limits.speed: not a state of test_bad_limits; states: "
                                         r"x, y, vx, vy"):
        bad().state_bounds()
    flipped = type("Flipped", (Point,), {"name": "test_flipped", "state_limits": {"vx": (1, -1)}})
    with pytest.raises(ValueError, match=r"state_limits.vx: needs lower < upper"):
        flipped().state_bounds()


def test_random_excitation_starts_within_the_state_limits():
    tight = type("Tight", (Point,), {"name": "test_tight", "state_limits": {"vx": (-0.2, 0.1)}})
    data = collect_random(tight(), 20, 3, state_lower=[-1, -1, -1, -1], state_upper=[1, 1, 1, 1])
    starts = np.array([x[0] for x in data.states])
    assert starts[:, 2].min() >= -0.2 and starts[:, 2].max() <= 0.1
    assert starts[:, 3].min() < -0.5  # the unlimited component keeps the box


# -- recorded data as it comes --------------------------------------------------------------
CSV_HEAD = "episode,t,x,y,theta,v,omega,battery\n"


def test_extra_csv_columns_are_ignored_with_a_warning_naming_them(tmp_path):
    from kcpmpc.models import Trajectories

    path = tmp_path / "log.csv"
    path.write_text("episode,x,y,theta,v,omega,battery,note\n0,0,0,0,1,0,12.1,a\n0,0.1,0,0,,,12.0,b\n")
    with pytest.warns(UserWarning, match=r"ignoring the columns 'battery', 'note' \(not unicycle data"):
        data = Trajectories.load(path, Unicycle())
    assert data.n_samples == 1 and np.allclose(data.states[0][1], [0.1, 0, 0])


def test_a_time_column_checks_dt_and_splits_episodes_at_gaps(tmp_path):
    from kcpmpc.models import DataFileError, Trajectories

    rows = [(0.0, 0.0, 1), (0.1, 0.1, 1), (0.2, 0.2, 1), (0.7, 0.5, 1), (0.8, 0.6, 1), (0.9, 0.7, None)]
    path = tmp_path / "timed.csv"
    path.write_text(CSV_HEAD.replace(",battery", "") + "".join(
        f"0,{t},{x},0,0,{'' if u is None else u},{'' if u is None else 0}\n" for t, x, u in rows))
    data = Trajectories.load(path, Unicycle())  # the 0.5 s gap splits the episode
    assert data.n_episodes == 2
    np.testing.assert_allclose(data.states[0][:, 0], [0.0, 0.1, 0.2])
    np.testing.assert_allclose(data.states[1][:, 0], [0.5, 0.6, 0.7])
    assert data.n_samples == 4  # the transition across the gap is dropped
    path.write_text(CSV_HEAD.replace(",battery", "") + "0,0,0,0,0,1,0\n0,0.13,0.1,0,0,,\n")
    with pytest.raises(DataFileError, match=r"line 3, column 't': a step of 0.13 s, the system's dt "
                                            r"is 0.1 s; resample the data to dt"):
        Trajectories.load(path, Unicycle())


def test_the_calibration_runs_and_its_cache_key_follow_the_tasks_mpc_settings():
    """A calibration is made under the task's MPC settings: its training tasks carry them, and
    the key that the default model's cache and a stored calibration are checked by changes with them."""
    from kcpmpc.pipeline import calibration_task, training_scenarios

    task = load_scenario(example_path("single_obstacle"))
    tuned = parse_scenario({**task.to_dict(), "mpc": {"horizon": 12}})
    assert calibration_task(task) != calibration_task(tuned)
    assert all(s.mpc == {"horizon": 12} for s in training_scenarios(tuned, 3, seed=0))


def test_named_component_limits_share_one_validation():
    """``System.state_bounds``, ``System.input_rate_bounds`` and the MPC's state margins read
    their per-component dicts through ``named_limits``: the same messages, with a did-you-mean."""
    from kcpmpc.control.problem import limit_bounds
    from kcpmpc.control.mpc import MPCSettings
    from kcpmpc.world import named_limits

    robot = type("Typo", (Point,), {"name": "test_typo", "state_limits": {"vxx": (-1, 1)},
                                    "input_rate_limits": {"ayy": 1.0}})()
    with pytest.raises(ValueError, match=r"^state_limits.vxx: not a state of test_typo \(did you mean "
                                         r"'vx'\?\); states: x, y, vx, vy$"):
        robot.state_bounds()
    with pytest.raises(ValueError, match=r"^input_rate_limits.ayy: not an input of test_typo "
                                         r"\(did you mean 'ay'\?\); inputs: ax, ay$"):
        robot.input_rate_bounds()
    fine = Point()
    with pytest.raises(ValueError, match=r"^state_margins.vy_: not a state of .* \(did you mean 'vy'\?\)"):
        limit_bounds(fine, MPCSettings(state_margins={"vy_": 0.1}))
    with pytest.raises(ValueError, match=r"^test_typo: state_limits must be a dict of state name: "
                                         r"\(lower, upper\), got \[1, 2\]$"):
        named_limits("state_limits", [1, 2], robot, "state", "(lower, upper)", lambda p, v: v)
    assert named_limits("input_rate_limits", {"ay": 2.0}, robot, "input", "rate", lambda p, v: v) == {1: 2.0}
