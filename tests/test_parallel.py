"""kcpmpc.core.parallel: one joblib path for every value of jobs, failures as one line, script
functions shipped by value; and the calibration giving the same result at any ``jobs``."""
from __future__ import annotations

import importlib.util
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import joblib
import numpy as np
import pytest

from kcpmpc.core.parallel import TaskError, add_parallel_arguments, check_jobs, dask_cluster, parallel_map


def _square(x):
    return x * x


def _fail_on(x, bad):
    if x == bad:
        raise ValueError(f"bad value {x}\nsecond line")
    return x


def _pid(_):
    return os.getpid()


def _slow_or_fail(i, folder):
    if i == 0:
        raise RuntimeError("no")
    time.sleep(30)
    (Path(folder) / f"done{i}").write_text("")


def _sleep(seconds):
    time.sleep(seconds)
    return seconds


@pytest.mark.parametrize("jobs", [None, 1, 2])
def test_results_in_order_for_every_jobs(jobs):
    assert parallel_map(_square, [(i,) for i in range(7)], jobs, progress=False) == \
        [i * i for i in range(7)]


def test_empty_task_list():
    assert parallel_map(_square, [], 2, progress=False) == []


def test_an_outer_backend_applies_even_with_one_job():
    """jobs=1 goes through joblib too: an enclosing parallel_config decides where tasks run."""
    with joblib.parallel_config(backend="loky", n_jobs=2):
        pids = parallel_map(_pid, [(i,) for i in range(4)], None, progress=False)
    assert os.getpid() not in pids
    assert set(parallel_map(_pid, [(i,) for i in range(3)], 1, progress=False)) == {os.getpid()}


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_failing_task_is_one_line_naming_it(jobs):
    with pytest.raises(TaskError) as err:
        parallel_map(_fail_on, [(i, 3) for i in range(6)], jobs, desc="demo runs", progress=False)
    message = str(err.value)
    assert message == "demo runs: task 4/6 (_fail_on) failed: ValueError: bad value 3"


