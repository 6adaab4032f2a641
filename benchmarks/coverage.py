"""Coverage of the conformal margin, and the per-step collision rate, on fresh closed-loop episodes.

For a scenario class (the class of a ``like`` example: system, dt, disturbance, radius, workspace)
the cached bilinear default model is calibrated in closed loop at the margin it deploys, per
confidence (``calibrate_deployed``: a fixed point over the 30 training tasks of the nominal
calibration). For each confidence 1 - alpha in 0.5, 0.8, 0.9, 0.95, 0.98, 0.99, fresh random
training-like tasks (``training_scenarios`` with a seed the calibration never used) run under the
deployment controller (rg) at that deployed margin, and each step's score s = ||p_true - p_pred||
(the one-step position error) is set against Delta (what the constraints are tightened by, with
L = 1) and against the quantile Q of the deployed calibration. Reported per level:

- coverage of Delta and of Q pooled over all fresh steps, with 95% intervals from a bootstrap over
  whole episodes (steps within a run are correlated; episodes are the exchangeable unit);
- the per-step collision rate (true robot overlapping an obstacle or leaving the workspace) with
  its one-sided 95% Clopper-Pearson upper bound, against alpha (Theorem 1 bounds it by alpha);
- conditional coverage of Delta: steps that start within 0.25 m of an obstacle against free space;
- side by side, where they apply: weighted CP (geometric weights rho = 0.999 on the calibration
  scores in run order, Barber et al. 2023; evaluated offline on the same fresh scores, since the
  tasks are exchangeable it should match split CP) and ACI (Gibbs & Candes 2021, gamma 0.005, from
  the deployed calibration's scores, in closed loop: the margin of each step is its own Q_t + eps);
- and the calibration-conditional (PAC) rank (``ConformalCalibrator(guarantee="pac")``, Vovk 2012:
  coverage >= 1 - alpha with probability >= 1 - PAC_DELTA over calibration sets, with the
  effective sample size of the scores' within-episode autocorrelation), calibrated at its own
  deployed margin by the same fixed point and run on the same fresh tasks and noise seeds.

Full: 40 fresh episodes per level and variant (the same tasks and noise seeds at every level), at
most 300 steps each as in calibration. ``--quick``: 3 episodes of at most 60 steps.
``--jobs N`` runs the episodes on N local processes, ``--dask ADDRESS`` on a running Dask cluster
(see ``kcpmpc.app.experiments``).
"""
from __future__ import annotations

import sys

import numpy as np

from kcpmpc.app import experiments as C
CONFIDENCES = (0.5, 0.8, 0.9, 0.95, 0.98, 0.99)
CLASSES = ("dynamic_sequence",)
VARIANTS = ("split", "weighted", "aci", "pac")
RUN_VARIANTS = ("split", "aci", "pac")  # the ones that run episodes (weighted: offline on split's)
FRESH_SEED = 50_000  # + --seed; calibration uses 1000 + model seed
N_BOOT = 2000
NEAR = 0.25          # metres: a step "near obstacles" starts closer than this
RHO = 0.999
GAMMA = 0.005
EPS = 1e-3           # the eps of Theorem 1, as in ConformalCalibrator
PAC_DELTA = 0.1      # the pac variant: coverage >= 1 - alpha with probability >= 0.9


def calibration(like_name: str, quick: bool, seed: int) -> dict:
    """The class's calibrations at the deployed margins of every level, per guarantee:
    {"marginal": ..., "pac": ...} (--quick: a calibration on 2 runs of at most 60 steps instead
    of the cached 30 of 300)."""
    from kcpmpc.pipeline.calibration import calibrate, calibrate_deployed, Calibration

    like = C.build_scenario(("example", like_name))
    if not quick:
        for conf in CONFIDENCES:
            model, cal = C.model_for(like, confidence=conf)
    else:
        model, _ = C.model_for(like)
        cal = calibrate(model, like, n_scenarios=2, seed=seed + 1000, max_steps=60, horizon=None,
                        progress=False)
    pac = Calibration.from_dict(cal.to_dict())
    pac.one_step.set_params(guarantee="pac", pac_delta=PAC_DELTA)
    for conf in CONFIDENCES:
        for c in (cal, pac):  # (--quick: a pac rank may need more scores than there are)
            if c.at(conf) is None and np.isfinite(c.one_step.margin(conf)):
                calibrate_deployed(model, like, c, conf, progress=False)
    return {"marginal": cal, "pac": pac}


