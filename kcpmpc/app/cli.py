"""The ``kcpmpc`` command line: train, evaluate, calibrate, run, sweep, demo.

Bad arguments, bad scenario or model files and unwritable outputs (checked before any work)
give one line on stderr and exit status 2, never a traceback; results and figures are written
atomically (``kcpmpc.core.atomic``).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import importlib.util
import json
import logging
import os
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

__all__ = ["main"]

log = logging.getLogger("kcpmpc.app.cli")   # by name: `python -m kcpmpc.app.cli` runs it as __main__

SWEEP_CONFIDENCES = (0.98, 0.5, 0.1, 0.0)


class UsageError(Exception):
    """A problem with what the user asked for: reported in one line, exit status 2."""


_INVALID_CHOICE = re.compile(r"invalid choice: '(?P<value>[^']*)' \(choose from (?P<choices>.*)\)$")


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors that suggest the likely option, command or name (difflib)
    and say where the usage is."""

    def error(self, message):  # one line, not usage + error
        from ..core import did_you_mean

        found = _INVALID_CHOICE.search(message)
        if found:
            choices = [c.strip().strip("'") for c in found["choices"].split(",")]
            message += did_you_mean(found["value"], choices)
        raise UsageError(f"{message}; see '{self.prog} --help'")

    def option_names(self) -> List[str]:
        """Every option string this parser (not its subcommands) accepts."""
        return [o for action in self._actions for o in action.option_strings]

    def parse_args(self, args=None, namespace=None):
        """As argparse's, but an unknown option names the likely one of its command."""
        from ..core import did_you_mean

        namespace, extras = self.parse_known_args(args, namespace)
        if extras:
            command = self.commands.get(getattr(namespace, "command", None) or "", self)
            unknown = extras[0]
            hint = did_you_mean(unknown.split("=")[0], command.option_names()) if unknown.startswith("-") else ""
            raise UsageError(f"unrecognized argument {unknown!r}{hint}; see '{command.prog} --help'")
        return namespace

    @property
    def commands(self) -> dict:
        """The subcommands' parsers by name (empty for a parser without subcommands)."""
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):  # third-party private: argparse's only route to its subparsers
                return dict(action.choices)
        return {}


def _number_arg(name: str, integer: bool = False, *, greater_than: Optional[float] = None,
                at_least: Optional[float] = None, less_than: Optional[float] = None,
                at_most: Optional[float] = None):
    """An argparse type: a number within the bounds of ``kcpmpc.core.validation.check_number``
    (strict ``greater_than``/``less_than``, inclusive ``at_least``/``at_most``), its message one
    line that quotes the value as given ("must be >= 0 and < 1, got 1.5")."""
    from ..core import check_number

    def parse(text: str):
        try:
            value: object = int(text) if integer else float(text)
        except ValueError:
            value = text
        try:
            return check_number(name, value, integer=integer, greater_than=greater_than,
                                at_least=at_least, less_than=less_than, at_most=at_most)
        except ValueError as exc:
            message = str(exc).partition(": ")[2].rsplit(", got ", 1)[0]
            raise argparse.ArgumentTypeError(f"{message}, got {text}") from None
    parse.__name__ = name  # argparse names a type by it in its own messages
    return parse


_confidence = _number_arg("confidence", at_least=0.0, less_than=1.0)
_pac_delta = _number_arg("pac_delta", greater_than=0.0, less_than=1.0)
_positive_int = _number_arg("positive_int", integer=True, at_least=1)


MAX_SEED = 2**32 - 1  # numpy's and scikit-learn's seeds are 32-bit


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, {MAX_SEED}], got {text!r}")
    return value


MAX_HORIZON = 1000  # i-step-ahead scores of a calibration


def _horizon(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_HORIZON:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_HORIZON}, got {text}")
    return value


# -- the names the parser offers, known without importing the registries -------------------------
#: per registry: its module, the function of that module listing its names, its entry point group
#: and the names kcpmpc itself registers (tests/test_cli_imports.py checks them against the
#: registries). A registry already imported (a script that registered a name and then calls
#: ``main``) is asked itself.
_REGISTRIES = {
    "system": ("kcpmpc.world.systems", "system_names", "kcpmpc.systems", ("bicycle", "unicycle")),
    "controller": ("kcpmpc.control.controllers", "controller_names", "kcpmpc.controllers",
                   ("rg", "soft", "nlp", "cbf")),
    "predictor": ("kcpmpc.prediction.predictors", "predictor_names", None, ("cv", "ctrv", "learned")),
}
#: names registered where an optional package is installed: kind -> (package, names)
_OPTIONAL_NAMES = {"controller": ("irsim", ("dash", "rvo"))}   # kcpmpc.integrations.irsim_run
#: ``kcpmpc.models.lifting.LIFT_NAMES``
LIFT_CHOICES = ("edmd", "bilinear", "mlp", "mlp-bilinear", "mlp-input", "saturation", "auto")


def registry_names() -> Dict[str, List[str]]:
    """The names of each registry of ``_REGISTRIES`` that the command line accepts: kcpmpc's own,
    then those of installed packages' entry points (not loaded; one scan of the installed
    packages), then any registered in this process (when the registry's module is imported)."""
    from ..core import entry_point_names

    declared = entry_point_names([group for _, _, group, _ in _REGISTRIES.values() if group])
    out = {}
    for kind, (module, lister, group, built_in) in _REGISTRIES.items():
        names = list(built_in)
        package, optional = _OPTIONAL_NAMES.get(kind, ("", ()))
        if optional and importlib.util.find_spec(package) is not None:  # found, not imported
            names += optional
        names += [n for n in declared.get(group or "", []) if n not in names]
        if module in sys.modules:
            names += [n for n in getattr(sys.modules[module], lister)() if n not in names]
        out[kind] = names
    return out


