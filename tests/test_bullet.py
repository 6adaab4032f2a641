"""The PyBullet plant (kcpmpc.integrations.bullet): determinism, isolation of plants, PyBullet's
clearances and contacts against shapely's geometry of the robot's links, the lidar against known
box distances, the input ranges against the URDFs, and the command line's one-line errors."""
import math
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("pybullet")
shapely = pytest.importorskip("shapely")

from kcpmpc.app.cli import main  # noqa: E402
from kcpmpc.core import ScanningPlant  # noqa: E402
from kcpmpc.integrations.bullet import (AT_BOUNDS, EXCITATION_HOLD, GROUND_PERIOD, ROBOTS,  # noqa: E402
                                        BulletError, BulletPlant, bullet_system, parse_plant, record_bullet_data, registered_systems,
                                        skid_inputs)
from kcpmpc.integrations.bullet_run import bullet_scenario, robot_radius  # noqa: E402
from kcpmpc.models import lifted_input  # noqa: E402
from kcpmpc.world import Circle, Polygon, Wall, example_path, load_scenario, system_names  # noqa: E402
from bullet_links import link_boxes  # noqa: E402

ROBOT_NAMES = sorted(ROBOTS)


def _drive(plant, inputs, x0):
    xs = [plant.reset(x0)]
    for u in inputs:
        xs.append(plant.apply(u))
    return np.array(xs)


