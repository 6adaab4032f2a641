"""The benchmark scripts run end to end with --quick and write well-formed results.

Each script runs once (module-scoped fixture) in a subprocess, into tmp dirs, with the test
session's model cache (``conftest.model_cache``), so the default models they share with the other
tests train once.
"""
import json
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from kcpmpc.app.experiments import load_results, records_path

# every benchmark script run end to end (--quick) in a subprocess
pytestmark = pytest.mark.slow

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(name, out_dir, cache, *extra, records=True):
    out = out_dir / f"{name}.json"
    env = {**os.environ, "KCPMPC_CACHE": str(cache), "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(BENCH / f"{name}.py"), "--quick", "--json", str(out),
                           *extra], env=env, capture_output=True, text=True, timeout=1800)  # a hang guard
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert out.with_suffix(".png").stat().st_size > 1000
    summary = json.loads(out.read_text())
    assert not set(summary) & {"runs", "episodes"}   # per-run records go beside, git ignores them
    assert records_path(out).is_file() == records and "provenance" in summary
    return load_results(out), proc.stdout


def _finite(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _prob(r):
    """A rate() record: 0 <= k <= n, rate = k / n, the interval contains the rate."""
    assert 0 <= r["k"] <= r["n"] and r["n"] > 0
    assert r["rate"] == pytest.approx(r["k"] / r["n"])
    lo, hi = r["ci95"]
    assert 0.0 <= lo <= r["rate"] <= hi <= 1.0


#: two lanes run side by side (the machine has two cores or more): the first's benchmarks train
#: models of their own, the second's share the default models of the example classes, one after
#: another, so that no model is trained twice at once
LANES = (("lifts", "horizon", "dense"), ("confidence", "rg_vs_soft", "coverage"))


@pytest.fixture(scope="module")
def results(tmp_path_factory, model_cache):
    out = tmp_path_factory.mktemp("bench")
    with ThreadPoolExecutor(len(LANES)) as pool:
        lanes = pool.map(lambda names: {n: _run(n, out, model_cache) for n in names}, LANES)
        return {name: r for lane in lanes for name, r in lane.items()}


def test_lifts(results):
    data, stdout = results["lifts"]
    assert data["benchmark"] == "lifts" and data["quick"] is True and data["dim"] == 11
    assert data["systems"] == ["unicycle", "bicycle", "ackermann"]
    lifts = ["edmd", "bilinear", "mlp", "mlp-bilinear", "mlp-input", "auto"]
    assert [(r["system"], r["lift"]) for r in data["lifts"]] == [(s, lift) for s in data["systems"]
                                                               for lift in lifts]
    for r in data["lifts"]:
        for key in ("one_step_median", "one_step_q98", "horizon_median", "horizon_q98",
                    "train_seconds", "min_clearance"):
            assert _finite(r[key]) and (r[key] >= 0 or key == "min_clearance"), key
        assert r["one_step_median"] <= r["one_step_q98"]
        assert 0 <= r["success"] <= r["runs"] and r["runs"] >= 1
        _prob(r["closed_loop"]["success"])
    by = {(r["system"], r["lift"]): r for r in data["lifts"]}
    for system in data["systems"]:
        # the lifted input is exact one step ahead: far better than EDMD, and far better over
        # the horizon too; auto picks the smallest held-out 10-step q98 of the four
        # (on the bicycle the lifted input makes EDMD exact one step ahead too: both at rounding)
        assert by[system, "bilinear"]["one_step_median"] < max(0.1 * by[system, "edmd"]["one_step_median"], 1e-8)
        assert by[system, "bilinear"]["horizon_median"] < 0.1 * by[system, "edmd"]["horizon_median"]
        auto = by[system, "auto"]
        val = auto["validation"]
        assert set(val) == {"edmd", "bilinear", "mlp-bilinear"}  # --quick: no linear-in-u MLP
        assert auto["chosen"] == min(val, key=lambda k: (val[k]["q98"], val[k]["median"]))
    assert len(data["runs"]) == 3 * 5 and "mlp-bilinear" in stdout  # auto's runs are its choice's


def test_horizon(results):
    data, stdout = results["horizon"]
    assert data["benchmark"] == "horizon" and data["horizon"] == 10
    rows = {(r["system"], r["model"], r["score"]): r for r in data["rows"]}
    assert set(rows) == {(s, m, c) for s in ("bicycle", "ackermann") for m in ("bilinear", "raw")
                         for c in ("one-step", "horizon")}
    for r in data["rows"]:
        assert r["delta"] >= 0 and r["delta_N"] >= r["delta_1"] >= 0
        for key in ("one_step_coverage", "plan_coverage_delta", "plan_coverage_horizon"):
            assert 0 <= r[key] <= 1
    for s in ("bicycle", "ackermann"):
        # the lifted input keeps the horizon-wise margins small; the raw input does not
        assert rows[s, "bilinear", "horizon"]["delta_N"] < 0.5 * rows[s, "raw", "horizon"]["delta_N"]
    assert "Delta_N" in stdout


def test_confidence(results):
    data, _ = results["confidence"]
    assert data["confidences"] == [0.98, 0.5, 0.1, 0.0]
    assert len(data["runs"]) == data["n_scenarios"] * data["n_seeds"] * 4
    assert {r["group"] for r in data["summary"]} == {"all", "noisy", "noise-free"}
    for r in data["summary"]:
        assert r["alpha"] == pytest.approx(1 - r["confidence"])
        for key in ("per_step_collision", "per_run_collision", "success"):
            _prob(r[key])
        assert _finite(r["min_clearance_worst"]) and _finite(r["delta_mean"]) and r["delta_mean"] >= 0
    # the margin grows with the confidence, and is 0 without tightening
    by = {r["confidence"]: r["delta_mean"] for r in data["summary"] if r["group"] == "noisy"}
    assert by[0.0] == 0.0 and by[0.98] >= by[0.5] >= by[0.1] >= by[0.0]


def test_rg_vs_soft(results):
    data, stdout = results["rg_vs_soft"]
    s = data["summary"]
    assert len(data["runs"]) == 2 * data["n_scenarios"] * data["n_seeds"]
    for ctrl in ("rg", "soft"):
        _prob(s[ctrl]["success"])
        for key in ("slack_active_steps", "velocity_reversals", "turn_reversals", "reversals"):
            assert s[ctrl][key]["min"] >= 0 and _finite(s[ctrl][key]["mean"])
    for r in data["runs"]:
        assert r["path_length"] >= 0 and r["reversals"] == r["velocity_reversals"] + r["turn_reversals"]
        assert 0 <= r["slack_active_steps"] <= r["steps"]
    assert s["paired"]["pairs"] == data["n_scenarios"] * data["n_seeds"]
    assert "paired:" in stdout


def test_coverage(results):
    data, _ = results["coverage"]
    assert data["confidences"] == [0.5, 0.8, 0.9, 0.95, 0.98, 0.99]
    assert {(r["class"], r["variant"]) for r in data["summary"]} == {
        ("dynamic_sequence", v) for v in ("split", "weighted", "aci", "pac")}
    for r in data["summary"]:
        if r["episodes"] == 0:  # --quick: too few calibration scores for a pac rank this high
            assert r["variant"] == "pac" and r["coverage_delta"]["rate"] is None
            continue
        for key in ("coverage_delta", "coverage_q", "coverage_delta_free"):
            c = r[key]
            assert 0 <= c["k"] <= c["n"] and c["rate"] == pytest.approx(c["k"] / c["n"])
            lo, hi = c["bootstrap_ci95"]
            assert 0 <= lo <= hi <= 1
        # Delta = Q + eps covers at least what Q covers
        assert r["coverage_delta"]["rate"] >= r["coverage_q"]["rate"]
        assert r["collision_rate"] <= r["collision_upper95"] <= 1
        assert r["delta_covers"] == (r["coverage_delta"]["rate"] >= r["confidence"])
    for conf, by in data["calibration"]["dynamic_sequence"].items():
        assert by["marginal"]["delta"] is not None
        for c in by.values():
            if c["delta"] is None:  # not supported: fewer scores than the pac rank needs
                assert c["n_samples"] < c["min_samples"]
                continue
            # the deployed margin is at least what its own calibration asks (the fixed point)
            assert c["iterations"] and c["iterations"][-1][0] == c["delta"]
            assert not c["converged"] or c["iterations"][-1][1] <= c["delta"]
    split = [r for r in data["summary"] if r["variant"] == "split"]
    deltas = [r["delta"] for r in split]
    assert deltas == sorted(deltas) and deltas[0] > 1e-3  # noise makes the scores non-trivial


def test_dense(results):
    data, stdout = results["dense"]
    assert data["benchmark"] == "dense" and data["quick"] is True
    runs = data["runs"]
    assert {(r["system"], r["layout"]) for r in runs} == {
        (s, lay) for s in ("unicycle", "bicycle") for lay in ("grid", "scatter")}
    for r in runs:
        assert 30 <= r["n_obstacles"] <= 100 and r["n_moving"] > 0
        # every run says why it ended, consistently with its own record
        assert r["termination"] in ("reached", "max_steps", "stalled", "stopped")
        assert (r["termination"] == "reached") == r["reached_all"]
        assert r["steps_without_progress"] <= r["max_steps_without_progress"] <= r["steps"]
    o = data["overall"]
    assert o["runs"] == len(runs) == sum(g["runs"] for g in data["groups"])
    assert o["success"]["k"] == sum(r["reached_all"] and r["collision_steps"] == 0 for r in runs)
    assert sum(o["terminations"].values()) == len(runs) and o["silent_failures"] == 0
    assert "overall: success" in stdout


def test_scale(tmp_path, model_cache):
    data, _ = _run("scale", tmp_path, model_cache, "--obstacles", "30", "--steps", "3",
                   records=False)  # one summary row per size, no per-run records
    (row,) = data["rows"]
    assert row["obstacles"] == 30 and row["steps"] == 3
    assert row["collision_steps"] == 0 and row["solver_failures"] == 0
    assert 0 < row["step_median_ms"] <= row["step_p95_ms"] <= row["step_max_ms"]


def test_perception(tmp_path, model_cache):
    data, stdout = _run("perception", tmp_path, model_cache)
    assert data["benchmark"] == "perception" and data["quick"] is True
    p = data["perception"]
    assert p["beams"] == 360 and p["scans"] == sum(len(e["perception_ms"]) for e in data["episodes"])
    assert 0 < p["median_ms"] <= p["p95_ms"] and 0 < p["cpu_median_ms"] <= p["cpu_p95_ms"]
    for name in ("truth", "lidar"):
        _prob(data["closed_loop"][name]["reached"])
    for r in data["runs"]:  # the lidar's run judged on the truth, as the truth's
        assert r["lidar"]["collision_steps"] >= 0 and r["lidar"]["tracks_max"] >= 1
    assert "perception: " in stdout and "lidar" in stdout


def test_bad_argument_exits_2(tmp_path):
    proc = subprocess.run([sys.executable, str(BENCH / "lifts.py"), "--jobs", "many"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--jobs" in proc.stderr
