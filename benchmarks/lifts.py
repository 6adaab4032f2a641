"""Every lift on every system: held-out accuracy, training time, `auto`'s choice, closed loop.

Systems: the unicycle, the kinematic bicycle and an Ackermann robot with the steering angle in
the state, IR-SIM's ``acker`` kinematics simulated from its equations (theta+ = theta + dt v
tan(psi) / L, psi+ = the steering command; ``ACKERMANN`` below, registered as ``ackermann``).
Lifts: ``edmd``, ``bilinear``, ``mlp``, ``mlp-bilinear``, ``mlp-input`` (``kcpmpc.models.lifting.make_model``,
p = 11) and ``auto`` (``fit_model``: the smallest held-out 10-step q98 of the first four).

For each (system, lift): held-out one-step and 10-step open-loop position errors
(``evaluate_model`` on fresh random excitation, median and q98) and the training time of the fit
on 100 episodes of 50 steps (noise-free, dt = 0.1; the MLP lifts 30 epochs). Closed loop: each
lift's cached default model of every scenario class (``default_model(scenario, lift)``: trained
and calibrated in closed loop on ``--calibration`` random tasks, 10 by default where the command
line uses 30, to keep the run affordable), the reference generator + QP at confidence 0.98, on the
system's scenarios: the 17 unicycle examples, the bicycle example, and for the Ackermann robot the
bicycle example's task and 4 random tasks driven by it. ``auto``'s closed loop is its choice's
(the same data and seed give the same model). IR-SIM's own robots are measured by
``benchmarks/irsim.py``.

``--quick``: 30 training episodes, the MLP lifts with 3 epochs of (8, 8), ``auto`` among edmd, bilinear
and mlp-bilinear, all lifts calibrated on 2
short random runs, closed loop on one scenario per system (``single_obstacle``, ``bicycle``, the
bicycle task for the Ackermann robot), at most 150 steps. ``--jobs N`` runs the closed loop on N
local processes, ``--dask ADDRESS`` on a running Dask cluster (see ``kcpmpc.app.experiments``).
"""
from __future__ import annotations

import sys

import numpy as np

from kcpmpc.app import experiments as C
from kcpmpc.world.systems import System

SYSTEMS = ("unicycle", "bicycle", "ackermann")
LIFTS = ("edmd", "bilinear", "mlp", "mlp-bilinear", "mlp-input")
DIM = 11
CONFIDENCE = 0.98
QUICK_STEPS = 150
QUICK_MLP = {"hidden": (8, 8), "epochs": 3, "window": 5, "progress": False}
QUICK_AUTO = ("edmd", "bilinear", "mlp-bilinear")
FULL_MLP = {"epochs": 30, "progress": False}


