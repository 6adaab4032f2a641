"""The physics and map benchmarks run end to end with --quick (``test_benchmarks.py``'s way, in
a file of their own so that pytest-xdist's ``--dist loadfile`` runs them beside that file's
benchmarks, not after them)."""
import pytest

from test_benchmarks import _finite, _run

pytestmark = pytest.mark.slow


def test_physics(tmp_path, model_cache):
    """benchmarks/physics.py --quick: the textbook and the learned models on PyBullet's Husky and
    racecar, each robot's rows judged by PyBullet."""
    pytest.importorskip("pybullet")
    data, stdout = _run("physics", tmp_path, model_cache, records=False)
    assert data["benchmark"] == "physics" and data["quick"] is True and data["confidence"] == 0.98
    assert [r["robot"] for r in data["robots"]] == ["husky", "racecar"]
    for r in data["robots"]:
        assert r["agent_radius"] > 0.1 and r["scale"] > 0
        for model in ("textbook", "learned"):
            e = r["errors"][model]
            assert _finite(e["median"]) and 0 <= e["median"] <= e["q98"]
        for model in ("textbook", "learned", "nlp"):
            assert _finite(r["delta"][model]) and r["delta"][model] >= 0
        assert r["delta"]["nlp"] == r["delta"]["learned"]          # one calibration of the learned model
        # learned on PyBullet: better over 10 steps than the textbook kinematics of the true dimensions
        assert r["errors"]["learned"]["median"] < r["errors"]["textbook"]["median"]
        for part, errors in (("ratios", r["errors"]), ("ratios_uniform", r["errors_uniform"]),
                             ("closed_loop_ratios", r["closed_loop_errors"])):
            for q in ("median", "q98"):
                assert r[part][q] == pytest.approx(errors["textbook"][q] / errors["learned"][q])
        b = r["errors"]["bound"]   # the nonparametric reference of the measured state
        assert _finite(b["median"]) and 0 <= b["median"] <= b["q98"]
        assert r["closed_loop_errors"]["windows"] > 0
        # the ablation: the lifted input (the Husky's also the raw one) on both recordings
        fits = {"lifted/at_bounds", "lifted/uniform"} | ({"raw/at_bounds", "raw/uniform"} if r["robot"] == "husky" else set())
        assert set(r["excitation"]) == fits | {"lifted_input"}
        assert ("pybullet-ground" in r["excitation"]["lifted_input"]) == (r["robot"] == "husky")
        for fit in fits:
            for test in ("held_out", "held_out_uniform", "closed_loop"):
                e = r["excitation"][fit][test]
                assert _finite(e["median"]) and 0 <= e["median"] <= e["q98"]
        assert 1 <= r["calibration_runs"]["learned"] <= data["sizes"]["n_calibration"]
    rows = data["rows"]
    assert [(r["robot"], r["model"]) for r in rows] == [(robot, m) for robot in ("husky", "racecar")
                                                        for m in ("textbook", "learned", "nlp")]
    for r in rows:
        assert r["scenario"] == "single_obstacle" and isinstance(r["reached"], bool)
        assert isinstance(r["collision_steps"], int) and r["collision_steps"] >= 0
        assert _finite(r["min_clearance"]) and _finite(r["ms_per_step"]) and r["ms_per_step"] > 0
        assert (r["time_s"] is None) != r["reached"]
        if r["model"] == "learned":   # both robots, the racecar with its drivable reference
            assert r["reached"] and r["collision_steps"] == 0
    assert "husky" in stdout and "racecar" in stdout


def test_maps(tmp_path, model_cache):
    data, stdout = _run("maps", tmp_path, model_cache, records=False)
    assert data["benchmark"] == "maps" and data["quick"] is True
    for row in data["maps"]:
        assert row["pieces"] >= 1 and row["cover_ratio"] >= 1.0
        k, n = (int(v) for v in row["coverage_checks"].split("/"))
        assert k == n >= 1
        assert row["query_ms_p95"] >= row["query_ms_median"] > 0
    assert "cave (ROS map)" in stdout
