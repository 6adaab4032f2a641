"""Textbook kinematic models against learned ones on PyBullet's Husky and racecar (physics plants).

Per robot (``kcpmpc.integrations.bullet``), three controllers, each calibrated the same way
(closed loop on random training scenarios on PyBullet, at the deployed margin for confidence
0.98, ``kcpmpc.integrations.bullet_run``):

(a) ``textbook``: kcpmpc's MPC (rg) on the robot's textbook kinematic model with its true
    dimensions: the unicycle for the Husky (v the mean of the wheels' rim speeds, omega their
    difference over the measured track width), the kinematic bicycle for the racecar (the
    commanded rim speed and steering angle, the URDF's wheelbase at the robot's scale); the
    velocities in the state follow the command exactly;
(b) ``learned``: kcpmpc's MPC (rg) on the model learned from random excitation on PyBullet;
(c) ``nlp``: the NLP baseline (IPOPT, exact obstacle distances) on the same learned model.

Reported: the 10-step position error of both models on held-out PyBullet recordings (the
median and the q98 over every 10-step window of 15 fresh random-excitation episodes, the
learned model's own training recording excluded) and their ratios; the same error of
``VelocityForest``, a nonparametric reference of how predictable the motion is from the
measured state at all; both models' errors on the benchmark's own closed-loop runs (every controller's, held
out from every fit); the calibration runs each model's stopping rule used; the deployed margin
Delta, and per scenario and controller: reached, collision steps
(PyBullet's contacts, or the Husky's disc or the racecar's body rectangle leaving the workspace), minimum clearance (PyBullet's closest
distance of the robot's geometry), time to goal, milliseconds per control step (median; the
reference and the MPC, not the physics). One calibration per robot and model serves every
scenario: the tasks of ``dynamic_sequence``'s box ([-3, 3]^2). Figure: each robot's paths on one
scenario, one per controller.

Per robot also ``excitation``: the ``bilinear`` model on the robot's lifted input (the Husky's
``skid_inputs``) and on the raw input, each fitted to a recording of uniform excitation and to
the default recording (``record_bullet_data``: a share of the commands at the input bounds), their
10-step errors on both kinds of held-out recording and on the closed-loop runs: what the
recording's bounds and the lifted input each contribute.

``--quick``: one scenario, smaller data and calibration (minutes).
"""
from __future__ import annotations

import time

import casadi as ca
import numpy as np
from sklearn.base import BaseEstimator

from kcpmpc.app import experiments as C

CONFIDENCE = 0.98
SCENARIOS = ("single_obstacle", "dynamic_sequence", "gap", "crossing")
QUICK = {"scenarios": ("single_obstacle",), "n_episodes": 30, "n_calibration": 6, "held_out": 6}
FULL = {"scenarios": SCENARIOS, "n_episodes": 60, "n_calibration": 30, "held_out": 15}  # the CLI's sizes
HORIZON = 10


class StepModel(BaseEstimator):
    """A model of the state itself: ``rollout_batch`` applies its one-step ``predict``."""

    def predict(self, X, U) -> np.ndarray:
        raise NotImplementedError

    def rollout_batch(self, X0, U) -> np.ndarray:
        """Rollouts from many states at once: X0 (K, n_x), U (K, N, n_u) -> (K, N + 1, n_x)."""
        out, x = [np.asarray(X0, float)], np.asarray(X0, float)
        for k in range(U.shape[1]):
            x = self.predict(x, U[:, k])
            out.append(x)
        return np.stack(out, axis=1)


