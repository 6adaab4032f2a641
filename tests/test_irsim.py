"""IR-SIM worlds as plants, the CBF-QP peer and IR-SIM's behaviours (needs the irsim extra)."""
import json
import math
import sys

import numpy as np
import pytest

irsim = pytest.importorskip("irsim")

from kcpmpc.control.cbf import CBFQP  # noqa: E402
from kcpmpc.app.cli import main  # noqa: E402
from kcpmpc.integrations.irsim import (IRSimError, IRSimPlant, list_worlds, load_world, make_env, random_world_spec,  # noqa: E402
                          record_data, require_irsim, world_from_dict, world_path)
from kcpmpc.integrations.irsim_run import run_world, world_model  # noqa: E402
from kcpmpc.models.lifting import make_model, save_model  # noqa: E402
from kcpmpc.world.obstacles import Circle, Polygon  # noqa: E402
from kcpmpc.pipeline.calibration import margin_for  # noqa: E402

SMALL = "diff_small"


@pytest.fixture(scope="session")
def small_world():
    return load_world(world_path(SMALL))


@pytest.fixture(scope="session")
def small_model(small_world):
    """A quick model of the small world's robot, learned in IR-SIM and calibrated on two worlds."""
    return world_model(small_world, n_episodes=30, steps=30, n_calibration=2, progress=False)


def test_shipped_worlds_cover_kinematics_and_shapes():
    kinds, shapes, moving = set(), set(), False
    for name in list_worlds():
        w = load_world(world_path(name))
        kinds.add(w.kinematics)
        shapes |= {type(o).__name__ for o in w.obstacles}
        env = make_env(w.path)   # kcpmpc's way: never a collection inside loguru's lock
        moving |= any(not o.static for o in env.obstacle_list)
        shapes |= {o.shape for o in env.obstacle_list}
    assert kinds == {"diff", "omni", "acker"}
    assert {"circle", "rectangle", "polygon", "Circle", "Polygon"} <= shapes and moving


def test_world_read_through_irsim():
    w = load_world(world_path("diff_static"))
    spec = w.robot_spec
    assert w.kinematics == "diff" and w.dt == 0.1
    np.testing.assert_allclose(w.system.u_lower, spec["vel_min"])
    np.testing.assert_allclose(w.system.u_upper, spec["vel_max"])
    np.testing.assert_allclose(w.targets, [spec["goal"][:2]])
    assert w.tolerance == spec["goal_threshold"] and w.radius == pytest.approx(0.2)
    np.testing.assert_allclose(w.workspace.upper - w.workspace.lower, [8, 8])
    # the acceleration limits put the applied velocity in the state
    assert w.system.n_x == 5 and w.start.tolist() == [1.0, 1.2, 0.0, 0.0, 0.0]
    # every obstacle but the unobstructed one; the rotated rectangle's corners, computed here
    blocks = [o for o in w.spec["obstacle"] if not o.get("unobstructed")]
    assert len(w.obstacles) == len(blocks)
    rect = next(b for b in blocks if b["shape"]["name"] == "rectangle")
    L, W = rect["shape"]["length"], rect["shape"]["width"]
    x, y, th = rect["state"]
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    corners = np.array([[-L, -W], [L, -W], [L, W], [-L, W]]) / 2 @ R.T + [x, y]
    poly = w.obstacles[blocks.index(rect)]
    assert isinstance(poly, Polygon)
    assert sorted(map(tuple, poly.vertices.round(6))) == sorted(map(tuple, corners.round(6)))
    circle = w.obstacles[0]
    assert isinstance(circle, Circle) and circle.radius == pytest.approx(0.45)


def test_plant_measures_moving_obstacles_and_irsim_judges(small_world):
    plant = IRSimPlant(small_world)
    plant.reset(seed=0)
    before = [o.center_at(0.0) for o in plant.obstacles()]
    for _ in range(5):
        plant.apply(np.zeros(2))
    now = plant.obstacles()
    plant.apply(np.zeros(2))
    after = plant.obstacles()
    moved = [j for j, o in enumerate(now) if np.linalg.norm(o.center_at(0.0) - before[j]) > 1e-6]
    assert moved, "the dashing obstacle moved"
    for j in moved:  # the measured velocity is the motion of the next step
        np.testing.assert_allclose(now[j].velocity,
                                   (after[j].center_at(0.0) - now[j].center_at(0.0)) / plant.dt, atol=1e-9)
    # drive into the rectangle: IR-SIM flags the collision, the exact clearance is negative
    plant.reset(np.array([1.9, 1.2, math.pi / 2]), seed=0)
    for _ in range(20):
        plant.apply(np.array([1.0, 0.0]))
        if plant.collided():
            break
    assert plant.collided() and plant.clearance()[0] < 0.05
    assert plant.judged[-1][2] and len(plant.judged) == len(plant.track)


