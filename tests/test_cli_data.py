"""The command line on recorded data and on model files that know their robot: train --data,
evaluate --data, calibrate --data, run --model matching the scenario and reusing a stored
calibration, refusals in one line with exit status 2."""
import hashlib
import json

import numpy as np
import pytest

from kcpmpc.app.cli import main
from kcpmpc.models.data import collect_closed_loop, collect_random
from kcpmpc.models.lifting import load_model, save_model
from kcpmpc.world.systems import Unicycle

SYSTEM = Unicycle(dt=0.1)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Recorded data as CSV (random excitation, with noise) and closed-loop logs, and a model
    trained from the CSV on the command line."""
    d = tmp_path_factory.mktemp("cli-data")
    collect_random(SYSTEM, 24, 30, seed=7, process_std=[0.002, 0.002, 0.0]).save(d / "train.csv", SYSTEM)
    rng = np.random.default_rng(3)
    starts = [np.r_[rng.uniform(-1, 1, 2), rng.uniform(-3, 3)] for _ in range(6)]
    logs = collect_closed_loop(SYSTEM, lambda x, k: np.array([0.5, -0.8 * x[2]]), starts, 25, seed=4,
                               process_std=[0.002, 0.002, 0.0])
    logs.save(d / "logs.npz", SYSTEM)
    assert main(["train", "--data", str(d / "train.csv"), "--system", "unicycle", "--lift", "bilinear",
                 "--out", str(d / "m.kcp")]) == 0
    return d


def one_line_error(capsys, args, message):
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_train_from_data_records_the_system_and_the_data(files, capsys):
    model, extra = load_model(files / "m.kcp")
    assert extra["system"] == SYSTEM.describe()
    data = extra["data"]
    assert data["method"] == "recorded_data" and data["file"] == "train.csv"
    assert data["sha256"] == hashlib.sha256((files / "train.csv").read_bytes()).hexdigest()
    assert data["episodes"] == 24 and data["validation_episodes"] == 5  # split by episode
    assert extra["n_train"] == 19 * 30


def test_evaluate_on_recorded_data_reports_the_same_keys(files, capsys):
    fresh, recorded = files / "fresh.json", files / "recorded.json"
    assert main(["evaluate", str(files / "m.kcp"), "--json", str(fresh)]) == 0
    assert main(["evaluate", str(files / "m.kcp"), "--data", str(files / "logs.npz"),
                 "--json", str(recorded)]) == 0
    a, b = json.loads(fresh.read_text()), json.loads(recorded.read_text())
    assert set(a) == set(b) >= {"one_step_position_error", "horizon_position_error", "lift", "dim", "n_train"}
    # the logs carry process noise of 2 mm per axis: the one-step error is at least that noise
    # (median of the norm of a 2-d Gaussian: 0.002 * sqrt(2 ln 2) = 2.35 mm)
    assert 2e-3 < b["one_step_position_error"]["median"] < 4e-3


def test_calibrate_from_logs_stores_scores_and_how_they_were_obtained(files, tmp_path, capsys):
    out = tmp_path / "calibrated.kcp"
    assert main(["calibrate", str(files / "m.kcp"), "--data", str(files / "logs.npz"),
                 "--out", str(out)]) == 0
    assert "margins Delta at confidence" in capsys.readouterr().out
    _, extra = load_model(out)
    cal = extra["calibration"]
    assert cal["obtained"]["method"] == "recorded_data" and cal["obtained"]["file"] == "logs.npz"
    assert cal["obtained"]["transitions"] == 6 * 25 == len(cal["scores"])
    assert cal["horizon"] is not None
    # the scores are the model's one-step position errors along the logs: an independent recompute
    model, _ = load_model(files / "m.kcp")
    from kcpmpc.models.data import Trajectories
    logs = Trajectories.load(files / "logs.npz", SYSTEM)
    X, U, Xn = logs.pairs()
    errors = np.linalg.norm(model.predict(X, U)[:, :2] - Xn[:, :2], axis=1)
    assert np.allclose(np.sort(cal["scores"]), np.sort(errors))


@pytest.mark.slow
def test_run_reuses_a_stored_calibration_that_matches_and_stores_a_new_one(files, tmp_path, capsys):
    model_file = tmp_path / "m.kcp"
    model_file.write_bytes((files / "m.kcp").read_bytes())
    run = ["run", "single_obstacle", "--model", str(model_file), "--calibration-runs", "2",
           "--confidence", "0.9", "--out", str(tmp_path / "r.json"), "-v"]  # -v: what it does
    assert main(run) == 0
    first = capsys.readouterr().err
    assert "calibrating the model in closed loop" in first and "stored the calibration" in first
    stored = load_model(model_file)[1]["calibration"]
    assert stored["obtained"]["method"] == "closed_loop"
    assert stored["obtained"]["task"]["n_scenarios"] == 2
    assert main(run) == 0
    second = capsys.readouterr().err
    assert "calibrating" not in second and "using the calibration stored" in second
    assert load_model(model_file)[1]["calibration"] == stored
    r = json.loads((tmp_path / "r.json").read_text())
    deployed = {d["confidence"]: d["delta"] for d in stored["deployed"]}
    assert r["delta"] == pytest.approx(deployed[0.9])  # the stored calibration at the deployed margin
    # another task (three calibration runs): calibrated again
    assert main(run[:5] + ["3"] + run[6:]) == 0
    assert "calibrating the model in closed loop" in capsys.readouterr().err


def test_run_reuses_a_calibration_from_recorded_data(files, tmp_path, capsys):
    model_file = tmp_path / "m.kcp"
    assert main(["calibrate", str(files / "m.kcp"), "--data", str(files / "logs.npz"),
                 "--out", str(model_file)]) == 0
    capsys.readouterr()
    assert main(["run", "single_obstacle", "--model", str(model_file), "--confidence", "0.5", "-v"]) == 0
    err = capsys.readouterr().err
    assert "calibrating" not in err and "recorded data logs.npz" in err   # said with -v


@pytest.fixture()
def odd_models(files, tmp_path):
    """Model files that do not fit single_obstacle (a unicycle at dt 0.1)."""
    model, extra = load_model(files / "m.kcp")
    out = {}
    save_model(model, tmp_path / "bare.kcp", extra={})
    out["bare"] = tmp_path / "bare.kcp"
    for key, value in (("dt", 0.2), ("state_names", ["x", "y", "heading"]), ("name", "rover")):
        path = tmp_path / f"{key}.kcp"
        save_model(model, path, extra={**extra, "system": {**extra["system"], key: value}})
        out[key] = path
    return out


@pytest.mark.parametrize("kind, message", [
    ("bare", "the model file records no system, so it cannot be checked against the scenario's unicycle"),
    ("dt", "dt 0.2, not 0.1"),
    ("state_names", "state_names ['x', 'y', 'heading'], not ['x', 'y', 'theta']"),
    ("name", "it is a model of 'rover', which does not match the scenario's unicycle"),
])
def test_run_refuses_a_model_of_another_robot(odd_models, capsys, kind, message):
    one_line_error(capsys, ["run", "single_obstacle", "--model", str(odd_models[kind])], message)


def test_run_refuses_a_model_of_another_system(files, capsys):
    one_line_error(capsys, ["run", "bicycle", "--model", str(files / "m.kcp")],
                   "it is a model of 'unicycle', which does not match the scenario's bicycle")


def test_evaluate_and_calibrate_refuse_a_model_that_records_no_system(odd_models, files, capsys):
    bare = str(odd_models["bare"])
    one_line_error(capsys, ["evaluate", bare], "the model file records no system; pass --system NAME")
    one_line_error(capsys, ["calibrate", bare, "--data", str(files / "logs.npz")], "records no system")
    # told which robot it is, it is evaluated
    assert main(["evaluate", bare, "--system", "unicycle", "--data", str(files / "logs.npz")]) == 0
    one_line_error(capsys, ["evaluate", str(files / "m.kcp"), "--system", "bicycle"],
                   "it is a model of 'unicycle', not of --system bicycle")


@pytest.mark.parametrize("args, message", [
    (["train", "--data", "{d}/missing.csv", "--out", "{d}/x.kcp"], "missing.csv: no such file"),
    (["train", "--data", "{d}/train.csv", "--system", "bicycle", "--out", "{d}/x.kcp"],
     "train.csv: line 1: missing column 'speed'"),
    (["train", "--data", "{d}/one.csv", "--out", "{d}/x.kcp"], "needs at least two episodes"),
    (["train", "--param", "wheelbase", "--out", "{d}/x.kcp"], "--param: expected KEY=VALUE"),
    (["train", "--system", "bicycle", "--param", "wheelbase=-1", "--out", "{d}/x.kcp"], "wheelbase"),
    (["evaluate", "{d}/m.kcp", "--data", "{d}/train.json"], "recorded data are .csv or .npz files"),
    (["calibrate", "{d}/m.kcp"], "--data"),
])
def test_bad_data_arguments_one_line_exit_2(files, capsys, args, message):
    (files / "one.csv").write_text("episode,x,y,theta,v,omega\n0,0,0,0,1,0\n0,0.1,0,0,,\n")
    (files / "train.json").write_text("{}")   # a file, of a kind that is not recorded data
    one_line_error(capsys, [a.format(d=files) for a in args], message)
