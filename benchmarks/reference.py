"""Per-call time of the reference generators, replans separately.

Every shipped example (``kcpmpc/examples``) and ``--random`` random unicycle tasks
(``kcpmpc.app.experiments.build_scenario``): a point follows the reference's waypoints at the
system's top speed (no MPC, no model: the reference alone, called every control period with the
obstacles' true motion and ``--delta``), until every target is reached or ``max_steps``.
``ReferenceGenerator`` on every scenario (``rg``), ``CarReference`` on the scenarios of a
car-like system (``car``: its heading the point's direction of motion). Per generator: the median
and p95 (p99) of every call, of the calls that replanned (``n_replans_`` grew), and their search alone
(``grid_search`` on the replan's grid, timed apart); with ``--budget-ms`` the replans get that
search budget (``ReferenceGenerator.budget_ms``) and the replans out of budget are counted.
``--clock cpu`` times each call by the thread's CPU time (``time.thread_time``) instead of the
wall clock: on a loaded machine the wall time counts the other processes' turns as well.
``--measured`` passes the obstacles as the control loop does: their snapshots at each step
(``kcpmpc.world.snapshot``: a moving obstacle a new object every step), queried at time 0.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from kcpmpc.app import experiments as C


def drive(scenario, car: bool, delta: float, budget_ms, clock: str = "wall", measured: bool = False) -> dict:
    from kcpmpc.planning import CarReference, ReferenceGenerator, car_reference_options
    from kcpmpc.world import snapshot

    options = car_reference_options(scenario.system) if car else None
    kw = {"workspace": scenario.workspace, "budget_ms": budget_ms}
    ref = CarReference(**options, **kw) if options is not None else ReferenceGenerator(**kw)
    pos = list(scenario.system.position_indices)
    p = np.asarray(scenario.start, dtype=float)[pos]
    hi = np.asarray(scenario.system.u_upper, dtype=float)
    speed = float(np.max(np.abs(hi[:1]))) if len(hi) else 1.0
    dt = scenario.dt
    heading = float(np.asarray(scenario.start, dtype=float)[scenario.system.heading_index]) \
        if options is not None and scenario.system.heading_index is not None else None
    now = time.thread_time if clock == "cpu" else time.perf_counter
    calls, replans, incomplete = [], [], 0
    targets = np.asarray(scenario.targets, dtype=float).reshape(-1, 2)
    k = 0
    for step in range(int(scenario.max_steps)):
        if k == len(targets):
            break
        before = ref.n_replans_
        extra = {} if heading is None else {"heading": heading}
        obstacles, t = scenario.obstacles, step * dt
        if measured:
            obstacles, t = [snapshot(o, t) for o in obstacles], 0.0
        t0 = now()
        w = ref(p, targets[k], obstacles, t, delta, scenario.agent_radius, **extra)
        ms = 1e3 * (now() - t0)
        calls.append(ms)
        if ref.n_replans_ > before:
            replans.append(ms)
            incomplete += not ref.replan_complete_
        d = w - p
        n = float(np.hypot(*d))
        if n > 1e-9:
            p = p + d * min(1.0, speed * dt / n)
            if heading is not None:
                heading = float(np.arctan2(d[1], d[0]))
        if np.hypot(*(p - targets[k])) <= scenario.tolerance:
            k += 1
    return {"scenario": scenario.name, "calls_ms": calls, "replans_ms": replans,
            "incomplete": incomplete, "reached": k == len(targets)}


def one(spec, delta, budget_ms, clock: str = "wall", measured: bool = False) -> list:
    C.quiet_logs()
    from kcpmpc.planning import car_reference_options

    scenario = C.build_scenario(spec)
    out = [dict(drive(scenario, False, delta, budget_ms, clock, measured), reference="rg")]
    if car_reference_options(scenario.system) is not None:
        out.append(dict(drive(scenario, True, delta, budget_ms, clock, measured), reference="car"))
    return out


def stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    if not len(v):
        return {"n": 0, "median": None, "p95": None, "p99": None, "max": None}
    return {"n": int(len(v)), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def main(argv=None) -> int:
    p = C.parser("reference", __doc__)
    p.add_argument("--random", type=int, default=10, help="random unicycle tasks (default 10)")
    p.add_argument("--delta", type=float, default=0.05, help="the margin Delta [m] (default 0.05)")
    p.add_argument("--budget-ms", type=float, default=None, help="the replans' search budget [ms]")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="time each call by the wall clock or by the thread's CPU time (default wall)")
    p.add_argument("--measured", action="store_true",
                   help="pass the obstacles' snapshots of every step, as the control loop does")
    args = C.finish_args(p, argv)
    C.quiet_logs()
    specs = C.scenario_specs(None, 2 if args.quick else args.random, args.seed)
    if args.quick:
        specs = specs[:3] + specs[-2:]
    runs = [r for rs in C.parallel_map(one, [(s, args.delta, args.budget_ms, args.clock, args.measured) for s in specs],
                                       jobs=args.jobs, desc="references") for r in rs]
    agg = {}
    for name in ("rg", "car"):
        mine = [r for r in runs if r["reference"] == name]
        if mine:
            agg[name] = {"scenarios": len(mine), "reached": sum(r["reached"] for r in mine),
                         "calls": stats([x for r in mine for x in r["calls_ms"]]),
                         "replans": stats([x for r in mine for x in r["replans_ms"]]),
                         "replans_out_of_budget": int(sum(r["incomplete"] for r in mine))}
    rows = [{"reference": k, "scenarios": a["scenarios"], "reached": a["reached"],
             "calls": a["calls"]["n"], "call_median_ms": a["calls"]["median"],
             "call_p95_ms": a["calls"]["p95"], "call_p99_ms": a["calls"]["p99"], "replans": a["replans"]["n"],
             "replan_median_ms": a["replans"]["median"], "replan_p95_ms": a["replans"]["p95"],
             "replan_max_ms": a["replans"]["max"], "out_of_budget": a["replans_out_of_budget"]}
            for k, a in agg.items()]
    C.print_table(rows, list(rows[0]))
    C.write_json(args.json, {"delta": args.delta, "budget_ms": args.budget_ms, "clock": args.clock, "measured": args.measured, "aggregate": agg,
                             "runs": [{k: v for k, v in r.items() if not k.endswith("_ms")} for r in runs],
                             "quick": args.quick})
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
