"""The run commands of ``kcpmpc``: ``run`` (one scenario, IR-SIM world or PyBullet plant in closed
loop), ``sweep`` (the paper's comparisons on one scenario) and ``demo`` (the paper's Figure 2 task):
each command's options, then its work, and the summary line of every run.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..core import add_parallel_arguments, names
from .cli_common import (COLLISION_STATUS, SUMMARY_LOGGER, UsageError, check_outputs, confidence_arg, documents,
                         log, mpc_options, pac_delta_arg, parse_params, positive_int, save_figure, scenario_arg,
                         seed_arg, write_json)
from .cli_margins import (calibrated_model, calibration_tolerance, guarantee_params, health_record, model_for,
                          set_guarantee, uncalibrated_model)
from .cli_obstacles import add_prediction_arguments, obstacle_forecaster, obstacle_record

__all__: List[str] = []

SWEEP_CONFIDENCES = (0.98, 0.5, 0.1, 0.0)


# -- options ----------------------------------------------------------------------------------------
def _robot_run_args(q, system_names: List[str]) -> None:
    """A user's robot on any task, in its own units: --system, --param, --mpc."""
    q.add_argument("--system", default=None, choices=system_names, metavar="NAME",
                   help="run the task with this robot (a registered system or one an "
                   "installed package declares; the start pose mapped onto its position and "
                   "heading, other states at rest); known: " + ", ".join(system_names))
    q.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter of --system's constructor (repeatable)")
    q.add_argument("--mpc", type=mpc_options, default={}, metavar="KEY=VALUE,...",
                   help="MPC settings over the scenario's \"mpc\" and the system's defaults: "
                   "horizon, position_weight, terminal_weight, input_weight, rate_weight, proximal_weight "
                   "(weights on inputs in units of their half range; a number or [one, per, "
                   "input]), length_scale [m], terminal (true: the plan ends at rest; false), "
                   "e.g. horizon=15,input_weight=0.1")


def _run_args(q, scenario_help: str, system_names: List[str]) -> None:
    """The options ``run`` and ``sweep`` share: the scenario, the model and its calibration runs, the robot."""
    q.add_argument("scenario", help=scenario_help)
    group = q.add_mutually_exclusive_group()
    group.add_argument("--lift", default="bilinear", choices=names.LIFT_NAMES,
                       help="lift of the default model (trained, calibrated and cached)")
    group.add_argument("--model", help="a model file from `kcpmpc train`")
    q.add_argument("--seed", type=seed_arg, default=0,
                   help="seed of the run's noise and of the default model (default 0)")
    q.add_argument("--no-cache", action="store_true", help="retrain the default model")
    q.add_argument("--calibration-runs", type=positive_int, default=30, metavar="N",
                   help="random training scenarios of the closed-loop calibration (default 30)")
    q.add_argument("--horizon-wise", action="store_true",
                   help="one margin per horizon step from the i-step-ahead errors (beyond the "
                   "paper; joint coverage over the horizon) instead of the one-step margin")
    _robot_run_args(q, system_names)