def test_model_learned_from_irsim_data(small_world):
    data = record_data(small_world, 40, 30, seed=0)
    model = make_model("bilinear", small_world.system, small_world.system.lift_dim).fit_trajectories(data)
    X, U, Xn = record_data(small_world, 10, 30, seed=1).pairs()
    err = np.linalg.norm(model.predict(X, U)[:, :2] - Xn[:, :2], axis=1)
    assert np.median(err) < 1e-6  # no acceleration limits: the diff drive is bilinear in cos/sin


def test_acceleration_limits_enter_the_state():
    w = load_world(world_path("omni_moving"))
    data = record_data(w, 40, 30, seed=0)
    xs, us = data.windows(1)
    applied, commanded, before = xs[:, 1, 3:], us[:, 0], xs[:, 0, 3:]
    np.testing.assert_allclose(applied, np.clip(commanded, before - w.acce * w.dt,
                                                before + w.acce * w.dt), atol=1e-9)


def test_cbf_keeps_the_barrier_on_a_head_on_obstacle():
    w = world_from_dict({"world": {"height": 6, "width": 6, "step_time": 0.1},
                         "robot": [{"kinematics": {"name": "diff"}, "shape": {"name": "circle", "radius": 0.2},
                                    "state": [0.5, 3.0, 0.0], "goal": [5.5, 3.05, 0.0],
                                    "vel_min": [-1, -2], "vel_max": [1, 2]}],
                         "obstacle": [{"shape": {"name": "circle", "radius": 0.5}, "state": [3.0, 3.0, 0.0]}]},
                        "cbf-head-on")
    res = run_world(w, "cbf", seed=0, max_steps=120)
    assert res.collision_steps == 0 and res.min_clearance > 0
    f = CBFQP("diff", w.system.u_lower, w.system.u_upper, w.radius, w.dt)
    x = res.trajectory[-1]
    G, b = f.rows(x, w.obstacles)
    assert np.all(G @ f(x, w.targets[0], w.obstacles) >= b - 1e-5)  # the filtered input keeps h_dot >= -alpha h


@pytest.mark.parametrize("controller", ["dash", "rvo"])
def test_irsim_behaviours_drive_the_robot(small_world, controller):
    res = run_world(small_world, controller, seed=0, max_steps=60)
    assert res.steps > 0 and np.linalg.norm(res.trajectory[-1][:2] - res.trajectory[0][:2]) > 0.5


def test_kcpmpc_run_on_a_world_end_to_end(small_world, small_model, tmp_path):
    model, calibration = small_model
    path = tmp_path / "m.kcp"
    save_model(model, path, extra={"calibration": calibration.to_dict()})
    out, fig = tmp_path / "r.json", tmp_path / "r.png"
    assert main(["run", str(small_world.path), "--model", str(path), "--confidence", "0.98",
                 "--out", str(out), "--plot", str(fig)]) == 0
    r = json.loads(out.read_text())
    assert r["world"] == SMALL and r["reached_all"] and r["collision_steps"] == 0
    assert r["delta"] == pytest.approx(margin_for(calibration, 0.98))
    assert fig.stat().st_size > 1000


def test_random_worlds_are_valid_and_deterministic(small_world):
    a = random_world_spec(3, small_world.robot_spec, {"height": 6, "width": 6})
    assert a == random_world_spec(3, small_world.robot_spec, {"height": 6, "width": 6})
    w = world_from_dict(a, "random-3")
    plant = IRSimPlant(w)
    plant.reset(seed=0)
    assert plant.clearance()[0] > w.radius and not plant.collided()


