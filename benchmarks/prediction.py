"""Other agents' predictors with and without conformal regions, on reactive crowds in IR-SIM.

Two parts, one JSON (``benchmarks/results/prediction.json``):

* ``timing``: the cost the prediction adds to a control step with ``--agents`` (20) moving
  circles: ``AgentForecaster.observe`` (tracks, prediction, regions, coverage) per predictor,
  and the MPC step with the predicted positions and radii against the step without them (the
  same obstacles, the same states; the slots' nearest-first choice, 16 slots). Medians in ms.
* ``crowd``: reactive-crowd worlds (``kcpmpc.integrations.irsim_tracks.crowd_world_spec``: rvo
  and sfm walkers crossing the robot's path, some wandering; seeds ``--seed`` + i) for a
  differential-drive robot: kcpmpc's ``rg`` controller with constant measured velocity and no
  regions (today's behaviour, ``none``), the CBF-QP peer (``cbf``, ``kcpmpc.control.cbf``) on the
  walkers as IR-SIM measures them (ground truth), and ``rg`` with each predictor's regions at each
  confidence. The predictors and their scores are fitted on tracks recorded as
  ``kcpmpc calibrate-obstacles`` records them (``record_world_tracks``: the robot driven by
  IR-SIM's ``dash``) in ``--calibration-worlds`` other crowd worlds of the generator (seeds from
  10,000 on, never the test worlds); the model of the robot is the world's default
  (``world_model``, cached) with its margin at 0.98. Per configuration: worlds reached with no
  collision step, collision steps split by IR-SIM's judgement (a walker's exact clearance
  negative, the robot's disc outside the box, IR-SIM's own flag), the minimum clearance to the
  walkers and to the box, time to goal, and the regions' observed coverage per horizon step and
  over whole horizons against 1 - alpha. Per-run records go to ``prediction.runs.json``.
* ``lidar`` (``--lidar``, ``--lidar-only``: that part alone, merged into the JSON): the same test
  worlds with a 360-beam lidar2d on the robot (``LIDAR``) and the controller given only what
  ``kcpmpc.perception`` perceives (``run_world(obstacles="lidar")``; IR-SIM judges on the truth):
  ``rg`` with ``--lidar-predictor``'s regions at ``--lidar-confidence`` calibrated on perceived
  tracks against the truth (``record_perceived_runs``, ``ObstacleRegions.fit_perceived``: what
  ``kcpmpc calibrate-obstacles --obstacles lidar`` does) in ``--lidar-calibration-worlds``
  calibration crowds; ``--lidar-configs`` adds ``none`` (no regions) and ``truth-calibrated``
  (the regions calibrated on true tracks, for comparison). Coverage there is judged against the truth
  (``perceived_scores`` of the run's own perceived tracks against the issued radii), and the
  forecaster's time per step on the perceived tracks is reported.
* ``aci`` (``--aci-only``, merged into the JSON): the choice of ``--obstacle-aci``'s step size.
  ``--lidar-predictor``'s regions calibrated on the true tracks of ``--aci-worlds`` sfm crowds are
  replayed on as many shifted crowds (rvo walkers at 0.6-1.0 m/s, ``SHIFTED``) with the
  calibrated radii and with ``LaggedACI`` at each step size of ``ACI_GAMMAS``: coverage per step
  and over whole horizons, and the mean step-N radius.
* the figure (``--figure``, default ``benchmarks/results/prediction.png``): one crowd step with
  the regions drawn (``kcpmpc.app.plotting.plot_regions``), the first test world under
  ``--figure-config`` (``--figure-only``: that alone).

    python benchmarks/prediction.py [--worlds 20] [--agents 20] [--calibration-worlds 10]
                                    [--confidences 0.9 0.95] [--predictors cv ctrv learned]
                                    [--seed 0] [--json OUT] [--timing-only | --crowd-only]
                                    [--jobs 2] [--figure PNG] [--figure-config ctrv@0.95]
                                    [--lidar | --lidar-only] [--lidar-predictor learned]
                                    [--aci-only] [--merge] [--crowd-key KEY] [--no-baselines]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from kcpmpc.app import experiments as C
from kcpmpc.control.mpc import MPC, MPCSettings
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.perception import Perception
from kcpmpc.prediction import AgentForecaster, ObstacleRegions, predictor_names
from kcpmpc.world.obstacles import Circle
from kcpmpc.world.systems import Unicycle

HERE = Path(__file__).resolve().parent
# this directory's benchmarks/irsim.py would shadow IR-SIM's package ``irsim``: off the path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != str(HERE)]
RECORDS = ("runs", "lidar_runs", "crowd_braking_runs")   # per-run records: beside the summary
CONFIDENCE = 0.98   # the robot's own margin Delta, as in benchmarks/irsim.py
ROBOT = {"kinematics": {"name": "diff"}, "shape": {"name": "circle", "radius": 0.2}, "goal_threshold": 0.15,
         "vel_min": [-1.0, -2.0], "vel_max": [1.0, 2.0], "acce": [2.0, 4.0]}
LIDAR = {"type": "lidar2d", "range_min": 0, "range_max": 6, "angle_range": 6.2832, "number": 360,
         "noise": True, "std": 0.02}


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
    forecast (module docstring); the forecaster's also in process CPU time (``forecaster_cpu_ms``:
    what a shared machine's other processes do not inflate)."""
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
        times, cpu = [], []
        for t in range(steps):
            now = np.array([w[t] for w in walkers])
            t0, c0 = time.perf_counter(), time.process_time()
            fc.observe(now)
            times.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.process_time() - c0))
        out["forecaster_ms"][name] = float(np.median(times))
        out.setdefault("forecaster_cpu_ms", {})[name] = float(np.median(cpu))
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


