"""``kcpmpc record`` writes closed-loop logs that ``kcpmpc calibrate --data`` and ``kcpmpc train
--data`` read as they are."""
import csv

import pytest

from kcpmpc.app.cli import main
from kcpmpc.models import Trajectories, load_model
from kcpmpc.world import Unicycle


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Three episodes of the model-free CBF-QP on random tasks like single_obstacle, and a small
    model of the unicycle."""
    tmp = tmp_path_factory.mktemp("record")
    logs, model = tmp / "logs.csv", tmp / "m.kcp"
    assert main(["record", "single_obstacle", "--out", str(logs), "--controller", "cbf",
                 "--episodes", "3", "--steps", "40", "--seed", "3", "--jobs", "1"]) == 0
    assert main(["train", "--out", str(model), "--episodes", "20", "--steps", "30"]) == 0
    return logs, model


def test_record_writes_the_data_format(recorded):
    logs, _ = recorded
    with open(logs) as f:
        rows = list(csv.reader(f))
    system = Unicycle()
    assert rows[0] == ["episode", *system.state_names, *system.input_names]
    data = Trajectories.load(logs, system)
    assert data.n_episodes == 3 and {r[0] for r in rows[1:]} == {"0", "1", "2"}
    assert all(len(x) <= 41 for x in data.states)


def test_calibrate_and_train_read_the_recorded_logs(recorded, tmp_path, capsys):
    logs, model = recorded
    capsys.readouterr()
    assert main(["calibrate", str(model), "--data", str(logs), "--out", str(tmp_path / "c.kcp")]) == 0
    n = Trajectories.load(logs, Unicycle()).n_samples
    assert f"calibrated on {n} recorded transitions (3 episodes) of {logs}" in capsys.readouterr().out
    stored = load_model(tmp_path / "c.kcp")[1]["calibration"]
    assert stored["obtained"]["method"] == "recorded_data" and stored["obtained"]["transitions"] == n
    assert main(["train", "--data", str(logs), "--out", str(tmp_path / "t.kcp"), "--dim", "8"]) == 0
    assert load_model(tmp_path / "t.kcp")[1]["data"]["file"] == "logs.csv"


def test_record_refuses_bad_requests_before_any_work(tmp_path, capsys):
    assert main(["record", "single_obstacle", "--out", str(tmp_path / "logs.txt")]) == 2
    assert "written as .csv or .npz" in capsys.readouterr().err
    assert main(["record", "single_obstacle", "--out", str(tmp_path / "l.csv"), "--controller", "cbff"]) == 2
    assert "(did you mean 'cbf'?)" in capsys.readouterr().err
    assert main(["record", "single_obstacle", "--out", str(tmp_path / "l.csv"), "--episodes", "0"]) == 2
    assert "argument --episodes: must be a positive integer, got 0" in capsys.readouterr().err
