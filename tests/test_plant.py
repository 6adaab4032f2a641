"""Any robot: the public System interface, the registry and its entry points, the Plant contract,
and the closed loop, data collection and calibration talking to a plant."""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from kcpmpc.models.data import collect_closed_loop, collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.control.mpc import MPC
from kcpmpc.world.obstacles import Circle, Polygon, Wall
from kcpmpc.world.plant import SystemPlant, snapshot
from kcpmpc.core.protocols import Plant
from kcpmpc.world.scenario import example_path, load_scenario
from kcpmpc.pipeline.calibration import calibrate
from kcpmpc.control.controllers import make_controller, run_scenario
from kcpmpc.world.systems import System, Unicycle, UnknownDynamicsError

ROOT = Path(__file__).resolve().parents[1]


class DoubleIntegrator(System):
    name = "double_integrator"
    state_names = ("x", "y", "vx", "vy")
    input_names = ("ax", "ay")
    default_u_lower, default_u_upper = (-1.0, -1.0), (1.0, 1.0)
    sample_lower, sample_upper = (-2.0, -2.0, -0.5, -0.5), (2.0, 2.0, 0.5, 0.5)

    def __init__(self, dt=0.1, drag=0.0, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.drag = drag

    def step(self, x, u):
        v = x[2:] * (1.0 - self.drag * self.dt) + self.dt * u
        return np.concatenate([x[:2] + self.dt * v, v])


class Measured(System):
    """A robot described by its layout only: kcpmpc does not know its equations."""
    name = "measured_robot"
    state_names = ("x", "y", "theta")
    input_names = ("v", "omega")
    angle_indices = (2,)
    default_u_lower, default_u_upper = (-1.0, -2.0), (1.0, 2.0)
    sample_lower, sample_upper = (-2.0, -2.0, -3.0), (2.0, 2.0, 3.0)


class BlackBoxPlant:
    """A plant whose equations live outside kcpmpc (a simulator stand-in): a unicycle with a 10%
    weaker steering than commanded."""

    def __init__(self, dt=0.1):
        self.dt, self._k, self._x = dt, 0, None

    @property
    def t(self):
        return self._k * self.dt

    def reset(self, x0=None, seed=None):
        self._x, self._k = np.array(x0, dtype=float), 0
        return self._x.copy()

    def apply(self, u):
        x, (v, w) = self._x, u
        self._x = x + self.dt * np.array([v * np.cos(x[2]), v * np.sin(x[2]), 0.9 * w])
        self._k += 1
        return self._x.copy()

    def obstacles(self):
        return []

    def collided(self):
        return False


@pytest.fixture(scope="module")
def unicycle_model():
    system = Unicycle(dt=0.1)
    return make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 40, 30, seed=0))


# -- the System interface ------------------------------------------------------------------------
def test_a_user_system_in_a_few_lines_steps_rebuilds_and_describes_itself():
    s = DoubleIntegrator(dt=0.2, drag=0.5)
    x1 = s.step(np.array([0.0, 0.0, 1.0, 0.0]), np.array([0.0, 1.0]))
    assert np.allclose(x1, [0.2 * 0.9, 0.2 * 0.2, 0.9, 0.2])
    assert s.has_dynamics and s.n_x == 4 and s.n_u == 2
    assert s.params() == {"dt": 0.2, "drag": 0.5, "u_lower": [-1.0, -1.0], "u_upper": [1.0, 1.0]}
    again = DoubleIntegrator(**s.params())
    assert np.array_equal(again.step(x1, np.ones(2)), s.step(x1, np.ones(2)))
    d = s.describe()
    assert d["state_names"] == ["x", "y", "vx", "vy"] and d["position_indices"] == [0, 1]
    assert d["dt"] == 0.2 and len(d["dynamics"]) == 16
    json.dumps(d)  # a model file's record: JSON only
    assert np.allclose(s.stop_input(x1), 0.0)
    with pytest.raises(UnknownDynamicsError, match="no CasADi dynamics"):
        s.casadi_step()


def test_the_dynamics_fingerprint_follows_the_code():
    class Slower(DoubleIntegrator):
        def step(self, x, u):
            return super().step(x, 0.5 * u)

    assert Unicycle().dynamics_fingerprint() == Unicycle(dt=0.3).dynamics_fingerprint()
    assert Slower().dynamics_fingerprint() != DoubleIntegrator().dynamics_fingerprint()
    built = type("Dyn", (DoubleIntegrator,), {"step": lambda self, x, u: x})  # no visible source
    assert built().dynamics_fingerprint() is None


