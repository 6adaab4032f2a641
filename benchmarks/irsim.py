"""kcpmpc (rg, soft, nlp) against peer controllers on IR-SIM worlds, judged by IR-SIM.

Worlds: the shipped IR-SIM worlds (``kcpmpc/examples/irsim``) and ``--random`` random ones
(``kcpmpc.integrations.irsim.random_world_spec``: 8 m x 8 m, circles, rotated rectangles and polygons, 40% of
them dashing toward goals of their own), their robots taken in turn from the shipped diff, omni
and acker worlds. Controllers on every world, the same IR-SIM seed for all: kcpmpc's ``rg``,
``soft`` and ``nlp`` with each robot's model learned in IR-SIM and calibrated on other random
IR-SIM worlds (``kcpmpc.integrations.irsim_run.world_model``, cached), at confidence 0.98; the CBF-QP filter
``cbf`` (``kcpmpc.control.cbf``); IR-SIM's own ``dash`` and ``rvo`` behaviours where IR-SIM has them.

Per controller: success (every goal reached), runs with a collision step and collision steps
(IR-SIM's flag, a negative exact clearance or leaving the box), time to goal (median over the runs
that reached it), the worst minimum clearance, milliseconds per step (median of the runs'
medians: kcpmpc's reference + MPC, the CBF's QP, IR-SIM's whole step for its behaviours), and,
against the CBF-QP on the worlds both reach, how often kcpmpc rg is at least as fast; how each
controller's runs ended (``termination``) and their outcome (``outcome``: ``collided`` for a run
with a collision step, else ``reached`` or the termination), the outcome of every controller on
every world (``by_world``) with its collision steps, first collision step, least clearance, time
and steps (``per_world``), the runs of kcpmpc's controllers that ended ``stalled`` on a world the
CBF-QP or the NLP reached (``stalled_where_peer_reached``) and every such run that did not reach
it cleanly, by outcome (``failed_where_peer_reached``), and the steps spent waiting for movers and
the escapes from pockets. ``--no-shipped``: the random worlds only.

``--quick``: the small shipped world and one random diff world, rg / nlp / cbf / dash, quick
model sizes, at most 150 steps (for the tests). ``--kinematics acker`` keeps the worlds of one robot
(the random worlds keep their names and seeds: ``random-acker-0-8`` is the same world).
"""
from __future__ import annotations

import os
import sys

import numpy as np

from kcpmpc.app import experiments as C
_HERE = os.path.dirname(os.path.abspath(__file__))


def _import_irsim() -> None:
    """Import IR-SIM's package ``irsim``, which this script's own name (``irsim.py``, first on
    the path as the script's directory) would otherwise shadow; in every process."""
    if "irsim" in sys.modules and hasattr(sys.modules["irsim"], "make"):
        return
    sys.modules.pop("irsim", None)
    saved = sys.path[:]
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _HERE]
    try:
        from kcpmpc.integrations.irsim import require_irsim
        require_irsim()
    finally:
        sys.path[:] = saved

CONFIDENCE = 0.98
ROBOTS = {"diff": "diff_static", "omni": "omni_moving", "acker": "acker_mixed"}  # robot blocks
CONTROLLERS = ("rg", "soft", "nlp", "cbf", "dash", "rvo")
KCPMPC = ("rg", "soft", "nlp")          # kcpmpc's controllers
PEERS_REACHING = ("cbf", "nlp")         # a world one of these reaches must be reached by kcpmpc's
FAILURES = ("collided", "stalled", "max_steps", "stopped")   # the outcomes other than reached
PER_WORLD = ("outcome", "termination", "collision_steps", "first_collision_step", "min_clearance", "time_s", "steps",
             "waiting_steps", "escapes")                      # a run's figures kept per world
QUICK = {"worlds": ("diff_small",), "random": 1, "controllers": ("rg", "nlp", "cbf", "dash"),
         "model": {"n_episodes": 30, "steps": 30, "n_calibration": 2}, "max_steps": 150}


