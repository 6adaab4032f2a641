"""Empirical coverage of the closed-loop conformal margin on fresh closed-loop data.

For a scenario class (the class of a ``like`` example: system, dt, disturbance, radius, workspace)
the cached bilinear default model is calibrated in closed loop on random training tasks
(``default_model``: 12 runs, seeds 1000+). Here, for each confidence 1 - alpha in 0.5, 0.8, 0.9,
0.95, 0.98, 0.99: fresh random training-like tasks (``training_scenarios(like, n, seed)`` with a
seed the calibration never used) are run under the deployment controller (rg) with the calibrated
Delta at that confidence, and each step's nonconformity score s = ||p_true - p_pred|| (the one-step
position error, ``calibrator.nonconformity(trajectory[1:], predictions)``) is set against the
conformal quantile Q(1 - alpha) (and against Delta = Q + eps, what the controller tightens by).

Episodes, not steps, are the exchangeable unit (steps within a run are correlated), so besides
the per-step coverage pooled over all fresh episodes (with a Clopper-Pearson interval that
wrongly treats steps as independent: shown for contrast) this reports:
- a 95% bootstrap interval of the pooled coverage resampling whole episodes;
- the distribution across episodes of each episode's own coverage (mean, min, quartiles, and the
  share of episodes at or above 1 - alpha);
- an exact binomial check: one step drawn at random from each episode, covered or not, with a
  Clopper-Pearson 95% interval (the draws are independent across episodes).

Classes: ``dynamic_sequence`` (process noise 0.01, input noise 0.05: the interesting one) and
``corridor`` (noise-free: the bilinear model is exact on the unicycle, the scores are ~1e-12, so
coverage is trivially ~1 or decided by rounding: reported to show that).

Full: 40 fresh episodes per class and confidence (the same 40 tasks and noise seeds at every
confidence), at most 300 steps each as in calibration: 480 runs, about 4 minutes with --jobs 2.
``--quick``: 3 episodes of at most 60 steps.

``--jobs N`` runs the sweep on N local processes, ``--dask ADDRESS`` on a running Dask cluster
(see ``kcpmpc.experiments``).
"""
from __future__ import annotations

import sys

import numpy as np

from kcpmpc import experiments as C

CONFIDENCES = (0.5, 0.8, 0.9, 0.95, 0.98, 0.99)
CLASSES = ("dynamic_sequence", "corridor")
FRESH_SEED = 50_000  # + --seed; calibration uses 1000 + model seed
N_BOOT = 2000


def episode(like_name: str, index: int, n: int, confidence: float, seed: int, max_steps: int) -> dict:
    from kcpmpc.simulation import margin_for, run_scenario, training_scenarios

    C.quiet_logs()
    like = C.build_scenario(("example", like_name))
    model, cal = C.model_for(like)
    task = training_scenarios(like, n, seed=FRESH_SEED + seed)[index]
    delta = margin_for(cal, confidence)
    res = run_scenario(task, model, "rg", delta=delta, confidence=confidence,
                       seed=FRESH_SEED + seed + index, max_steps=max_steps)
    scores = cal.nonconformity(res.trajectory[1:], res.predictions)
    return {"class": like_name, "confidence": confidence, "episode": index, "steps": int(res.steps),
            "quantile": float(cal.quantile(confidence)), "delta": float(delta),
            "collision_steps": int(res.collision_steps), "scores": scores.tolist()}


def aggregate(eps: list, like_name: str, confidence: float, seed: int) -> dict:
    mine = sorted((e for e in eps if e["class"] == like_name and e["confidence"] == confidence),
                  key=lambda e: e["episode"])
    q, delta = mine[0]["quantile"], mine[0]["delta"]
    scores = [np.asarray(e["scores"]) for e in mine if len(e["scores"])]
    cov = np.array([np.mean(s <= q) for s in scores])
    k = np.array([np.sum(s <= q) for s in scores])
    n = np.array([len(s) for s in scores])
    rng = np.random.default_rng([seed, int(round(confidence * 1e4)), len(like_name)])
    boot = []
    for _ in range(N_BOOT):
        idx = rng.integers(0, len(n), len(n))
        boot.append(k[idx].sum() / n[idx].sum())
    one = [bool(s[rng.integers(len(s))] <= q) for s in scores]
    target = confidence
    pooled = k.sum() / n.sum()
    all_scores = np.concatenate(scores)
    return {
        "class": like_name, "confidence": confidence, "alpha": 1 - confidence,
        "quantile": q, "delta": delta, "episodes": len(scores), "steps": int(n.sum()),
        "pooled": {**C.rate(k.sum(), n.sum()), "ci95_note": "steps as independent (they are not)",
                   "bootstrap_episodes_ci95": [float(np.quantile(boot, 0.025)),
                                               float(np.quantile(boot, 0.975))]},
        "pooled_ge_target": bool(pooled >= target),
        "covered_by_delta": float(np.mean(all_scores <= delta)),
        "per_episode": {"mean": float(cov.mean()), "min": float(cov.min()),
                        "q25": float(np.quantile(cov, 0.25)), "median": float(np.median(cov)),
                        "q75": float(np.quantile(cov, 0.75)),
                        "share_at_or_above_target": float(np.mean(cov >= target)),
                        "values": cov.tolist()},
        "one_step_per_episode": C.rate(sum(one), len(one)),
        "score_median": float(np.median(all_scores)), "score_max": float(all_scores.max()),
        "scores_below_1e-9": float(np.mean(all_scores < 1e-9)),
        "collision_steps": int(sum(e["collision_steps"] for e in mine)),
    }