def test_a_system_without_known_equations_is_refused_where_equations_are_needed():
    s = Measured()
    assert not s.has_dynamics
    with pytest.raises(UnknownDynamicsError, match="'measured_robot' has no known equations"):
        s.step(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="no known equations"):
        SystemPlant(s)
    with pytest.raises(ValueError, match="no known equations"):
        collect_random(s, 2, 5)
    # but it is learned from a plant that knows how it moves, and controlled
    data = collect_random(s, 30, 30, seed=0, plant=BlackBoxPlant())
    model = make_model("bilinear", s, 11).fit_trajectories(data)
    X, U, Xn = data.pairs()
    assert np.max(np.abs(model.predict(X, U) - Xn)) < 1e-6


@pytest.mark.parametrize("attrs, message", [
    ({"position_indices": (0, 5)}, "position_indices must be two distinct state indices in 0..2"),
    ({"angle_indices": (1,)}, "both a position and an angle"),
    ({"input_names": ("v", "x")}, "distinct"),
    ({"state_names": ()}, "state_names must be a non-empty tuple"),
])
def test_a_bad_layout_is_named(attrs, message):
    bad = type("Bad", (Measured,), attrs)
    with pytest.raises(ValueError, match=message):
        bad()


def _fresh_interpreter(script: str, path: str = "") -> dict:
    """Run ``script`` in a new interpreter (the registry of this one stays as it is) and return
    the JSON it prints."""
    env = {"PYTHONPATH": f"{path}:{ROOT}" if path else str(ROOT), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True,
                          text=True, env=env, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_register_system_makes_a_class_known_by_name():
    out = _fresh_interpreter("""
        import json
        from kcpmpc.world.systems import System, make_system, register_system, system_names
        from kcpmpc.world.scenario import parse_scenario
        from tests.test_plant import DoubleIntegrator, Measured
        out = {}
        register_system("double_integrator", DoubleIntegrator)
        register_system("double_integrator", DoubleIntegrator)  # the same class again: fine
        out["names"] = system_names()
        s = make_system("double_integrator", dt=0.05, drag=0.1)
        out["made"] = [type(s).__name__, s.dt, s.drag]
        sc = parse_scenario({"system": {"name": "double_integrator", "drag": 0.2},
                             "start": [0, 0, 0, 0], "targets": [[1, 1]]})
        out["scenario"] = sc.system.params()
        def error(call):
            try:
                call()
            except ValueError as exc:
                return str(exc)
        out["taken"] = error(lambda: register_system("double_integrator",
                                                     type("Other", (DoubleIntegrator,), {})))
        out["renamed"] = error(lambda: register_system("other_name", Measured))
        out["not_a_system"] = error(lambda: register_system("unicycle2", dict))
        out["bad_param"] = error(lambda: make_system("double_integrator", mass=2.0))
        print(json.dumps(out))
        """)
    assert out["names"] == ["bicycle", "double_integrator", "unicycle"]
    assert out["made"] == ["DoubleIntegrator", 0.05, 0.1]
    assert out["scenario"]["drag"] == 0.2
    assert "already registered" in out["taken"]
    assert "the class's name is 'measured_robot'" in out["renamed"]
    assert "needs a subclass of kcpmpc.world.systems.System" in out["not_a_system"]
    assert "mass: unknown parameter of system 'double_integrator'" in out["bad_param"]


def test_systems_of_installed_packages_are_found_through_the_entry_point_group(tmp_path):
    """A package on sys.path with a dist-info whose entry_points.txt declares two systems (one
    broken), as pip writes it; checked in a fresh interpreter so the registry stays clean."""
    (tmp_path / "my_robots.py").write_text(textwrap.dedent("""
        import numpy as np
        from kcpmpc.world.systems import System

        class Walker(System):
            name = "walker"
            state_names = ("px", "py")
            input_names = ("vx", "vy")
            default_u_lower, default_u_upper = (-1.0, -1.0), (1.0, 1.0)
            sample_lower, sample_upper = (-1.0, -1.0), (1.0, 1.0)

            def step(self, x, u):
                return x + self.dt * u
        """))
    info = tmp_path / "my_robots-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: my-robots\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[kcpmpc.systems]\nwalker = my_robots:Walker\nbroken = my_robots:DoesNotExist\n")
    out = _fresh_interpreter("""
        import json, sys
        import numpy as np
        from kcpmpc.world.scenario import parse_scenario, ScenarioError
        from kcpmpc.world.systems import make_system, system_names
        out = {"names": system_names()}
        s = make_system("walker", dt=0.2)
        out["step"] = s.step(np.zeros(2), np.array([1.0, 0.5])).tolist()
        sc = parse_scenario({"system": {"name": "walker", "dt": 0.2}, "start": [0, 0],
                             "targets": [[1, 1]]})
        out["scenario_system"] = type(sc.system).__name__
        try:
            make_system("broken")
        except ValueError as exc:
            out["broken"] = str(exc)
        print(json.dumps(out))
        """, str(tmp_path))
    assert {"walker", "broken", "unicycle", "bicycle"} <= set(out["names"])
    assert out["step"] == [0.2, 0.1]
    assert out["scenario_system"] == "Walker"
    assert "entry point 'broken' (my_robots:DoesNotExist)" in out["broken"]
    assert "\n" not in out["broken"]