def _inputs(system, n=12, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(system.u_lower, system.u_upper, size=(n, system.n_u))


@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_plant_is_deterministic_and_plants_do_not_interfere(robot):
    system = bullet_system(robot)
    x0 = np.zeros(system.n_x)
    x0[:3] = [0.3, -0.2, 0.7]
    u = _inputs(system)
    a, b = BulletPlant(system), BulletPlant(system)
    alone = _drive(a, u, x0)
    again = _drive(a, u, x0)     # the same plant after a run: reset rebuilds the world
    # two plants in one process stepped in turn, the other one driven differently
    a.reset(x0)
    b.reset(np.zeros(system.n_x))
    inter = [a.state()]
    for k, uk in enumerate(u):
        b.apply(u[::-1][k])
        inter.append(a.apply(uk))
    assert np.array_equal(alone, again)
    assert np.array_equal(alone, np.array(inter))
    assert np.linalg.norm(np.diff(alone[:, :2], axis=0), axis=1).sum() > 0.1     # it moved
    assert alone.shape == (len(u) + 1, system.n_x) and np.all(np.isfinite(alone))


@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_state_velocities_are_the_pose_differences(robot):
    """The measured body-frame velocities agree with the finite differences of the pose."""
    system = bullet_system(robot)
    plant = BulletPlant(system)
    plant.reset(np.zeros(system.n_x))
    u = np.array(system.u_upper) * 0.6
    for _ in range(10):
        x = plant.apply(u)
    x_next = plant.apply(u)
    world = (x_next[:2] - x[:2]) / system.dt
    c, s = math.cos(x[2]), math.sin(x[2])
    forward = c * world[0] + s * world[1]
    assert forward == pytest.approx(0.5 * (x[3] + x_next[3]), abs=0.05)
    assert (x_next[2] - x[2]) / system.dt == pytest.approx(0.5 * (x[5] + x_next[5]), abs=0.1)


@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_clearance_matches_shapely_and_contacts_are_collisions(robot):
    system = bullet_system(robot)
    box = [[0.8, -1.0], [1.6, -1.0], [1.6, 1.0], [0.8, 1.0]]
    obstacles = [Polygon(box), Circle([0.0, -0.9], 0.2), Wall([[-1.5, 1.2], [1.5, 1.2]], 0.1)]
    plant = BulletPlant(system, obstacles)
    plant.reset(np.zeros(system.n_x))
    foot = link_boxes(plant)
    exact = [shapely.Polygon(box), shapely.Point(0.0, -0.9).buffer(0.2, 256),
             shapely.LineString([[-1.5, 1.2], [1.5, 1.2]]).buffer(0.1, 256)]
    expected = min(foot.distance(g) for g in exact)
    clearance, box_clearance = plant.clearance()
    assert clearance == pytest.approx(expected, abs=3e-3)
    assert box_clearance == math.inf and not plant.collided()
    # driven into the box: PyBullet's contact is a collision, and its clearance goes negative
    plant.reset(np.array([0.8 - plant.radius + 0.02] + [0.0] * (system.n_x - 1)))
    forward = np.array(system.u_upper) if robot == "husky" else np.array([system.u_upper[0], 0.0])
    for _ in range(3):
        plant.apply(forward)
    assert plant.collided() and plant.judged[-1][2]
    assert plant.clearance()[0] < 1e-3


def test_moving_obstacles_follow_their_motion_model():
    system = bullet_system("husky")
    ob = Circle([2.0, 0.0], 0.2, velocity=[-0.3, 0.0])
    plant = BulletPlant(system, [ob])
    plant.reset(np.zeros(system.n_x))
    before = plant.clearance()[0]
    for _ in range(5):
        plant.apply(np.zeros(2))
    assert plant.clearance()[0] == pytest.approx(before - 0.3 * 5 * system.dt, abs=5e-3)
    snap = plant.obstacles()[0]
    assert np.allclose(snap.center_at(0.0), [2.0 - 0.15, 0.0]) and np.allclose(snap.velocity, [-0.3, 0.0])


@pytest.mark.parametrize("robot", ROBOT_NAMES)
def test_scan_returns_the_known_box_distances(robot):
    system = bullet_system(robot)
    # a box whose near face is 1.2 m ahead and a wall 0.9 m to the left, nothing behind
    plant = BulletPlant(system, [Polygon([[1.2, -0.6], [1.8, -0.6], [1.8, 0.6], [1.2, 0.6]]),
                                 Wall([[-0.5, 0.9], [0.5, 0.9]], 0.0)], n_beams=8, range_max=4.0)
    x0 = np.zeros(system.n_x)
    x0[:2] = [0.0, 0.0]
    plant.reset(x0)
    assert isinstance(plant, ScanningPlant)
    scan = plant.scan()
    assert np.allclose(scan.angles, -math.pi + np.arange(8) * math.pi / 4)
    ahead, left, behind = scan.ranges[4], scan.ranges[6], scan.ranges[0]
    assert ahead == pytest.approx(1.2, abs=2e-3)
    assert left == pytest.approx(0.9, abs=2e-3)
    assert not scan.valid[0] and behind == math.inf          # no return, not a hit of the robot
    assert np.allclose(scan.points()[0], [1.2, 0.0], atol=2e-3)
    # turned by 90 degrees: the box is on the right
    x0[2] = math.pi / 2
    plant.reset(x0)
    assert plant.scan().ranges[2] == pytest.approx(1.2, abs=2e-3)


def test_input_ranges_are_read_from_the_urdfs():
    p = pytest.importorskip("pybullet")
    husky, car = bullet_system("husky"), bullet_system("racecar")
    assert np.allclose(husky.u_upper, [1.0, 1.0]) and np.allclose(husky.u_lower, [-1.0, -1.0])
    plant = BulletPlant(car)
    c = plant.client
    joints = {p.getJointInfo(plant.robot, j, physicsClientId=c)[1].decode(): p.getJointInfo(plant.robot, j, physicsClientId=c)
              for j in range(p.getNumJoints(plant.robot, physicsClientId=c))}
    hinge = joints["left_steering_hinge_joint"]
    assert (car.u_lower[1], car.u_upper[1]) == (hinge[8], hinge[9])           # the URDF's steering range
    wheel = joints["left_rear_wheel_joint"]
    assert car.u_upper[0] <= wheel[11] * car.wheel_radius                    # within its speed limit
    assert car.turning_radius >= car.wheelbase / math.tan(1.0)    # the kinematic bound
    # commands beyond the bounds are the bounds
    x0 = np.zeros(car.n_x)
    a = _drive(plant, [np.array([5.0, 3.0])] * 5, x0)
    b = _drive(plant, [np.array([car.u_upper[0], car.u_upper[1]])] * 5, x0)
    assert np.array_equal(a, b)
    assert b[-1, 6] == pytest.approx(1.0, abs=0.05)                           # the hinges follow


def test_turning_radius_is_the_circle_the_car_drives():
    """The declared turning radius is the steady circle PyBullet drives at the top speed and full
    lock: a least-squares circle through the positions (independent of the velocities the
    measurement uses) has that radius, and only the rear wheels are driven (the front ones roll)."""
    car = bullet_system("racecar")
    plant = BulletPlant(car)
    xs = _drive(plant, [np.array([car.u_upper[0], car.u_upper[1]])] * 30, np.zeros(car.n_x))[15:, :2]
    # circle fit: x^2 + y^2 = 2 a x + 2 b y + c
    A = np.column_stack([2 * xs, np.ones(len(xs))])
    (a, b, c), *_ = np.linalg.lstsq(A, (xs ** 2).sum(axis=1), rcond=None)
    fitted = math.sqrt(c + a * a + b * b)
    assert car.turning_radius == pytest.approx(fitted, rel=0.2)
    assert car.turning_radius > 1.5 * car.wheelbase / math.tan(1.0)   # far from the kinematic bound
    p = plant.p
    front = [j for j in range(p.getNumJoints(plant.robot, physicsClientId=plant.client))
             if b"front_wheel" in p.getJointInfo(plant.robot, j, physicsClientId=plant.client)[1]]
    rear = [j for j in range(p.getNumJoints(plant.robot, physicsClientId=plant.client))
            if b"rear_wheel" in p.getJointInfo(plant.robot, j, physicsClientId=plant.client)[1]]
    torque = [abs(p.getJointState(plant.robot, j, physicsClientId=plant.client)[3]) for j in front + rear]
    assert max(torque[:len(front)]) == 0.0 and min(torque[len(front):]) > 0.0


def test_skid_turn_repeats_with_the_grounds_quarter_turn():
    """Bullet's friction directions on the plane are the world's axes: the Husky's skid turn under
    a constant command is the same from start headings a quarter turn apart and differs from one
    an eighth apart (the yaw rate swings by more than 1 rad/s), so its dynamics depend on the
    heading mod pi/2; ``skid_inputs``, the Husky's lifted input, carries that harmonic and nothing
    else of the heading."""
    system = bullet_system("husky")
    plant = BulletPlant(system)
    u = [np.array([0.7, -0.7])] * 15

    def yaw_rate(heading):
        return _drive(plant, u, np.array([0.0, 0.0, heading, 0.0, 0.0, 0.0]))[1:, 5]

    a, quarter, eighth = yaw_rate(0.3), yaw_rate(0.3 + math.pi / 2), yaw_rate(0.3 + math.pi / 4)
    assert np.allclose(a, quarter, atol=1e-6)
    assert np.abs(a - eighth).max() > 1.0 and np.ptp(a[5:]) > 1.0       # it swings, not settles
    dictionary, _ = skid_inputs()
    X = np.zeros((3, 6))
    X[:, 2] = [0.3, 0.3 + GROUND_PERIOD, 0.3 + GROUND_PERIOD / 2]
    dictionary.fit(X, np.full((3, 2), 0.5), X)
    w = dictionary.transform(X, np.full((3, 2), 0.5))
    assert np.allclose(w[0], w[1]) and not np.allclose(w[0], w[2])
    assert repr(lifted_input(system)) == repr(skid_inputs())   # the Husky's default


def test_recording_is_regenerated_by_its_seed():
    system = bullet_system("husky")
    a = record_bullet_data(system, 2, 8, seed=3)
    b = record_bullet_data(system, 2, 8, seed=3)
    c = record_bullet_data(system, 2, 8, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a.states + a.inputs, b.states + b.inputs))
    assert not np.array_equal(a.inputs[0], c.inputs[0])
    U = np.vstack(a.inputs)
    assert np.all(U >= system.u_lower) and np.all(U <= system.u_upper)
    assert np.all(np.ptp(np.vstack(a.states)[:, 3:], axis=0) > 0.05)       # the velocities vary


