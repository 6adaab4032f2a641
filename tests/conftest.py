import os

import matplotlib
import pytest

matplotlib.use("Agg")


@pytest.fixture(scope="session", autouse=True)
def model_cache(tmp_path_factory, request):
    """Models trained by the tests are cached once per test run, never outside it: with
    pytest-xdist the workers share one cache (in the run's common temporary directory), and its
    entries' locks (``cached_model``) have each model trained by one worker only."""
    if getattr(request.config, "workerinput", None) is None:  # not an xdist worker
        path = tmp_path_factory.mktemp("kcpmpc-cache")
    else:
        path = tmp_path_factory.getbasetemp().parent / "kcpmpc-cache"
        path.mkdir(exist_ok=True)
    old = {k: os.environ.get(k) for k in ("KCPMPC_CACHE", "KCPMPC_COMPILE")}
    os.environ["KCPMPC_CACHE"] = str(path)
    # MPCSettings(compile=None) on CasADi's virtual machine: every distinct problem would be
    # compiled for seconds otherwise; the tests that compile say compile=True
    os.environ["KCPMPC_COMPILE"] = "0"
    yield path
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def unicycle():
    from kcpmpc.world.systems import Unicycle
    return Unicycle()


@pytest.fixture(scope="session")
def unicycle_bilinear(unicycle):
    """A bilinear model (p = 11) of the unicycle from 60 random episodes of 40 steps."""
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model
    return make_model("bilinear", unicycle, 11).fit_trajectories(collect_random(unicycle, 60, 40))


@pytest.fixture(scope="session")
def single_obstacle_model():
    """``default_model`` of the single-obstacle example: (model, calibration). The tests use the
    model and the calibration only for a margin, so it is calibrated on 6 episodes in this
    process rather than 30 on every core; cached for the run (one worker trains it)."""
    from kcpmpc.pipeline.calibration import default_model
    from kcpmpc.world.scenario import example_path, load_scenario
    return default_model(load_scenario(example_path("single_obstacle")), progress=False,
                         n_calibration=6, jobs=1)


#: the test files of the most CPU per tier (measured: CPU seconds per test, the slow tier's files
#: first), largest first. pytest-xdist's ``--dist loadfile`` (setup.cfg, with
#: ``--no-loadscope-reorder``) hands the files to the workers one at a time in collection order,
#: so these start first and no long file starts last, alone on one worker, to make the tier's
#: wall time. A scheduling hint only: a file missing here runs after them, in its usual order.
LONGEST_FIRST = (
    # slow tier (CPU s per file, loaded run: 285, 149, 119, 99, 50, 45, 39, 35, 23, 21, 21, 21, 19, 17,
    # 14, 14, 12, 10, 10)
    "test_benchmarks.py", "test_benchmarks_worlds.py", "test_notebooks.py", "test_examples.py",
    "test_cluster.py", "test_irsim.py", "test_bullet.py", "test_cache_key.py", "test_fallback.py",
    "test_cli.py", "test_benchmarks_timing.py", "test_calibration_robust.py", "test_plugin.py",
    "test_parallel.py", "test_closedloop.py", "test_scenario.py", "test_typing.py", "test_modelfile.py",
    "test_scale.py",
    # fast tier (its tests' CPU s per file, a -n 2 run at load 14-17: 22, 9, 9, 8.5, 6.8, 5.6, 5.1,
    # 5.0, 4.7, 4.5, 4.3, 4.2, 3.8, 3.7, 3.1, 2.7, 2.4, 2.4, 2.3)
    "test_mpc.py", "test_simulation.py", "test_atomic.py", "test_robot_control.py", "test_plant.py",
    "test_cli_imports.py", "test_irsim_maps.py", "test_qp_backends.py", "test_occupancy.py",
    "test_plotting.py", "test_conformal.py", "test_fuzz.py", "test_robot_units.py", "test_hostile.py",
    "test_faults.py", "test_dictionary.py", "test_irsim_lidar.py", "test_prediction.py",
    "test_obstacle_kinds.py",
)


def pytest_collection_modifyitems(config, items):
    """Run the files of ``LONGEST_FIRST`` first, in its order (a stable sort: the tests within a
    file, and the other files, keep their order)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