def add_run_parser(sub, names: Dict[str, List[str]]) -> argparse.ArgumentParser:
    """The ``run`` command's parser (``names``: the registries' names the parser offers)."""
    r = sub.add_parser("run", help="run one scenario (or IR-SIM world) in closed loop")
    _run_args(r, "scenario JSON file, IR-SIM world YAML file, or the name of a shipped example", names["system"])
    add_parallel_arguments(r, "auto", "the calibration runs")
    r.add_argument("--controller", default="rg", choices=names["controller"],
                   help="kcpmpc's rg (reference generator + QP, default), soft (QP tracking the "
                   "target, soft constraints only), nlp (reference generator + NLP), the peer cbf "
                   "(CBF-QP filter, no model), IR-SIM's behaviours dash and rvo (with IR-SIM; on "
                   "a unicycle or an IR-SIM robot), or a registered one (kcpmpc.control.controllers)")
    r.add_argument("--confidence", type=confidence_arg, default=0.98,
                   help="conformal confidence 1 - alpha of the margin, in [0, 1) (default 0.98; "
                   "0: no tightening)")
    r.add_argument("--guarantee", default="marginal", choices=("marginal", "pac"),
                   help="marginal (default): coverage >= the confidence on average over "
                   "calibrations; pac: with probability >= 1 - PAC_DELTA for this calibration "
                   "(the calibration-conditional rank of Vovk 2012, a larger margin)")
    r.add_argument("--pac-delta", type=pac_delta_arg, default=None, metavar="PAC_DELTA",
                   help="the probability in (0, 1) that the pac guarantee may fail (default 0.1)")
    r.add_argument("--aci", type=float, metavar="GAMMA", default=None,
                   help="adapt the margin online (adaptive conformal inference, Gibbs & Candes "
                   "2021) with step size GAMMA, e.g. 0.005, starting from the calibration scores")
    r.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="compile the QP's data function (the NLP: IPOPT's functions) to C with the "
                   "system's compiler (cached); default: the QP's where a C compiler is found")
    r.add_argument("--qp-solver", default=None, metavar="NAME",
                   help="the QP back-end of the rg and soft controllers (default: MPCSettings' "
                   "default; known: the names of kcpmpc.control.qp.qp_solver_names())")
    r.add_argument("--obstacles", default="truth", choices=("truth", "lidar"),
                   help="truth (default): the controller is given the obstacles as they are; "
                   "lidar: only what the robot's lidar perceives (the scenario's \"lidar\" block, "
                   "or its defaults), tracked as convex obstacles (kcpmpc.perception); collisions "
                   "are judged on the true obstacles")
    # -- the control step's deadline (issue 25) --
    r.add_argument("--deadline-ms", type=float, default=None, metavar="MS",
                   help="a budget of each QP control step in milliseconds: the solve is capped at "
                   "what is left, and a step that runs out brakes (MPCSettings.deadline_ms; the "
                   "result counts deadline_misses)")
    _calibration_args(r)
    r.add_argument("--out", help="result JSON to write")
    r.add_argument("--plot", help="trajectory figure to write (PNG, PDF, SVG)")
    r.add_argument("--gif", help="animated GIF of the run to write")
    add_prediction_arguments(r, names["predictor"])
    r.add_argument("--plant", default=None, metavar="NAME",
                   help="run the scenario with a physics engine's robot as the plant: "
                   "pybullet:husky or pybullet:racecar (kcpmpc[pybullet]; the model is learned, "
                   "calibrated and judged on PyBullet)")
    return r


def _calibration_args(r) -> None:
    """``run``'s --reuse-calibration, --calibration-tolerance and --on-shift."""
    r.add_argument("--reuse-calibration", action="store_true",
                   help="keep --model's stored calibration even when it was made under other "
                   "conditions (noise, robot parameters, controller): warned about, not recalibrated")
    r.add_argument("--calibration-tolerance", type=float, default=None, metavar="M",
                   help="stop the closed-loop calibration (from 12 episodes on) once a batch of 6 "
                   "episodes moved the quantile at --confidence by at most M metres (default "
                   "kcpmpc.pipeline.CALIBRATION_TOLERANCE, 0.005; 0: run every --calibration-runs "
                   "episode)")
    r.add_argument("--on-shift", default="warn", choices=names.SHIFT_ACTIONS,
                   help="when the run's one-step errors miss the calibrated quantile clearly more "
                   "often than alpha (a binomial test over a window; the result's "
                   "calibration_health): warn (default), adapt (switch on the adaptive margin, "
                   "step size --aci or 0.005), stop (infinite margin: the robot brakes to a stop)")


def add_sweep_parser(sub, names: Dict[str, List[str]]) -> argparse.ArgumentParser:
    """The ``sweep`` command's parser."""
    s = sub.add_parser("sweep", help="the paper's comparisons on one scenario")
    _run_args(s, "scenario JSON file, or the name of a shipped example", names["system"])
    add_parallel_arguments(s, "auto", "the calibration runs and the sweep's runs")
    s.add_argument("--out", default="kcpmpc-sweep", help="directory for the JSON table and figures")
    return s


