"""A user's robot controlled within its limits (issue 22): the lifted input found by the system's
class, not its name; input-rate limits over the horizon; state limits tightened by the calibrated
error of each state."""
import numpy as np
import pytest

from kcpmpc.models import Dictionary, lifted_input, make_model
from kcpmpc.world import System, Unicycle, register_system, unregister_system


class PluginCar(System):
    """A user's car commanded by speed and steering angle, named as kcpmpc once named IR-SIM's car."""

    name = "ackermann"
    state_names = ("x", "y", "theta")
    input_names = ("speed", "steer")
    angle_indices = (2,)
    default_u_lower, default_u_upper = (-0.5, -0.5), (1.0, 0.5)

    def dynamics(self, x, u, m):
        return [x[0] + self.dt * u[0] * m.cos(x[2]), x[1] + self.dt * u[0] * m.sin(x[2]),
                x[2] + self.dt * u[0] * m.tan(u[1]) / 0.3]


def test_the_lifted_input_goes_by_the_system_class_not_its_name():
    """A plugin system called ``ackermann`` (or ``unicycle``) gets the raw input, not the
    dictionary of kcpmpc's (or IR-SIM's) system of that name; kcpmpc's own classes and their
    subclasses keep theirs, and a registration by name is kept by the named class."""
    register_system("ackermann", PluginCar)
    try:
        car = PluginCar()
        assert lifted_input(car) == (None, 1)
        model = make_model("bilinear", car, 11)
        assert model.inputs is None and model.input_degree == 1
        impostor = type("Impostor", (PluginCar,), {"name": "unicycle"})()
        assert lifted_input(impostor) == (None, 1)
        assert lifted_input(Unicycle()) == (None, 2)
        assert lifted_input(type("MyUnicycle", (Unicycle,), {"name": "mine"})()) == (None, 2)
        from kcpmpc.models import INPUT_DICTIONARIES, register_input_dictionary
        try:
            register_input_dictionary("ackermann", lambda: (None, 3))
            assert lifted_input(car) == (None, 3) and lifted_input(impostor) == (None, 3)  # a subclass
            assert lifted_input(Unicycle()) == (None, 2)
        finally:
            INPUT_DICTIONARIES.pop(PluginCar, None)
        with pytest.raises(ValueError, match="expected a System subclass or a system's name"):
            register_input_dictionary(3, lambda: (None, 1))
    finally:
        unregister_system("ackermann")


def test_irsim_robot_classes_carry_their_lifted_input():
    pytest.importorskip("irsim")
    from kcpmpc.integrations.irsim import irsim_system

    inputs, degree = lifted_input(irsim_system("acker")())
    assert isinstance(inputs, Dictionary) and degree == 2
    assert lifted_input(irsim_system("diff", velocity_state=True)())[1] == 2
    assert lifted_input(irsim_system("diff")()) == (None, 2)


# -- input-rate limits over the horizon ---------------------------------------------------------
class RateLimited(Unicycle):
    """The unicycle whose speed follows its command at 1 m/s^2 at most, its turn rate at 4 rad/s^2."""

    name = "test_rate_limited"
    input_rate_limits = {"v": 1.0, "omega": 4.0}


@pytest.fixture(scope="module")
def unicycle_model():
    from kcpmpc.models import collect_random

    system = Unicycle()
    return make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 40, 30, seed=3))


@pytest.mark.parametrize("form", [dict(solver="daqp"), dict(solver="osqp", formulation="sparse"),
                                  dict(constraint="nonlinear")])
