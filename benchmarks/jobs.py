"""Wall time of a closed-loop calibration with 1, 2 and every core (``--jobs``).

Each measurement is a fresh process, as a ``kcpmpc`` command is: it trains the default model of
``single_obstacle`` (bilinear lift, not timed), then times ``calibrate`` on ``--runs`` random
training scenarios with ``jobs`` = 1, 2, -1 (every core) and 2 x cores, the time to start the
worker processes included (a command pays it once). The settings alternate over ``--repeats``
rounds so that a change of the machine's load hits every setting alike. Printed and written to
``benchmarks/results/jobs.json`` with the machine's cores and its load average before and after.

    python benchmarks/jobs.py [--runs 8] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from kcpmpc.core import atomic_write
from kcpmpc.pipeline import calibrate, default_training
from kcpmpc.world import example_path, load_scenario


def one(jobs: int, runs: int) -> float:
    """Seconds of one calibration with ``jobs`` workers, in this (fresh) process."""
    scenario = load_scenario(example_path("single_obstacle"))
    model, _ = default_training(scenario, progress=False)
    t0 = time.perf_counter()
    calibrate(model, scenario, n_scenarios=runs, jobs=jobs, progress=False)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # a measurement's process
    p.add_argument("--out", default="benchmarks/results/jobs.json")
    args = p.parse_args()
    if args.one is not None:
        print(one(args.one, args.runs))
        return
    cores = os.cpu_count() or 1
    settings = [1, 2, -1, 2 * cores]
    load_before = os.getloadavg()
    seconds: dict = {j: [] for j in settings}
    for _ in range(args.repeats):
        for jobs in settings:
            out = subprocess.run([sys.executable, __file__, "--one", str(jobs), "--runs", str(args.runs)],
                                 capture_output=True, text=True, check=True)
            seconds[jobs].append(float(out.stdout.split()[-1]))
            print(f"jobs {jobs:>2}: {seconds[jobs][-1]:.2f} s", flush=True)
    result = {"command": f"python benchmarks/jobs.py --runs {args.runs} --repeats {args.repeats}",
              "cores": cores, "calibration_runs": args.runs,
              "load_average_before": [round(x, 2) for x in load_before],
              "load_average_after": [round(x, 2) for x in os.getloadavg()],
              "seconds": {str(j): [round(s, 2) for s in v] for j, v in seconds.items()},
              "median_seconds": {str(j): round(statistics.median(v), 2) for j, v in seconds.items()}}
    with atomic_write(args.out) as f:
        f.write(json.dumps(result, indent=1))
    print(json.dumps(result["median_seconds"]), "load", result["load_average_before"], "->",
          result["load_average_after"])


if __name__ == "__main__":
    main()
