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
    # fast tier (15, 14.5, 10.4, 9.5, 9.3, 8.4, 8.3, 8.3, 7.3, 6.9, 6.8)
    "test_mpc.py", "test_irsim_maps.py", "test_atomic.py", "test_irsim_lidar.py", "test_plant.py",
    "test_simulation.py", "test_robot_control.py", "test_cli_imports.py", "test_plotting.py",
    "test_conformal.py", "test_fuzz.py",
)


def pytest_collection_modifyitems(config, items):
    """Run the files of ``LONGEST_FIRST`` first, in its order (a stable sort: the tests within a
    file, and the other files, keep their order)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