def crowd_world(seed: int, n_agents: int, name: str, lidar: bool = False):
    """Crowd world ``seed``; with ``lidar`` the same world with ``LIDAR`` on the robot."""
    from kcpmpc.integrations import world_from_dict
    from kcpmpc.integrations.irsim_tracks import crowd_world_spec
    robot = {**ROBOT, "sensors": [LIDAR]} if lidar else ROBOT
    return world_from_dict(crowd_world_spec(seed, robot, n_agents=n_agents), name)


def robot_model(world):
    from kcpmpc.integrations import world_model
    from kcpmpc.pipeline import margin_for
    model, calibration = world_model(world, progress=False)
    return model, margin_for(calibration, CONFIDENCE)


def calibration_tracks(seed: int, n_agents: int) -> list:
    """The walkers' tracks of one calibration crowd world (``record_world_tracks``: the robot
    driven by IR-SIM's ``dash`` toward its goal, the world's ``max_steps``), as
    ``kcpmpc calibrate-obstacles`` records them."""
    C.quiet_logs()
    from kcpmpc.integrations.irsim_tracks import record_world_tracks
    w = crowd_world(10_000 + seed, n_agents, f"crowd-cal-{seed}")
    return record_world_tracks(w, n_worlds=1, seed=20_000 + seed, jitter=0.0)


def all_tracks(args) -> list:
    """The tracks of the ``--calibration-worlds`` calibration crowds."""
    return [t for ts in C.parallel_map(calibration_tracks, [(i, args.crowd) for i in range(args.calibration_worlds)],
                                       jobs=args.jobs, desc="calibration crowds") for t in ts]


def outcome_row(key: str, world: str, res, judged) -> dict:
    """One run's row: reached, collision steps split by cause from the plant's judgements
    (obstacle clearance, box clearance, IR-SIM's flag per step), clearances, time, ms per step."""
    J = np.asarray(judged[:res.steps + 1], dtype=float)[1:]
    return {"config": key, "world": world, "reached": bool(res.reached_all),
            "collision_steps": int(res.collision_steps),
            "obstacle_steps": int((J[:, 0] < 0).sum()), "box_steps": int((J[:, 1] < 0).sum()),
            "irsim_flag_steps": int((J[:, 2] > 0).sum()),
            "min_clearance": float(res.min_clearance), "min_box_clearance": float(J[:, 1].min()),
            "time_s": float(res.steps * res.dt) if res.reached_all else None,
            "ms_median": float(np.median(res.step_ms)) if len(res.step_ms) else None}


