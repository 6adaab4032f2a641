"""A plugin package's robots on the shipped tasks, from the command line, on the default settings.

The robots of ``examples/kcpmpc-diffdrive`` (a package outside kcpmpc) are installed with pip
into a temporary target folder and found through their ``kcpmpc.systems`` entry points:
``diffdrive`` (the package's wheel-speed differential drive, wheel radius 5 cm, track 0.3 m),
the same drive built as a larger robot (``--param wheel_radius=0.1 --param track=0.4``: 2 m/s
at full wheel speed), ``dint`` (a double integrator whose speeds saturate at its declared 1 m/s
limit) and ``carlike`` (speed and steering angle, turning radius 0.55 m). Each runs
``single_obstacle`` and ``dynamic_sequence`` in a fresh process,

- from its equations: ``kcpmpc run NAME --system ROBOT --confidence 0.98`` (the default model
  trained on random excitation of the robot's step, calibrated in closed loop, the run);
- from recorded CSV: the robot's random excitation (100 episodes of 50 steps, 1 mm of noise on
  the position) written to CSV with ``Trajectories.save``, ``kcpmpc train --data robot.csv
  --system ROBOT --lift bilinear``, then ``kcpmpc run NAME --system ROBOT --model robot.kcp
  --confidence 0.98`` (calibrated in closed loop for the task, stored in the model file).

Every cell records the targets reached, the collision steps, the termination, the smallest
clearance, the margin, the simulated time and the process's wall and CPU time (user + system of
the process and its workers). The cache is one new temporary folder for the whole run.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from kcpmpc.app import experiments as C
from kcpmpc.world.scenario import example_path, load_scenario

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "examples" / "kcpmpc-diffdrive"
#: name -> (system, its --param arguments)
ROBOTS = {"diffdrive": ("diffdrive", []),
          "diffdrive-large": ("diffdrive", ["wheel_radius=0.1", "track=0.4"]),
          "dint": ("dint", []),
          "carlike": ("carlike", [])}
TASKS = ("single_obstacle", "dynamic_sequence")
SOURCES = ("equations", "csv")


def install(target: Path) -> None:
    """The example package pip-installed (offline, no dependencies) into ``target``."""
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
                           "--no-index", "--quiet", "--target", str(target), str(PLUGIN)],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise ValueError(f"pip install {PLUGIN}: {proc.stderr.strip()[-400:]}")


def kcpmpc(argv: list, env: dict) -> tuple:
    """One ``python -m kcpmpc`` process: (completed process, wall s, CPU s)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "kcpmpc", *map(str, argv)], env=env,
                          capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise ValueError(f"kcpmpc {' '.join(map(str, argv))}: exit {proc.returncode}: "
                         f"{proc.stderr.strip()[-400:]}")
    return proc, wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def record_csv(robot: str, params: list, path: Path, env: dict, seed: int) -> None:
    """The robot's random excitation (its own step, 1 mm of position noise) as recorded CSV, in a
    process that finds the robot by its entry point."""
    code = (
        "import sys, json\n"
        "from kcpmpc.world.systems import make_system\n"
        "from kcpmpc.models import collect_random\n"
        "params = json.loads(sys.argv[2])\n"
        "system = make_system(sys.argv[1], **params)\n"
        "std = [0.001 if i in system.position_indices else 0.0 for i in range(system.n_x)]\n"
        "data = collect_random(system, 100, 50, seed=int(sys.argv[4]), process_std=std)\n"
        "data.save(sys.argv[3], system)\n")
    values = {}
    for p in params:
        key, value = p.split("=", 1)
        values[key] = float(value)
    proc = subprocess.run([sys.executable, "-c", code, robot, json.dumps(values), str(path), str(seed)],
                          env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise ValueError(f"recording {robot}: {proc.stderr.strip()[-400:]}")


def cell(task: str, robot: str, params: list, source: str, work: Path, env: dict, args) -> dict:
    """One task, robot and model source: the run's outcome and its process times."""
    param_args = [a for p in params for a in ("--param", p)]
    label = f"{task}-{robot}-{'-'.join(params) or 'default'}-{source}"
    out = work / f"{label}.json"
    command = ["run", task, "--system", robot, *param_args, "--confidence", "0.98",
               "--seed", str(args.seed), "--jobs", str(args.jobs or 1), "--out", out]
    train_wall = train_cpu = 0.0
    if source == "csv":
        model = work / f"{robot}-{'-'.join(params) or 'default'}.kcp"
        if not model.exists():
            data = model.with_suffix(".csv")
            record_csv(robot, params, data, env, args.seed)
            _, train_wall, train_cpu = kcpmpc(["train", "--data", data, "--system", robot, *param_args,
                                               "--lift", "bilinear", "--out", model], env)
        command += ["--model", model]
    _, wall, cpu = kcpmpc(command, env)
    r = json.loads(out.read_text())
    return {"task": task, "robot": robot, "params": params, "source": source,
            "targets": len(load_scenario(example_path(task)).targets),
            "targets_reached": r["targets_reached"], "reached_all": r["reached_all"],
            "collision_steps": r["collision_steps"], "termination": r["termination"],
            "min_clearance": r["min_clearance"], "delta": r["delta"], "time_s": r["time_s"],
            "slack_active_steps": r["slack_active_steps"], "wall_s": wall + train_wall,
            "cpu_s": cpu + train_cpu, "load_average_after": [round(v, 2) for v in os.getloadavg()]}


def main(argv=None) -> int:
    p = C.parser("plugin_robots", __doc__)
    p.add_argument("--robots", default=",".join(ROBOTS), help="comma-separated robots (in this order) of "
                   + ", ".join(ROBOTS))
    p.add_argument("--tasks", default=",".join(TASKS), help="comma-separated shipped tasks")
    p.add_argument("--sources", default=",".join(SOURCES), help="equations, csv or both")
    args = C.finish_args(p, argv)
    robots = [r for r in args.robots.split(",") if r]
    unknown = [r for r in robots if r not in ROBOTS]
    if unknown:
        raise ValueError(f"--robots: unknown {unknown}; known: {list(ROBOTS)}")
    tasks = [t for t in args.tasks.split(",") if t]
    sources = [s for s in args.sources.split(",") if s]
    if any(s not in SOURCES for s in sources):
        raise ValueError(f"--sources: expected some of {list(SOURCES)}, got {sources}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        install(work / "site")
        env = {**os.environ, "PYTHONPATH": f"{work / 'site'}{os.pathsep}{ROOT}",
               "KCPMPC_CACHE": str(work / "cache")}
        for robot in robots:
            system, params = ROBOTS[robot]
            for task in tasks:
                for source in sources:
                    try:
                        row = cell(task, system, params, source, work, env, args)
                    except ValueError as exc:   # a failed cell is recorded, the others still run
                        rows.append({"task": task, "name": robot, "source": source, "error": str(exc)})
                        print(f"{task:>17} {robot:>16} {source:>9}: {exc}", flush=True)
                        continue
                    row["name"] = robot
                    rows.append(row)
                    write(args, rows)   # after every cell: a stopped run keeps the cells done
                    print(f"{task:>17} {robot:>16} {source:>9}: {row['targets_reached']}/{row['targets']} targets, "
                          f"{row['termination']}, {row['collision_steps']} collision steps, clearance "
                          f"{row['min_clearance']:.3f} m, {row['time_s']:.1f} s; wall {row['wall_s']:.0f} s, "
                          f"CPU {row['cpu_s']:.0f} s", flush=True)
    write(args, rows)
    return 0


def write(args, rows: list) -> None:
    every = all(r.get("reached_all") and r.get("collision_steps") == 0 for r in rows)
    C.write_json(args.json, {"benchmark": "plugin_robots", "confidence": 0.98, "jobs": args.jobs or 1,
                             "cpu_count": os.cpu_count(), "all_reached_without_collision": every,
                             "cells": rows})


if __name__ == "__main__":
    sys.exit(C.script_main(main))
