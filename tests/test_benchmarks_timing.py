"""benchmarks/timing.py runs end to end in its quick mode and writes the documented JSON
(keys and positive numbers only: wall-clock thresholds belong in the benchmark, not a test); its
overshoot bound is checked on made-up steps against the arithmetic of the guide's definition."""
import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "timing.py"


def positive(v):
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


@pytest.fixture(scope="module")
def timing_run(tmp_path_factory):
    """One quick run with every option (all back-ends, a linear model: --lift edmd, one busy
    process, the 2 ms deadline, one example at the deadline), pinned where it can be; both end to
    end tests read it."""
    tmp = tmp_path_factory.mktemp("timing")
    out, examples = tmp / "timing.json", tmp / "examples.json"
    pin = ["--cpu", str(max(os.sched_getaffinity(0)))] if hasattr(os, "sched_getaffinity") else []
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--steps", "10", "--json", str(out),
                           "--lift", "edmd", "--load", "1", "--deadline-ms", "2",
                           "--examples", "single_obstacle", "--example-backends", "daqp",
                           "--examples-json", str(examples),
                           "--scaling-obstacles", "1", "3", "--scaling-horizons", "10",
                           "--scaling-steps", "5", *pin],
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return SimpleNamespace(out=out, examples=examples, stdout=proc.stdout, pin=pin,
                           data=json.loads(out.read_text()), ex=json.loads(examples.read_text()))


@pytest.mark.slow
def test_timing_quick_writes_the_json_and_figure(timing_run):
    data, out, pin = timing_run.data, timing_run.out, timing_run.pin
    assert str(out) in timing_run.stdout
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
    parts = data["qp"]["whole_step_parts"]   # the whole step split on the controller's clock
    assert set(parts) >= {"reference", "before_reference", "mpc", "bookkeeping"}
    assert all(parts[k]["median_ms"] >= 0 for k in ("reference", "before_reference", "mpc", "bookkeeping"))
    assert parts["mpc"]["median_ms"] == pytest.approx(data["qp"]["total"]["median_ms"])
    for key in ("speedup_median", "n_steps", "horizon", "lift_dim", "ipopt_iterations_median",
                "osqp_iterations_median", "qp_iterations_median"):
        assert positive(data[key]), key
    assert data["horizon"] == 10 and data["lift_dim"] == 11
    assert data["settings"]["model"].startswith("edmd")
    assert data["cpu"]["model"] and data["cpu"]["count"] >= 1
    assert len(data["cpu"]["load_average_at_start"]) == 3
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
    assert set(data["goals"]) == {"mpc_step_median_ms", "nlp_over_mpc_step", "control_step_median_ms",
                                  "control_step_p99_ms"}
    for g in data["goals"].values():
        assert positive(g["value"]) and g["met"] == (g["value"] <= g["goal"] if g["sense"] == "<="
                                                     else g["value"] >= g["goal"])


@pytest.mark.slow
def test_timing_with_a_deadline_and_load_reports_overshoot_bound_and_misses(timing_run):
    """--deadline-ms with --load: quiet and loaded whole steps side by side (no deadline), then
    the closed loops with the deadline, quiet and loaded, each with the MPC step's own
    statistics, the steps beyond the deadline and the largest overshoot, the documented bound per
    step, the misses by cause and the runs that reached every target; --examples writes the named
    examples at the deadline to their own JSON."""
    data, ex, pin = timing_run.data, timing_run.ex, timing_run.pin
    assert data["settings"]["deadline_ms"] == 2
    keys = {"osqp", "daqp", "piqp", "nlp"}
    load = data["load"]
    assert load["competing_processes"] == 1 and load["deadline_ms"] is None
    for part in ("quiet", "loaded"):
        assert set(load[part]) == keys
        for d in load[part].values():
            assert d["n_steps"] > 0 and d["runs"] == 2 and d["deadline_misses"] == 0
            assert d["median_ms"] <= d["p99_ms"] <= d["p999_ms"] <= d["max_ms"]
    deadline = data["deadline"]
    assert deadline["deadline_ms"] == 2 and deadline["competing_processes"] == 1
    for part in ("quiet", "loaded"):
        assert set(deadline[part]) == keys
        for d in deadline[part].values():
            assert d["n_steps"] > 0 and d["runs"] == 2
            assert 0 <= d["mpc_over_deadline"] <= d["step_over_deadline"] <= d["n_steps"]
            assert d["mpc_overshoot_max_ms"] >= 0 and d["mpc"]["median_ms"] <= d["median_ms"]
            assert 0 <= d["deadline_misses"] <= d["n_steps"] and d["failures"] <= d["n_steps"]
            assert sum(d["deadline_causes"].values()) == d["deadline_misses"]
            assert set(d["deadline_causes"]) <= {"reference", "setup", "solve", "finish"}
            # every whole step beyond the deadline is a counted miss, on the clock it is judged on
            late = d["late"]
            assert late["steps"] == d["step_over_deadline"] and late["uncounted"] == 0
            assert late["counted"] == late["steps"] <= d["deadline_misses"]
            # the overshoot is at most its two parts; every fallback is counted by its kind
            assert d["step_overshoot_max_ms"] <= d["reference_late_max_ms"] + d["mpc_late_max_ms"] + 1e-9
            assert sum(d["fallbacks"].values()) == d["failures"]
            assert set(d["fallbacks"]) <= {"brake", "shift", "stop", "escape"}
            assert (d["fallback_ms"] is None) == (d["failures"] == 0)
            b = d["bound"]  # the bound per step: counted, its largest overshoot the whole step's
            assert 0 <= b["over_bound"] <= d["step_over_deadline"]
            assert b["overshoot_max_ms"] == pytest.approx(d["step_overshoot_max_ms"], abs=1e-9)
            assert (b["over_bound"] == 0) == (b["excess_max_ms"] <= 1e-6)
            assert b["over_bound"] <= b["solve_late_steps"]  # only a solve ending past D exceeds it
    (row,) = ex["rows"]
    assert row["example"] == "single_obstacle" and row["backend"] == "daqp" and row["steps"] > 0
    assert sum(row["deadline_causes"].values()) == row["deadline_misses"]
    assert 0 <= row["step_over_bound"] <= row["step_over_deadline"] <= row["steps"]
    assert row["step_over_bound"] == row["bound"]["over_bound"]
    assert ex["examples"] == 1 and ex["deadline_ms"] == 2 and ex["settings"]["lift"] == "edmd"
    summary = ex["summary"]["daqp"]
    assert summary["reached_all"] == int(row["reached_all"]) and summary["step_max_ms"] == row["step_max_ms"]
    assert row["step_over_deadline_uncounted"] == 0 and row["late"]["uncounted"] == 0
    assert "deadline_examples" not in data and len(ex["cpu"]["load_average_at_start"]) == 3
    # every section's state at its start and its cost; the examples run last
    sections = data["sections"]
    assert list(sections) == ["closed_loops", "loaded", "deadline_quiet", "deadline_loaded", "accuracy",
                              "scaling", "examples"] and data["complete"] is True
    for entry in sections.values():
        assert entry["pending_after_wait"]["builds"] == 0 and entry["wall_s"] > 0
        assert len(entry["load_average_at_start"]) == 3 and len(entry["load_average_at_end"]) == 3
        if pin:
            assert entry["pinned_cpu"] == int(pin[1]) and entry["pinned_cpu_busy_s"] >= 0
    assert ex["section"] == sections["examples"]