def world_specs(shipped, n_random: int, seed: int, kinds=("diff", "omni", "acker")) -> list:
    """Picklable world specs: ("shipped", name) and ("random", kinematics, seed, index)."""
    return [("shipped", n) for n in shipped] + [("random", kinds[i % len(kinds)], seed, i)
                                                for i in range(n_random)]


def build_world(spec):
    from kcpmpc.integrations.irsim import load_world, random_world_spec, world_from_dict, world_path
    if spec[0] == "shipped":
        return load_world(world_path(spec[1]))
    _, kind, seed, i = spec
    robot = load_world(world_path(ROBOTS[kind])).robot_spec
    rng = np.random.default_rng([seed, 500, i])  # never a calibration world's stream
    return world_from_dict(random_world_spec(rng, robot), f"random-{kind}-{seed}-{i}")


def model_of(world, sizes):
    from kcpmpc.integrations.irsim_run import world_model
    return world_model(world, progress=False, **sizes)


def pretrain(spec, sizes: dict) -> None:
    _import_irsim()
    C.quiet_logs()
    model_of(build_world(spec), sizes)


def one_run(spec, controller: str, seed: int, sizes: dict, max_steps) -> dict:
    _import_irsim()
    C.quiet_logs()
    from kcpmpc.integrations.irsim_run import PEERS, run_world
    from kcpmpc.pipeline.calibration import margin_for
    world = build_world(spec)
    model, delta = None, 0.0
    if controller not in PEERS:
        model, calibration = model_of(world, sizes)
        delta = margin_for(calibration, CONFIDENCE)
    from kcpmpc.app.plotting import outcome
    res = run_world(world, controller, model, delta=delta, confidence=CONFIDENCE, seed=seed,
                    max_steps=max_steps)
    d = res.to_dict()
    hit = np.flatnonzero((np.asarray(res.clearance)[1:] < 0) | (np.asarray(res.workspace_clearance)[1:] < 0))
    return {"world": world.name, "kinematics": world.kinematics, "controller": controller,
            "seed": seed, "reached_all": d["reached_all"], "outcome": outcome(res), "steps": d["steps"],
            "time_s": d["time_s"], "collision_steps": d["collision_steps"],
            "any_collision": d["collision_steps"] > 0,
            "first_collision_step": int(hit[0]) + 1 if hit.size else None, "min_clearance": d["min_clearance"],
            "ms_median": d["step_ms"]["median"], "delta": d["delta"],
            "solver_failures": d["solver_failures"], "termination": d["termination"],
            "max_steps_without_progress": d["max_steps_without_progress"],
            **{k: d[k] for k in ("waiting_steps", "escape_steps", "escapes") if k in d}}


