import json
import subprocess
import sys

import pytest

from kcpmpc.app.cli import main

RUN = [sys.executable, "-m", "kcpmpc.app.cli"]


def test_train_and_evaluate(tmp_path, capsys):
    model = tmp_path / "m.kcp"
    assert main(["train", "--system", "unicycle", "--lift", "bilinear", "--dim", "11",
                 "--seed", "0", "--episodes", "30", "--out", str(model)]) == 0
    assert "p = 11" in capsys.readouterr().out
    out = tmp_path / "e.json"
    assert main(["evaluate", str(model), "--json", str(out), "--seed", "1"]) == 0
    ev = json.loads(out.read_text())
    assert set(ev) >= {"one_step_position_error", "horizon_position_error", "lift", "dim", "n_train"}
    assert ev["lift"] == "bilinear" and ev["dim"] == 11 and ev["n_train"] == 30 * 50
    assert ev["one_step_position_error"]["median"] < 1e-6
    assert 0 < ev["horizon_position_error"]["median"] <= ev["horizon_position_error"]["q98"]


@pytest.mark.slow
def test_run_writes_result_and_figure(tmp_path):
    result, fig = tmp_path / "r.json", tmp_path / "r.png"
    assert main(["run", "single_obstacle", "--confidence", "0.9", "--out", str(result),
                 "--plot", str(fig)]) == 0
    r = json.loads(result.read_text())
    assert r["reached_all"] and r["collision_steps"] == 0 and r["confidence"] == 0.9
    assert fig.stat().st_size > 1000


@pytest.mark.slow
def test_run_with_another_qp_solver(tmp_path):
    result = tmp_path / "r.json"
    assert main(["run", "single_obstacle", "--qp-solver", "piqp", "--out", str(result)]) == 0
    r = json.loads(result.read_text())
    assert r["reached_all"] and r["collision_steps"] == 0 and r["solver_failures"] == 0


@pytest.mark.slow
def test_sweep_writes_table_and_figures(tmp_path):
    assert main(["sweep", "symmetric", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    rows = summary["runs"]
    assert [(r["controller"], r["confidence"]) for r in rows] == [
        ("rg", 0.98), ("rg", 0.5), ("rg", 0.1), ("rg", 0.0), ("soft", 0.98)]
    for name in ("trajectory", "clearance", "rg_vs_soft"):
        assert (tmp_path / f"{name}.png").stat().st_size > 1000


#: bad arguments and the words their one line must hold
BAD_ARGUMENTS = [
    (["run", "missing.json"], "missing.json"),
    (["run", "singel_obstacle"], "the examples are: "),
    (["run", "single_obstacle", "--jobs", "0"], "--jobs"),
    (["run", "single_obstacle", "--confidence", "2"], "confidence"),
    (["run", "single_obstacle", "--guarantee", "pac", "--pac-delta", "1"], "--pac-delta"),
    (["run", "single_obstacle", "--controller", "pid"], "--controller"),
    (["run", "single_obstacle", "--qp-solver", "cplex"], "known: osqp, daqp, piqp"),
    (["train", "--lift", "deep", "--out", "x.kcp"], "--lift"),
    (["train", "--dim", "2", "--out", "x.kcp"], "smaller than the state"),
    (["train", "--system", "segway", "--out", "x.kcp"], "--system"),
    (["evaluate", "nothing.kcp"], "no such file"),
    (["frobnicate"], "frobnicate"),
]

#: in one fresh process (the way a user meets them; the scientific stack imported at most once for
#: all), each case's exit status and what it wrote to stderr
CHILD = """
import contextlib, io, json, sys
from kcpmpc.app.cli import main
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = main(argv)
    out.append([status, err.getvalue()])
print(json.dumps(out))
"""


def test_bad_arguments_one_line_exit_2(tmp_path):
    argv = [args for args, _ in BAD_ARGUMENTS]
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(argv)], capture_output=True, text=True,
                          timeout=300, check=True, cwd=tmp_path)
    for (args, message), (status, err) in zip(BAD_ARGUMENTS, json.loads(proc.stdout.strip().splitlines()[-1])):
        lines = err.strip().splitlines()
        assert status == 2, (args, err)
        assert len(lines) == 1 and message in lines[0] and lines[0].startswith("kcpmpc: error: "), (args, err)
    assert "Traceback" not in proc.stderr


def test_unknown_example_lists_the_examples():
    from kcpmpc.world.scenario import list_examples

    proc = subprocess.run(RUN + ["run", "nope"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and ", ".join(list_examples()) in proc.stderr


def test_every_option_has_help_text():
    from kcpmpc.app.cli import build_parser

    def walk(parser):
        for action in parser._actions:
            if hasattr(action, "choices") and isinstance(action.choices, dict):  # subcommands
                for name, sub in action.choices.items():
                    yield from ((f"{name} {a}", h) for a, h in walk(sub))
            elif action.dest != "help":
                yield "/".join(action.option_strings) or action.dest, action.help

    missing = [name for name, help_text in walk(build_parser()) if not help_text]
    assert missing == []


def test_bad_scenario_file_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"system": {"name": "unicycle", "dt": true}, "start": [0, 0, 0], "targets": [[1, 1]]}')
    proc = subprocess.run(RUN + ["run", str(bad)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "system.dt" in proc.stderr and "Traceback" not in proc.stderr


def test_mlp_model_file_loads_in_a_fresh_process(tmp_path):
    """The MLP lift registers itself on load: `evaluate` works without importing it first."""
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model, save_model
    from kcpmpc.world.systems import Unicycle

    system = Unicycle()
    model = make_model("mlp", system, 11, epochs=2, hidden=(8, 8), progress=False)
    model.fit_trajectories(collect_random(system, 12, 30))
    path = tmp_path / "mlp.kcp"
    save_model(model, path, extra={"system": system.describe(), "n_train": 360})
    out = tmp_path / "e.json"
    proc = subprocess.run(RUN + ["evaluate", str(path), "--json", str(out)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())["lift"] == "mlp"


@pytest.mark.parametrize("task", ["single_obstacle", "diff_small"])
def test_a_bad_terminal_condition_is_refused_before_any_training(task, monkeypatch, capsys):
    """``kcpmpc run`` with the terminal condition on (the default) and a one-step horizon, on a
    scenario and on an IR-SIM world: exit 2 and one line naming the terminal condition, before
    any model is trained or calibrated (the CLI's model builders fail the test if called)."""
    if task == "diff_small":
        pytest.importorskip("irsim")
    import kcpmpc.app.cli_run as cli_run
    import kcpmpc.integrations as integrations

    def trained(*args, **kwargs):
        raise AssertionError("a model was built before the settings were checked")
    for module, name in ((cli_run, "calibrated_model"), (cli_run, "uncalibrated_model"),
                         (integrations, "world_model")):
        monkeypatch.setattr(module, name, trained)
    assert main(["run", task, "--mpc", "horizon=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("kcpmpc: error: terminal: a horizon of 1 step")
    assert main(["run", task, "--confidence", "0", "--mpc", "horizon=1"]) == 2