class TextbookModel(StepModel):
    """The robot's textbook kinematic model in its PyBullet state and inputs, as a kcpmpc
    ``Model`` (identity lift): the pose stepped by ``kcpmpc.world.systems``' ``Unicycle`` (the
    Husky: v = (u_l + u_r) / 2, omega = (u_r - u_l) / track) or ``KinematicBicycle`` (the
    racecar: speed = the commanded rim speed, the commanded steering angle), the velocities set
    to the commanded ones (the racecar's steering angle to its command). One CasADi function
    is the model in numpy (mapped over rows) and in the MPC."""

    def __init__(self, robot: str = "husky", dt: float = 0.1, track: float = 0.0, wheelbase: float = 0.0):
        self.robot, self.dt, self.track, self.wheelbase = robot, dt, track, wheelbase

    def fit(self, X=None, U=None, X_next=None) -> "TextbookModel":
        from kcpmpc.world import KinematicBicycle, Unicycle

        n_x, n_u = (6, 2) if self.robot == "husky" else (7, 2)
        x, u = ca.SX.sym("x", n_x), ca.SX.sym("u", n_u)
        if self.robot == "husky":
            v, w = (u[0] + u[1]) / 2, (u[1] - u[0]) / self.track
            pose = Unicycle(self.dt).casadi_step()(x[:3], ca.vertcat(v, w))
            rest = [v, 0, w]
        else:
            bike = KinematicBicycle(self.dt, wheelbase=self.wheelbase, max_speed=1e3, max_reverse=1e3)
            pose = bike.casadi_step()(ca.vertcat(x[:3], u[0]), ca.vertcat(0, u[1]))[:3]
            rest = [u[0], 0, u[0] * ca.tan(u[1]) / self.wheelbase, u[1]]
        self.step_ = ca.Function("F", [x, u], [ca.vertcat(pose, *rest)], ["z", "u"], ["z_next"])
        self.n_x_, self.n_u_, self.lift_dim_ = n_x, n_u, n_x
        self.C_ = np.eye(n_x)
        return self

    def predict(self, X, U) -> np.ndarray:
        X, U = np.atleast_2d(X), np.atleast_2d(U)
        return np.asarray(self.step_.map(len(X))(X.T, U.T)).T

    def casadi_functions(self) -> dict:
        x, u = ca.SX.sym("x", self.n_x_), ca.SX.sym("u", self.n_u_)
        lift = ca.Function("g", [x], [x], ["x"], ["z"])
        readout = ca.Function("C", [x], [x], ["z"], ["x"])
        predict = ca.Function("predict", [x, u], [self.step_(x, u)], ["x", "u"], ["x_next"])
        return {"lift": lift, "step": self.step_, "readout": readout, "predict": predict}


def textbook_model(system, plant) -> TextbookModel:
    """The textbook model of a plant's robot with its true dimensions (the measured track)."""
    return TextbookModel(system.robot, system.dt, plant.track, system.wheelbase).fit()


def errors(model, data) -> dict:
    """10-step position errors on held-out episodes: median, q98 [m] (over every 10-step window)."""
    from kcpmpc.models import horizon_position_errors

    e = horizon_position_errors(model, data, (0, 1), HORIZON)
    return {"median": float(np.median(e)), "q98": float(np.quantile(e, 0.98))}


def ratios(errors_: dict) -> dict:
    """How many times smaller the learned model's errors are than the textbook model's."""
    return {q: errors_["textbook"][q] / errors_["learned"][q] for q in ("median", "q98")}


class VelocityForest(StepModel):
    """A reference, not a kcpmpc model: how predictable the robot's motion is from the measured
    state, for a model free of a lift's linear structure. The next body velocities (forward,
    lateral, yaw rate; the racecar's steering angle with them) regressed on the measured ones, the
    input and cos/sin of the heading's harmonic of the ground's friction period
    (``kcpmpc.integrations.bullet.GROUND_PERIOD``: the plane's friction directions are the world's
    axes) by scikit-learn's ``ExtraTreesRegressor`` (a nonparametric conditional mean), the pose
    integrated from them by the trapezoidal rule (heading, then position along the mean heading):
    on PyBullet's recordings the trapezoid's own one-step position error is about a millimetre, so
    the rollout's error is that of the velocities: what the measured state and the input do not
    determine, plus the forest's own error."""

    def __init__(self, dt: float = 0.1, n_estimators: int = 100, seed: int = 0):
        self.dt, self.n_estimators, self.seed = dt, n_estimators, seed

    @staticmethod
    def _features(X, U) -> np.ndarray:
        from kcpmpc.integrations.bullet import GROUND_PERIOD

        k = 2 * np.pi / GROUND_PERIOD
        return np.hstack([X[:, 3:], U, np.cos(k * X[:, 2:3]), np.sin(k * X[:, 2:3])])

    def fit(self, data) -> "VelocityForest":
        from sklearn.ensemble import ExtraTreesRegressor

        X, U, Xn = data.pairs()
        self.forest_ = ExtraTreesRegressor(self.n_estimators, min_samples_leaf=2, random_state=self.seed,
                                           n_jobs=1).fit(self._features(X, U), Xn[:, 3:])
        return self

    def predict(self, X, U) -> np.ndarray:
        nu = self.forest_.predict(self._features(X, U))
        heading = X[:, 2] + self.dt * (X[:, 5] + nu[:, 2]) / 2
        mid = (X[:, 2] + heading) / 2
        v = (X[:, 3:5] + nu[:, :2]) / 2
        c, s = np.cos(mid), np.sin(mid)
        pos = X[:, :2] + self.dt * np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]])
        return np.column_stack([pos, heading, nu])