def aggregate(runs: list) -> dict:
    out = {}
    for ctrl in CONTROLLERS:
        mine = [r for r in runs if r["controller"] == ctrl]
        if not mine:
            continue
        done = [r["time_s"] for r in mine if r["reached_all"]]
        clear = [r["min_clearance"] for r in mine if r["min_clearance"] is not None]
        out[ctrl] = {"runs": len(mine),
                     "success": C.rate(sum(r["reached_all"] for r in mine), len(mine)),
                     "collision_runs": C.rate(sum(r["any_collision"] for r in mine), len(mine)),
                     "collision_steps": int(sum(r["collision_steps"] for r in mine)),
                     "time_to_goal_median_s": float(np.median(done)) if done else None,
                     "worst_min_clearance": float(min(clear)) if clear else None,
                     "ms_per_step_median": float(np.median([r["ms_median"] for r in mine]))}
    by = {(r["world"], r["controller"]): r for r in runs}
    both = [(by[(w, "rg")], r) for (w, c), r in by.items()
            if c == "cbf" and r["reached_all"] and (w, "rg") in by]
    out["rg_vs_cbf"] = {"worlds_cbf_reached": len(both),
                        "rg_reached": sum(a["reached_all"] for a, _ in both),
                        "rg_at_least_as_fast": sum(a["reached_all"] and a["time_s"] <= b["time_s"] + 1e-9
                                                   for a, b in both)}
    reached = {w for (w, c), r in by.items() if c in PEERS_REACHING and r["reached_all"]}
    mine = {c: {w: r for (w, k), r in by.items() if k == c and w in reached} for c in KCPMPC}
    out["stalled_where_peer_reached"] = {
        c: sorted(w for w, r in runs_c.items() if r.get("termination") == "stalled")
        for c, runs_c in mine.items() if runs_c}
    # every run of kcpmpc's that did not reach cleanly a world a peer reached, by its outcome
    # (``kcpmpc.app.plotting.outcome``: collided, stalled, max_steps, stopped)
    out["failed_where_peer_reached"] = {
        c: {"worlds_peer_reached": len(runs_c),
            **{o: sorted(w for w, r in runs_c.items() if r["outcome"] == o) for o in FAILURES}}
        for c, runs_c in mine.items() if runs_c}
    out["outcome"] = {c: {o: sum(r["controller"] == c and r["outcome"] == o for r in runs)
                          for o in ("reached",) + FAILURES}
                      for c in CONTROLLERS if any(r["controller"] == c for r in runs)}
    out["by_world"] = {w: {c: by[(w, c)]["outcome"] for c in CONTROLLERS if (w, c) in by}
                       for w in dict.fromkeys(r["world"] for r in runs)}
    out["per_world"] = {w: {c: {k: by[(w, c)].get(k) for k in PER_WORLD}
                            for c in CONTROLLERS if (w, c) in by}
                        for w in dict.fromkeys(r["world"] for r in runs)}
    out["termination"] = {c: {t: sum(r["controller"] == c and r.get("termination") == t for r in runs)
                              for t in ("reached", "stalled", "stopped", "max_steps")}
                          for c in CONTROLLERS if any(r["controller"] == c for r in runs)}
    out["waiting_steps"] = {c: int(sum(r.get("waiting_steps", 0) for r in runs if r["controller"] == c))
                            for c in ("rg", "nlp")}
    out["escapes"] = {c: int(sum(r.get("escapes", 0) for r in runs if r["controller"] == c))
                      for c in ("rg", "nlp")}
    return out


def figure(runs: list, agg: dict, path) -> None:
    from matplotlib.figure import Figure
    ctrls = [c for c in CONTROLLERS if c in agg]
    fig = Figure(figsize=(10, 4 + 0.35 * len(ctrls)), layout="constrained")
    grid = fig.add_gridspec(2, 2, height_ratios=[4, 0.35 * len(ctrls) + 0.8])
    a, b, c = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, :])
    a.bar(ctrls, [agg[c]["success"]["rate"] for c in ctrls], color="tab:green", label="success")
    a.bar(ctrls, [-agg[c]["collision_runs"]["rate"] for c in ctrls], color="tab:red",
          label="runs with a collision (down)")
    a.axhline(0, color="k", lw=0.6)
    a.set_ylim(-1.05, 1.05)
    a.set_title("success and collisions per run")
    a.legend(fontsize="small")
    times = [[r["time_s"] for r in runs if r["controller"] == c and r["reached_all"]] for c in ctrls]
    b.boxplot([t if t else [np.nan] for t in times], tick_labels=ctrls)
    b.set_ylabel("time to goal [s] (runs that reached it)")
    b.set_title("time to goal")
    outcome_grid(c, agg["by_world"], ctrls)
    C.save_figure(fig, path)


OUTCOME_COLOURS = {"reached": "tab:green", "collided": "tab:red", "stalled": "tab:orange",
                   "max_steps": "tab:gray", "stopped": "tab:purple"}


