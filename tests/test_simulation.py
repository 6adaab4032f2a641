import json
import logging

import numpy as np
import pytest

from kcpmpc.control.mpc import MPCSettings
from kcpmpc.control.qp import OSQPBackend, QPResult
from kcpmpc.world.scenario import example_path, load_scenario, parse_scenario
from kcpmpc.pipeline.calibration import calibrate, default_model, margin_for, training_scenarios
from kcpmpc.control.controllers import make_controller, run_scenario

RESULT_KEYS = {"scenario", "controller", "confidence", "delta", "reached_all", "targets_reached",
               "steps", "time_s", "collision_steps", "min_clearance", "slack_active_steps", "relaxed_steps",
               "deadline_misses", "deadline_causes",
               "solver_failures", "termination", "steps_without_progress",
               "max_steps_without_progress", "waiting_steps", "escape_steps", "escapes", "step_ms", "trajectory"}


def small_scenario(**changes):
    d = {"name": "small", "system": {"name": "unicycle", "dt": 0.1}, "start": [-1.0, 0.0, 0.0],
         "targets": [[0.6, 0.3]], "max_steps": 150,
         "workspace": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0]},
         "obstacles": [{"shape": "circle", "center": [-0.2, 0.1], "radius": 0.25}]}
    d.update(changes)
    return parse_scenario(d)


@pytest.fixture(scope="module")
def trained(single_obstacle_model):
    return single_obstacle_model


def test_result_contract_and_end_to_end(trained):
    model, calibrator = trained
    sc = small_scenario()
    delta = margin_for(calibrator, 0.98)
    res = run_scenario(sc, model, "rg", delta=delta, confidence=0.98, seed=0)
    d = res.to_dict()
    assert set(d) == RESULT_KEYS
    json.dumps(d)  # plain JSON types only
    assert d["reached_all"] and d["targets_reached"] == 1 and d["collision_steps"] == 0
    assert d["scenario"] == "small" and d["controller"] == "rg" and d["delta"] == pytest.approx(delta)
    assert len(d["trajectory"]) == d["steps"] + 1 and d["trajectory"][0] == [-1.0, 0.0, 0.0]
    assert d["time_s"] == pytest.approx(d["steps"] * 0.1)
    assert np.linalg.norm(np.array(d["trajectory"][-1][:2]) - [0.6, 0.3]) <= sc.tolerance
    # min_clearance is the true signed distance, recomputed here independently
    traj = np.array(d["trajectory"])
    t = 0.1 * np.arange(len(traj))
    true = sc.obstacles[0].signed_distance(traj[:, :2], t)
    assert d["min_clearance"] == pytest.approx(true.min())
    assert d["step_ms"]["median"] <= d["step_ms"]["p95"] <= d["step_ms"]["max"]


def test_collision_steps_count_true_overlaps(trained):
    model, _ = trained
    # a robot with a radius that must squeeze by: count agrees with the recorded clearance
    sc = small_scenario(agent_radius=0.1)
    res = run_scenario(sc, model, "soft", delta=0.0, seed=0)
    assert res.collision_steps == int(((res.clearance[1:] < 0) | (res.workspace_clearance[1:] < 0)).sum())
    assert res.min_clearance == pytest.approx(res.clearance.min())


def test_noise_acts_on_true_system_and_is_seeded(trained):
    model, _ = trained
    noisy = {"process_std": [0.01, 0.01, 0.01], "input_std": [0.05, 0.05]}
    sc = small_scenario(disturbance=noisy, max_steps=30)
    a = run_scenario(sc, model, "rg", delta=0.05, seed=3)
    b = run_scenario(sc, model, "rg", delta=0.05, seed=3)
    c = run_scenario(sc, model, "rg", delta=0.05, seed=4)
    assert np.array_equal(a.trajectory, b.trajectory)
    assert not np.allclose(a.trajectory[:len(c.trajectory)][-5:], c.trajectory[:len(a.trajectory)][-5:])
    # the model is near exact: the one-step errors are the noise, not model error
    errors = np.linalg.norm(a.trajectory[1:, :2] - a.predictions[:, :2], axis=1)
    assert 0.003 < np.median(errors) < 0.05
    clean = run_scenario(small_scenario(max_steps=30), model, "rg", delta=0.05, seed=3)
    assert np.linalg.norm(clean.trajectory[1:, :2] - clean.predictions[:, :2], axis=1).max() < 1e-6