def _timing_module():
    spec = importlib.util.spec_from_file_location("benchmark_timing", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _step(setup, solve, finish, iterations=0):
    return SimpleNamespace(setup_ms=setup, solve_ms=solve, total_ms=setup + solve + finish,
                           iterations=iterations)


def _timings(before, steps):
    """The controller's clock of each step: the MPC step's start, and the whole step."""
    return [{"mpc_start": b, "step": b + s.total_ms} for b, s in zip(before, steps)]


def test_the_overshoot_bound_counts_exactly_the_steps_whose_solve_ends_past_the_deadline():
    """D = 2 ms. Within budget: no overshoot. A reference past D (no solve): its late part, the
    setup and the fallback. A setup across D: its part past D and the fallback. A solve that ends
    past D: beyond the bound by the solve's own part past D (the one step counted). The NLP may
    end its solve up to the time before it, plus one iteration, past D."""
    T = _timing_module()
    ref = [0.5, 2.5, 1.5, 0.5]
    steps = [_step(0.3, 1.0, 0.05), _step(0.1, 0.0, 0.4), _step(0.8, 0.0, 0.4), _step(0.3, 1.5, 0.05, 3)]
    b = T.overshoot_bound(_timings(ref, steps), steps, 2.0)
    # overshoots 0, 1.0, 0.7, 0.35; bounds 0.05, 0.5 + 0.1 + 0.4, 0.3 + 0.4, 0.05
    assert b["over_bound"] == 1 and b["solve_late_steps"] == 1
    assert b["overshoot_max_ms"] == pytest.approx(1.0)
    assert b["bound_max_ms"] == pytest.approx(1.0)
    assert b["excess_max_ms"] == pytest.approx(0.3)  # the last step's solve ends 0.3 ms past D
    assert b["solve_late_max_ms"] == pytest.approx(0.3)
    assert b["terms_max_ms"] == pytest.approx({"reference_late": 0.5, "setup_late": 0.3,
                                               "finish": 0.4, "setup": 0.8})
    nlp = T.overshoot_bound(_timings(ref, steps), steps, 2.0, nlp=True)  # + (0.5 + 0.3) + 1.5 / 3 on the solved ones
    assert nlp["over_bound"] == 0 and nlp["excess_max_ms"] == pytest.approx(0.0)


def test_the_late_steps_are_the_whole_steps_beyond_the_deadline_and_their_counted_causes():
    T = _timing_module()
    late = T.late_steps([1.0, 2.5, 2.0, 3.0, 2.1], [None, "solve", "setup", "finish", None], 2.0)
    assert late == {"steps": 3, "counted": 2, "uncounted": 1, "causes": {"finish": 1, "solve": 1}}


def test_the_deadline_section_alone_needs_a_deadline_and_its_own_json(capsys):
    """``--deadline-only`` never writes the committed timing.json by default: it needs --json
    (and --deadline-ms), and is not combined with the examples."""
    T = _timing_module()
    for argv in (["--deadline-only", "--deadline-ms", "2"], ["--deadline-only", "--json", "x.json"],
                 ["--deadline-only", "--deadline-ms", "2", "--json", "x.json", "--examples"]):
        with pytest.raises(SystemExit):
            T.parse_args(argv)
        assert "--deadline-only" in capsys.readouterr().err
    args = T.parse_args(["--deadline-only", "--deadline-ms", "2", "--json", "x.json"])
    assert args.deadline_only and args.json == "x.json" and args.deadline_ms == 2.0
    assert T.parse_args([]).json.endswith("timing.json")