def test_excitation_puts_its_share_of_commands_at_the_bounds():
    """``ExcitationInputs``: each component at a bound with probability ``at_bounds`` (either bound
    equally), else uniform inside; held for ``hold`` steps; a binomial check over many draws."""
    from kcpmpc.core import Observation
    from kcpmpc.integrations.bullet import ExcitationInputs

    system = bullet_system("husky")
    lo, hi = np.asarray(system.u_lower), np.asarray(system.u_upper)
    for share in (0.0, 0.3, 1.0):
        controller = ExcitationInputs(system, np.random.default_rng(5), (1, 1), share)
        U = np.array([controller.step(Observation(0.0, np.zeros(6), [], np.zeros(2))).u for _ in range(4000)])
        assert np.all(U >= lo) and np.all(U <= hi)
        at = (U == lo) | (U == hi)
        assert abs(at.mean() - share) < 4 * math.sqrt(share * (1 - share) / U.size) + 1e-12
        if 0 < share:
            assert abs((U[at] == hi[np.nonzero(at)[1]]).mean() - 0.5) < 0.05
    held = ExcitationInputs(system, np.random.default_rng(5), (3, 3))
    U = np.array([held.step(Observation(0.0, np.zeros(6), [], np.zeros(2))).u for _ in range(9)])
    assert np.array_equal(U[0], U[2]) and not np.array_equal(U[2], U[3])
    with pytest.raises(ValueError, match="at_bounds"):
        ExcitationInputs(system, np.random.default_rng(0), at_bounds=1.5)


