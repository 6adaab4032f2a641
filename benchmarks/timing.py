"""Per-step time of the MPC on every QP back-end against the exact-distance NLP (IPOPT), and of
the whole control step (reference generator + MPC).

The same closed-loop runs on the ``single_obstacle`` and ``dynamic_sequence`` examples with the
``rg`` controller (reference generator + QP) on each QP back-end (``--backends``, default all
registered) and the ``nlp`` controller (reference generator + NLP): same model, same MPC weights,
same Delta, interleaved in one process (each repeat runs every scenario with every controller,
the order rotated). The MPC time of a step is ``MPCStep.setup_ms + solve_ms`` (parameters and
obstacle slots, data function, the back-end's update, solve); ``total_ms`` adds reading the
plan out; ``parts_ms`` splits it. The whole control step is the reference generator's call plus
``total_ms``. ``qp`` is the default back-end (``MPCSettings().solver``).

Accuracy: a separate, untimed pass over the same scenarios (one QP per step: the standstill probe
off) solves every step's QP (``MPC.qp_data``) again with IPOPT at 1e-12 and records the largest
difference in the first input per back-end.

Model: a bilinear Koopman model (lift dimension 11; ``--lift edmd``: a linear one, whose condensed
Hessian is constant) trained directly on random excitation of each scenario's system with its
disturbance (``make_model('bilinear')``, no closed-loop calibration, so the benchmark needs no
cached model); Delta is fixed (``--delta``, default 0.05 m, the order of
the margin the conformal calibration gives at 98 %).

A scaling sweep of every back-end: 1 to 50 random static circles placed away from the straight
path (at most ``obstacle_slots`` = 16 of them in the QP, the nearest), horizon 10 to 30, the
target as the reference, on CasADi's virtual machine (compiling every configuration's data
function would take longer than the sweep).

``--compile``: every controller of the closed-loop runs, the NLP included, has its CasADi
functions compiled to C (``MPCSettings(compile=True)``, cached in ``$KCPMPC_CACHE``: the first
run builds them, for a minute or more); the default back-end is then timed a second time on
CasADi's virtual machine in the same runs (key ``qp_vm``).

``--cpu K`` pins the process to one CPU for the whole run (Linux): the figures the README cites
are taken so, because a process that moves between cores finds its caches cold.

``--load K`` runs the closed loops a second time beside K CPU-bound competing processes (busy
loops, started before and stopped after the runs, free to run on every CPU, not only the one
``--cpu`` pins the benchmark to) and reports, quiet and loaded side by side, the whole control
step's median, p99, p99.9 and max per back-end and for the NLP (key ``load``).

``--deadline-ms MS`` runs the closed loops once more with every controller given
``MPCSettings(deadline_ms=MS)`` (and, with ``--load``, once more beside the busy processes): the
whole step's statistics, the steps of the MPC and of the whole step beyond the deadline, the
largest overshoots, the deadline misses (``fallback_deadline`` steps) by cause and the runs that
reached every target (key ``deadline``). These runs go on to each scenario's own step limit (its
``max_steps``; ``--quick``: ``--steps``), as a run of the example would: a run slowed by its
fallbacks is judged by the example's limit, not the timing runs' length. The overshoot is split
into its two sources: the reference generator's time beyond the deadline
(``reference_late_max_ms``) and the MPC step's time beyond the later of the deadline and its own
start (``mpc_late_max_ms``), with the fallback's own time (``fallback_ms``, from
``MPCStep.parts_ms``) and the fallback manoeuvres applied by kind. The documented overshoot bound
(docs/guide/safety.md, "Overshoot bound"; ``overshoot_bound``) is computed for every whole step
from its measured parts and checked against its overshoot (key ``bound``: the steps over it, 0
when it holds). ``--examples`` runs every shipped example (or the named ones) at the deadline on
``--example-backends`` and writes them to their own JSON (``--examples-json``, default
``benchmarks/results/timing_examples.json``); ``--examples-only`` runs nothing else; ``--deadline-only`` (with ``--json``) runs only the
deadline section, quiet and with ``--load`` loaded. The main runs never have a deadline.

The whole control step and its parts are taken on the clock the deadline counts on: from the
start of ``MPCController.step`` to where it judges the deadline (``ControlStep.timing``); with
a deadline, ``late`` counts the whole steps beyond it and checks that each is a counted miss
(docs/guide/safety.md, "Deadline misses on the controller's clock").

Sections, in this order: the closed loops, the same beside the busy processes, the deadline
runs quiet and loaded, the accuracy pass, the scaling sweep, and the examples last. Before each,
any background build of a compiled function is waited for; ``sections`` records what ran beside
it at its start (``pending_work``), the load averages, its wall and CPU seconds and the other
processes' busy time on the pinned CPU (``section``). ``--json`` is written after every section
(``complete`` false until the last).

``goals``: issue 25's quiet, pinned goals against the default back-end of the main runs (the MPC
step's median, the NLP over it, the whole control step's median and p99), each with ``met``.

One run gives every key: ``python benchmarks/timing.py --compile --cpu 1 --load 2 --deadline-ms 2
--examples`` (``--quick``: 40 steps, one repeat, a small scaling sweep).

    python benchmarks/timing.py [--json OUT] [--figure PNG] [--steps 200] [--repeats 3]
                                [--seed 0] [--quick] [--backends daqp osqp piqp] [--compile]
                                [--cpu K] [--load K] [--deadline-ms MS] [--examples [NAME ...]]
                                [--example-backends daqp osqp] [--examples-json OUT]
                                [--examples-only] [--deadline-only]
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from kcpmpc.models.data import collect_random
from kcpmpc.app.experiments import write_json
from kcpmpc.models.lifting import make_model
from kcpmpc.control.mpc import MPC, MPCSettings
from kcpmpc.world.obstacles import Circle, Workspace
from kcpmpc.control.qp import qp_solver_names, reference_solution
from kcpmpc.world.scenario import example_path, load_scenario
from kcpmpc.control.controllers import make_controller, run_scenario

RESULTS_DIR = Path(__file__).resolve().parent / "results"
SCENARIOS = ("single_obstacle", "dynamic_sequence")
LIFT_DIM = 11
LIFTS = ("bilinear", "edmd")
PARTS = ("parameters", "data", "update", "solve", "plan")
VM = "qp_vm"  # with --compile: the default back-end on CasADi's virtual machine


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="benchmarks/timing.py", description=__doc__.splitlines()[0])
    p.add_argument("--json", default=None, help="output JSON (default benchmarks/results/timing.json)")
    p.add_argument("--figure", default=None, help="output PNG (default: the JSON path with .png)")
    p.add_argument("--steps", type=int, default=None,
                   help="max closed-loop steps per run (default 200, --quick 40)")
    p.add_argument("--repeats", type=int, default=None, help="repeats of every run (default 3, --quick 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training data and the noise")
    p.add_argument("--delta", type=float, default=0.05, help="tightening margin Delta [m]")
    p.add_argument("--horizon", type=int, default=10, help="horizon N of the comparison")
    p.add_argument("--backends", nargs="+", default=None,
                   help="QP back-ends to time (default: every registered one)")
    p.add_argument("--quick", action="store_true", help="CI-sized: 40 steps, small scaling grid")
    p.add_argument("--compile", action="store_true",
                   help="compile the QP data functions and the NLP's functions to C "
                   "(MPCSettings(compile=True), cached); the default back-end is then also timed on "
                   "CasADi's virtual machine (the key qp_vm)")
    p.add_argument("--accuracy-steps", type=int, default=None,
                   help="steps per scenario of the accuracy pass (default 60, --quick 10)")
    p.add_argument("--scaling-obstacles", type=int, nargs="+", default=None,
                   help="obstacle counts of the scaling sweep (default 1 5 10 20 50; --quick 1 10)")
    p.add_argument("--scaling-horizons", type=int, nargs="+", default=None,
                   help="horizons of the scaling sweep (default 10 20 30; --quick 10 20)")
    p.add_argument("--scaling-steps", type=int, default=None,
                   help="steps per scaling configuration (default 150, --quick 30)")
    p.add_argument("--cpu", type=int, default=None,
                   help="run pinned to this CPU (os.sched_setaffinity; Linux): a process that moves "
                   "between cores finds its caches cold (measured: the default back-end 0.172 -> "
                   "0.150 ms median, the NLP 3.62 -> 3.48 ms)")
    p.add_argument("--load", type=int, default=0, metavar="K",
                   help="also run beside K CPU-bound competing processes (quiet and loaded side by side)")
    p.add_argument("--deadline-ms", type=float, default=None, metavar="MS",
                   help="MPCSettings(deadline_ms=MS) on every controller")
    p.add_argument("--examples", nargs="*", default=None, metavar="NAME",
                   help="with --deadline-ms: also run every shipped example (or these) with rg on "
                   "--example-backends and report per example whether it reached every target, its "
                   "misses by cause and its largest whole step (key deadline_examples)")
    p.add_argument("--example-backends", nargs="+", default=["daqp", "osqp"],
                   help="the back-ends of --examples (default daqp osqp)")
    p.add_argument("--examples-json", default=str(RESULTS_DIR / "timing_examples.json"),
                   help="output JSON of --examples (default benchmarks/results/timing_examples.json)")
    p.add_argument("--examples-only", action="store_true",
                   help="run only --examples (every shipped example without names), not the "
                   "closed loops, accuracy pass and scaling sweep")
    p.add_argument("--deadline-only", action="store_true",
                   help="with --deadline-ms and --json: run only the deadline section (quiet, and "
                   "loaded with --load), not the closed loops without a deadline, the accuracy pass, "
                   "the scaling sweep or the examples")
    p.add_argument("--lift", choices=LIFTS, default="bilinear",
                   help="the model's lift: bilinear (the condensed Hessian varies with the plan) or "
                   "edmd (linear: a constant Hessian, which DAQP factorises once)")
    args = p.parse_args(argv)
    if args.load < 0:
        p.error(f"--load: must be >= 0, got {args.load}")
    if args.deadline_ms is not None and not args.deadline_ms > 0:
        p.error(f"--deadline-ms: must be > 0, got {args.deadline_ms}")
    if args.cpu is not None:
        if not hasattr(os, "sched_setaffinity"):
            p.error("--cpu needs os.sched_setaffinity (Linux)")
        if args.cpu not in os.sched_getaffinity(0):
            p.error(f"--cpu {args.cpu}: not one of this process's CPUs {sorted(os.sched_getaffinity(0))}")
    if args.examples_only and args.examples is None:
        args.examples = []
    if args.examples is not None and args.deadline_ms is None:
        p.error("--examples needs --deadline-ms")
    if args.deadline_only and (args.deadline_ms is None or args.json is None):
        p.error("--deadline-only needs --deadline-ms and --json (it writes only the deadline section)")
    args.json = args.json or str(RESULTS_DIR / "timing.json")
    if args.deadline_only and args.examples is not None:
        p.error("--deadline-only: the examples are run by --examples-only")
    unknown = [b for b in args.example_backends if b not in qp_solver_names()]
    if unknown:
        p.error(f"--example-backends: unknown {unknown}; known: {', '.join(qp_solver_names())}")
    q = args.quick
    args.steps = args.steps or (40 if q else 200)
    args.repeats = args.repeats or (1 if q else 3)
    args.accuracy_steps = args.accuracy_steps or (10 if q else 60)
    args.backends = args.backends or list(qp_solver_names())
    unknown = [b for b in args.backends if b not in qp_solver_names()]
    if unknown:
        p.error(f"--backends: unknown {unknown}; known: {', '.join(qp_solver_names())}")
    args.default = MPCSettings().solver
    if args.default not in args.backends:
        args.backends.insert(0, args.default)
    args.scaling_obstacles = args.scaling_obstacles or ([1, 10] if q else [1, 5, 10, 20, 50])
    args.scaling_horizons = args.scaling_horizons or ([10, 20] if q else [10, 20, 30])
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
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    pinned = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {"model": name or platform.machine(), "count": os.cpu_count(),
            "python": platform.python_version(), "load_average_1min_at_end": load,
            "affinity": pinned}


COMPILERS = {"cc", "gcc", "cc1", "clang", "as", "ld", "collect2"}


def pending_work() -> dict:
    """What else runs beside this process's main thread: its other live threads (a compiled
    function's background build is a non-daemon thread, ``kcpmpc.control.compiled``; ``builds``:
    the non-daemon ones), its child processes, and the C compiler processes on the machine
    (``compilers``, from /proc; None where there is none)."""
    main = threading.main_thread()
    others = [t for t in threading.enumerate() if t is not main and t.is_alive()]
    out: dict = {"threads": sorted(t.name for t in others),
                 "builds": sum(not t.daemon for t in others), "children": None, "compilers": None}
    proc = Path("/proc")
    if proc.is_dir():
        try:
            out["children"] = sum(len(f.read_text().split()) for f in proc.glob("self/task/*/children"))
        except OSError:
            pass
        n = 0
        for comm in proc.glob("[0-9]*/comm"):
            try:
                n += comm.read_text().strip() in COMPILERS
            except OSError:
                continue
        out["compilers"] = n
    return out


def wait_for_builds() -> float:
    """Join this process's non-daemon threads other than the main one (the background builds of
    compiled functions) so that no compiler runs beside a timed section; the seconds waited."""
    t0 = time.perf_counter()
    for t in threading.enumerate():
        if t is not threading.main_thread() and not t.daemon and t.is_alive():
            t.join()
    return time.perf_counter() - t0


def cpu_times(cpu) -> dict:
    """The cumulative busy and steal seconds of CPU ``cpu`` (/proc/stat; {} where unknown)."""
    if cpu is None:
        return {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith(f"cpu{cpu} "):
                    v = [int(a) for a in line.split()[1:]]
                    tick = os.sysconf("SC_CLK_TCK")
                    # user nice system idle iowait irq softirq steal
                    return {"busy": (v[0] + v[1] + v[2] + v[5] + v[6]) / tick, "steal": v[7] / tick}
    except (OSError, ValueError, IndexError):
        pass
    return {}


def section(record: dict, name: str, cpu, fn, *fn_args):
    """``fn(*fn_args)`` as a section of the run, recorded in ``record[name]``: what was pending at
    its start (``pending``: ``pending_work``; background builds are waited for first, ``waited_s``,
    and what is left is in ``pending_after_wait``), the load averages at its start and end, its
    wall and CPU seconds, and on the pinned CPU (``--cpu``) the busy seconds of every process
    and the hypervisor's steal: ``other_on_cpu_s``, the pinned CPU's busy time less this
    process's, is what competed with the section there (near 0 on a quiet machine)."""
    pending = pending_work()
    waited = wait_for_builds()
    entry: dict = {"pending": pending, "waited_s": waited, "pending_after_wait": pending_work(),
                   "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
    c0, t0, p0 = cpu_times(cpu), time.perf_counter(), time.process_time()
    result = fn(*fn_args)
    c1, wall, own = cpu_times(cpu), time.perf_counter() - t0, time.process_time() - p0
    entry.update({"wall_s": wall, "cpu_s": own,
                  "load_average_at_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None})
    if c0 and c1:
        busy = c1["busy"] - c0["busy"]
        entry.update({"pinned_cpu": cpu, "pinned_cpu_busy_s": busy, "other_on_cpu_s": busy - own,
                      "steal_s": c1["steal"] - c0["steal"]})
    record[name] = entry
    print(f"section {name}: {wall:.0f} s wall, {own:.0f} s CPU; pending at its start {pending}"
          + (f"; other processes on CPU {cpu}: {entry['other_on_cpu_s']:.1f} s" if "other_on_cpu_s" in entry else ""))
    return result


def stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"median_ms": math.nan, "p95_ms": math.nan, "p99_ms": math.nan, "p999_ms": math.nan,
                "max_ms": math.nan}
    return {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)),
            "p99_ms": float(np.percentile(v, 99)), "p999_ms": float(np.percentile(v, 99.9)),
            "max_ms": float(v.max())}