class Ackermann(System):
    """Ackermann steering with the steering angle in the state, IR-SIM's ``acker`` equations:
    x+ = x + dt v cos th, y+ = y + dt v sin th, th+ = th + dt v tan(psi) / L, psi+ = the command."""

    name = "ackermann"
    state_names = ("x", "y", "theta", "steer")
    input_names = ("v", "steer_command")
    position_indices = (0, 1)
    angle_indices = (2, 3)
    default_u_lower = (-1.0, -0.6)
    default_u_upper = (1.0, 0.6)
    sample_lower = (-3.0, -3.0, -np.pi, -0.6)
    sample_upper = (3.0, 3.0, np.pi, 0.6)

    def __init__(self, dt: float = 0.1, wheelbase: float = 0.3, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.wheelbase = float(wheelbase)

    def dynamics(self, x, u, m):
        px, py, th, psi = x
        v, command = u
        return [px + self.dt * v * m.cos(th), py + self.dt * v * m.sin(th),
                th + self.dt * v * m.tan(psi) / self.wheelbase, command + 0.0 * psi]


def register() -> None:
    """Make ``ackermann`` known to ``make_system`` and scenario files (in every worker), with its
    lifted input (``ackermann_inputs``; lifted inputs go by the system's class, not its name)."""
    from kcpmpc.models.lifting import ackermann_inputs, register_input_dictionary
    from kcpmpc.world.systems import register_system

    register_system("ackermann", Ackermann, replace=True)
    register_input_dictionary(Ackermann, ackermann_inputs)


def scenario_specs(system: str, quick: bool, seed: int) -> list:
    """Picklable specs of the closed-loop scenarios of a system (see ``build``)."""
    from kcpmpc.world.scenario import example_path, list_examples, load_scenario

    if system == "unicycle":
        names = ["single_obstacle"] if quick else [
            n for n in list_examples() if load_scenario(example_path(n)).system.name == "unicycle"]
        return [("example", n, system) for n in names]
    if system == "bicycle":
        return [("example", "bicycle", system)]
    return [("example", "bicycle", system)] + ([] if quick else
                                               [("random", seed, i, system) for i in range(4)])


def build(spec: tuple):
    """The scenario of a spec: a shipped example driven by ``system``, or a random task."""
    from kcpmpc.world.scenario import example_path, load_scenario, random_scenario
    from kcpmpc.world.systems import make_system

    register()
    if spec[0] == "example":
        s = load_scenario(example_path(spec[1]))
        if s.system.name != spec[2]:
            s.system = make_system(spec[2], dt=s.dt)
            s.start = np.r_[s.start[:3], np.zeros(s.system.n_x - 3)]
            s.name = f"{spec[1]}-{spec[2]}"
        return s
    _, seed, index, system = spec
    s = random_scenario(np.random.default_rng([int(seed), 7919, int(index)]), system=system)
    s.name = f"random{index:02d}-{system}"
    return s


def options(quick: bool) -> dict:
    mlp = QUICK_MLP if quick else FULL_MLP
    return {name: dict(mlp) for name in ("mlp", "mlp-bilinear", "mlp-input")}


def accuracy(system_name: str, seed: int, quick: bool) -> tuple:
    """Per lift: held-out errors and fit time; then ``auto``'s choice with every candidate's
    validation error. Returns (rows, models by lift)."""
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import evaluate_model, fit_model
    from kcpmpc.world.systems import make_system

    register()
    system = make_system(system_name, dt=0.1)
    data = collect_random(system, 30 if quick else 100, 50, seed=seed)
    rows, models = [], {}
    for lift in (*LIFTS, "auto"):
        with C.Timer() as t:
            model, report = fit_model(lift, system, data, DIM, seed=seed, options=options(quick),
                                      **({"candidates": QUICK_AUTO} if quick else {}))
        ev = evaluate_model(model, system, seed=seed + 1, n_episodes=20 if quick else 50)
        row = {"system": system_name, "lift": lift, "chosen": report["lift"], "dim": int(model.lift_dim_),
               "train_seconds": t.seconds,
               "one_step_median": ev["one_step_position_error"]["median"],
               "one_step_q98": ev["one_step_position_error"]["q98"],
               "horizon_median": ev["horizon_position_error"]["median"],
               "horizon_q98": ev["horizon_position_error"]["q98"], "horizon": ev["horizon"]}
        if lift == "auto":
            row["validation"] = report["validation"]
        rows.append(row)
        models[lift] = model
    return rows, models


def _quick_path(system: str, lift: str, seed: int):
    from kcpmpc.pipeline.cache import cache_dir

    return cache_dir() / f"bench-lifts-quick-{system}-{lift}-seed{seed}.kcp"


def _quick_calibrated(model, system: str, lift: str, spec: tuple, seed: int) -> None:
    """--quick: calibrate the freshly fitted model on 2 short runs (in this process: one symbolic
    problem built, where two workers would build one each) and save it for the workers."""
    from kcpmpc.models.modelfile import save_model
    from kcpmpc.pipeline.calibration import calibrate

    cal = calibrate(model, build(spec), n_scenarios=2, seed=seed + 1000, max_steps=60, progress=False,
                    jobs=1)
    path = _quick_path(system, lift, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(model, path, extra={"calibration": cal.to_dict()})


def closed_loop(spec: tuple, lift: str, seed: int, quick: bool, n_calibration: int = 10) -> dict:
    from kcpmpc.models.modelfile import load_model
    from kcpmpc.control.mpc import MPCSettings
    from kcpmpc.pipeline.calibration import Calibration, common_slots, default_model, margin_for
    from kcpmpc.control.controllers import run_scenario
    from kcpmpc.world.obstacles import merge_slots

    C.quiet_logs()
    scenario = build(spec)
    if quick:
        model, extra = load_model(_quick_path(spec[2] if spec[0] == "example" else spec[3], lift, seed))
        cal = Calibration.from_dict(extra["calibration"])
    else:
        model, cal = default_model(scenario, lift=lift, seed=seed, progress=False, options=options(False),
                                   n_calibration=n_calibration)
    delta = margin_for(cal, CONFIDENCE)
    settings = None
    if quick:  # the quick calibration's padded slots: the run reuses its symbolic problem
        settings = MPCSettings(min_slots=merge_slots(cal.runs["slots"], common_slots([scenario])))
    res = run_scenario(scenario, model, "rg", delta=delta, confidence=CONFIDENCE, seed=seed,
                       max_steps=QUICK_STEPS if quick else None, settings=settings)
    return {"system": scenario.system.name, "lift": lift, "chosen": model.kind,
            **C.run_metrics(scenario, res)}


def _pretrain(spec: tuple, lift: str, seed: int, n_calibration: int) -> str:
    from kcpmpc.pipeline.calibration import default_model

    C.quiet_logs()
    default_model(build(spec), lift=lift, seed=seed, progress=False, options=options(False),
                  n_calibration=n_calibration)
    return spec[1]


def aggregate(runs: list) -> dict:
    n = len(runs)
    return {"runs": n,
            "success": C.rate(sum(r["reached_all"] for r in runs), n),
            "collision_runs": C.rate(sum(r["any_collision"] for r in runs), n),
            "collision_steps": int(sum(r["collision_steps"] for r in runs)),
            "min_clearance": float(min(r["min_clearance"] for r in runs)),
            "solver_failures": int(sum(r["solver_failures"] for r in runs)),
            "time_to_goal_s": C.summary([r["time_s"] for r in runs if r["reached_all"]]),
            "delta_median": float(np.median([r["delta"] for r in runs]))}


def figure(rows: list, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SYSTEMS), figsize=(4.5 * len(SYSTEMS), 3.8), squeeze=False)
    for ax, system in zip(axes[0], SYSTEMS):
        mine = [r for r in rows if r["system"] == system]
        x = np.arange(len(mine))
        ax.bar(x - 0.2, [max(r["one_step_median"], 1e-13) for r in mine], 0.4, label="one step")
        ax.bar(x + 0.2, [max(r["horizon_median"], 1e-13) for r in mine], 0.4, label="10 steps")
        for xi, r in zip(x, mine):
            if r.get("runs"):
                ax.text(xi, 2.0, f"{r['success']}/{r['runs']}", ha="center", fontsize=8)
        ax.set_yscale("log")
        ax.set_ylim(1e-13, 10)
        ax.set_xticks(x, [r["lift"] for r in mine], rotation=20, fontsize=8)
        ax.set_title(f"{system} (reached / runs on top)")
        ax.set_ylabel("median position error [m]")
    axes[0][0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    C.save_figure(fig, path)


def main(argv=None) -> int:
    p = C.parser("lifts", __doc__)
    p.add_argument("--calibration", type=int, default=10, help="calibration tasks per default model")
    args = C.finish_args(p, argv)
    C.quiet_logs()
    register()
    rows, tasks = [], []
    for system in SYSTEMS:  # sequential, so the fit times are not contended
        sys_rows, models = accuracy(system, args.seed, args.quick)
        rows += sys_rows
        specs = scenario_specs(system, args.quick, args.seed)
        for lift in LIFTS:
            if args.quick:
                _quick_calibrated(models[lift], system, lift, specs[0], args.seed)
            else:
                classes = {C.class_key(build(s)): s for s in specs}
                C.parallel_map(_pretrain, [(s, lift, args.seed, args.calibration) for s in classes.values()],
                               args.jobs, desc=f"default {system} {lift} models")
            tasks += [(spec, lift, args.seed, args.quick, args.calibration) for spec in specs]
    runs = C.parallel_map(closed_loop, tasks, args.jobs, desc="closed-loop runs")
    for r in rows:
        lift = r["chosen"] if r["lift"] == "auto" else r["lift"]
        agg = aggregate([x for x in runs if x["system"] == r["system"] and x["lift"] == lift])
        r.update({"runs": agg["runs"], "success": agg["success"]["k"],
                  "collision_runs": agg["collision_runs"]["k"],
                  "collision_steps": agg["collision_steps"], "min_clearance": agg["min_clearance"],
                  "solver_failures": agg["solver_failures"],
                  "mean_time_s": agg["time_to_goal_s"]["mean"], "closed_loop": agg})
    C.print_table(rows, ["system", "lift", "chosen", "one_step_median", "one_step_q98", "horizon_median",
                         "horizon_q98", "train_seconds", "success", "runs", "collision_runs",
                         "min_clearance", "solver_failures"],
                  ["system", "lift", "chosen", "1-step med", "1-step q98", "10-step med", "10-step q98",
                   "fit s", "reached", "runs", "coll runs", "min clear", "failures"])
    C.write_json(args.json, {"benchmark": "lifts", "quick": args.quick, "seed": args.seed,
                             "dim": DIM, "confidence": CONFIDENCE, "systems": list(SYSTEMS),
                             "calibration_tasks": 2 if args.quick else args.calibration,
                             "lifts": rows, "runs": runs})
    figure(rows, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