def episode(like_name: str, index: int, n: int, confidence: float, seed: int, max_steps: int,
            variant: str, cal_dict: dict) -> dict:
    """One fresh closed-loop episode at the deployed margin (split, pac) or with ACI online;
    ``cal_dict`` is the calibration of the variant's guarantee."""
    from kcpmpc.safety.conformal import AdaptiveConformal
    from kcpmpc.pipeline.calibration import Calibration, margin_for, training_scenarios
    from kcpmpc.control.controllers import run_scenario

    C.quiet_logs()
    like = C.build_scenario(("example", like_name))
    model, _ = C.model_for(like)
    cal = Calibration.from_dict(cal_dict)
    deployed = cal.at(confidence).calibrator
    task = training_scenarios(like, n, seed=FRESH_SEED + seed)[index]
    delta = margin_for(cal, confidence)
    online = None
    if variant == "aci":
        online = AdaptiveConformal(alpha=1 - confidence, gamma=GAMMA).fit(deployed.scores_)
    res = run_scenario(task, model, "rg", delta=delta, confidence=confidence,
                       seed=FRESH_SEED + seed + index, max_steps=max_steps, online=online)
    scores = deployed.nonconformity(res.trajectory[1:], res.predictions)
    if variant == "aci":
        quantiles = np.asarray(res.deltas) - EPS  # the margin of step k is Q_t + eps (inf: stop)
    else:
        quantiles = np.full(len(scores), deployed.quantile(confidence))
    return {"class": like_name, "confidence": confidence, "variant": variant, "episode": index,
            "steps": int(res.steps), "termination": res.termination, "delta": float(delta),
            "scores": scores.tolist(), "quantiles": quantiles.tolist(),
            "margins": np.asarray(res.deltas, dtype=float).tolist(),
            "near": (res.clearance[:-1] < NEAR).tolist(),
            "collisions": res.collisions.tolist()}


def _supported(by: dict, confidence: float, variant: str) -> bool:
    """Whether the variant's calibration gives a finite margin at ``confidence`` (too few scores
    for a PAC rank in --quick: the level is reported without episodes)."""
    return by["pac" if variant == "pac" else "marginal"].at(confidence) is not None


def _bootstrap(hit: list, rng) -> list:
    """95% interval of the pooled rate of per-episode hit lists, resampling whole episodes."""
    if not hit:
        return [None, None]
    k = np.array([np.sum(h) for h in hit])
    n = np.array([len(h) for h in hit])
    idx = rng.integers(0, len(n), (N_BOOT, len(n)))
    boot = k[idx].sum(axis=1) / np.maximum(n[idx].sum(axis=1), 1)
    return [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))]


def _pooled(hit: list, rng) -> dict:
    k, n = int(sum(np.sum(h) for h in hit)), int(sum(len(h) for h in hit))
    return {"rate": float(k / n) if n else None, "k": k, "n": n, "bootstrap_ci95": _bootstrap(hit, rng)}


