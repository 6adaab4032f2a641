"""Sweeps on real Dask clusters that were running before the benchmark was imported.

The cluster's workers are separate processes started first (as on any cluster), so they have only
the installed package: nothing of ``benchmarks/`` is importable there. The benchmark script is
imported afterwards, by path, and its sweep sent to the cluster with ``--dask``; the results must
equal a local run's and the tasks must have run on the workers.

Two clusters: a ``distributed.LocalCluster`` of this process, and (``slow``) one started as a user
does, with the ``dask scheduler`` and ``dask worker`` programs (loopback, a free port), its
workers spawned by their nannies so that their ``__main__`` is the ``dask`` program (issue 29).
"""
from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")   # in the dev and cluster extras

from kcpmpc.app.experiments import load_results, script_main  # noqa: E402
from kcpmpc.core.parallel import TaskError, parallel_map  # noqa: E402

# a Dask cluster started and a sweep run on it
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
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


def test_a_worker_with_another_kcpmpc_fails_at_once_with_one_line(client):
    from joblib import parallel_config

    import kcpmpc
    from kcpmpc.core.parallel import installed_kcpmpc

    worker = sorted(client.scheduler_info()["workers"])[0]
    client.run(setattr, kcpmpc, "__version__", "0.0.1", workers=[worker])
    try:
        with parallel_config(backend="dask"), pytest.raises(TaskError) as err:
            parallel_map(_pid, [(i,) for i in range(4)], 1, progress=False)
    finally:
        client.run(setattr, kcpmpc, "__version__", kcpmpc.__version__, workers=[worker])
    version, source = installed_kcpmpc()
    assert str(err.value) == (f"the Dask worker(s) {worker} have another kcpmpc (0.0.1, source "
                              f"{source}) than this process ({version}, source {source}): install "
                              "the same kcpmpc on every worker")


def test_a_scheduler_without_workers_is_one_line_after_the_timeout(monkeypatch):
    from joblib import parallel_config

    monkeypatch.setenv("KCPMPC_DASK_TIMEOUT", "1")
    with distributed.LocalCluster(n_workers=0, dashboard_address=None, silence_logs=40) as cluster, \
            distributed.Client(cluster, set_as_default=False) as c, \
            parallel_config(backend="dask", client=c), pytest.raises(TaskError) as err:
        parallel_map(_pid, [(0,)], 1, progress=False)
    assert str(err.value) == f"no Dask worker joined the scheduler at {cluster.scheduler_address} within 1 s"


# -- a cluster started with the distributed CLI -------------------------------------------------------
SWEEP = ["--quick", "--examples", "single_obstacle", "--n-random", "0", "--seeds", "2"]
START_S = 90      # bound on the cluster's start
SWEEP_S = 240     # bound on one sweep through --dask


def _kill_group(proc: subprocess.Popen) -> None:
    """Stop a process this test started and its children (its own session: group id = its PID):
    SIGTERM, up to 15 s to shut down, then SIGKILL to whatever of the group is left."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:   # the whole group has exited
            break
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pass
    proc.wait(timeout=15)


def _scheduler_address(file: Path):
    """The address in a scheduler file, None until it is written whole."""
    try:
        return json.loads(file.read_text())["address"]
    except (OSError, ValueError, KeyError):
        return None


@pytest.fixture(scope="module")
def cli_cluster(tmp_path_factory, model_cache):
    """``dask scheduler`` on 127.0.0.1 at a free port (``--port 0``, the address read from its
    scheduler file) and ``dask worker --nworkers 2 --nthreads 1``, as separate programs in a
    folder without the benchmarks, importing kcpmpc from this checkout and sharing the test
    run's model cache. Yields (address, the workers' environment); torn down by PID."""
    folder = tmp_path_factory.mktemp("cli-cluster")
    dask = Path(sys.executable).with_name("dask")
    if not dask.exists():
        pytest.skip("no dask program beside the interpreter")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "KCPMPC_CACHE": str(model_cache),
           "MPLBACKEND": "Agg"}
    file = folder / "scheduler.json"
    procs = []
    with open(folder / "scheduler.log", "w") as slog, open(folder / "worker.log", "w") as wlog:
        try:
            procs.append(subprocess.Popen(
                [str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                 "--scheduler-file", str(file)], cwd=folder, env=env, start_new_session=True,
                stdout=subprocess.DEVNULL, stderr=slog))
            deadline = time.monotonic() + START_S
            while (address := _scheduler_address(file)) is None:
                assert procs[0].poll() is None and time.monotonic() < deadline, "the scheduler did not start"
                time.sleep(0.2)
            assert address.startswith("tcp://127.0.0.1:")
            procs.append(subprocess.Popen(
                [str(dask), "worker", address, "--nworkers", "2", "--nthreads", "1", "--no-dashboard"],
                cwd=folder, env=env, start_new_session=True, stdout=subprocess.DEVNULL, stderr=wlog))
            with distributed.Client(address, timeout=START_S) as c:
                c.wait_for_workers(2, timeout=START_S)
            yield address, env
        finally:
            for proc in reversed(procs):
                _kill_group(proc)


def _strip_results(path) -> dict:
    res = load_results(path)
    return {"runs": _strip(res["runs"]), "summary": res["summary"]}


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The ``SWEEP`` of benchmarks/rg_vs_soft.py on this machine, one run after another."""
    out = tmp_path_factory.mktemp("local-sweep") / "local.json"
    assert script_main(_import_benchmark("rg_vs_soft").main, SWEEP + ["--json", str(out), "--jobs", "1"]) == 0
    return _strip_results(out)


