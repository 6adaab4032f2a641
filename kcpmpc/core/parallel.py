"""Independent tasks in parallel: one joblib path for every caller, on this machine or a cluster.

``parallel_map`` is the only place the package fans work out (the closed-loop calibration's
episodes, ``kcpmpc sweep``'s runs, the benchmarks' sweeps). Every value of ``jobs`` goes through
``joblib.Parallel``, so a backend set around the call always applies::

    with joblib.parallel_config(backend="dask"):   # after distributed.Client(address)
        ...                                         # every parallel_map inside runs on the cluster

``dask_cluster(address)`` does exactly that for the ``--dask ADDRESS`` option. The workers need
kcpmpc installed (``pip install 'kcpmpc[cluster]'``) and, to share trained default models, the
same ``$KCPMPC_CACHE`` (otherwise each worker trains its own: same numbers, more time).

Tasks are functions of picklable arguments, packed with cloudpickle (``_pack``): the package and
every installed module are sent by reference (the worker imports its own kcpmpc), the rest by
value, so a worker that has only kcpmpc installed can run them: ``__main__`` (a benchmark run as a
script, a notebook), a spawned process's ``__mp_main__`` (the main script again under another name,
which on a worker is the ``dask worker`` program, not the client's script) and any module loaded
from a file outside the installation (a script's helper module). Packing registers those modules
with ``cloudpickle.register_pickle_by_value`` for the duration of the pack, under one process-wide
lock, by name (``sys.modules`` holds a spawned process's main module under both ``__main__`` and
``__mp_main__``), and unregisters exactly the names it registered: concurrent and nested maps (a
task that calls ``parallel_map`` on a worker, as a calibration does) never unregister a module
twice or each other's.

Failures: an exception in any task, including one unpacking it on the worker, stops the map at
once (joblib cancels the tasks not started) and surfaces as one ``TaskError`` line naming the
task; Ctrl-C cancels the same way. On Dask the client first runs a probe on every worker
(``client.run``, once per map, before any task): a worker that cannot import kcpmpc or has another
version of it (``installed_kcpmpc``: version and source digest) is one ``TaskError`` line, not a
task that stays pending for ever (distributed only logs one it cannot unpickle) or numbers from
other code; a scheduler that no worker has joined is waited on for ``$KCPMPC_DASK_TIMEOUT`` (10 s),
then one line too. A worker lost mid-map is Dask's to handle: it reschedules the worker's tasks (up to
``distributed.scheduler.allowed-failures`` times, then one ``TaskError`` line: KilledWorker).
``timeout`` bounds each task's wall-clock time on the process and thread back-ends (joblib ignores
it on Dask, with a warning; every closed-loop run is bounded by its step limit anyway).
"""
from __future__ import annotations

import functools
import importlib.util
import os
import sys
import sysconfig
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, List, Optional, Sequence, Tuple, Union, cast

from .atomic import package_digest

__all__ = ["TaskError", "parallel_map", "dask_cluster", "add_parallel_arguments", "check_jobs", "default_jobs",
           "one_thread", "installed_kcpmpc"]

#: main modules: never importable by that name elsewhere (a worker's are its own program)
_MAIN_NAMES = ("__main__", "__mp_main__")
#: held from registering the script modules for pickling by value to unregistering them
_PACK_LOCK = threading.RLock()


def one_thread():
    """A context in which the numerical libraries' thread pools (BLAS, OpenMP) run one thread.

    kcpmpc's fits are small dense problems and its parallelism is over processes
    (``parallel_map``): threads inside them only oversubscribe the cores. Measured on a loaded
    2-core machine: the 1451 x 251 least squares of an MLP lift's refit 0.05 s on one thread,
    3.7 s with OpenBLAS's own threads. Costs about half a millisecond (it looks the libraries
    up), so it wraps fits, never a control step."""
    from threadpoolctl import threadpool_limits
    return threadpool_limits(limits=1)