# -- the plant -------------------------------------------------------------------------------------
def test_system_plant_is_a_plant_with_seeded_noise_and_measured_obstacles():
    system = Unicycle(dt=0.1)
    moving = Circle([0.0, 1.0], 0.3, velocity=[0.2, 0.0], reverse_every=1.0)
    static = Polygon([[1, 1], [2, 1], [2, 2]])
    plant = SystemPlant(system, [moving, static], process_std=[0.01, 0.01, 0.0], input_std=[0.1, 0.0])
    assert isinstance(plant, Plant)
    x0 = np.array([0.0, 0.0, 0.3])
    a = [plant.reset(x0, seed=4)] + [plant.apply(np.array([0.5, 0.1])) for _ in range(15)]
    rng = np.random.default_rng(4)
    x, b = x0, [x0]
    for _ in range(15):
        u = np.array([0.5, 0.1]) + rng.normal(size=2) * [0.1, 0.0]
        x = system.step(x, u) + rng.normal(size=3) * [0.01, 0.01, 0.0]
        b.append(x)
    assert np.array_equal(np.array(a), np.array(b))
    assert plant.t == pytest.approx(1.5)
    now, same = plant.obstacles()
    assert same is static  # a static obstacle is its own snapshot
    assert np.allclose(now.center_at(0.0), moving.center_at(1.5))  # came back after 1 s
    assert np.allclose(now.velocity_at(0.0), moving.velocity_at(1.5))
    assert np.allclose(now.velocity, [-0.2, 0.0])
    p = np.array([[0.3, 0.4], [-1.0, 2.0]])
    assert np.allclose(now.signed_distance(p, 0.0), moving.signed_distance(p, 1.5))
    assert not plant.collided()


def test_mpc_with_measured_obstacles_equals_its_motion_model(unicycle_model):
    system = Unicycle(dt=0.1)
    obs = [Circle([0.5, 0.2], 0.2, velocity=[-0.1, 0.05], reverse_every=0.7),
           Polygon([[0.8, -0.6], [1.2, -0.6], [1.0, -0.2]], velocity=[0.0, 0.1])]
    model_mpc, measured_mpc = (MPC(unicycle_model, system, obs, delta=0.05) for _ in range(2))
    x = np.array([-0.5, 0.0, 0.0])
    for k in range(12):
        t = 0.1 * k
        a = model_mpc.step(x, [1.5, 0.0], t)
        b = measured_mpc.step(x, [1.5, 0.0], t, obstacles=[snapshot(o, t) for o in obs])
        assert np.allclose(a.u, b.u, atol=1e-7) and a.status == b.status
        x = system.step(x, a.u)
    with pytest.raises(ValueError, match="measured obstacles of wall, for which the MPC has no slots"):
        measured_mpc.step(x, [1.5, 0.0], 0.0, obstacles=[Wall([[0, 1], [1, 1]], 0.1)])


def _old_closed_loop(scenario, model, delta, seed, max_steps):
    """The closed loop as it was written before plants: the equations, the motion model at t."""
    system, dist = scenario.system, scenario.disturbance
    ctrl = make_controller("rg", scenario, model, delta)
    mpc, reference = ctrl.mpc, ctrl.reference
    rng = np.random.default_rng(seed)
    pos = list(system.position_indices)
    x, traj, target_index = scenario.start.astype(float).copy(), [], 0
    traj.append(x)
    for k in range(max_steps):
        t = k * system.dt
        target = scenario.targets[target_index]
        wp = reference(x[pos], target, scenario.obstacle_set, t, float(mpc.delta[0]), scenario.agent_radius)
        u = mpc.step(x, wp, t).u
        x = system.step(x, u + rng.normal(size=system.n_u) * dist.input_std) \
            + rng.normal(size=system.n_x) * dist.process_std
        traj.append(x)
        if np.linalg.norm(x[pos] - target) <= scenario.tolerance:
            target_index += 1
            if target_index == len(scenario.targets):
                break
    return np.array(traj)


@pytest.mark.parametrize("name, exact", [("single_obstacle", True), ("noisy_crossing", True),
                                         ("moving_polygon", False)])
