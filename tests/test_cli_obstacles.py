"""The command line's obstacle prediction: ``calibrate-obstacles`` on a tracks CSV, the run's
options and their one-line errors, and the result file's ``obstacle_prediction``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from kcpmpc.app.cli import main
from kcpmpc.prediction import load_regions, read_tracks_csv


def write_tracks(path, n_agents=12, T=60, dt=0.1, seed=0):
    rng = np.random.default_rng(seed)
    lines = ["agent,t,x,y"]
    for a in range(n_agents):
        p, th, w = rng.uniform(-3, 3, 2), rng.uniform(-3, 3), rng.normal(0, 0.1)
        for k in range(T):
            lines.append(f"walker{a},{k * dt:.3f},{p[0]:.6f},{p[1]:.6f}")
            if rng.random() < 0.1:
                w = rng.normal(0, 0.15)
            th += w
            p = p + 0.08 * np.array([np.cos(th), np.sin(th)])
    path.write_text("\n".join(lines) + "\n")
    return path


def one_line_error(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_calibrate_obstacles_from_a_tracks_csv(tmp_path, capsys):
    csv = write_tracks(tmp_path / "walkers.csv")
    out = tmp_path / "agents.kcp"
    assert main(["calibrate-obstacles", "anything", "--tracks", str(csv), "--predictor", "learned",
                 "--horizon", "6", "--out", str(out)]) == 0
    assert "fitted learned on 12 tracks" in capsys.readouterr().out
    regions, extra = load_regions(out)
    assert regions.predictor == "learned" and int(regions.horizon) == 6
    assert extra["tracks"] == 12 and extra["source"] == str(csv)
    R = regions.radii(0.9)
    assert R.shape == (6,) and np.all(np.diff(R) > 0)   # the regions grow along the horizon
    tracks, dt = read_tracks_csv(csv)
    assert dt == pytest.approx(0.1) and len(tracks) == 12 and tracks[0].shape == (60, 2)


@pytest.mark.parametrize("text, message", [
    ("", "empty file"),
    ("agent,t,x\n", "the header must be the columns agent, t, x, y"),
    ("agent,t,x,y\na,0,1\n", "row 2: expected 4 fields"),
    ("agent,t,x,y\na,0,1,zz\n", "row 2: t, x and y must be numbers"),
    ("agent,t,x,y\na,0,1,nan\n", "row 2: t, x and y must be finite"),
    ("agent,t,x,y\na,0,1,1\n", "agent 'a': needs at least 2 rows"),
    ("agent,t,x,y\na,0,1,1\na,0,2,2\n", "agent 'a': two rows at the time 0.0"),
    ("agent,t,x,y\na,0,1,1\na,0.1,2,2\nb,0,1,1\nb,0.2,1,1\n", "differs from the period 0.1 s"),
    ("agent,t,x,y\n", "no rows after the header"),
])
def test_bad_tracks_files_are_one_line_exit_2(tmp_path, capsys, text, message):
    csv = tmp_path / "bad.csv"
    csv.write_text(text)
    one_line_error(capsys, ["calibrate-obstacles", "x", "--tracks", str(csv), "--out",
                            str(tmp_path / "o.kcp")], message)
    assert not (tmp_path / "o.kcp").exists()


@pytest.mark.parametrize("extra, message", [
    (["--controller", "cbf", "--predictor", "cv"], "--controller cbf is not one"),
    (["--obstacle-aci", "0.01"], "--obstacle-aci and --obstacle-model need --predictor"),
    (["--predictor", "cv", "--obstacle-aci", "-1"], "--obstacle-aci: the step size must be"),
    (["--predictor", "cv"], "obstacle regions need tracks"),
    (["--predictor", "kalman"], "--predictor"),
    (["--predictor", "cv", "--obstacle-model", "nothing.kcp"], "no such file"),
])
def test_run_obstacle_options_are_checked_first(capsys, extra, message):
    one_line_error(capsys, ["run", "crossing", *extra], message)


def test_run_refuses_a_model_of_another_predictor_or_horizon(tmp_path, capsys):
    csv = write_tracks(tmp_path / "walkers.csv")
    out = tmp_path / "agents.kcp"
    assert main(["calibrate-obstacles", "x", "--tracks", str(csv), "--predictor", "ctrv",
                 "--horizon", "10", "--out", str(out)]) == 0
    one_line_error(capsys, ["run", "crossing", "--predictor", "cv", "--obstacle-model", str(out)],
                   "holds the predictor 'ctrv', not --predictor cv")
    short = tmp_path / "short.kcp"
    assert main(["calibrate-obstacles", "x", "--tracks", str(csv), "--predictor", "cv",
                 "--horizon", "5", "--out", str(short)]) == 0
    one_line_error(capsys, ["run", "crossing", "--predictor", "cv", "--obstacle-model", str(short)],
                   "horizon 5, the MPC's is 10")


@pytest.mark.slow
def test_run_reports_the_predictor_radii_and_coverage(tmp_path, capsys):
    csv = write_tracks(tmp_path / "walkers.csv", n_agents=30)
    model = tmp_path / "agents.kcp"
    assert main(["calibrate-obstacles", "x", "--tracks", str(csv), "--predictor", "ctrv",
                 "--out", str(model)]) == 0
    result = tmp_path / "r.json"
    assert main(["run", "crossing", "--predictor", "ctrv", "--obstacle-model", str(model),
                 "--obstacle-confidence", "0.9", "--obstacle-aci", "0.01", "--out", str(result)]) == 0
    r = json.loads(result.read_text())
    op = r["obstacle_prediction"]
    assert op["predictor"] == "ctrv" and op["confidence"] == 0.9 and len(op["radii"]) == 10
    assert r["collision_steps"] == 0
    cov = op["coverage"]
    assert cov["resolved"][0] > 0 and all(0.0 <= c <= 1.0 for c in cov["per_step"])


def test_calibrate_obstacles_from_the_perception_is_checked_first(tmp_path, capsys):
    pytest.importorskip("irsim")
    csv = write_tracks(tmp_path / "walkers.csv")
    one_line_error(capsys, ["calibrate-obstacles", "x", "--tracks", str(csv), "--obstacles", "lidar",
                            "--out", str(tmp_path / "o.kcp")], "--obstacles lidar records an IR-SIM world")
    one_line_error(capsys, ["calibrate-obstacles", "diff_moving", "--obstacles", "lidar",
                            "--out", str(tmp_path / "o.kcp")], "--obstacles lidar needs a lidar2d sensor")
    assert not (tmp_path / "o.kcp").exists()


def test_a_tracks_file_is_read_under_the_files_discipline(tmp_path, capsys, monkeypatch):
    """The tracks CSV goes through kcpmpc.core.files: a file over the limit is refused from its
    size before it is read, a directory is not a regular file."""
    from kcpmpc.prediction import tracks as tracks_module

    csv = write_tracks(tmp_path / "walkers.csv")
    monkeypatch.setattr(tracks_module, "MAX_TRACK_BYTES", 100)
    with pytest.raises(ValueError, match=r"walkers.csv: \d+ bytes, more than the limit of 100$"):
        read_tracks_csv(csv)
    one_line_error(capsys, ["calibrate-obstacles", "x", "--tracks", str(tmp_path), "--out",
                            str(tmp_path / "o.kcp")], "not a regular file")
