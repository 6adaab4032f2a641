"""Calibration shift: a calibration reused under 10x the noise it was made under, through the CLI.

A bilinear model (``kcpmpc train``, noise-free random excitation) is calibrated in closed loop
by ``kcpmpc run --model`` on a copy of ``dynamic_sequence`` whose noise is a tenth of the
shipped one (the calibration's recorded conditions), then run on ``dynamic_sequence`` itself
(10x that noise) at confidence 0.98 over the seeds ``--seed`` .. ``--seed + n - 1``:

* ``reused, --on-shift warn``: ``--reuse-calibration`` keeps the calibration (warned about), the
  health monitor only reports;
* ``reused, --on-shift adapt``: the same, and a reported shift switches on the adaptive margin;
* ``recalibrated``: the default: the warning, then a closed-loop calibration under the run's
  noise (once: stored in the model file, reused by the later seeds).

Reported per setting: the collision-step rate (collision steps over all steps, Clopper-Pearson
95% interval) against alpha = 0.02, the runs with a collision, the targets reached, the runs
whose health monitor reported a shift and at which step, the largest margin used; and whether
the reuse was warned about (the warning line of the CLI). ``--quick``: 2 seeds, 10 calibration
runs.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from kcpmpc.app import experiments as C
from kcpmpc.app.cli import main as cli
from kcpmpc.world import example_path

CONFIDENCE = 0.98
SCALE = 0.1     # the calibration's noise, as a fraction of the run's
SETTINGS = {"reused_warn": ["--reuse-calibration", "--on-shift", "warn"],
            "reused_adapt": ["--reuse-calibration", "--on-shift", "adapt"],
            "recalibrated": []}
WARNING = "was made under other conditions"


def call(argv: list) -> tuple:
    """(exit status, stderr) of one in-process ``kcpmpc`` command."""
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        status = cli(argv)
    if status != 0:
        raise ValueError(f"kcpmpc {' '.join(argv)}: exit {status}: {err.getvalue().strip()[-300:]}")
    return status, err.getvalue()


def main(argv=None) -> int:
    p = C.parser("shift", __doc__)
    p.add_argument("--seeds", type=int, default=10, help="seeds of the runs (default 10)")
    p.add_argument("--calibration-runs", type=int, default=20, help="closed-loop calibration runs")
    args = C.finish_args(p, argv)
    n_seeds, n_cal = (2, 10) if args.quick else (args.seeds, args.calibration_runs)
    seeds = list(range(args.seed, args.seed + n_seeds))
    jobs = ["--jobs", str(args.jobs)] if args.jobs else []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shipped = json.loads(example_path("dynamic_sequence").read_text())
        low = {**shipped, "name": "dynamic_sequence_low_noise",
               "disturbance": {k: [SCALE * v for v in vals] for k, vals in shipped["disturbance"].items()}}
        (work / "low.json").write_text(json.dumps(low))
        base = work / "base.kcp"
        call(["train", "--out", str(base), "--seed", str(args.seed)])
        call(["run", str(work / "low.json"), "--model", str(base), "--calibration-runs", str(n_cal),
              "--out", str(work / "low.json.out"), *jobs])
        calibrated = json.loads((work / "low.json.out").read_text())
        runs, warned = [], {}
        for name, options in SETTINGS.items():
            model = work / f"{name}.kcp"
            shutil.copy(base, model)
            for seed in seeds:
                out = work / f"{name}-{seed}.json"
                _, err = call(["run", "dynamic_sequence", "--model", str(model), "--seed", str(seed),
                               "--confidence", str(CONFIDENCE), "--calibration-runs", str(n_cal),
                               "--out", str(out), *options, *jobs])
                warned.setdefault(name, WARNING in err)
                r = json.loads(out.read_text())
                h = r.get("calibration_health", {})
                runs.append({"setting": name, "seed": seed, "steps": r["steps"],
                             "collision_steps": r["collision_steps"], "reached_all": r["reached_all"],
                             "targets_reached": r["targets_reached"], "termination": r["termination"],
                             "min_clearance": r["min_clearance"], "delta_max": r["delta"],
                             "shift_detected": h.get("shift_detected"),
                             "detected_at_step": h.get("detected_at_step"),
                             "miss_rate": h.get("miss_rate"), "adapted": h.get("adapted")})
                print(f"{name:>13} seed {seed}: {r['collision_steps']} collision steps in {r['steps']}, "
                      f"targets {r['targets_reached']}, {r['termination']}, shift "
                      f"{h.get('shift_detected')} at {h.get('detected_at_step')}", flush=True)
    alpha = 1.0 - CONFIDENCE
    summary = {}
    for name in SETTINGS:
        rs = [r for r in runs if r["setting"] == name]
        steps, coll = sum(r["steps"] for r in rs), sum(r["collision_steps"] for r in rs)
        summary[name] = {
            "collision_step_rate": C.rate(coll, steps),
            "at_most_alpha": bool(coll / steps <= alpha),
            "runs_with_collision": C.rate(sum(r["collision_steps"] > 0 for r in rs), len(rs)),
            "reached_all": C.rate(sum(r["reached_all"] for r in rs), len(rs)),
            "shift_detected": C.rate(sum(bool(r["shift_detected"]) for r in rs), len(rs)),
            "detected_at_step": C.summary([r["detected_at_step"] for r in rs]),
            "delta_max": C.summary([r["delta_max"] for r in rs]),
            "min_clearance": C.summary([r["min_clearance"] for r in rs]),
            "reuse_warned": warned[name]}
        s = summary[name]
        print(f"{name:>13}: collision-step rate {s['collision_step_rate']['rate']:.4f} "
              f"(alpha {alpha:.2f}), runs with a collision {s['runs_with_collision']['k']}/{len(rs)}, "
              f"reached {s['reached_all']['k']}/{len(rs)}, shift reported {s['shift_detected']['k']}/"
              f"{len(rs)}, warned {warned[name]}")
    C.write_json(args.json, {
        "benchmark": "shift", "scenario": "dynamic_sequence", "confidence": CONFIDENCE, "alpha": alpha,
        "calibration_noise": low["disturbance"], "run_noise": shipped["disturbance"],
        "calibration_runs": n_cal, "seeds": seeds, "calibrated_margin": calibrated["delta"],
        "summary": summary, "seconds": time.perf_counter() - t0, "load_average": [round(v, 2) for v in os.getloadavg()], "runs": runs}, records=("runs",))
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
