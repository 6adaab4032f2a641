"""Other agents' predicted motion and its conformal regions (``kcpmpc.prediction``) on the command
line: ``run``'s ``--predictor`` options and the ``calibrate-obstacles`` command (a predictor and its
scores fitted on tracks recorded in an IR-SIM world or read from a CSV).
"""
from __future__ import annotations

import argparse
import warnings
from typing import List

import numpy as np

from ..core import names
from .cli_common import UsageError, check_outputs, confidence_arg, documents, positive_int

__all__: List[str] = []

OBSTACLE_WORLDS = 20        # jittered copies of a world recorded for the obstacles' regions
OBSTACLE_SEED = 5000        # their IR-SIM seeds start here (apart from a run's --seed)


def add_prediction_arguments(r, predictors: List[str]) -> None:
    """``run``'s obstacle-prediction options."""
    r.add_argument("--predictor", default=None, choices=predictors,
                   help="predict the other agents' positions over the horizon with this predictor "
                   "and tighten each obstacle's constraint by its conformal region (default: "
                   "constant measured velocity, no regions)")
    r.add_argument("--obstacle-confidence", type=confidence_arg, default=0.95, metavar="C",
                   help="confidence 1 - alpha of the agents' regions over the whole horizon "
                   "(default 0.95; 0: predictions without regions)")
    r.add_argument("--obstacle-aci", type=float, nargs="?", const=names.DEFAULT_ACI_GAMMA, default=None,
                   metavar="GAMMA",
                   help="adapt the regions online (lagged adaptive conformal inference, Dixit et "
                   f"al. 2023) with step size GAMMA (without a value {names.DEFAULT_ACI_GAMMA:g}, Gibbs & "
                   "Candes 2021's choice)")
    r.add_argument("--obstacle-model", default=None, metavar="FILE",
                   help="the predictor and its scores from `kcpmpc calibrate-obstacles` (default on "
                   "an IR-SIM world: recorded now in jittered copies of it)")


def add_calibrate_obstacles_parser(sub, predictors: List[str]) -> argparse.ArgumentParser:
    """The ``calibrate-obstacles`` command's parser."""
    o = sub.add_parser("calibrate-obstacles", help="fit a predictor of the other agents and its "
                       "conformal scores on tracks recorded in an IR-SIM world (or a CSV)")
    o.add_argument("scenario", help="IR-SIM world YAML file (whose jittered copies are recorded), "
                   "or any name with --tracks")
    o.add_argument("--tracks", default=None, metavar="CSV",
                   help="recorded tracks instead (columns agent, t, x, y; one period)")
    o.add_argument("--predictor", default="cv", choices=predictors, help="default cv")
    o.add_argument("--horizon", type=positive_int, default=10, help="MPC horizon N (default 10)")
    o.add_argument("--worlds", type=positive_int, default=OBSTACLE_WORLDS,
                   help=f"jittered copies of the world to record (default {OBSTACLE_WORLDS})")
    o.add_argument("--seed", type=int, default=OBSTACLE_SEED,
                   help=f"seed of the copies and the fit/calibration split (default {OBSTACLE_SEED})")
    o.add_argument("--obstacles", default="truth", choices=("truth", "lidar"),
                   help="truth (default): calibrate on the agents' true tracks; lidar: on the tracks "
                   "the perception layer makes from the robot's lidar2d, scored against the truth "
                   "(for `run --obstacles lidar`)")
    o.add_argument("--out", required=True, help="model file to write (.kcp)")
    return o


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


def obstacle_forecaster(args, world, horizon: int):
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
        regions, extra = load_regions(args.obstacle_model, documents(args).get(args.obstacle_model))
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


def obstacle_record(args, forecaster) -> dict:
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

    check_outputs(files=[args.out])
    world = load_world(world_path(args.scenario), documents(args).get(args.scenario)) if args.tracks is None and is_world(args.scenario) else None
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