def test_bullet_scenario_and_the_registry():
    before = system_names()
    scenario = bullet_scenario(load_scenario(example_path("reversed_heading")), "racecar")
    assert system_names() == before and "pybullet-racecar" not in before
    assert scenario.system.name == "pybullet-racecar" and scenario.start[2] == pytest.approx(math.pi)
    assert scenario.agent_radius == pytest.approx(robot_radius(scenario.system)) and scenario.agent_radius > 0.1
    with registered_systems():
        assert "pybullet-husky" in system_names()
    assert system_names() == before


def test_unknown_plant_and_missing_pybullet_are_one_line(capsys, monkeypatch):
    with pytest.raises(BulletError, match="known: pybullet:husky, pybullet:racecar"):
        parse_plant("pybullet:segway")
    assert parse_plant("pybullet:husky") == "husky"
    assert main(["run", "single_obstacle", "--plant", "gazebo:husky"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["kcpmpc: error: --plant: unknown plant 'gazebo:husky'; known: pybullet:husky, pybullet:racecar"]
    monkeypatch.setitem(sys.modules, "pybullet", None)   # import pybullet: ImportError
    assert main(["run", "single_obstacle", "--plant", "pybullet:husky"]) == 2
    out = capsys.readouterr()
    assert out.err.strip().splitlines() == [
        "kcpmpc: error: PyBullet is not installed; install the extra: pip install 'kcpmpc[pybullet]'"]
    assert out.out == ""


@pytest.mark.slow
def test_run_on_pybullet_end_to_end(tmp_path, monkeypatch, capsys):
    """record on PyBullet, learn, calibrate in closed loop on PyBullet at the deployed margin,
    run and judge: single_obstacle is reached without contact, the result names the plant; the
    same (cached) model from the robot's lidar (``--obstacles lidar``: rayTestBatch scans through
    kcpmpc.perception) reaches it too, judged against PyBullet's true bodies."""
    import json

    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path / "cache"))
    for obstacles in ("truth", "lidar"):
        out = tmp_path / f"husky-{obstacles}.json"
        assert main(["run", "single_obstacle", "--plant", "pybullet:husky", "--calibration-runs", "4",
                     "--obstacles", obstacles, "--out", str(out)]) == 0
        res = json.loads(out.read_text())
        assert res["plant"] == "pybullet:husky" and res["scenario"] == "single-obstacle@pybullet:husky"
        assert res["reached_all"] and res["collision_steps"] == 0 and res["min_clearance"] > 0
        assert 0 < res["delta"] < 0.5 and res["confidence"] == 0.98
        assert res["agent_radius"] == pytest.approx(robot_radius(bullet_system("husky")))
        assert res.get("obstacle_source", "truth") == obstacles
    assert min(res["tracks_per_step"]) >= 1          # the obstacle is seen at every scan
    capsys.readouterr()


