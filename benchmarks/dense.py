"""Dense and narrow worlds: random fields of 30-100 small obstacles with lanes of 2-4 robot widths.

Fields come from ``kcpmpc.world.scenario.dense_scenario``: aligned grids and random scatters of small
circles (radius 0.05-0.15 m) in an 8 m x 8 m box, crossed from left to right, static or with 10%
of the circles moving back and forth; the unicycle and the bicycle; a robot of radius 0.1 m and a
point robot (lanes then in units of 0.1 m). Every run is the deployment controller (reference
generator + QP) with the default bilinear model of its class, calibrated in closed loop at the
deployed margin for confidence 0.98, noise-free. Reported per (system, layout, motion): success
(every target reached), runs that end ``stalled`` or ``stopped`` (the progress monitor of
``kcpmpc.core.progress``: 10 s without progress), collision steps, and the time to goal of the
successful runs; ``silent_failures`` counts runs that end on ``max_steps`` having moved less than
5 cm over their last 10 s (a deadlock the monitor would have missed).

Full: 6 fields per (system, layout, motion, robot radius) = 96 runs. ``--quick``: one moving
field per (system, layout) with the point robot. ``--jobs N`` runs them on N
local processes, ``--dask ADDRESS`` on a running Dask cluster (see ``kcpmpc.app.experiments``);
``--systems bicycle`` runs one system's groups only.
"""
from __future__ import annotations

import sys

import numpy as np

from kcpmpc.app import experiments as C
SYSTEMS = ("unicycle", "bicycle")
LAYOUTS = ("grid", "scatter")
MOVING = (0.0, 0.1)
RADII = (0.1, 0.0)
CONFIDENCE = 0.98


def field(system: str, layout: str, moving: float, radius: float, index: int, seed: int):
    from kcpmpc.world.scenario import dense_scenario

    rng = np.random.default_rng([seed, SYSTEMS.index(system), LAYOUTS.index(layout),
                                 int(moving * 100), int(radius * 100), index])
    return dense_scenario(rng, system=system, layout=layout, moving=moving, agent_radius=radius)


def _model(system: str, layout: str, moving: float, radius: float, seed: int) -> int:
    C.quiet_logs()
    C.model_for(field(system, layout, moving, radius, 0, seed), confidence=CONFIDENCE)
    return 0


def dense_run(system: str, layout: str, moving: float, radius: float, index: int, seed: int,
              max_steps) -> dict:
    """One run on one random dense field: the result summary plus the field's description."""
    from kcpmpc.pipeline.calibration import margin_for
    from kcpmpc.control.controllers import run_scenario

    C.quiet_logs()
    scenario = field(system, layout, moving, radius, index, seed)
    model, cal = C.model_for(scenario, confidence=CONFIDENCE)
    res = run_scenario(scenario, model, "rg", delta=margin_for(cal, CONFIDENCE),
                       confidence=CONFIDENCE, seed=seed + index, max_steps=max_steps)
    d = res.to_dict()
    d.pop("trajectory")
    # path length over the run's last 10 s: a run that ends on max_steps while it barely moved
    # is a deadlock the progress monitor missed (an oracle independent of its definition)
    last = res.trajectory[-int(round(10.0 / scenario.dt)) - 1:, :2]
    d["end_motion_m"] = float(np.linalg.norm(np.diff(last, axis=0), axis=1).sum())
    return {"system": system, "layout": layout, "moving": moving, "radius": radius,
            "index": index, "n_obstacles": len(scenario.obstacles),
            "n_moving": int(sum(ob.moving for ob in scenario.obstacles)), **d,
            "step_ms": d["step_ms"]["median"]}


def summarise(runs: list) -> dict:
    n = len(runs)
    ok = [r for r in runs if r["reached_all"] and r["collision_steps"] == 0]
    terms = {t: sum(r["termination"] == t for r in runs) for t in ("reached", "max_steps", "stalled", "stopped")}
    times = [r["time_s"] for r in runs if r["reached_all"]]
    return {"runs": n, "success": C.rate(len(ok), n), "terminations": terms,
            "silent_failures": sum(r["termination"] == "max_steps" and r["end_motion_m"] < 0.05
                                   for r in runs),
            "collision_steps": int(sum(r["collision_steps"] for r in runs)),
            "runs_with_collision": int(sum(r["collision_steps"] > 0 for r in runs)),
            "time_to_goal_s": C.summary(times),
            "obstacles": C.summary([r["n_obstacles"] for r in runs]),
            "step_ms_median": float(np.median([r["step_ms"] for r in runs])) if runs else None}


