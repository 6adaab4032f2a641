"""The data commands of ``kcpmpc``: ``train`` (a lifted model from recorded or random data),
``evaluate`` (its prediction errors), ``calibrate`` (conformal scores from recorded logs, stored in
the model file) and ``record`` (closed-loop logs for ``calibrate --data`` and ``train --data``):
each command's options, then its work.
"""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path
from typing import List

from ..core import names
from .cli_common import (UsageError, check_outputs, documents, horizon_arg, model_file, number_arg, parse_columns,
                         parse_params, positive_int, scenario_arg, seed_arg, write_json)

__all__: List[str] = []


# -- options ----------------------------------------------------------------------------------------
def _system_args(q, system_names: List[str], default=None, dt=None) -> None:
    q.add_argument("--system", default=default, choices=system_names,
                   help="the robot (a registered system or one an installed package declares)"
                   + ("" if default else "; default: the system the model file records"))
    q.add_argument("--dt", type=float, default=dt, help="control period [s]"
                   + (f" (default {dt})" if dt else " (default: the system's)"))
    q.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter of the system's constructor (repeatable)")


def add_data_file_arguments(q) -> None:
    """The recorded-data options of ``train``, ``evaluate`` and ``calibrate`` (--columns, the bag
    topics)."""
    q.add_argument("--columns", default=None, metavar="ROLE=COLUMN,...",
                   help="which columns of a CSV/npz --data file hold the states, inputs, time "
                   "and episode, e.g. x=pos_x,y=pos_y,v=cmd_v,time=stamp,episode=run (default: "
                   "the system's own names)")
    q.add_argument("--state-topic", default=None, metavar="TOPIC",
                   help="a ROS bag --data (.bag, .mcap, .db3 or a ROS 2 bag folder): the "
                   "nav_msgs/Odometry topic of the robot's pose and twist")
    q.add_argument("--input-topic", default=None, metavar="TOPIC",
                   help="a ROS bag --data: the geometry_msgs/Twist (or TwistStamped) topic of "
                   "the commands")


def add_train_parser(sub, system_names: List[str]) -> argparse.ArgumentParser:
    t = sub.add_parser("train", help="learn a lifted model from recorded data or random excitation")
    _system_args(t, system_names, default="unicycle", dt=0.1)
    t.add_argument("--data", help="recorded episodes (.csv or .npz: columns episode, the state "
                   "names, the input names); default: random excitation of the system's equations")
    t.add_argument("--validation", type=float, default=0.2,
                   help="fraction of the --data episodes held out for validation (default 0.2)")
    t.add_argument("--lift", default="bilinear", choices=names.LIFT_NAMES,
                   help="lift family; auto picks the best by held-out 10-step error (default bilinear)")
    t.add_argument("--dim", type=positive_int, default=11, help="lift dimension p (default 11)")
    t.add_argument("--seed", type=seed_arg, default=0, help="seed of the excitation data and the fit (default 0)")
    t.add_argument("--episodes", type=positive_int, default=100, help="random episodes (default 100)")
    t.add_argument("--steps", type=positive_int, default=50, help="steps per episode (default 50)")
    t.add_argument("--out", required=True, help="model file to write")
    add_data_file_arguments(t)
    return t


def add_evaluate_parser(sub, system_names: List[str]) -> argparse.ArgumentParser:
    e = sub.add_parser("evaluate", help="one-step and 10-step position errors on recorded or fresh data")
    e.add_argument("model", help="a model file from `kcpmpc train`")
    e.add_argument("--data", help="recorded episodes to evaluate on (default: fresh random excitation)")
    _system_args(e, system_names)
    e.add_argument("--json", dest="json_out", metavar="OUT", help="also write the errors as JSON")
    e.add_argument("--seed", type=seed_arg, default=1, help="seed of the fresh test data (default 1)")
    add_data_file_arguments(e)
    return e