def _build_parser() -> _Parser:
    from ..core import add_parallel_arguments

    names = registry_names()
    # the blocks below call these as they called the registries' functions
    system_names = lambda: names["system"]  # noqa: E731
    controller_names = lambda: names["controller"]  # noqa: E731
    LIFT_NAMES = LIFT_CHOICES
    p = _Parser(prog="kcpmpc", description="Safe navigation with Koopman models, conformal "
                "prediction and MPC.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    sub.required = True
    verbosity_args(p, argparse.SUPPRESS)

    def system_args(q, default=None, dt=None):
        q.add_argument("--system", default=default, choices=system_names(),
                       help="the robot (a registered system or one an installed package declares)"
                       + ("" if default else "; default: the system the model file records"))
        q.add_argument("--dt", type=float, default=dt, help="control period [s]"
                       + (f" (default {dt})" if dt else " (default: the system's)"))
        q.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                       help="a parameter of the system's constructor (repeatable)")

    t = sub.add_parser("train", help="learn a lifted model from recorded data or random excitation")
    system_args(t, default="unicycle", dt=0.1)
    t.add_argument("--data", help="recorded episodes (.csv or .npz: columns episode, the state "
                   "names, the input names); default: random excitation of the system's equations")
    t.add_argument("--validation", type=float, default=0.2,
                   help="fraction of the --data episodes held out for validation (default 0.2)")
    t.add_argument("--lift", default="bilinear", choices=LIFT_NAMES,
                   help="lift family; auto picks the best by held-out 10-step error (default bilinear)")
    t.add_argument("--dim", type=_positive_int, default=11, help="lift dimension p (default 11)")
    t.add_argument("--seed", type=_seed, default=0, help="seed of the excitation data and the fit (default 0)")
    t.add_argument("--episodes", type=_positive_int, default=100, help="random episodes (default 100)")
    t.add_argument("--steps", type=_positive_int, default=50, help="steps per episode (default 50)")
    t.add_argument("--out", required=True, help="model file to write")

    e = sub.add_parser("evaluate", help="one-step and 10-step position errors on recorded or fresh data")
    e.add_argument("model", help="a model file from `kcpmpc train`")
    e.add_argument("--data", help="recorded episodes to evaluate on (default: fresh random excitation)")
    system_args(e)
    e.add_argument("--json", dest="json_out", metavar="OUT", help="also write the errors as JSON")
    e.add_argument("--seed", type=_seed, default=1, help="seed of the fresh test data (default 1)")

    c = sub.add_parser("calibrate", help="conformal scores and margins from recorded closed-loop "
                       "logs, stored in the model file")
    c.add_argument("model", help="the model file to calibrate")
    c.add_argument("--data", required=True, help="recorded closed-loop episodes (.csv or .npz)")
    system_args(c)
    c.add_argument("--horizon", type=_horizon, default=10,
                   help="horizon of the i-step-ahead scores (default 10, the MPC's)")
    c.add_argument("--out", help="model file to write (default: the model file itself)")

    def robot_run_args(q):  # a user's robot on any task, in its own units (issue 22)
        q.add_argument("--system", default=None, choices=system_names(), metavar="NAME",
                       help="run the task with this robot (a registered system or one an "
                       "installed package declares; the start pose mapped onto its position and "
                       "heading, other states at rest); known: " + ", ".join(system_names()))
        q.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                       help="a parameter of --system's constructor (repeatable)")
        q.add_argument("--mpc", type=_mpc_options, default={}, metavar="KEY=VALUE,...",
                       help="MPC settings over the scenario's \"mpc\" and the system's defaults: "
                       "horizon, position_weight, terminal_weight, input_weight, rate_weight "
                       "(weights on inputs in units of their half range; a number or [one, per, "
                       "input]), length_scale [m], e.g. horizon=15,input_weight=0.1")

    def run_args(q, scenario_help):
        q.add_argument("scenario", help=scenario_help)
        group = q.add_mutually_exclusive_group()
        group.add_argument("--lift", default="bilinear", choices=LIFT_NAMES,
                           help="lift of the default model (trained, calibrated and cached)")
        group.add_argument("--model", help="a model file from `kcpmpc train`")
        q.add_argument("--seed", type=_seed, default=0,
                       help="seed of the run's noise and of the default model (default 0)")
        q.add_argument("--no-cache", action="store_true", help="retrain the default model")
        q.add_argument("--calibration-runs", type=_positive_int, default=30, metavar="N",
                       help="random training scenarios of the closed-loop calibration (default 30)")
        q.add_argument("--horizon-wise", action="store_true",
                       help="one margin per horizon step from the i-step-ahead errors (beyond the "
                       "paper; joint coverage over the horizon) instead of the one-step margin")
        robot_run_args(q)

    r = sub.add_parser("run", help="run one scenario (or IR-SIM world) in closed loop")
    run_args(r, "scenario JSON file, IR-SIM world YAML file, or the name of a shipped example")
    add_parallel_arguments(r, "auto", "the calibration runs")
    r.add_argument("--controller", default="rg", choices=controller_names(),
                   help="kcpmpc's rg (reference generator + QP, default), soft (QP tracking the "
                   "target, soft constraints only), nlp (reference generator + NLP), the peer cbf "
                   "(CBF-QP filter, no model), IR-SIM's behaviours dash and rvo (with IR-SIM; on "
                   "a unicycle or an IR-SIM robot), or a registered one (kcpmpc.control.controllers)")
    r.add_argument("--confidence", type=_confidence, default=0.98,
                   help="conformal confidence 1 - alpha of the margin, in [0, 1) (default 0.98; "
                   "0: no tightening)")
    r.add_argument("--guarantee", default="marginal", choices=("marginal", "pac"),
                   help="marginal (default): coverage >= the confidence on average over "
                   "calibrations; pac: with probability >= 1 - PAC_DELTA for this calibration "
                   "(the calibration-conditional rank of Vovk 2012, a larger margin)")
    r.add_argument("--pac-delta", type=_pac_delta, default=None, metavar="PAC_DELTA",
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
    _calibration_args(r, t, e, c)
    r.add_argument("--out", help="result JSON to write")
    r.add_argument("--plot", help="trajectory figure to write (PNG, PDF, SVG)")
    r.add_argument("--gif", help="animated GIF of the run to write")
    _obstacle_prediction_args(r, sub, names["predictor"])
    r.add_argument("--plant", default=None, metavar="NAME",
                   help="run the scenario with a physics engine's robot as the plant: "
                   "pybullet:husky or pybullet:racecar (kcpmpc[pybullet]; the model is learned, "
                   "calibrated and judged on PyBullet)")

    s = sub.add_parser("sweep", help="the paper's comparisons on one scenario")
    run_args(s, "scenario JSON file, or the name of a shipped example")
    add_parallel_arguments(s, "auto", "the calibration runs and the sweep's runs")
    s.add_argument("--out", default="kcpmpc-sweep", help="directory for the JSON table and figures")

    d = sub.add_parser("demo", help="the paper's Figure 2 task end to end")
    d.add_argument("--out", default="kcpmpc-demo", help="directory for the figures and results")
    d.add_argument("--seed", type=_seed, default=0, help="seed of the model and the runs (default 0)")
    add_parallel_arguments(d, "auto", "the calibration runs and the sweep's runs")
    rec = _record_args(sub)
    for q in (t, e, c, r, s, d, rec):
        q.add_argument("--force", action="store_true",
                       help="write an output through a symlink that leads out of its folder")
    for q in (r, s):
        q.add_argument("--fail-on-collision", action="store_true",
                       help=f"exit with status {COLLISION_STATUS} when a run has a collision step "
                       "(after writing its outputs)")
    for q in sub.choices.values():
        verbosity_args(q, argparse.SUPPRESS)
    p.set_defaults(verbose=0, quiet=0)
    return p


# -- what the command line says: -v / -q, one line per message, a summary line per run -------------
COLLISION_STATUS = 1   # exit status of --fail-on-collision when a run collided
SUMMARY_LOGGER = "kcpmpc.summary"


def verbosity_args(q, default) -> None:
    """-v / -q (repeatable) on a parser; on the subcommands too, so they may follow the command."""
    q.add_argument("-v", "--verbose", action="count", default=default,
                   help="more messages: -v what kcpmpc is doing (training, calibrating, caches), "
                   "-vv also debugging detail")
    q.add_argument("-q", "--quiet", action="count", default=default,
                   help="fewer messages: -q no summary line, -qq errors only")


class _LineHandler(logging.Handler):
    """Each record as one line on stderr, written through ``tqdm.write`` so that it never lands
    inside a progress bar; "kcpmpc: LEVEL: message" ("kcpmpc: message" for a run's summary)."""

    def emit(self, record: logging.LogRecord) -> None:
        from tqdm import tqdm
        from ..core import one_line

        try:
            text = one_line(record.getMessage())
            level = "" if record.name == SUMMARY_LOGGER else f"{record.levelname.lower()}: "
            tqdm.write(f"kcpmpc: {level}{text}", file=sys.stderr)
        except Exception:  # logging's contract: a broken message never stops the program
            self.handleError(record)


@contextlib.contextmanager
def messages(verbose: int = 0, quiet: int = 0):
    """kcpmpc's loggers for one command: WARNING by default (library chatter hidden), INFO with
    -v, DEBUG with -vv, ERROR with -qq; the run summary (``SUMMARY_LOGGER``, INFO) shown unless
    -q. Restored afterwards (``main`` may be called from a program that logs on its own)."""
    level = verbose - quiet
    root, summary = logging.getLogger("kcpmpc"), logging.getLogger(SUMMARY_LOGGER)
    saved = (root.level, root.propagate, summary.level)
    handler = _LineHandler()
    root.setLevel(logging.DEBUG if level >= 2 else logging.INFO if level == 1
                  else logging.WARNING if level >= -1 else logging.ERROR)
    summary.setLevel(logging.INFO if level >= 0 else logging.WARNING)
    root.addHandler(handler)
    root.propagate = False
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(saved[0])
        root.propagate = saved[1]
        summary.setLevel(saved[2])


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


def _summarise(args, results) -> int:
    """The summary line of each run (logged) and the exit status: ``COLLISION_STATUS`` with
    ``--fail-on-collision`` when a run collided, else 0."""
    log = logging.getLogger(SUMMARY_LOGGER)
    for res in results:
        log.info("%s", summary_line(res))
    collided = any(res.collision_steps for res in results)
    return COLLISION_STATUS if collided and getattr(args, "fail_on_collision", False) else 0


#: what ``_check_inputs`` looks at: the input files of every command
INPUT_ARGS = ("model", "data", "tracks", "obstacle_model")


def _check_inputs(args) -> None:
    """Every input file the command names is a regular file (``--data`` may also be a ROS 2 bag's
    folder, which its reader checks), checked before the heavy imports
    (``kcpmpc.core.check_file``; each reader then checks its own size limit and contents). A
    scenario that is not a file may be a shipped example's name (``_load_scenario``)."""
    from ..core import check_file

    for name in INPUT_ARGS:
        path = getattr(args, name, None)
        if path is not None and not (name == "data" and os.path.isdir(path)):  # a ROS 2 bag is a folder
            check_file(path, sys.maxsize)
    scenario = getattr(args, "scenario", None)
    if scenario is not None and os.path.lexists(scenario):
        check_file(scenario, sys.maxsize)

# -- calibration conditions, its health at run time, recorded data (issue 22) ---------------------
def _calibration_args(r, *data_commands) -> None:
    """``run``'s --reuse-calibration and --on-shift; the recorded-data options of ``train``,
    ``evaluate`` and ``calibrate`` (--columns, the bag topics)."""
    r.add_argument("--reuse-calibration", action="store_true",
                   help="keep --model's stored calibration even when it was made under other "
                   "conditions (noise, robot parameters, controller): warned about, not recalibrated")
    r.add_argument("--calibration-tolerance", type=float, default=None, metavar="M",
                   help="stop the closed-loop calibration (from 12 episodes on) once a batch of 6 "
                   "episodes moved the quantile at --confidence by at most M metres (default "
                   "kcpmpc.pipeline.CALIBRATION_TOLERANCE, 0.005; 0: run every --calibration-runs "
                   "episode)")
    r.add_argument("--on-shift", default="warn", choices=("warn", "adapt", "stop"),  # safety.SHIFT_ACTIONS
                   help="when the run's one-step errors miss the calibrated quantile clearly more "
                   "often than alpha (a binomial test over a window; the result's "
                   "calibration_health): warn (default), adapt (switch on the adaptive margin, "
                   "step size --aci or 0.005), stop (infinite margin: the robot brakes to a stop)")
    for q in data_commands:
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


def _load_data(args, system):
    """--data as ``Trajectories``: a CSV/npz file (--columns) or a ROS bag (--state-topic,
    --input-topic)."""
    from ..models import read_recorded

    columns = {}
    for pair in (args.columns.split(",") if args.columns else []):
        role, sep, column = pair.partition("=")
        if not sep or not role.strip() or not column.strip():
            raise UsageError(f"--columns: expected ROLE=COLUMN[,ROLE=COLUMN...], got {args.columns!r}")
        if role.strip() in columns:
            raise UsageError(f"--columns: role {role.strip()!r} given twice")
        columns[role.strip()] = column.strip()
    return read_recorded(args.data, system, columns=columns, state_topic=args.state_topic,
                         input_topic=args.input_topic)


def _tolerance(args) -> Optional[float]:
    """--calibration-tolerance (``run`` only; 0: no early stop), checked."""
    from ..pipeline import CALIBRATION_TOLERANCE

    if not hasattr(args, "calibration_tolerance"):   # sweep: every calibration run
        return None
    tolerance = CALIBRATION_TOLERANCE if args.calibration_tolerance is None else args.calibration_tolerance
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise UsageError(f"--calibration-tolerance: must be a number of metres >= 0, got {tolerance}")
    return tolerance or None


def _shift_guard(scenario, args, calibration, delta, online):
    """The run's online margin: ``ShiftGuard`` around the deployed margin (the health of the
    calibration at --confidence, --on-shift's action, --aci's adaptive margin if given)."""
    from ..safety import CalibrationHealth, ShiftGuard

    if args.confidence == 0:   # no margin to watch
        return online
    entry = calibration.at(args.confidence)
    part = entry.calibrator if entry is not None else calibration.one_step
    quantile = float(part.quantile(args.confidence))
    if not np.isfinite(quantile):
        return online
    health = CalibrationHealth(quantile, 1.0 - args.confidence)
    return ShiftGuard(delta, health, args.on_shift, gamma=0.005 if args.aci is None else args.aci,
                      online=online)


def _health_record(online) -> dict:
    """The result's ``calibration_health`` (and a warning line when a shift was reported)."""
    from ..safety import ShiftGuard

    if not isinstance(online, ShiftGuard):
        return {}
    report = online.report()
    if report["shift_detected"]:
        log.warning(f"calibration shift at step {report['detected_at_step']}: "
                    f"{report['total_misses']} of {report['total_scores']} one-step errors exceeded the "
                    f"calibrated quantile {report['quantile']:.4g} m (expected {report['alpha']:.3g} of "
                    f"them; last window {report['misses']}/{report['scores']}, binomial p = "
                    f"{report['p_value']:.2g}); --on-shift {report['on_shift']}")
    return {"calibration_health": report}


# -- helpers --------------------------------------------------------------------------------------
def _load_scenario(name: str):
    """A scenario file, or a shipped example by name; neither lists the examples."""
    from ..core import did_you_mean
    from ..world import example_path, list_examples, load_scenario

    path = Path(name)
    if not path.exists():
        if name in list_examples():
            path = example_path(name)
        else:
            stem = name[:-5] if name.endswith(".json") else name
            raise UsageError(f"{name}: no such scenario file or shipped example"
                             f"{did_you_mean(stem, list_examples())}; the examples are: "
                             f"{', '.join(list_examples())}")
    return load_scenario(path)


def _mpc_options(text: str) -> dict:
    """--mpc KEY=VALUE,...: values are JSON (a number, or a [list] that may hold commas), checked
    by ``check_mpc_options``."""
    import re

    from ..core import check_mpc_options

    out = {}
    pairs = re.findall(r"\s*([^=,\s]+)\s*=\s*(\[[^\]]*\]|[^,]*)\s*(?:,|$)", text)
    rebuilt = ",".join(f"{k}={v}" for k, v in pairs)
    if not pairs or rebuilt.replace(" ", "") != text.replace(" ", "").rstrip(","):
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE[,KEY=VALUE...], got {text!r}")
    for key, value in pairs:
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            raise argparse.ArgumentTypeError(f"{key}: must be a number or a list of numbers, "
                                             f"got {value!r}") from None
    try:
        return check_mpc_options("", out)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _task(args):
    """The scenario of ``run`` and ``sweep``: the file or shipped example, with --system's robot
    (``with_system``; its notes printed) and --mpc's settings over the scenario's ``mpc``."""
    import dataclasses

    from ..world import ScenarioError, with_system

    scenario = _load_scenario(args.scenario)
    if args.system:
        try:
            scenario, notes = with_system(scenario, args.system, **_params(args.param))
        except ScenarioError as exc:
            raise UsageError(f"--system {args.system}: {exc.message}") from None
        for note in notes:
            log.warning("%s", note)
    elif args.param:
        raise UsageError("--param needs --system")
    if args.mpc:
        scenario = dataclasses.replace(scenario, mpc={**scenario.mpc, **args.mpc})
    return scenario


def _params(pairs: List[str]) -> dict:
    """--param KEY=VALUE pairs; values are JSON (numbers, lists, true/false), else strings."""
    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"--param: expected KEY=VALUE, got {pair!r}")
        if key == "dt":
            raise UsageError("--param dt: the control period is set with --dt")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def _system_for(args, extra: dict, model_path: str):
    """The system of a command on a model file: --system (checked against the file's record), or
    the system the file records; a file with neither is refused."""
    from ..world import layout_mismatch, make_system, system_from_description

    record = extra.get("system")
    if record is not None and not isinstance(record, dict):
        raise UsageError(f"{model_path}: the system record must be an object, got {type(record).__name__}")
    if args.system:
        params = _params(args.param)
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


