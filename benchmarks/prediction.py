"""Other agents' predictors with and without conformal regions, on reactive crowds in IR-SIM.

Two parts, one JSON (``benchmarks/results/prediction.json``):

* ``timing``: the cost the prediction adds to a control step with ``--agents`` (20) moving
  circles: ``AgentForecaster.observe`` (tracks, prediction, regions, coverage) per predictor,
  and the MPC step with the predicted positions and radii against the step without them (the
  same obstacles, the same states; the slots' nearest-first choice, 16 slots). Medians in ms.
* ``crowd``: reactive-crowd worlds (``kcpmpc.integrations.irsim_tracks.crowd_world_spec``: rvo
  and sfm walkers crossing the robot's path, some wandering; seeds ``--seed`` + i) for a
  differential-drive robot, kcpmpc's ``rg`` controller with constant measured velocity and no
  regions (today's behaviour, ``none``) against each predictor with regions at each confidence.
  The predictors and their scores are fitted on tracks recorded in ``--calibration-worlds`` other
  crowd worlds of the generator (seeds from 10,000 on, never the test worlds); the model of the
  robot is the world's default (``world_model``, cached). Per configuration: worlds reached with
  no collision step, collision steps, minimum clearance, time to goal, and the regions' observed
  coverage per horizon step and over whole horizons against 1 - alpha.

    python benchmarks/prediction.py [--worlds 20] [--agents 20] [--calibration-worlds 10]
                                    [--confidences 0.9 0.95] [--predictors cv ctrv learned]
                                    [--seed 0] [--json OUT] [--timing-only]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from kcpmpc.app.experiments import write_json
from kcpmpc.control.mpc import MPC, MPCSettings
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.prediction import AgentForecaster, ObstacleRegions, predictor_names
from kcpmpc.world.obstacles import Circle
from kcpmpc.world.systems import Unicycle

HERE = Path(__file__).resolve().parent
# this directory's benchmarks/irsim.py would shadow IR-SIM's package ``irsim``: off the path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != str(HERE)]
ROBOT = {"kinematics": {"name": "diff"}, "shape": {"name": "circle", "radius": 0.2}, "goal_threshold": 0.15,
         "vel_min": [-1.0, -2.0], "vel_max": [1.0, 2.0], "acce": [2.0, 4.0]}


def synthetic_tracks(rng, n, T):
    out = []
    for _ in range(n):
        p, th, w = rng.uniform(-4, 4, 2), rng.uniform(-np.pi, np.pi), rng.normal(0, 0.1)
        track = [p.copy()]
        for _ in range(T - 1):
            if rng.random() < 0.1:
                w = rng.normal(0, 0.15)
            th += w
            p = p + 0.05 * np.array([np.cos(th), np.sin(th)])
            track.append(p.copy())
        out.append(np.array(track))
    return out


def timing(n_agents: int, steps: int, seed: int) -> dict:
    """Medians (ms) of the forecaster per predictor and of the MPC step with and without the
    forecast (module docstring)."""
    rng = np.random.default_rng(seed)
    system = Unicycle()
    model = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 40, 40, seed=seed))
    tracks = synthetic_tracks(rng, 40, 80)
    walkers = synthetic_tracks(rng, n_agents, steps + 1)
    obstacles = [Circle(w[0] + [6.0, 0.0], 0.25, velocity=[0.1, 0.0]) for w in walkers]
    out: dict = {"agents": n_agents, "steps": steps, "forecaster_ms": {}}
    forecasters = {}
    for name in predictor_names():
        fc = AgentForecaster(ObstacleRegions(name, horizon=10).fit(tracks, system.dt), 0.9)
        times = []
        for t in range(steps):
            now = np.array([w[t] for w in walkers])
            t0 = time.perf_counter()
            fc.observe(now)
            times.append(1e3 * (time.perf_counter() - t0))
        out["forecaster_ms"][name] = float(np.median(times))
        forecasters[name] = fc
    mpc = MPC(model, system, obstacles, radius=0.2, delta=0.05, settings=MPCSettings())
    fc = AgentForecaster(ObstacleRegions("ctrv", horizon=10).fit(tracks, system.dt), 0.9)
    with_fc, without = [], []
    x = np.array([0.0, 0.0, 0.0])
    for t in range(steps):
        snap = [o.translated(w[t] + [6.0, 0.0] - o.reference_point) for o, w in zip(obstacles, walkers)]
        P, R = fc.observe(np.array([o.reference_point for o in snap]))
        for flag, record in ((False, without), (True, with_fc)):
            mpc.reset()
            mpc.step(x, np.array([3.0, 0.0]), 0.0, snap)     # a previous plan, as in closed loop
            t0 = time.perf_counter()
            if flag:
                mpc.step(x, np.array([3.0, 0.0]), 0.0, snap, predicted=P, radii=R)
            else:
                mpc.step(x, np.array([3.0, 0.0]), 0.0, snap)
            record.append(1e3 * (time.perf_counter() - t0))
    out["mpc_step_ms"] = {"without": float(np.median(without)), "with_forecast": float(np.median(with_fc))}
    out["added_ms"] = {name: ms + out["mpc_step_ms"]["with_forecast"] - out["mpc_step_ms"]["without"]
                       for name, ms in out["forecaster_ms"].items()}
    return out


def crowd(args) -> dict:
    from kcpmpc.integrations import run_world, world_from_dict, world_model
    from kcpmpc.integrations.irsim_tracks import crowd_world_spec, record_world_tracks

    def world(seed, name):
        return world_from_dict(crowd_world_spec(seed, ROBOT, n_agents=args.crowd), name)

    tests = [world(args.seed + i, f"crowd-{args.seed + i}") for i in range(args.worlds)]
    tracks = []
    for i in range(args.calibration_worlds):
        tracks += record_world_tracks(world(10_000 + i, f"crowd-cal-{i}"), n_worlds=1, seed=20_000 + i,
                                      jitter=0.0)
    dt = tests[0].dt
    model, calibration = world_model(tests[0])
    from kcpmpc.pipeline import margin_for
    delta = margin_for(calibration, 0.98)
    configs = [("none", None, 0.0)] + [(p, p, c) for p in args.predictors for c in args.confidences]
    results = {}
    for label, predictor, confidence in configs:
        key = label if predictor is None else f"{label}@{confidence:g}"
        regions = None if predictor is None else ObstacleRegions(predictor, horizon=10).fit(tracks, dt)
        rows = []
        for w in tests:
            fc = None if regions is None else AgentForecaster(regions, confidence)
            res = run_world(w, "rg", model, delta=delta, seed=0, forecaster=fc)
            row = {"world": w.name, "reached": bool(res.reached_all), "collision_steps": int(res.collision_steps),
                   "min_clearance": float(res.min_clearance), "time_s": float(res.steps * res.dt)
                   if res.reached_all else None}
            if fc is not None:
                row["coverage"] = fc.coverage()
                row["radii"] = fc.base.tolist()
            rows.append(row)
            print(key, row["world"], row["reached"], row["collision_steps"], round(row["min_clearance"], 3))
        clean = [r["reached"] and r["collision_steps"] == 0 for r in rows]
        summary = {"reached_clean": float(np.mean(clean)), "collision_steps": int(sum(r["collision_steps"] for r in rows)),
                   "min_clearance": float(min(r["min_clearance"] for r in rows))}
        if regions is not None:
            res_k = np.sum([r["coverage"]["resolved"] for r in rows], axis=0)
            ins_k = np.sum([[0 if c is None else c * n for c, n in zip(r["coverage"]["per_step"],
                                                                        r["coverage"]["resolved"])]
                            for r in rows], axis=0)
            hz = sum(r["coverage"]["horizons"] for r in rows)
            joint = sum((r["coverage"]["joint"] or 0.0) * r["coverage"]["horizons"] for r in rows)
            summary.update({"coverage_per_step": (ins_k / np.maximum(res_k, 1)).tolist(),
                            "coverage_joint": joint / max(hz, 1), "nominal": confidence,
                            "radii": regions.radii(confidence).tolist()})
        results[key] = {"summary": summary, "runs": rows}
    return {"worlds": [w.name for w in tests], "calibration_tracks": len(tracks), "delta": delta,
            "configs": results}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=20)
    ap.add_argument("--crowd", type=int, default=8, help="walkers per crowd world")
    ap.add_argument("--agents", type=int, default=20, help="agents of the timing part")
    ap.add_argument("--steps", type=int, default=300, help="steps of the timing part")
    ap.add_argument("--calibration-worlds", type=int, default=10)
    ap.add_argument("--confidences", type=float, nargs="+", default=[0.9, 0.95])
    ap.add_argument("--predictors", nargs="+", default=list(predictor_names()), choices=predictor_names())
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=str(HERE / "results" / "prediction.json"))
    ap.add_argument("--timing-only", action="store_true")
    args = ap.parse_args()
    out = {"timing": timing(args.agents, args.steps, args.seed)}
    print("timing:", out["timing"])
    if not args.timing_only:
        out["crowd"] = crowd(args)
    write_json(args.json, out)


if __name__ == "__main__":
    main()
