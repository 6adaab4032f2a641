"""One-step against horizon-wise conformal margins on the bicycle and the Ackermann robot.

The paper tightens every horizon step of the MPC by one margin Delta calibrated on the one-step
position error; ``--horizon-wise`` tightens step i by Delta_i, calibrated on the i-step-ahead
errors of the model rolled out with the commanded inputs (Bonferroni over the horizon, joint
coverage). Which one the controller should use depends on how the i-step errors grow, that is on
the lift. For each system (the kinematic bicycle and ``benchmarks/lifts.py``'s Ackermann robot),
each model (``bilinear``, the lifted input of ``kcpmpc.models.lifting``; ``raw``, the same dictionary
with the raw input, the model of the issue) and, on the bicycle, each disturbance (none; process
std 0.01 on the position and heading, input std 0.05), the model is calibrated in closed loop on 6
random tasks of at most 200 steps (440 to 900 windows) and run on 3 fresh ones (at most 300 steps)
with either margin at confidence 0.95: Bonferroni over 10 steps at 0.98 needs 499 windows, which
6 tasks do not always give (a calibration that cannot support the confidence is reported as such). Reported per setting: the margins
(Delta; Delta_1 and Delta_N), success, collisions, min clearance, and on the fresh runs' own
closed-loop errors: the coverage of the one-step error by the one-step quantile Q (Theorem 1's
claim), and the share of plans whose every i-step error is within the margin the MPC enforces at
step i (Delta = Q + eps at every step, or Delta_i): what the tightened plan relies on.

``--quick``: calibration on 3 runs of at most 150 steps, confidence 0.9, 1 fresh task per setting,
noise-free only, at most 150 steps. ``--jobs N`` runs the closed loops on N processes, ``--dask ADDRESS`` on a Dask cluster.
"""
from __future__ import annotations

import sys

import numpy as np

import lifts as L   # benchmarks/lifts.py, beside this script (its systems and model options)
from kcpmpc.app import experiments as C
SYSTEMS = ("bicycle", "ackermann")
MODELS = ("bilinear", "raw")
CONFIDENCE = 0.95  # Bonferroni at 0.98 over 10 steps needs >= 499 windows, 0.95 needs 199
QUICK_CONFIDENCE = 0.9
HORIZON = 10


def noise(system, noisy: bool):
    if not noisy:
        return None
    return {"process_std": [0.01, 0.01, 0.01] + [0.0] * (system.n_x - 3), "input_std": [0.05, 0.05]}


def tasks(system_name: str, noisy: bool, n: int, seed: int, offset: int = 0) -> list:
    from kcpmpc.world.scenario import random_scenario
    from kcpmpc.world.systems import make_system

    L.register()
    system = make_system(system_name)
    out = []
    for i in range(offset, offset + n):
        s = random_scenario(np.random.default_rng([seed, 4243, i, int(noisy)]), system=system_name,
                            disturbance=noise(system, noisy))
        s.name = f"random{i:02d}-{system_name}{'-noisy' if noisy else ''}"
        out.append(s)
    return out


def model_path(system: str, variant: str, noisy: bool, seed: int):
    from kcpmpc.pipeline.cache import cache_dir

    return cache_dir() / f"bench-horizon-{system}-{variant}-{'noisy' if noisy else 'clean'}-seed{seed}.kcp"


def prepare(system_name: str, variant: str, noisy: bool, seed: int, quick: bool) -> dict:
    """Fit and calibrate one model and save it for the workers (a file of an earlier run with the
    same settings is reused); returns its margins."""
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model
    from kcpmpc.models.modelfile import load_model, save_model
    from kcpmpc.pipeline.calibration import calibrate, Calibration

    settings = {"quick": bool(quick), "seed": int(seed), "horizon": HORIZON}
    path = model_path(system_name, variant, noisy, seed)
    conf = QUICK_CONFIDENCE if quick else CONFIDENCE
    if path.exists():
        _, extra = load_model(path)
        if extra.get("settings") == settings:
            return _margins(Calibration.from_dict(extra["calibration"]), system_name, variant, noisy, conf)
    like = tasks(system_name, noisy, 1, seed)[0]
    d = like.disturbance
    data = collect_random(like.system, 30 if quick else 100, 50, seed=seed, process_std=d.process_std,
                          input_std=d.input_std)
    model = make_model("bilinear", like.system, L.DIM, seed=seed)
    if variant == "raw":
        model.set_params(inputs=None, input_degree=1)
    model.fit_trajectories(data)
    cal = calibrate(model, like, n_scenarios=3 if quick else 6, seed=seed + 1000,
                    max_steps=150 if quick else 200, horizon=HORIZON, progress=False)
    save_model(model, path, extra={"calibration": cal.to_dict(), "settings": settings})
    return _margins(cal, system_name, variant, noisy, conf)


def _margins(cal, system_name: str, variant: str, noisy: bool, conf: float) -> dict:
    margins = cal.margins(conf)
    return {"system": system_name, "model": variant, "noisy": noisy, "confidence": conf,
            "horizon_windows": int(cal.horizon.n_samples_),
            "delta": float(cal.one_step.margin(conf)), "delta_1": float(margins[0]),
            "delta_N": float(margins[-1]), "margins": [float(m) for m in margins],
            "calibration_samples": int(cal.one_step.n_samples_)}


