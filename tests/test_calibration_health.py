"""A calibration's conditions (recorded, compared on reuse) and its health at run time
(kcpmpc.safety.health): the binomial rule against scipy's test and Monte Carlo, the actions on a
shift, the CLI's warning, --reuse-calibration and calibration_health."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from scipy.stats import binomtest

from kcpmpc.app.cli import main
from kcpmpc.models import load_model, save_model
from kcpmpc.pipeline import (Calibration, calibration_conditions, check_conditions, condition_differences,
                             scenario_conditions)
from kcpmpc.safety import CalibrationHealth, ConformalCalibrator, ShiftGuard
from kcpmpc.world import example_path, load_scenario
from kcpmpc.world.scenario import Disturbance

ALPHA = 0.02


def _quantile(rng, n=2000, scale=1.0):
    cal = ConformalCalibrator().fit_scores(np.abs(rng.normal(0, scale, n)))
    return cal, cal.quantile(1 - ALPHA)


def test_p_value_is_the_one_sided_binomial_test():
    h = CalibrationHealth(1.0, ALPHA, window=50)
    for misses, n in [(0, 10), (1, 1), (2, 2), (3, 50), (8, 100), (30, 50)]:
        assert h.p_value_of(misses, n) == pytest.approx(
            binomtest(misses, n, ALPHA, alternative="greater").pvalue, rel=1e-9)


def test_exchangeable_scores_rarely_report_a_shift_and_a_tenfold_one_at_once():
    """Monte Carlo: fresh scores from the calibration's distribution report a shift in at most
    T * level of the runs (the documented union bound), scores 10x larger within a few steps."""
    rng = np.random.default_rng(0)
    _, q = _quantile(rng)
    false, detected = 0, []
    for run in range(300):
        h = CalibrationHealth(q, ALPHA)
        for s in np.abs(rng.normal(0, 1.0, 100)):
            h.update(s)
        false += h.shift_detected
        shifted = CalibrationHealth(q, ALPHA)
        for s in np.abs(rng.normal(0, 10.0, 100)):
            shifted.update(s)
            if shifted.shift_detected and run < 299:   # detected_at is final once set; the last run's report is read
                break
        detected.append(shifted.detected_at)
    assert false / 300 <= 100 * h.level
    assert all(d is not None and d <= 10 for d in detected) and np.median(detected) <= 3
    r = shifted.report()
    assert r["scores"] == 100 and r["expected"] == pytest.approx(ALPHA * 100) and r["misses"] > 50


def test_shift_actions():
    rng = np.random.default_rng(1)
    _, q = _quantile(rng, scale=0.01)
    delta = q + 1e-3
    guards = {a: ShiftGuard(delta, CalibrationHealth(q, ALPHA), a) for a in ("warn", "stop", "adapt")}
    shifted = np.abs(rng.normal(0, 0.1, 60))
    margins = {a: [] for a in guards}
    for s in shifted:
        for a, g in guards.items():
            margins[a].append(g.margin())
            g.update(s)
    assert all(m == delta for m in margins["warn"])
    assert margins["stop"][0] == delta and np.isinf(margins["stop"][-1])
    adapt = np.array(margins["adapt"])
    assert np.all(adapt >= delta) and np.all(np.isfinite(adapt))
    assert adapt[-1] >= np.quantile(shifted, 0.9)   # up to the shifted errors
    assert guards["adapt"].report()["adapted"] and not guards["warn"].report()["adapted"]


def test_conditions_are_recorded_checked_and_compared():
    low = load_scenario(example_path("noisy_crossing"))
    now = scenario_conditions(low)
    was = copy.deepcopy(now)
    was["noise"] = {k: [v / 10 for v in vals] for k, vals in now["noise"].items()}
    diff = condition_differences(was, now)
    assert len(diff) == 2 and all("(10x)" in d for d in diff)
    assert condition_differences(now, copy.deepcopy(now)) == []
    assert condition_differences({}, now) == []
    recorded = calibration_conditions(low.system, None, "recorded_data", data={"file": "a.csv", "sha256": "0"})
    assert condition_differences(recorded, now) == []   # unknown noise: the health monitor checks it
    with_other_robot = copy.deepcopy(now)
    with_other_robot["system"]["params"]["u_upper"] = [2.0, 2.0]
    assert any(d.startswith("u_upper") for d in condition_differences(with_other_robot, now))
    cal = Calibration(ConformalCalibrator().fit_scores([0.1, 0.2]), conditions=now)
    assert Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))).conditions == now
    for bad, field in [({**now, "extra": 1}, "unknown key 'extra'"),
                       ({**now, "noise": {"process_std": [-1.0], "input_std": []}}, "noise.process_std[0]"),
                       ({**now, "confidences": [1.5]}, "confidences[0]"),
                       ({**now, "source": "guess"}, "source")]:
        with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
            check_conditions(bad)


@pytest.fixture(scope="module")
def low_noise_model(tmp_path_factory):
    """A model file whose calibration records a tenth of noisy_crossing's noise."""
    d = tmp_path_factory.mktemp("shift")
    path = d / "m.kcp"
    assert main(["train", "--episodes", "20", "--steps", "20", "--out", str(path)]) == 0
    model, extra = load_model(path)
    scenario = load_scenario(example_path("noisy_crossing"))
    noise = Disturbance(scenario.disturbance.process_std / 10, scenario.disturbance.input_std / 10)
    rng = np.random.default_rng(0)
    cal = Calibration(ConformalCalibrator(norm_indices=[0, 1]).fit_scores(np.abs(rng.normal(0, 1e-4, 500))),
                      conditions=calibration_conditions(scenario.system, noise, "closed_loop", "rg"))
    save_model(model, path, extra={**extra, "calibration": cal.to_dict()})
    return path


def test_cli_warns_on_reuse_and_reports_the_shift(low_noise_model, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["run", "noisy_crossing", "--model", str(low_noise_model), "--reuse-calibration",
                 "--on-shift", "stop", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "was made under other conditions: noise process_std" in err and "(10x)" in err
    assert "calibration shift at step" in err
    result = json.loads(out.read_text())
    health = result["calibration_health"]
    assert health["shift_detected"] and health["on_shift"] == "stop"
    assert health["miss_rate"] > 10 * ALPHA
    assert result["termination"] == "stopped"


def test_on_shift_is_checked():
    assert main(["run", "noisy_crossing", "--on-shift", "pause"]) == 2