def _busy() -> None:  # a competing CPU-bound process (--load), free to run on every CPU
    if hasattr(os, "sched_setaffinity"):  # not the benchmark's pinned one only (--cpu)
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    x = 0
    while True:
        x = (x * 1103515245 + 12345) % 2147483648


def step_parts(timings, steps) -> dict:
    """Per whole control step (arrays over the steps), on the clock the deadline counts on
    (``ControlStep.timing`` of ``MPCController.step``): ``reference``, the time before the MPC
    step (``mpc_start``: the reference generator's call and the controller's own work before
    it); the MPC step's setup (``setup_ms``: before the solver is entered, or before the fallback
    where no solve ran) and solve (``solve_ms``); ``finish``, everything after the solve or
    instead of it up to where the deadline is judged (the answer check and the plan's read-out,
    or the fallback, and the controller's bookkeeping: the whole step less the other three); and
    ``whole``, the whole step (``step``)."""
    ref = np.array([t["mpc_start"] for t in timings], dtype=float)
    whole = np.array([t["step"] for t in timings], dtype=float)
    setup = np.array([s.setup_ms for s in steps], dtype=float)
    solve = np.array([s.solve_ms for s in steps], dtype=float)
    return {"reference": ref, "setup": setup, "solve": solve,
            "finish": np.maximum(whole - ref - setup - solve, 0.0), "whole": whole}