def run(system_name: str, variant: str, noisy: bool, index: int, score: str, seed: int, quick: bool) -> dict:
    from kcpmpc.models.modelfile import load_model
    from kcpmpc.pipeline.calibration import Calibration, horizon_errors, margin_for
    from kcpmpc.control.controllers import run_scenario

    C.quiet_logs()
    scenario = tasks(system_name, noisy, 1, seed, offset=100 + index)[0]
    model, extra = load_model(model_path(system_name, variant, noisy, seed))
    cal = Calibration.from_dict(extra["calibration"])
    conf = QUICK_CONFIDENCE if quick else CONFIDENCE
    try:
        delta = margin_for(cal, conf, horizon_wise=(score == "horizon"))
    except ValueError as exc:  # too few calibration windows for Bonferroni at this confidence
        return {"system": system_name, "model": variant, "noisy": noisy, "score": score,
                "unsupported": str(exc)}
    res = run_scenario(scenario, model, "rg", delta=delta, confidence=conf, seed=seed + index,
                       max_steps=150 if quick else 300)
    pos = list(scenario.system.position_indices)
    one = np.linalg.norm(res.trajectory[1:, pos] - res.predictions[:, pos], axis=1)
    multi = horizon_errors(model, res.trajectory, res.inputs, HORIZON, pos)
    d_one = cal.one_step.margin(conf)
    d_hor = cal.margins(conf)
    metrics = C.run_metrics(scenario, res)
    metrics.pop("delta", None)
    return {"system": system_name, "model": variant, "noisy": noisy, "score": score,
            "one_step_scores": int(one.size), "one_step_covered": int(np.sum(one <= d_one - cal.one_step.eps)),
            "windows": int(len(multi)),
            "plan_covered_by_delta": int(np.sum(np.all(multi <= d_one, axis=1))),
            "plan_covered_by_horizon": int(np.sum(np.all(multi <= d_hor, axis=1))),
            **metrics}


def figure(prepared: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SYSTEMS), figsize=(5 * len(SYSTEMS), 3.6), squeeze=False)
    for ax, system in zip(axes[0], SYSTEMS):
        for prep in (p for p in prepared if p["system"] == system):
            label = f"{prep['model']}{' noisy' if prep['noisy'] else ''}"
            steps = np.arange(1, len(prep["margins"]) + 1)
            line, = ax.plot(steps, prep["margins"], marker="o", label=f"{label}: Delta_i")
            ax.axhline(prep["delta"], color=line.get_color(), ls="--", lw=1)
        ax.set_yscale("log")
        ax.set_xlabel("horizon step i")
        ax.set_ylabel("margin [m]")
        ax.set_title(f"{system}: horizon-wise (dashed: one-step Delta)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    p = C.parser("horizon", __doc__)
    args = C.finish_args(p, argv)
    C.quiet_logs()
    L.register()
    noises = (False,) if args.quick else (False, True)
    n_test = 1 if args.quick else 3
    settings = [(s, m, z) for s in SYSTEMS for m in MODELS for z in noises if s == "bicycle" or not z]
    prepared = C.parallel_map(prepare, [(*st, args.seed, args.quick) for st in settings], args.jobs,
                              desc="calibrations")
    jobs = [(*st, i, score, args.seed, args.quick) for st in settings for i in range(n_test)
            for score in ("one-step", "horizon")]
    runs = C.parallel_map(run, jobs, args.jobs, desc="closed-loop runs")
    rows = []
    for prep in prepared:
        for score in ("one-step", "horizon"):
            mine = [r for r in runs if (r["system"], r["model"], r["noisy"], r["score"]) ==
                    (prep["system"], prep["model"], prep["noisy"], score)]
            if any("unsupported" in r for r in mine):
                rows.append({**prep, "score": score, "runs": 0, "unsupported": mine[0]["unsupported"]})
                continue
            n = len(mine)
            windows = sum(r["windows"] for r in mine)
            rows.append({**prep, "score": score, "runs": n,
                         "success": sum(r["reached_all"] for r in mine),
                         "collision_runs": sum(r["any_collision"] for r in mine),
                         "collision_steps": sum(r["collision_steps"] for r in mine),
                         "min_clearance": min(r["min_clearance"] for r in mine),
                         "mean_time_s": float(np.mean([r["time_s"] for r in mine])),
                         "one_step_coverage": sum(r["one_step_covered"] for r in mine)
                         / max(1, sum(r["one_step_scores"] for r in mine)),
                         "plan_coverage_delta": sum(r["plan_covered_by_delta"] for r in mine) / max(1, windows),
                         "plan_coverage_horizon": sum(r["plan_covered_by_horizon"] for r in mine) / max(1, windows)})
    C.print_table(rows, ["system", "model", "noisy", "score", "delta", "delta_1", "delta_N", "success", "runs",
                         "collision_runs", "min_clearance", "mean_time_s", "one_step_coverage",
                         "plan_coverage_delta", "plan_coverage_horizon"],
                  ["system", "model", "noisy", "score", "Delta", "Delta_1", "Delta_N", "reached", "runs",
                   "coll runs", "min clear", "time s", "cov 1-step", "plan cov Delta", "plan cov Delta_i"])
    C.write_json(args.json, {"benchmark": "horizon", "quick": args.quick, "seed": args.seed,
                             "confidence": QUICK_CONFIDENCE if args.quick else CONFIDENCE,
                             "horizon": HORIZON, "rows": rows, "runs": runs})
    figure(prepared, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