def _guarantee(args) -> dict:
    """--guarantee and --pac-delta as the calibrators' parameters (defaults without them)."""
    from ..safety.conformal import PAC_DELTA

    guarantee = getattr(args, "guarantee", "marginal")
    pac_delta = getattr(args, "pac_delta", None)
    if pac_delta is not None and guarantee != "pac":
        raise UsageError("--pac-delta applies to --guarantee pac only")
    return {"guarantee": guarantee, "pac_delta": PAC_DELTA if pac_delta is None else pac_delta}


def _set_guarantee(calibration, guarantee: dict) -> None:
    """Give the calibration's calibrators the guarantee of ``_guarantee`` (its margins follow)."""
    for part in (calibration.one_step, calibration.horizon):
        if part is not None:
            part.set_params(**guarantee)


def _model_file(scenario, args):
    """(model, extra) of --model, checked to record the scenario's system (name, state layout,
    dt); other parameters are noted."""
    from ..models import load_model
    from ..world import layout_mismatch

    model, extra = load_model(args.model)
    record = extra.get("system")
    if not isinstance(record, dict):
        raise UsageError(f"--model {args.model}: the model file records no system, so it cannot be "
                         f"checked against the scenario's {scenario.system.name}; retrain it with "
                         f"`kcpmpc train`")
    if diff := layout_mismatch(record, scenario.system):
        raise UsageError(f"--model {args.model}: it is a model of {record.get('name')!r}, which does "
                         f"not match the scenario's {scenario.system.name}: {diff}")
    if record.get("params") != scenario.system.params():
        log.warning("the model was trained with %s parameters %s, the scenario has %s",
                    scenario.system.name, record.get("params"), scenario.system.params())
    return model, extra


