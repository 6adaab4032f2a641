"""Per-call CPU time of the car's reference (``CarReference``, Hybrid A*) on the shipped examples.

Every shipped example's task (its obstacles, workspace and targets) with the kinematic bicycle as
the robot (the example's start pose, heading included): a point follows the reference's waypoints
as in ``benchmarks/reference.py`` (``drive``: no MPC, no model, the reference alone, called every
control period with the obstacles' true motion and ``--delta``), its heading the direction of its
motion. Per call the thread's CPU time (``time.thread_time``). Reported: every call, and every call
but each task's first plan (which has no path to follow and searches to its end in the call that
starts it, as ``ReferenceGenerator``'s does): median, p95, p99 and max; the tasks reached.
``--search-per-call`` sets ``CarReference.search_per_call``.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from kcpmpc.app import experiments as C
from reference import drive, stats


def one(name: str, delta: float, search_per_call) -> dict:
    C.quiet_logs()
    import kcpmpc.planning as planning

    options = planning.car_reference.car_reference_options

    def with_setting(system):   # the options ``drive`` builds its CarReference from
        found = options(system)
        return None if found is None else {**found, "search_per_call": search_per_call}

    planning.car_reference_options = with_setting
    from kcpmpc.world import example_path, load_scenario
    from kcpmpc.world.systems import KinematicBicycle

    scenario = load_scenario(example_path(name))
    if scenario.system.name != "bicycle":
        bike = KinematicBicycle(dt=scenario.dt)
        start = np.zeros(bike.n_x)
        start[:3] = np.asarray(scenario.start, dtype=float)[:3]
        scenario = dataclasses.replace(scenario, system=bike, start=start)
    return dict(drive(scenario, True, delta, None, "cpu"), scenario=name)


def main(argv=None) -> int:
    p = C.parser("car_reference", __doc__)
    p.add_argument("--delta", type=float, default=0.05, help="the margin Delta [m] (default 0.05)")
    p.add_argument("--search-per-call", type=int, default=None,
                   help="CarReference.search_per_call (default: None, every search to its end)")
    args = C.finish_args(p, argv)
    C.quiet_logs()
    from kcpmpc.world import list_examples

    names = sorted(list_examples())[:4] if args.quick else sorted(list_examples())
    runs = C.parallel_map(one, [(n, args.delta, args.search_per_call) for n in names], jobs=args.jobs,
                          desc="car references")
    every = [x for r in runs for x in r["calls_ms"]]
    after = [x for r in runs for x in r["calls_ms"][1:]]
    rows = [{"calls": label, **stats(v)} for label, v in (("every call", every), ("after the first plan", after))]
    C.print_table(rows, list(rows[0]))
    C.write_json(args.json, {"delta": args.delta, "search_per_call": args.search_per_call, "tasks": len(runs), "reached": int(sum(r["reached"] for r in runs)),
                             "every_call": stats(every), "after_first_plan": stats(after),
                             "quick": args.quick})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
