"""Time and peak memory of kcpmpc on the hostile files of issue 28 (``tests/hostile_files.corpus``).

Each case runs ``python -m kcpmpc ...`` in a fresh process (as a user would), measured from
outside: wall time and the process's peak resident memory (``os.wait4``'s rusage), the
exit status and the first line of stderr. The goal is one line, exit status 2, within 2 s and
500 MB per small file; the time includes the interpreter's start and kcpmpc's import (measured
too, as ``import-only``), and the CPU time (user + system) is reported beside the wall time, which
a loaded machine stretches. The peak RSS is an upper bound: Linux counts in a child's
``ru_maxrss`` the resident size it had as a fork of this script, before ``exec``. Prints a table and writes ``benchmarks/results/hostile.json``.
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


def main() -> None:
    rows = {"import-only": measure(["-c", "import kcpmpc.app.cli"])}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (argv, path) in H.corpus(Path(tmp)).items():
            row = measure(["-m", "kcpmpc", *argv])
            row["file_bytes"] = path.stat().st_size
            rows[name] = row
    for name, r in rows.items():
        print(f"{name:>20}: {r['seconds']:6.2f} s ({r['cpu_seconds']:5.2f} s CPU)  peak {r['peak_mb']:7.1f} MB  exit {r['exit']}  "
              f"{r['stderr_lines']} line(s)  {r['message']}")
    with atomic_write(ROOT / "benchmarks" / "results" / "hostile.json") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