def _uncalibrated_model(scenario, args):
    """The model of a run at confidence 0 (no margin): --model's, or the default model trained
    without its calibration (``default_training``, seconds): no calibration runs."""
    from ..pipeline import default_training

    if args.model:
        return _model_file(scenario, args)[0]
    log.info("confidence 0: no margin, so no calibration; training the default model ...")
    return default_training(scenario, lift=args.lift, seed=args.seed, progress=False)[0]


def _model_for(scenario, args, confidence=None):
    """(model, calibration) from --model or the cached default model; with ``confidence`` also
    calibrated at the margin it deploys (``calibrate_deployed``, stored with the calibration).

    A model file must record the scenario's system (``_model_file``); its stored
    calibration is reused when it was obtained from recorded data of that system or in closed
    loop for this very task (``calibration_task``), else the model is calibrated now and the
    calibration stored in the file for the next run."""
    from ..models import save_model
    from ..pipeline import (calibrate, calibrate_deployed, Calibration, calibration_task, condition_differences,
                            default_model, scenario_conditions)

    guarantee = _guarantee(args)
    if not args.model:
        return default_model(scenario, lift=args.lift, seed=args.seed, cache=not args.no_cache,
                             n_calibration=args.calibration_runs, confidence=confidence,
                             jobs=getattr(args, "jobs", -1), tolerance=_tolerance(args), **guarantee)
    model, extra = _model_file(scenario, args)
    task = json.loads(json.dumps(calibration_task(scenario, n_scenarios=args.calibration_runs)))
    calibration, changed = None, False
    if "calibration" in extra:
        try:
            stored = Calibration.from_dict(extra["calibration"])
        except ValueError as exc:
            raise UsageError(f"--model {args.model}: {exc}") from None
        how = stored.obtained
        reuse = getattr(args, "reuse_calibration", False)
        differences = condition_differences(stored.conditions,
                                            scenario_conditions(scenario, getattr(args, "controller", "rg")))
        if differences:
            log.warning("the calibration in %s was made under other conditions: %s; %s", args.model,
                        "; ".join(differences),
                        "reusing it (--reuse-calibration; --on-shift watches it)" if reuse else
                        "recalibrating (--reuse-calibration keeps it)")
        if reuse or (not differences and (how.get("method") == "recorded_data" or how.get("task") == task)):
            source = (f"recorded data {how.get('file')}" if how.get("method") == "recorded_data"
                      else "closed loop on this task" if how.get("task") == task else "closed loop")
            log.info("using the calibration stored in %s (%s, %d scores)", args.model, source,
                     stored.one_step.n_samples_)
            if stored.conditions and stored.conditions["noise"] is None:
                log.info("the calibration's noise is not known (recorded data); --on-shift watches "
                         "its one-step errors")
            calibration = stored
    if calibration is None:
        log.info("calibrating the model in closed loop on random training scenarios ...")
        calibration, changed = calibrate(model, scenario, n_scenarios=args.calibration_runs,
                                         controller=getattr(args, "controller", "rg"),
                                         jobs=getattr(args, "jobs", None), confidence=confidence,
                                         tolerance=_tolerance(args)), True
    _set_guarantee(calibration, guarantee)
    if confidence and calibration.at(confidence) is None and calibration.runs:
        log.info("calibrating at the deployed margin for confidence %s ...", confidence)
        calibrate_deployed(model, scenario, calibration, confidence, jobs=getattr(args, "jobs", None))
        changed = True
    if changed:
        try:
            save_model(model, args.model, extra={**extra, "calibration": calibration.to_dict()})
            log.info("stored the calibration in %s", args.model)
        except (OSError, ValueError) as exc:
            log.warning("cannot store the calibration in %s: %s", args.model, exc)
    return model, calibration


