"""Noisy car-like tasks at confidence 0.98 (issue 30): every target reached, no collision?

Tasks from ``kcpmpc.world.scenario.noisy_car_scenario`` (the bicycle, wheelbase 0.3 m, dt 0.1 s,
process noise std 0.005/0.005/0.005/0.01, input noise std 0.05/0.02, two targets across a
6 x 6 m workspace, three random obstacles, movers among them), seeds never tuned on. The default
bilinear model of the class is trained once and calibrated in closed loop (30 episodes) at the
deployed margin for 0.98 (``kcpmpc.pipeline.default_model``); the calibration's fallback steps
(the nominal pass and each deployed pass) are reported beside every run's outcome.

    python benchmarks/noisy_cars.py [--seeds N] [--first S]

Writes benchmarks/results/noisy_cars.json.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from kcpmpc.control import run_scenario
from kcpmpc.core import atomic_write
from kcpmpc.pipeline import default_model, margin_for
from kcpmpc.world.scenario import noisy_car_scenario

CONFIDENCE = 0.98


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first", type=int, default=5000)
    args = ap.parse_args(argv)
    tasks = [noisy_car_scenario(np.random.default_rng(args.first + i)) for i in range(args.seeds)]
    model, cal = default_model(tasks[0], confidence=CONFIDENCE, progress=False)
    deployed = cal.at(CONFIDENCE)
    delta = margin_for(cal, CONFIDENCE)
    runs = []
    print(f"calibration: {cal.runs['fallback_steps']} fallback steps (nominal, "
          f"{sum(e['steps'] for e in cal.runs['episodes'])} steps), deployed passes "
          f"{deployed.fallback_steps}, diverged {len(cal.runs['diverged'])}; margin {delta:.4f} m")
    print(f"{'task':>18} {'termination':>11} {'targets':>7} {'steps':>5} {'collisions':>10} "
          f"{'fallbacks':>9} {'min clearance':>13}")
    for i, task in enumerate(tasks):
        res = run_scenario(task, model, "rg", delta=delta, confidence=CONFIDENCE, seed=i)
        row = {"task": task.name, "seed": args.first + i, "termination": res.termination,
               "targets": f"{res.targets_reached}/{len(task.targets)}", "steps": res.steps,
               "collision_steps": res.collision_steps, "fallback_steps": res.solver_failures,
               "min_clearance": float(res.min_clearance)}
        runs.append(row)
        print(f"{row['task']:>18} {row['termination']:>11} {row['targets']:>7} {row['steps']:>5} "
              f"{row['collision_steps']:>10} {row['fallback_steps']:>9} {row['min_clearance']:>13.4f}")
    out = {"confidence": CONFIDENCE, "delta": float(delta),
           "calibration": {"fallback_steps": cal.runs["fallback_steps"],
                           "steps": sum(e["steps"] for e in cal.runs["episodes"]),
                           "deployed_fallback_steps": deployed.fallback_steps,
                           "diverged": cal.runs["diverged"]},
           "reached": sum(r["termination"] == "reached" for r in runs), "runs": runs}
    path = Path(__file__).parent / "results" / "noisy_cars.json"
    with atomic_write(path) as f:
        json.dump(out, f, indent=1)
    print(f"{out['reached']}/{len(runs)} reached; written {path}")
    return out


if __name__ == "__main__":
    main()