def test_a_failure_stops_the_map_at_once(tmp_path):
    """The other tasks are cancelled, not awaited: no slow task has finished when the error
    arrives (each would leave a file behind after 30 s)."""
    tasks = [(i, str(tmp_path)) for i in range(4)]
    with pytest.raises(TaskError, match=r"task 1/4 \(_slow_or_fail\) failed: RuntimeError: no"):
        parallel_map(_slow_or_fail, tasks, 2, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_timeout_is_one_line():
    with pytest.raises(TaskError, match=r"^sleepy: a task ran longer than the timeout of 0.5 s$"):
        parallel_map(_sleep, [(5.0,), (5.0,)], 2, desc="sleepy", progress=False, timeout=0.5)


def test_a_script_function_travels_by_value(tmp_path):
    """A function from a file no worker can import (a benchmark script) still runs in another
    process: it is cloudpickled by value."""
    script = tmp_path / "loose_script_for_parallel.py"
    script.write_text("import os\nOFFSET = 10\ndef task(x):\n    return x + OFFSET, os.getpid()\n")
    spec = importlib.util.spec_from_file_location("loose_script_for_parallel", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = parallel_map(module.task, [(1,), (2,)], 2, progress=False)
    assert [v for v, _ in out] == [11, 12] and os.getpid() not in {p for _, p in out}


def _loose_module(tmp_path, name):
    script = tmp_path / f"{name}.py"
    script.write_text("import os\nOFFSET = 10\ndef task(x):\n    return x + OFFSET, os.getpid()\n")
    spec = importlib.util.spec_from_file_location(name, script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_script_module_under_two_names_is_registered_once(tmp_path, monkeypatch):
    """Issue 29's condition: one script module in ``sys.modules`` under two names (a spawned
    worker's ``__main__`` and ``__mp_main__``) was registered by value and unregistered twice,
    and the second unregistering raised."""
    import cloudpickle

    module = _loose_module(tmp_path, "loose_script_two_names")
    monkeypatch.setitem(sys.modules, "loose_script_two_names", module)
    monkeypatch.setitem(sys.modules, "loose_script_alias", module)
    before = cloudpickle.list_registry_pickle_by_value()
    out = parallel_map(module.task, [(1,), (2,)], 2, progress=False)
    assert [v for v, _ in out] == [11, 12] and os.getpid() not in {p for _, p in out}
    assert cloudpickle.list_registry_pickle_by_value() == before


def test_a_module_registered_by_the_caller_stays_registered(tmp_path, monkeypatch):
    import cloudpickle

    module = _loose_module(tmp_path, "loose_script_registered")
    monkeypatch.setitem(sys.modules, "loose_script_registered", module)
    cloudpickle.register_pickle_by_value(module)
    try:
        assert [v for v, _ in parallel_map(module.task, [(1,)], 2, progress=False)] == [11]
        assert "loose_script_registered" in cloudpickle.list_registry_pickle_by_value()
    finally:
        cloudpickle.unregister_pickle_by_value(module)


@pytest.mark.slow
def test_concurrent_maps_pack_script_modules_safely(tmp_path, monkeypatch):
    """Maps packed at once from several threads (each registers the script modules for the
    pack) neither fail nor leave a module registered."""
    import cloudpickle

    module = _loose_module(tmp_path, "loose_script_threads")
    monkeypatch.setitem(sys.modules, "loose_script_threads", module)
    before = cloudpickle.list_registry_pickle_by_value()

    def maps(k):
        with joblib.parallel_config(backend="threading"):
            return [parallel_map(module.task, [(k,), (j,)], 2, progress=False)[0][0] for j in range(20)]

    with ThreadPoolExecutor(4) as pool:
        assert list(pool.map(maps, range(4))) == [[10 + k] * 20 for k in range(4)]
    assert cloudpickle.list_registry_pickle_by_value() == before


def test_dask_without_address_is_a_no_op():
    with dask_cluster(None) as client:
        assert client is None


def test_unreachable_scheduler_is_a_value_error(monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setenv("KCPMPC_DASK_TIMEOUT", "1")
    with pytest.raises(ValueError, match=r"^--dask tcp://127.0.0.1:9: cannot reach the scheduler"):
        with dask_cluster("tcp://127.0.0.1:9"):
            pass


def test_jobs_argument():
    import argparse

    assert check_jobs("-1") == -1 and check_jobs("3") == 3
    for bad in ("0", "-2", "many", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError):
            check_jobs(bad)
    p = argparse.ArgumentParser()
    add_parallel_arguments(p, -1, "the runs")
    args = p.parse_args([])
    assert args.jobs == -1 and args.dask is None
    assert p.parse_args(["--jobs", "2", "--dask", "tcp://h:8786"]).dask == "tcp://h:8786"


@pytest.mark.slow
def test_calibration_does_not_depend_on_jobs():
    """The episodes have explicit seeds: serial and parallel calibration give the same scores."""
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model
    from kcpmpc.world.scenario import example_path, load_scenario
    from kcpmpc.pipeline.calibration import calibrate

    like = load_scenario(example_path("noisy_crossing"))
    model = make_model("bilinear", like.system, 11, seed=0)
    model.fit_trajectories(collect_random(like.system, 20, 30, seed=0))
    kw = dict(n_scenarios=3, max_steps=25, progress=False)
    serial = calibrate(model, like, jobs=1, **kw)
    parallel = calibrate(model, like, jobs=2, **kw)
    np.testing.assert_array_equal(serial.one_step.scores_, parallel.one_step.scores_)
    np.testing.assert_array_equal(serial.horizon.scores_, parallel.horizon.scores_)


@pytest.mark.parametrize("cores, load, expected", [(2, 1.5, 1), (2, 0.0, 2), (8, 7.0, 1), (8, 3.2, 4),
                                                   (16, 0.4, 15)])
def test_jobs_auto_is_one_unless_two_cores_are_idle(monkeypatch, cores, load, expected):
    from kcpmpc.core import parallel

    monkeypatch.setattr(parallel.os, "cpu_count", lambda: cores)
    monkeypatch.setattr(parallel.os, "getloadavg", lambda: (load, load, load))
    assert parallel.default_jobs() == expected == parallel.check_jobs("auto")