def _summary_row(res) -> dict:
    d = res.to_dict()
    return {k: d[k] for k in ("controller", "confidence", "delta", "reached_all", "targets_reached",
                              "termination", "steps", "time_s", "collision_steps", "min_clearance",
                              "slack_active_steps", "solver_failures")} | {
        "step_ms_median": d["step_ms"]["median"]}


def _print_table(rows: List[dict]) -> None:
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


def _write_json(path, obj) -> None:
    from ..core import atomic_write, dumps

    text = dumps(obj, indent=1)   # floats to the precision measured (kcpmpc.core.jsonsafe)
    with atomic_write(path) as f:
        f.write(text)


def _save_figure(fig, path) -> None:
    from ..core import atomic_path

    with atomic_path(path) as tmp:  # the temporary name keeps the suffix: same format
        fig.savefig(tmp, dpi=120)


def _check_outputs(files=(), directories=(), figures=(), inputs=(), force=False) -> None:
    """Every output path checked before any work starts (``kcpmpc.core.atomic.check_writable``:
    never one of the command's ``inputs``, never a special file, a symlink out of its folder only
    with ``--force``); a figure's suffix must be a format matplotlib writes."""
    from matplotlib.figure import Figure

    from ..core import check_writable

    formats = Figure().canvas.get_supported_filetypes()
    for path in figures:
        if path is not None and Path(path).suffix.lower().lstrip(".") not in formats:
            raise UsageError(f"{path}: unknown figure format {Path(path).suffix!r}; "
                             f"use one of {', '.join('.' + f for f in sorted(formats))}")
    for path in (*files, *figures):
        if path is not None:
            check_writable(path, inputs=inputs, force=force)
    for path in directories:
        check_writable(path, directory=True)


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


# -- commands ---------------------------------------------------------------------------------------
def cmd_train(args) -> int:
    from ..models import collect_random
    from ..models import evaluate_model, fit_model, make_model
    from ..models import save_model
    from ..world import make_system

    _check_outputs(files=[args.out], inputs=[args.data], force=args.force)
    system = make_system(args.system, dt=args.dt, **_params(args.param))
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

    _check_outputs(files=[args.json_out], inputs=[args.model, args.data], force=args.force)
    model, extra = load_model(args.model)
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
        _write_json(args.json_out, out)
    return 0


def cmd_calibrate(args) -> int:
    from ..models import load_model, save_model
    from ..pipeline import calibrate_from_data, margin_for

    _check_outputs(files=[args.out or args.model], inputs=[args.data], force=args.force)
    model, extra = load_model(args.model)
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


def _run_world(args, settings) -> int:
    """``kcpmpc run WORLD.yaml``: an IR-SIM world, its robot's model learned in IR-SIM (or
    ``--model``), the run judged by IR-SIM; the result file names the world."""
    from ..integrations import load_world, replayed_obstacles, world_path
    from ..pipeline import margin_for
    from ..control import controller_needs_model
    from ..integrations import model_from_file, result_dict, run_world, world_model

    if args.aci is not None or args.compile:
        raise UsageError("--aci and --compile are not available on IR-SIM worlds")
    world = load_world(world_path(args.scenario))
    if args.obstacles == "lidar":  # checked before any work
        world.check_lidar()
    forecaster = _obstacle_forecaster(args, world, settings.horizon)
    model, delta = None, 0.0
    if controller_needs_model(args.controller):
        model, calibration = (model_from_file(args.model, world) if args.model else
                              world_model(world, lift=args.lift, seed=args.seed,
                                          cache=not args.no_cache))
        _set_guarantee(calibration, _guarantee(args))
        delta = margin_for(calibration, args.confidence, horizon_wise=args.horizon_wise)
    res, plant = run_world(world, args.controller, model, delta=delta, confidence=args.confidence,
                           seed=args.seed, settings=settings, progress=True, return_plant=True,
                           forecaster=forecaster, obstacles=args.obstacles)
    _print_table([_summary_row(res)])
    record = {}
    if args.obstacles == "lidar" or world.occupancy is not None:  # the LidarPlant or MapPlant round IR-SIM's
        record, plant = plant.record(), plant.plant
    if args.out:
        _write_json(args.out, {**result_dict(res, world), **record, **_obstacle_record(args, forecaster)})
    if args.plot or args.gif:  # through the atomic writer, as every output
        import dataclasses
        scenario = dataclasses.replace(world.scenario, obstacles=replayed_obstacles(plant))
        if args.plot:
            from .plotting import plot_trajectory
            _save_figure(plot_trajectory(scenario, res, title=f"{world.name}: {args.controller}"), args.plot)
        if args.gif:
            from ..core import atomic_path
            from .plotting import animate_run
            with atomic_path(args.gif) as tmp:
                animate_run(scenario, res, tmp)
    return _summarise(args, [res])


