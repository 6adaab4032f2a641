"""Control-step time with many obstacles: the reference generator and the MPC (nearest-obstacle
slots) in closed loop among N random circles and squares (a fifth of the circles moving), up to
the scenario format's maximum of 1,000.

Workspace 30 m x 30 m (600 x 600 reference cells at 0.05 m), start and target 28 m apart, a
bilinear model (p = 11) trained on random excitation, Delta = 0.05 m. Reported per obstacle
count: the MPC build time, the control step (reference + MPC, ``RunResult.step_ms``) median, p95
and max (the first plan is the max), the reference generator's and the MPC's own medians.

    python benchmarks/scale.py [--json OUT] [--obstacles 10 100 1000] [--steps 100] [--seed 0] [--quick]
"""
from __future__ import annotations

import os
import time

import numpy as np

from kcpmpc.app.experiments import finish_args, parser, print_table, quiet_logs, save_figure, write_json

from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.world.obstacles import Circle, Polygon
from kcpmpc.world.scenario import parse_scenario
from kcpmpc.control.controllers import make_controller, run_scenario

HALF = 15.0


def scene(n: int, seed: int):
    rng = np.random.default_rng(seed)
    start, goal = np.array([-HALF + 1, 0.0]), np.array([HALF - 1, 0.0])
    obstacles = []
    while len(obstacles) < n:
        c = rng.uniform(-HALF, HALF, 2)
        if min(np.linalg.norm(c - start), np.linalg.norm(c - goal)) < 0.6:
            continue
        r = rng.uniform(0.05, 0.15)
        if len(obstacles) % 3 == 2:
            obstacles.append(Polygon(c + r * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])))
        else:
            moving = len(obstacles) % 5 == 0
            obstacles.append(Circle(c, r, velocity=rng.uniform(-0.2, 0.2, 2) if moving else (0, 0)))
    return parse_scenario({
        "name": f"scale_{n}", "system": {"name": "unicycle", "dt": 0.1},
        "start": [start[0], start[1], 0.0], "targets": [goal.tolist()], "tolerance": 0.1,
        "max_steps": 10_000, "workspace": {"lower": [-HALF - 0.5] * 2, "upper": [HALF + 0.5] * 2},
        "obstacles": [o.to_dict() for o in obstacles]})


def figure(rows, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    n = [r["obstacles"] for r in rows]
    for key, label in (("step_median_ms", "control step, median"), ("step_p95_ms", "p95"),
                       ("step_max_ms", "max (first plan)"), ("mpc_median_ms", "MPC alone, median")):
        ax.plot(n, [r[key] for r in rows], "o-", label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("obstacles")
    ax.set_ylabel("ms")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def main(argv=None) -> dict:
    p = parser("scale", __doc__)
    p.add_argument("--obstacles", type=int, nargs="+", default=None,
                   help="obstacle counts (default 10 100 1000; --quick 1000)")
    p.add_argument("--steps", type=int, default=None, help="control steps per run (default 100, --quick 5)")
    args = finish_args(p, argv)
    args.obstacles = args.obstacles or ([1000] if args.quick else [10, 100, 1000])
    args.steps = args.steps or (5 if args.quick else 100)
    quiet_logs()
    rows = []
    model = None
    for n in args.obstacles:
        sc = scene(n, args.seed)
        if model is None:
            data = collect_random(sc.system, 100, 50, seed=args.seed)
            model = make_model("bilinear", sc.system, 11, seed=args.seed).fit_trajectories(data)
        t0 = time.perf_counter()
        ctrl = make_controller("rg", sc, model, 0.05)
        mpc, reference = ctrl.mpc, ctrl.reference
        build = time.perf_counter() - t0
        mpc_ms, ref_ms = [], []
        step, ref_call = mpc.step, reference.__call__

        def timed_step(x, waypoint, t, obstacles=None, **kw):
            s = step(x, waypoint, t, obstacles=obstacles, **kw)
            mpc_ms.append(s.total_ms)
            return s

        class Timed:
            def reset(self):
                reference.reset()

            def __call__(self, *a):
                t1 = time.perf_counter()
                w = ref_call(*a)
                ref_ms.append(1e3 * (time.perf_counter() - t1))
                return w

        mpc.step = timed_step
        res = run_scenario(sc, model, "rg", 0.05, seed=args.seed, max_steps=args.steps,
                           controller_objects=(mpc, Timed()))
        ms = np.asarray(res.step_ms)
        rows.append({"obstacles": n, "build_s": build, "steps": res.steps,
                     "step_median_ms": float(np.median(ms)), "step_p95_ms": float(np.percentile(ms, 95)),
                     "step_max_ms": float(ms.max()), "reference_median_ms": float(np.median(ref_ms)),
                     "mpc_median_ms": float(np.median(mpc_ms)), "collision_steps": res.collision_steps,
                     "solver_failures": res.solver_failures})
    print_table(rows, list(rows[0]))
    figure(rows, args.figure)
    out = {"rows": rows, "workspace_m": 2 * HALF + 1, "steps": args.steps, "seed": args.seed,
           "load_average_1min_at_end": os.getloadavg()[0]}
    write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