def test_reference_generator_escapes_wall_where_soft_only_deadlocks(trained):
    model, _ = trained
    sc = load_scenario(example_path("wall_opening"))
    for delta in (0.03, 0.05):
        rg = run_scenario(sc, model, "rg", delta=delta, seed=0)
        soft = run_scenario(sc, model, "soft", delta=delta, seed=0, max_steps=300)
        assert rg.reached_all and rg.collision_steps == 0
        # tracking the target directly either stalls at the wall or pushes through it on slack
        assert not soft.reached_all or soft.collision_steps > 0


class EveryThirdFails(OSQPBackend):
    """OSQP whose every third solve returns a NaN solution (a public seam: a back-end class)."""

    calls = 0

    def solve(self):
        type(self).calls += 1
        res = super().solve()
        if type(self).calls % 3 == 0:
            return QPResult(res.status, res.iterations, np.full_like(res.x, np.nan), res.y)
        return res


def test_solver_failure_falls_back_and_never_raises(trained, caplog):
    model, _ = trained
    sc = small_scenario(max_steps=40)
    EveryThirdFails.calls = 0
    with caplog.at_level(logging.WARNING, logger="kcpmpc.control.mpc"):
        res = run_scenario(sc, model, "rg", delta=0.02, seed=0,
                           settings=MPCSettings(solver=EveryThirdFails))
    # one failure (and one log line) per failed step; a failed standstill probe is not one
    logged = sum("fallback_numerical" in r.getMessage() for r in caplog.records)
    assert 0 < res.solver_failures == logged <= EveryThirdFails.calls // 3
    assert res.to_dict()["solver_failures"] == res.solver_failures
    assert np.all(np.isfinite(res.trajectory))


def test_calibration_uses_fresh_training_scenarios(trained):
    model, _ = trained
    like = load_scenario(example_path("noisy_crossing"))
    tasks = training_scenarios(like, 3, seed=5)
    assert len(tasks) == 3 and all(t.system is like.system for t in tasks)
    assert all(np.allclose(t.disturbance.process_std, like.disturbance.process_std) for t in tasks)
    assert all(t.to_dict()["obstacles"] != like.to_dict()["obstacles"] for t in tasks)
    cal = calibrate(model, like, n_scenarios=3, seed=5, max_steps=60, progress=False)
    assert cal.one_step.n_samples_ > 50
    # noisy dynamics give positive scores: a real margin, growing with confidence
    assert 0 < margin_for(cal, 0.5) < margin_for(cal, 0.9) < margin_for(cal, 0.98)
    assert margin_for(cal, 0.0) == 0.0
    with pytest.raises(ValueError, match="confidence"):
        margin_for(cal, 1.0)


def test_calibration_at_the_deployed_margin_is_a_fixed_point(trained):
    from kcpmpc.pipeline.calibration import calibrate_deployed, Calibration, MARGIN_TOLERANCE
    model, _ = trained
    like = load_scenario(example_path("noisy_crossing"))
    cal = calibrate(model, like, n_scenarios=3, seed=7, max_steps=40, horizon=None, progress=False, jobs=1)
    entry = calibrate_deployed(model, like, cal, 0.9, progress=False, jobs=1)
    # the first pass runs at the nominal calibration's margin; each later one at the last margin
    assert entry.iterations[0][0] == pytest.approx(cal.one_step.margin(0.9))
    for (d0, m0), (d1, _) in zip(entry.iterations, entry.iterations[1:]):
        assert m0 > d0 and d1 == m0
    (d, m) = entry.iterations[-1]
    assert entry.converged and m <= d + MARGIN_TOLERANCE and entry.delta == max(d, m)
    assert entry.calibrator.margin(0.9) <= entry.delta
    # oracle: the deployed scores are exactly those of the same tasks and seeds run at the last
    # pass's margin
    again = calibrate(model, like, n_scenarios=3, seed=7, max_steps=40, delta=d,
                      horizon=None, progress=False, jobs=1)
    np.testing.assert_array_equal(entry.calibrator.scores_, again.one_step.scores_)
    assert margin_for(cal, 0.9) == entry.delta and cal.at(0.8) is None
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.to_dict() == cal.to_dict() and margin_for(back, 0.9) == entry.delta


