"""A robot from another installed package, end to end on the command line: the example plugin
``examples/kcpmpc-diffdrive`` is pip-installed (offline, into a temporary target) and found
through its ``kcpmpc.systems`` entry point; the recorded data are CSV files written here by an
independent simulator of the wheel-speed differential drive, not by kcpmpc."""
import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

# the example plugin pip-installed, then trained, calibrated and run from the command line
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "examples" / "kcpmpc-diffdrive"
R, B, DT = 0.05, 0.3, 0.1  # wheel radius, track, period: the plugin's defaults


def diffdrive(x, u):
    """The robot's true step, written here independently of the plugin."""
    v, w = R * (u[0] + u[1]) / 2, R * (u[1] - u[0]) / B
    return x + DT * np.array([v * np.cos(x[2]), v * np.sin(x[2]), w])


def write_csv(path, episodes):
    """Episodes of (states (T+1, 3), inputs (T, 2)) as the recorded-data CSV format."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "x", "y", "theta", "omega_left", "omega_right"])
        for e, (xs, us) in enumerate(episodes):
            for k, x in enumerate(xs):
                w.writerow([e, *(f"{v:.17g}" for v in x)]
                           + ([f"{v:.17g}" for v in us[k]] if k < len(us) else ["", ""]))


def random_episodes(rng, n, steps):
    out = []
    for _ in range(n):
        x, xs, us = rng.uniform([-2, -2, -np.pi], [2, 2, np.pi]), [], []
        xs.append(x)
        while len(us) < steps:
            u = rng.uniform(-20, 20, 2)
            for _ in range(int(rng.integers(1, 6))):
                us.append(u)
                x = diffdrive(x, u)
                xs.append(x)
        out.append((np.array(xs[:steps + 1]), np.array(us[:steps])))
    return out


def closed_loop_episodes(rng, n, steps, noise=0.001):
    """Logs of the robot under a go-to-goal controller, with 1 mm of process noise."""
    out = []
    for _ in range(n):
        x, goal = rng.uniform([-2, -2, -np.pi], [2, 2, np.pi]), rng.uniform(-2, 2, 2)
        xs, us = [x], []
        for _ in range(steps):
            d = goal - x[:2]
            v = np.clip(0.8 * np.linalg.norm(d), -0.8, 0.8)
            w = 2.0 * np.arctan2(np.sin(np.arctan2(d[1], d[0]) - x[2]), np.cos(np.arctan2(d[1], d[0]) - x[2]))
            u = np.clip([(v - w * B / 2) / R, (v + w * B / 2) / R], -20, 20)
            x = diffdrive(x, u) + rng.normal(0, noise, 3) * [1, 1, 0]
            xs.append(x)
            us.append(u)
        out.append((np.array(xs), np.array(us)))
    return out


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    """The plugin installed by pip into a temporary target (a copy of the package, so the
    checkout stays clean), and the recorded CSV files."""
    tmp = tmp_path_factory.mktemp("plugin")
    src, target = tmp / "src", tmp / "site"
    shutil.copytree(PACKAGE, src)
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
                           "--no-index", "--quiet", "--target", str(target), str(src)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    rng = np.random.default_rng(11)
    write_csv(tmp / "train.csv", random_episodes(rng, 40, 40))
    write_csv(tmp / "held_out.csv", random_episodes(rng, 10, 40))
    write_csv(tmp / "logs.csv", closed_loop_episodes(rng, 8, 40))
    env = {**os.environ, "PYTHONPATH": f"{target}{os.pathsep}{ROOT}",
           "KCPMPC_CACHE": str(tmp / "cache")}
    return tmp, env


def kcpmpc(env, *args):
    return subprocess.run([sys.executable, "-m", "kcpmpc.app.cli", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=600, check=False)


def test_the_installed_plugin_is_found_by_its_entry_point(plugin):
    tmp, env = plugin
    proc = subprocess.run([sys.executable, "-c", "from kcpmpc.world.systems import system_names, make_system; "
                           "s = make_system('diffdrive', track=0.4); print(system_names(), "
                           "type(s).__module__, s.params()['track'])"],
                          capture_output=True, text=True, env=env, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "'diffdrive'" in proc.stdout and "kcpmpc_diffdrive 0.4" in proc.stdout
    assert "'dint'" in proc.stdout and "'carlike'" in proc.stdout   # the package's other robots


def test_train_evaluate_calibrate_and_run_a_plugin_robot_from_csv(plugin):
    tmp, env = plugin
    model = tmp / "diffdrive.kcp"
    proc = kcpmpc(env, "train", "--data", tmp / "train.csv", "--system", "diffdrive", "--lift", "bilinear",
                  "--out", model)
    assert proc.returncode == 0, proc.stderr

    proc = kcpmpc(env, "evaluate", model, "--data", tmp / "held_out.csv", "--json", tmp / "e.json")
    assert proc.returncode == 0, proc.stderr
    ev = json.loads((tmp / "e.json").read_text())
    assert ev["one_step_position_error"]["q98"] < 1e-3  # the bar
    assert ev["n_train"] == 32 * 40  # 40 episodes, 8 held out for validation

    proc = kcpmpc(env, "calibrate", model, "--data", tmp / "logs.csv")
    assert proc.returncode == 0, proc.stderr
    assert "320 recorded transitions (8 episodes)" in proc.stdout

    task = {"name": "diffdrive_task", "system": {"name": "diffdrive", "dt": DT},
            "start": [-1.5, 0.0, 0.0], "targets": [[1.5, 0.2]], "tolerance": 0.15, "max_steps": 500,
            "workspace": {"lower": [-2.5, -2.5], "upper": [2.5, 2.5]},
            "obstacles": [{"shape": "circle", "center": [0.0, -0.3], "radius": 0.3}]}
    (tmp / "task.json").write_text(json.dumps(task))
    proc = kcpmpc(env, "run", tmp / "task.json", "--model", model, "--out", tmp / "r.json", "-v")
    assert proc.returncode == 0, proc.stderr
    assert "using the calibration stored" in proc.stderr and "calibrating" not in proc.stderr
    result = json.loads((tmp / "r.json").read_text())
    assert result["reached_all"] and result["collision_steps"] == 0
    assert result["min_clearance"] >= result["delta"] - 1e-3

    # a model of the plugin robot on a unicycle task: refused in one line
    proc = kcpmpc(env, "run", "single_obstacle", "--model", model)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "it is a model of 'diffdrive', which does not match the scenario's unicycle" in proc.stderr
