"""What ``kcpmpc run`` says: quiet by default (stderr is the run's summary line: no progress bar
without a terminal, no library chatter), -v / -q, the outcome said plainly, and
``--fail-on-collision``'s exit status."""
import json
import logging

import numpy as np
import pytest

from kcpmpc.app.cli import main, messages
from kcpmpc.app.cli_common import COLLISION_STATUS
from kcpmpc.app.cli_run import outcome
from kcpmpc.control import register_controller, unregister_controller
from kcpmpc.core import ControlStep, Observation
from kcpmpc.world import example_path


class Towards:
    """Full speed toward the target, turning onto it, blind to obstacles (a unicycle)."""

    def __init__(self, scenario=None, model=None, **options):
        pass

    def reset(self) -> None:
        pass

    def step(self, observation: Observation) -> ControlStep:
        x, d = observation.x, observation.target - observation.x[:2]
        turn = np.arctan2(d[1], d[0]) - x[2]
        turn = np.arctan2(np.sin(turn), np.cos(turn))
        return ControlStep(u=np.array([np.clip(np.linalg.norm(d) * 2, 0, 1) * np.cos(turn), 4 * turn]))


class Still(Towards):
    def step(self, observation: Observation) -> ControlStep:
        return ControlStep(u=np.zeros(2))


@pytest.fixture
def blind():
    register_controller("blind", Towards, needs_model=False)
    register_controller("still", Still, needs_model=False)
    yield
    unregister_controller("blind")
    unregister_controller("still")


@pytest.fixture
def free_task(tmp_path):
    """single_obstacle without its obstacle."""
    d = json.loads(example_path("single_obstacle").read_text())
    d["obstacles"] = []
    path = tmp_path / "free.json"
    path.write_text(json.dumps(d))
    return str(path)


def test_default_stderr_is_the_summary_line(blind, free_task, tmp_path, capsys):
    assert main(["run", free_task, "--controller", "blind", "--out", str(tmp_path / "r.json")]) == 0
    captured = capsys.readouterr()
    result = json.loads((tmp_path / "r.json").read_text())
    assert captured.err == (f"kcpmpc: single-obstacle blind: reached; 1/1 targets, 0 collision steps, "
                            f"no obstacle, {result['time_s']:.1f} s\n")
    assert "blind" in captured.out  # the results table stays on stdout


def test_a_collision_is_said_and_fails_the_command_on_request(blind, capsys):
    run = ["run", "single_obstacle", "--controller", "blind"]
    assert main(run) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ": collided; 1/1 targets, " in err
    collisions = int(err.split(" collision steps")[0].rsplit(" ", 1)[1])
    assert collisions > 0
    assert main(run + ["--fail-on-collision"]) == COLLISION_STATUS == 1
    assert main(run[:2] + ["--controller", "still", "--fail-on-collision"]) == 0  # no collision
    assert ": stalled; 0/1 targets, 0 collision steps" in capsys.readouterr().err


def test_quiet_and_verbose(blind, free_task, capsys):
    assert main(["-q", "run", free_task, "--controller", "blind"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["run", free_task, "--controller", "blind", "-qq"]) == 0  # after the command too
    assert capsys.readouterr().err == ""
    with messages(verbose=2):
        logging.getLogger("kcpmpc.planning.reference").debug("a\ndetail")
        logging.getLogger("kcpmpc.app.cli").info("doing")
    assert capsys.readouterr().err == "kcpmpc: debug: a detail\nkcpmpc: info: doing\n"
    with messages():   # default: warnings only, one line each
        logging.getLogger("kcpmpc.control.mpc").info("chatter")
        logging.getLogger("kcpmpc.control.mpc").warning("a warning")
    assert capsys.readouterr().err == "kcpmpc: warning: a warning\n"
    assert logging.getLogger("kcpmpc").handlers == []   # restored


@pytest.mark.parametrize("fields, expected", [
    ({"collision_steps": 2, "reached_all": True, "termination": "reached"}, "collided"),
    ({"collision_steps": 0, "reached_all": True, "termination": "reached"}, "reached"),
    ({"collision_steps": 0, "reached_all": False, "termination": "stalled"}, "stalled"),
    ({"collision_steps": 0, "reached_all": False, "termination": "max_steps"}, "stalled (step limit)"),
    ({"collision_steps": 0, "reached_all": False, "termination": "stopped"},
     "stalled (stopped: infinite margin)"),
])
def test_outcome(fields, expected):
    class Result:
        pass
    res = Result()
    res.__dict__.update(fields)
    assert outcome(res) == expected


@pytest.mark.parametrize("argv, message", [
    (["--confidence", "1.0000000001"], "argument --confidence: must be >= 0 and < 1, got 1.0000000001"),
    (["--confidence", "0.98x"], 'argument --confidence: must be a number, got 0.98x'),
    (["--calibration-runs", "2.5"], "argument --calibration-runs: must be a positive integer, got 2.5"),
    (["--guarantee", "pac", "--pac-delta", "1"], "argument --pac-delta: must be > 0 and < 1, got 1"),
])
def test_number_options_quote_the_value_as_typed(argv, message, capsys):
    assert main(["run", "single_obstacle", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"kcpmpc: error: {message}; see 'kcpmpc run --help'") and err.count("\n") == 1