class TaskError(RuntimeError):
    """A task of a ``parallel_map`` failed (or timed out): one line, naming the task."""


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _by_value(module) -> bool:
    """Whether ``module`` goes by value: a main module, or a file that is not the package, not an
    installed or standard-library module (which a worker may not have)."""
    name = getattr(module, "__name__", None)
    path = getattr(module, "__file__", None)
    if not isinstance(name, str) or sys.modules.get(name) is not module:
        return False   # not importable under its name: cloudpickle sends its objects by value
    if name in _MAIN_NAMES:
        return True
    if name.split(".")[0] == "kcpmpc" or not path:
        return False
    resolved = Path(path).resolve()
    return not any(resolved.is_relative_to(root) for root in _install_roots())


@functools.lru_cache(maxsize=1)
def _install_roots() -> List[Path]:
    return [Path(sysconfig.get_paths()[k]).resolve()
            for k in ("purelib", "platlib", "stdlib", "platstdlib")]


def _pack(fn: Callable, tasks: Sequence[tuple]) -> Tuple[bytes, List[bytes]]:
    """``fn`` and every task's arguments as cloudpickle bytes, the script modules (``_by_value``)
    pickled by value: a worker needs only kcpmpc (and the libraries) to run them.

    The registration is process-wide (cloudpickle keeps a set of module names), so it is done
    under ``_PACK_LOCK`` and by name, and undone for exactly the names this call added: a name
    registered before (by the caller, or by an enclosing pack) stays registered."""
    import cloudpickle

    with _PACK_LOCK:
        registered = cloudpickle.list_registry_pickle_by_value()
        added = sorted({m.__name__ for m in list(sys.modules.values()) if _by_value(m)} - registered)
        try:
            for name in added:
                cloudpickle.register_pickle_by_value(sys.modules[name])
            return cloudpickle.dumps(fn), [cloudpickle.dumps(t) for t in tasks]
        finally:
            for name in set(added) & cloudpickle.list_registry_pickle_by_value():
                cloudpickle.unregister_pickle_by_value(sys.modules[name])


class _Task:
    """``fn`` as a joblib task: returns ``(index, fn(*args))``. Packed (``_pack``) for another
    process, unpacked inside, so any failure, even a missing module on the worker, is one
    ``TaskError``; run as they are in this process."""

    def __init__(self, fn: Callable, blob: Optional[bytes], desc: str, n: int):
        self.fn: Optional[Callable] = None if blob is not None else fn
        self.blob, self.desc, self.n = blob, desc, n
        self.parent = os.getpid()
        self.__name__ = getattr(fn, "__name__", "task")   # names the tasks on a Dask dashboard

    def __call__(self, index: int, args):
        import pickle

        if os.getpid() != self.parent and not _in_dask_worker():
            _local_worker()
        try:
            if self.fn is not None:
                return index, self.fn(*args)
            return index, pickle.loads(cast(bytes, self.blob))(*pickle.loads(args))
        except Exception as exc:  # one line that says which task, not a worker's traceback
            raise TaskError(f"{self.desc}: task {index + 1}/{self.n} ({self.__name__}) failed: "
                            f"{_first_line(exc)}") from None


_WORKER_SET_UP = False


def _local_worker() -> None:
    """Once per worker process of this machine (joblib's loky): Ctrl-C is the parent's to handle
    (it cancels the map and prints one line; the terminal sends SIGINT to the whole process group,
    and a worker would print its own traceback), and the worker ends when its parent does (a
    thread polls the parent's pid: a SIGKILL-ed parent leaves no worker behind; joblib would keep
    an idle one for minutes)."""
    global _WORKER_SET_UP
    if _WORKER_SET_UP:
        return
    _WORKER_SET_UP = True
    import signal
    import time

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)  # third-party private: the documented exit without cleanup (a parentless worker)

    threading.Thread(target=watch, name="kcpmpc-parent-watch", daemon=True).start()


def installed_kcpmpc() -> Tuple[str, str]:
    """This process's kcpmpc: its version and the digest of its code (``package_digest``: each
    module's behaviour, by relative path), which the Dask probe compares with each worker's."""
    from .. import __version__

    return __version__, package_digest()


