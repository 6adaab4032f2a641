"""Closed-loop conformal calibration (Algorithm 1, lines 3 to 5) and the default model.

``calibrate`` runs the learned model under the deployment controller on random training tasks
like the task (``training_scenarios``), through the one closed loop (``run_scenario``), and fits
the one-step calibrator on the position errors of its one-step predictions and the horizon-wise
one on the i-step-ahead errors (``horizon_errors``); ``calibrate_deployed`` recalibrates at the
margin that is deployed (a monotone fixed point); ``calibrate_from_data`` calibrates from
recorded logs; ``margin_for`` gives Delta = L Q + eps (Theorem 1). ``default_model`` trains,
calibrates and caches (``kcpmpc.pipeline.cache``) the default model of a task's system.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
from sklearn.base import clone

from .. import __version__
from .cache import cached_model, code_fingerprint, model_key, system_fingerprint
from .screening import screen_episodes
from ..safety.conformal import PAC_DELTA, ConformalCalibrator, HorizonCalibrator, quantile_interval
from ..control import run_scenario, MPCSettings, controller_needs_model, task_settings, terminal_input
from ..models import Trajectories, collect_random, LIFT_NAMES, fit_model
from ..world import ObstacleSet, Slots, merge_slots, System
from ..core import (check_number, check_numbers, check_vector, format_number, one_line, parallel_map, Plant,
                    show)
from ..planning import ReferenceGenerator
from ..world.scenario import DEFAULT_BOX, Disturbance, Scenario, random_scenario

__all__ = ["CALIBRATION_STEPS", "CALIBRATION_TOLERANCE", "EARLY_STOP_BATCH", "EARLY_STOP_MIN_EPISODES",
           "MARGIN_TOLERANCE", "Calibration", "DeployedCalibration",
           "calibration_conditions", "scenario_conditions", "check_conditions", "condition_differences",
           "calibrate", "calibrate_deployed", "calibrate_from_data", "calibration_episode", "check_task",
           "calibration_task", "calibrators", "horizon_errors", "training_scenarios",
           "default_model", "default_training", "margin_for", "common_slots", "episode_groups",
           "state_error_calibrators"]

log = logging.getLogger(__name__)
CALIBRATION_STEPS = 300   # the step limit of a calibration episode (and of its training task)


def disturbance(scenario: Scenario) -> Disturbance:
    """The scenario's disturbance (``Scenario`` fills a missing one with no noise)."""
    if scenario.disturbance is None:
        raise ValueError(f"scenario {scenario.name!r}: has no disturbance record")
    return scenario.disturbance


def training_scenarios(like: Scenario, n: int, seed: int) -> List[Scenario]:
    """Random tasks with the same system, dt, disturbance, radius, footprint and workspace as ``like``,
    drivable by a car-like system (``random_scenario``'s ``turning_radius``: the system's)."""
    ws = like.workspace
    box = (ws.lower.tolist(), ws.upper.tolist()) if ws is not None else DEFAULT_BOX
    noise = disturbance(like)
    dist = noise.to_dict() if noise.active else None
    out = []
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s = random_scenario(rng, system=like.system.name, dt=like.dt, disturbance=dist, workspace=box,
                            agent_radius=like.agent_radius, turning_radius=like.system.turning_radius)
        s.system = like.system  # same parameters and input bounds as the task
        s.mpc = dict(like.mpc)  # and the same MPC settings
        s.footprint = like.footprint  # and the same body
        s.max_steps = CALIBRATION_STEPS
        out.append(s)
    return out


def _deployed_key(confidence: float, calibrator: ConformalCalibrator) -> str:
    """Where ``Calibration.deployed`` keeps the calibration at ``confidence`` for the guarantee
    of ``calibrator`` (its ``guarantee`` and ``pac_delta``): a PAC margin is another margin."""
    key = repr(float(confidence))
    return key if calibrator.guarantee == "marginal" else f"{key} pac {calibrator.pac_delta!r}"


@dataclass
class DeployedCalibration:
    """The calibration at one confidence, collected in closed loop at the margin it deploys.

    ``delta`` is the deployed margin and ``calibrator`` was fitted on runs that used it, with
    ``calibrator.margin(confidence) <= delta`` when ``converged``. ``iterations`` lists, per
    calibration pass, (margin the runs used, margin their scores give); ``fallback_steps`` the
    controller's fallback steps in each pass's runs.
    """

    confidence: float
    delta: float
    calibrator: ConformalCalibrator
    iterations: List[tuple]
    converged: bool
    fallback_steps: List[int] = field(default_factory=list)  # per pass: the runs' fallback steps

    def to_dict(self) -> dict:
        return {"confidence": float(self.confidence), "delta": float(self.delta),
                "calibrator": self.calibrator.to_dict(),
                "iterations": [[float(a), float(b)] for a, b in self.iterations],
                "converged": bool(self.converged), "fallback_steps": [int(n) for n in self.fallback_steps]}

    @classmethod
    def from_dict(cls, d: dict, where: str = "deployed") -> "DeployedCalibration":
        """Read ``to_dict`` output, every field checked (``ValueError`` naming it)."""
        _keys(where, d, _DEPLOYED_KEYS, _DEPLOYED_REQUIRED)
        iterations = d["iterations"]
        if not isinstance(iterations, list) or len(iterations) > MAX_ITERATIONS:
            raise ValueError(f"{where}.iterations: must be a list of at most {MAX_ITERATIONS} pairs")
        pairs = [tuple(check_vector(f"{where}.iterations[{i}]", it, 2)) for i, it in enumerate(iterations)]
        if any(v < 0 for pair in pairs for v in pair):
            raise ValueError(f"{where}.iterations: margins must be >= 0")
        if not isinstance(d["converged"], bool):
            raise ValueError(f"{where}.converged: must be true or false, got {show(d['converged'])}")
        return cls(check_number(f"{where}.confidence", d["confidence"], at_least=0, less_than=1),
                   check_number(f"{where}.delta", d["delta"], at_least=0),
                   _calibrator(ConformalCalibrator, d["calibrator"], f"{where}.calibrator"),
                   pairs, d["converged"], _fallback_counts(where, d.get("fallback_steps", [])))


