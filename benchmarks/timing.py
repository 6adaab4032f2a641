"""Per-step solve time of the half-space QP (OSQP) against the exact-distance NLP (IPOPT).

The same closed-loop runs on the ``single_obstacle`` and ``dynamic_sequence`` examples with the
``rg`` controller (reference generator + QP) and the ``nlp`` controller (reference generator +
NLP): same model, same MPC weights, same Delta, interleaved in one process (each repeat runs
every scenario with both controllers, alternating which goes first). The MPC time of a step is
``MPCStep.setup_ms + solve_ms`` (half-spaces or obstacle offsets, linearisation along the shifted
plan, data update, solve); ``total_ms`` adds unpacking the result. The reference generator is
timed separately and is not part of the comparison.

Model: a bilinear Koopman model (lift dimension 11) trained directly on random excitation of each
scenario's system with its disturbance (``make_model('bilinear')``, no closed-loop calibration, so
the benchmark needs no cached model); Delta is fixed (``--delta``, default 0.05 m, the order of
the margin the conformal calibration gives at 98 %). Both controllers use the very same model
object and settings.

A scaling sweep of the QP alone: 1 to 50 random static circles placed away from the straight
path, horizon 10 to 50, the target as the reference.

    python benchmarks/timing.py [--json OUT] [--figure PNG] [--steps 200] [--seed 0] [--quick]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from kcpmpc.data import collect_random
from kcpmpc.lifting import make_model
from kcpmpc.mpc import MPC, MPCSettings
from kcpmpc.obstacles import Circle, Workspace
from kcpmpc.scenario import example_path, load_scenario
from kcpmpc.simulation import make_controller, run_scenario

RESULTS_DIR = Path(__file__).resolve().parent / "results"
SCENARIOS = ("single_obstacle", "dynamic_sequence")
CONTROLLERS = {"qp": "rg", "nlp": "nlp"}
LIFT_DIM = 11


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="benchmarks/timing.py", description=__doc__.splitlines()[0])
    p.add_argument("--json", default=str(RESULTS_DIR / "timing.json"), help="output JSON")
    p.add_argument("--figure", default=None, help="output PNG (default: the JSON path with .png)")
    p.add_argument("--steps", type=int, default=None,
                   help="max closed-loop steps per run (default 200, --quick 40)")
    p.add_argument("--repeats", type=int, default=None, help="repeats of every run (default 3, --quick 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training data and the noise")
    p.add_argument("--delta", type=float, default=0.05, help="tightening margin Delta [m]")
    p.add_argument("--horizon", type=int, default=10, help="horizon N of the QP vs NLP comparison")
    p.add_argument("--quick", action="store_true", help="CI-sized: 40 steps, small scaling grid")
    p.add_argument("--compile", action="store_true",
                   help="compile the QP's data function to C (MPCSettings(compile=True)); the NLP "
                   "stays as built, so say so when quoting the speedup")
    p.add_argument("--scaling-obstacles", type=int, nargs="+", default=None,
                   help="obstacle counts of the scaling sweep (default 1 5 10 20 50; --quick 1 10)")
    p.add_argument("--scaling-horizons", type=int, nargs="+", default=None,
                   help="horizons of the scaling sweep (default 10 20 30 50; --quick 10 20)")
    p.add_argument("--scaling-steps", type=int, default=None,
                   help="steps per scaling configuration (default 150, --quick 30)")
    args = p.parse_args(argv)
    q = args.quick
    args.steps = args.steps or (40 if q else 200)
    args.repeats = args.repeats or (1 if q else 3)
    args.scaling_obstacles = args.scaling_obstacles or ([1, 10] if q else [1, 5, 10, 20, 50])
    args.scaling_horizons = args.scaling_horizons or ([10, 20] if q else [10, 20, 30, 50])
    args.scaling_steps = args.scaling_steps or (30 if q else 150)
    if args.figure is None:
        args.figure = str(Path(args.json).with_suffix(".png"))
    return args


def cpu_info() -> dict:
    name = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"model": name or platform.machine(), "count": os.cpu_count(), "python": platform.python_version()}


def stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"median_ms": math.nan, "p95_ms": math.nan, "max_ms": math.nan}
    return {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)),
            "max_ms": float(v.max())}


class Recorder:
    """Wraps ``mpc.step`` (instance attribute) and the reference and records every call."""

    def __init__(self, mpc, reference):
        self.mpc, self.reference = mpc, reference
        self._step = mpc.step
        mpc.step = self._record_step
        self.clear()

    def clear(self):
        self.steps, self.reference_ms = [], []

    def _record_step(self, x, waypoint, t, **measured):
        s = self._step(x, waypoint, t, **measured)
        self.steps.append(s)
        return s

    def reset(self):
        if hasattr(self.reference, "reset"):
            self.reference.reset()

    def __call__(self, *args):
        t0 = time.perf_counter()
        w = self.reference(*args)
        self.reference_ms.append(1e3 * (time.perf_counter() - t0))
        return w


def train_model(scenario, seed: int):
    d = scenario.disturbance
    data = collect_random(scenario.system, 100, 50, seed=seed, process_std=d.process_std,
                          input_std=d.input_std)
    return make_model("bilinear", scenario.system, LIFT_DIM, seed=seed).fit_trajectories(data)


def closed_loop(args) -> dict:
    settings = MPCSettings(horizon=args.horizon)
    setups = []
    for name in SCENARIOS:
        sc = load_scenario(example_path(name))
        model = train_model(sc, args.seed)
        ctrls = {}
        for key, ctrl in CONTROLLERS.items():
            own = dataclasses.replace(settings, compile=args.compile and key == "qp")
            mpc, ref = make_controller(sc, model, ctrl, args.delta, own)
            ctrls[key] = Recorder(mpc, ref)
        setups.append((name, sc, model, ctrls))
    # a short untimed warm-up of every controller (first calls allocate, load MUMPS, etc.)
    for name, sc, model, ctrls in setups:
        for key, rec in ctrls.items():
            run_scenario(sc, model, CONTROLLERS[key], args.delta, seed=args.seed, max_steps=5,
                         controller_objects=(rec.mpc, rec))
            rec.clear()
    runs = {(name, key): [] for name, *_ in setups for key in CONTROLLERS}
    order = [(r, s, key) for r in range(args.repeats) for s in range(len(setups))
             for key in (("qp", "nlp") if (r + s) % 2 == 0 else ("nlp", "qp"))]
    for r, s, key in tqdm(order, desc="closed-loop runs"):
        name, sc, model, ctrls = setups[s]
        rec = ctrls[key]
        rec.clear()
        res = run_scenario(sc, model, CONTROLLERS[key], args.delta, seed=args.seed + r,
                           max_steps=args.steps, controller_objects=(rec.mpc, rec))
        runs[(name, key)].append({"steps": list(rec.steps), "reference_ms": list(rec.reference_ms),
                                  "result": res})
    return setups, runs


def summarize(args, setups, runs) -> dict:
    out = {"per_scenario": {}}
    pooled = {key: {"mpc": [], "total": [], "setup": [], "solve": [], "iters": [], "ref": []}
              for key in CONTROLLERS}
    for name, sc, model, ctrls in setups:
        per = {}
        for key in CONTROLLERS:
            steps = [s for run in runs[(name, key)] for s in run["steps"]]
            solved = [s for s in steps if s.status == "solved"]
            mpc_ms = [s.setup_ms + s.solve_ms for s in steps]
            ref_ms = [v for run in runs[(name, key)] for v in run["reference_ms"]]
            results = [run["result"] for run in runs[(name, key)]]
            per[key] = {**stats(mpc_ms),
                        "total": stats([s.total_ms for s in steps]),
                        "setup": stats([s.setup_ms for s in steps]),
                        "solve": stats([s.solve_ms for s in steps]),
                        "reference": stats(ref_ms),
                        "iterations_median": float(np.median([s.iterations for s in solved])) if solved else math.nan,
                        "iterations_max": int(max((s.iterations for s in solved), default=0)),
                        "n_steps": len(steps), "failures": int(sum(s.failed for s in steps)),
                        "slack_active_steps": int(sum(s.slack_active for s in steps)),
                        "reached_all": [bool(r.reached_all) for r in results],
                        "collision_steps": [int(r.collision_steps) for r in results],
                        "min_clearance": [float(r.min_clearance) for r in results]}
            p = pooled[key]
            p["mpc"] += mpc_ms
            p["total"] += [s.total_ms for s in steps]
            p["setup"] += [s.setup_ms for s in steps]
            p["solve"] += [s.solve_ms for s in steps]
            p["iters"] += [s.iterations for s in solved]
            p["ref"] += ref_ms
        per["speedup_median"] = per["nlp"]["median_ms"] / per["qp"]["median_ms"]
        out["per_scenario"][name] = per
    for key in CONTROLLERS:
        p = pooled[key]
        out[key] = {**stats(p["mpc"]), "total": stats(p["total"]), "setup": stats(p["setup"]),
                    "solve": stats(p["solve"]), "n_steps": len(p["mpc"])}
    out["speedup_median"] = out["nlp"]["median_ms"] / out["qp"]["median_ms"]
    out["speedup_p95"] = out["nlp"]["p95_ms"] / out["qp"]["p95_ms"]
    out["n_steps"] = len(pooled["qp"]["mpc"]) + len(pooled["nlp"]["mpc"])
    out["horizon"] = args.horizon
    out["lift_dim"] = LIFT_DIM
    out["delta"] = args.delta
    out["ipopt_iterations_median"] = float(np.median(pooled["nlp"]["iters"]))
    out["osqp_iterations_median"] = float(np.median(pooled["qp"]["iters"]))
    out["reference_ms"] = stats(pooled["qp"]["ref"] + pooled["nlp"]["ref"])
    out["_samples"] = {key: pooled[key]["mpc"] for key in CONTROLLERS}
    return out


# -- scaling of the QP ----------------------------------------------------------------------------
def random_circles(rng, n, start, target, clearance=0.6):
    """``n`` circles of radius 0.1-0.25 in the box, each at least ``clearance`` from the path."""
    out = []
    d = target - start
    while len(out) < n:
        c = rng.uniform(-2.8, 2.8, size=2)
        s = np.clip((c - start) @ d / (d @ d), 0.0, 1.0)
        r = rng.uniform(0.1, 0.25)
        if np.linalg.norm(c - (start + s * d)) - r >= clearance:
            out.append(Circle(c, r))
    return out


def scaling(args, model, system) -> dict:
    rng = np.random.default_rng(args.seed)
    start, target = np.array([-2.0, 0.0]), np.array([2.0, 0.0])
    ws = Workspace([-3.0, -3.0], [3.0, 3.0])
    grid = [(n, N) for n in args.scaling_obstacles for N in args.scaling_horizons]
    fields = {n: random_circles(rng, n, start, target) for n in args.scaling_obstacles}
    rows = []
    for n, N in tqdm(grid, desc="QP scaling"):
        t0 = time.perf_counter()
        mpc = MPC(model, system, fields[n], ws, radius=0.0, delta=args.delta,
                  settings=MPCSettings(horizon=N, compile=args.compile))
        build_s = time.perf_counter() - t0
        x = np.array([start[0], start[1], 0.0])
        ms, iters, failures = [], [], 0
        for k in range(args.scaling_steps):
            s = mpc.step(x, target, k * system.dt)
            ms.append(s.setup_ms + s.solve_ms)
            iters.append(s.iterations)
            failures += s.failed
            x = system.step(x, s.u)
        rows.append({"obstacles": n, "horizon": N, **stats(ms[1:] or ms),
                     "iterations_median": float(np.median(iters)), "failures": int(failures),
                     "build_s": build_s, "n_steps": len(ms)})
    return {"rows": rows, "obstacles": list(args.scaling_obstacles),
            "horizons": list(args.scaling_horizons), "steps": args.scaling_steps}


# -- output -----------------------------------------------------------------------------------------
def table(rows, columns):
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)
    cells = [columns] + [[fmt(r[c]) for c in columns] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    for i, row in enumerate(cells):
        print("  ".join(c.rjust(w) for c, w in zip(row, widths)))
        if i == 0:
            print("  ".join("-" * w for w in widths))


def print_report(out):
    print(f"\nMPC step (setup + solve) in ms, N = {out['horizon']}, lift dim = {out['lift_dim']}, "
          f"Delta = {out['delta']}, CPU: {out['cpu']['model']} ({out['cpu']['count']} cores)")
    rows = []
    for name, per in list(out["per_scenario"].items()) + [("all", out)]:
        for key in CONTROLLERS:
            d = per[key]
            rows.append({"scenario": name, "solver": key, "steps": d["n_steps"], "median": d["median_ms"],
                         "p95": d["p95_ms"], "max": d["max_ms"], "total_median": d["total"]["median_ms"],
                         "solve_median": d["solve"]["median_ms"],
                         "iters": d.get("iterations_median",
                                        out["osqp_iterations_median" if key == "qp" else "ipopt_iterations_median"]),
                         "speedup": per["speedup_median"] if key == "nlp" else 1.0})
    table(rows, ["scenario", "solver", "steps", "median", "p95", "max", "total_median", "solve_median",
                 "iters", "speedup"])
    print(f"\nreference generator (excluded above): median {out['reference_ms']['median_ms']:.3g} ms, "
          f"p95 {out['reference_ms']['p95_ms']:.3g} ms")
    print("\nQP scaling: step ms (setup + solve), median / p95")
    sc = out["scaling"]
    by = {(r["obstacles"], r["horizon"]): r for r in sc["rows"]}
    rows = [{"obstacles": n, **{f"N={N}": f"{by[(n, N)]['median_ms']:.3g} / {by[(n, N)]['p95_ms']:.3g}"
                                for N in sc["horizons"]}} for n in sc["obstacles"]]
    table(rows, ["obstacles"] + [f"N={N}" for N in sc["horizons"]])


def figure(out, samples, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    lo = max(min(min(v) for v in samples.values()), 1e-3)
    hi = max(max(v) for v in samples.values())
    bins = np.logspace(np.log10(lo), np.log10(hi), 50)
    for key, color in (("qp", "tab:blue"), ("nlp", "tab:orange")):
        ax1.hist(samples[key], bins=bins, alpha=0.6, color=color,
                 label=f"{key.upper()} (median {out[key]['median_ms']:.2f} ms)")
    ax1.set_xscale("log")
    ax1.set_xlabel("MPC step time (setup + solve) [ms]")
    ax1.set_ylabel("steps")
    ax1.set_title(f"QP vs NLP, N = {out['horizon']}: {out['speedup_median']:.1f}x median speedup")
    ax1.legend()
    sc = out["scaling"]
    for n in sc["obstacles"]:
        rows = [r for r in sc["rows"] if r["obstacles"] == n]
        ax2.plot([r["horizon"] for r in rows], [r["median_ms"] for r in rows], "o-", label=f"{n} obstacles")
    ax2.set_xlabel("horizon N")
    ax2.set_ylabel("median QP step [ms]")
    ax2.set_yscale("log")
    ax2.set_title("QP scaling")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def _clean(obj):
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def main(argv=None) -> dict:
    args = parse_args(argv)
    logging.getLogger("kcpmpc").setLevel(logging.ERROR)  # per-step reference/fallback warnings
    setups, runs = closed_loop(args)
    out = summarize(args, setups, runs)
    samples = out.pop("_samples")
    out["cpu"] = cpu_info()
    out["settings"] = {"steps": args.steps, "repeats": args.repeats, "seed": args.seed,
                       "scenarios": list(SCENARIOS), "model": f"bilinear, dim {LIFT_DIM}, trained "
                       "on 100 x 50 random-excitation steps", "mpc": MPCSettings(horizon=args.horizon).__dict__,
                       "qp_compiled": bool(args.compile)}
    _, sc0, model0, _ = setups[0]
    out["scaling"] = scaling(args, model0, sc0.system)
    print_report(out)
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_clean(out), indent=1) + "\n")
    figure(out, samples, args.figure)
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