def crowd_run(world_seed: int, n_agents: int, key: str, controller: str, regions, confidence: float) -> dict:
    """One run on a test crowd world, judged by IR-SIM, with the judgement's parts."""
    C.quiet_logs()
    from kcpmpc.integrations import run_world
    w = crowd_world(world_seed, n_agents, f"crowd-{world_seed}")
    model, delta = (None, 0.0) if controller == "cbf" else robot_model(w)
    fc = None if regions is None else AgentForecaster(regions, confidence)
    res, plant = run_world(w, controller, model, delta=delta, seed=0, forecaster=fc, return_plant=True)
    row = outcome_row(key, w.name, res, plant.judged)
    if fc is not None:
        row["coverage"] = fc.coverage()
    return row


def coverage_summary(rows: list) -> dict:
    """Coverage pooled over the runs: per step (resolved predictions inside their regions) and
    over whole horizons, with each world's per-step coverage at the last step (its spread)."""
    res_k = np.sum([r["coverage"]["resolved"] for r in rows], axis=0)
    ins_k = np.sum([[0.0 if c is None else c * n for c, n in zip(r["coverage"]["per_step"],
                                                                 r["coverage"]["resolved"])]
                    for r in rows], axis=0)
    hz = sum(r["coverage"]["horizons"] for r in rows)
    joint = sum((r["coverage"]["joint"] or 0.0) * r["coverage"]["horizons"] for r in rows)
    last = [r["coverage"]["per_step"][-1] for r in rows if r["coverage"]["per_step"][-1] is not None]
    return {"coverage_per_step": (ins_k / np.maximum(res_k, 1)).tolist(), "resolved_per_step": res_k.tolist(),
            "coverage_joint": joint / max(hz, 1), "horizons": int(hz),
            "worst_world_last_step": float(min(last)) if last else None}


def summarise(rows: list) -> dict:
    clean = [r["reached"] and r["collision_steps"] == 0 for r in rows]
    done = [r["time_s"] for r in rows if r["reached"]]
    return {"runs": len(rows), "reached_clean": int(sum(clean)), "reached": int(sum(r["reached"] for r in rows)),
            "collision_runs": int(sum(r["collision_steps"] > 0 for r in rows)),
            "collision_steps": int(sum(r["collision_steps"] for r in rows)),
            "obstacle_steps": int(sum(r["obstacle_steps"] for r in rows)),
            "box_steps": int(sum(r["box_steps"] for r in rows)),
            "irsim_flag_steps": int(sum(r["irsim_flag_steps"] for r in rows)),
            "min_clearance": float(min(r["min_clearance"] for r in rows)),
            "min_box_clearance": float(min(r["min_box_clearance"] for r in rows)),
            "time_to_goal_median_s": float(np.median(done)) if done else None}


def crowd(args) -> dict:
    C.quiet_logs()
    first = crowd_world(args.seed, args.crowd, f"crowd-{args.seed}")
    _, delta = robot_model(first)   # the robot's model trained and cached before the workers
    tracks = all_tracks(args)
    regions = {p: ObstacleRegions(p, horizon=10).fit(tracks, first.dt) for p in args.predictors}
    configs = ([] if args.no_baselines else [("none", "rg", None, 0.0), ("cbf", "cbf", None, 0.0)])
    configs += [(f"{p}@{c:g}", "rg", p, c) for p in args.predictors for c in args.confidences]
    seeds = [args.seed + i for i in range(args.worlds)]
    tasks = [(s, args.crowd, key, ctrl, None if p is None else regions[p], c)
             for key, ctrl, p, c in configs for s in seeds]
    with C.Timer() as timer:
        runs = C.parallel_map(crowd_run, tasks, jobs=args.jobs, desc="crowd runs")
    results = {}
    for key, _, p, c in configs:
        mine = [r for r in runs if r["config"] == key]
        summary = summarise(mine)
        if p is not None:
            summary.update(coverage_summary(mine), nominal=c, per_step_nominal=1 - (1 - c) / 10,
                           radii=regions[p].radii(c).tolist())
        results[key] = summary
    by = {(r["config"], r["world"]): r for r in runs}
    fewer = {} if "none" not in results else {
        key: int(sum(by[(key, w)]["collision_steps"] < by[("none", w)]["collision_steps"]
                     for w in {r["world"] for r in runs}))
        for key in results if key != "none"}
    return {"worlds": [f"crowd-{s}" for s in seeds], "walkers": args.crowd,
            "calibration_worlds": args.calibration_worlds, "calibration_tracks": len(tracks),
            "calibration_scores": {p: int(len(r.scores_)) for p, r in regions.items()},
            "delta": delta, "seconds": timer.seconds, "configs": results,
            "worlds_with_fewer_collision_steps_than_none": fewer, "runs": runs}, regions


