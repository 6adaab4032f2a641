"""Lifts compared at p = 11: EDMD (linear), bilinear and the MLP encoder (Lusch et al. 2018).

For each lift: held-out one-step and 10-step open-loop position errors (``evaluate_model`` on
fresh random excitation, median and q98), the training time of ``fit_trajectories`` on the default
model's data (unicycle, dt = 0.1, 100 episodes of 50 steps, noise-free), and closed-loop success
(reached all targets, collisions, clearance) on the shipped example scenarios with the reference
generator + QP at confidence 0.98, each with the lift's cached default model of its scenario class
(``default_model(scenario, lift)``: trained and calibrated in closed loop, as the CLI does).

Full: every example scenario (including the bicycle one: the accuracy columns are the unicycle's,
the closed loop uses each scenario's own default model), one seed (the runs are deterministic given
the seed; noise only on the two noisy examples). The MLP's default models take ~20 s of training
and ~30 s of calibration each over the 7 scenario classes; a cold cache costs a few minutes, a
warm one seconds. The MLP fit stops early (patience 20) well inside its 60 s wall-clock limit,
so it is deterministic on this machine; on a much slower one the limit could cut it and change
the numbers.
``--quick``: the MLP with 5 epochs, all lifts calibrated on 2 short random runs instead of the
default recipe, closed loop on single_obstacle only, at most 150 steps.

``--jobs N`` runs the closed-loop sweep on N local processes, ``--dask ADDRESS`` on a running
Dask cluster (see ``kcpmpc.experiments``).
"""
from __future__ import annotations

import sys

import numpy as np

from kcpmpc import experiments as C

LIFTS = ("edmd", "bilinear", "mlp")
DIM = 11
CONFIDENCE = 0.98
QUICK_SCENARIOS = ("single_obstacle",)
QUICK_STEPS = 150


def _quick_path(lift: str, seed: int):
    from kcpmpc.simulation import cache_dir

    return cache_dir() / f"bench-lifts-quick-{lift}-seed{seed}.kcp"


def train_and_evaluate(lift: str, seed: int, quick: bool) -> dict:
    """Fit the lift on the default model's data, time the fit, evaluate it on held-out data."""
    from kcpmpc.data import collect_random
    from kcpmpc.lifting import evaluate_model, make_model
    from kcpmpc.systems import make_system

    system = make_system("unicycle", dt=0.1)
    data = collect_random(system, 100, 50, seed=seed)
    options = {"progress": False}
    if lift == "mlp" and quick:
        options["epochs"] = 5
    model = make_model(lift, system, DIM, seed=seed, **(options if lift == "mlp" else {}))
    with C.Timer() as t:
        model.fit_trajectories(data)
    ev = evaluate_model(model, system, seed=seed + 1, n_episodes=20 if quick else 50)
    out = {"lift": lift, "dim": int(model.lift_dim_), "train_seconds": t.seconds,
           "one_step_median": ev["one_step_position_error"]["median"],
           "one_step_q98": ev["one_step_position_error"]["q98"],
           "horizon_median": ev["horizon_position_error"]["median"],
           "horizon_q98": ev["horizon_position_error"]["q98"], "horizon": ev["horizon"]}
    if lift == "mlp":
        out["epochs_run"] = int(model.n_epochs_)
    return out, model


def _quick_calibrated(model, lift: str, seed: int) -> None:
    """--quick: calibrate the freshly fitted model on 2 short runs and save it for the workers."""
    from kcpmpc.lifting import save_model
    from kcpmpc.scenario import example_path, load_scenario
    from kcpmpc.simulation import calibrate

    like = load_scenario(example_path(QUICK_SCENARIOS[0]))
    cal = calibrate(model, like, n_scenarios=2, seed=seed + 1000, max_steps=60, progress=False)
    path = _quick_path(lift, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, path, extra={"calibration": cal.to_dict()})


def closed_loop(spec: tuple, lift: str, seed: int, quick: bool) -> dict:
    import kcpmpc.encoder  # noqa: F401  registers MLPLift for load_model
    from kcpmpc.conformal import ConformalCalibrator
    from kcpmpc.lifting import load_model
    from kcpmpc.simulation import margin_for, run_scenario

    C.quiet_logs()
    scenario = C.build_scenario(spec)
    if quick:
        model, extra = load_model(_quick_path(lift, seed))
        cal = ConformalCalibrator.from_dict(extra["calibration"])
    else:
        model, cal = C.model_for(scenario, lift, seed)
    delta = margin_for(cal, CONFIDENCE)
    res = run_scenario(scenario, model, "rg", delta=delta, confidence=CONFIDENCE, seed=seed,
                       max_steps=QUICK_STEPS if quick else None)
    return {"lift": lift, **C.run_metrics(scenario, res)}