def overshoot_bound(timings, steps, deadline_ms, nlp: bool = False) -> dict:
    """The documented overshoot bound (docs/guide/safety.md, "Overshoot bound") computed per
    whole step and checked against the measured overshoot max(whole - D, 0). The bound is the sum
    of

    * the time before the MPC step beyond D, max(reference - D, 0) (``reference``:
      ``step_parts``);
    * the part of the MPC's setup beyond D (a setup is not interrupted; the step checks the
      budget before its setup and before the solve), min(max(reference + setup - D, 0), setup);
    * what follows the solve or replaces it (``finish``): the plan's read-out, or the fallback's
      own time (``MPCStep.parts_ms["fallback"]``), and the controller's bookkeeping after it;
    * for the NLP only (``nlp``): IPOPT's wall-time limit is D from the start of its solve, so
      its solve may end the time before it (reference + setup) beyond D, plus one iteration
      (the step's mean, ``solve_ms / iterations``).

    The solve itself has no term: a QP's cap is what is left of the budget less the fallback's
    reserve (``MPCSettings.deadline_ms``), so the bound holds while a capped solve's overrun of
    its cap stays within that reserve, and a step exceeds it exactly when its solve ended beyond
    D. ``over_bound`` counts those steps (0: the bound holds); ``excess_max_ms`` is the largest
    overshoot beyond the bound (<= 0 when it holds); the terms' largest values are the bound's
    figures for the run."""
    p, D = step_parts(timings, steps), float(deadline_ms)
    ref_late = np.maximum(p["reference"] - D, 0.0)
    setup_late = np.minimum(np.maximum(p["reference"] + p["setup"] - D, 0.0), p["setup"])
    bound = ref_late + setup_late + p["finish"]
    if nlp:
        per_iteration = np.array([s.solve_ms / s.iterations if s.iterations else 0.0 for s in steps])
        bound = bound + np.where(p["solve"] > 0, p["reference"] + p["setup"] + per_iteration, 0.0)
    overshoot = np.maximum(p["whole"] - D, 0.0)
    excess = overshoot - bound
    solve_late = np.maximum(p["reference"] + p["setup"] + p["solve"] - D, 0.0) * (p["solve"] > 0)
    top = lambda v: float(v.max(initial=0.0))
    return {"over_bound": int((excess > 1e-6).sum()), "overshoot_max_ms": top(overshoot),
            "bound_max_ms": top(bound), "excess_max_ms": float(excess.max(initial=-math.inf))
            if excess.size else math.nan,
            "terms_max_ms": {"reference_late": top(ref_late), "setup_late": top(setup_late),
                             "finish": top(p["finish"]), "setup": top(p["setup"])},
            "solve_late_max_ms": top(solve_late), "solve_late_steps": int((solve_late > 1e-6).sum())}