# -- the perception layer's tracks ------------------------------------------------------------------
class RecordingPerception(Perception):
    """A ``Perception`` that keeps what it gave at every scan (the run's ``PerceivedRun``)."""

    def reset(self) -> None:
        super().reset()
        self.log: list = []

    def update(self, scan):
        out = super().update(scan)
        self.log.append(out)
        return out


class TimedForecaster(AgentForecaster):
    """An ``AgentForecaster`` that times its ``observe`` (ms per step)."""

    def reset(self) -> None:
        super().reset()
        self.ms: list = []

    def observe(self, positions, ids=None):
        t0 = time.perf_counter()
        out = super().observe(positions, ids)
        self.ms.append(1e3 * (time.perf_counter() - t0))
        return out


def perceived_calibration(seed: int, n_agents: int) -> list:
    """The perception layer's runs in one calibration crowd world with the lidar (the robot
    driven by ``dash``), as ``kcpmpc calibrate-obstacles --obstacles lidar`` records them."""
    C.quiet_logs()
    from kcpmpc.integrations.irsim_tracks import record_perceived_runs
    w = crowd_world(10_000 + seed, n_agents, f"crowd-cal-{seed}-lidar", lidar=True)
    return record_perceived_runs(w, n_worlds=1, seed=20_000 + seed, jitter=0.0)


def lidar_run(world_seed: int, n_agents: int, key: str, regions, confidence: float) -> dict:
    """One run with the controller given the perceived obstacles; coverage against the truth."""
    C.quiet_logs()
    from kcpmpc.integrations import run_world
    from kcpmpc.integrations.irsim_tracks import perceived_run
    from kcpmpc.prediction import perceived_scores
    truth = crowd_world(world_seed, n_agents, f"crowd-{world_seed}")
    w = crowd_world(world_seed, n_agents, f"crowd-{world_seed}-lidar", lidar=True)
    model, delta = robot_model(truth)
    fc = None if regions is None else TimedForecaster(regions, confidence)
    perception = RecordingPerception()
    res, seen = run_world(w, "rg", model, delta=delta, seed=0, forecaster=fc, return_plant=True,
                          obstacles="lidar", perception=perception)
    row = outcome_row(key, truth.name, res, seen.plant.judged)
    if fc is not None:
        T = min(len(perception.log), len(res.trajectory))
        run = perceived_run(seen.plant, perception.log[:T], np.asarray(res.trajectory)[:T, :2])
        try:
            scores, _ = perceived_scores(regions.predictor_, [run], int(regions.horizon))
        except ValueError:   # no perceived track long enough in this run
            scores = np.zeros((0, int(regions.horizon)))
        inside = scores <= fc.base[None]
        row["truth_coverage"] = {"per_step": inside.mean(axis=0).tolist() if len(scores) else None,
                                 "joint": float(inside.all(axis=1).mean()) if len(scores) else None,
                                 "windows": int(len(scores))}
        row["forecaster_ms_median"] = float(np.median(fc.ms)) if fc.ms else None
        row["tracked_max"] = int(max(seen.track_counts)) if seen.track_counts else 0
    return row


