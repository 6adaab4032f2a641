"""Cold start: ``kcpmpc run single_obstacle --system ROBOT`` with an empty cache, then cached.

A robot of the example plugin (``examples/kcpmpc-diffdrive``; ``--system diffdrive``, the
default, ``dint`` or ``carlike``) is registered by the child process itself
(``register_system``, as its entry point would), which then runs the command line in a fresh
process: the default model trained, calibrated in closed loop at the
deployed margin (stopping early by ``--calibration-tolerance``, default 5 mm) and cached, then
the run. Each setting is timed in a fresh process (imports included): wall time, the child's
CPU time (user + system, all its workers) and the load average before it; the cache is a new
temporary folder for the cold run and the same folder for the cached one. ``--full`` adds a
cold run without early stopping (``--calibration-tolerance 0``). The machine's load is part of
the figure: read the wall time with the load average beside it.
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

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "examples" / "kcpmpc-diffdrive"
#: the plugin's robots: name -> class in ``kcpmpc_diffdrive``
ROBOTS = {"diffdrive": "DiffDrive", "dint": "DoubleIntegrator", "carlike": "Car"}
CHILD = """
import sys
sys.path.insert(0, {plugin!r})
import kcpmpc_diffdrive.robots as robots
from kcpmpc_diffdrive import DiffDrive
from kcpmpc.world import register_system
register_system({name!r}, getattr(robots, {cls!r}, DiffDrive))
from kcpmpc.app.cli import main
sys.exit(main(sys.argv[1:]))
"""


def timed(argv: list, cache: Path, jobs: int, robot: str) -> dict:
    """One child ``kcpmpc`` process: wall and CPU seconds, load average, its result file."""
    out = cache.parent / f"result-{time.monotonic_ns()}.json"
    env = {**os.environ, "KCPMPC_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    load = os.getloadavg()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    child = CHILD.format(plugin=str(PLUGIN), name=robot, cls=ROBOTS[robot])
    proc = subprocess.run([sys.executable, "-c", child, *argv, "--out", str(out),
                           "--jobs", str(jobs)], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise ValueError(f"kcpmpc {' '.join(argv)}: exit {proc.returncode}: {proc.stderr.strip()[-400:]}")
    r = json.loads(out.read_text())
    return {"argv": argv, "wall_s": wall,
            "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "load_average_before": [round(v, 2) for v in load],
            "load_average_after": [round(v, 2) for v in os.getloadavg()],
            "compiled_libraries": len(list((cache / "compiled").glob("*.so"))), "reached_all": r["reached_all"],
            "collision_steps": r["collision_steps"], "termination": r["termination"], "delta": r["delta"]}


def main(argv=None) -> int:
    p = C.parser("coldstart", __doc__)
    p.add_argument("--full", action="store_true", help="also a cold run without early stopping")
    p.add_argument("--system", default="diffdrive", choices=sorted(ROBOTS), help="the plugin's robot")
    args = C.finish_args(p, argv)
    jobs = args.jobs or 2
    command = ["run", "single_obstacle", "--system", args.system, "--confidence", "0.98", "--seed", str(args.seed)]
    settings = [("cold", command, True), ("cached", command, False)]
    if args.full:
        settings.append(("cold, no early stop", [*command, "--calibration-tolerance", "0"], True))
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, argv_, fresh in settings:
            cache = Path(tmp) / (f"cache-{name}" if fresh else "cache-cold")
            rows[name] = timed(argv_, cache, jobs, args.system)
            r = rows[name]
            print(f"{name:>20}: wall {r['wall_s']:.1f} s, CPU {r['cpu_s']:.1f} s, load {r['load_average_before']}, "
                  f"reached {r['reached_all']}, collisions {r['collision_steps']}", flush=True)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    names = list(rows)
    ax.barh([n + " (wall)" for n in names], [rows[n]["wall_s"] for n in names], color="tab:blue")
    ax.barh([n + " (CPU)" for n in names], [rows[n]["cpu_s"] for n in names], color="tab:gray")
    ax.axvline(60, color="tab:red", ls="--", label="60 s")
    ax.set_xlabel("seconds")
    ax.set_title(f"kcpmpc run single_obstacle --system {args.system} (jobs {jobs}; load "
                 f"{rows['cold']['load_average_before'][0]:.0f})", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=120)
    C.write_json(args.json, {"benchmark": "coldstart", "command": "kcpmpc " + " ".join(command),
                             "system": args.system, "jobs": jobs, "cpu_count": os.cpu_count(),
                             "under_60_s": {n: r["wall_s"] < 60 for n, r in rows.items()},
                             "settings": rows})
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