def late_parts(timings, causes_, steps, deadline_ms, nlp: bool = False) -> dict:
    """The two sources of a whole step's overshoot beyond ``deadline_ms``: the time before the
    MPC step beyond it (the reference generator's call and the controller's work before it), and
    the rest of the step beyond the later of the deadline and the MPC step's start (largest of
    each); the fallback's own time; the fallbacks by kind; the documented bound checked per step
    (``bound``: ``overshoot_bound``); the steps beyond the deadline and whether each is a counted
    miss (``late``: ``late_steps``, with ``causes_`` the steps' ``ControlStep.deadline_cause``)."""
    p = step_parts(timings, steps)
    ref, whole = p["reference"], p["whole"]
    fb = [s.parts_ms["fallback"] for s in steps if "fallback" in s.parts_ms]
    kinds: dict = {}
    for s in steps:
        if s.failed:
            kinds[str(s.fallback)] = kinds.get(str(s.fallback), 0) + 1
    return {"reference_late_max_ms": float(np.maximum(ref - deadline_ms, 0.0).max(initial=0.0)),
            "mpc_late_max_ms": float(np.maximum(whole - np.maximum(ref, deadline_ms), 0.0)
                                     .max(initial=0.0)),
            "fallback_ms": stats(fb) if fb else None, "fallbacks": dict(sorted(kinds.items())),
            "bound": overshoot_bound(timings, steps, deadline_ms, nlp),
            "late": late_steps(whole, causes_, deadline_ms)}


def late_steps(whole, causes_, deadline_ms) -> dict:
    """The whole steps beyond the deadline (``steps``), those of them the closed loop counted as
    deadline misses (a ``ControlStep.deadline_cause``), by cause, and those it did not
    (``uncounted``: 0 when every step beyond the deadline is a counted miss)."""
    over = np.asarray(whole, dtype=float) > deadline_ms
    by: dict = {}
    for o, c in zip(over, causes_):
        if o and c is not None:
            by[c] = by.get(c, 0) + 1
    return {"steps": int(over.sum()), "counted": int(sum(by.values())),
            "uncounted": int(sum(bool(o) and c is None for o, c in zip(over, causes_))),
            "causes": dict(sorted(by.items()))}


def whole_steps(runs, keys, deadline_ms=None) -> dict:
    """Per controller: the whole control step's (reference + MPC) statistics pooled over every
    scenario and repeat, with the deadline misses and failures, the MPC step's own statistics
    (``mpc``), and with a deadline how far the MPC step and the whole step went beyond it (the
    largest overshoot, and how many steps did), and whether every run reached every target."""
    out = {}
    for key in keys:
        steps = [s for (_, k), rs in runs.items() if k == key for run in rs for s in run["steps"]]
        timings = [t for (_, k), rs in runs.items() if k == key for run in rs for t in run["timing"]]
        step_causes = [c for (_, k), rs in runs.items() if k == key for run in rs for c in run["causes"]]
        whole = np.array([t["step"] for t in timings])
        mpc = np.array([s.total_ms for s in steps])
        results = [run["result"] for (_, k), rs in runs.items() if k == key for run in rs]
        out[key] = {**stats(whole), "n_steps": len(steps), "mpc": stats(mpc),
                    "deadline_misses": int(sum(int(r.deadline_misses) for r in results)),
                    "deadline_causes": causes(step_causes),
                    "failures": int(sum(s.failed for s in steps)),
                    "reached_all_runs": int(sum(bool(r.reached_all) for r in results)),
                    "runs": len(results),
                    "collision_steps": int(sum(int(r.collision_steps) for r in results))}
        if deadline_ms is not None and len(steps):
            out[key].update({
                "mpc_over_deadline": int((mpc > deadline_ms).sum()),
                "mpc_overshoot_max_ms": float(max(mpc.max() - deadline_ms, 0.0)),
                "step_over_deadline": int((whole > deadline_ms).sum()),
                "step_overshoot_max_ms": float(max(whole.max() - deadline_ms, 0.0)),
                **late_parts(timings, step_causes, steps, deadline_ms, nlp=key == "nlp")})
    return out


def causes(step_causes) -> dict:
    """The deadline misses by cause (``ControlStep.deadline_cause``: reference, setup, solve,
    finish; None: no miss)."""
    out: dict = {}
    for c in step_causes:
        if c is not None:
            out[c] = out.get(c, 0) + 1
    return dict(sorted(out.items()))


def deadline_examples(args) -> dict:
    """Every shipped example (or ``--examples``) with ``rg`` on each of ``--example-backends``
    at ``--deadline-ms``, compiled as the closed loops are: per example and back-end whether it
    reached every target, collision steps, steps, misses by cause, the whole step's median and
    largest time and how many whole steps went beyond the deadline."""
    from kcpmpc.world.scenario import list_examples
    names = args.examples or list_examples()
    rows = []
    for name in tqdm(names, desc="examples at the deadline"):
        sc = load_scenario(example_path(name))
        model = train_model(sc, args.seed, args.lift)
        for b in args.example_backends:
            settings = MPCSettings(solver=b, compile=bool(args.compile), deadline_ms=args.deadline_ms)
            rec = Recorder(make_controller("rg", sc, model, args.delta, settings))
            res = run_scenario(sc, model, "rg", args.delta, seed=args.seed,
                               controller_objects=rec.controller)
            whole = np.array([t["step"] for t in rec.timing])
            late = late_parts(rec.timing, rec.causes, rec.steps, args.deadline_ms)
            rows.append({"example": name, "backend": b, "reached_all": bool(res.reached_all),
                         "termination": res.termination, "collision_steps": int(res.collision_steps),
                         "steps": int(res.steps), "deadline_misses": int(res.deadline_misses),
                         "deadline_causes": causes(rec.causes),
                         "step_median_ms": float(np.median(whole)) if whole.size else math.nan,
                         "step_max_ms": float(whole.max(initial=0.0)),
                         "step_over_deadline": int((whole > args.deadline_ms).sum()),
                         "step_over_bound": late["bound"]["over_bound"],
                         "step_over_deadline_uncounted": late["late"]["uncounted"], **late})
    per = {b: [r for r in rows if r["backend"] == b] for b in args.example_backends}
    return {"deadline_ms": args.deadline_ms, "backends": list(args.example_backends), "rows": rows,
            "examples": len(names),
            "summary": {b: {"reached_all": int(sum(r["reached_all"] for r in rs)),
                            "collision_steps": int(sum(r["collision_steps"] for r in rs)),
                            "deadline_misses": int(sum(r["deadline_misses"] for r in rs)),
                            "step_over_deadline": int(sum(r["step_over_deadline"] for r in rs)),
                            "step_over_bound": int(sum(r["step_over_bound"] for r in rs)),
                            "step_over_deadline_uncounted": int(sum(r["step_over_deadline_uncounted"]
                                                                    for r in rs)),
                            "step_max_ms": float(max(r["step_max_ms"] for r in rs)),
                            "overshoot_max_ms": float(max(r["bound"]["overshoot_max_ms"] for r in rs)),
                            "bound_max_ms": float(max(r["bound"]["bound_max_ms"] for r in rs))}
                        for b, rs in per.items() if rs}}