def test_importing_pybullet_through_kcpmpc_prints_nothing():
    """PyBullet's C module prints its build time on stdout at import; kcpmpc's import of it is
    silenced, so a command's stdout (a JSON result, a table) stays clean."""
    code = ("import sys; from kcpmpc.integrations.bullet import require_pybullet; "
            "require_pybullet(); print('after', file=sys.stdout)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == "after\n" and "build time" not in out.stderr


def test_lidar_obstacles_on_pybullet():
    """``--obstacles lidar`` on PyBullet: the controller is built without the scenario's
    obstacles and gets the tracks of BulletPlant.scan(); the perceived shapes lie on the true
    body (shapely), and the run's clearances and contacts are still PyBullet's."""
    from shapely.geometry import Polygon as ShapelyPolygon
    from shapely.ops import unary_union

    from kcpmpc.integrations.bullet_run import run_bullet
    from kcpmpc.models.lifting import fit_model
    from kcpmpc.perception import LidarPlant

    scenario = bullet_scenario(load_scenario(example_path("single_obstacle")), "husky")
    model, _ = fit_model("bilinear", scenario.system, record_bullet_data(scenario.system, 6, 30, seed=0),
                         scenario.system.lift_dim)
    res, plant = run_bullet(scenario, model, "rg", delta=0.05, max_steps=25, obstacles="lidar")
    assert isinstance(plant, LidarPlant) and isinstance(plant.plant, BulletPlant)
    record = plant.record()
    assert record["obstacle_source"] == "lidar" and len(record["tracks_per_step"]) == res.steps + 1
    assert min(record["tracks_per_step"]) >= 1                      # the obstacle is seen at every scan
    truth = unary_union([ShapelyPolygon(r) for ob in scenario.obstacles for r in ob.outline(plant.t)])
    # a track is a snapshot of now (time 0), moving with its filtered velocity from there
    seen = unary_union([ShapelyPolygon(r) for ob in plant.obstacles() for r in ob.outline(0.0)])
    scan = plant.scan()
    finite = np.isfinite(scan.ranges)
    angles = scan.pose[2] + scan.angle_min + scan.angle_increment * np.arange(len(scan.ranges))
    hits = scan.pose[:2] + scan.ranges[finite, None] * np.column_stack([np.cos(angles), np.sin(angles)])[finite]
    tol = 4 * scan.noise_std + 0.005                                         # the range noise
    assert len(hits) > 3 and truth.buffer(tol).contains(shapely.geometry.MultiPoint(hits))  # PyBullet's rays
    assert seen.buffer(tol).contains(shapely.geometry.MultiPoint(hits))     # the tracks cover what is seen
    assert truth.buffer(0.3).contains(seen)                                  # and nothing far from the body
    judged = np.array(plant.plant.judged[:res.steps + 1])
    assert np.array_equal(res.clearance, judged[:, 0])              # PyBullet's clearances
    assert res.collision_steps == int(((judged[1:, 0] < 0) | (judged[1:, 1] < 0) | (judged[1:, 2] > 0)).sum())
    with pytest.raises(ValueError, match="obstacles: must be"):
        run_bullet(scenario, model, obstacles="radar")


def test_bullet_model_calibrates_with_the_stopping_rule(monkeypatch):
    """``bullet_model`` hands its confidence and tolerance to ``calibrate`` (the early-stopping
    rule of the closed-loop calibration on PyBullet; tolerance None runs every calibration run),
    and its runs' MPCs are not compiled."""
    from kcpmpc.integrations import bullet_run
    from kcpmpc.pipeline import CALIBRATION_TOLERANCE

    class Called(Exception):
        pass

    def fake(model, like, **kw):
        raise Called(kw)

    monkeypatch.setattr(bullet_run, "calibrate", fake)
    scenario = bullet_scenario(load_scenario(example_path("single_obstacle")), "husky")
    for tolerance, expected in ((CALIBRATION_TOLERANCE, CALIBRATION_TOLERANCE), (None, None)):
        with pytest.raises(Called) as called:
            bullet_run.bullet_model(scenario, lift="bilinear", n_episodes=3, steps=12, n_calibration=18,
                                    confidence=0.98, tolerance=tolerance, cache=False, progress=False)
        kw = called.value.args[0]
        assert kw["confidence"] == 0.98 and kw["tolerance"] == expected and kw["n_scenarios"] == 18
        assert kw["compile"] is False   # a physics step costs far more than the compiled QP saves


def test_bullet_model_fits_a_recording_it_is_given(monkeypatch):
    """``bullet_model(recording=...)`` fits the caller's recording and records none itself; a
    recording of another number of episodes than the key names is refused before any work."""
    from kcpmpc.integrations import bullet_run
    from kcpmpc.models import Trajectories

    class Called(Exception):
        pass

    def fit(lift, system, data, dim, **kw):
        raise Called(data)

    def record(*args, **kw):
        raise AssertionError("recorded again")

    monkeypatch.setattr(bullet_run, "fit_model", fit)
    monkeypatch.setattr(bullet_run, "record_bullet_data", record)
    scenario = bullet_scenario(load_scenario(example_path("single_obstacle")), "husky")
    system = scenario.system
    recording = Trajectories()
    for _ in range(3):
        recording.append(np.zeros((13, system.n_x)), np.zeros((12, system.n_u)))
    with pytest.raises(Called) as called:
        bullet_run.bullet_model(scenario, n_episodes=3, steps=12, recording=recording, cache=False, progress=False)
    assert called.value.args[0] is recording
    with pytest.raises(ValueError, match="recording: 3 episodes, the model's key names n_episodes=4"):
        bullet_run.bullet_model(scenario, n_episodes=4, steps=12, recording=recording, cache=False, progress=False)


def test_a_registered_lifted_input_is_a_model_of_its_own(monkeypatch):
    """The cache key of ``bullet_model`` names the robot's lifted input: the raw input registered
    for the Husky never reuses the default (``skid_inputs``) model, nor the other way round; the
    key names the recording's excitation."""
    from kcpmpc.integrations import bullet_run
    from kcpmpc.integrations.bullet import BulletHusky
    from kcpmpc.models import INPUT_DICTIONARIES, register_input_dictionary

    class Called(Exception):
        pass

    def fake(name, key, *args, **kw):
        raise Called(key)

    monkeypatch.setattr(bullet_run, "cached_model", fake)
    monkeypatch.setattr(bullet_run, "require_pybullet", lambda: (__import__("pybullet"), None))
    scenario = bullet_scenario(load_scenario(example_path("single_obstacle")), "husky")
    keys = []
    for register in (False, True):
        if register:
            monkeypatch.setitem(INPUT_DICTIONARIES, BulletHusky, skid_inputs)
            register_input_dictionary(BulletHusky, lambda: (None, 1))
        with pytest.raises(Called) as called:
            bullet_run.bullet_model(scenario, lift="bilinear", n_episodes=3, steps=12, progress=False)
        keys.append(called.value.args[0])
    assert keys[0]["task"]["inputs"] != keys[1]["task"]["inputs"]
    assert "pybullet-ground" in keys[0]["task"]["inputs"] and {**keys[0], "task": None} == {**keys[1], "task": None}
    assert keys[0]["task"]["excitation"] == [AT_BOUNDS, *EXCITATION_HOLD]