def figure(groups: list, runs: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    ax = axes[0]
    labels = [f"{g['system']}\n{g['layout']}\n{'moving' if g['moving'] else 'static'}" for g in groups]
    x = np.arange(len(groups))
    n = np.array([g["runs"] for g in groups], dtype=float)
    succ = np.array([g["success"]["k"] for g in groups]) / n
    stall = np.array([g["terminations"]["stalled"] + g["terminations"]["stopped"] for g in groups]) / n
    coll = np.array([g["runs_with_collision"] for g in groups]) / n
    ax.bar(x - 0.25, succ, 0.25, label="success")
    ax.bar(x, stall, 0.25, label="ended stalled / stopped")
    ax.bar(x + 0.25, coll, 0.25, label="runs with a collision step")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title(f"random dense fields, {len(runs)} runs", fontsize=10)
    ax = axes[1]
    for system in sorted({r["system"] for r in runs}):
        t = [r["time_s"] for r in runs if r["system"] == system and r["reached_all"]]
        if t:
            ax.hist(t, bins=20, alpha=0.6, label=system)
    ax.set_xlabel("time to goal, s")
    ax.set_ylabel("runs")
    ax.legend(fontsize=8)
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    p = C.parser("dense", __doc__)
    p.add_argument("--fields", type=int, default=None, help="fields per group (full 6, quick 1)")
    p.add_argument("--systems", default=",".join(SYSTEMS),
                   help=f"comma-separated subset of {','.join(SYSTEMS)} (default all)")
    args = C.finish_args(p, argv)
    systems = tuple(s for s in SYSTEMS if s in args.systems.split(","))
    if not systems or set(args.systems.split(",")) - set(SYSTEMS):
        raise ValueError(f"--systems must be a comma-separated subset of {','.join(SYSTEMS)}, "
                         f"got {args.systems!r}")
    C.quiet_logs()
    n = args.fields if args.fields is not None else (1 if args.quick else 6)
    max_steps = None  # the field's own budget, from its length: a shorter one cuts runs in progress
    moving = (0.1,) if args.quick else MOVING
    radii = (0.0,) if args.quick else RADII
    groups = [(s, lay, m, r) for s in systems for lay in LAYOUTS for m in moving for r in radii]
    # one model per (system, radius): trained and calibrated at the deployed margin first
    reps = {(s, r): (s, lay, m, r) for s, lay, m, r in groups}
    C.parallel_map(_model, [(*g, args.seed) for g in reps.values()], args.jobs, desc="default models")
    tasks = [(s, lay, m, r, i, args.seed, max_steps) for s, lay, m, r in groups for i in range(n)]
    runs = C.parallel_map(dense_run, tasks, args.jobs, desc="dense runs")
    table = []
    for s in systems:
        for lay in LAYOUTS:
            for m in moving:
                mine = [r for r in runs if (r["system"], r["layout"], r["moving"]) == (s, lay, m)]
                table.append({"system": s, "layout": lay, "moving": m, **summarise(mine)})
    overall = summarise(runs)
    rows = [{"system": g["system"], "layout": g["layout"], "moving": g["moving"], "runs": g["runs"],
             "success": g["success"]["rate"], "stalled": g["terminations"]["stalled"],
             "stopped": g["terminations"]["stopped"], "max_steps": g["terminations"]["max_steps"],
             "collision_runs": g["runs_with_collision"], "obstacles": g["obstacles"]["median"],
             "time_to_goal_median": g["time_to_goal_s"]["median"]} for g in table]
    C.print_table(rows, list(rows[0]))
    print(f"overall: success {overall['success']['k']}/{overall['runs']} "
          f"(CP 95% {overall['success']['ci95']}), collision steps {overall['collision_steps']}, "
          f"terminations {overall['terminations']}")
    C.write_json(args.json, {"benchmark": "dense", "quick": args.quick, "seed": args.seed,
                             "fields_per_group": n, "confidence": CONFIDENCE, "overall": overall,
                             "groups": table, "runs": runs})
    figure(table, runs, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