def lidar(args) -> dict:
    """The ``lidar`` part (module docstring)."""
    C.quiet_logs()
    first = crowd_world(args.seed, args.crowd, f"crowd-{args.seed}")
    robot_model(first)
    dt, p, c = first.dt, args.lidar_predictor, args.lidar_confidence
    n_cal = args.lidar_calibration_worlds or args.calibration_worlds
    with C.Timer() as cal_timer:
        wanted = "perceived-calibrated" in args.lidar_configs
        runs = [r for rs in C.parallel_map(perceived_calibration, [(i, args.crowd) for i in range(n_cal if wanted else 0)],
                                           jobs=args.jobs, desc="perceived calibration crowds") for r in rs]
        perceived = ObstacleRegions(p, horizon=10).fit_perceived(runs, dt) if wanted else None
        on_truth = (ObstacleRegions(p, horizon=10).fit(all_tracks(args), dt)
                    if "truth-calibrated" in args.lidar_configs else None)
    known = {"none": ("lidar none", None),
             "perceived-calibrated": (f"lidar {p}@{c:g} perceived-calibrated", perceived),
             "truth-calibrated": (f"lidar {p}@{c:g} truth-calibrated", on_truth)}
    configs = [known[k] for k in args.lidar_configs]
    seeds = [args.seed + i for i in range(args.worlds)]
    with C.Timer() as timer:
        rows = C.parallel_map(lidar_run, [(s, args.crowd, key, reg, c) for key, reg in configs for s in seeds],
                              jobs=args.jobs, desc="lidar runs")
    results = {}
    for key, reg in configs:
        mine = [r for r in rows if r["config"] == key]
        summary = summarise(mine)
        if reg is not None:
            cov = [r["truth_coverage"] for r in mine if r["truth_coverage"]["windows"]]
            n = np.array([v["windows"] for v in cov], dtype=float)
            summary.update(
                radii=reg.radii(c).tolist(), nominal=c, per_step_nominal=1 - (1 - c) / 10,
                truth_coverage_per_step=(np.sum([np.array(v["per_step"]) * k for v, k in zip(cov, n)], axis=0)
                                         / n.sum()).tolist(),
                truth_coverage_joint=float(sum(v["joint"] * k for v, k in zip(cov, n)) / n.sum()),
                windows=int(n.sum()),
                forecaster_ms_median=float(np.median([r["forecaster_ms_median"] for r in mine
                                                      if r["forecaster_ms_median"] is not None])),
                tracked_max=int(max(r["tracked_max"] for r in mine)))
        summary["step_ms_median"] = float(np.median([r["ms_median"] for r in mine if r["ms_median"] is not None]))
        results[key] = summary
    return {"worlds": [f"crowd-{s}" for s in seeds], "lidar": LIDAR, "predictor": p, "confidence": c,
            "calibration_worlds": n_cal, "calibration_perceived_tracks":
            int(sum(len(r.tracks) for r in runs)), "calibration_scores": None if perceived is None else int(len(perceived.scores_)),
            "calibration_seconds": cal_timer.seconds, "seconds": timer.seconds, "configs": results,
            "runs": rows}


# -- the ACI step size under a shifted crowd ----------------------------------------------------------
ACI_GAMMAS = (0.001, 0.005, 0.01, 0.02, 0.05)
SHIFTED = {"behaviours": ("rvo",), "speed": (0.6, 1.0)}   # the test crowds: rvo walkers, faster
CALIBRATED = {"behaviours": ("sfm",)}                      # the calibration crowds: sfm walkers


def shifted_tracks(seed: int, n_agents: int, shifted: bool) -> list:
    """The walkers' true tracks (T, M, 2) of one crowd world of the ACI experiment (robot driven
    by ``dash``): sfm walkers at the generator's speeds, or (``shifted``) faster rvo walkers."""
    C.quiet_logs()
    from kcpmpc.integrations import world_from_dict
    from kcpmpc.integrations.irsim_tracks import crowd_world_spec, record_world_tracks
    spec = crowd_world_spec(seed, ROBOT, n_agents=n_agents, **(SHIFTED if shifted else CALIBRATED))
    w = world_from_dict(spec, f"crowd-aci-{seed}-{'rvo' if shifted else 'sfm'}")
    return [np.stack(record_world_tracks(w, n_worlds=1, seed=30_000 + seed, jitter=0.0), axis=1)]