def ground_symmetry(system, steps: int = 15, heading: float = 0.3) -> dict:
    """How the robot's turn depends on its heading on PyBullet's ground: the yaw rate under a
    constant turning command (the rim speeds at +-0.7 of the top speed; the car at 0.7 of its top
    speed and full lock) from start headings ``heading``, a quarter turn and an eighth of a turn
    more; the largest differences [rad/s] from the first trace and the first trace's swing after
    the first 5 steps."""
    from kcpmpc.integrations.bullet import GROUND_PERIOD, BulletPlant

    plant = BulletPlant(system)
    top = float(system.u_upper[0])
    u = np.array([0.7 * top, -0.7 * top] if system.n_x == 6 else [0.7 * top, float(system.u_upper[1])])
    traces = []
    try:
        for offset in (0.0, GROUND_PERIOD, GROUND_PERIOD / 2):
            x0 = np.zeros(system.n_x)
            x0[2] = heading + offset
            plant.reset(x0)
            traces.append(np.array([plant.apply(u)[5] for _ in range(steps)]))
    finally:
        plant.close()
    return {"quarter_turn_difference": float(np.abs(traces[1] - traces[0]).max()),
            "eighth_turn_difference": float(np.abs(traces[2] - traces[0]).max()),
            "swing": float(np.ptp(traces[0][5:])), "input": u.tolist()}


def closed_loop_data(results):
    """The benchmark's own closed-loop runs as episodes (held out from every model's training)."""
    from kcpmpc.models import Trajectories

    data = Trajectories()
    for res in results:
        if len(res.inputs) > HORIZON:
            data.append(res.trajectory[:len(res.inputs) + 1], res.inputs)
    return data


def calibrated_textbook(model, like, n_calibration: int, seed: int):
    from kcpmpc.integrations.bullet import BulletPlant, registered_systems
    from kcpmpc.pipeline import CALIBRATION_TOLERANCE, calibrate, calibrate_deployed

    with registered_systems():  # as bullet_model: the same tasks, the same stopping rule
        calibration = calibrate(model, like, n_scenarios=n_calibration, seed=seed + 1000,
                                plant_factory=BulletPlant.from_scenario, jobs=1, confidence=CONFIDENCE,
                                tolerance=CALIBRATION_TOLERANCE, compile=False)
        calibrate_deployed(model, like, calibration, CONFIDENCE, plant_factory=BulletPlant.from_scenario,
                           compile=False)
    return calibration


def robot_rows(robot: str, sizes: dict, seed: int):
    from kcpmpc.integrations.bullet import BulletPlant, record_bullet_data
    from kcpmpc.integrations.bullet_run import bullet_model, bullet_scenario, run_bullet
    from kcpmpc.pipeline import margin_for
    from kcpmpc.world import example_path, load_scenario

    like = bullet_scenario(load_scenario(example_path("dynamic_sequence")), robot)
    system = like.system
    plant = BulletPlant(system)
    plant.reset(np.zeros(system.n_x))
    textbook = textbook_model(system, plant)
    plant.close()
    t0 = time.perf_counter()
    # the learned model's recording (the same seed and sizes): its training data and the bound's
    recording = record_bullet_data(system, sizes["n_episodes"], 50, seed=seed)
    learned, cal_learned = bullet_model(like, lift="auto", seed=seed, n_episodes=sizes["n_episodes"],
                                        n_calibration=sizes["n_calibration"], confidence=CONFIDENCE,
                                        recording=recording)
    learned_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cal_text = calibrated_textbook(textbook, like, sizes["n_calibration"], seed)
    text_s = time.perf_counter() - t0
    held_out = record_bullet_data(system, sizes["held_out"], 50, seed=seed + 99)
    held_uniform = record_bullet_data(system, sizes["held_out"], 50, seed=seed + 99, at_bounds=0.0)
    bound = VelocityForest(system.dt, seed=seed).fit(recording)
    models = {"textbook": (textbook, cal_text, "rg"), "learned": (learned, cal_learned, "rg"),
              "nlp": (learned, cal_learned, "nlp")}
    summary = {"robot": robot, "scale": system.scale, "agent_radius": like.agent_radius,
               "footprint": None if like.footprint is None else {**like.footprint.to_dict(),
                                                                 "disc_radius": like.footprint.disc_radius},
               "errors": {"textbook": errors(textbook, held_out), "learned": errors(learned, held_out),
                          "bound": errors(bound, held_out)},
               "errors_uniform": {"textbook": errors(textbook, held_uniform),
                                  "learned": errors(learned, held_uniform), "bound": errors(bound, held_uniform)},
               "delta": {k: float(margin_for(cal, CONFIDENCE)) for k, (_, cal, _) in models.items()},
               "build_s": {"learned": learned_s, "textbook_calibration": text_s},
               "calibration_runs": {"textbook": int(cal_text.runs["n_scenarios"]),
                                    "learned": int(cal_learned.runs["n_scenarios"])}}
    summary["ground_symmetry"] = ground_symmetry(system)
    summary["ratios"] = ratios(summary["errors"])
    summary["ratios_uniform"] = ratios(summary["errors_uniform"])
    summary["bound_ratios"] = ratios({"textbook": summary["errors"]["textbook"],
                                      "learned": summary["errors"]["bound"]})
    rows, paths, results = [], {}, []
    for name in sizes["scenarios"]:
        scenario = bullet_scenario(load_scenario(example_path(name)), robot)
        for label, (model, _, controller) in models.items():
            delta = summary["delta"][label]
            res, _ = run_bullet(scenario, model, controller, delta=delta, confidence=CONFIDENCE, seed=seed)
            results.append(res)
            ms = np.asarray(res.step_ms) if len(res.step_ms) else np.zeros(1)
            rows.append({"robot": robot, "scenario": name, "model": label, "delta": delta,
                         "reached": bool(res.reached_all), "collision_steps": res.collision_steps,
                         "min_clearance": res.min_clearance,
                         "time_s": res.steps * res.dt if res.reached_all else None,
                         "ms_per_step": float(np.median(ms))})
            print(rows[-1])
            if name == sizes["scenarios"][-1] or name == "dynamic_sequence":
                paths.setdefault(name, (scenario, {}))[1][label] = res
    runs = closed_loop_data(results)
    summary["closed_loop_errors"] = {"textbook": errors(textbook, runs), "learned": errors(learned, runs),
                                     "windows": int(sum(max(0, len(u) - HORIZON + 1) for u in runs.inputs))}
    summary["closed_loop_ratios"] = ratios(summary["closed_loop_errors"])
    summary["excitation"] = excitation(system, recording, seed, {"held_out": held_out, "held_out_uniform": held_uniform,
                                                                 "closed_loop": runs})
    return summary, rows, paths


