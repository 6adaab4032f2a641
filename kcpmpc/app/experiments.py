"""The benchmark sweeps as library code: scenario sets, per-run functions, pretraining per
scenario class, aggregation (rates with Clopper-Pearson intervals), tables and JSON.

The scripts in ``benchmarks/`` are thin: arguments, their own aggregation and figure. Everything a
worker runs is here or travels by value (``kcpmpc.core.parallel``), so a sweep runs on any machine that
has kcpmpc installed, including the workers of a Dask cluster started before the script.

Every script follows one contract:

- ``--quick`` runs a CI-sized version (seconds to a minute or two); without it the full size.
- ``--json OUT`` (default ``benchmarks/results/<name>.json``): the summary, with its provenance;
  the per-run records (``runs``, ``episodes``) go beside it to ``<name>.runs.json``, which git
  ignores (``load_results`` reads both back as one dict). ``--figure PATH`` (default next to the
  JSON with ``.png``); a table is printed.
- ``--seed`` makes everything explicit: the same command gives the same numbers (every run's
  noise, every random scenario and every model seed is derived from it).
- ``--jobs N`` (default: the ``n_jobs`` of an enclosing ``joblib.parallel_config``, else 1; -1 =
  every core) and ``--dask ADDRESS`` (a running Dask scheduler) run the sweep through
  ``kcpmpc.core.parallel.parallel_map``: one joblib path, with a tqdm bar; a failed run stops the sweep
  with one line (exit status 1). ``joblib.parallel_config(backend="dask")`` around
  ``script_main(main)`` does the same as ``--dask``; so does ``backend="ray", n_jobs=-1`` after
  ``ray.init()`` and ``ray.util.joblib.register_ray()`` (Ray, unlike Dask, honours n_jobs=1).

Default models are per (system, dt, disturbance, radius, workspace); ``pretrain`` trains and
caches every distinct one before the sweep (in parallel over classes), so two workers never train
the same model at once and every worker reads the same cached file (when they share
``$KCPMPC_CACHE``; otherwise each trains its own, with the same numbers).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, List, Optional, Sequence

import numpy as np

from ..core import TaskError, add_parallel_arguments, dask_cluster, parallel_map

NOISE = {"process_std": [0.01, 0.01, 0.01], "input_std": [0.05, 0.05]}
RECORD_KEYS = ("runs", "episodes")   # per-run records: written beside the summary, not in it

# heading reversal thresholds (see ``reversals``)
V_THRESHOLD = 0.05      # m/s: a forward velocity smaller than this has no sign
OMEGA_THRESHOLD = 0.2   # rad/s: a heading rate smaller than this has no sign

__all__ = ["NOISE", "parser", "finish_args", "script_main", "scenario_specs", "build_scenario",
           "model_for", "pretrain", "parallel_map", "sweep_args", "sweep_run", "run_sweep",
           "clopper_pearson", "rate", "summary", "run_metrics", "reversals", "path_length",
           "provenance", "records_path", "write_json", "load_results", "print_table", "save_figure", "Timer",
           "quiet_logs"]


# -- arguments ---------------------------------------------------------------------------------------
def results_dir() -> Path:
    """``results/`` beside the running script (``benchmarks/results`` for ``python
    benchmarks/x.py``), else ``benchmarks/results`` under the current folder."""
    main = getattr(sys.modules.get("__main__"), "__file__", None)
    if main and Path(main).suffix == ".py":
        return Path(main).resolve().parent / "results"
    return Path("benchmarks") / "results"


def parser(name: str, doc: str) -> argparse.ArgumentParser:
    """The common arguments; a script adds its own before ``finish_args``."""
    p = argparse.ArgumentParser(prog=f"benchmarks/{name}.py", description=doc.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CI-sized run")
    p.add_argument("--json", default=str(results_dir() / f"{name}.json"),
                   help="output JSON (the summary; per-run records go to <name>.runs.json beside it)")
    p.add_argument("--figure", default=None, help="output PNG (default: next to the JSON)")
    add_parallel_arguments(p, None, "the sweep")
    p.add_argument("--seed", type=int, default=0, help="base seed of scenarios, noise and models")
    return p


def finish_args(p: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    args = p.parse_args(argv)
    if args.figure is None:
        args.figure = str(Path(args.json).with_suffix(".png"))
    if args.dask and not _dask_active():
        raise ValueError("--dask is handled by kcpmpc.app.experiments.script_main(main); "
                         "call that instead of main()")
    return args


def _dask_active() -> bool:
    from joblib.parallel import get_active_backend

    return type(get_active_backend()[0]).__name__ == "DaskDistributedBackend"


def script_main(main: Callable[[Optional[list]], int], argv: Optional[Sequence[str]] = None) -> int:
    """Run a benchmark's ``main(argv)``: inside ``dask_cluster(--dask)`` when given, a failed
    task as one line with exit status 1, bad input (``ValueError``) as one line with status 2."""
    argv = sys.argv[1:] if argv is None else list(argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--dask", default=None)
    address = pre.parse_known_args(argv)[0].dask
    prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "benchmark"
    try:
        with dask_cluster(address):
            return main(argv)
    except TaskError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:
        print(f"{prog}: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2


# -- scenarios ---------------------------------------------------------------------------------------
def scenario_specs(examples: Optional[Sequence[str]] = None, n_random: int = 20,
                   seed: int = 0) -> List[tuple]:
    """The benchmark set as small picklable specs: the shipped examples (all by default) then
    ``n_random`` random tasks, the odd-numbered ones with the ``NOISE`` disturbance.

    A spec is ``("example", name)`` or ``("random", seed, index, noisy)``; ``build_scenario``
    turns it into a Scenario in any process, the same one every time.
    """
    from ..world import list_examples

    names = list_examples() if examples is None else list(examples)
    return ([("example", n) for n in names]
            + [("random", int(seed), i, bool(i % 2)) for i in range(int(n_random))])


def build_scenario(spec: tuple):
    from ..world import example_path, load_scenario, random_scenario

    if spec[0] == "example":
        return load_scenario(example_path(spec[1]))
    _, seed, index, noisy = spec
    rng = np.random.default_rng([int(seed), 7919, int(index)])
    s = random_scenario(rng, system="unicycle", disturbance=NOISE if noisy else None)
    s.name = f"random{index:02d}{'-noisy' if noisy else ''}"
    return s


def is_noisy(scenario) -> bool:
    return bool(scenario.disturbance.active)


def model_for(scenario, lift: str = "bilinear", seed: int = 0, confidence=None):
    """The cached default (model, calibrator) of the scenario's class (``default_model``), with
    the calibration at the deployed margin for ``confidence`` when given."""
    from ..pipeline import default_model

    return default_model(scenario, lift=lift, seed=seed, progress=False, confidence=confidence)


def class_key(scenario) -> str:
    """What the default model depends on besides the lift and seed: system (and parameters, so
    dt), disturbance, radius, workspace."""
    s = scenario
    return json.dumps([s.system.name, s.system.params(), s.disturbance.to_dict(), s.agent_radius,
                       s.workspace.to_dict() if s.workspace is not None else None], sort_keys=True)


def _train(spec: tuple, lift: str, seed: int, confidences: Sequence[float] = ()) -> str:
    quiet_logs()
    model_for(build_scenario(spec), lift, seed)
    for confidence in confidences:
        model_for(build_scenario(spec), lift, seed, confidence)
    return spec[1] if spec[0] == "example" else f"random{spec[2]}"


def pretrain(specs: Iterable[tuple], lift: str = "bilinear", seed: int = 0,
             jobs: Optional[int] = 1, confidences: Sequence[float] = ()) -> int:
    """Train and cache the default model of every distinct scenario class before the sweep, with
    its calibrations at the deployed margins of ``confidences``.

    Distinct classes never share a cache file, so they train in parallel safely; the sweep's
    workers then only read. Returns the number of classes."""
    reps: dict = {}
    for spec in specs:
        reps.setdefault(class_key(build_scenario(spec)), spec)
    parallel_map(_train, [(spec, lift, seed, tuple(confidences)) for spec in reps.values()], jobs,
                 desc=f"default {lift} models")
    return len(reps)


# -- the scenario-set sweeps (confidence, rg_vs_soft) ------------------------------------------------
def sweep_args(name: str, doc: str, argv=None) -> argparse.Namespace:
    """The common arguments plus --n-random and --seeds of a sweep over the scenario set."""
    from ..world import list_examples

    p = parser(name, doc)
    p.add_argument("--n-random", type=int, default=None, help="random tasks (full 20, quick 2)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per task (full 3, quick 1)")
    p.add_argument("--examples", nargs="+", choices=list_examples(), default=None, metavar="NAME",
                   help="shipped examples to run (default: all; --quick: the script's quick set)")
    args = finish_args(p, argv)
    quiet_logs()
    return args


def sweep_run(spec: tuple, controller: str, confidence: float, seed: int, max_steps) -> dict:
    """One closed-loop run with the default bilinear model and the calibrated margin."""
    from ..pipeline import margin_for
    from ..control import run_scenario

    quiet_logs()
    scenario = build_scenario(spec)
    model, cal = model_for(scenario, confidence=confidence)
    res = run_scenario(scenario, model, controller, delta=margin_for(cal, confidence),
                       confidence=confidence, seed=seed, max_steps=max_steps)
    return {"seed": seed, **run_metrics(scenario, res)}


def run_sweep(args, quick_examples: Sequence[str], quick_steps: int, settings: Sequence[tuple],
              desc: str):
    """Every (controller, confidence) of ``settings`` on every task and seed of the scenario set
    (full: all examples + 20 random, 3 seeds; --quick: ``quick_examples`` + 2 random, 1 seed, at
    most ``quick_steps`` steps; ``--examples`` replaces the examples). Returns
    (specs, n_seeds, runs)."""
    n_random = args.n_random if args.n_random is not None else (2 if args.quick else 20)
    n_seeds = args.seeds if args.seeds is not None else (1 if args.quick else 3)
    examples = args.examples if args.examples else (quick_examples if args.quick else None)
    specs = scenario_specs(examples, n_random, args.seed)
    max_steps = quick_steps if args.quick else None
    pretrain(specs, jobs=args.jobs, confidences=sorted({conf for _, conf in settings}))
    tasks = [(spec, ctrl, conf, args.seed + k, max_steps)
             for spec in specs for k in range(n_seeds) for ctrl, conf in settings]
    return specs, n_seeds, parallel_map(sweep_run, tasks, args.jobs, desc=desc)


# -- statistics --------------------------------------------------------------------------------------
def clopper_pearson(k: int, n: int, level: float = 0.95) -> List[float]:
    """Exact (Clopper-Pearson) two-sided interval of a binomial proportion k / n."""
    from scipy.stats import beta

    k, n = int(k), int(n)
    if n == 0:
        return [0.0, 1.0]
    a = (1.0 - level) / 2.0
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a, k + 1, n - k))
    return [lo, hi]


def rate(k: int, n: int) -> dict:
    """A proportion with its Clopper-Pearson 95% interval."""
    return {"k": int(k), "n": int(n), "rate": float(k / n) if n else float("nan"),
            "ci95": clopper_pearson(k, n)}


def summary(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if not len(v):
        return {"n": 0, "mean": None, "median": None, "min": None, "max": None}
    return {"n": int(len(v)), "mean": float(v.mean()), "median": float(np.median(v)),
            "min": float(v.min()), "max": float(v.max())}


# -- run metrics -------------------------------------------------------------------------------------
def _sign_changes(signal: np.ndarray, threshold: float) -> int:
    """Sign changes of ``signal`` among its samples with |value| > threshold (samples inside the
    dead band are skipped, so noise around zero does not count)."""
    s = np.asarray(signal, dtype=float)
    signs = np.sign(s[np.abs(s) > threshold])
    return int(np.sum(signs[1:] != signs[:-1])) if len(signs) > 1 else 0


def reversals(scenario, res) -> dict:
    """The zig-zag of a run:

    - ``velocity_reversals``: sign changes of the forward velocity, counting only steps with
      |v| > ``V_THRESHOLD`` (0.05 m/s): driving forward then backward (or back) once is one. The
      commanded v where the system has that input (unicycle), else the speed state (bicycle);
    - ``turn_reversals``: sign changes of the heading rate, counting only steps with
      |rate| > ``OMEGA_THRESHOLD`` (0.2 rad/s): turning left then right is one. The commanded
      omega where the system has it (unicycle), else the realised heading change per second of
      the trajectory (bicycle, whose input is a steering angle);
    - ``reversals``: their sum.
    """
    system = scenario.system
    u = np.asarray(res.inputs, dtype=float).reshape(len(res.inputs), system.n_u)
    x = np.asarray(res.trajectory, dtype=float)
    names = list(system.input_names)
    states = list(getattr(system, "state_names", ()))
    if "v" in names:
        v = u[:, names.index("v")]
    elif "speed" in states:
        v = x[1:, states.index("speed")]
    else:
        v = np.zeros(len(u))
    if "omega" in names:
        w = u[:, names.index("omega")]
    elif system.angle_indices:
        th = x[:, system.angle_indices[0]]
        w = np.angle(np.exp(1j * np.diff(th))) / system.dt
    else:
        w = np.zeros(len(u))
    nv, nw = _sign_changes(v, V_THRESHOLD), _sign_changes(w, OMEGA_THRESHOLD)
    return {"velocity_reversals": nv, "turn_reversals": nw, "reversals": nv + nw}


def path_length(trajectory: np.ndarray, position_indices=(0, 1)) -> float:
    p = np.asarray(trajectory)[:, list(position_indices)]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def run_metrics(scenario, res) -> dict:
    """The result-format summary of a run (no trajectory) plus path length and reversals."""
    d = res.to_dict()
    d.pop("trajectory")
    d["step_ms"] = d["step_ms"]["median"]
    d["noisy"] = is_noisy(scenario)
    d["any_collision"] = d["collision_steps"] > 0
    d["path_length"] = path_length(res.trajectory, scenario.system.position_indices)
    d.update(reversals(scenario, res))
    return d


# -- output ------------------------------------------------------------------------------------------
def _clean(obj):
    """JSON-safe: numpy scalars to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    return obj


