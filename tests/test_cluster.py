"""A sweep on a real Dask cluster that was running before the benchmark was imported.

The cluster's workers are separate processes started first (as on any cluster), so they have only
the installed package: nothing of ``benchmarks/`` is importable there. The benchmark script is
imported afterwards, by path, and its sweep sent to the cluster with ``--dask``; the results must
equal a local run's and the tasks must have run on the workers.
"""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")   # in the dev and cluster extras

from kcpmpc.experiments import load_results, script_main  # noqa: E402
from kcpmpc.parallel import TaskError, parallel_map  # noqa: E402

# a Dask cluster started and a sweep run on it
pytestmark = pytest.mark.slow

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
WALL_CLOCK = ("step_ms",)   # the only fields allowed to differ between two runs


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       dashboard_address=None, silence_logs=40)
    with cluster, distributed.Client(cluster) as c:
        yield c


def _import_benchmark(name: str):
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pid(_):
    return os.getpid()


def _value_and_pid(payload):
    return payload.value, os.getpid()


def _strip(runs):
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in runs]


def test_sweep_on_a_cluster_started_first_matches_the_local_run(client, tmp_path):
    assert not any(m.startswith("benchmark_") for m in sys.modules)  # the cluster came first
    bench = _import_benchmark("rg_vs_soft")
    argv = ["--quick", "--examples", "single_obstacle", "--n-random", "0", "--seeds", "1"]
    local, remote = tmp_path / "local.json", tmp_path / "remote.json"
    assert script_main(bench.main, argv + ["--json", str(local), "--jobs", "1"]) == 0
    with distributed.get_task_stream(client) as stream:
        rc = script_main(bench.main, argv + ["--json", str(remote), "--dask",
                                             client.scheduler.address])
    assert rc == 0
    workers = set(client.scheduler_info()["workers"])
    ran = [t for t in stream.data if "sweep_run" in t["key"]]
    assert ran and {t["worker"] for t in ran} <= workers
    a, b = load_results(local), load_results(remote)
    assert len(a["runs"]) == 2 and _strip(a["runs"]) == _strip(b["runs"])
    assert {k: v for k, v in a["summary"].items()} == {k: v for k, v in b["summary"].items()}


def test_tasks_run_in_the_worker_processes(client):
    from joblib import parallel_config

    worker_pids = set(client.run(os.getpid).values())
    with parallel_config(backend="dask"):
        pids = parallel_map(_pid, [(i,) for i in range(6)], 1, progress=False)
    assert set(pids) <= worker_pids and os.getpid() not in pids


def test_a_script_class_as_argument_runs_on_the_workers(client, tmp_path):
    """An argument whose class lives in a file only this process has loaded (the issue's
    ModuleNotFoundError and hang) travels by value."""
    from joblib import parallel_config

    script = tmp_path / "only_here_module.py"
    script.write_text("class Payload:\n    value = 7\n")
    spec = importlib.util.spec_from_file_location("only_here_module", script)
    module = importlib.util.module_from_spec(spec)
    sys.modules["only_here_module"] = module
    try:
        spec.loader.exec_module(module)
        with parallel_config(backend="dask"):
            out = parallel_map(_value_and_pid, [(module.Payload(),)], 1, progress=False)
    finally:
        sys.modules.pop("only_here_module")
    assert out[0][0] == 7 and out[0][1] in set(client.run(os.getpid).values())


def _hide_kcpmpc():
    sys.modules["_kcpmpc_hidden"] = sys.modules.get("kcpmpc")
    sys.modules["kcpmpc"] = None   # import kcpmpc now fails, as on a worker without it


def _unhide_kcpmpc():
    sys.modules["kcpmpc"] = sys.modules.pop("_kcpmpc_hidden")


def test_workers_without_kcpmpc_fail_at_once_with_one_line(client):
    """A task a worker cannot unpickle would stay pending for ever (distributed only logs it):
    the map checks the workers first and fails with one line instead of hanging."""
    from joblib import parallel_config

    worker = sorted(client.scheduler_info()["workers"])[0]
    client.run(_hide_kcpmpc, workers=[worker])
    try:
        with parallel_config(backend="dask"), pytest.raises(TaskError) as err:
            parallel_map(_pid, [(i,) for i in range(4)], 1, progress=False)
    finally:
        client.run(_unhide_kcpmpc, workers=[worker])
    assert str(err.value) == (f"kcpmpc cannot be imported on the Dask worker(s) {worker}: "
                              "install it there (pip install kcpmpc)")