@dataclass
class Calibration:
    """The calibration of a model: the paper's one-step calibrator (in closed loop at the nominal
    collection margin ``runs["delta"]``, or from recorded logs) and, beyond the paper, the
    horizon-wise one (i-step-ahead errors, i = 1..N, Bonferroni over the horizon); ``deployed``
    holds, per confidence and guarantee, the calibration at the deployed margin
    (``calibrate_deployed``), which ``margin_for`` uses; the guarantee is the one of
    ``one_step`` (``one_step.set_params(guarantee="pac")`` selects the calibration-conditional
    margins, ``default_model(guarantee=...)`` does it); ``obtained`` says how it was obtained (JSON; ``method`` is
    ``closed_loop`` with the ``task`` it was run for, or ``recorded_data`` with the file's name
    and hash); ``conditions`` what it was made under (``calibration_conditions``), which
    ``condition_differences`` compares with a deployment's.
    """

    one_step: ConformalCalibrator
    horizon: Optional[HorizonCalibrator] = None
    runs: dict = field(default_factory=dict)
    deployed: dict = field(default_factory=dict)
    obtained: dict = field(default_factory=dict)
    conditions: dict = field(default_factory=dict)
    #: per state with declared limits (``System.state_limits``), the calibrator of its own
    #: one-step error |x_i - x_hat_i| (``state_error_calibrators``), by state name
    state_errors: Dict[str, ConformalCalibrator] = field(default_factory=dict)

    def state_margins(self, confidence: float) -> Dict[str, float]:
        """The one-step error of each limited state at ``confidence`` (its split-conformal
        quantile, no eps: the states' own units), by state name: what ``MPCSettings.state_margins``
        tightens the declared limits by; empty for a calibration without state errors."""
        return {name: float(cal.margin(confidence)) for name, cal in self.state_errors.items()}

    def at(self, confidence: float) -> Optional[DeployedCalibration]:
        """The calibration at the deployed margin for ``confidence`` and the guarantee of
        ``one_step``, if it was computed."""
        return self.deployed.get(_deployed_key(confidence, self.one_step))

    def margins(self, confidence: float, lipschitz: float = 1.0) -> np.ndarray:
        """Per-horizon-step margins Delta_i = L q_i + eps with joint coverage >= confidence."""
        if self.horizon is None:
            raise ValueError("this calibration has no horizon-wise part")
        return self.horizon.margins(confidence, lipschitz=lipschitz)

    def to_dict(self) -> dict:
        """The one-step calibrator's dict (so ``ConformalCalibrator.from_dict`` reads it too) with
        the horizon-wise calibrator under ``"horizon"``, the collection settings under ``"runs"``,
        the deployed calibrations under ``"deployed"`` and the provenance under ``"obtained"``."""
        return {**self.one_step.to_dict(),
                "horizon": None if self.horizon is None else self.horizon.to_dict(),
                "runs": dict(self.runs),
                "deployed": [d.to_dict() for d in self.deployed.values()],
                "obtained": self.obtained, "conditions": self.conditions,
                "state_errors": {name: c.to_dict() for name, c in self.state_errors.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        """Read ``to_dict`` output (a model or cache file's ``"calibration"``) against its schema:
        known keys only, every calibrator's scores finite and >= 0 (distances), every margin and
        confidence in range; anything else is a ``ValueError`` naming the field
        (``calibration.deployed[0].delta: ...``)."""
        where = "calibration"
        _keys(where, d, _CALIBRATION_KEYS, required=("class", "scores"))
        h = d.get("horizon")
        raw = d.get("deployed", [])
        if not isinstance(raw, list) or len(raw) > MAX_DEPLOYED:
            raise ValueError(f"{where}.deployed: must be a list of at most {MAX_DEPLOYED} entries")
        deployed = [DeployedCalibration.from_dict(e, f"{where}.deployed[{i}]") for i, e in enumerate(raw)]
        for key in ("runs", "obtained"):
            if not isinstance(d.get(key, {}), dict):
                raise ValueError(f"{where}.{key}: must be an object, got {show(d[key])}")
        one_step = _calibrator(ConformalCalibrator, {k: d[k] for k in ("class", "params", "scores", "groups")
                                                     if k in d}, where)
        states = d.get("state_errors", {})
        if not isinstance(states, dict) or not all(isinstance(k, str) for k in states):
            raise ValueError(f"{where}.state_errors: must be an object of state name: calibrator")
        return cls(one_step, None if h is None else _calibrator(HorizonCalibrator, h, f"{where}.horizon"),
                   runs=dict(d.get("runs", {})),
                   deployed={_deployed_key(e.confidence, e.calibrator): e for e in deployed},
                   obtained=d.get("obtained", {}),
                   conditions=check_conditions(d.get("conditions", {}), f"{where}.conditions"),
                   state_errors={k: _calibrator(ConformalCalibrator, v, f"{where}.state_errors.{k}")
                                 for k, v in states.items()})


_CALIBRATION_KEYS = ("class", "params", "scores", "groups", "horizon", "runs", "deployed", "obtained",
                     "conditions", "state_errors")
_DEPLOYED_KEYS = ("confidence", "delta", "calibrator", "iterations", "converged", "fallback_steps")
_DEPLOYED_REQUIRED = _DEPLOYED_KEYS[:-1]  # fallback_steps: absent in records made before it
MAX_DEPLOYED = 1000      # deployed calibrations (confidence, guarantee) in one record
MAX_ITERATIONS = 1000    # calibration passes of one deployed calibration


def _fallback_counts(where: str, counts: object) -> List[int]:
    """A deployed calibration's fallback steps per pass: at most ``MAX_ITERATIONS`` counts >= 0."""
    if not isinstance(counts, list) or len(counts) > MAX_ITERATIONS:
        raise ValueError(f"{where}.fallback_steps: must be a list of at most {MAX_ITERATIONS} counts")
    return [check_number(f"{where}.fallback_steps[{i}]", n, at_least=0, integer=True)
            for i, n in enumerate(counts)]


def _keys(where: str, d: object, known: Sequence[str], required: Optional[Sequence[str]] = None) -> dict:
    if not isinstance(d, dict):
        raise ValueError(f"{where}: must be an object, got {show(d)}")
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r}")
    missing = [k for k in (known if required is None else required) if k not in d]
    if missing:
        raise ValueError(f"{where}: missing key {missing[0]!r}")
    return d


def _calibrator(cls, d: object, where: str):
    """A stored calibrator (``from_dict``) whose scores are distances (finite, >= 0); its own
    errors, whatever their type on a hostile record, as one ``ValueError`` naming ``where``."""
    try:
        calibrator = cls.from_dict(d)
    except (ValueError, TypeError, KeyError, OverflowError, AttributeError) as exc:
        raise ValueError(f"{where}: {one_line(str(exc)) or type(exc).__name__}") from None
    if np.any(np.asarray(calibrator.scores_, dtype=float) < 0):
        raise ValueError(f"{where}.scores: must be >= 0 (distances)")
    return calibrator


# -- what a calibration was made under ------------------------------------------------------------
_CONDITION_KEYS = ("system", "noise", "source", "data", "controller", "confidences")
MAX_CONFIDENCES = 1000   # confidence levels one calibration record lists
#: noise levels closer than this (relative) are the same condition (rounding of a stored file)
NOISE_RTOL = 1e-6


def calibration_conditions(system: System, noise: Optional[Disturbance], source: str,
                           controller: Optional[str] = None, data: Optional[dict] = None,
                           confidences: Sequence[float] = ()) -> dict:
    """What a calibration was made under (JSON): the robot (``name`` and ``params``, dt among
    them), the noise (the disturbance's standard deviations, or None when unknown: recorded
    data), the ``source`` (``closed_loop`` or ``recorded_data``, with ``data``: the file's name
    and SHA-256), the deployment controller (None: unknown) and the confidence levels it was
    deployed at (``calibrate_deployed`` adds them)."""
    return {"system": {"name": system.name, "params": system.params()},
            "noise": None if noise is None else noise.to_dict(), "source": source,
            "data": None if data is None else {k: data[k] for k in ("file", "sha256") if k in data},
            "controller": controller, "confidences": [float(c) for c in confidences]}


def scenario_conditions(scenario: Scenario, controller: str = "rg") -> dict:
    """The conditions of a closed-loop calibration or deployment on ``scenario``."""
    return calibration_conditions(scenario.system, disturbance(scenario), "closed_loop", controller)


def check_conditions(d: object, where: str = "conditions") -> dict:
    """A stored ``calibration_conditions`` record (``{}``: a record made before them), every
    field checked: known keys, a system name and parameters of plain finite numbers, noise
    vectors of finite numbers >= 0, the source, confidences in [0, 1); a ``ValueError`` naming
    the field otherwise."""
    if d == {}:
        return {}
    _keys(where, d, _CONDITION_KEYS)
    assert isinstance(d, dict)
    system = _keys(f"{where}.system", d["system"], ("name", "params"))
    if not isinstance(system["name"], str) or not isinstance(system["params"], dict):
        raise ValueError(f"{where}.system: needs a name (text) and params (an object)")
    check_numbers(system["params"], f"{where}.system.params", finite=True)
    noise = d["noise"]
    if noise is not None:
        _keys(f"{where}.noise", noise, ("process_std", "input_std"))
        for key in ("process_std", "input_std"):
            values = noise[key]
            if not isinstance(values, list) or len(values) > 1000:
                raise ValueError(f"{where}.noise.{key}: must be a list of at most 1000 numbers")
            for i, v in enumerate(values):
                check_number(f"{where}.noise.{key}[{i}]", v, at_least=0)
    if d["source"] not in ("closed_loop", "recorded_data"):
        raise ValueError(f"{where}.source: must be closed_loop or recorded_data, got {show(d['source'])}")
    if d["data"] is not None:
        data = _keys(f"{where}.data", d["data"], ("file", "sha256"), required=())
        if not all(isinstance(v, str) and len(v) <= 4096 for v in data.values()):
            raise ValueError(f"{where}.data: the file's name and hash must be text")
    if d["controller"] is not None and not isinstance(d["controller"], str):
        raise ValueError(f"{where}.controller: must be a name or null, got {show(d['controller'])}")
    confidences = d["confidences"]
    if not isinstance(confidences, list) or len(confidences) > MAX_CONFIDENCES:
        raise ValueError(f"{where}.confidences: must be a list of at most {MAX_CONFIDENCES} numbers")
    for i, c in enumerate(confidences):
        check_number(f"{where}.confidences[{i}]", c, at_least=0, less_than=1)
    return dict(d)


def condition_differences(recorded: dict, now: dict) -> List[str]:
    """How the conditions of a deployment (``now``) differ from those a calibration recorded:
    one phrase per difference (the robot, its parameters, the noise, the controller); empty when
    they agree or nothing was recorded. Noise levels agree within ``NOISE_RTOL`` (relative);
    unknown noise (recorded data) is no difference (the run's health monitor, ``ShiftGuard``,
    checks the errors themselves)."""
    if not recorded:
        return []
    out = []
    was, is_ = recorded["system"], now["system"]
    if was["name"] != is_["name"]:
        out.append(f"robot {was['name']} -> {is_['name']}")
    else:
        changed = sorted(k for k in set(was["params"]) | set(is_["params"])
                         if was["params"].get(k) != is_["params"].get(k))
        out.extend(f"{k} {show(was['params'].get(k))} -> {show(is_['params'].get(k))}" for k in changed)
    if recorded["noise"] is not None and now["noise"] is not None:
        for key in ("process_std", "input_std"):
            a, b = np.asarray(recorded["noise"][key], float), np.asarray(now["noise"][key], float)
            if a.shape != b.shape or not np.allclose(a, b, rtol=NOISE_RTOL, atol=0):
                ratio = (f" ({float(b.max() / a.max()):.3g}x)" if a.shape == b.shape and a.max() > 0
                         else "")
                out.append(f"noise {key} {_vector_text(a)} -> {_vector_text(b)}{ratio}")
    if recorded["controller"] is not None and now["controller"] not in (None, recorded["controller"]):
        out.append(f"controller {recorded['controller']} -> {now['controller']}")
    return out


def _vector_text(values: np.ndarray) -> str:
    """``[0.01, 0.01]``: a vector in a message."""
    return "[" + ", ".join(format_number(float(v)) for v in values) + "]"


def horizon_errors(model, states: np.ndarray, inputs: np.ndarray, horizon: int,
                   position_indices=(0, 1)) -> np.ndarray:
    """i-step-ahead position errors, i = 1..N, of the model rolled out (in the lifted space) from
    every recorded state with the inputs that were actually commanded: (n, N)."""
    T = len(inputs)
    if T < horizon:
        return np.zeros((0, horizon))
    starts = np.arange(T - horizon + 1)
    U = np.stack([inputs[s:s + horizon] for s in starts])
    roll = model.rollout_batch(states[starts], U)[:, 1:]
    true = np.stack([states[s + 1:s + horizon + 1] for s in starts])
    pos = list(position_indices)
    return np.linalg.norm(roll[..., pos] - true[..., pos], axis=-1)


def calibration_episode(model, scenario: Scenario, controller: str, delta: float, seed: int,
                        max_steps: int, horizon: Optional[int], plant: Optional[Plant] = None,
                        settings: Optional[MPCSettings] = None) -> tuple:
    """One calibration run: (true next states, one-step predictions, i-step-ahead errors or None,
    the run's record: its steps, fallback steps, collision steps and termination).

    A function of (model, scenario, margin, seed) only, so episodes run in any order or process.
    ``settings``: the MPC's (default ``MPCSettings()``; ``calibrate`` only pads its slots)."""
    res = run_scenario(scenario, model, controller, delta=delta, seed=seed, max_steps=max_steps,
                       plant=plant, settings=settings)
    pos = list(scenario.system.position_indices)
    with np.errstate(all="ignore"):  # a diverging rollout is found by ``screen_episodes``
        multi = None if not horizon else horizon_errors(model, res.trajectory, res.inputs, horizon, pos)
    record = {"steps": int(res.steps), "fallback_steps": int(res.solver_failures),
              "collision_steps": int(res.collision_steps), "termination": res.termination}
    return res.trajectory[1:], res.predictions, multi, record


def _factory_episode(model, scenario: Scenario, controller: str, delta: float, seed: int,
                     max_steps: int, horizon: Optional[int],
                     plant_factory: Optional[Callable[[Scenario], Plant]],
                     settings: Optional[MPCSettings] = None) -> tuple:
    """``calibration_episode`` on the plant ``plant_factory(scenario)`` (the simulated system by
    default), built where the episode runs."""
    plant = None if plant_factory is None else plant_factory(scenario)
    return calibration_episode(model, scenario, controller, delta, seed, max_steps, horizon, plant,
                               settings)


def common_slots(scenarios: Sequence[Scenario], most: int = MPCSettings.obstacle_slots) -> Slots:
    """The MPC slots (per obstacle kind: the count and the slot size, a polygon's edges) that fit
    every one of ``scenarios`` (at most ``most`` per kind): as ``MPCSettings.min_slots`` they give
    all of them one shared symbolic problem, built once per process instead of once per obstacle
    count (seconds each)."""
    return merge_slots(*(ObstacleSet(s.obstacles).slots(most) for s in scenarios))


def episode_groups(per_episode: Sequence[np.ndarray]) -> np.ndarray:
    """The episode index of every row of ``np.vstack(per_episode)`` (the calibrators' groups)."""
    return np.repeat(np.arange(len(per_episode)), [len(e) for e in per_episode])


def _fit_calibration(model, system: System, episodes: Trajectories, predictions: List[np.ndarray], pos,
                     horizon: int, obtained: dict) -> Calibration:
    """Conformal scores of recorded episodes: the one-step position errors of ``predictions``
    (one array per episode) and the i-step-ahead errors of the model rolled out along them."""
    multi = [horizon_errors(model, x, u, horizon, pos) for x, u in zip(episodes.states, episodes.inputs)]
    x_true = [x[1:] for x in episodes.states]
    one, hor = calibrators(x_true, predictions, multi, pos, horizon)
    return Calibration(one, hor, obtained=obtained,
                       state_errors=state_error_calibrators(system, x_true, predictions))


def calibrators(x_true: Sequence[np.ndarray], predictions: Sequence[np.ndarray],
                 multi: Optional[Sequence[np.ndarray]], pos, horizon: Optional[int]):
    """The one-step and the horizon-wise calibrator (None without horizon errors) fitted on
    per-episode arrays: true next states, one-step predictions, i-step-ahead errors; the episode
    is each score's group (the calibrators' effective sample size)."""
    one = ConformalCalibrator(norm_indices=pos).fit(np.vstack(x_true), np.vstack(predictions),
                                                    groups=episode_groups(predictions))
    hor = None
    if horizon and multi is not None and sum(map(len, multi)):
        hor = HorizonCalibrator(horizon, method="union", norm_indices=pos).fit_scores(
            np.vstack(multi), groups=episode_groups(multi))
    return one, hor


def state_error_calibrators(system: System, x_true: Sequence[np.ndarray],
                            predictions: Sequence[np.ndarray]) -> Dict[str, ConformalCalibrator]:
    """One calibrator per state with declared limits (``System.state_bounds``) on its own
    one-step error |x_i - x_hat_i| (no eps: the score is in the state's units), fitted on the
    same per-episode pairs as the position's: the calibrated error that the MPC tightens that
    state's limits by (``Calibration.state_margins``)."""
    lower, upper = system.state_bounds()
    limited = np.flatnonzero(np.isfinite(lower) | np.isfinite(upper))
    if not len(limited) or not sum(map(len, predictions)):
        return {}
    truth, pred, groups = np.vstack(x_true), np.vstack(predictions), episode_groups(predictions)
    return {system.state_names[i]: ConformalCalibrator(norm_indices=[int(i)], eps=0.0).fit(
        truth, pred, groups=groups) for i in limited}


def calibration_task(like: Scenario, n_scenarios: int = 30, seed: int = 1000, controller: str = "rg",
                     delta: float = 0.05, max_steps: int = 300, horizon: Optional[int] = 10) -> dict:
    """Everything a closed-loop calibration's numbers depend on (JSON): the task's system
    (``System.describe``: parameters, layout, dynamics' fingerprint), disturbance, radius (and a
    long robot's footprint) and workspace, the calibration's settings, the deployment controller's settings, the code."""
    body = {} if like.footprint is None else {"footprint": like.footprint.to_dict()}   # a disc's key as before
    return {"system": like.system.describe(), "disturbance": disturbance(like).to_dict(),
            "radius": like.agent_radius, **body,
            "workspace": like.workspace.to_dict() if like.workspace is not None else None,
            "n_scenarios": n_scenarios, "seed": seed, "controller": controller, "delta": delta,
            "max_steps": max_steps, "horizon": horizon,
            "settings": repr(task_settings(like.system, like.mpc)) + repr(ReferenceGenerator()),
            "version": __version__, "code": code_fingerprint()}


def check_task(like: Scenario, settings: Optional[MPCSettings] = None, controller: str = "rg") -> None:
    """The MPC settings of ``like``'s task (``task_settings``: the system's ``mpc_defaults`` and
    the scenario's ``mpc`` over ``settings``) checked before any training or calibration: with
    the terminal condition (``MPCSettings.terminal``) a horizon of at least 2 and the system's
    stop input within its bounds and reachable within the rate limits over the horizon
    (``kcpmpc.control.terminal_input``), else ``ValueError`` in one line. A controller that
    needs no model (``controller_needs_model``) builds no MPC and is not checked."""
    if controller_needs_model(controller):
        terminal_input(like.system, task_settings(like.system, like.mpc, settings))


def calibrate(model, like: Scenario, n_scenarios: int = 30, seed: int = 1000, controller: str = "rg",
              delta: float = 0.05, max_steps: int = CALIBRATION_STEPS, horizon: Optional[int] = 10,
              progress: bool = True,
              plant_factory: Optional[Callable[[Scenario], Plant]] = None,
              jobs: Optional[int] = None, confidence: Optional[float] = None,
              tolerance: Optional[float] = None, compile: Optional[bool] = None) -> Calibration:
    """Algorithm 1, lines 3 to 5: run the learned model under the deployment controller on random
    training scenarios (never the evaluation ones) with the task's system, dt, disturbance, radius
    and workspace; collect (x_true, x_pred) one-step pairs and the i-step-ahead errors (none with
    ``horizon`` None); fit the calibrators on the position error. ``delta`` is the margin the
    runs use (a nominal one; ``calibrate_deployed`` recalibrates at the deployed margin).
    ``plant_factory(scenario)`` gives the plant of each training scenario (default
    ``SystemPlant.from_scenario``). The result records ``calibration_task`` as ``obtained`` and
    the runs' settings as ``runs``, the MPC slots every task was padded to (``common_slots``) among
    them, with the runs' outcome: ``fallback_steps`` (the controller's fallback steps in all
    episodes), ``episodes`` (each run's steps, fallback steps, collision steps, termination) and
    ``diverged`` (``kcpmpc.pipeline.screening``: an episode whose state or predictions stop being
    finite keeps its scores before that step; too many such episodes refuse the calibration).

    The episodes run through ``parallel_map`` over ``jobs`` workers (or the cluster of an
    enclosing ``joblib.parallel_config``); episode i has seed ``seed + i``, so the result does not
    depend on ``jobs``. By default (``jobs=None``) every core for the simulated plant, and one
    episode after another in this process with a ``plant_factory`` (a real robot or a stateful
    simulator is one plant, built where the caller is).

    **Early stopping** (``confidence`` and ``tolerance`` [m] given): the episodes run in batches
    of ``EARLY_STOP_BATCH``; after each batch the conformal quantile Q_b at ``confidence`` of
    all scores so far is computed, and the calibration stops at the first batch b, from
    ``EARLY_STOP_MIN_EPISODES`` episodes on, with |Q_b - Q_(b-1)| <= ``tolerance``: the last
    batch of episodes moved the quantile by no more than the tolerance. This is a stability
    rule, not a confidence statement: a distribution-free 95% interval of the population
    quantile (``kcpmpc.safety.conformal.quantile_interval``, binomial order statistics on the
    effective sample size n / tau) is recorded beside it, and at confidence 0.98 it stays
    unbounded until about 183 effective scores. ``runs["n_scenarios"]`` is the episodes run (the
    deployed calibration's passes run the same ones) and ``runs["early_stop"]`` records the
    rule's state (the quantiles per batch, the interval). The number of episodes depends on the
    scores, as the deployed margin's fixed point does: a choice of the calibration from its own
    data.

    ``compile``: the runs' ``MPCSettings.compile`` (None: the default, compiled where a C compiler
    is found); False keeps a calibration whose plant costs far more per step than the MPC (a
    physics engine) from compiling a problem it runs only a few thousand steps."""
    check_task(like, controller=controller)
    if jobs is None:
        jobs = 1 if plant_factory is not None else -1
    pos = list(like.system.position_indices)
    log.info("calibrating in closed loop on %d random training scenarios", n_scenarios)
    scenarios = training_scenarios(like, n_scenarios, seed)
    settings = MPCSettings(min_slots=common_slots(scenarios), compile=compile)
    tasks = [(model, s, controller, delta, seed + i, max_steps, horizon, plant_factory, settings)
             for i, s in enumerate(scenarios)]
    early = confidence is not None and tolerance is not None and 0 < confidence < 1 and tolerance > 0
    batches = ([tasks[i:i + EARLY_STOP_BATCH] for i in range(0, len(tasks), EARLY_STOP_BATCH)]
               if early else [tasks])
    episodes: list = []
    stop: dict = {}
    quantiles: List[float] = []
    for batch in batches:
        episodes += parallel_map(_factory_episode, batch, jobs, desc="calibration runs", progress=progress)
        x_true, preds, multi, diverged = screen_episodes(
            [e[0] for e in episodes], [e[1] for e in episodes], [e[2] for e in episodes] if horizon else None)
        one, hor = calibrators(x_true, preds, multi, pos, horizon)
        if early:
            assert confidence is not None and tolerance is not None
            quantiles.append(float(one.quantile(confidence)))
            lo, hi = quantile_interval(one.scores_, confidence, tau=one.autocorrelation_time_)
            stop = {"confidence": float(confidence), "tolerance": float(tolerance), "interval": [lo, hi],
                    "quantiles": list(quantiles), "episodes": len(episodes), "requested": int(n_scenarios)}
            if (len(episodes) >= EARLY_STOP_MIN_EPISODES and len(quantiles) > 1
                    and abs(quantiles[-1] - quantiles[-2]) <= tolerance):   # inf - inf is nan: not stable
                log.info("calibration stable after %d of %d episodes: the quantile at %g moved from %.4g "
                         "to %.4g m", len(episodes), n_scenarios, confidence, quantiles[-2], quantiles[-1])
                break
    records = [e[3] for e in episodes]
    fallbacks = sum(r["fallback_steps"] for r in records)
    log.info("calibration runs: %d fallback steps in %d steps of %d episodes, %d diverged", fallbacks,
             sum(r["steps"] for r in records), len(records), len(diverged))
    runs = {"n_scenarios": len(episodes), "seed": int(seed), "controller": controller,
            "delta": float(delta), "max_steps": int(max_steps), "slots": {k: list(v) for k, v in settings.min_slots.items()},
            "fallback_steps": int(fallbacks), "episodes": records,
            "diverged": [d.to_dict() for d in diverged]}
    if stop:
        finite = lambda values: [v if np.isfinite(v) else None for v in values]
        runs["early_stop"] = {**stop, "interval": finite(stop["interval"]), "quantiles": finite(stop["quantiles"])}
    task = calibration_task(like, n_scenarios, seed, controller, delta, max_steps, horizon)
    return Calibration(one, hor, runs=runs, obtained={"method": "closed_loop", "task": task},
                       conditions=scenario_conditions(like, controller),
                       state_errors=state_error_calibrators(like.system, x_true, preds))


EARLY_STOP_BATCH = 6          # calibration episodes between two checks of the stopping rule
EARLY_STOP_MIN_EPISODES = 12  # episodes before the calibration may stop
#: metres: the default move of the quantile over a batch at which a calibration stops early
CALIBRATION_TOLERANCE = 0.005

#: metres: a calibration pass whose margin exceeds the margin its runs used by no more than this
#: has converged (a micrometre moves the closed loop by rounding, not by a rank of the quantile)
MARGIN_TOLERANCE = 1e-6


def calibrate_deployed(model, like: Scenario, calibration: Calibration, confidence: float,
                       max_iter: int = 5, progress: bool = True,
                       plant_factory: Optional[Callable[[Scenario], Plant]] = None,
                       jobs: Optional[int] = None, compile: Optional[bool] = None) -> DeployedCalibration:
    """Calibrate at the margin that will be deployed: a monotone fixed point (stored in
    ``calibration.deployed`` and returned).

    Proposition 1 needs the calibration scores and the deployment score to be exchangeable, i.e.
    drawn from one closed loop; a calibration collected at a nominal margin is not (a larger
    margin keeps the robot farther from obstacles, where it turns and brakes less). So: D_1 =
    the nominal calibration's margin at ``confidence``; pass i runs the *same* training tasks and
    noise seeds as the nominal calibration (common random numbers: D -> margin(D) is a
    deterministic map) at D_i and gives m_i = L Q_i + eps; stop at the first i with m_i <= D_i
    (up to ``MARGIN_TOLERANCE``: the passes' rounding), else D_{i+1} = m_i. The deployed margin is
    max(D_i, m_i): at least its own calibration's margin, and deployment runs the same controller
    (the calibration runs only pad its obstacle slots, ``common_slots``, which changes no step) at
    the same margin on tasks of the same distribution as the calibration runs, so their scores
    are exchangeable (up to the choice of D_i from the calibration data itself, which moves it by
    less than one rank of the quantile).
    A fixed point, and not "calibrate once at a guess", because the margin moves the closed loop
    that makes the scores. Without convergence in ``max_iter`` passes the largest margin seen is
    deployed (``converged`` False, logged). A confidence whose margin is infinite (too few scores)
    raises ``ValueError`` as ``margin_for`` does. Every pass's calibrator takes the parameters of
    ``calibration.one_step``, its guarantee with them (a "pac" one gives the fixed point of the
    calibration-conditional margin, stored beside the marginal one). ``jobs``: the passes'
    workers and ``compile`` their MPCs' compilation (``calibrate``).
    """
    runs = calibration.runs
    if not 0.0 <= confidence < 1.0:
        raise ValueError(f"confidence must be in [0, 1), got {confidence}")
    if confidence == 0 or not runs:  # no tightening, or a calibration of unknown runs: as it is
        entry = DeployedCalibration(confidence, margin_for(calibration.one_step, confidence),
                                    calibration.one_step, [], bool(confidence == 0))
        calibration.deployed[_deployed_key(confidence, calibration.one_step)] = entry
        return entry
    d = float(calibration.one_step.margin(confidence))
    if not np.isfinite(d):  # checked before any run
        raise ValueError(_too_few_scores(calibration.one_step, confidence))
    iterations, converged, cal, fallbacks = [], False, calibration.one_step, []
    for _ in range(max_iter):
        if not np.isfinite(d):
            raise ValueError(_too_few_scores(cal, confidence))
        stop = runs.get("early_stop") or {}
        passed = calibrate(model, like, runs["n_scenarios"], runs["seed"], runs["controller"], d,
                           runs["max_steps"], horizon=None, progress=progress,
                           plant_factory=plant_factory, confidence=confidence if stop else None,
                           tolerance=stop.get("tolerance"), jobs=jobs, compile=compile)
        fresh = passed.one_step
        fallbacks.append(int(passed.runs["fallback_steps"]))
        cal = clone(calibration.one_step).fit_scores(fresh.scores_, fresh.groups_)
        m = float(cal.margin(confidence))
        iterations.append((d, m))
        if m <= d + MARGIN_TOLERANCE:
            converged, d = True, max(d, m)
            break
        d = m
    if not converged:
        d = max([d] + [m for _, m in iterations])
        log.warning("calibration at the deployed margin did not converge in %d passes at "
                    "confidence %g; deploying the largest margin seen, %.4g", max_iter, confidence, d)
    entry = DeployedCalibration(float(confidence), d, cal, iterations, converged, fallbacks)
    calibration.deployed[_deployed_key(confidence, calibration.one_step)] = entry
    if calibration.conditions and float(confidence) not in calibration.conditions["confidences"]:
        calibration.conditions["confidences"].append(float(confidence))
    return entry


def calibrate_from_data(model, data: Trajectories, system: System, horizon: int = 10,
                        obtained: Optional[dict] = None) -> Calibration:
    """Conformal calibration from recorded closed-loop logs (the robot under the deployment
    controller): the scores are the model's one-step position errors along the recorded
    episodes and its i-step-ahead errors rolled out with the recorded inputs. ``obtained``
    describes the data (default ``{"method": "recorded_data"}``)."""
    if data.n_samples == 0:
        raise ValueError("no transitions to calibrate on")
    predictions = [model.predict(x[:-1], u) for x, u in zip(data.states, data.inputs)]
    calibration = _fit_calibration(model, system, data, predictions, list(system.position_indices), horizon,
                                   {"method": "recorded_data", **(obtained or {})})
    calibration.conditions = calibration_conditions(system, None, "recorded_data", data=obtained)
    return calibration


def margin_for(calibrator, confidence: float, lipschitz: float = 1.0, horizon_wise: bool = False):
    """Delta = L * Q + eps (Theorem 1); 0 at confidence 0 (no tightening). A ``Calibration``
    with a calibration at the deployed margin for ``confidence`` (``calibrate_deployed``) gives
    that deployed margin. With ``horizon_wise`` one margin per horizon step from the horizon-wise
    calibration (an array).

    A confidence the calibration cannot support (Q = +inf: fewer scores than its
    ``min_samples``, ceil(c / (1 - c)) for the marginal guarantee, about
    tau log(pac_delta) / log(c) for "pac"; a robot that would never move) raises ``ValueError``
    saying how many scores it needs."""
    if not 0.0 <= confidence < 1.0:
        raise ValueError(f"confidence must be in [0, 1), got {confidence}")
    if horizon_wise:
        if getattr(calibrator, "horizon", None) is None:
            raise ValueError("this calibration has no horizon-wise part")
        part = calibrator.horizon
        delta = calibrator.margins(confidence, lipschitz=lipschitz)
    else:
        entry = calibrator.at(confidence) if isinstance(calibrator, Calibration) else None
        part = calibrator.one_step if isinstance(calibrator, Calibration) else calibrator
        if entry is not None and lipschitz == 1.0:
            delta = float(entry.delta)
        else:
            delta = float(part.margin(confidence, lipschitz=lipschitz))
    if not np.all(np.isfinite(delta)):
        raise ValueError(_too_few_scores(part, confidence, horizon_wise))
    return delta


def _too_few_scores(part, confidence: float, horizon_wise: bool = False) -> str:
    return (f"confidence {format_number(confidence)} needs at least {part.min_samples(confidence)} "
            f"{'horizon-wise ' if horizon_wise else ''}calibration scores, the calibration has "
            f"{part.n_samples_}: lower the confidence or calibrate on more data")


# -- the default model, trained, calibrated and cached ---------------------------------------------
def default_training(like: Scenario, lift: str = "bilinear", dim: int = 11, seed: int = 0,
                     n_episodes: int = 100, steps: int = 50, progress: bool = True,
                     options: dict | None = None):
    """The default model of ``default_model`` before its calibration: (model, record) fitted on
    ``n_episodes`` random-excitation episodes of the task's system with its disturbance (seconds;
    ``kcpmpc run --confidence 0`` deploys it with no margin and so needs no calibration)."""
    system = like.system
    noise = disturbance(like)
    data = collect_random(system, n_episodes, steps, seed=seed,
                          process_std=noise.process_std.tolist(), input_std=noise.input_std.tolist())
    fit_options = {name: ({"progress": progress} if name.startswith("mlp") else {})
                   | (options or {}).get(name, {}) for name in LIFT_NAMES}
    model, report = fit_model(lift, system, data, dim, seed=seed, options=fit_options)
    return model, {"system": system.describe(), "n_train": data.n_samples, "selection": report}


def default_model(like: Scenario, lift: str = "bilinear", dim: int = 11, seed: int = 0,
                  n_episodes: int = 100, steps: int = 50, n_calibration: int = 30,
                  cache: bool = True, progress: bool = True, options: dict | None = None,
                  confidence: Optional[float] = None, jobs: Optional[int] = -1,
                  guarantee: str = "marginal", pac_delta: float = PAC_DELTA,
                  tolerance: Optional[float] = CALIBRATION_TOLERANCE):
    """Train and calibrate the default model for a scenario's system, dt and disturbance.

    Cached on disk under a key of everything the numbers depend on: the calibration's task
    (``calibration_task``: the system with its parameters, layout and dynamics' fingerprint, the
    disturbance, radius, workspace, the controller's settings, the package version and the
    source of every kcpmpc module that training and calibration use, ``scenario.py`` included),
    the code of the system's dynamics (its class and, for a user's system, its file), the lift
    and its options, dimension, seed and the data and calibration sizes. A system whose source
    is not visible is never cached. The cache is ``$KCPMPC_CACHE`` or ``~/.cache/kcpmpc``; one
    that cannot be written is warned about once and bypassed, and an entry that cannot be read is
    warned about and rebuilt (``cached_model``). Returns (model, calibration). ``lift`` is any
    name of ``LIFT_NAMES`` (``auto`` chooses by validation, see ``fit_model``); ``options`` maps a
    lift name to its ``make_model`` options (the MLP's training settings, for instance).
    With ``confidence`` the calibration at the deployed margin for it is computed when missing
    (``calibrate_deployed``) and stored in the cached file, so ``margin_for(calibrator,
    confidence)`` gives the deployed margin. ``guarantee`` and ``pac_delta`` are set on the
    one-step calibrator (``ConformalCalibrator``: "marginal" or the calibration-conditional
    "pac"), so the margins are those of that guarantee. ``jobs``: workers of the calibration runs
    (``calibrate``; not part of the key, the result does not depend on it). With ``confidence``
    and ``tolerance`` [m] the calibration stops early once the quantile at that confidence is
    determined to the tolerance (``calibrate``; both in the key); ``tolerance`` None runs all
    ``n_calibration`` episodes.
    """
    system_code = system_fingerprint(like.system)
    if cache and system_code is None:
        log.warning("system %r: the source of its dynamics is not visible; the model is not cached",
                    like.system.name)
        cache = False
    key = model_key(calibration_task(like, n_calibration, seed + 1000), lift, dim, seed,
                    n_episodes, steps, system_code=system_code, options=options or {},
                    early_stop=None if confidence is None or tolerance is None else [confidence, tolerance])

    def build():
        model, extra = default_training(like, lift, dim, seed, n_episodes, steps, progress, options)
        calibrator = calibrate(model, like, n_scenarios=n_calibration, seed=seed + 1000, progress=progress,
                               jobs=jobs, confidence=confidence, tolerance=tolerance)
        return model, calibrator, extra

    def deploy(model, calibration) -> bool:
        for part in (calibration.one_step, calibration.horizon):
            if part is not None:
                part.set_params(guarantee=guarantee, pac_delta=pac_delta)
        if confidence is None or calibration.at(confidence) is not None:
            return False
        calibrate_deployed(model, like, calibration, confidence, progress=progress, jobs=jobs)
        return True

    return cached_model(f"{like.system.name}-{lift}", key, build, Calibration.from_dict, cache,
                        update=deploy)