GOALS = {"mpc_step_median_ms": ("<=", 0.1), "nlp_over_mpc_step": (">=", 35.0),
         "control_step_median_ms": ("<=", 0.25), "control_step_p99_ms": ("<=", 0.6)}


def goals(out, args) -> dict:
    """Issue 25's quiet, pinned goals against this run's default back-end (``qp``, compiled with
    ``--compile``): its MPC step's median, the NLP's median over it, the whole control step's
    median and p99 (no deadline). ``met`` is only the comparison: whether the machine was quiet
    and the run pinned is in ``cpu``."""
    values = {"mpc_step_median_ms": out["qp"]["median_ms"], "nlp_over_mpc_step": out["speedup_median"],
              "control_step_median_ms": out["qp"]["step"]["median_ms"],
              "control_step_p99_ms": out["qp"]["step"]["p99_ms"]}
    return {k: {"value": float(v), "goal": GOALS[k][1], "sense": GOALS[k][0],
                "met": bool(v <= GOALS[k][1] if GOALS[k][0] == "<=" else v >= GOALS[k][1]),
                "backend": args.default, "compiled": bool(args.compile)} for k, v in values.items()}


def loaded(args, deadline_ms=None) -> dict:
    """The closed loops again beside ``args.load`` busy processes."""
    import multiprocessing as mp
    procs = [mp.Process(target=_busy, daemon=True) for _ in range(args.load)]
    for proc in procs:
        proc.start()
    try:
        _, runs = closed_loop(args, deadline_ms)
    finally:
        for proc in procs:
            proc.terminate()
            proc.join()
    return runs


class Recorder:
    """Records every step of an ``MPCController`` (``controller``): its ``ControlStep``'s timing
    and deadline cause (``step``, an instance attribute, wrapped), the MPC's step (``mpc.step``
    wrapped) and the reference generator's calls (the controller's ``reference`` replaced by
    this recorder, which calls it)."""

    def __init__(self, controller):
        self.controller, self.mpc, self.reference = controller, controller.mpc, controller.reference
        self._step, self._control = self.mpc.step, controller.step
        self.mpc.step, controller.step, controller.reference = self._record_step, self._record_control, self
        self.clear()

    def clear(self):
        self.steps, self.reference_ms, self.replans, self.timing, self.causes = [], [], [], [], []

    def _record_step(self, x, waypoint, t, obstacles=None, **kw):
        s = self._step(x, waypoint, t, obstacles=obstacles, **kw)
        self.steps.append(s)
        return s

    def _record_control(self, observation):
        c = self._control(observation)
        self.timing.append(dict(c.timing))
        self.causes.append(c.deadline_cause)
        return c

    def reset(self):
        if hasattr(self.reference, "reset"):
            self.reference.reset()

    def __call__(self, *args, **kw):
        before = getattr(self.reference, "n_replans_", 0)
        t0 = time.perf_counter()
        w = self.reference(*args, **kw)
        self.reference_ms.append(1e3 * (time.perf_counter() - t0))
        self.replans.append(getattr(self.reference, "n_replans_", 0) > before)
        return w


def train_model(scenario, seed: int, lift: str = "bilinear"):
    d = scenario.disturbance
    data = collect_random(scenario.system, 100, 50, seed=seed, process_std=d.process_std,
                          input_std=d.input_std)
    return make_model(lift, scenario.system, LIFT_DIM, seed=seed).fit_trajectories(data)


def controllers(args, deadline_ms=None) -> dict:
    """name -> (controller, settings): every back-end under ``rg``, and the NLP."""
    base = MPCSettings(horizon=args.horizon, compile=bool(args.compile), deadline_ms=deadline_ms)
    out = {b: ("rg", dataclasses.replace(base, solver=b)) for b in args.backends}
    out["nlp"] = ("nlp", base)
    if args.compile:
        out[VM] = ("rg", dataclasses.replace(base, solver=args.default, compile=False))
    return out


def closed_loop(args, deadline_ms=None):
    ctrl_specs = controllers(args, deadline_ms)
    setups = []
    for name in SCENARIOS:
        sc = load_scenario(example_path(name))
        model = train_model(sc, args.seed, args.lift)
        ctrls = {}
        for key, (ctrl, settings) in ctrl_specs.items():
            ctrls[key] = Recorder(make_controller(ctrl, sc, model, args.delta, settings))
        setups.append((name, sc, model, ctrls))
    # a short untimed warm-up of every controller (first calls allocate, load MUMPS, etc.)
    for name, sc, model, ctrls in setups:
        for key, rec in ctrls.items():
            run_scenario(sc, model, ctrl_specs[key][0], args.delta, seed=args.seed, max_steps=5,
                         controller_objects=rec.controller)
            rec.clear()
    keys = list(ctrl_specs)
    runs = {(name, key): [] for name, *_ in setups for key in keys}
    order = [(r, s, keys[(i + r + s) % len(keys)]) for r in range(args.repeats)
             for s in range(len(setups)) for i in range(len(keys))]
    # with a deadline: to the scenario's own step limit (reaching every target as the example would)
    max_steps = args.steps if deadline_ms is None or args.quick else None
    for r, s, key in tqdm(order, desc="closed-loop runs"):
        name, sc, model, ctrls = setups[s]
        rec = ctrls[key]
        rec.clear()
        res = run_scenario(sc, model, ctrl_specs[key][0], args.delta, seed=args.seed + r,
                           max_steps=max_steps, controller_objects=rec.controller)
        runs[(name, key)].append({"steps": list(rec.steps), "reference_ms": list(rec.reference_ms),
                                  "replans": list(rec.replans), "timing": list(rec.timing),
                                  "causes": list(rec.causes), "result": res})
    return setups, runs


def accuracy(args, setups) -> dict:
    """Largest |u_0 - u_0*| per back-end over the runs, u_0* from IPOPT on the same QP data."""
    out = {}
    for b in tqdm(args.backends, desc="accuracy"):
        worst = 0.0
        for name, sc, model, _ in setups:
            # one QP per step (no standstill probe), so that qp_data is the QP the step solves
            made = make_controller("rg", sc, model, args.delta,
                                   MPCSettings(horizon=args.horizon, solver=b, standstill_iterations=0,
                                               compile=False))  # untimed
            mpc, ref = made.mpc, made.reference
            step = mpc.step
            diffs = []

            def checked(x, waypoint, t, obstacles=None, mpc=mpc, step=step, diffs=diffs, **kw):
                data = mpc.qp_data(x, waypoint, t, obstacles)
                s = step(x, waypoint, t, obstacles=obstacles, **kw)
                w_star = reference_solution(*data)
                if not s.failed and w_star is not None:
                    diffs.append(float(np.max(np.abs(s.inputs[0] - w_star[:mpc.m]))))
                return s

            mpc.step = checked
            run_scenario(sc, model, "rg", args.delta, seed=args.seed, max_steps=args.accuracy_steps,
                         controller_objects=(mpc, ref))
            worst = max([worst] + diffs)
        out[b] = worst
    return out