# -- PyBullet plants -------------------------------------------------------------------------------
def _run_bullet(args, settings) -> int:
    """``kcpmpc run SCENARIO --plant pybullet:ROBOT``: the scenario with PyBullet's robot
    (``kcpmpc.integrations.bullet_run.bullet_scenario``), its model learned and calibrated on
    PyBullet, the run judged by PyBullet; the result file names the plant."""
    from ..control import controller_needs_model
    from ..integrations.bullet import parse_plant, require_pybullet
    from ..integrations.bullet_run import bullet_model, bullet_result_dict, bullet_scenario, run_bullet
    from ..integrations import is_world
    from ..pipeline import margin_for

    robot = parse_plant(args.plant)   # checked before any work
    require_pybullet()
    if is_world(args.scenario):
        raise UsageError("--plant: runs a scenario file; an IR-SIM world runs on IR-SIM")
    if args.aci is not None or args.compile or args.model:
        raise UsageError("--aci, --compile and --model are not available with --plant")
    if getattr(args, "predictor", None) is not None or args.system or args.param:
        raise UsageError("--predictor, --system and --param are not available with --plant "
                         "(the plant's robot is the system; its agents are not forecast yet)")
    scenario = bullet_scenario(_load_scenario(args.scenario), robot)
    model, delta = None, 0.0
    if controller_needs_model(args.controller):
        model, calibration = bullet_model(scenario, lift=args.lift, seed=args.seed,
                                          n_calibration=args.calibration_runs, cache=not args.no_cache,
                                          confidence=None if args.horizon_wise else args.confidence,
                                          tolerance=_tolerance(args))
        _set_guarantee(calibration, _guarantee(args))
        delta = margin_for(calibration, args.confidence, horizon_wise=args.horizon_wise)
    res, plant = run_bullet(scenario, model, args.controller, delta=delta, confidence=args.confidence,
                            seed=args.seed, settings=settings, progress=True, obstacles=args.obstacles)
    if args.out:   # with --obstacles lidar also the perception fields (LidarPlant.record)
        record = plant.record() if args.obstacles == "lidar" else {}  # type: ignore[union-attr]
        _write_json(args.out, {**bullet_result_dict(res, scenario), **record})
    return _finish_run(argparse.Namespace(**{**vars(args), "out": None}), scenario, res)  # the figures