def aggregate(eps: list, like_name: str, confidence: float, variant: str, seed: int,
              weighted_q: float | None) -> dict:
    from scipy.stats import beta

    mine = sorted((e for e in eps if e["class"] == like_name and e["confidence"] == confidence
                   and e["variant"] == ("split" if variant == "weighted" else variant)),
                  key=lambda e: e["episode"])
    mine = [e for e in mine if e["steps"]]
    rng = np.random.default_rng([seed, int(round(confidence * 1e4)), VARIANTS.index(variant)])
    s = [np.asarray(e["scores"]) for e in mine]
    if variant == "weighted":
        q = [np.full(len(x), weighted_q) for x in s]
        m = [qq + EPS for qq in q]
    else:
        q = [np.asarray(e["quantiles"]) for e in mine]
        m = [np.asarray(e["margins"]) for e in mine]
    near = [np.asarray(e["near"], dtype=bool) for e in mine]
    cov_delta = [x <= mm for x, mm in zip(s, m)]
    cov_q = [x <= qq for x, qq in zip(s, q)]
    col = [np.asarray(e["collisions"], dtype=bool) for e in mine]
    k_col, n_steps = int(sum(c.sum() for c in col)), int(sum(len(c) for c in col))
    upper = 1.0 if k_col == n_steps else float(beta.ppf(0.95, k_col + 1, n_steps - k_col))
    alpha = 1 - confidence
    delta = _pooled(cov_delta, rng)
    return {
        "class": like_name, "confidence": confidence, "alpha": alpha, "variant": variant,
        "delta": float(np.median(np.concatenate(m))) if m else None,
        "episodes": len(mine), "steps": n_steps,
        "coverage_delta": delta, "coverage_q": _pooled(cov_q, rng),
        "coverage_delta_near": _pooled([c[nr] for c, nr in zip(cov_delta, near)], rng),
        "coverage_delta_free": _pooled([c[~nr] for c, nr in zip(cov_delta, near)], rng),
        "collision_steps": k_col, "collision_rate": k_col / n_steps if n_steps else None,
        "collision_upper95": upper,
        "delta_covers": bool(delta["rate"] is not None and delta["rate"] >= confidence),
        "collision_bound_below_alpha": bool(upper < alpha),
        "terminations": {t: sum(e["termination"] == t for e in mine)
                         for t in sorted({e["termination"] for e in mine})},
    }