def whole_step_parts(timings, replans) -> dict:
    """The whole control step split on the controller's clock (``ControlStep.timing``), each
    part's statistics: ``reference`` (the reference generator's call), ``before_reference`` (the
    controller's work before it: the forecaster), ``mpc`` (the MPC step's own ``total_ms``: its
    setup, solve and plan read-out) and ``bookkeeping`` (the rest: the MPC step's work outside
    its own clock and the controller's after it); and the whole step on the steps whose
    reference call replanned and on the others (``step_replans``, ``step_between_replans``;
    when every step called the reference once)."""
    if not len(timings):
        return {}
    t = {k: np.array([x[k] for x in timings], dtype=float) for k in ("reference", "mpc_start", "total", "step")}
    out = {"reference": stats(t["reference"]), "before_reference": stats(t["mpc_start"] - t["reference"]),
           "mpc": stats(t["total"]), "bookkeeping": stats(t["step"] - t["mpc_start"] - t["total"])}
    replans = np.asarray(replans, dtype=bool)
    if len(replans) == len(timings):
        out["step_replans"] = stats(t["step"][replans])
        out["step_between_replans"] = stats(t["step"][~replans])
    return out


def _summary(steps, reference_ms, replans, timings, results=None) -> dict:
    solved = [s for s in steps if not s.failed]
    ref_ms, replans = np.asarray(reference_ms, dtype=float), np.asarray(replans, dtype=bool)
    out = {**stats([s.setup_ms + s.solve_ms for s in steps]),
           "total": stats([s.total_ms for s in steps]),
           "setup": stats([s.setup_ms for s in steps]),
           "solve": stats([s.solve_ms for s in steps]),
           "reference": {**stats(ref_ms), "replan_fraction": float(replans.mean()) if replans.size else math.nan,
                         "replans": stats(ref_ms[replans]), "between_replans": stats(ref_ms[~replans])},
           "step": stats([t["step"] for t in timings]),  # the whole step, the controller's clock
           "whole_step_parts": whole_step_parts(timings, replans),
           "parts_median_ms": {k: float(np.median([s.parts_ms[k] for s in solved])) if solved
                               else math.nan for k in PARTS},
           "iterations_median": float(np.median([s.iterations for s in solved])) if solved else math.nan,
           "iterations_max": int(max((s.iterations for s in solved), default=0)),
           "n_steps": len(steps), "failures": int(sum(s.failed for s in steps)),
           "slack_active_steps": int(sum(s.slack_active for s in steps))}
    if results is not None:
        out.update({"reached_all": [bool(r.reached_all) for r in results],
                    "collision_steps": [int(r.collision_steps) for r in results],
                    "min_clearance": [float(r.min_clearance) for r in results]})
    return out