def _dask_timeout() -> float:
    """Seconds to wait for the scheduler (and for a first worker): ``$KCPMPC_DASK_TIMEOUT``, 10."""
    return float(os.environ.get("KCPMPC_DASK_TIMEOUT", "10"))


def _in_dask_worker() -> bool:
    try:
        from distributed import get_worker
        get_worker()
    except (ImportError, ValueError):
        return False
    return True


def _check_dask_workers(backend) -> None:
    """On a Dask back-end, every worker must import this kcpmpc (``installed_kcpmpc``): a task a
    worker cannot unpickle would stay pending for ever (distributed only logs it), another
    version computes other numbers. Checked from the client, before the tasks; a map nested in a
    task (on a worker) runs on workers the client has checked."""
    client = getattr(backend, "client", None)
    if type(backend).__name__ != "DaskDistributedBackend" or client is None or _in_dask_worker():
        return
    if not client.scheduler_info()["workers"]:   # a cluster just started: the probe needs workers
        try:
            client.wait_for_workers(1, timeout=_dask_timeout())
        except TimeoutError:
            raise TaskError(f"no Dask worker joined the scheduler at {client.scheduler.address} "
                            f"within {_dask_timeout():g} s") from None
    # a builtin as the probe: it unpickles on any worker, whatever is installed there
    found = client.run(eval, "__import__('kcpmpc.core.parallel').core.parallel.installed_kcpmpc()",
                       on_error="return")
    missing = sorted(w for w, v in found.items() if isinstance(v, ImportError))
    if missing:
        raise TaskError(f"kcpmpc cannot be imported on the Dask worker(s) {', '.join(missing)}: "
                        "install it there (pip install kcpmpc)")
    here = installed_kcpmpc()
    other = {w: v for w, v in found.items() if not isinstance(v, (tuple, list)) or tuple(v) != here}
    if other:
        seen = sorted({_describe(v) for v in other.values()})
        raise TaskError(f"the Dask worker(s) {', '.join(sorted(other))} have another kcpmpc "
                        f"({'; '.join(seen)}) than this process ({_describe(here)}): install the "
                        "same kcpmpc on every worker")


def _describe(identity) -> str:
    """``installed_kcpmpc``'s answer in words (an older kcpmpc has no such function)."""
    if isinstance(identity, BaseException):
        return f"without installed_kcpmpc: {_first_line(identity)}"
    return f"{identity[0]}, source {identity[1]}"


def parallel_map(fn: Callable, tasks: Sequence[tuple], jobs: Optional[int] = None,
                 desc: str = "tasks", progress: bool = True,
                 timeout: Optional[float] = None) -> list:
    """``[fn(*t) for t in tasks]``, in order, through ``joblib.Parallel(n_jobs=jobs)`` with a tqdm
    bar on stderr. ``jobs=None`` takes the ``n_jobs`` of an enclosing ``joblib.parallel_config``
    (1 without one); -1 is every core. Results arrive as they finish, so the bar moves and the
    first failure stops the map at once (``TaskError``)."""
    from joblib import Parallel, delayed
    from tqdm.auto import tqdm

    tasks = list(tasks)
    if not tasks:
        return []
    from joblib import effective_n_jobs
    from joblib.parallel import get_active_backend

    backend = get_active_backend()[0]
    _check_dask_workers(backend)
    remote = type(backend).__name__ == "DaskDistributedBackend" or effective_n_jobs(jobs) != 1
    args: Sequence[Any] = tasks
    if remote:   # other processes: packed, script code by value
        fn_blob, args = _pack(fn, tasks)
        call = _Task(fn, fn_blob, desc, len(tasks))
    else:        # joblib runs them here, one after another: as they are (no copies)
        call = _Task(fn, None, desc, len(tasks))
    results: List[Any] = [None] * len(tasks)
    # results as they finish where the back-end can (loky, threads, dask); Ray's returns a list
    streams = getattr(backend, "supports_return_generator", False)
    gen = Parallel(n_jobs=jobs, return_as="generator_unordered" if streams else "list",
                   timeout=timeout)(delayed(call)(i, a) for i, a in enumerate(args))
    try:
        for i, value in tqdm(gen, total=len(tasks), desc=desc, file=sys.stderr, disable=None if progress else True,
                             leave=False):
            results[i] = value
    except TaskError:
        raise
    except Exception as exc:  # a timeout, or the back-end failed (a worker died)
        if type(exc).__name__ == "TimeoutError":   # builtin, concurrent.futures' or loky's
            raise TaskError(f"{desc}: a task ran longer than the timeout of {timeout:g} s") from None
        raise TaskError(f"{desc}: {_first_line(exc)}") from None
    return results