def aggregate(lift: str, runs: list) -> dict:
    mine = [r for r in runs if r["lift"] == lift]
    n = len(mine)
    return {"runs": n,
            "success": C.rate(sum(r["reached_all"] for r in mine), n),
            "collision_runs": C.rate(sum(r["any_collision"] for r in mine), n),
            "collision_steps": int(sum(r["collision_steps"] for r in mine)),
            "steps": int(sum(r["steps"] for r in mine)),
            "min_clearance": float(min(r["min_clearance"] for r in mine)),
            "solver_failures": int(sum(r["solver_failures"] for r in mine)),
            "time_to_goal_s": C.summary([r["time_s"] for r in mine if r["reached_all"]]),
            "delta_median": float(np.median([r["delta"] for r in mine]))}


def figure(rows: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["lift"] for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    ax.bar(x - 0.2, [r["one_step_median"] for r in rows], 0.4, label="one step")
    ax.bar(x + 0.2, [r["horizon_median"] for r in rows], 0.4, label=f"{rows[0]['horizon']} steps")
    ax.set_yscale("log")
    ax.set_xticks(x, names)
    ax.set_ylabel("median position error [m]")
    ax.set_title("held-out prediction error")
    ax.legend()
    ax = axes[1]
    ax.bar(x, [r["train_seconds"] for r in rows], color="tab:gray")
    ax.set_xticks(x, names)
    ax.set_ylabel("fit time [s]")
    ax.set_title(f"training (p = {DIM})")
    ax = axes[2]
    ax.bar(x - 0.2, [r["success_rate"] for r in rows], 0.4, label="reached all targets")
    ax.bar(x + 0.2, [r["collision_run_rate"] for r in rows], 0.4, label="runs with a collision",
           color="tab:red")
    for xi, r in zip(x, rows):
        ax.text(xi - 0.2, r["success_rate"] + 0.02, f"{r['success']}/{r['runs']}", ha="center",
                fontsize=8)
    ax.set_ylim(0, 1.35)
    ax.set_xticks(x, names)
    ax.set_title(f"closed loop, rg at confidence {CONFIDENCE:g}")
    ax.legend(fontsize=8, loc="upper center", ncol=2)
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    p = C.parser("lifts", __doc__)
    args = C.finish_args(p, argv)
    C.quiet_logs()
    specs = C.scenario_specs(QUICK_SCENARIOS if args.quick else None, n_random=0, seed=args.seed)

    accuracy = {}
    for lift in LIFTS:  # sequential, so the fit times are not contended
        accuracy[lift], model = train_and_evaluate(lift, args.seed, args.quick)
        if args.quick:
            _quick_calibrated(model, lift, args.seed)
        else:
            C.pretrain(specs, lift, args.seed, args.jobs)

    tasks = [(spec, lift, args.seed, args.quick) for lift in LIFTS for spec in specs]
    runs = C.parallel_map(closed_loop, tasks, args.jobs, desc="closed-loop runs")

    rows = []
    for lift in LIFTS:
        agg = aggregate(lift, runs)
        rows.append({**accuracy[lift], "runs": agg["runs"], "success": agg["success"]["k"],
                     "success_rate": agg["success"]["rate"],
                     "collision_runs": agg["collision_runs"]["k"],
                     "collision_run_rate": agg["collision_runs"]["rate"],
                     "collision_steps": agg["collision_steps"], "min_clearance": agg["min_clearance"],
                     "solver_failures": agg["solver_failures"],
                     "mean_time_s": agg["time_to_goal_s"]["mean"], "closed_loop": agg})
    C.print_table(rows, ["lift", "one_step_median", "one_step_q98", "horizon_median", "horizon_q98",
                         "train_seconds", "success", "runs", "collision_runs", "collision_steps",
                         "min_clearance", "solver_failures", "mean_time_s"],
                  ["lift", "1-step med", "1-step q98", "10-step med", "10-step q98", "fit s",
                   "success", "runs", "coll runs", "coll steps", "min clear", "failures", "time s"])
    C.write_json(args.json, {"benchmark": "lifts", "quick": args.quick, "seed": args.seed,
                             "dim": DIM, "confidence": CONFIDENCE, "lifts": rows, "runs": runs})
    figure(rows, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
