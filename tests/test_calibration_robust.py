"""Calibration that survives a diverging episode, drawn for the robot it calibrates (issue 30)."""
import logging

import numpy as np
import pytest

from kcpmpc.models import collect_random, fit_model, make_model
from kcpmpc.models.lifting import horizon_position_errors
from kcpmpc.pipeline import calibration as calibration_module
from kcpmpc.pipeline.calibration import Calibration, calibrate
from kcpmpc.pipeline.screening import MAX_DIVERGED_FRACTION, screen_episodes
from kcpmpc.world.scenario import CAR_NOISE, example_path, load_scenario, noisy_car_scenario
from kcpmpc.world.systems import KinematicBicycle

def noisy_car_task(seed: int):
    """Issue 30's kind of task (``noisy_car_scenario``)."""
    return noisy_car_scenario(np.random.default_rng(seed))


# -- a diverging episode -----------------------------------------------------------------------
def _fake_episodes(monkeypatch, diverge):
    """``calibrate``'s episodes replaced by synthetic ones (200 steps, scores ~ 1 cm); the
    episodes in ``diverge`` (index -> step) turn NaN from that step on."""
    def episode(model, scenario, controller, delta, seed, max_steps, horizon, plant_factory, settings):
        i = seed - 1000
        rng = np.random.default_rng(seed)
        x = rng.normal(size=(200, 4))
        pred = x + 0.01 * rng.normal(size=x.shape)
        multi = np.abs(0.02 * rng.normal(size=(191, horizon)))
        if i in diverge:
            pred[diverge[i]:] = np.nan
            multi[diverge[i] - 3:] = np.inf  # the rollout overflows first (a window ahead)
        return x, pred, multi, {"steps": 200, "fallback_steps": i, "collision_steps": 0,
                                "termination": "reached"}
    monkeypatch.setattr(calibration_module, "_factory_episode", episode)


def test_a_diverging_episode_is_reported_and_left_out_from_its_step(monkeypatch, caplog):
    _fake_episodes(monkeypatch, {2: 50})
    like = load_scenario(example_path("bicycle"))
    with caplog.at_level(logging.WARNING):
        cal = calibrate(None, like, n_scenarios=12, seed=1000, progress=False, jobs=1)
    assert cal.runs["diverged"] == [{"episode": 2, "step": 47,
                                     "reason": "non-finite i-step-ahead prediction"}]
    assert any("episode 2 from step 47" in r.getMessage() for r in caplog.records)
    assert cal.one_step.n_samples_ == 11 * 200 + 47
    assert np.isfinite(cal.one_step.scores_).all() and np.isfinite(cal.horizon.scores_).all()
    assert np.isfinite(cal.one_step.margin(0.98))
    assert cal.runs["fallback_steps"] == sum(range(12))   # the runs' fallbacks, recorded
    assert [e["fallback_steps"] for e in cal.runs["episodes"]] == list(range(12))
    again = Calibration.from_dict(cal.to_dict())
    assert again.runs["diverged"] == cal.runs["diverged"]


def test_too_many_diverging_episodes_refuse_the_calibration_in_one_line(monkeypatch):
    n = 10
    _fake_episodes(monkeypatch, {i: 20 + i for i in range(int(MAX_DIVERGED_FRACTION * n) + 1)})
    like = load_scenario(example_path("bicycle"))
    with pytest.raises(ValueError) as err:
        calibrate(None, like, n_scenarios=n, seed=1000, progress=False, jobs=1)
    message = str(err.value)
    assert "\n" not in message and "2 of 10 episodes diverged" in message
    assert "episode 0 from step 17" in message and "must be finite" not in message


def test_screening_keeps_finite_episodes_whole():
    x = [np.zeros((5, 2)), np.ones((3, 2))]
    xs, ps, ms, found = screen_episodes(x, [a + 1 for a in x], None)
    assert found == [] and ms is None and [len(a) for a in xs] == [5, 3]
    bad = [np.zeros((5, 2)), np.array([[0.0, 0.0], [np.nan, 0.0], [1.0, 1.0]])]
    with pytest.raises(ValueError, match="1 of 2 episodes diverged"):
        screen_episodes(bad, [a + 1 for a in bad], None)
    xs, _, _, found = screen_episodes(bad, [a + 1 for a in bad], None, max_fraction=0.5)
    assert [len(a) for a in xs] == [5, 1] and (found[0].episode, found[0].step) == (1, 1)


# -- the source: a noisy car's model must not diverge ----------------------------------------
def test_noisy_car_model_is_regularised_until_its_rollout_stays_finite():
    car = KinematicBicycle(dt=0.1, wheelbase=0.3)
    data = collect_random(car, 100, 50, seed=0, **CAR_NOISE)
    held_out = collect_random(car, 20, 50, seed=9, **CAR_NOISE)
    with np.errstate(all="ignore"):
        bare = horizon_position_errors(make_model("bilinear", car, 11, 0, ridge=1e-12)
                                       .fit_trajectories(data), held_out, (0, 1), 10)
    assert not np.all(np.isfinite(bare)) or np.quantile(bare, 0.98) > 1.0  # the regression's defect
    model, report = fit_model("bilinear", car, data, 11, seed=0)
    e = horizon_position_errors(model, held_out, (0, 1), 10)
    assert report["ridge"] > 1e-12 and np.isfinite(e).all() and np.quantile(e, 0.98) < 0.2


# -- tasks a car can drive --------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(6))
def test_car_tasks_leave_room_to_turn_and_start_toward_the_first_target(seed):
    s = noisy_car_task(seed)
    R = s.system.turning_radius
    start = np.asarray(s.start_position)
    assert s.workspace.signed_distance(start) >= 0.4 + R - 1e-9
    bearing = np.arctan2(*(s.targets[0] - start)[::-1])
    assert abs(np.angle(np.exp(1j * (s.start[2] - bearing)))) <= np.pi / 2 + 1e-9
    assert np.linalg.norm(s.targets[0] - start) >= 2 * R and np.linalg.norm(s.targets[1] - s.targets[0]) >= 2 * R
    for ob in s.obstacles:
        times = np.linspace(0.0, ob.reverse_every or 0.0, 200)
        assert ob.signed_distance(start[None], times).min() >= 0.3 + R - 0.02
    assert s.disturbance.process_std.tolist() == CAR_NOISE["process_std"]


# -- end to end: noisy car tasks at 0.98 --------------------------------------------------------
@pytest.mark.slow
def test_noisy_car_tasks_reach_every_target_without_collision_at_098():
    """The model and its calibration at the deployed margin are trained once (on the first
    task: every task has the same system, noise and workspace); ten seeds' tasks each end
    ``reached`` with no collision or with a documented termination (``stalled``), never an error."""
    from kcpmpc.control import run_scenario
    from kcpmpc.core.progress import TERMINATIONS
    from kcpmpc.pipeline import default_model, margin_for

    tasks = [noisy_car_task(100 + seed) for seed in range(10)]
    model, cal = default_model(tasks[0], n_calibration=15, confidence=0.98, progress=False, jobs=1)
    assert cal.runs["fallback_steps"] >= 0 and "episodes" in cal.runs
    delta = margin_for(cal, 0.98)
    assert np.isfinite(delta)
    outcomes = []
    for i, task in enumerate(tasks):
        res = run_scenario(task, model, "rg", delta=delta, confidence=0.98, seed=i)
        outcomes.append((task.name, res.termination, res.collision_steps, res.solver_failures))
        assert res.termination in TERMINATIONS and res.collision_steps == 0, outcomes[-1]
    assert sum(o[1] == "reached" for o in outcomes) >= 9, outcomes