def add_calibrate_parser(sub, system_names: List[str]) -> argparse.ArgumentParser:
    c = sub.add_parser("calibrate", help="conformal scores and margins from recorded closed-loop "
                       "logs, stored in the model file")
    c.add_argument("model", help="the model file to calibrate")
    c.add_argument("--data", required=True, help="recorded closed-loop episodes (.csv or .npz)")
    _system_args(c, system_names)
    c.add_argument("--horizon", type=horizon_arg, default=10,
                   help="horizon of the i-step-ahead scores (default 10, the MPC's)")
    c.add_argument("--out", help="model file to write (default: the model file itself)")
    add_data_file_arguments(c)
    return c


def add_record_parser(sub) -> argparse.ArgumentParser:
    """The ``record`` command's parser."""
    from ..core import add_parallel_arguments

    q = sub.add_parser("record", help="record closed-loop logs (CSV or npz) of a controller on "
                       "random training tasks like a scenario, for `calibrate --data` and `train --data`")
    q.add_argument("scenario", help="scenario JSON file or the name of a shipped example: its "
                   "system, dt, disturbance, radius and workspace (never its own task)")
    q.add_argument("--out", required=True, help="the logs to write (.csv or .npz)")
    q.add_argument("--controller", default="rg", help="the controller recorded (default rg, the "
                   "deployment controller; any of `kcpmpc run --controller`)")
    group = q.add_mutually_exclusive_group()
    group.add_argument("--lift", default="bilinear", choices=names.LIFT_NAMES,
                       help="lift of the default model a model-based controller runs (trained, "
                       "not calibrated; default bilinear)")
    group.add_argument("--model", help="a model file from `kcpmpc train` instead")
    q.add_argument("--delta", type=number_arg("delta", at_least=0.0), default=0.05, metavar="M",
                   help="the margin the controller keeps [m] (default 0.05, the nominal margin of "
                   "closed-loop calibration)")
    q.add_argument("--episodes", type=positive_int, default=10, help="episodes (default 10)")
    q.add_argument("--steps", type=positive_int, default=None,
                   help="at most this many steps per episode (default: calibration's)")
    q.add_argument("--seed", type=seed_arg, default=0,
                   help="seed of the tasks, their noise and the default model (default 0)")
    add_parallel_arguments(q, "auto", "the episodes")
    return q



# -- the work ---------------------------------------------------------------------------------------
def _load_data(args, system):
    """--data as ``Trajectories``: a CSV/npz file (--columns; its table or arrays as
    ``read_inputs`` read them) or a ROS bag (--state-topic, --input-topic)."""
    from ..models import read_recorded

    return read_recorded(args.data, system, columns=parse_columns(args), state_topic=args.state_topic,
                         input_topic=args.input_topic, document=documents(args).get(args.data))


def _system_for(args, extra: dict, model_path: str):
    """The system of a command on a model file: --system (checked against the file's record), or
    the system the file records; a file with neither is refused."""
    from ..world import layout_mismatch, make_system, system_from_description

    record = extra.get("system")
    if record is not None and not isinstance(record, dict):
        raise UsageError(f"{model_path}: the system record must be an object, got {type(record).__name__}")
    if args.system:
        params = parse_params(args.param)
        if args.dt is not None:
            params["dt"] = args.dt
        system = make_system(args.system, **params)
        if record is not None and (diff := layout_mismatch(record, system)):
            raise UsageError(f"{model_path}: it is a model of {record.get('name')!r}, not of "
                             f"--system {args.system}: {diff}")
        return system
    if record is None:
        raise UsageError(f"{model_path}: the model file records no system; pass --system NAME "
                         f"(and --data FILE) to say which robot it is a model of")
    if args.param or args.dt is not None:
        raise UsageError("--param and --dt need --system")
    return system_from_description(record)