def test_planned_inputs_keep_a_binding_rate_limit(unicycle_model, form):
    """From rest toward a target 2 m away and to the side, the free plan jumps to full speed and
    a sharp turn in the first step; with the declared rates every planned change, the first from
    the input applied last, is within rate * dt (QP condensed and sparse, NLP), and the plan
    still speeds up at that rate."""
    from kcpmpc.control import MPC, MPCSettings

    x0, target = np.zeros(3), np.array([2.0, 1.0])
    settings = MPCSettings(standstill_iterations=0, **form)
    changes = {}
    for name, system in (("limited", RateLimited()), ("free", Unicycle())):
        mpc = MPC(unicycle_model, system, settings=settings)
        step = mpc.step(x0, target)
        assert step.status == "solved"
        changes[name] = np.abs(np.diff(np.vstack([np.zeros(2), step.inputs]), axis=0))
    step_bound = RateLimited().input_rate_bounds()
    np.testing.assert_allclose(step_bound, [0.1, 0.4])
    assert np.any(changes["free"] > 2 * step_bound)  # the limit binds
    assert np.all(changes["limited"] <= step_bound + 1e-6)
    assert changes["limited"][:, 0].min() >= 0.095  # and the plan accelerates at it (OSQP: to its tolerance)


def test_input_rate_limits_name_the_input():
    bad = type("Bad", (Unicycle,), {"name": "test_bad_rates", "input_rate_limits": {"speed": 1.0}})
    with pytest.raises(ValueError, match=r"input_rate_limits.speed: not an input of test_bad_rates; "
                                         r"inputs: v, omega"):
        bad().input_rate_bounds()
    zero = type("Zero", (Unicycle,), {"name": "test_zero_rates", "input_rate_limits": {"v": 0}})
    with pytest.raises(ValueError, match=r"input_rate_limits.v: must be > 0"):
        zero().input_rate_bounds()


def test_the_braking_fallback_keeps_the_rate_limit():
    """The fallback's braking from full speed moves each input by no more than its rate limit."""
    from kcpmpc.control import BrakingFallback, system_rollout

    system = RateLimited()
    fb = BrakingFallback(system, 10, 0.2, system_rollout(system, None))
    chosen, candidates = fb.plan(np.zeros(3), np.array([1.0, 2.0]), np.zeros(10),
                                 lambda positions, times, headings: np.full(positions.shape[:-1], 10.0),
                                 np.arange(1, 11) * 0.1)
    assert chosen.kind == "brake" and chosen.safe and [c.kind for c in candidates] == ["brake", "stop"]
    U = chosen.inputs
    assert np.abs(U[-1]).max() < 0.2  # it brakes
    assert np.all(np.abs(np.diff(np.vstack([[1.0, 2.0], U]), axis=0)) <= system.input_rate_bounds() + 1e-12)


def test_irsim_acceleration_limits_are_the_inputs_rate_limits():
    pytest.importorskip("irsim")
    from kcpmpc.integrations.irsim import irsim_system

    robot = irsim_system("diff", velocity_state=True)(acce=[0.5, np.inf])
    assert robot.input_rate_limits == {"v": 0.5}
    np.testing.assert_allclose(robot.input_rate_bounds(), [0.05, np.inf])
    assert irsim_system("diff")().input_rate_limits == {}


# -- the margins of a robot commanded by accelerations ------------------------------------------
class Accelerated(System):
    """A double integrator: the input moves the position from the second step on."""

    name = "test_accelerated"
    state_names = ("x", "y", "vx", "vy")
    input_names = ("ax", "ay")
    default_u_lower, default_u_upper = (-1.0, -1.0), (1.0, 1.0)
    sample_lower, sample_upper = (-2.0, -2.0, -1.0, -1.0), (2.0, 2.0, 1.0, 1.0)

    def dynamics(self, x, u, m):
        return [x[0] + self.dt * x[2], x[1] + self.dt * x[3], x[2] + self.dt * u[0], x[3] + self.dt * u[1]]


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_input_delay_tells_acceleration_inputs_from_velocity_inputs(noise):
    """One step for the unicycle (velocities), two for the double integrator (accelerations),
    on exact data and with 1 cm of process noise on the positions (the fit then leaks a little
    of the input into the first position)."""
    from kcpmpc.models import collect_random, input_delay

    for system, delay in ((Unicycle(), 1), (Accelerated(), 2)):
        std = [noise, noise] + [0.0] * (system.n_x - 2)
        model = make_model("bilinear", system, 11).fit_trajectories(
            collect_random(system, 60, 40, seed=2, process_std=std))
        assert input_delay(model, system) == delay