def test_run_scenario_on_its_default_plant_is_the_closed_loop_of_before(unicycle_model, name, exact):
    """Static obstacles: bit for bit. Moving ones: the measured centre is c0 + d where the MPC
    used to add d itself, so rounding (1e-16 m) is all that may differ."""
    sc = load_scenario(example_path(name))
    res = run_scenario(sc, unicycle_model, "rg", delta=0.05, seed=3, max_steps=120)
    old = _old_closed_loop(sc, unicycle_model, 0.05, 3, 120)
    assert res.trajectory.shape == old.shape
    if exact:
        assert np.array_equal(res.trajectory, old)
    else:
        np.testing.assert_allclose(res.trajectory, old, rtol=0, atol=1e-8)


class ShiftedObstaclePlant(SystemPlant):
    """The scenario's plant, but its (static) obstacle is measured 0.3 m further up."""

    def obstacles(self):
        return [Circle(ob.center + [0.0, 0.3], ob.radius) for ob in super().obstacles()]


def test_the_loop_takes_the_obstacles_from_the_plant(unicycle_model):
    sc = load_scenario(example_path("single_obstacle"))
    plant = ShiftedObstaclePlant.from_scenario(sc)
    res = run_scenario(sc, unicycle_model, "rg", delta=0.05, seed=0, max_steps=60, plant=plant)
    shifted = plant.obstacles()[0]
    for k in (0, 10, len(res.trajectory) - 1):
        p = res.trajectory[k, :2]
        assert res.clearance[k] == pytest.approx(shifted.signed_distance(p, 0.0, sc.agent_radius))
    assert res.plant_collided.shape == (res.steps,) and not res.plant_collided.any()


def test_a_plant_of_unknown_equations_runs_the_closed_loop_and_collects_data(unicycle_model):
    sc = load_scenario(example_path("single_obstacle"))
    sc_free = type(sc)(name="free", system=sc.system, system_spec=sc.system_spec, start=sc.start,
                       targets=sc.targets, max_steps=80)
    res = run_scenario(sc_free, unicycle_model, "rg", seed=0, plant=BlackBoxPlant())
    assert res.steps > 0 and np.isfinite(res.trajectory).all()
    # the recorded inputs reproduce the black box, not the model's unicycle
    th = res.trajectory[:-1, 2] + 0.1 * 0.9 * res.inputs[:, 1]
    assert np.allclose(res.trajectory[1:, 2], th)
    data = collect_closed_loop(sc.system, lambda x, k: np.array([0.5, 1.0]), [np.zeros(3)], 10,
                               plant=BlackBoxPlant())
    assert np.allclose(data.states[0][-1, 2], 10 * 0.1 * 0.9 * 1.0)


def test_calibration_runs_on_the_plants_it_is_given(unicycle_model):
    sc = load_scenario(example_path("single_obstacle"))
    made = []

    def factory(scenario):
        made.append(scenario.name)
        return SystemPlant.from_scenario(scenario)

    cal = calibrate(unicycle_model, sc, n_scenarios=2, max_steps=30, progress=False, plant_factory=factory)
    assert len(made) == 2 and len(set(made)) == 2
    assert cal.one_step.n_samples_ > 0


def test_the_command_line_refuses_to_simulate_a_robot_without_equations(tmp_path):
    """A system that only describes its robot can be trained and evaluated from recorded data,
    but not simulated: one line and exit status 2 (in a fresh interpreter, which registers it)."""
    out = _fresh_interpreter(f"""
        import contextlib, io, json, os
        from kcpmpc.app.cli import main
        from kcpmpc.models.data import collect_random
        from kcpmpc.world.systems import register_system
        from tests.test_plant import BlackBoxPlant, Measured
        register_system("measured_robot", Measured)
        os.chdir({str(tmp_path)!r})
        collect_random(Measured(), 12, 20, seed=0, plant=BlackBoxPlant()).save("log.csv", Measured())
        task = {{"system": {{"name": "measured_robot"}}, "start": [0, 0, 0], "targets": [[1, 0]]}}
        open("task.json", "w").write(json.dumps(task))
        def call(*args):
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                code = main(list(args))
            return [code, [line for line in err.getvalue().splitlines() if "error" in line]]
        codes = {{
            "train_random": call("train", "--system", "measured_robot", "--out", "m.kcp"),
            "train_data": call("train", "--system", "measured_robot", "--data", "log.csv", "--out", "m.kcp"),
            "evaluate_random": call("evaluate", "m.kcp"),
            "evaluate_data": call("evaluate", "m.kcp", "--data", "log.csv"),
            "run": call("run", "task.json", "--model", "m.kcp", "--calibration-runs", "1"),
        }}
        print(json.dumps(codes))
        """)
    assert {k: v[0] for k, v in out.items()} == {"train_random": 2, "train_data": 0, "evaluate_random": 2,
                                                 "evaluate_data": 0, "run": 2}
    assert "train it from recorded episodes with --data FILE" in out["train_random"][1][0]
    assert "evaluate on recorded episodes with --data FILE" in out["evaluate_random"][1][0]
    assert "'measured_robot' has no known equations" in out["run"][1][0]