def test_default_model_is_cached_and_keyed(tmp_path, monkeypatch):
    import kcpmpc.pipeline.calibration as calibration

    # a cache of its own: the session's is shared with other workers, which write into it
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path))
    model_cache = tmp_path
    sc = small_scenario(system={"name": "unicycle", "dt": 0.2})
    # small sizes: the keying does not depend on them (jobs is not part of the key)
    quick = dict(n_episodes=20, steps=30, n_calibration=2, jobs=1, progress=False)
    m1, c1 = default_model(sc, **quick)
    files = set(model_cache.glob("*.kcp"))

    def must_not_run(*args, **kwargs):
        raise AssertionError("a cached default model was trained or calibrated again")

    with monkeypatch.context() as patch:   # a reused entry neither fits nor calibrates
        patch.setattr(calibration, "fit_model", must_not_run)
        patch.setattr(calibration, "calibrate", must_not_run)
        m2, c2 = default_model(sc, **quick)
    assert set(model_cache.glob("*.kcp")) == files  # reused, nothing new written
    X = np.random.default_rng(0).normal(size=(5, 3))
    U = np.random.default_rng(1).normal(size=(5, 2))
    assert np.array_equal(m1.predict(X, U), m2.predict(X, U))
    assert c1.one_step.quantile(0.9) == c2.one_step.quantile(0.9)
    default_model(sc, **quick, seed=1)  # a changed setting: a new entry
    assert len(set(model_cache.glob("*.kcp"))) == len(files) + 1


def test_controller_and_model_mismatch_are_named(trained):
    model, _ = trained
    with pytest.raises(ValueError, match="unknown controller 'mpc'"):
        make_controller("mpc", small_scenario(), model)
    bike = parse_scenario({"system": {"name": "bicycle"}, "start": [0, 0, 0, 0], "targets": [[1, 1]]})
    with pytest.raises(ValueError, match="bicycle"):
        make_controller("rg", bike, model)


def test_online_adaptive_margin_updates_every_step_and_an_infinite_one_stops(trained):
    from kcpmpc.safety.conformal import AdaptiveConformal

    model, _ = trained
    noisy = {"process_std": [0.01, 0.01, 0.01], "input_std": [0.05, 0.05]}
    sc = small_scenario(disturbance=noisy, max_steps=40)
    aci = AdaptiveConformal(alpha=0.1, gamma=0.05).fit(np.linspace(0.001, 0.04, 50))
    res = run_scenario(sc, model, "rg", delta=0.02, seed=0, online=aci)
    assert len(aci.errors_) == res.steps and len(res.deltas) == res.steps
    # the margin follows alpha_t: the quantile of the scores seen so far plus eps, every step
    assert len(set(np.round(res.deltas, 9))) >= 3
    for k in range(1, res.steps):
        past = np.concatenate([np.linspace(0.001, 0.04, 50), aci.scores_[50:50 + k]])
        expected = AdaptiveConformal(alpha=aci.alphas_[k]).fit(past).margin(eps=1e-3)
        assert res.deltas[k] == pytest.approx(expected)
    assert res.delta == pytest.approx(res.deltas.max())
    # a miscovering start drives alpha_t below 0: an infinite margin, the robot stops, no crash
    aci = AdaptiveConformal(alpha=0.01, gamma=0.5).fit(np.full(5, 1e-6))
    res = run_scenario(sc, model, "rg", delta=0.02, seed=0, online=aci, max_steps=15)
    assert np.isinf(res.deltas).any()
    k = int(np.argmax(np.isinf(res.deltas)))
    assert np.allclose(res.inputs[k], sc.system.stop_input(res.trajectory[k]))


def test_result_without_obstacles_is_valid_json(trained):
    model, _ = trained
    sc = small_scenario(obstacles=[], max_steps=30)
    d = run_scenario(sc, model, "rg", seed=0).to_dict()
    assert d["min_clearance"] is None and d["reached_all"]
    json.dumps(d, allow_nan=False)


def test_reused_controller_gives_the_same_run_as_a_fresh_one(trained):
    model, _ = trained
    sc = small_scenario(max_steps=60)
    objects = make_controller("rg", sc, model, delta=0.02)
    first = run_scenario(sc, model, "rg", delta=0.02, seed=0, controller_objects=objects)
    again = run_scenario(sc, model, "rg", delta=0.02, seed=0, controller_objects=objects)
    fresh = run_scenario(sc, model, "rg", delta=0.02, seed=0)
    # the same run up to round-off (OSQP refactors its KKT system on reset)
    assert first.steps == again.steps == fresh.steps
    np.testing.assert_allclose(first.trajectory, again.trajectory, atol=1e-8)
    np.testing.assert_allclose(first.trajectory, fresh.trajectory, atol=1e-8)