# -- state limits tightened by the calibrated error of each state -------------------------------
class SpeedLimited(Accelerated):
    """The double integrator with a 1 m/s speed limit on each axis."""

    name = "test_speed_limited_2"
    state_limits = {"vx": (-1.0, 1.0), "vy": (-1.0, 1.0)}


@pytest.fixture(scope="module")
def limited_model():
    from kcpmpc.models import collect_random

    system = SpeedLimited()
    return make_model("edmd", system, 6).fit_trajectories(
        collect_random(system, 30, 30, seed=4, state_lower=[-2, -2, -1, -1], state_upper=[2, 2, 1, 1]))


@pytest.mark.parametrize("form", [dict(solver="daqp"), dict(solver="osqp", formulation="sparse"),
                                  dict(constraint="nonlinear")])
def test_planned_states_keep_the_limits_tightened_by_their_margins(limited_model, form):
    """Heading for a far target at 0.75 m/s, the plan speeds up to the limit; with a margin of
    0.2 m/s on each speed its speeds (read off the planned positions, exact for this linear
    system) stay within 1 - 0.2 and reach it; the tightening is what binds."""
    from kcpmpc.control import MPC, MPCSettings

    system, x0, target = SpeedLimited(), np.array([0.0, 0.0, 0.75, 0.0]), np.array([4.0, 0.0])
    top = {}
    for margin in (0.0, 0.2):
        settings = MPCSettings(standstill_iterations=0, state_margins={"vx": margin, "vy": margin}, **form)
        step = MPC(limited_model, system, settings=settings).step(x0, target)
        assert step.status == "solved"
        top[margin] = np.abs(np.diff(step.plan[:, 0]) / system.dt).max()
    assert top[0.0] >= 0.99 and top[0.0] <= 1.0 + 1e-4
    assert 0.8 - 1e-2 <= top[0.2] <= 0.8 + 1e-4


def test_bad_state_margins_are_one_line():
    from kcpmpc.control import MPCSettings, limit_bounds

    with pytest.raises(ValueError, match=r"state_margins.vx: must be >= 0"):
        MPCSettings(state_margins={"vx": -0.1})
    with pytest.raises(ValueError, match=r"state_margins.speed: not a state of test_speed_limited_2"):
        limit_bounds(SpeedLimited(), MPCSettings(state_margins={"speed": 0.1}))
    lo, hi = limit_bounds(SpeedLimited(), MPCSettings(state_margins={"vx": 5.0}))
    assert lo[2] == hi[2] == 0.0 and np.isinf(lo[0])  # crossed margins: the middle


def test_the_calibration_records_each_limited_states_error_quantile(limited_model):
    """Calibrated from recorded logs with noise on the speeds: one calibrator per limited state
    (vx, vy; not the positions), whose margin is the split-conformal quantile of that state's own
    one-step error (an exact oracle: the ceil((n + 1)(1 - alpha))-th smallest), kept through the
    calibration's dictionary."""
    from kcpmpc.models import collect_random
    from kcpmpc.pipeline import Calibration, calibrate_from_data

    system = SpeedLimited()
    data = collect_random(system, 20, 30, seed=5, process_std=[0.0, 0.0, 0.02, 0.01],
                          state_lower=[-2, -2, -1, -1], state_upper=[2, 2, 1, 1])
    cal = calibrate_from_data(limited_model, data, system)
    assert set(cal.state_errors) == {"vx", "vy"}
    margins = cal.state_margins(0.9)
    for i, name in ((2, "vx"), (3, "vy")):
        errors = np.sort(np.concatenate([np.abs(x[1:, i] - limited_model.predict(x[:-1], u)[:, i])
                                         for x, u in zip(data.states, data.inputs)]))
        k = int(np.ceil((len(errors) + 1) * 0.9))
        assert margins[name] == pytest.approx(errors[k - 1], rel=1e-9)
    assert margins["vx"] > 1.5 * margins["vy"]  # each state its own error
    again = Calibration.from_dict(cal.to_dict())
    assert again.state_margins(0.9) == pytest.approx(margins)
    assert Calibration(cal.one_step).state_margins(0.9) == {}


