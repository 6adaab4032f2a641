"""``kcpmpc run SCENARIO --obstacles lidar``: the controller given only what the lidar perceives,
collisions judged on the true obstacles, the perception fields in the result file."""
import json

import numpy as np
import pytest

from kcpmpc.app.cli import main
from kcpmpc.world import load_scenario, example_path


@pytest.fixture(scope="module")
def lidar_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lidar") / "run.json"
    assert main(["run", "single_obstacle", "--controller", "cbf", "--obstacles", "lidar",
                 "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_a_lidar_run_records_its_perception_and_is_judged_on_the_truth(lidar_run):
    d = lidar_run
    assert d["obstacle_source"] == "lidar" and d["lidar"]["beams"] == 360
    assert len(d["tracks_per_step"]) == d["steps"] + 1 and max(d["tracks_per_step"]) >= 1
    assert d["perception_ms"]["p95"] >= d["perception_ms"]["median"] > 0
    assert d["collision_steps"] == 0
    scenario = load_scenario(example_path("single_obstacle"))
    truth = scenario.obstacles[0].signed_distance(np.array(d["trajectory"])[:, :2], 0.0, scenario.agent_radius)
    assert d["min_clearance"] == pytest.approx(float(truth.min()))


@pytest.mark.parametrize("block, message", [({"beams": 0}, "lidar.beams: must be a positive integer"),
                                            ({"noise_std": "x"}, "lidar.noise_std: must be a number"),
                                            ({"range": 3}, "lidar: unknown key 'range'")])
def test_a_malformed_lidar_block_is_one_line_and_exit_2_before_any_work(tmp_path, capsys, block, message):
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"system": {"name": "unicycle"}, "start": [0, 0, 0], "targets": [[1, 1]],
                                "lidar": block}))
    assert main(["run", str(path), "--obstacles", "lidar", "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "r.json").exists()


@pytest.mark.slow
def test_a_lidar_run_forecasts_the_perceived_tracks(tmp_path):
    # --predictor with --obstacles lidar: the regions follow the perception's track ids
    from test_cli_obstacles import write_tracks

    model, out = tmp_path / "agents.kcp", tmp_path / "run.json"
    assert main(["calibrate-obstacles", "x", "--tracks", str(write_tracks(tmp_path / "w.csv", n_agents=30)),
                 "--predictor", "cv", "--out", str(model)]) == 0
    assert main(["run", "crossing", "--obstacles", "lidar", "--predictor", "cv", "--obstacle-model",
                 str(model), "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["obstacle_source"] == "lidar" and d["collision_steps"] == 0
    cov = d["obstacle_prediction"]["coverage"]
    assert cov["horizons"] > 0 and min(cov["resolved"]) > 0   # the crossing agent was tracked and forecast