def summarize(args, setups, runs) -> dict:
    keys = list(args.backends) + ["nlp"] + ([VM] if args.compile else [])
    out = {"per_scenario": {}}
    pooled = {key: ([], [], [], []) for key in keys}
    for name, *_ in setups:
        per = {}
        for key in keys:
            steps = [s for run in runs[(name, key)] for s in run["steps"]]
            ref_ms = [v for run in runs[(name, key)] for v in run["reference_ms"]]
            replans = [v for run in runs[(name, key)] for v in run["replans"]]
            timings = [t for run in runs[(name, key)] for t in run["timing"]]
            per[key] = _summary(steps, ref_ms, replans, timings, [run["result"] for run in runs[(name, key)]])
            for pool, part in zip(pooled[key], (steps, ref_ms, replans, timings)):
                pool.extend(part)
        per["qp"] = per[args.default]
        per["speedup_median"] = per["nlp"]["median_ms"] / per["qp"]["median_ms"]
        out["per_scenario"][name] = per
    every = {key: _summary(*pooled[key]) for key in keys}
    out["backends"] = {b: every[b] for b in args.backends}
    out["qp_solver"] = args.default
    out["qp"] = every[args.default]
    out["nlp"] = every["nlp"]
    if args.compile:
        out[VM] = every[VM]
        out[VM]["speedup_median"] = out["nlp"]["median_ms"] / out[VM]["median_ms"]
    out["step"] = {k: out["qp"]["step"][k] for k in ("median_ms", "p95_ms", "p99_ms")}
    for b, d in out["backends"].items():
        d["speedup_median"] = out["nlp"]["median_ms"] / d["median_ms"]
    out["speedup_median"] = out["nlp"]["median_ms"] / out["qp"]["median_ms"]
    out["speedup_p95"] = out["nlp"]["p95_ms"] / out["qp"]["p95_ms"]
    out["n_steps"] = sum(len(pooled[k][0]) for k in keys)
    out["horizon"] = args.horizon
    out["lift_dim"] = LIFT_DIM
    out["delta"] = args.delta
    out["ipopt_iterations_median"] = out["nlp"]["iterations_median"]
    out["qp_iterations_median"] = out["qp"]["iterations_median"]
    if "osqp" in out["backends"]:
        out["osqp_iterations_median"] = out["backends"]["osqp"]["iterations_median"]
    out["reference_ms"] = out["qp"]["reference"]
    out["_samples"] = {key: [s.setup_ms + s.solve_ms for s in pooled[key][0]] for key in keys}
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
    """Every back-end on every (obstacles, horizon) of the grid, the same fields."""
    rng = np.random.default_rng(args.seed)
    start, target = np.array([-2.0, 0.0]), np.array([2.0, 0.0])
    ws = Workspace([-3.0, -3.0], [3.0, 3.0])
    fields = {n: random_circles(rng, n, start, target) for n in args.scaling_obstacles}
    grid = [(b, n, N) for b in args.backends for n in args.scaling_obstacles
            for N in args.scaling_horizons]
    rows = []
    for b, n, N in tqdm(grid, desc="QP scaling"):
        t0 = time.perf_counter()
        mpc = MPC(model, system, fields[n], ws, radius=0.0, delta=args.delta,
                  settings=MPCSettings(horizon=N, solver=b, compile=False))
        build_s = time.perf_counter() - t0
        x = np.array([start[0], start[1], 0.0])
        ms, iters, failures = [], [], 0
        for k in range(args.scaling_steps):
            s = mpc.step(x, target, k * system.dt)
            ms.append(s.setup_ms + s.solve_ms)
            iters.append(s.iterations)
            failures += s.failed
            x = system.step(x, s.u)
        rows.append({"backend": b, "obstacles": n, "horizon": N, **stats(ms[1:] or ms),
                     "iterations_median": float(np.median(iters)), "failures": int(failures),
                     "build_s": build_s, "n_steps": len(ms)})
    return {"rows": rows, "backends": list(args.backends), "obstacles": list(args.scaling_obstacles),
            "horizons": list(args.scaling_horizons), "steps": args.scaling_steps,
            "obstacle_slots": MPCSettings().obstacle_slots}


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
          f"Delta = {out['delta']}, CPU: {out['cpu']['model']} ({out['cpu']['count']} cores, "
          f"load {out['cpu']['load_average_1min_at_end']})")
    rows = []
    vm = [(f"{out['qp_solver']} (vm)", out[VM])] if VM in out else []
    for key, d in list(out["backends"].items()) + vm + [("nlp", out["nlp"])]:
        rows.append({"solver": key + (" (default)" if key == out["qp_solver"] else ""),
                     "steps": d["n_steps"], "median": d["median_ms"], "p95": d["p95_ms"],
                     "p99": d["p99_ms"], "max": d["max_ms"], "iters": d["iterations_median"],
                     "step_median": d["step"]["median_ms"], "step_p99": d["step"]["p99_ms"],
                     "nlp/this": out["nlp"]["median_ms"] / d["median_ms"],
                     "max_du0": out["first_input_max_diff"].get(key, math.nan)})
    table(rows, ["solver", "steps", "median", "p95", "p99", "max", "iters", "step_median",
                 "step_p99", "nlp/this", "max_du0"])
    print("\nparts of the default back-end's step (median ms): " +
          ", ".join(f"{k} {v:.3g}" for k, v in out["qp"]["parts_median_ms"].items()) +
          f"; reference generator {out['qp']['reference']['median_ms']:.3g} "
          f"(p95 {out['qp']['reference']['p95_ms']:.3g}; between replans median "
          f"{out['qp']['reference']['between_replans']['median_ms']:.3g}, replans "
          f"({100 * out['qp']['reference']['replan_fraction']:.0f} % of the calls) median "
          f"{out['qp']['reference']['replans']['median_ms']:.3g} p95 "
          f"{out['qp']['reference']['replans']['p95_ms']:.3g})")
    parts = out["qp"]["whole_step_parts"]
    if parts:
        print("whole control step's parts (median / p99 ms): " +
              ", ".join(f"{k} {parts[k]['median_ms']:.3g} / {parts[k]['p99_ms']:.3g}"
                        for k in ("before_reference", "reference", "mpc", "bookkeeping")) +
              ("; the whole step on replan steps " + f"{parts['step_replans']['median_ms']:.3g} / "
               f"{parts['step_replans']['p99_ms']:.3g}, on the others "
               f"{parts['step_between_replans']['median_ms']:.3g} / {parts['step_between_replans']['p99_ms']:.3g}"
               if "step_replans" in parts else ""))
    print(f"functions {'compiled to C' if out['settings']['compiled'] else 'on CasADi VM'}")
    print("\nQP scaling (CasADi VM): step ms (setup + solve), median / p99")
    sc = out["scaling"]
    by = {(r["backend"], r["obstacles"], r["horizon"]): r for r in sc["rows"]}
    rows = [{"backend": b, "obstacles": n,
             **{f"N={N}": f"{by[(b, n, N)]['median_ms']:.3g} / {by[(b, n, N)]['p99_ms']:.3g}"
                for N in sc["horizons"]}} for b in sc["backends"] for n in sc["obstacles"]]
    table(rows, ["backend", "obstacles"] + [f"N={N}" for N in sc["horizons"]])
    if "load" in out:
        ld = out["load"]
        print(f"\nwhole control step, quiet vs {ld['competing_processes']} competing processes "
              f"(deadline {ld['deadline_ms']} ms): median / p99 / p99.9 / max ms, misses")
        fmt = lambda d: (f"{d['median_ms']:.3g} / {d['p99_ms']:.3g} / {d['p999_ms']:.3g} / "
                         f"{d['max_ms']:.3g}, {d['deadline_misses']}")
        table([{"controller": k, "quiet": fmt(ld["quiet"][k]), "loaded": fmt(ld["loaded"][k])}
               for k in ld["quiet"]], ["controller", "quiet", "loaded"])
    print("\ngoals (quiet, pinned): " + ", ".join(
        f"{k} {g['value']:.3g} {g['sense']} {g['goal']:g}: {'met' if g['met'] else 'not met'}"
        for k, g in out["goals"].items()))
    print_deadline(out)


def print_deadline(out) -> None:
    dl = out.get("deadline", {})
    for label in ("quiet", "loaded"):
        if label not in dl:
            continue
        part = dl[label]
        print(f"\n{label}: deadline {out['settings']['deadline_ms']} ms: steps over it (MPC step / whole step), "
              f"largest overshoot ms, its parts (reference late / MPC late), the fallback's max ms, "
              f"deadline misses, runs reaching every target, collision steps")
        table([{"controller": k, "over": f"{d.get('mpc_over_deadline')} / {d.get('step_over_deadline')}",
                "overshoot": f"{d.get('mpc_overshoot_max_ms', math.nan):.3g} / "
                             f"{d.get('step_overshoot_max_ms', math.nan):.3g}",
                "parts": f"{d.get('reference_late_max_ms', math.nan):.3g} / "
                         f"{d.get('mpc_late_max_ms', math.nan):.3g}",
                "fallback": f"{(d.get('fallback_ms') or {}).get('max_ms', math.nan):.3g}",
                "over bound": f"{d['bound']['over_bound']} (bound {d['bound']['bound_max_ms']:.3g})"
                if "bound" in d else "",
                "misses": f"{d['deadline_misses']} {d['deadline_causes'] or ''}",
                "uncounted": (d.get("late") or {}).get("uncounted", ""),
                "reached": f"{d['reached_all_runs']}/{d['runs']}", "collisions": d["collision_steps"]}
               for k, d in part.items()],
              ["controller", "over", "overshoot", "parts", "fallback", "over bound", "misses",
               "uncounted", "reached", "collisions"])


def print_examples(ex) -> None:
    print(f"\nevery example at the {ex['deadline_ms']} ms deadline (rg): reached, misses by cause, "
          f"whole step median / max ms, whole steps over the deadline / over it plus the "
          f"documented bound, overshoot parts (reference late / MPC late ms), the largest bound "
          f"and the fallback's largest own time (ms), fallbacks by kind")
    table([{"example": r["example"], "backend": r["backend"],
            "reached": "yes" if r["reached_all"] else f"no ({r['termination']})",
            "collisions": r["collision_steps"], "steps": r["steps"],
            "misses": f"{r['deadline_misses']} {r['deadline_causes'] or ''}",
            "step": f"{r['step_median_ms']:.3g} / {r['step_max_ms']:.3g}",
            "over": f"{r['step_over_deadline']} / {r['step_over_bound']}",
            "late": f"{r['reference_late_max_ms']:.3g} / {r['mpc_late_max_ms']:.3g}",
            "bound": f"{r['bound']['bound_max_ms']:.3g}",
            "fallback": f"{(r['fallback_ms'] or {}).get('max_ms', math.nan):.3g}",
            "fallbacks": r["fallbacks"] or ""} for r in ex["rows"]],
          ["example", "backend", "reached", "collisions", "steps", "misses", "step", "over", "late",
           "bound", "fallback", "fallbacks"])
    for b, d in ex["summary"].items():
        print(f"{b}: {d['reached_all']} of {ex['examples']} reached every target, "
              f"{d['collision_steps']} collision steps, {d['deadline_misses']} misses, "
              f"{d['step_over_deadline']} whole steps over the deadline "
              f"({d['step_over_deadline_uncounted']} of them not counted as misses), "
              f"{d['step_over_bound']} over it plus the bound; largest whole step {d['step_max_ms']:.3g} ms")