def figure(table: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    confs = np.array(CONFIDENCES)
    x = np.arange(len(confs))
    ax = axes[0]  # the excess over 1 - alpha: a shortfall of a thousandth stays visible
    ax.axhline(0.0, color="k", lw=1.5, label="1 - alpha")
    for j, variant in enumerate(VARIANTS):
        rows = [r for r in table if r["variant"] == variant and r["class"] == CLASSES[0]]
        v = np.array([r["coverage_delta"]["rate"] for r in rows], dtype=float) - confs  # None: nan
        lo = np.array([r["coverage_delta"]["bootstrap_ci95"][0] for r in rows], dtype=float) - confs
        hi = np.array([r["coverage_delta"]["bootstrap_ci95"][1] for r in rows], dtype=float) - confs
        ax.errorbar(x + 0.1 * (j - 1.5), v, yerr=[v - lo, hi - v], fmt="os^D"[j], color=f"C{j}",
                    capsize=3, label=f"{variant}: coverage of Delta (episode bootstrap 95%)")
    ax.set_xticks(x, [f"{c:g}" for c in confs])
    ax.set_xlabel("confidence 1 - alpha")
    ax.set_ylabel("coverage of Delta - (1 - alpha)")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title(f"{CLASSES[0]} class, fresh closed-loop episodes", fontsize=10)
    ax = axes[1]
    ax.semilogy(x, 1 - confs, "k_", markersize=22, mew=2, label="alpha")
    for j, variant in enumerate(RUN_VARIANTS):
        rows = [r for r in table if r["variant"] == variant and r["class"] == CLASSES[0]]
        k = VARIANTS.index(variant)
        ax.semilogy(x + 0.1 * (j - 1), [r["collision_upper95"] for r in rows], "os^D"[k],
                    color=f"C{k}", label=f"{variant}: collision rate, CP 95% upper")
    ax.set_xticks(x, [f"{c:g}" for c in confs])
    ax.set_xlabel("confidence 1 - alpha")
    ax.set_title("per-step collision rate bound", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    from kcpmpc.safety.conformal import ConformalCalibrator

    p = C.parser("coverage", __doc__)
    p.add_argument("--episodes", type=int, default=None, help="fresh episodes (full 40, quick 3)")
    args = C.finish_args(p, argv)
    C.quiet_logs()
    n = args.episodes if args.episodes is not None else (3 if args.quick else 40)
    max_steps = 60 if args.quick else 300
    C.pretrain([("example", c) for c in CLASSES], jobs=args.jobs)
    cals = {cls: calibration(cls, args.quick, args.seed) for cls in CLASSES}
    dicts = {cls: {g: c.to_dict() for g, c in by.items()} for cls, by in cals.items()}
    tasks = [(cls, i, n, conf, args.seed, max_steps, variant,
              dicts[cls]["pac" if variant == "pac" else "marginal"]) for cls in CLASSES
             for conf in CONFIDENCES for variant in RUN_VARIANTS for i in range(n)
             if _supported(cals[cls], conf, variant)]
    eps = C.parallel_map(episode, tasks, args.jobs, desc="fresh episodes")
    table, calibration_summary = [], {}
    for cls, by in cals.items():
        calibration_summary[cls] = {}
        for conf in CONFIDENCES:
            level = calibration_summary[cls][str(conf)] = {}
            for guarantee, cal in by.items():
                entry = cal.at(conf)
                c = cal.one_step if entry is None else entry.calibrator
                level[guarantee] = {"delta": None if entry is None else entry.delta,
                                    "iterations": [] if entry is None else entry.iterations,
                                    "converged": entry is not None and entry.converged,
                                    "n_samples": c.n_samples_, "q": c.quantile(conf),
                                    "min_samples": c.min_samples(conf),
                                    "autocorrelation_time": c.autocorrelation_time_,
                                    "effective_n": c.effective_n_}
            scores = by["marginal"].at(conf).calibrator.scores_
            wq = ConformalCalibrator(rho=RHO).fit_scores(scores).quantile(conf)
            table += [aggregate(eps, cls, conf, v, args.seed, wq) for v in VARIANTS]
    rows = [{"variant": r["variant"], "1-alpha": r["confidence"], "delta": r["delta"],
             "eps": r["episodes"], "steps": r["steps"],
             "cov_delta": r["coverage_delta"]["rate"], "ci": r["coverage_delta"]["bootstrap_ci95"],
             "cov_Q": r["coverage_q"]["rate"], "ci_Q": r["coverage_q"]["bootstrap_ci95"],
             "near": r["coverage_delta_near"]["rate"], "free": r["coverage_delta_free"]["rate"],
             "coll": r["collision_steps"], "coll_ub": r["collision_upper95"],
             "ok": r["delta_covers"] and r["collision_bound_below_alpha"]} for r in table]
    C.print_table(rows, list(rows[0]))
    for cls, levels in calibration_summary.items():
        for conf, by in levels.items():
            for guarantee, c in by.items():
                if c["delta"] is None:
                    print(f"calibration {cls} at {conf} ({guarantee}): needs {c['min_samples']} "
                          f"scores, has {c['n_samples']}: not run")
                    continue
                print(f"calibration {cls} at {conf} ({guarantee}): deployed Delta {c['delta']:.4g} "
                      f"after {len(c['iterations'])} pass(es) {c['iterations']}; n {c['n_samples']}, "
                      f"tau {c['autocorrelation_time']:.3g}, effective n {c['effective_n']}")
    for e in eps:
        for key in ("scores", "quantiles", "margins", "near", "collisions"):
            e.pop(key)
    C.write_json(args.json, {"benchmark": "coverage", "quick": args.quick, "seed": args.seed,
                             "episodes_per_confidence": n, "max_steps": max_steps,
                             "confidences": list(CONFIDENCES), "calibration": calibration_summary,
                             "summary": table, "episodes": eps})
    figure(table, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
