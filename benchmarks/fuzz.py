"""Fuzz every reader of hostile files: ``--examples`` generated files per kind (default 10,000)
from the strategies of ``tests/hostile_files.py``, in batches of ``--batch`` (default 1,000)
with the seeds ``--seed`` (default 28), ``--seed + 1``, ... (one hypothesis run per batch).

A failure is any exception other than a one-line ``ValueError`` (it would be a traceback on the
command line); hypothesis shrinks it and the script stops with it. Prints and writes
``benchmarks/results/fuzz-<kind>.json``: the kind, the examples run, the seed, the files read
without error, the seconds, rewritten after every batch (a run cut short keeps the batches it finished).
``python benchmarks/fuzz.py --kinds scenario,csv``.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import hostile_files as H  # noqa: E402
from hypothesis import HealthCheck, given, seed, settings  # noqa: E402

from kcpmpc.core import atomic_write  # noqa: E402

KINDS = ("scenario", "world", "csv", "npz", "calibration", "model", "map", "mapimage", "bag")


def _model_bytes(folder: Path) -> bytes:
    from kcpmpc.models import collect_random, make_model, save_model
    from kcpmpc.world.systems import Unicycle
    system = Unicycle()
    model = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 20, 20))
    save_model(model, folder / "m.kcp", extra={"system": system.describe()})
    return (folder / "m.kcp").read_bytes()


def fuzz(kind: str, examples: int, random_seed: int, folder: Path) -> dict:
    counts = {"examples": 0, "read": 0}
    model = _model_bytes(folder) if kind == "model" else b""

    @seed(random_seed)
    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(H.strategy(kind, model))
    def check(data):
        counts["examples"] += 1
        _, reader = H.READERS[kind]
        path = H.write_case(kind, data, folder)
        try:
            reader(path)
            counts["read"] += 1
        except ValueError as exc:
            assert "\n" not in str(exc), str(exc)

    t0 = time.perf_counter()
    check()
    return {"kind": kind, "examples": counts["examples"], "seed": random_seed, "read_without_error": counts["read"],
            "seconds": round(time.perf_counter() - t0, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--examples", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=28)
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--kinds", default=",".join(KINDS))
    args = p.parse_args()
    import logging
    logging.disable(logging.CRITICAL)  # IR-SIM logs every world it builds
    for kind in args.kinds.split(","):
        total = {"kind": kind, "examples": 0, "seeds": [], "read_without_error": 0, "seconds": 0.0}
        for batch in range(-(-args.examples // args.batch)):
            with tempfile.TemporaryDirectory() as tmp:
                row = fuzz(kind, min(args.batch, args.examples - batch * args.batch), args.seed + batch, Path(tmp))
            total["examples"] += row["examples"]
            total["seeds"].append(row["seed"])
            total["read_without_error"] += row["read_without_error"]
            total["seconds"] = round(total["seconds"] + row["seconds"], 1)
            print(json.dumps(total), flush=True)
            with atomic_write(ROOT / "benchmarks" / "results" / f"fuzz-{kind}.json") as f:
                json.dump(total, f, indent=1)


if __name__ == "__main__":
    main()