def provenance() -> dict:
    """What produced the numbers: package version, git commit, and the package files that
    differed from it (other work in progress in the same tree changes the results)."""
    import subprocess

    from .. import __version__

    root = Path(__file__).resolve().parents[2]
    out: dict = {"kcpmpc_version": __version__, "git_head": None, "kcpmpc_uncommitted": None}
    try:
        git = lambda *a: subprocess.run(["git", "-C", str(root), *a], capture_output=True,
                                        text=True, timeout=10).stdout.rstrip("\n")
        out["git_head"] = git("rev-parse", "HEAD").strip() or None
        status = git("status", "--porcelain", "--", "kcpmpc").splitlines()
        out["kcpmpc_uncommitted"] = [ln[3:] for ln in status]
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def records_path(path) -> Path:
    """Where the per-run records of the summary at ``path`` go: ``<stem>.runs.json`` beside it."""
    path = Path(path)
    return path.with_name(f"{path.stem}.runs.json")


def _write(path: Path, obj) -> None:
    from ..core import atomic_write, dumps

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        f.write(dumps(_clean(obj), indent=1) + "\n")


def write_json(path, obj, records: Sequence[str] = RECORD_KEYS) -> None:
    """Write ``obj`` with its provenance as JSON (numpy types converted, non-finite as null): the
    summary to ``path``; its per-run records (the keys ``records``) to ``records_path(path)``,
    which git ignores, so the history keeps only summaries."""
    obj = {**obj, "provenance": provenance()}
    path = Path(path)
    runs = {k: obj.pop(k) for k in records if k in obj}
    _write(path, obj)
    print(f"wrote {path}")
    if runs:
        _write(records_path(path), {"summary": path.name, **runs})
        print(f"wrote {records_path(path)} (per-run records)")


def load_results(path) -> dict:
    """A summary written by ``write_json`` with its per-run records merged back, when present."""
    path = Path(path)
    out = json.loads(path.read_text())
    rec = records_path(path)
    if rec.is_file():
        runs = json.loads(rec.read_text())
        runs.pop("summary", None)
        out.update(runs)
    return out


def print_table(rows: List[dict], columns: Sequence[str], headers: Optional[Sequence[str]] = None):
    def fmt(v):
        if isinstance(v, bool) or v is None:
            return str(v)
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return str(v)

    table = [list(headers or columns)] + [[fmt(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(columns))]
    for i, row in enumerate(table):
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths)))
        if i == 0:
            print("  ".join("-" * w for w in widths))


def save_figure(fig, path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from ..core import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format=path.suffix.lstrip(".") or "png")
    print(f"wrote {path}")


class Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0


def quiet_logs() -> None:
    """Silence the package's per-step warnings (reference generator, solver fallbacks)."""
    import logging

    logging.getLogger("kcpmpc").setLevel(logging.ERROR)
