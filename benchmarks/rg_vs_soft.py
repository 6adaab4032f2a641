"""Reference generator + QP (``rg``) against the soft-constraints-only QP (``soft``, tracking the
target directly), same model, same margin, same tasks and noise.

Both controllers use the cached bilinear default model of each scenario's class with
Delta = margin_for(calibrator, 0.98), on the shipped examples plus random tasks (half noisy), over
several seeds. Per controller: success rate, time to goal, path length, slack-active steps
(steps where a soft obstacle constraint was violated in the plan), collisions and the zig-zag:

- velocity reversals: sign changes of the commanded forward velocity v, ignoring steps with
  |v| <= 0.05 m/s (driving forward then backward is one); on the bicycle, of its speed state;
- turn reversals: sign changes of the commanded heading rate omega, ignoring steps with
  |omega| <= 0.2 rad/s (turning left then right is one); on the bicycle (steering input), of the
  realised heading rate;

counted over the whole run (``kcpmpc.app.experiments.reversals``). Longer runs have more chances to reverse, so
the rate per 10 s is reported too. Time to goal and path length are compared on the pairs
(task, seed) that both controllers finished; the others count as failures in the success rate.

Full: the shipped examples (15 at the time of writing) + 20 random tasks x 3 seeds x
2 controllers = 210 runs (under 2 minutes with --jobs 2). ``--quick``: single_obstacle and
noisy_crossing + 2 random tasks, 1 seed, at most 150 steps.

``--jobs N`` runs the sweep on N local processes, ``--dask ADDRESS`` on a running Dask cluster
(see ``kcpmpc.app.experiments``).
"""
from __future__ import annotations

import sys

import numpy as np

from kcpmpc.app import experiments as C
CONTROLLERS = ("rg", "soft")
CONFIDENCE = 0.98
QUICK_EXAMPLES = ("single_obstacle", "noisy_crossing")
QUICK_STEPS = 150


def pairs(runs: list) -> list:
    """(rg run, soft run) of each (task, seed)."""
    by = {(r["scenario"], r["seed"], r["controller"]): r for r in runs}
    return [(by[(s, k, "rg")], by[(s, k, "soft")]) for (s, k, c) in by if c == "rg"]


def aggregate(runs: list) -> dict:
    both = [(a, b) for a, b in pairs(runs) if a["reached_all"] and b["reached_all"]]
    out = {}
    for i, ctrl in enumerate(CONTROLLERS):
        mine = [r for r in runs if r["controller"] == ctrl]
        done = [p[i] for p in both]
        per10 = [10.0 * r["reversals"] / max(r["time_s"], 1e-9) for r in mine]
        out[ctrl] = {
            "runs": len(mine), "success": C.rate(sum(r["reached_all"] for r in mine), len(mine)),
            "collision_runs": C.rate(sum(r["any_collision"] for r in mine), len(mine)),
            "collision_steps": int(sum(r["collision_steps"] for r in mine)),
            "time_to_goal_s": C.summary([r["time_s"] for r in done]),
            "path_length_m": C.summary([r["path_length"] for r in done]),
            "slack_active_steps": C.summary([r["slack_active_steps"] for r in mine]),
            "runs_with_slack": int(sum(r["slack_active_steps"] > 0 for r in mine)),
            "velocity_reversals": C.summary([r["velocity_reversals"] for r in mine]),
            "turn_reversals": C.summary([r["turn_reversals"] for r in mine]),
            "reversals": C.summary([r["reversals"] for r in mine]),
            "reversals_per_10s": C.summary(per10),
            "min_clearance_median": float(np.median([r["min_clearance"] for r in mine])),
            "solver_failures": int(sum(r["solver_failures"] for r in mine)),
        }
    all_pairs = pairs(runs)
    out["paired"] = {
        "pairs": len(all_pairs), "both_reached": len(both),
        "rg_faster": int(sum(a["time_s"] < b["time_s"] for a, b in both)),
        "rg_shorter_path": int(sum(a["path_length"] < b["path_length"] for a, b in both)),
        "rg_fewer_slack_steps": int(sum(a["slack_active_steps"] < b["slack_active_steps"]
                                        for a, b in all_pairs)),
        "rg_more_slack_steps": int(sum(a["slack_active_steps"] > b["slack_active_steps"]
                                       for a, b in all_pairs)),
        "rg_fewer_reversals": int(sum(a["reversals"] < b["reversals"] for a, b in all_pairs)),
        "rg_more_reversals": int(sum(a["reversals"] > b["reversals"] for a, b in all_pairs)),
        "time_ratio_rg_over_soft_median": (float(np.median([a["time_s"] / b["time_s"] for a, b in both]))
                                           if both else None),
    }
    return out