def cmd_run(args) -> int:
    from ..control import controller_needs_model, run_scenario, task_settings
    from ..integrations import is_world
    from ..control import MPCSettings
    from ..control import qp_solver_names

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
    _check_outputs(files=[args.out, args.gif], figures=[args.plot], force=args.force,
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
    horizon = task_settings(scenario.system, scenario.mpc, settings).horizon  # the MPC's own
    forecaster = _obstacle_forecaster(args, None, horizon)
    if not controller_needs_model(args.controller):  # a model-free controller: no model to train
        if args.aci is not None or args.horizon_wise:
            raise UsageError(f"--aci and --horizon-wise adapt a model's margin; --controller "
                             f"{args.controller} uses no model")
        return _finish_run(args, scenario, runner(scenario, None, args.controller,
                                                  seed=args.seed, progress=True), extra)
    online = None
    if args.confidence == 0 and args.aci is None and not args.horizon_wise:  # no margin: no calibration
        model, delta = _uncalibrated_model(scenario, args), 0.0
    else:
        model, delta, online, state_margins = _calibrated_model(scenario, args)
        settings = dataclasses.replace(settings, state_margins=state_margins)
    controller = None
    if forecaster is not None:
        from ..control import make_controller
        controller = make_controller(args.controller, scenario, model, delta, settings, forecaster=forecaster)
    res = runner(scenario, model, args.controller, delta=delta, confidence=args.confidence,
                 seed=args.seed, progress=True, online=online, settings=settings,
                 controller_objects=controller)
    return _finish_run(args, scenario, res, {**extra, **_obstacle_record(args, forecaster),
                                             **_health_record(online)})


def _calibrated_model(scenario, args):
    """(model, deployed margin, online adaptive margin or None, state margins) of ``run`` on a
    scenario: the model and calibration of ``_model_for`` (``--model`` or the cached default),
    the margin at ``--confidence``, ``--aci``'s adaptation, the calibrated one-step error of each
    state with declared limits at ``--confidence`` (``Calibration.state_margins``)."""
    from ..pipeline import margin_for

    model, calibrator = _model_for(scenario, args, None if args.horizon_wise else args.confidence)
    horizon_wise = args.horizon_wise or _delayed_input(model, scenario.system, calibrator, args)
    delta = margin_for(calibrator, args.confidence, horizon_wise=horizon_wise)
    if args.model:  # a stored calibration is not authenticated: say what it deploys
        log.warning("deploying the margin Delta = %.4g m of the calibration in %s", np.max(delta), args.model)
    online = None
    if args.aci is not None:
        from ..safety import AdaptiveConformal
        if args.horizon_wise:
            raise UsageError("--aci adapts the one-step margin; it does not combine with --horizon-wise")
        if not (args.aci > 0 and np.isfinite(args.aci)):
            raise UsageError(f"--aci: the step size must be a number > 0, got {args.aci}")
        online = AdaptiveConformal(alpha=1.0 - args.confidence, gamma=args.aci).fit(calibrator.one_step.scores_)
    state_margins = calibrator.state_margins(args.confidence) if hasattr(calibrator, "state_margins") else {}
    return model, delta, _shift_guard(scenario, args, calibrator, delta, online), state_margins


def _delayed_input(model, system, calibrator, args) -> bool:
    """Whether ``run`` deploys the horizon-wise margins without ``--horizon-wise``: for a robot
    whose input moves its position only from the second step on (``kcpmpc.models.input_delay``:
    commanded by accelerations), the constraint at step k must absorb the k-step prediction error,
    as in a tube (the first planned position is the velocity's, not the input's, so a one-step
    margin leaves the error of the steps before unanswered); not with ``--aci`` (it adapts the
    one-step margin) nor for a calibration without a horizon-wise part."""
    from ..models import input_delay

    if args.aci is not None or getattr(calibrator, "horizon", None) is None or args.confidence == 0:
        return False
    if input_delay(model, system) < 2:
        return False
    log.info("%s's input moves its position after 2 steps: deploying the horizon-wise margins "
             "(the k-step error at step k)", system.name)
    return True


# -- --obstacles lidar: the controller given what a lidar perceives -------------------------------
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
    _print_table([_summary_row(res)])
    if args.out:
        _write_json(args.out, {**res.to_dict(), **(extra or {})})
    if args.plot:
        from .plotting import plot_trajectory
        _save_figure(plot_trajectory(scenario, res), args.plot)
    if args.gif:
        from ..core import atomic_path
        from .plotting import animate_run
        with atomic_path(args.gif) as tmp:
            animate_run(scenario, res, tmp)
    return _summarise(args, [res])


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
    rows = [_summary_row(r) for r in runs.values()]
    _print_table(rows)
    for (ctrl, conf), r in runs.items():
        _write_json(out / f"result_{ctrl}_{conf:g}.json", r.to_dict())
    _write_json(out / "summary.json", {"scenario": scenario.name, "runs": rows,
                                       "calibration_samples": int(calibrator.one_step.n_samples_)})
    rg = runs[("rg", conf0)]
    figs = {
        "trajectory": plot_trajectory(scenario, rg),
        "clearance": plot_clearance([runs[("rg", c)] for c in SWEEP_CONFIDENCES],
                                    labels=[f"confidence {c:g}" for c in SWEEP_CONFIDENCES]),
        "rg_vs_soft": plot_rg_vs_soft(scenario, rg, runs[("soft", conf0)]),
    }
    for name, fig in figs.items():
        _save_figure(fig, out / f"{figures_prefix}{name}.png")
    print(f"wrote results and figures to {out}/")
    return list(runs.values())


def cmd_sweep(args) -> int:
    _check_outputs(directories=[args.out])
    scenario = _task(args)
    model, calibrator = _model_for(scenario, args)
    results = _compare(scenario, model, calibrator, args.seed, Path(args.out), "", args.horizon_wise,
                       args.jobs)
    return _summarise(args, results)


def cmd_demo(args) -> int:
    from ..world import example_path, load_scenario
    from ..pipeline import cache_dir
    from ..pipeline import default_model

    _check_outputs(directories=[args.out])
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
    return _summarise(args, results)


# -- other agents' predicted motion and its regions (kcpmpc.prediction) ----------------------------
OBSTACLE_WORLDS = 20        # jittered copies of a world recorded for the obstacles' regions
OBSTACLE_SEED = 5000        # their IR-SIM seeds start here (apart from a run's --seed)
OBSTACLE_ACI_GAMMA = 0.005  # kcpmpc.prediction.DEFAULT_ACI_GAMMA, written out so --help imports nothing heavy


def _obstacle_prediction_args(r, sub, predictors: List[str]) -> None:
    """``run``'s obstacle-prediction options and the ``calibrate-obstacles`` command."""
    predictor_names = lambda: predictors  # noqa: E731
    r.add_argument("--predictor", default=None, choices=predictor_names(),
                   help="predict the other agents' positions over the horizon with this predictor "
                   "and tighten each obstacle's constraint by its conformal region (default: "
                   "constant measured velocity, no regions)")
    r.add_argument("--obstacle-confidence", type=_confidence, default=0.95, metavar="C",
                   help="confidence 1 - alpha of the agents' regions over the whole horizon "
                   "(default 0.95; 0: predictions without regions)")
    r.add_argument("--obstacle-aci", type=float, nargs="?", const=OBSTACLE_ACI_GAMMA, default=None,
                   metavar="GAMMA",
                   help="adapt the regions online (lagged adaptive conformal inference, Dixit et "
                   f"al. 2023) with step size GAMMA (without a value {OBSTACLE_ACI_GAMMA:g}, Gibbs & "
                   "Candes 2021's choice)")
    r.add_argument("--obstacle-model", default=None, metavar="FILE",
                   help="the predictor and its scores from `kcpmpc calibrate-obstacles` (default on "
                   "an IR-SIM world: recorded now in jittered copies of it)")
    o = sub.add_parser("calibrate-obstacles", help="fit a predictor of the other agents and its "
                       "conformal scores on tracks recorded in an IR-SIM world (or a CSV)")
    o.add_argument("scenario", help="IR-SIM world YAML file (whose jittered copies are recorded), "
                   "or any name with --tracks")
    o.add_argument("--tracks", default=None, metavar="CSV",
                   help="recorded tracks instead (columns agent, t, x, y; one period)")
    o.add_argument("--predictor", default="cv", choices=predictor_names(), help="default cv")
    o.add_argument("--horizon", type=_positive_int, default=10, help="MPC horizon N (default 10)")
    o.add_argument("--worlds", type=_positive_int, default=OBSTACLE_WORLDS,
                   help=f"jittered copies of the world to record (default {OBSTACLE_WORLDS})")
    o.add_argument("--seed", type=int, default=OBSTACLE_SEED,
                   help=f"seed of the copies and the fit/calibration split (default {OBSTACLE_SEED})")
    o.add_argument("--obstacles", default="truth", choices=("truth", "lidar"),
                   help="truth (default): calibrate on the agents' true tracks; lidar: on the tracks "
                   "the perception layer makes from the robot's lidar2d, scored against the truth "
                   "(for `run --obstacles lidar`)")
    o.add_argument("--out", required=True, help="model file to write (.kcp)")


def _obstacle_regions(args, world, horizon: int, predictor: str, worlds: int, seed: int):
    """Fitted ``ObstacleRegions``: from --tracks, else recorded in the IR-SIM ``world`` (with
    ``--obstacles lidar`` the perception layer's tracks, scored against the truth)."""
    from ..prediction import ObstacleRegions, read_tracks_csv

    if getattr(args, "tracks", None):
        tracks, dt = read_tracks_csv(args.tracks)
    elif world is not None and getattr(args, "obstacles", "truth") == "lidar":  # the perception's tracks
        from ..integrations.irsim_tracks import record_perceived_runs
        runs = record_perceived_runs(world, n_worlds=worlds, seed=seed)
        regions = ObstacleRegions(predictor, horizon=horizon, seed=seed).fit_perceived(runs, world.dt)
        return regions, sum(len(r.tracks) for r in runs)
    elif world is not None:
        from ..integrations.irsim_tracks import record_world_tracks
        tracks, dt = record_world_tracks(world, n_worlds=worlds, seed=seed), world.dt
    else:
        raise UsageError("obstacle regions need tracks: an IR-SIM world to record them in, or "
                         "--tracks CSV (calibrate-obstacles) / --obstacle-model FILE (run)")
    return ObstacleRegions(predictor, horizon=horizon, seed=seed).fit(tracks, dt), len(tracks)


def _obstacle_forecaster(args, world, horizon: int):
    """The run's ``AgentForecaster`` (None without --predictor), every option checked first."""
    from ..control import MPC_CONTROLLERS
    from ..prediction import AgentForecaster, load_regions

    if args.predictor is None:
        if args.obstacle_aci is not None or args.obstacle_model is not None:
            raise UsageError("--obstacle-aci and --obstacle-model need --predictor")
        return None
    if args.controller not in MPC_CONTROLLERS:
        raise UsageError(f"--predictor tightens kcpmpc's MPC; --controller {args.controller} is not one "
                         f"({', '.join(MPC_CONTROLLERS)})")
    gamma = args.obstacle_aci
    if gamma is not None and not (gamma > 0 and np.isfinite(gamma)):
        raise UsageError(f"--obstacle-aci: the step size must be a number > 0, got {gamma}")
    if args.obstacle_model is not None:
        regions, extra = load_regions(args.obstacle_model)
        source = extra.get("obstacles", "truth") if isinstance(extra, dict) else "truth"
        if source != getattr(args, "obstacles", "truth"):
            warnings.warn(f"--obstacle-model {args.obstacle_model} was calibrated on {source} tracks, the "
                          f"run's obstacles are {args.obstacles}: its regions may not cover what the MPC sees", stacklevel=2)
        if regions.predictor != args.predictor:
            raise UsageError(f"--obstacle-model {args.obstacle_model} holds the predictor "
                             f"{regions.predictor!r}, not --predictor {args.predictor}")
        if int(regions.horizon) != horizon:
            raise UsageError(f"--obstacle-model {args.obstacle_model}: horizon {regions.horizon}, the "
                             f"MPC's is {horizon}")
    else:
        regions, _ = _obstacle_regions(args, world, horizon, args.predictor, OBSTACLE_WORLDS, OBSTACLE_SEED)
    return AgentForecaster(regions, args.obstacle_confidence, gamma)


def _obstacle_record(args, forecaster) -> dict:
    """The result file's ``obstacle_prediction``: the predictor, the calibrated radii per step,
    the observed coverage (per step and over whole horizons); {} without a predictor."""
    if forecaster is None:
        return {}
    return {"obstacle_prediction": {
        "predictor": args.predictor, "confidence": args.obstacle_confidence,
        "aci_gamma": args.obstacle_aci, "radii": forecaster.base.tolist(),
        "final_radii": (forecaster.aci.radii() if forecaster.aci is not None else forecaster.base).tolist(),
        "coverage": forecaster.coverage()}}


def cmd_calibrate_obstacles(args) -> int:
    from ..integrations import is_world, load_world, world_path
    from ..prediction import save_regions

    _check_outputs(files=[args.out])
    world = load_world(world_path(args.scenario)) if args.tracks is None and is_world(args.scenario) else None
    if args.tracks is None and world is None:
        raise UsageError(f"{args.scenario}: not an IR-SIM world; give --tracks CSV to calibrate on "
                         f"recorded tracks")
    if args.obstacles == "lidar":  # checked before any work
        if world is None:
            raise UsageError("calibrate-obstacles --obstacles lidar records an IR-SIM world; not with --tracks")
        world.check_lidar()
    regions, n_tracks = _obstacle_regions(args, world, args.horizon, args.predictor, args.worlds, args.seed)
    save_regions(regions, args.out, {"source": args.tracks if world is None else str(world.path),
                                     "tracks": n_tracks, "predictor": args.predictor,
                                     "obstacles": args.obstacles})
    radii = ", ".join(f"{c:g}: {regions.radii(c)[-1]:.3g} m" for c in (0.9, 0.95))
    print(f"fitted {args.predictor} on {n_tracks} tracks with {len(regions.scores_)} calibration "
          f"windows; step-{args.horizon} radius at confidence {radii}; wrote {args.out}")
    return 0


# -- kcpmpc record: closed-loop logs for `calibrate --data` and `train --data` -----------------------
def _record_args(sub):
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
    group.add_argument("--lift", default="bilinear", choices=LIFT_CHOICES,
                       help="lift of the default model a model-based controller runs (trained, "
                       "not calibrated; default bilinear)")
    group.add_argument("--model", help="a model file from `kcpmpc train` instead")
    q.add_argument("--delta", type=_number_arg("delta", at_least=0.0), default=0.05, metavar="M",
                   help="the margin the controller keeps [m] (default 0.05, the nominal margin of "
                   "closed-loop calibration)")
    q.add_argument("--episodes", type=_positive_int, default=10, help="episodes (default 10)")
    q.add_argument("--steps", type=_positive_int, default=None,
                   help="at most this many steps per episode (default: calibration's)")
    q.add_argument("--seed", type=_seed, default=0,
                   help="seed of the tasks, their noise and the default model (default 0)")
    add_parallel_arguments(q, "auto", "the episodes")
    return q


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
    _check_outputs(files=[args.out], inputs=[args.model], force=args.force)
    if args.controller not in controller_names():
        raise UsageError(f"--controller: unknown controller {args.controller!r}"
                         f"{did_you_mean(args.controller, controller_names())}; known: "
                         f"{', '.join(controller_names())}")
    like = _load_scenario(args.scenario)
    if not like.system.has_dynamics:
        raise UsageError(f"system {like.system.name!r} has no known equations: record it on its "
                         f"plant (Python API: kcpmpc.models.record_episode)")
    model = None
    if controller_needs_model(args.controller):
        model = (_model_file(like, args)[0] if args.model else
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


COMMANDS = {"record": cmd_record, "train": cmd_train, "evaluate": cmd_evaluate, "calibrate": cmd_calibrate,
            "run": cmd_run, "sweep": cmd_sweep, "demo": cmd_demo,
            "calibrate-obstacles": cmd_calibrate_obstacles}


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    logging.getLogger("kcpmpc").warning("%s", message)


def main(argv: Optional[List[str]] = None) -> int:
    """Run one command; bad input (arguments, scenario or model files, unwritable outputs) is one
    line on stderr and exit status 2; a run that failed on a worker is one line and status 1, as
    is a run with a collision step under ``--fail-on-collision`` (``COLLISION_STATUS``).
    Messages (``messages``: -v / -q) and warnings (a bypassed cache) are one line each."""
    from ..core import TaskError, dask_cluster, one_line

    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            args = _build_parser().parse_args(argv)
            _check_inputs(args)   # before the heavy imports of the command
            with messages(args.verbose, args.quiet), dask_cluster(getattr(args, "dask", None)):
                return COMMANDS[args.command](args)
    except TaskError as exc:  # a run failed on a worker: one line, not a bad input
        print(f"kcpmpc: error: {one_line(str(exc))}", file=sys.stderr)
        return 1
    except (UsageError, ValueError, OSError) as exc:  # bad input (arguments, files, outputs)
        # one line whatever a path or a value holds (a newline in a file name included)
        print(f"kcpmpc: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("kcpmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