def aci(args) -> dict:
    """The ``aci`` part: the predictor's regions calibrated on sfm crowds, replayed on shifted
    crowds (faster rvo walkers) with the calibrated radii and with ``LaggedACI`` at each step size
    of ``ACI_GAMMAS``: per-step and whole-horizon coverage against 1 - alpha, and the mean step-N
    radius (what the coverage costs)."""
    C.quiet_logs()
    n = args.aci_worlds
    cal = C.parallel_map(shifted_tracks, [(40_000 + i, args.crowd, False) for i in range(n)], jobs=args.jobs,
                         desc="ACI calibration crowds (sfm)")
    test = C.parallel_map(shifted_tracks, [(50_000 + i, args.crowd, True) for i in range(n)], jobs=args.jobs,
                          desc="ACI test crowds (rvo, faster)")
    dt = crowd_world(args.seed, args.crowd, f"crowd-{args.seed}").dt
    out: dict = {"calibration": "sfm walkers", "test": f"rvo walkers at {SHIFTED['speed']} m/s",
                 "worlds": n, "predictor": args.lidar_predictor, "confidence": args.lidar_confidence,
                 "per_step_nominal": 1 - (1 - args.lidar_confidence) / 10, "gammas": {}}
    tracks = [P[:, j] for rs in cal for P in rs for j in range(P.shape[1])]
    regions = ObstacleRegions(args.lidar_predictor, horizon=10).fit(tracks, dt)
    for gamma in (None, *ACI_GAMMAS):
        resolved, inside, hz, covered, last = np.zeros(10), np.zeros(10), 0, 0, []
        for rs in test:
            for P in rs:
                fc = AgentForecaster(regions, args.lidar_confidence, gamma)
                for t in range(len(P)):
                    _, R = fc.observe(P[t])
                    last.append(float(R[:, -1].max()))
                c = fc.coverage()
                resolved += c["resolved"]
                inside += [0.0 if v is None else v * k for v, k in zip(c["per_step"], c["resolved"])]
                hz += c["horizons"]
                covered += (c["joint"] or 0.0) * c["horizons"]
        out["gammas"]["none" if gamma is None else f"{gamma:g}"] = {
            "coverage_per_step": (inside / np.maximum(resolved, 1)).tolist(),
            "coverage_joint": covered / max(hz, 1), "horizons": int(hz),
            "mean_last_radius": float(np.mean(last))}
    return out


class RecordingForecaster(AgentForecaster):
    """An ``AgentForecaster`` that keeps what it observed and issued at every step (the figure)."""

    def reset(self) -> None:
        super().reset()
        self.log: list = []

    def observe(self, positions):
        predicted, radii = super().observe(positions)
        self.log.append((np.array(positions, dtype=float), predicted.copy(), radii.copy()))
        return predicted, radii