def figure(table: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    confs = np.array(CONFIDENCES)
    for ax, cls in zip(axes[:2], CLASSES):
        rows = [r for r in table if r["class"] == cls]
        pooled = np.array([r["pooled"]["rate"] for r in rows])
        blo = np.array([r["pooled"]["bootstrap_episodes_ci95"][0] for r in rows])
        bhi = np.array([r["pooled"]["bootstrap_episodes_ci95"][1] for r in rows])
        one = np.array([r["one_step_per_episode"]["rate"] for r in rows])
        olo = np.array([r["one_step_per_episode"]["ci95"][0] for r in rows])
        ohi = np.array([r["one_step_per_episode"]["ci95"][1] for r in rows])
        x = np.arange(len(confs))
        ax.plot(x, confs, "k_", markersize=22, mew=2, label="1 - alpha")
        ax.errorbar(x - 0.12, pooled, yerr=[pooled - blo, bhi - pooled], fmt="o", capsize=3,
                    label="pooled steps (episode bootstrap 95%)")
        ax.errorbar(x + 0.12, one, yerr=[one - olo, ohi - one], fmt="s", capsize=3, alpha=0.7,
                    label="one step per episode (CP 95%)")
        ax.set_xticks(x, [f"{c:g}" for c in confs])
        ax.set_xlabel("confidence 1 - alpha")
        ax.set_ylabel("empirical coverage")
        noise = "noisy" if cls == "dynamic_sequence" else "noise-free"
        ax.set_title(f"{cls} class ({noise}), {rows[0]['episodes']} fresh episodes", fontsize=10)
        ax.set_ylim(0.3, 1.02)
        ax.legend(fontsize=8, loc="lower right")
    ax = axes[2]
    rows = [r for r in table if r["class"] == CLASSES[0]]
    ax.boxplot([r["per_episode"]["values"] for r in rows], showmeans=True)
    ax.plot(np.arange(1, len(rows) + 1), confs, "k_", markersize=20, mew=2, label="1 - alpha")
    ax.set_xticks(np.arange(1, len(rows) + 1), [f"{c:g}" for c in confs])
    ax.set_xlabel("confidence 1 - alpha")
    ax.set_title(f"per-episode coverage, {CLASSES[0]} class", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    p = C.parser("coverage", __doc__)
    p.add_argument("--episodes", type=int, default=None, help="fresh episodes (full 40, quick 3)")
    args = C.finish_args(p, argv)
    C.quiet_logs()
    n = args.episodes if args.episodes is not None else (3 if args.quick else 40)
    max_steps = 60 if args.quick else 300
    C.pretrain([("example", c) for c in CLASSES], jobs=args.jobs)

    tasks = [(cls, i, n, conf, args.seed, max_steps)
             for cls in CLASSES for conf in CONFIDENCES for i in range(n)]
    eps = C.parallel_map(episode, tasks, args.jobs, desc="fresh episodes")
    table = [aggregate(eps, cls, conf, args.seed) for cls in CLASSES for conf in CONFIDENCES]

    calibration = {}
    for cls in CLASSES:
        _, cal = C.model_for(C.build_scenario(("example", cls)))
        s = np.asarray(cal.scores_)
        calibration[cls] = {"n_samples": int(cal.n_samples_), "score_median": float(np.median(s)),
                            "score_max": float(s.max()), "scores_below_1e-9": float(np.mean(s < 1e-9))}
    rows = [{"class": r["class"], "1-alpha": r["confidence"], "Q": r["quantile"], "delta": r["delta"],
             "eps": r["episodes"], "steps": r["steps"], "pooled": r["pooled"]["rate"],
             "boot_ci": r["pooled"]["bootstrap_episodes_ci95"], "ep_mean": r["per_episode"]["mean"],
             "ep_min": r["per_episode"]["min"], "ep>=1-a": r["per_episode"]["share_at_or_above_target"],
             "one/ep": r["one_step_per_episode"]["rate"], "one_ci": r["one_step_per_episode"]["ci95"],
             "by_delta": r["covered_by_delta"]} for r in table]
    C.print_table(rows, list(rows[0]))
    for cls, c in calibration.items():
        print(f"calibration {cls}: {c['n_samples']} scores, median {c['score_median']:.3g}, "
              f"max {c['score_max']:.3g}, share < 1e-9 {c['scores_below_1e-9']:.3g}")
    for e in eps:
        e.pop("scores")
    C.write_json(args.json, {"benchmark": "coverage", "quick": args.quick, "seed": args.seed,
                             "episodes_per_confidence": n, "max_steps": max_steps,
                             "confidences": list(CONFIDENCES), "calibration": calibration,
                             "summary": table, "episodes": eps})
    figure(table, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