def outcome_grid(ax, by_world: dict, ctrls: list) -> None:
    """Every controller's outcome on every world (a column per world), coloured by outcome."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch
    names = list(OUTCOME_COLOURS)
    worlds = list(by_world)
    codes = np.array([[names.index(by_world[w][c]) if c in by_world[w] else np.nan for w in worlds]
                      for c in ctrls], dtype=float)
    ax.imshow(np.ma.masked_invalid(codes), cmap=ListedColormap(list(OUTCOME_COLOURS.values())),
              vmin=-0.5, vmax=len(names) - 0.5, aspect="auto", interpolation="nearest")
    ax.set_yticks(range(len(ctrls)), ctrls)
    ax.set_xticks([])
    ax.set_xlabel(f"{len(worlds)} worlds")
    ax.set_title("outcome per world")
    ax.legend(handles=[Patch(color=OUTCOME_COLOURS[o], label=o) for o in names], fontsize="small",
              ncols=len(names), loc="upper center", bbox_to_anchor=(0.5, -0.25), frameon=False)


def main(argv=None) -> int:
    p = C.parser("irsim", __doc__)
    p.add_argument("--random", type=int, default=21, help="number of random worlds (default 21)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS),
                   help=f"comma-separated subset of {','.join(CONTROLLERS)}")
    p.add_argument("--kinematics", default=",".join(ROBOTS),
                   help=f"only the worlds of these robots: a comma-separated subset of {','.join(ROBOTS)}")
    p.add_argument("--no-shipped", action="store_true", help="only the random worlds")
    args = C.finish_args(p, argv)
    kinds = args.kinematics.split(",")
    if set(kinds) - set(ROBOTS):
        raise ValueError(f"--kinematics must be a comma-separated subset of {','.join(ROBOTS)}, "
                         f"got {args.kinematics!r}")
    _import_irsim()
    C.quiet_logs()
    from kcpmpc.integrations.irsim import list_worlds
    from kcpmpc.integrations.irsim_run import peer_applies
    if args.quick:
        shipped, n_random, controllers = QUICK["worlds"], QUICK["random"], QUICK["controllers"]
        sizes, max_steps = QUICK["model"], QUICK["max_steps"]
        specs = world_specs(shipped, n_random, args.seed, kinds=("diff",))
    else:
        shipped, sizes, max_steps = ([] if args.no_shipped else list_worlds()), {}, None
        controllers = tuple(c for c in CONTROLLERS if c in args.controllers.split(","))
        specs = world_specs(shipped, args.random, args.seed)
    worlds = {spec: w for spec in specs if (w := build_world(spec)).kinematics in kinds}
    robots = {}  # one world per robot: its model is trained (and cached) before the runs
    for spec, w in worlds.items():
        robots.setdefault(repr(w.robot_key()), spec)
    C.parallel_map(pretrain, [(spec, sizes) for spec in robots.values()], jobs=args.jobs,
                   desc="models")
    tasks = [(spec, c, args.seed, sizes, max_steps) for spec, w in worlds.items()
             for c in controllers if peer_applies(w, c)]
    with C.Timer() as timer:
        runs = C.parallel_map(one_run, tasks, jobs=args.jobs, desc="IR-SIM runs")
    agg = aggregate(runs)
    rows = [{"controller": c, "runs": a["runs"], "success": a["success"]["rate"],
             "collision_runs": a["collision_runs"]["k"], "collision_steps": a["collision_steps"],
             "time_s": a["time_to_goal_median_s"], "min_clear": a["worst_min_clearance"],
             "ms": a["ms_per_step_median"]} for c, a in agg.items() if c in CONTROLLERS]
    C.print_table(rows, ["controller", "runs", "success", "collision_runs", "collision_steps",
                         "time_s", "min_clear", "ms"])
    print("rg against cbf where cbf reaches the goal:", agg["rg_vs_cbf"])
    print("stalled where a peer reached the goal:", agg["stalled_where_peer_reached"])
    print("not reached cleanly where a peer reached the goal:", agg["failed_where_peer_reached"])
    C.write_json(args.json, {"confidence": CONFIDENCE, "worlds": [w.name for w in worlds.values()],
                             "aggregate": agg, "runs": runs, "seconds": timer.seconds,
                             "quick": args.quick, **C.provenance()})
    figure(runs, agg, args.figure)
    print(f"wrote {args.json} and {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