def _data_record(path, data) -> dict:
    """How recorded data are identified in a model file: name, SHA-256 (of a ROS 2 bag folder:
    of its files' names and contents, in name order), sizes."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for f in sorted(p for p in path.iterdir() if p.is_file()):
            h.update(f.name.encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
    else:
        h.update(path.read_bytes())
    return {"file": path.name, "sha256": h.hexdigest(), "episodes": data.n_episodes,
            "transitions": data.n_samples}


MAX_DIM = 100_000  # a lift's dimension (model files hold at most this)


def _check_fit_memory(args, system) -> None:
    """--dim against the machine before any work: the least squares of a lift of dimension p hold
    regressors of p (1 + n_u) columns over the transitions (a few copies), and the model's CasADi
    functions one expression node per entry of its p x p (1 + n_u) matrices (about 1.5 KB each,
    measured at p = 150 and 300 on the unicycle), so p is refused when that estimate exceeds the
    available memory."""
    from ..core import check_memory

    if args.dim > MAX_DIM:
        raise UsageError(f"--dim: must be at most {MAX_DIM}, got {args.dim}")
    columns = args.dim * (1 + system.n_u)
    rows = args.episodes * args.steps
    if args.data:  # about one transition per 16 bytes of a file (a missing one is reported by its reader)
        rows = Path(args.data).stat().st_size // 16 if Path(args.data).is_file() else 1
    needed = 8.0 * 3 * rows * columns + 1500.0 * args.dim * columns
    check_memory("--dim", needed, f"a lift of dimension {args.dim}")


def cmd_train(args) -> int:
    from ..models import collect_random
    from ..models import evaluate_model, fit_model, make_model
    from ..models import save_model
    from ..world import make_system

    check_outputs(files=[args.out], inputs=[args.data], force=args.force)
    system = make_system(args.system, dt=args.dt, **parse_params(args.param))
    _check_fit_memory(args, system)
    if args.lift != "auto":
        make_model(args.lift, system, args.dim, seed=args.seed)  # bad settings fail before the data
    if args.data:
        data = _load_data(args, system)
        if data.n_episodes < 2:
            raise UsageError(f"--data {args.data}: needs at least two episodes (training and "
                             f"validation are split by episode), got {data.n_episodes}")
        train, validation = data.split(args.validation, seed=args.seed)
        source = {"method": "recorded_data", **_data_record(args.data, data),
                  "validation_episodes": validation.n_episodes}
    else:
        if not system.has_dynamics:
            raise UsageError(f"system {system.name!r} has no known equations: train it from "
                             f"recorded episodes with --data FILE")
        train, validation = collect_random(system, args.episodes, args.steps, seed=args.seed), None
        source = {"method": "random_excitation", "episodes": args.episodes, "steps": args.steps}
    model, report = fit_model(args.lift, system, train, args.dim, seed=args.seed)
    seconds = report["fit_seconds"]
    extra = {"system": system.describe(), "data": source, "n_train": train.n_samples,
             "train_seconds": seconds, "seed": args.seed}
    if "validation" in report:
        extra["selection"] = report
        print(f"--lift auto: {report['horizon']}-step position error on "
              f"{report['validation_episodes']} held-out episodes (median / q98):")
        for name, row in report["validation"].items():
            err = ("diverged" if row["q98"] is None else
                   f"{row['median']:.3g} m / {row['q98']:.3g} m")
            print(f"  {name:>13}: {err}, fit {row['fit_seconds']:.2f} s"
                  f"{'  <- chosen' if name == report['lift'] else ''}")
    save_model(model, args.out, extra=extra)
    try:
        ev = (evaluate_model(model, system, data=validation) if validation is not None
              else evaluate_model(model, system, seed=args.seed + 1, n_episodes=20))
        held = (f"; {'validation' if validation is not None else 'held-out'} one-step position "
                f"error median {ev['one_step_position_error']['median']:.3g} m, q98 "
                f"{ev['one_step_position_error']['q98']:.3g} m")
    except ValueError as exc:  # validation episodes shorter than the horizon
        held = f"; not evaluated ({exc})"
    print(f"trained {report['lift']} lift, p = {model.lift_dim_}, on {train.n_samples} transitions "
          f"in {seconds:.2f} s{held}; wrote {args.out}")
    return 0


def cmd_evaluate(args) -> int:
    from ..models.lifting import evaluate_model, load_model

    check_outputs(files=[args.json_out], inputs=[args.model, args.data], force=args.force)
    model, extra = load_model(args.model, documents(args).get(args.model))
    system = _system_for(args, extra, args.model)
    if (model.n_x_, model.n_u_) != (system.n_x, system.n_u):
        raise UsageError(f"{args.model}: a model of {model.n_x_} states and {model.n_u_} inputs, "
                         f"{system.name} has {system.n_x} and {system.n_u}")
    if args.data:
        out = evaluate_model(model, system, data=_load_data(args, system))
    elif not system.has_dynamics:
        raise UsageError(f"system {system.name!r} has no known equations: evaluate on recorded "
                         f"episodes with --data FILE")
    else:
        out = evaluate_model(model, system, seed=args.seed)
    n_train = extra.get("n_train", 0)
    out["n_train"] = n_train if isinstance(n_train, int) and not isinstance(n_train, bool) else 0
    for key in ("one_step_position_error", "horizon_position_error"):
        print(f"{key:>26}: median {out[key]['median']:.4g} m, q98 {out[key]['q98']:.4g} m")
    print(f"{'lift':>26}: {out['lift']} (p = {out['dim']}, trained on {out['n_train']} transitions)")
    if "selection" in extra:
        out["selection"] = extra["selection"]
    if args.json_out:
        write_json(args.json_out, out)
    return 0


def cmd_calibrate(args) -> int:
    from ..models import load_model, save_model
    from ..pipeline import calibrate_from_data, margin_for

    check_outputs(files=[args.out or args.model], inputs=[args.data], force=args.force)
    model, extra = load_model(args.model, documents(args).get(args.model))
    system = _system_for(args, extra, args.model)
    data = _load_data(args, system)
    calibration = calibrate_from_data(model, data, system, horizon=args.horizon,
                                      obtained=_data_record(args.data, data))
    out = args.out or args.model
    save_model(model, out, extra={**extra, "system": extra.get("system") or system.describe(),
                                  "calibration": calibration.to_dict()})
    margins = ", ".join(f"{c:g}: {margin_for(calibration, c):.4g} m" for c in (0.9, 0.95, 0.98))
    print(f"calibrated on {data.n_samples} recorded transitions ({data.n_episodes} episodes) of "
          f"{args.data}; margins Delta at confidence {margins}; wrote {out}")
    return 0


def _record_episode(scenario, model, controller: str, delta: float, seed: int, max_steps: int):
    """One recorded episode: (states, inputs) of ``controller`` on ``scenario``."""
    from ..control import run_scenario

    res = run_scenario(scenario, model, controller, delta=delta, seed=seed, max_steps=max_steps)
    return res.trajectory, res.inputs


def cmd_record(args) -> int:
    from ..core import did_you_mean, parallel_map
    from ..integrations import irsim_run  # noqa: F401  (IR-SIM's behaviours as controllers)
    from ..control import controller_names, controller_needs_model
    from ..models import Trajectories
    from ..pipeline import CALIBRATION_STEPS, default_training, training_scenarios

    if Path(args.out).suffix.lower() not in (".csv", ".npz"):
        raise UsageError(f"--out {args.out}: the logs are written as .csv or .npz")
    check_outputs(files=[args.out], inputs=[args.model], force=args.force)
    if args.controller not in controller_names():
        raise UsageError(f"--controller: unknown controller {args.controller!r}"
                         f"{did_you_mean(args.controller, controller_names())}; known: "
                         f"{', '.join(controller_names())}")
    like = scenario_arg(args)
    if not like.system.has_dynamics:
        raise UsageError(f"system {like.system.name!r} has no known equations: record it on its "
                         f"plant (Python API: kcpmpc.models.record_episode)")
    model = None
    if controller_needs_model(args.controller):
        model = (model_file(like, args)[0] if args.model else
                 default_training(like, lift=args.lift, seed=args.seed, progress=False)[0])
    tasks = training_scenarios(like, args.episodes, args.seed)
    steps = args.steps or CALIBRATION_STEPS
    episodes = parallel_map(_record_episode, [(s, model, args.controller, args.delta, args.seed + i, steps)
                                              for i, s in enumerate(tasks)], args.jobs, desc="episodes")
    data = Trajectories()
    for states, inputs in episodes:
        data.append(states, inputs)
    data.save(args.out, like.system)
    print(f"recorded {data.n_episodes} episodes ({data.n_samples} transitions) of {args.controller} "
          f"on {like.system.name} tasks like {like.name}; wrote {args.out}")
    return 0
