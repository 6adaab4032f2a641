"""benchmarks/timing.py runs end to end in its quick mode and writes the documented JSON
(keys and positive numbers only: wall-clock thresholds belong in the benchmark, not a test)."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

# the timing benchmark run end to end in a subprocess
pytestmark = pytest.mark.slow

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "timing.py"


def positive(v):
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


def test_timing_quick_writes_the_json_and_figure(tmp_path):
    out = tmp_path / "timing.json"
    pin = ["--cpu", str(max(os.sched_getaffinity(0)))] if hasattr(os, "sched_getaffinity") else []
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--steps", "10", "--json", str(out),
                           "--scaling-obstacles", "1", "3", "--scaling-horizons", "10",
                           "--scaling-steps", "5", *pin],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert str(out) in proc.stdout
    data = json.loads(out.read_text())
    for key in ("qp", "nlp"):
        for stat in ("median_ms", "p95_ms", "p99_ms", "max_ms"):
            assert positive(data[key][stat]), (key, stat)
        assert data[key]["median_ms"] <= data[key]["p95_ms"] <= data[key]["p99_ms"] <= data[key]["max_ms"]
        assert positive(data[key]["total"]["median_ms"])
    assert set(data["backends"]) == {"osqp", "daqp", "piqp"} and data["qp_solver"] == "daqp"
    for name, b in data["backends"].items():
        for stat in ("median_ms", "p95_ms", "p99_ms", "max_ms", "iterations_median"):
            assert positive(b[stat]), (name, stat)
        assert set(b["parts_median_ms"]) == {"parameters", "data", "update", "solve", "plan"}
        assert 0 <= data["first_input_max_diff"][name] < 0.2
    assert data["qp"]["median_ms"] == data["backends"]["daqp"]["median_ms"]
    assert data["first_input_max_diff"]["daqp"] < 1e-4  # an exact active-set solution
    step = data["step"]
    assert step["median_ms"] <= step["p95_ms"] <= step["p99_ms"]
    assert step["median_ms"] >= data["qp"]["median_ms"]  # the reference generator on top
    for key in ("speedup_median", "n_steps", "horizon", "lift_dim", "ipopt_iterations_median",
                "osqp_iterations_median", "qp_iterations_median"):
        assert positive(data[key]), key
    assert data["horizon"] == 10 and data["lift_dim"] == 11
    assert data["cpu"]["model"] and data["cpu"]["count"] >= 1
    if pin:  # the run says where it ran
        assert data["cpu"]["affinity"] == [int(pin[1])]
    assert set(data["per_scenario"]) == {"single_obstacle", "dynamic_sequence"}
    for per in data["per_scenario"].values():
        assert 0 < per["qp"]["n_steps"] <= 10 and 0 < per["nlp"]["n_steps"] <= 10
        assert positive(per["speedup_median"])
    rows = data["scaling"]["rows"]
    assert {(r["backend"], r["obstacles"], r["horizon"]) for r in rows} == {
        (b, n, 10) for b in ("osqp", "daqp", "piqp") for n in (1, 3)}
    assert all(positive(r["median_ms"]) and positive(r["p95_ms"]) for r in rows)
    figure = out.with_suffix(".png")
    assert figure.is_file() and figure.stat().st_size > 1000


def test_timing_with_a_deadline_and_load_reports_overshoot_and_misses(tmp_path):
    """--deadline-ms with --load: quiet and loaded whole steps side by side (no deadline), then
    the closed loops with the deadline, quiet and loaded, each with the MPC step's own
    statistics, the steps beyond the deadline and the largest overshoot, the misses by cause
    and the runs that reached every target (a linear model: --lift edmd); --examples runs the
    named examples at the deadline; the goals are compared."""
    out = tmp_path / "timing.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--steps", "10", "--json", str(out),
                           "--backends", "daqp", "--lift", "edmd", "--load", "1", "--deadline-ms", "2",
                           "--examples", "single_obstacle", "--example-backends", "daqp",
                           "--scaling-obstacles", "1", "--scaling-horizons", "10",
                           "--scaling-steps", "5"], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data["settings"]["deadline_ms"] == 2 and data["settings"]["model"].startswith("edmd")
    assert len(data["cpu"]["load_average_at_start"]) == 3
    load = data["load"]
    assert load["competing_processes"] == 1 and load["deadline_ms"] is None
    for part in ("quiet", "loaded"):
        assert set(load[part]) == {"daqp", "nlp"}
        for d in load[part].values():
            assert d["n_steps"] > 0 and d["runs"] == 2 and d["deadline_misses"] == 0
    deadline = data["deadline"]
    assert deadline["deadline_ms"] == 2 and deadline["competing_processes"] == 1
    for part in ("quiet", "loaded"):
        assert set(deadline[part]) == {"daqp", "nlp"}
        for d in deadline[part].values():
            assert d["n_steps"] > 0 and d["runs"] == 2
            assert 0 <= d["mpc_over_deadline"] <= d["step_over_deadline"] <= d["n_steps"]
            assert d["mpc_overshoot_max_ms"] >= 0 and d["mpc"]["median_ms"] <= d["median_ms"]
            assert 0 <= d["deadline_misses"] <= d["failures"] <= d["n_steps"]
            assert sum(d["deadline_causes"].values()) == d["deadline_misses"]
            assert set(d["deadline_causes"]) <= {"reference", "setup", "solve"}
            # the overshoot is at most its two parts; every fallback is counted by its kind
            assert d["step_overshoot_max_ms"] <= d["reference_late_max_ms"] + d["mpc_late_max_ms"] + 1e-9
            assert sum(d["fallbacks"].values()) == d["failures"]
            assert set(d["fallbacks"]) <= {"brake", "shift", "stop"}
            assert (d["fallback_ms"] is None) == (d["failures"] == 0)
    (row,) = data["deadline_examples"]["rows"]
    assert row["example"] == "single_obstacle" and row["backend"] == "daqp" and row["steps"] > 0
    assert sum(row["deadline_causes"].values()) == row["deadline_misses"]
    assert set(data["goals"]) == {"mpc_step_median_ms", "nlp_over_mpc_step", "control_step_median_ms",
                                  "control_step_p99_ms"}
    for g in data["goals"].values():
        assert positive(g["value"]) and g["met"] == (g["value"] <= g["goal"] if g["sense"] == "<="
                                                     else g["value"] >= g["goal"])
