"""The model of a ``kcpmpc run`` and the margin it deploys: ``--model`` or the cached default model,
its calibration (stored, recalibrated in closed loop when the conditions differ, at the deployed
margin), the guarantee (marginal or PAC), the adaptive margin (``--aci``) and the calibration's
health at run time (``--on-shift``).
"""
from __future__ import annotations

import json
from typing import List, Optional

import numpy as np

from .cli_common import UsageError, log, model_file

__all__: List[str] = []


def calibration_tolerance(args) -> Optional[float]:
    """--calibration-tolerance (``run`` only; 0: no early stop), checked."""
    from ..pipeline import CALIBRATION_TOLERANCE

    if not hasattr(args, "calibration_tolerance"):   # sweep: every calibration run
        return None
    tolerance = CALIBRATION_TOLERANCE if args.calibration_tolerance is None else args.calibration_tolerance
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise UsageError(f"--calibration-tolerance: must be a number of metres >= 0, got {tolerance}")
    return tolerance or None


def shift_guard(scenario, args, calibration, delta, online):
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


def health_record(online) -> dict:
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


def guarantee_params(args) -> dict:
    """--guarantee and --pac-delta as the calibrators' parameters (defaults without them)."""
    from ..safety.conformal import PAC_DELTA

    guarantee = getattr(args, "guarantee", "marginal")
    pac_delta = getattr(args, "pac_delta", None)
    if pac_delta is not None and guarantee != "pac":
        raise UsageError("--pac-delta applies to --guarantee pac only")
    return {"guarantee": guarantee, "pac_delta": PAC_DELTA if pac_delta is None else pac_delta}


def set_guarantee(calibration, guarantee: dict) -> None:
    """Give the calibration's calibrators the guarantee of ``guarantee`` (its margins follow)."""
    for part in (calibration.one_step, calibration.horizon):
        if part is not None:
            part.set_params(**guarantee)


def uncalibrated_model(scenario, args):
    """The model of a run at confidence 0 (no margin): --model's, or the default model trained
    without its calibration (``default_training``, seconds): no calibration runs."""
    from ..pipeline import default_training

    if args.model:
        return model_file(scenario, args)[0]
    log.info("confidence 0: no margin, so no calibration; training the default model ...")
    return default_training(scenario, lift=args.lift, seed=args.seed, progress=False)[0]


def model_for(scenario, args, confidence=None):
    """(model, calibration) from --model or the cached default model; with ``confidence`` also
    calibrated at the margin it deploys (``calibrate_deployed``, stored with the calibration).

    A model file must record the scenario's system (``model_file``); its stored
    calibration is reused when it was obtained from recorded data of that system or in closed
    loop for this very task (``calibration_task``), else the model is calibrated now and the
    calibration stored in the file for the next run."""
    from ..models import save_model
    from ..pipeline import (calibrate, calibrate_deployed, Calibration, calibration_task, condition_differences,
                            default_model, scenario_conditions)

    guarantee = guarantee_params(args)
    if not args.model:
        return default_model(scenario, lift=args.lift, seed=args.seed, cache=not args.no_cache,
                             n_calibration=args.calibration_runs, confidence=confidence,
                             jobs=getattr(args, "jobs", -1), tolerance=calibration_tolerance(args), **guarantee)
    model, extra = model_file(scenario, args)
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
                                         tolerance=calibration_tolerance(args)), True
    set_guarantee(calibration, guarantee)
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


def calibrated_model(scenario, args):
    """(model, deployed margin, online adaptive margin or None, state margins) of ``run`` on a
    scenario: the model and calibration of ``model_for`` (``--model`` or the cached default),
    the margin at ``--confidence``, ``--aci``'s adaptation, the calibrated one-step error of each
    state with declared limits at ``--confidence`` (``Calibration.state_margins``)."""
    from ..pipeline import margin_for

    model, calibrator = model_for(scenario, args, None if args.horizon_wise else args.confidence)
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
    state_margins = calibrator.state_margins(args.confidence)
    return model, delta, shift_guard(scenario, args, calibrator, delta, online), state_margins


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
