"""Recorded tracks of other agents from a CSV file (``agent, t, x, y``), validated.

One row per agent and time: ``agent`` a label (any text), ``t`` the time [s], ``x``, ``y`` the
position [m]. Each agent's rows are sorted by time; every agent must be sampled at one common
period dt (consecutive times differ by dt to 1e-6 of it) with at least two rows. The result is
what the predictors fit on: a list of arrays (T_i, 2) and dt. The file is read through
``kcpmpc.core.files`` (``read_bytes``: a regular file of at most ``MAX_TRACK_BYTES``, sized by
``stat`` before it is read). Any problem is one line naming the file, the row and what is wrong
(an ``InputFileError``, a ``ValueError``), found before anything is fitted.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Dict, List, Tuple, Union

import numpy as np

from ..core import InputFileError, read_bytes

__all__ = ["read_tracks_csv", "TRACK_COLUMNS", "MAX_TRACK_ROWS", "MAX_TRACK_BYTES"]

TRACK_COLUMNS = ("agent", "t", "x", "y")
MAX_TRACK_ROWS = 5_000_000
MAX_TRACK_BYTES = 256 * 2**20
_REL_TOL = 1e-6


def read_tracks_csv(path: Union[str, Path]) -> Tuple[List[np.ndarray], float]:
    """(tracks, dt) from a CSV file with the header ``agent,t,x,y`` (in any order, no other
    columns); see the module docstring for the rules."""
    path = Path(path)

    def fail(message: str) -> InputFileError:
        return InputFileError(path, message)

    rows: Dict[str, List[Tuple[float, float, float]]] = {}
    data = read_bytes(path, MAX_TRACK_BYTES)
    try:
        with io.StringIO(data.decode("utf-8"), newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise fail("empty file; expected the header agent,t,x,y")
            names = [h.strip() for h in header]
            if sorted(names) != sorted(TRACK_COLUMNS):
                raise fail(f"the header must be the columns agent, t, x, y, got {','.join(names)[:80]!r}")
            at = [names.index(c) for c in TRACK_COLUMNS]
            for line, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != 4:
                    raise fail(f"row {line}: expected 4 fields, got {len(row)}")
                if line > MAX_TRACK_ROWS + 1:
                    raise fail(f"more than {MAX_TRACK_ROWS} rows")
                agent = row[at[0]].strip()
                if not agent:
                    raise fail(f"row {line}: empty agent")
                try:
                    t, x, y = (float(row[i]) for i in at[1:])
                except ValueError:
                    raise fail(f"row {line}: t, x and y must be numbers") from None
                if not all(math.isfinite(v) for v in (t, x, y)):
                    raise fail(f"row {line}: t, x and y must be finite")
                rows.setdefault(agent, []).append((t, x, y))
    except UnicodeDecodeError:
        raise fail("not a UTF-8 text file") from None
    except csv.Error as exc:
        raise fail(f"not a valid CSV file ({exc})") from None
    if not rows:
        raise fail("no rows after the header")
    tracks, steps = [], []
    for agent, r in rows.items():
        a = np.array(sorted(r))
        if len(a) < 2:
            raise fail(f"agent {agent!r}: needs at least 2 rows, got {len(a)}")
        d = np.diff(a[:, 0])
        if np.any(d <= 0):
            raise fail(f"agent {agent!r}: two rows at the time {a[1:][d <= 0][0, 0]}")
        steps.append(d)
        tracks.append(a[:, 1:])
    dt = float(np.median(steps[0]))
    for agent, d in zip(rows, steps):
        bad = np.abs(d - dt) > _REL_TOL * dt
        if bad.any():
            raise fail(f"agent {agent!r}: the time step {d[bad][0]:.6g} s differs from the "
                       f"period {dt:.6g} s (every agent must be sampled at one period)")
    return tracks, dt
