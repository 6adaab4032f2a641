"""Confidence sweep: how the conformal confidence 1 - alpha trades safety for speed.

The reference generator + QP (``rg``) with the cached bilinear default model of each scenario's
class and the calibrated margin Delta = margin_for(calibrator, confidence) at confidences 0.98,
0.5, 0.1 and 0 (0: no tightening), on the shipped examples plus random tasks (``random_scenario``,
half of them with the noise disturbance of ``kcpmpc.app.experiments.NOISE``), over several seeds (each seed draws
the process and input noise of a run; the random tasks are fixed by ``--seed``).

Reported per confidence, for all runs and split noisy / noise-free: the per-step collision rate
(collision steps over all steps, Clopper-Pearson 95% interval, set against alpha = 1 - confidence),
the per-run collision rate (runs with at least one collision step), the minimum clearance (worst
and median of the runs' minima), the success rate (all targets reached) and the time to goal of
the successful runs. The per-step interval treats steps as independent, which they are not within
a run: read it as a guide, the per-run interval is the exact one.

Full: the shipped examples (15 at the time of writing) + 20 random tasks x 3 seeds x
4 confidences = 420 runs (about 3 minutes with --jobs 2). ``--quick``: crossing and
noisy_crossing + 2 random tasks, 1 seed, at most 150 steps.

``--jobs N`` runs the sweep on N local processes, ``--dask ADDRESS`` on a running Dask cluster
(see ``kcpmpc.app.experiments``).
"""
from __future__ import annotations

import sys

import numpy as np

from kcpmpc.app import experiments as C
CONFIDENCES = (0.98, 0.5, 0.1, 0.0)
QUICK_EXAMPLES = ("crossing", "noisy_crossing")
QUICK_STEPS = 150
GROUPS = ("all", "noisy", "noise-free")


def in_group(run: dict, group: str) -> bool:
    return group == "all" or (run["noisy"] == (group == "noisy"))


def aggregate(runs: list, confidence: float, group: str) -> dict:
    mine = [r for r in runs if r["confidence"] == confidence and in_group(r, group)]
    n = len(mine)
    steps = sum(r["steps"] for r in mine)
    per_step = C.rate(sum(r["collision_steps"] for r in mine), steps)
    alpha = 1.0 - confidence
    return {"confidence": confidence, "alpha": alpha, "group": group, "runs": n,
            "delta_mean": float(np.mean([r["delta"] for r in mine])) if n else None,
            "per_step_collision": per_step,
            "per_step_collision_le_alpha": bool(per_step["rate"] <= alpha) if n else None,
            "per_run_collision": C.rate(sum(r["any_collision"] for r in mine), n),
            "min_clearance_worst": float(min(r["min_clearance"] for r in mine)) if n else None,
            "min_clearance_median": float(np.median([r["min_clearance"] for r in mine])) if n else None,
            "success": C.rate(sum(r["reached_all"] for r in mine), n),
            "time_to_goal_s": C.summary([r["time_s"] for r in mine if r["reached_all"]]),
            "solver_failures": int(sum(r["solver_failures"] for r in mine))}


def figure(table: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    confs = list(CONFIDENCES)
    x = np.arange(len(confs))
    width = 0.27
    for j, group in enumerate(GROUPS):
        rows = [next(r for r in table if r["confidence"] == c and r["group"] == group) for c in confs]
        off = (j - 1) * width

        def bars(ax, key, rows=rows, off=off, group=group):
            vals = np.array([r[key]["rate"] for r in rows])
            lo = np.array([r[key]["ci95"][0] for r in rows])
            hi = np.array([r[key]["ci95"][1] for r in rows])
            ax.bar(x + off, vals, width, yerr=[vals - lo, hi - vals], capsize=2, label=group)

        bars(axes[0], "per_step_collision")
        bars(axes[1], "per_run_collision")
        axes[2].bar(x + off, [r["min_clearance_median"] for r in rows], width, label=group)
        axes[2].plot(x + off, [r["min_clearance_worst"] for r in rows], "kv", markersize=4)
        bars(axes[3], "success")
    axes[0].plot(x, [1 - c for c in confs], "k_", markersize=25, mew=2, label="alpha")
    axes[0].set_yscale("symlog", linthresh=1e-3)
    axes[0].set_title("per-step collision rate (CP 95%)")
    axes[1].set_title("runs with a collision (CP 95%)")
    axes[2].set_title("runs' min clearance [m]: median (bar), worst (v)")
    axes[2].axhline(0.0, color="k", lw=0.8)
    axes[3].set_title("success rate (CP 95%)")
    for ax in axes:
        ax.set_xticks(x, [f"{c:g}" for c in confs])
        ax.set_xlabel("confidence 1 - alpha")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=4, fontsize=9, bbox_to_anchor=(0.5, 1.06))
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    args = C.sweep_args("confidence", __doc__, argv)
    specs, n_seeds, runs = C.run_sweep(args, QUICK_EXAMPLES, QUICK_STEPS,
                                       [("rg", c) for c in CONFIDENCES], desc="confidence sweep")

    table = [aggregate(runs, conf, g) for g in GROUPS for conf in CONFIDENCES]
    rows = [{"group": r["group"], "conf": r["confidence"], "alpha": r["alpha"], "runs": r["runs"],
             "delta": r["delta_mean"], "step_coll": r["per_step_collision"]["rate"],
             "step_ci": r["per_step_collision"]["ci95"], "le_alpha": r["per_step_collision_le_alpha"],
             "run_coll": r["per_run_collision"]["rate"], "run_ci": r["per_run_collision"]["ci95"],
             "min_clear": r["min_clearance_worst"], "med_clear": r["min_clearance_median"],
             "success": r["success"]["rate"], "time_s": r["time_to_goal_s"]["mean"]}
            for r in table]
    C.print_table(rows, list(rows[0]))
    C.write_json(args.json, {"benchmark": "confidence", "quick": args.quick, "seed": args.seed,
                             "n_seeds": n_seeds, "n_scenarios": len(specs),
                             "confidences": list(CONFIDENCES), "summary": table, "runs": runs})
    figure(table, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