def figure(args, regions: dict, path) -> dict:
    """One crowd step with the regions drawn: the first test world under ``--figure-config``,
    at the step (after the first second, when every walker has a region) with the most walkers
    within 2 m of the robot, the closest approach among those."""
    from kcpmpc.app.plotting import plot_regions
    from kcpmpc.integrations import run_world
    from kcpmpc.integrations.irsim_tracks import crowd_world_spec
    predictor, confidence = args.figure_config.split("@")
    w = crowd_world(args.seed, args.crowd, f"crowd-{args.seed}")
    model, delta = robot_model(w)
    fc = RecordingForecaster(regions[predictor], float(confidence))
    res = run_world(w, "rg", model, delta=delta, seed=0, forecaster=fc)
    first = int(round(1.0 / w.dt))
    p = np.asarray(res.trajectory)[:, :2]
    near = [int((np.hypot(*(fc.log[i][0] - p[i]).T) < 2.0).sum()) for i in range(res.steps)]
    step = min(range(first, res.steps), key=lambda i: (-near[i], res.clearance[i]))
    now, P, R = fc.log[step]
    sizes = [ob["shape"]["radius"] for ob in crowd_world_spec(args.seed, ROBOT, n_agents=args.crowd)["obstacle"]]
    obstacles = [Circle(p, r) for p, r in zip(now, sizes)]
    fig = plot_regions(w.scenario, res, step, obstacles, P, R, extent=2.5,
                       title=f"{w.name}, {predictor} at {confidence}: t = {step * w.dt:.1f} s "
                             f"({near[step]} walkers within 2 m, clearance {res.clearance[step]:.2f} m)")
    C.save_figure(fig, path)
    print(f"wrote {path}")
    return {"world": w.name, "config": args.figure_config, "step": step, "path": str(Path(path).name)}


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
    ap.add_argument("--crowd-only", action="store_true", help="skip the timing part")
    ap.add_argument("--jobs", type=int, default=1, help="parallel runs")
    ap.add_argument("--figure", default=str(HERE / "results" / "prediction.png"),
                    help="the figure of one crowd step with the regions")
    ap.add_argument("--figure-config", default="ctrv@0.95", help="PREDICTOR@CONFIDENCE of the figure")
    ap.add_argument("--figure-only", action="store_true",
                    help="only the figure (the calibration tracks recorded again); no JSON")
    ap.add_argument("--lidar", action="store_true", help="also the lidar part")
    ap.add_argument("--merge", action="store_true", help="update the JSON's parts run now, keep the others")
    ap.add_argument("--crowd-key", default="crowd", help="the JSON key of the crowd part (default crowd)")
    ap.add_argument("--no-baselines", action="store_true", help="the crowd part without none and cbf")
    ap.add_argument("--no-figure", action="store_true", help="the crowd part without the figure")
    ap.add_argument("--lidar-only", action="store_true",
                    help="only the lidar part, merged into the JSON's other parts")
    ap.add_argument("--lidar-predictor", default="learned", choices=predictor_names())
    ap.add_argument("--lidar-calibration-worlds", type=int, default=None,
                    help="calibration crowds of the lidar part (default --calibration-worlds)")
    ap.add_argument("--lidar-configs", nargs="+", default=["perceived-calibrated"],
                    choices=["none", "perceived-calibrated", "truth-calibrated"],
                    help="the lidar part's configurations (default perceived-calibrated)")
    ap.add_argument("--lidar-confidence", type=float, default=0.9,
                    help="the confidence of the lidar and ACI parts")
    ap.add_argument("--aci-only", action="store_true",
                    help="only the ACI step-size experiment, merged into the JSON's other parts")
    ap.add_argument("--aci-worlds", type=int, default=6, help="crowds of each kind in the ACI experiment")
    args = ap.parse_args()
    if args.aci_only:
        path = Path(args.json)
        out = C.load_results(path) if path.exists() else {}
        out["aci"] = aci(args)
        C.print_table([{"gamma": g, "coverage_joint": v["coverage_joint"], "step1": v["coverage_per_step"][0],
                        "step10": v["coverage_per_step"][-1], "mean_last_radius": v["mean_last_radius"]}
                       for g, v in out["aci"]["gammas"].items()],
                      ["gamma", "coverage_joint", "step1", "step10", "mean_last_radius"])
        C.write_json(args.json, out, RECORDS)
        return
    if args.lidar_only:
        path = Path(args.json)
        out = C.load_results(path) if path.exists() else {}
        part = lidar(args)
        if args.merge and "lidar" in out:   # configurations run now beside those run before
            now = set(part["configs"])
            runs = [r for r in out.get("lidar_runs", []) if r["config"] not in now] + part["runs"]
            part = {**out["lidar"], "configs": {**out["lidar"]["configs"], **part["configs"]}, "runs": runs}
        out["lidar"] = part
        out["lidar_runs"] = out["lidar"].pop("runs")
        rows = [{"config": k, **{c: v.get(c) for c in ("reached_clean", "collision_steps", "box_steps",
                                                        "min_clearance", "truth_coverage_joint")}}
                for k, v in out["lidar"]["configs"].items()]
        C.print_table(rows, list(rows[0]))
        C.write_json(args.json, out, RECORDS)
        return
    if args.figure_only:
        C.quiet_logs()
        predictor = args.figure_config.split("@")[0]
        dt = crowd_world(args.seed, args.crowd, f"crowd-{args.seed}").dt
        figure(args, {predictor: ObstacleRegions(predictor, horizon=10).fit(all_tracks(args), dt)}, args.figure)
        return
    path = Path(args.json)
    out: dict = C.load_results(path) if args.merge and path.exists() else {}
    if not args.crowd_only:
        out["timing"] = timing(args.agents, args.steps, args.seed)
        print("timing:", out["timing"])
    if not args.timing_only:
        key = args.crowd_key
        out[key], regions = crowd(args)
        out["runs" if key == "crowd" else f"{key}_runs"] = out[key].pop("runs")
        rows = [{"config": k, **{c: v.get(c) for c in ("reached_clean", "collision_steps", "box_steps",
                                                        "min_clearance", "time_to_goal_median_s",
                                                        "coverage_joint")}}
                for k, v in out[key]["configs"].items()]
        C.print_table(rows, list(rows[0]))
        if not args.no_figure:
            out[key]["figure"] = figure(args, regions, args.figure)
    if args.lidar:
        out["lidar"] = lidar(args)
        out["lidar_runs"] = out["lidar"].pop("runs")
    C.write_json(args.json, out, RECORDS)


if __name__ == "__main__":
    main()