def test_bad_worlds_and_missing_extra(tmp_path, monkeypatch, capsys):
    bad = tmp_path / "two.yaml"
    bad.write_text("world: {height: 4, width: 4}\nrobot:\n  - {kinematics: {name: diff}, number: 2, goal: [1, 1, 0]}\n")
    with pytest.raises(IRSimError, match="one robot"):
        load_world(bad)
    nogoal = tmp_path / "nogoal.yaml"
    nogoal.write_text("world: {height: 4, width: 4}\nrobot:\n  - {kinematics: {name: diff}}\n")
    assert main(["run", str(nogoal)]) == 2
    assert "no goal" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "irsim", None)
    with pytest.raises(IRSimError, match=r"pip install 'kcpmpc\[irsim\]'"):
        require_irsim()
    assert main(["run", str(world_path(SMALL))]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0


@pytest.mark.slow
def test_benchmark_quick(small_model, tmp_path):
    """benchmarks/irsim.py --quick end to end (the small world's model is cached by the fixture)."""
    import os
    import subprocess
    from pathlib import Path
    out = tmp_path / "irsim.json"
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "irsim.py"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(script), "--quick", "--json", str(out)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from kcpmpc.app.experiments import load_results
    r = load_results(out)   # the summary and its per-run records beside it
    agg = r["aggregate"]
    assert {"rg", "nlp", "cbf", "dash", "rg_vs_cbf", "termination", "stalled_where_peer_reached",
            "failed_where_peer_reached", "by_world"} <= set(agg)
    runs = r["runs"]
    assert len(runs) == 8   # diff_small and one random world, four controllers
    for ctrl in ("rg", "nlp", "cbf", "dash"):  # the aggregate is the runs'
        mine = [run for run in runs if run["controller"] == ctrl]
        assert agg[ctrl]["success"]["k"] == sum(run["reached_all"] for run in mine)
        assert agg[ctrl]["collision_steps"] == sum(run["collision_steps"] for run in mine)
    cbf_done = {run["world"] for run in runs if run["controller"] == "cbf" and run["reached_all"]}
    assert agg["rg_vs_cbf"]["worlds_cbf_reached"] == len(cbf_done)
    # every run ends with a named outcome, and kcpmpc's rg reaches cleanly (no collision step,
    # no stall) every world the CBF-QP or the NLP reaches; the NLP reaches a random world
    outcome = {(run["world"], run["controller"]): run["outcome"] for run in runs}
    assert set(outcome.values()) <= {"reached", "collided", "stalled", "max_steps", "stopped"}
    for run in runs:
        assert (run["outcome"] == "reached") == (run["reached_all"] and run["collision_steps"] == 0)
        assert agg["by_world"][run["world"]][run["controller"]] == run["outcome"]
        row = agg["per_world"][run["world"]][run["controller"]]   # the run's figures per world
        assert (row["collision_steps"], row["min_clearance"]) == (run["collision_steps"], run["min_clearance"])
        assert row["first_collision_step"] is None or 1 <= row["first_collision_step"] <= run["steps"]
    peer_done = {w for (w, c), o in outcome.items() if c in ("cbf", "nlp") and o == "reached"}
    assert any(w.startswith("random-") and outcome[(w, "nlp")] == "reached" for w in peer_done)
    assert {w: outcome[(w, "rg")] for w in peer_done} == {w: "reached" for w in peer_done}
    failed = agg["failed_where_peer_reached"]["rg"]
    assert failed["worlds_peer_reached"] == len(peer_done) and not any(failed[o] for o in failed
                                                                        if o != "worlds_peer_reached")
    assert out.with_suffix(".png").stat().st_size > 1000


def test_irsim_internals_kcpmpc_reads():
    """The two IR-SIM internals kcpmpc reads for want of a public route (a robot's queued goals,
    the world's box) still exist with the meaning kcpmpc gives them: this fails first when IR-SIM
    changes them."""

    env = make_env(world_path("diff_static"), seed=0)
    robot = env.robot_list[0]
    goals = [np.asarray(g, float).ravel()[:2] for g in robot._goal]
    assert np.allclose(goals[0], np.asarray(robot.goal, float).ravel()[:2])
    box = env._world
    assert np.asarray(box.offset, float).shape == (2,) and float(box.width) > 0 and float(box.height) > 0
    assert load_world(world_path("diff_static")).scenario.targets[0] == pytest.approx(goals[0])


@pytest.mark.parametrize("kinematics, velocity", [("diff", [1.0, 0.0]), ("omni", [1.0, 0.8])])
def test_braking_distance_is_how_far_irsim_runs_on(kinematics, velocity):
    """Oracle: IR-SIM itself. The robot at top speed is commanded to stop; the distance it runs
    on under its acceleration limits is the world's ``braking_distance``, and the box the MPC
    plans in is the world's shrunk by it (by less where the start would be too near)."""
    spec = {"world": {"height": 10, "width": 10, "step_time": 0.1},
            "robot": [{"kinematics": {"name": kinematics}, "shape": {"name": "circle", "radius": 0.2},
                       "state": [2.0, 5.0, 0.0], "goal": [8.0, 5.0, 0.0], "acce": [2.0, 3.0],
                       "vel_min": [-1.0, -0.8], "vel_max": [1.0, 0.8]}]}
    w = world_from_dict(spec, f"braking-{kinematics}")
    plant = IRSimPlant(w)
    x = plant.reset(np.array([2.0, 5.0, 0.0, *velocity]), seed=0)
    p0 = x[:2].copy()
    for _ in range(20):
        x = plant.apply(np.zeros(2))
    assert np.linalg.norm(x[:2] - p0) == pytest.approx(w.braking_distance, abs=1e-9)
    ws = w.braking_workspace()
    np.testing.assert_allclose(ws.lower, w.workspace.lower + w.braking_distance)
    near = world_from_dict({**spec, "robot": [{**spec["robot"][0], "state": [0.3, 5.0, 0.0]}]}, "near")
    assert near.braking_workspace().lower[0] == pytest.approx(0.3 - 0.2)   # the start keeps its radius
    still = world_from_dict({**spec, "robot": [{k: v for k, v in spec["robot"][0].items() if k != "acce"}]}, "still")
    assert still.braking_distance == 0.0 and still.braking_workspace() is still.workspace


@pytest.mark.slow
def test_rg_commands_what_irsim_applies_past_a_dasher():
    """A dasher coming head-on at the diff robot of the random worlds (acceleration limits 2 m/s^2
    and 4 rad/s^2): kcpmpc's rg passes it without a collision step, and IR-SIM applies every
    command as given (the applied velocity in the state equals the command), so the plans never
    brake or reverse faster than the robot can (planned changes beyond IR-SIM's acceleration
    window: the model's prediction of what IR-SIM applies is wrong there, and a robot backing
    away from a dasher stood still and was hit)."""
    robot = load_world(world_path("diff_static")).robot_spec
    spec = {"world": {"height": 8, "width": 8, "step_time": 0.1, "collision_mode": "stop"},
            "robot": [{**robot, "state": [1.0, 4.0, 0.0], "goal": [7.0, 4.0, 0.0]}],
            "obstacle": [{"shape": {"name": "circle", "radius": 0.36}, "state": [5.5, 4.1, 0.0],
                          "kinematics": {"name": "omni"}, "behavior": {"name": "dash"},
                          "goal": [0.5, 4.1, 0.0], "vel_min": [-0.37, -0.37], "vel_max": [0.37, 0.37]}]}
    world = world_from_dict(spec, "dasher-head-on")
    assert np.isfinite(world.acce).all() and world.system.velocity_components == (0, 1)
    model, calibration = world_model(world, n_episodes=30, steps=30, n_calibration=2, progress=False)
    res = run_world(world, "rg", model, delta=margin_for(calibration, 0.98), seed=0, max_steps=200)
    assert res.reached_all and res.collision_steps == 0 and res.min_clearance > 0
    applied = res.trajectory[1:, 3:5]
    np.testing.assert_allclose(applied, res.inputs, atol=1e-6)


@pytest.mark.parametrize("name, evades", [("diff_static", True), ("omni_moving", True), ("acker_mixed", False)])
def test_the_harness_evades_dashers_only_with_a_robot_that_turns_in_place(name, evades):
    """The MPC controllers' reference on IR-SIM worlds evades a dasher ``EVADE_S`` seconds off
    for the diff and omni robots; the car's (``CarReference``) does not: a hold or a sideways
    waypoint breaks off its manoeuvre."""
    from kcpmpc.integrations.irsim_run import EVADE_S, world_controller

    world = load_world(world_path(name))
    model = make_model("bilinear", world.system, 20).fit_trajectories(record_data(world, 4, 20))
    reference = world_controller(world, "rg", model, 0.05).reference
    assert EVADE_S is not None and reference.evade_within == (EVADE_S if evades else None)


@pytest.mark.slow
def test_rg_is_led_out_of_a_dashers_course(monkeypatch):
    """``random-diff-71-108`` (benchmarks/irsim.py's world, seed 71): the diff robot slows beside
    a dashing rectangle turning toward a waypoint behind it. Without the reference's evasion
    (``EVADE_S`` None) every plan ends at rest Delta from where the rectangle will be and the run
    keeps only Delta from it (the benchmark's model: hit from step 51); with the harness's
    evasion rg holds or steps out of the course and reaches the goal well clear of it."""
    import kcpmpc.integrations.irsim_run as irsim_run

    robot = load_world(world_path("diff_static")).robot_spec
    world = world_from_dict(random_world_spec(np.random.default_rng([71, 500, 108]), robot), "random-diff-71-108")
    model, calibration = world_model(world, n_episodes=30, steps=30, n_calibration=2, progress=False)
    delta = margin_for(calibration, 0.98)
    evading = run_world(world, "rg", model, delta=delta, seed=71)
    assert evading.reached_all and evading.collision_steps == 0
    assert evading.min_clearance > delta + 0.1, f"min clearance {evading.min_clearance:.3f} m"
    monkeypatch.setattr(irsim_run, "EVADE_S", None)
    plain = run_world(world, "rg", model, delta=delta, seed=71)
    assert plain.min_clearance < delta + 0.01, f"min clearance {plain.min_clearance:.3f} m"
