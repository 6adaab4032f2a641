"""Time and peak memory of kcpmpc on the hostile files of issue 28 (``tests/hostile_files.corpus``).

Each case runs ``python -m kcpmpc ...`` in a fresh process (as a user would), measured from
outside: wall time and the process's peak resident memory (``os.wait4``'s rusage), the
exit status and the first line of stderr. The goal is one line, exit status 2, within 2 s and
500 MB per small file; the time includes the interpreter's start and kcpmpc's import (measured
too, as ``import-only``), and the CPU time (user + system) is reported beside the wall time, which
a loaded machine stretches. The peak RSS is an upper bound: Linux counts in a child's
``ru_maxrss`` the resident size it had as a fork of this script, before ``exec``. Prints a table and
writes ``benchmarks/results/hostile.json``: per case its row, and a summary naming the cases that
are not one line with exit status 2, that exceed ``TIME_LIMIT`` seconds of CPU time or of wall
time, or ``MEMORY_LIMIT`` MB, with the machine's load average before and after the run (other
work on the machine stretches the wall time, hardly the CPU time).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import hostile_files as H  # noqa: E402

from kcpmpc.core import atomic_write  # noqa: E402


def measure(argv: list) -> dict:
    """One process: seconds, its own peak RSS (MB, ``os.wait4``), exit status, stderr lines and
    the first one."""
    with tempfile.TemporaryFile("w+") as err_file:
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, *argv], stdout=subprocess.DEVNULL, stderr=err_file, text=True,
                                env={**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"})
        _, status, usage = os.wait4(proc.pid, 0)
        seconds = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        err_file.seek(0)
        err = [line for line in err_file.read().splitlines() if line.strip()]
    return {"seconds": round(seconds, 2), "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
            "peak_mb": round(usage.ru_maxrss / 1024, 1),
            "exit": proc.returncode, "stderr_lines": len(err), "message": err[0][:160] if err else ""}


TIME_LIMIT = 2.0     # seconds per small hostile file (issue 28)
MEMORY_LIMIT = 500.0  # MB of peak memory per small hostile file


def summary(rows: dict, load_before: list, load_after: list) -> dict:
    """Which cases miss the goal: not one line with exit 2, over ``TIME_LIMIT`` s of CPU or of
    wall time, over ``MEMORY_LIMIT`` MB; the largest CPU and wall times; the load averages."""
    cases = {k: r for k, r in rows.items() if k != "import-only"}
    return {"cases": len(cases), "time_limit_s": TIME_LIMIT, "memory_limit_mb": MEMORY_LIMIT,
            "not_one_line_exit_2": [k for k, r in cases.items() if r["exit"] != 2 or r["stderr_lines"] != 1],
            "over_time_limit_cpu": [k for k, r in cases.items() if r["cpu_seconds"] > TIME_LIMIT],
            "over_time_limit_wall": [k for k, r in cases.items() if r["seconds"] > TIME_LIMIT],
            "over_memory_limit": [k for k, r in cases.items() if r["peak_mb"] > MEMORY_LIMIT],
            "max_cpu_seconds": max(r["cpu_seconds"] for r in cases.values()),
            "max_seconds": max(r["seconds"] for r in cases.values()),
            "max_peak_mb": max(r["peak_mb"] for r in cases.values()),
            "load_average_before": load_before, "load_average_after": load_after}


def main() -> None:
    load_before = [round(x, 2) for x in os.getloadavg()]
    rows = {"import-only": measure(["-c", "import kcpmpc.app.cli"])}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (argv, path) in H.corpus(Path(tmp)).items():
            row = measure(["-m", "kcpmpc", *argv])
            row["file_bytes"] = path.stat().st_size
            rows[name] = row
    for name, r in rows.items():
        print(f"{name:>20}: {r['seconds']:6.2f} s ({r['cpu_seconds']:5.2f} s CPU)  peak {r['peak_mb']:7.1f} MB  exit {r['exit']}  "
              f"{r['stderr_lines']} line(s)  {r['message']}")
    result = {"summary": summary(rows, load_before, [round(x, 2) for x in os.getloadavg()]), "cases": rows}
    s = result["summary"]
    print(f"{s['cases']} cases; over {TIME_LIMIT:g} s CPU: {', '.join(s['over_time_limit_cpu']) or 'none'}; "
          f"over {TIME_LIMIT:g} s wall: {', '.join(s['over_time_limit_wall']) or 'none'}; over "
          f"{MEMORY_LIMIT:g} MB: {', '.join(s['over_memory_limit']) or 'none'}; not one line + exit 2: "
          f"{', '.join(s['not_one_line_exit_2']) or 'none'}; load average {s['load_average_before']} -> "
          f"{s['load_average_after']}")
    with atomic_write(ROOT / "benchmarks" / "results" / "hostile.json") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
