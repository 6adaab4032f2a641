"""Shared pieces of the benchmark scripts: arguments, the scenario set, run helpers, intervals,
the parallel map with a progress bar, tables and JSON.

Every script in ``benchmarks/`` imports this module with
``sys.path.insert(0, os.path.dirname(__file__))`` and follows one contract:

- ``--quick`` runs a CI-sized version (seconds to a minute or two); without it the full size.
- ``--json OUT`` (default ``benchmarks/results/<name>.json``) and ``--figure PATH`` (default next
  to the JSON with ``.png``); a table is printed.
- ``--seed`` makes everything explicit: the same command gives the same numbers (every run's
  noise, every random scenario and every model seed is derived from it).
- ``--jobs N`` (default 1; -1 = all cores) runs the sweep with joblib, with a tqdm bar.

Running the sweep on a cluster is a one-line switch around the script's ``main``::

    from dask.distributed import Client; Client(address)
    with joblib.parallel_config(backend="dask"):
        main()

or, with Ray, ``ray.init()`` then ``from ray.util.joblib import register_ray; register_ray()``
and ``with joblib.parallel_config(backend="ray"): main()``. Workers need the package installed and
a shared ``$KCPMPC_CACHE`` (or they retrain the default models themselves).

Default models are per (system, dt, disturbance, radius, workspace); ``pretrain`` trains and
caches every distinct one in the parent process before the parallel map, so two workers never
train the same model at once and every worker reads the same cached file.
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

RESULTS_DIR = Path(__file__).resolve().parent / "results"
NOISE = {"process_std": [0.01, 0.01, 0.01], "input_std": [0.05, 0.05]}

# heading reversal thresholds (see ``reversals``)
V_THRESHOLD = 0.05      # m/s: a forward velocity smaller than this has no sign
OMEGA_THRESHOLD = 0.2   # rad/s: a heading rate smaller than this has no sign

__all__ = ["NOISE", "RESULTS_DIR", "parser", "finish_args", "scenario_specs", "build_scenario",
           "model_for", "pretrain", "parallel_map", "clopper_pearson", "run_metrics",
           "reversals", "path_length", "write_json", "print_table", "Timer"]


# -- arguments ---------------------------------------------------------------------------------------
def parser(name: str, doc: str) -> argparse.ArgumentParser:
    """The common arguments; a script adds its own before ``finish_args``."""
    p = argparse.ArgumentParser(prog=f"benchmarks/{name}.py", description=doc.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CI-sized run")
    p.add_argument("--json", default=str(RESULTS_DIR / f"{name}.json"), help="output JSON")
    p.add_argument("--figure", default=None, help="output PNG (default: next to the JSON)")
    p.add_argument("--jobs", type=int, default=1, help="parallel workers (-1: all cores)")
    p.add_argument("--seed", type=int, default=0, help="base seed of scenarios, noise and models")
    return p


def finish_args(p: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    args = p.parse_args(argv)
    if args.figure is None:
        args.figure = str(Path(args.json).with_suffix(".png"))
    return args


# -- scenarios ---------------------------------------------------------------------------------------
def scenario_specs(examples: Optional[Sequence[str]] = None, n_random: int = 20,
                   seed: int = 0) -> List[tuple]:
    """The benchmark set as small picklable specs: the shipped examples (all by default) then
    ``n_random`` random tasks, the odd-numbered ones with the ``NOISE`` disturbance.

    A spec is ``("example", name)`` or ``("random", seed, index, noisy)``; ``build_scenario``
    turns it into a Scenario in any process, the same one every time.
    """
    from kcpmpc.scenario import list_examples

    names = list_examples() if examples is None else list(examples)
    return ([("example", n) for n in names]
            + [("random", int(seed), i, bool(i % 2)) for i in range(int(n_random))])


def build_scenario(spec: tuple):
    from kcpmpc.scenario import example_path, load_scenario, random_scenario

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
    import kcpmpc.encoder  # noqa: F401  registers MLPLift, so load_model reads cached mlp models
    from kcpmpc.simulation import default_model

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


def pretrain(specs: Iterable[tuple], lift: str = "bilinear", seed: int = 0, jobs: int = 1,
             confidences: Sequence[float] = ()) -> int:
    """Train and cache the default model of every distinct scenario class before the sweep, with
    its calibrations at the deployed margins of ``confidences``.

    Distinct classes never share a cache file, so they train in parallel safely; the sweep's
    workers then only read. Returns the number of classes."""
    reps = {}
    for spec in specs:
        reps.setdefault(class_key(build_scenario(spec)), spec)
    parallel_map(_train, [(spec, lift, seed, tuple(confidences)) for spec in reps.values()], jobs,
                 desc=f"default {lift} models")
    return len(reps)


# -- parallel map ------------------------------------------------------------------------------------
def parallel_map(fn: Callable, tasks: Sequence, jobs: int = 1, desc: str = "runs") -> list:
    """``[fn(*t) for t in tasks]``, in order, with joblib over ``jobs`` workers and a tqdm bar.

    Uses the joblib backend in force, so ``joblib.parallel_config(backend="dask")`` (or "ray")
    around the call sends the work to a cluster.
    """
    from joblib import Parallel, delayed
    from tqdm.auto import tqdm

    tasks = list(tasks)
    if jobs == 1:
        return [fn(*t) for t in tqdm(tasks, desc=desc, file=sys.stderr)]
    gen = Parallel(n_jobs=jobs, return_as="generator")(delayed(fn)(*t) for t in tasks)
    return list(tqdm(gen, total=len(tasks), desc=desc, file=sys.stderr))


# -- the scenario-set sweeps (confidence, rg_vs_soft) ------------------------------------------------
def sweep_args(name: str, doc: str, argv=None) -> argparse.Namespace:
    """The common arguments plus --n-random and --seeds of a sweep over the scenario set."""
    p = parser(name, doc)
    p.add_argument("--n-random", type=int, default=None, help="random tasks (full 20, quick 2)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per task (full 3, quick 1)")
    args = finish_args(p, argv)
    quiet_logs()
    return args


def sweep_run(spec: tuple, controller: str, confidence: float, seed: int, max_steps) -> dict:
    """One closed-loop run with the default bilinear model and the calibrated margin."""
    from kcpmpc.simulation import margin_for, run_scenario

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
    most ``quick_steps`` steps). Returns (specs, n_seeds, runs)."""
    n_random = args.n_random if args.n_random is not None else (2 if args.quick else 20)
    n_seeds = args.seeds if args.seeds is not None else (1 if args.quick else 3)
    specs = scenario_specs(quick_examples if args.quick else None, n_random, args.seed)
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

    import kcpmpc

    root = Path(__file__).resolve().parents[1]
    out = {"kcpmpc_version": kcpmpc.__version__, "git_head": None, "kcpmpc_uncommitted": None}
    try:
        git = lambda *a: subprocess.run(["git", "-C", str(root), *a], capture_output=True,
                                        text=True, timeout=10).stdout.rstrip("\n")
        out["git_head"] = git("rev-parse", "HEAD").strip() or None
        status = git("status", "--porcelain", "--", "kcpmpc").splitlines()
        out["kcpmpc_uncommitted"] = [ln[3:] for ln in status]
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def write_json(path, obj) -> None:
    """Write ``obj`` (with its provenance) as JSON, numpy types converted, non-finite as null."""
    obj = {**obj, "provenance": provenance()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean(obj), indent=1) + "\n")
    print(f"wrote {path}")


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
    fig.savefig(path, dpi=110, bbox_inches="tight")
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