def add_demo_parser(sub) -> argparse.ArgumentParser:
    """The ``demo`` command's parser."""
    d = sub.add_parser("demo", help="the paper's Figure 2 task end to end")
    d.add_argument("--out", default="kcpmpc-demo", help="directory for the figures and results")
    d.add_argument("--seed", type=seed_arg, default=0, help="seed of the model and the runs (default 0)")
    add_parallel_arguments(d, "auto", "the calibration runs and the sweep's runs")
    return d


# -- what a run says: its outcome and one summary line ----------------------------------------------
def outcome(res) -> str:
    """How a run ended, plainly: ``collided`` (a collision step, whatever else), ``reached``
    (every target), else ``stalled`` (with why: the step limit, or a deliberate stop)."""
    if res.collision_steps:
        return "collided"
    if res.reached_all:
        return "reached"
    why = {"max_steps": " (step limit)", "stopped": " (stopped: infinite margin)"}
    return "stalled" + why.get(res.termination, "")


def summary_line(res) -> str:
    """One line per run: its scenario and controller, ``outcome``, targets reached, collision
    steps, the least clearance of the robot's disc (to the obstacles) and the run's simulated time."""
    clearance = (f"min clearance {res.min_clearance:.4g} m" if np.isfinite(res.min_clearance)
                 else "no obstacle")
    return (f"{res.scenario} {res.controller}: {outcome(res)}; {res.targets_reached}/{len(res.targets)} "
            f"targets, {res.collision_steps} collision steps, {clearance}, {res.steps * res.dt:.1f} s")


def summarise(args, results) -> int:
    """The summary line of each run (logged) and the exit status: ``COLLISION_STATUS`` with
    ``--fail-on-collision`` when a run collided, else 0."""
    log = logging.getLogger(SUMMARY_LOGGER)
    for res in results:
        log.info("%s", summary_line(res))
    collided = any(res.collision_steps for res in results)
    return COLLISION_STATUS if collided and getattr(args, "fail_on_collision", False) else 0


def summary_row(res) -> dict:
    d = res.to_dict()
    return {k: d[k] for k in ("controller", "confidence", "delta", "reached_all", "targets_reached",
                              "termination", "steps", "time_s", "collision_steps", "min_clearance",
                              "slack_active_steps", "solver_failures")} | {
        "step_ms_median": d["step_ms"]["median"]}