# -- --lift auto on a saturating robot -------------------------------------------------------------
class Saturating(SpeedLimited):
    """The speed-limited double integrator whose speeds saturate at the limit (the plant's own)."""

    name = "test_saturating"

    def dynamics(self, x, u, m):
        return [x[0] + self.dt * x[2], x[1] + self.dt * x[3],
                m.clip(x[2] + self.dt * u[0], -1.0, 1.0), m.clip(x[3] + self.dt * u[1], -1.0, 1.0)]


def test_lift_auto_considers_the_saturation_block_and_says_why():
    """For a robot with declared state limits ``auto`` also fits ``saturation`` (clip(v + k a)
    in the lifted input), which captures the saturating speed: it is picked, by a q98 of the
    10-step error far below the others', and the report names it with the scores; a robot
    without limits is not offered it."""
    from kcpmpc.models import collect_random, evaluate_model, fit_model

    system = Saturating()
    data = collect_random(system, 40, 40, seed=6, state_lower=[-2, -2, -1, -1], state_upper=[2, 2, 1, 1])
    model, report = fit_model("auto", system, data, 8, candidates=("edmd", "bilinear"))
    rows = report["validation"]
    assert set(rows) == {"edmd", "bilinear", "saturation"} and report["lift"] == "saturation"
    assert rows["saturation"]["q98"] < 0.1 * min(rows["edmd"]["q98"], rows["bilinear"]["q98"])
    assert report["reason"].startswith("saturation: the smallest q98 of the 10-step position error")
    assert f"{rows['saturation']['q98']:.3g} m" in report["reason"]
    held_out = evaluate_model(model, system, seed=9, n_episodes=10, steps=40)
    assert held_out["horizon_position_error"]["q98"] < 1e-3   # exact to the fit: the speed's clip
    _, plain = fit_model("auto", Accelerated(), collect_random(Accelerated(), 10, 20, seed=6), 8,
                         candidates=("edmd",))
    assert set(plain["validation"]) == {"edmd"}


def test_a_car_declaring_its_turning_radius_gets_the_products_of_its_inputs():
    """A user's car (speed, steering) that declares its turning radius: its heading rate
    v tan(delta) / L is a product of its inputs, so its raw input is lifted at degree 2; the
    10-step rollout in reverse with the wheel turned then follows the true step (the degree-1
    model turns the wrong way round in reverse)."""
    from kcpmpc.models import collect_random

    class Cart(PluginCar):
        name = "test_cart"
        heading_index = 2
        sample_lower, sample_upper = (-2.0, -2.0, -np.pi), (2.0, 2.0, np.pi)

        @property
        def turning_radius(self):
            return 0.3 / np.tan(0.5)

    car = Cart()
    assert lifted_input(car) == (None, 2) and lifted_input(PluginCar()) == (None, 1)
    data = collect_random(car, 60, 40, seed=4)
    model = make_model("bilinear", car, 11).fit_trajectories(data)
    errors = []
    for x0 in np.random.default_rng(2).uniform([-2, -2, -3], [2, 2, 3], (10, 3)):
        U = np.tile([-0.5, 0.45], (10, 1))
        x = x0
        for u in U:
            x = car.step(x, u)
        errors.append(np.linalg.norm(model.rollout(x0, U)[-1][:2] - x[:2]))
    # the car moves 0.5 m and turns by 0.8 rad over these 10 steps
    assert np.median(errors) < 0.05