@contextmanager
def dask_cluster(address: Optional[str]) -> Iterator[Any]:
    """Connect to the Dask scheduler at ``address`` and send every ``parallel_map`` inside the
    block to it (``joblib.parallel_config(backend="dask")``); no-op for ``None``. Yields the
    ``distributed.Client`` (or ``None``). An unreachable scheduler is a ``ValueError``."""
    if not address:
        yield None
        return
    if importlib.util.find_spec("distributed") is None:
        raise ValueError("--dask needs dask and distributed: pip install 'kcpmpc[cluster]'")
    import joblib
    from distributed import Client

    try:
        client = Client(address, timeout=_dask_timeout())
    except (OSError, TimeoutError, ValueError) as exc:
        raise ValueError(f"--dask {address}: cannot reach the scheduler ({_first_line(exc)})") from None
    with client, joblib.parallel_config(backend="dask"):
        yield client


#: --jobs at most this many times the machine's cores (more processes only share the cores)
JOBS_PER_CORE = 4


#: idle cores (cores minus the 1-minute load average) from which ``default_jobs`` runs in parallel
IDLE_CORES_FOR_PARALLEL = 2


def default_jobs() -> int:
    """The default of ``--jobs auto``: 1 (this process) unless at least
    ``IDLE_CORES_FOR_PARALLEL`` cores are idle (the cores minus the 1-minute load average), then
    one worker per idle core. Each worker process imports kcpmpc and builds its own MPC functions
    first, which on a busy machine costs more than the parallel runs save (measured by
    ``benchmarks/jobs.py``; docs/guide/cli.md)."""
    cores = os.cpu_count() or 1
    try:
        idle = cores - os.getloadavg()[0]
    except OSError:  # no load average on this platform: assume the cores are busy
        idle = 0.0
    return int(idle) if idle >= IDLE_CORES_FOR_PARALLEL else 1


def check_jobs(text: str) -> int:
    """argparse type of ``--jobs``: ``auto`` (``default_jobs``), -1 (every core) or a positive
    integer of at most ``JOBS_PER_CORE`` times this machine's cores."""
    import argparse

    if text == "auto":
        return default_jobs()
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer (-1: every core), got {text!r}") from None
    cores = os.cpu_count() or 1
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(f"must be a positive integer or -1 (every core), got {text}")
    if value > JOBS_PER_CORE * cores:
        raise argparse.ArgumentTypeError(f"must be at most {JOBS_PER_CORE * cores} ({JOBS_PER_CORE} "
                                         f"per core of this machine's {cores}), got {text}")
    return value


def add_parallel_arguments(parser, jobs: Union[int, str, None], what: str) -> None:
    """``--jobs N`` (default ``jobs``: a number, ``"auto"`` for ``default_jobs`` at parse time, or
    None) and ``--dask ADDRESS`` on an argparse parser; ``what`` says what runs in parallel (for
    the help text)."""
    default = ("every core" if jobs == -1 else
               "auto: 1 unless two or more cores are idle, then the idle cores" if jobs == "auto" else
               "1, or the n_jobs of an enclosing joblib.parallel_config" if jobs is None else str(jobs))
    parser.add_argument("--jobs", type=check_jobs, default=jobs, metavar="N",
                        help=f"parallel workers for {what} (-1: every core, auto; default {default})")
    parser.add_argument("--dask", metavar="ADDRESS", default=None,
                        help=f"run {what} on the Dask scheduler at ADDRESS (e.g. tcp://host:8786); "
                        "needs kcpmpc[cluster] here and kcpmpc on the workers")