def _run_benchmark(address: str, env: dict, out: Path) -> subprocess.Popen:
    """``python benchmarks/rg_vs_soft.py SWEEP --dask ADDRESS``: the script as ``__main__``."""
    return subprocess.Popen([sys.executable, str(BENCH / "rg_vs_soft.py"), *SWEEP, "--json", str(out),
                             "--dask", address], cwd=out.parent, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _nested(n):
    """A task that fans out itself (as a default model's calibration does inside pretraining)."""
    return parallel_map(abs, [(-i,) for i in range(n)], 2, desc="inner", progress=False)


#: what a worker's ``__main__`` is (a string for ``eval``: a builtin unpickles on any worker)
MAIN_MODULE = ("(lambda m: (m.__name__, m is __import__('sys').modules.get('__mp_main__'), m.__file__))"
               "(__import__('sys').modules['__main__'])")


def test_a_map_nested_in_a_task_runs_on_cli_started_workers(cli_cluster):
    """Issue 29's condition: on a worker spawned by its nanny, ``sys.modules`` holds the ``dask``
    program under both ``__main__`` and ``__mp_main__``; a map packed there (nested in a task)
    used to unregister it twice (``ValueError: ... is not registered for pickle by value``)."""
    from joblib import parallel_config

    address, _ = cli_cluster
    with distributed.Client(address, timeout=START_S) as c, parallel_config(backend="dask"):
        mains = set(c.run(eval, MAIN_MODULE).values())
        assert mains == {("__mp_main__", True, str(Path(sys.executable).with_name("dask")))}
        assert parallel_map(_nested, [(n,) for n in (2, 3, 4)], 1, progress=False) == \
            [[0, 1], [0, 1, 2], [0, 1, 2, 3]]


def test_sweep_on_cli_started_workers_matches_the_local_run(cli_cluster, local_sweep, tmp_path):
    address, env = cli_cluster
    out = tmp_path / "remote.json"
    proc = _run_benchmark(address, env, out)
    try:
        _, err = proc.communicate(timeout=SWEEP_S)
    finally:
        _kill_group(proc)
    assert proc.returncode == 0, err.strip().splitlines()[-1:]
    assert _strip_results(out) == local_sweep


def _processing(client) -> dict:
    return {w: keys for w, keys in client.processing().items()
            if any("sweep_run" in str(k) for k in keys)}


def test_a_worker_killed_mid_sweep_is_rescheduled_or_one_line(cli_cluster, local_sweep, tmp_path):
    """One worker process is killed while it runs a closed-loop run of the sweep: Dask runs its
    tasks again elsewhere (its nanny also starts a new one) and the sweep's numbers are the local
    run's; or the sweep fails with one line. Never a hang: every wait is bounded."""
    address, env = cli_cluster
    out = tmp_path / "remote.json"
    proc = _run_benchmark(address, env, out)
    try:
        with distributed.Client(address, timeout=START_S) as c:
            deadline = time.monotonic() + SWEEP_S
            while not _processing(c):
                assert proc.poll() is None, "the sweep ended before a worker could be killed"
                assert time.monotonic() < deadline, "no closed-loop run started on the cluster"
                time.sleep(0.05)
            victim = sorted(_processing(c))[0]
            pid = c.run(os.getpid, workers=[victim])[victim]
            os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=SWEEP_S)
    finally:
        _kill_group(proc)
    if proc.returncode == 0:
        assert _strip_results(out) == local_sweep
    else:
        lines = [line for line in err.splitlines() if "error:" in line]
        assert proc.returncode == 1 and len(lines) == 1 and lines[0].startswith("rg_vs_soft.py: error: ")