def figure(out, samples, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    lo = max(min(min(v) for v in samples.values() if v), 1e-3)
    hi = max(max(v) for v in samples.values() if v)
    bins = np.logspace(np.log10(lo), np.log10(hi), 50)
    for key, v in samples.items():
        median = (out[key] if key in ("nlp", VM) else out["backends"][key])["median_ms"]
        label = f"{out['qp_solver']} (vm)" if key == VM else key
        ax1.hist(v, bins=bins, alpha=0.5, label=f"{label} (median {median:.2f} ms)")
    ax1.set_xscale("log")
    ax1.set_xlabel("MPC step time (setup + solve) [ms]")
    ax1.set_ylabel("steps")
    ax1.set_title(f"N = {out['horizon']}: NLP / {out['qp_solver']} = {out['speedup_median']:.0f}x (median)")
    ax1.legend(fontsize=8)
    sc = out["scaling"]
    n_mid = sc["obstacles"][len(sc["obstacles"]) // 2]
    for b in sc["backends"]:
        rows = [r for r in sc["rows"] if r["backend"] == b and r["obstacles"] == n_mid]
        ax2.plot([r["horizon"] for r in rows], [r["median_ms"] for r in rows], "o-", label=b)
    ax2.set_xlabel("horizon N")
    ax2.set_ylabel("median QP step [ms]")
    ax2.set_yscale("log")
    ax2.set_title(f"scaling, {n_mid} obstacles")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def main(argv=None) -> dict:
    args = parse_args(argv)
    load_at_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    logging.getLogger("kcpmpc").setLevel(logging.ERROR)  # per-step reference/fallback warnings
    command = "python benchmarks/timing.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.examples_only:
        return run_examples(args, load_at_start, command, {})
    sections: dict = {}
    out: dict = {"sections": sections, "complete": False}
    settings = {"steps": args.steps, "repeats": args.repeats, "seed": args.seed,
                "scenarios": list(SCENARIOS), "model": f"{args.lift}, dim {LIFT_DIM}, trained "
                "on 100 x 50 random-excitation steps",
                "mpc": {k: v for k, v in MPCSettings(horizon=args.horizon).__dict__.items()},
                "backends": list(args.backends), "compiled": bool(args.compile),
                "load": args.load, "deadline_ms": args.deadline_ms, "command": command}

    def write(done: bool = False) -> None:  # every section's results as it finishes (atomic)
        out.update(complete=done, settings=settings,
                   cpu={**cpu_info(), "load_average_at_start": load_at_start})
        write_json(args.json, {k: v for k, v in out.items() if not k.startswith("_")})

    if args.deadline_only:  # the deadline section alone (quiet, and loaded with --load)
        return deadline_only(args, out, settings, load_at_start)
    setups, runs = section(sections, "closed_loops", args.cpu, closed_loop, args)
    out.update(summarize(args, setups, runs))
    keys = list(controllers(args))
    out["goals"] = goals(out, args)
    write()
    if args.load:  # the same closed loops beside busy processes (no deadline)
        out["load"] = {"competing_processes": args.load, "deadline_ms": None,
                       "quiet": whole_steps(runs, keys),
                       "loaded": whole_steps(section(sections, "loaded", args.cpu, loaded, args), keys)}
        write()
    if args.deadline_ms is not None:  # the closed loops again, every controller with the deadline
        D = args.deadline_ms
        quiet = section(sections, "deadline_quiet", args.cpu, closed_loop, args, D)[1]
        out["deadline"] = {"deadline_ms": D, "quiet": whole_steps(quiet, keys, D)}
        write()
        if args.load:
            out["deadline"]["competing_processes"] = args.load
            out["deadline"]["loaded"] = whole_steps(
                section(sections, "deadline_loaded", args.cpu, loaded, args, D), keys, D)
            write()
    samples = out.pop("_samples")
    out["first_input_max_diff"] = section(sections, "accuracy", args.cpu, accuracy, args, setups)
    for b, d in out["backends"].items():
        d["first_input_max_diff"] = out["first_input_max_diff"][b]
    _, sc0, model0, _ = setups[0]
    out["scaling"] = section(sections, "scaling", args.cpu, scaling, args, model0, sc0.system)
    write()
    print_report(out)
    figure(out, samples, args.figure)
    if args.examples is not None:  # every shipped example at the deadline, last: its own JSON
        print_examples(run_examples(args, load_at_start, command, sections))
    write(done=True)
    return out


def deadline_only(args, out: dict, settings: dict, load_at_start) -> dict:
    """``--deadline-only``: the closed loops at ``--deadline-ms`` quiet (and beside the busy
    processes with ``--load``) as the full run's deadline section, written to ``--json`` with
    the sections' records, the settings and the machine's state."""
    keys, D = list(controllers(args)), args.deadline_ms
    quiet = section(out["sections"], "deadline_quiet", args.cpu, closed_loop, args, D)[1]
    out["deadline"] = {"deadline_ms": D, "quiet": whole_steps(quiet, keys, D)}
    if args.load:
        out["deadline"]["competing_processes"] = args.load
        out["deadline"]["loaded"] = whole_steps(
            section(out["sections"], "deadline_loaded", args.cpu, loaded, args, D), keys, D)
    out.update(complete=True, settings=settings, cpu={**cpu_info(), "load_average_at_start": load_at_start})
    write_json(args.json, out)
    print_deadline({**out, "settings": settings})
    return out


def run_examples(args, load_at_start, command, sections: dict) -> dict:
    """``deadline_examples`` as the section ``examples`` of ``sections``, with the machine's
    state, the section's record and the settings, written to ``--examples-json``."""
    out = section(sections, "examples", args.cpu, deadline_examples, args)
    out["section"] = sections["examples"]
    out["cpu"] = {**cpu_info(), "load_average_at_start": load_at_start}
    out["settings"] = {"seed": args.seed, "delta": args.delta, "compiled": bool(args.compile),
                       "lift": args.lift, "command": command}
    if args.examples_only:
        print_examples(out)
    write_json(args.examples_json, out)
    return out


if __name__ == "__main__":
    main()