def figure(runs: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    both = [(a, b) for a, b in pairs(runs) if a["reached_all"] and b["reached_all"]]
    panels = [("time to goal [s] (both reached)", "time_s", True),
              ("path length [m] (both reached)", "path_length", True),
              ("slack-active steps", "slack_active_steps", False),
              ("heading + velocity reversals", "reversals", False)]
    fig, axes = plt.subplots(1, 5, figsize=(18, 3.8))
    for ax, (title, key, paired_only) in zip(axes, panels):
        data = ([[p[i][key] for p in both] for i in range(2)] if paired_only else
                [[r[key] for r in runs if r["controller"] == c] for c in CONTROLLERS])
        ax.boxplot(data, showmeans=True)
        ax.set_xticks([1, 2], CONTROLLERS)
        ax.set_title(title, fontsize=10)
    ax = axes[4]
    rates = [np.mean([r["reached_all"] for r in runs if r["controller"] == c]) for c in CONTROLLERS]
    colls = [np.mean([r["any_collision"] for r in runs if r["controller"] == c]) for c in CONTROLLERS]
    x = np.arange(2)
    ax.bar(x - 0.2, rates, 0.4, label="reached all")
    ax.bar(x + 0.2, colls, 0.4, label="collided", color="tab:red")
    ax.set_xticks(x, CONTROLLERS)
    ax.set_ylim(0, 1.1)
    ax.set_title("share of runs", fontsize=10)
    ax.legend(fontsize=8)
    fig.suptitle(f"rg vs soft-only at confidence {CONFIDENCE:g} ({len(runs) // 2} task-seed pairs)",
                 fontsize=11)
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    args = C.sweep_args("rg_vs_soft", __doc__, argv)
    specs, n_seeds, runs = C.run_sweep(args, QUICK_EXAMPLES, QUICK_STEPS,
                                       [(c, CONFIDENCE) for c in CONTROLLERS], desc="rg vs soft")
    agg = aggregate(runs)

    rows = [{"ctrl": c, "runs": agg[c]["runs"], "success": agg[c]["success"]["rate"],
             "time_s": agg[c]["time_to_goal_s"]["mean"], "time_med": agg[c]["time_to_goal_s"]["median"],
             "path_m": agg[c]["path_length_m"]["mean"], "slack": agg[c]["slack_active_steps"]["mean"],
             "slack_runs": agg[c]["runs_with_slack"], "v_rev": agg[c]["velocity_reversals"]["mean"],
             "w_rev": agg[c]["turn_reversals"]["mean"], "rev/10s": agg[c]["reversals_per_10s"]["mean"],
             "coll_runs": agg[c]["collision_runs"]["k"], "med_clear": agg[c]["min_clearance_median"],
             "failures": agg[c]["solver_failures"]} for c in CONTROLLERS]
    C.print_table(rows, list(rows[0]))
    print("paired:", ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                               for k, v in agg["paired"].items()))
    C.write_json(args.json, {"benchmark": "rg_vs_soft", "quick": args.quick, "seed": args.seed,
                             "n_seeds": n_seeds, "n_scenarios": len(specs), "confidence": CONFIDENCE,
                             "thresholds": {"v": C.V_THRESHOLD, "omega": C.OMEGA_THRESHOLD},
                             "summary": agg, "runs": runs})
    figure(runs, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