def print_table(rows: List[dict]) -> None:
    cols = ["controller", "confidence", "delta", "reached_all", "targets_reached", "termination",
            "time_s", "collision_steps", "min_clearance", "slack_active_steps", "solver_failures",
            "step_ms_median"]
    heads = ["ctrl", "conf", "delta", "reached", "targets", "termination", "time_s", "collisions",
             "min_clear", "slack_steps", "failures", "ms/step"]
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)
    table = [heads] + [[fmt(r[c]) for c in cols] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    for row in table:
        print("  ".join(cell.rjust(w) for cell, w in zip(row, widths)))


# -- the work ---------------------------------------------------------------------------------------
def _task(args):
    """The scenario of ``run`` and ``sweep``: the file or shipped example, with --system's robot
    (``with_system``; its notes printed) and --mpc's settings over the scenario's ``mpc``."""
    import dataclasses

    from ..world import ScenarioError, with_system

    scenario = scenario_arg(args)
    if args.system:
        try:
            scenario, notes = with_system(scenario, args.system, **parse_params(args.param))
        except ScenarioError as exc:
            raise UsageError(f"--system {args.system}: {exc.message}") from None
        for note in notes:
            log.warning("%s", note)
    elif args.param:
        raise UsageError("--param needs --system")
    if args.mpc:
        scenario = dataclasses.replace(scenario, mpc={**scenario.mpc, **args.mpc})
    return scenario


def _run_world(args, settings) -> int:
    """``kcpmpc run WORLD.yaml``: an IR-SIM world, its robot's model learned in IR-SIM (or
    ``--model``), the run judged by IR-SIM; the result file names the world."""
    from ..integrations import load_world, replayed_obstacles, world_path
    from ..pipeline import check_task, margin_for
    from ..control import controller_needs_model
    from ..integrations import model_from_file, result_dict, run_world, world_model

    if args.aci is not None or args.compile:
        raise UsageError("--aci and --compile are not available on IR-SIM worlds")
    world = load_world(world_path(args.scenario), documents(args).get(args.scenario))
    if args.obstacles == "lidar":  # checked before any work
        world.check_lidar()
    check_task(world.scenario, settings, args.controller)  # the terminal condition, before any work
    forecaster = obstacle_forecaster(args, world, settings.horizon)
    model, delta = None, 0.0
    if controller_needs_model(args.controller):
        model, calibration = (model_from_file(args.model, world, documents(args).get(args.model),
                                              n_calibration=args.calibration_runs) if args.model else
                              world_model(world, lift=args.lift, seed=args.seed,
                                          n_calibration=args.calibration_runs, cache=not args.no_cache))
        set_guarantee(calibration, guarantee_params(args))
        delta = margin_for(calibration, args.confidence, horizon_wise=args.horizon_wise)
    res, plant = run_world(world, args.controller, model, delta=delta, confidence=args.confidence,
                           seed=args.seed, settings=settings, progress=True, return_plant=True,
                           forecaster=forecaster, obstacles=args.obstacles)
    print_table([summary_row(res)])
    record = {}
    if args.obstacles == "lidar" or world.occupancy is not None:  # the LidarPlant or MapPlant round IR-SIM's
        record, plant = plant.record(), plant.plant
    if args.out:
        write_json(args.out, {**result_dict(res, world), **record, **obstacle_record(args, forecaster)})
    if args.plot or args.gif:  # through the atomic writer, as every output
        import dataclasses
        scenario = dataclasses.replace(world.scenario, obstacles=replayed_obstacles(plant))
        if args.plot:
            from .plotting import plot_trajectory
            save_figure(plot_trajectory(scenario, res, title=f"{world.name}: {args.controller}"), args.plot)
        if args.gif:
            from ..core import atomic_path
            from .plotting import animate_run
            with atomic_path(args.gif) as tmp:
                animate_run(scenario, res, tmp)
    return summarise(args, [res])


def _run_bullet(args, settings) -> int:
    """``kcpmpc run SCENARIO --plant pybullet:ROBOT``: the scenario with PyBullet's robot
    (``kcpmpc.integrations.bullet_run.bullet_scenario``), its model learned and calibrated on
    PyBullet, the run judged by PyBullet; the result file names the plant."""
    from ..control import controller_needs_model
    from ..integrations.bullet import parse_plant, require_pybullet
    from ..integrations.bullet_run import bullet_model, bullet_result_dict, bullet_scenario, run_bullet
    from ..integrations import is_world
    from ..pipeline import check_task, margin_for

    robot = parse_plant(args.plant)   # checked before any work
    require_pybullet()
    if is_world(args.scenario):
        raise UsageError("--plant: runs a scenario file; an IR-SIM world runs on IR-SIM")
    if args.aci is not None or args.compile or args.model:
        raise UsageError("--aci, --compile and --model are not available with --plant")
    if getattr(args, "predictor", None) is not None or args.system or args.param:
        raise UsageError("--predictor, --system and --param are not available with --plant "
                         "(the plant's robot is the system; its agents are not forecast yet)")
    scenario = bullet_scenario(scenario_arg(args), robot)
    check_task(scenario, settings, args.controller)  # the terminal condition, before any work
    model, delta = None, 0.0
    if controller_needs_model(args.controller):
        model, calibration = bullet_model(scenario, lift=args.lift, seed=args.seed,
                                          n_calibration=args.calibration_runs, cache=not args.no_cache,
                                          confidence=None if args.horizon_wise else args.confidence,
                                          tolerance=calibration_tolerance(args))
        set_guarantee(calibration, guarantee_params(args))
        delta = margin_for(calibration, args.confidence, horizon_wise=args.horizon_wise)
    res, plant = run_bullet(scenario, model, args.controller, delta=delta, confidence=args.confidence,
                            seed=args.seed, settings=settings, progress=True, obstacles=args.obstacles)
    if args.out:   # with --obstacles lidar also the perception fields (LidarPlant.record)
        record = plant.record() if args.obstacles == "lidar" else {}  # type: ignore[union-attr]
        write_json(args.out, {**bullet_result_dict(res, scenario), **record})
    return _finish_run(argparse.Namespace(**{**vars(args), "out": None}), scenario, res)  # the figures


def cmd_run(args) -> int:
    from ..control import controller_needs_model, run_scenario, task_settings
    from ..integrations import is_world
    from ..control import MPCSettings
    from ..control import qp_solver_names
    from ..pipeline import check_task

    solver = {}
    if args.qp_solver is not None:  # checked before any work
        if args.qp_solver not in qp_solver_names():
            raise UsageError(f"--qp-solver: unknown QP solver {args.qp_solver!r}; known: "
                             f"{', '.join(qp_solver_names())}")
        solver = {"solver": args.qp_solver}
    if args.deadline_ms is not None:  # checked before any work
        if not (np.isfinite(args.deadline_ms) and args.deadline_ms > 0):
            raise UsageError(f"--deadline-ms: must be a number > 0, got {args.deadline_ms}")
        solver["deadline_ms"] = args.deadline_ms
    check_outputs(files=[args.out, args.gif], figures=[args.plot], force=args.force,
                   inputs=[args.model, args.scenario if Path(args.scenario).exists() else None])
    if args.plant is not None:
        return _run_bullet(args, MPCSettings(**solver, **args.mpc))
    if is_world(args.scenario):
        if args.system or args.param:
            raise UsageError("--system and --param apply to scenario files, not to IR-SIM worlds")
        return _run_world(args, MPCSettings(**solver, **args.mpc))
    scenario = _task(args)
    extra: dict = {}
    runner = _perceiving(extra) if args.obstacles == "lidar" else run_scenario
    if scenario.occupancy is not None and args.obstacles != "lidar":   # a map: its pieces near the robot each step
        runner = _mapped_runner(args, extra)
    if not scenario.system.has_dynamics:  # the closed loop simulates it: refuse before any work
        raise UsageError(f"system {scenario.system.name!r} has no known equations: it runs on a plant "
                         f"that simulates or drives it (Python API: run_scenario(..., plant=...))")
    if args.aci is not None and args.guarantee != "marginal":  # checked before any work
        raise UsageError("--aci adapts the margin online; it does not combine with --guarantee pac")
    settings = MPCSettings(compile=args.compile, **solver)
    check_task(scenario, settings, args.controller)  # the terminal condition, before any work
    horizon = task_settings(scenario.system, scenario.mpc, settings).horizon  # the MPC's own
    forecaster = obstacle_forecaster(args, None, horizon)
    if not controller_needs_model(args.controller):  # a model-free controller: no model to train
        if args.aci is not None or args.horizon_wise:
            raise UsageError(f"--aci and --horizon-wise adapt a model's margin; --controller "
                             f"{args.controller} uses no model")
        return _finish_run(args, scenario, runner(scenario, None, args.controller,
                                                  seed=args.seed, progress=True), extra)
    online = None
    if args.confidence == 0 and args.aci is None and not args.horizon_wise:  # no margin: no calibration
        model, delta = uncalibrated_model(scenario, args), 0.0
    else:
        model, delta, online, state_margins = calibrated_model(scenario, args)
        settings = dataclasses.replace(settings, state_margins=state_margins)
    controller = None
    if forecaster is not None:
        from ..control import make_controller
        controller = make_controller(args.controller, scenario, model, delta, settings, forecaster=forecaster)
    res = runner(scenario, model, args.controller, delta=delta, confidence=args.confidence,
                 seed=args.seed, progress=True, online=online, settings=settings,
                 controller_objects=controller)
    return _finish_run(args, scenario, res, {**extra, **obstacle_record(args, forecaster),
                                             **health_record(online)})


def _perceiving(extra: dict):
    """``run_scenario``'s signature on ``kcpmpc.control.run_perceived`` (the obstacles a lidar
    perceives, collisions judged on the truth); ``extra`` receives the perception fields."""
    from ..control import run_perceived

    def run(scenario, model, controller, **kw):
        res, record = run_perceived(scenario, model, controller, **kw)
        extra.update(record)
        return res
    return run


def _mapped_runner(args, extra: dict):
    """``run_scenario``'s signature on ``kcpmpc.control.run_mapped`` (the map's convex pieces
    near the robot, collisions judged on the map's cells); ``extra`` receives the map fields.
    (With ``--obstacles lidar`` the simulated lidar sees the map instead: ``_perceiving``.)"""
    from ..control import run_mapped

    def run(scenario, model, controller, **kw):
        res, record = run_mapped(scenario, model, controller, **kw)
        extra.update(record)
        return res
    return run


def _finish_run(args, scenario, res, extra: Optional[dict] = None) -> int:
    """The summary line of a run on a scenario and its --out, --plot and --gif files (``extra``:
    more fields of the result file)."""
    print_table([summary_row(res)])
    if args.out:
        write_json(args.out, {**res.to_dict(), **(extra or {})})
    if args.plot:
        from .plotting import plot_trajectory
        save_figure(plot_trajectory(scenario, res), args.plot)
    if args.gif:
        from ..core import atomic_path
        from .plotting import animate_run
        with atomic_path(args.gif) as tmp:
            animate_run(scenario, res, tmp)
    return summarise(args, [res])


def _compare(scenario, model, calibrator, seed: int, out: Path, figures_prefix: str,
             horizon_wise: bool = False, jobs: Optional[int] = -1) -> list:
    """The paper's comparisons: rg at several confidences, soft-only at the first (in parallel);
    returns the runs' results."""
    from ..core import parallel_map
    from .plotting import plot_clearance, plot_rg_vs_soft, plot_trajectory
    from ..pipeline import margin_for
    from ..control import run_scenario

    margin = {conf: margin_for(calibrator, conf, horizon_wise=horizon_wise) for conf in SWEEP_CONFIDENCES}
    conf0 = SWEEP_CONFIDENCES[0]
    settings = [("rg", c) for c in SWEEP_CONFIDENCES] + [("soft", conf0)]
    results = parallel_map(run_scenario, [(scenario, model, ctrl, margin[conf], conf, seed)
                                          for ctrl, conf in settings], jobs, desc="sweep runs")
    runs = dict(zip(settings, results))
    rows = [summary_row(r) for r in runs.values()]
    print_table(rows)
    for (ctrl, conf), r in runs.items():
        write_json(out / f"result_{ctrl}_{conf:g}.json", r.to_dict())
    write_json(out / "summary.json", {"scenario": scenario.name, "runs": rows,
                                       "calibration_samples": int(calibrator.one_step.n_samples_)})
    rg = runs[("rg", conf0)]
    figs = {
        "trajectory": plot_trajectory(scenario, rg),
        "clearance": plot_clearance([runs[("rg", c)] for c in SWEEP_CONFIDENCES],
                                    labels=[f"confidence {c:g}" for c in SWEEP_CONFIDENCES]),
        "rg_vs_soft": plot_rg_vs_soft(scenario, rg, runs[("soft", conf0)]),
    }
    for name, fig in figs.items():
        save_figure(fig, out / f"{figures_prefix}{name}.png")
    print(f"wrote results and figures to {out}/")
    return list(runs.values())


def cmd_sweep(args) -> int:
    check_outputs(directories=[args.out])
    scenario = _task(args)
    model, calibrator = model_for(scenario, args)
    results = _compare(scenario, model, calibrator, args.seed, Path(args.out), "", args.horizon_wise,
                       args.jobs)
    return summarise(args, results)


def cmd_demo(args) -> int:
    from ..world import example_path, load_scenario
    from ..pipeline import cache_dir
    from ..pipeline import default_model

    check_outputs(directories=[args.out])
    t0 = time.perf_counter()
    scenario = load_scenario(example_path("dynamic_sequence"))
    print("kcpmpc demo: the paper's Figure 2 task (dynamic_sequence), bilinear Koopman model, "
          "closed-loop conformal calibration, reference generator + QP")
    print(f"writing the figures and results to {Path(args.out).resolve()}/ (--out DIR to change); "
          f"the trained model is cached in {cache_dir()}")
    model, calibrator = default_model(scenario, lift="bilinear", seed=args.seed, jobs=args.jobs)
    print(f"model: bilinear lift, p = {model.lift_dim_}; calibration on "
          f"{calibrator.one_step.n_samples_} closed-loop steps of random training scenarios")
    results = _compare(scenario, model, calibrator, args.seed, Path(args.out), "fig_", jobs=args.jobs)
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return summarise(args, results)