def excitation(system, recording, seed: int, tests: dict) -> dict:
    """The ``bilinear`` model on the robot's lifted input and (a robot with a lifted input of its
    own) on the raw input, fitted to the default ``recording`` and to uniform excitation of the
    same seed and size, with its 10-step errors on each data set of ``tests``."""
    from kcpmpc.integrations.bullet import record_bullet_data
    from kcpmpc.models import INPUT_DICTIONARIES, fit_model, lifted_input

    recordings = {"at_bounds": recording,
                  "uniform": record_bullet_data(system, recording.n_episodes, 50, seed=seed, at_bounds=0.0)}
    own = next((c for c in type(system).__mro__ if c in INPUT_DICTIONARIES), None)
    out: dict = {"lifted_input": repr(lifted_input(system)[0])}
    for inputs in ("lifted", "raw") if own is not None else ("lifted",):
        factory = INPUT_DICTIONARIES.pop(own) if inputs == "raw" and own is not None else None
        try:
            for name, data in recordings.items():
                model, _ = fit_model("bilinear", system, data, system.lift_dim, seed=seed)
                out[f"{inputs}/{name}"] = {test: errors(model, d) for test, d in tests.items()}
        finally:
            if factory is not None and own is not None:
                INPUT_DICTIONARIES[own] = factory
    return out


def figure(paths_by_robot: dict, path: str) -> None:
    import matplotlib.pyplot as plt
    from kcpmpc.app.plotting import plot_trajectory

    items = [(robot, name, scenario, results) for robot, paths in paths_by_robot.items()
             for name, (scenario, results) in paths.items()][:2]
    fig, axes = plt.subplots(1, len(items), figsize=(6 * len(items), 5.5), squeeze=False)
    for ax, (robot, name, scenario, results) in zip(axes[0], items):
        plot_trajectory(scenario, list(results.values()), ax=ax, labels=list(results),
                        title=f"{name} on PyBullet's {robot}")
    C.save_figure(fig, path)


def main(argv=None) -> int:
    args = C.finish_args(C.parser("physics", __doc__), argv)
    sizes = QUICK if args.quick else FULL
    summaries, rows, paths = [], [], {}
    for robot in ("husky", "racecar"):
        summary, robot_table, robot_paths = robot_rows(robot, sizes, args.seed)
        summaries.append(summary)
        rows += robot_table
        paths[robot] = robot_paths
        print(summary)
    C.print_table(rows, ["robot", "scenario", "model", "delta", "reached", "collision_steps",
                         "min_clearance", "time_s", "ms_per_step"])
    C.write_json(args.json, {"benchmark": "physics", "quick": args.quick, "seed": args.seed,
                             "confidence": CONFIDENCE, "sizes": dict(sizes), "robots": summaries,
                             "rows": rows})
    figure(paths, args.figure)
    return 0


if __name__ == "__main__":
    raise SystemExit(C.script_main(main))
