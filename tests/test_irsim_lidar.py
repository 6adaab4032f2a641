"""IR-SIM's lidar2d as the robot's only view of the world (``--obstacles lidar`` on a world): the
scan against IR-SIM's exact geometry, a run judged by IR-SIM, a world without a lidar refused."""
import numpy as np
import pytest

irsim = pytest.importorskip("irsim")

from kcpmpc.app.cli import main  # noqa: E402
from kcpmpc.integrations.irsim import IRSimError, IRSimPlant, world_from_dict, world_path  # noqa: E402
from kcpmpc.integrations.irsim_run import run_world  # noqa: E402


def lidar_world(noise: bool = False) -> dict:
    return {
        "world": {"height": 8, "width": 8, "step_time": 0.1, "offset": [0, 0], "collision_mode": "stop"},
        "robot": [{"kinematics": {"name": "diff"}, "shape": {"name": "circle", "radius": 0.2},
                   "state": [1.0, 1.0, 0.0], "goal": [6.5, 6.5, 0.0], "goal_threshold": 0.15,
                   "vel_min": [-1.0, -2.0], "vel_max": [1.0, 2.0],
                   "sensors": [{"type": "lidar2d", "range_min": 0, "range_max": 5, "angle_range": 6.28,
                                "number": 180, "noise": noise, "std": 0.02}]}],
        "obstacle": [{"shape": {"name": "circle", "radius": 0.5}, "state": [3.5, 3.5, 0.0]},
                     {"shape": {"name": "linestring", "vertices": [[5.0, 1.0], [7.5, 3.0]]},
                      "state": [0, 0, 0]}],
    }


def test_the_lidar2d_scan_lies_on_irsims_own_geometry():
    world = world_from_dict(lidar_world(), "lidar_exact")
    assert world.lidar_beams == 180
    plant = IRSimPlant(world)
    plant.reset(seed=0)
    scan = plant.scan()
    points = scan.points()
    assert len(points) > 10 and scan.noise_std == 0.0
    from kcpmpc.world import min_signed_distance
    d = min_signed_distance(plant.exact_obstacles(), points)
    # every return on an obstacle's boundary (IR-SIM casts against its circles as 64-gons: 0.6 mm in)
    assert np.abs(d).max() < 1e-3


def test_a_run_from_the_lidar_alone_is_judged_by_irsim():
    world = world_from_dict(lidar_world(noise=True), "lidar_run")
    res, plant = run_world(world, "cbf", obstacles="lidar", max_steps=60, return_plant=True)
    record = plant.record()
    assert record["obstacle_source"] == "lidar" and record["lidar"] is None
    assert len(record["tracks_per_step"]) == res.steps + 1
    judged = np.array([j[0] for j in plant.plant.judged])  # IR-SIM's clearance to the truth
    assert res.min_clearance == pytest.approx(judged.min())


def test_a_world_without_a_lidar_is_refused_in_one_line_before_any_work(capsys):
    spec = lidar_world()
    del spec["robot"][0]["sensors"]
    world = world_from_dict(spec, "no_lidar")
    with pytest.raises(IRSimError, match="--obstacles lidar needs a lidar2d sensor"):
        run_world(world, "cbf", obstacles="lidar")
    assert main(["run", str(world_path("diff_static")), "--obstacles", "lidar"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--obstacles lidar needs a lidar2d sensor" in err[0]


def test_perceived_runs_pair_the_lidars_tracks_with_the_truth():
    """``record_perceived_runs`` on a small crowd: every step's perceived obstacles beside
    IR-SIM's true walkers and the robot; the perceived tracks sit within a walker's radius of a
    true centre, and the regions calibrated on them are finite and non-negative, and grow along
    the horizon."""
    from kcpmpc.integrations.irsim_tracks import crowd_world_spec, record_perceived_runs
    from kcpmpc.prediction import ObstacleRegions

    robot = {**lidar_world(noise=True)["robot"][0]}
    robot.pop("state"), robot.pop("goal")
    w = world_from_dict(crowd_world_spec(3, robot, n_agents=4), "crowd-lidar")
    runs = record_perceived_runs(w, n_worlds=2, seed=7, steps=60, jitter=0.0)
    assert len(runs) == 2 and all(len(r.perceived) == 60 and r.centres.shape == (60, 4, 2) for r in runs)
    tracks = [t for r in runs for t in r.tracks]
    assert len(tracks) >= 4
    run = runs[0]
    for start, points, _ in run.tracks:
        d = np.hypot(*(run.centres[start:start + len(points)] - points[:, None]).transpose(2, 0, 1)).min(axis=1)
        assert np.median(d) < run.radii.max() + 0.1
    regions = ObstacleRegions("cv", horizon=5).fit_perceived(runs, w.dt)
    R = regions.radii(0.9)
    assert len(regions.scores_) > 0 and np.all(np.isfinite(R)) and np.all(R >= 0) and R[-1] > R[0]
