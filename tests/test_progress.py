"""The progress monitor and the termination of every run (kcpmpc.core.progress, run_scenario)."""
import numpy as np
import pytest

from kcpmpc.control.mpc import MPCSettings
from kcpmpc.core.progress import TERMINATIONS, ProgressMonitor
from kcpmpc.world.scenario import example_path, load_scenario, parse_scenario
from kcpmpc.control.controllers import run_scenario


@pytest.fixture(scope="module")
def trained(single_obstacle_model):
    return single_obstacle_model


def test_monitor_counts_steps_without_progress_by_its_definition():
    m = ProgressMonitor(dt=0.1, stall_time=0.5, distance_tol=0.05, radius=0.25)
    target = np.array([1.0, 0.0])
    m.start([0.0, 0.0], target)
    # creeping 1.1 cm a step toward the target: progress every 5 steps (best distance - 0.05)
    counts = [m.update([0.011 * (k + 1), 0.0], target, 0) for k in range(10)]
    assert counts == [1, 2, 3, 4, 0, 1, 2, 3, 4, 0]
    # circling 0.2 m from the anchor at constant distance: no progress, stalls after 5 steps
    anchor = np.array([0.1, 0.0])
    for k in range(5):
        assert not m.stalled
        m.update(anchor + 0.2 * np.array([0.0, (-1) ** k]), target + [0.0, 0.0], 0)
    assert m.stalled and m.steps_without_progress == 5 == m.stall_steps
    # leaving the radius is progress; so is a new target
    assert m.update([0.1, 0.3], target, 0) == 0
    assert m.update([0.1, 0.3], [5.0, 5.0], 1) == 0
    assert m.max_steps_without_progress == 5
    with pytest.raises(ValueError, match="stall_time"):
        ProgressMonitor(dt=0.1, stall_time=0.0)


def test_every_run_says_why_it_ended(trained):
    model, _ = trained
    sc = load_scenario(example_path("single_obstacle"))
    reached = run_scenario(sc, model, "rg", delta=0.01)
    assert reached.termination == "reached" and reached.reached_all
    short = run_scenario(sc, model, "rg", delta=0.01, max_steps=5)
    assert short.termination == "max_steps" and short.steps == 5 and not short.reached_all
    # an infinite margin: the controller stops on purpose; the run ends after stall_time
    stop = run_scenario(sc, model, "rg", delta=np.inf, stall_time=2.0)
    assert stop.termination == "stopped" and stop.steps == 20 == stop.steps_without_progress
    assert stop.to_dict()["termination"] == "stopped"
    assert {r.termination for r in (reached, short, stop)} <= set(TERMINATIONS)


def test_a_deadlock_ends_the_run_as_stalled(trained):
    model, _ = trained
    # a one-step horizon cannot turn the unicycle (omega acts on the position only two steps
    # ahead): facing the obstacle, forward is blocked and reversing leads away
    sc = parse_scenario({"system": {"name": "unicycle", "dt": 0.1}, "start": [-1.0, 0.0, 0.0],
                         "targets": [[0.5, 0.0]], "max_steps": 400,
                         "obstacles": [{"shape": "circle", "center": [-0.25, 0.0], "radius": 0.2}]})
    res = run_scenario(sc, model, "rg", delta=0.01, settings=MPCSettings(horizon=1, terminal=False), stall_time=3.0)
    assert res.termination == "stalled" and not res.reached_all
    assert res.steps < 400 and res.steps_without_progress == 30
    assert res.collision_steps == 0


def _wedge_field():
    """The issue's dense field: a 10 x 5 grid of circles (radius 0.12 m, 0.26 m lanes)."""
    obstacles = [{"shape": "circle", "center": [-2.25 + 0.5 * i, -1.0 + 0.5 * j], "radius": 0.12}
                 for i in range(10) for j in range(5)]
    return parse_scenario({"system": {"name": "unicycle", "dt": 0.1}, "start": [-2.8, -1.2, 0.3],
                           "targets": [[2.8, 1.3]], "max_steps": 1500,
                           "workspace": {"lower": [-3, -3], "upper": [3, 3]}, "obstacles": obstacles})


@pytest.mark.slow
def test_the_standing_linearisation_deadlock_is_fixed_and_reported(trained):
    model, _ = trained
    sc = _wedge_field()
    # linearised along the standing plan (the probe turned off) the robot used to wedge beside a
    # circle and stand there; since the costs are on normalised inputs it may get through. Either
    # way the run ends reached or "stalled" (reported, not max_steps) and never collides
    old = run_scenario(sc, model, "rg", delta=0.001, settings=MPCSettings(standstill_iterations=0))
    assert old.termination in ("reached", "stalled") and old.collision_steps == 0
    assert old.steps < 1500
    # with the probing linearisation at a standstill it threads the lanes to the goal
    new = run_scenario(sc, model, "rg", delta=0.001)
    assert new.termination == "reached" and new.collision_steps == 0 and new.steps < 400
