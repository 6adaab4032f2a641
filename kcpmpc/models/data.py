"""Recorded trajectories (x, u, x+): random excitation for learning, any controller for calibration,
and the files a robot's logs come in.

Data are kept as episodes, because episodes, not single transitions, are the exchangeable unit for
the train/validation split and for conformal calibration (Algorithm 1, line 3 of the paper).
Collection drives a ``Plant`` (default the system's own ``SystemPlant``) with a recording
controller (``RandomInputs``, ``FeedbackInputs``) through the one closed loop
(``kcpmpc.loop.closedloop.run``). Files (``.csv`` or
``.npz``, no pickle) hold one row per time step with the columns ``episode``, the system's state
names and its input names; the input of an episode's last row is empty. A CSV file may have
more columns: a time column (``TIME_COLUMNS``, seconds) is checked against the system's dt and
splits episodes at gaps (``_episodes``); any other column is ignored with a warning naming it.
"""
from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..core import (InputFileError, atomic_write, ControlStep, Controller, Observation, Plant, check_array,
                    did_you_mean)
from ..core.formats import MAX_EPISODE_ID, CsvTable, read_csv_table, read_npz_arrays
from ..loop import Task, run
from ..world import SystemPlant, System

__all__ = ["Trajectories", "DataFileError", "check_columns", "RandomInputs", "FeedbackInputs", "FeedbackLaw",
           "record_episode", "collect_random", "collect_closed_loop", "check_finite"]



def check_finite(name: str, array, ndim: int | None = None, width: int | None = None) -> np.ndarray:
    """A finite, non-empty float array of rank ``ndim`` and last-axis size ``width``
    (``kcpmpc.core.validation.check_array``)."""
    return check_array(name, array, ndim=ndim, width=width)


@dataclass
class Trajectories:
    """Episodes of states ``states[i]`` (T_i + 1, n_x) and inputs ``inputs[i]`` (T_i, n_u)."""

    states: List[np.ndarray] = field(default_factory=list)
    inputs: List[np.ndarray] = field(default_factory=list)

    def __post_init__(self):
        if len(self.states) != len(self.inputs):
            raise ValueError("states and inputs must hold the same number of episodes")
        for i, (x, u) in enumerate(zip(self.states, self.inputs)):
            if len(x) != len(u) + 1:
                raise ValueError(f"episode {i}: needs one more state than inputs, got {len(x)} and {len(u)}")

    @property
    def n_episodes(self) -> int:
        return len(self.states)

    @property
    def n_samples(self) -> int:
        return int(sum(len(u) for u in self.inputs))

    def append(self, states: np.ndarray, inputs: np.ndarray) -> None:
        self.states.append(np.asarray(states, dtype=float))
        self.inputs.append(np.asarray(inputs, dtype=float))

    def pairs(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All transitions stacked: X (n, n_x), U (n, n_u), X_next (n, n_x)."""
        if not self.states:
            raise ValueError("no episodes recorded")
        X = np.concatenate([x[:-1] for x in self.states])
        U = np.concatenate(self.inputs)
        Xn = np.concatenate([x[1:] for x in self.states])
        return X, U, Xn

    def windows(self, length: int) -> Tuple[np.ndarray, np.ndarray]:
        """All windows of ``length`` steps: states (K, length + 1, n_x), inputs (K, length, n_u)."""
        xs, us = [], []
        for x, u in zip(self.states, self.inputs):
            for s in range(len(u) - length + 1):
                xs.append(x[s:s + length + 1])
                us.append(u[s:s + length])
        if not xs:
            raise ValueError(f"no episode is {length} steps long")
        return np.stack(xs), np.stack(us)

    def split(self, validation_fraction: float = 0.2, seed: int = 0) -> Tuple["Trajectories", "Trajectories"]:
        """Split by episode (never inside one), seeded."""
        if not 0.0 < validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in (0, 1), got {validation_fraction}")
        if self.n_episodes < 2:
            raise ValueError("need at least two episodes to split")
        order = np.random.default_rng(seed).permutation(self.n_episodes)
        n_val = min(max(1, int(round(validation_fraction * self.n_episodes))), self.n_episodes - 1)
        pick = lambda idx: Trajectories([self.states[i] for i in idx], [self.inputs[i] for i in idx])
        return pick(sorted(order[n_val:])), pick(sorted(order[:n_val]))

    # -- files: one row per time step, columns episode, state names, input names ---------------
    def save(self, path: str | Path, system: System) -> None:
        """Write the episodes to ``path`` (``.csv`` or ``.npz``, atomically): one row per time
        step with the columns ``episode``, the system's state names, its input names; the last
        row of an episode has empty inputs (NaN in ``.npz``, which also stores the names)."""
        path = Path(path)
        kind = _file_kind(path)
        episode, X, U = self._rows(system)
        if kind == ".csv":
            with atomic_write(path, "w") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(_columns(system))
                for e, x, u in zip(episode, X, U):
                    w.writerow([int(e)] + [repr(float(v)) for v in x]
                               + ["" if np.isnan(v) else repr(float(v)) for v in u])
        else:
            with atomic_write(path, "wb") as f:
                np.savez_compressed(f, episode=episode, states=X, inputs=U,
                                    state_names=np.array(system.state_names),
                                    input_names=np.array(system.input_names))

    def _rows(self, system: System) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self.states:
            raise ValueError("no episodes to save")
        for i, (x, u) in enumerate(zip(self.states, self.inputs)):
            if x.ndim != 2 or x.shape[1] != system.n_x or u.ndim != 2 or u.shape[1] != system.n_u:
                raise ValueError(f"episode {i}: states {x.shape} and inputs {u.shape} do not fit "
                                 f"{system.name} ({system.n_x} states, {system.n_u} inputs)")
        episode = np.concatenate([np.full(len(x), i) for i, x in enumerate(self.states)])
        X = np.concatenate(self.states)
        U = np.concatenate([np.vstack([u, np.full((1, system.n_u), np.nan)]) for u in self.inputs])
        return episode, X, U

    @classmethod
    def load(cls, path: str | Path, system: System, columns: Optional[Dict[str, str]] = None,
             document=None) -> "Trajectories":
        """Read a ``.csv`` or ``.npz`` file written by ``save`` or by anything else that follows
        its columns (in any order). ``columns`` maps a role (a state or input name; in CSV also
        ``time`` and ``episode``) to the file's column of it (``check_columns``; default: the
        role's own name). Anything wrong is a ``DataFileError``: one line naming the file, the
        line (CSV) or row (npz) and the column. The file is read by ``kcpmpc.core.formats``'s
        ``read_csv_table`` or ``read_npz_arrays`` (its size, its CSV structure and episode ids, its
        npz members' declared sizes), unless ``document`` is that reader's result for this file.
        ROS bags: ``kcpmpc.models.bags.read_recorded``."""
        path = Path(path)
        kind = _file_kind(path)
        columns = check_columns(columns or {}, system, kind)
        try:
            timing = None
            if kind == ".csv":
                table = read_csv_table(path, columns.get("episode", "episode")) if document is None else document
                episode, X, U, where, timing = _read_csv(path, table, system, columns)
            else:
                arrays = read_npz_arrays(path) if document is None else document
                episode, X, U, where = _read_npz(arrays, system, columns)
            return _episodes(episode, X, U, system, where, timing)
        except InputFileError as exc:
            raise DataFileError(str(exc)) from None
        except DataFileError as exc:
            raise DataFileError(f"{path}: {exc}") from None
        except OSError as exc:
            raise DataFileError(f"{path}: cannot read the file: {exc}") from None


class DataFileError(ValueError):
    """A recorded-data file that breaks the format: one line naming the file, row and column."""


def _file_kind(path: Path) -> str:
    kind = path.suffix.lower()
    if kind not in (".csv", ".npz"):
        raise ValueError(f"{path}: recorded data are .csv or .npz files or ROS bags (.bag, .mcap, "
                         f".db3, a ROS 2 bag folder, with --state-topic and --input-topic), got "
                         f"{kind or 'no suffix'!r}")
    return kind


def check_columns(columns: Dict[str, str], system: System, kind: str = ".csv") -> Dict[str, str]:
    """``--columns``: role -> column of a recorded-data file, every role a state or input name
    of ``system`` (or, in a CSV file, ``time`` and ``episode``), no column named twice; a
    ``ValueError`` naming the problem otherwise."""
    roles = [*system.state_names, *system.input_names] + (["time", "episode"] if kind == ".csv" else [])
    for role, column in columns.items():
        if role not in roles:
            raise ValueError(f"--columns: unknown role {role!r}{did_you_mean(role, roles)}; the roles "
                             f"of {system.name} {kind} data are {', '.join(roles)}")
        if not isinstance(column, str) or not column:
            raise ValueError(f"--columns {role}: needs a column name")
    used = list(columns.values())
    for column in used:
        if used.count(column) > 1:
            raise ValueError(f"--columns: column {column!r} is given to two roles")
    return dict(columns)


#: CSV columns read as the time of each row [s]: consecutive rows of an episode are one dt apart
#: (within ``TIME_TOLERANCE`` of dt), and a step longer than ``GAP_STEPS`` dt splits the episode
#: there (the transition across the gap is dropped: its next state was not recorded at dt)
TIME_COLUMNS = ("t", "time", "timestamp")
TIME_TOLERANCE = 0.01
GAP_STEPS = 1.5


def _columns(system: System) -> List[str]:
    return ["episode", *system.state_names, *system.input_names]


def _read_csv(path: Path, table: CsvTable, system: System, columns: Dict[str, str]):
    """The episode ids, states and inputs of a CSV file's table (``read_csv_table``): the
    system's columns (or ``columns``'), a time column, each cell a finite number."""
    roles = _columns(system)
    expected = [columns.get(name, name) for name in roles]   # the file's names of the roles
    declared = lambda name: f" (--columns {roles[expected.index(name)]}={name})" if name in columns.values() else ""
    header = table.header
    if not header:
        raise DataFileError("empty file: needs a header line " + ",".join(expected))
    for name in expected:
        if name not in header:
            raise DataFileError(f"line 1: missing column {name!r}{declared(name)}; the columns of "
                                f"{system.name} data are {', '.join(expected)}")
    extra = [name for name in header if name not in expected]
    if "time" in columns:
        if columns["time"] not in header:
            raise DataFileError(f"line 1: missing column {columns['time']!r} (--columns "
                                f"time={columns['time']})")
        time_col: Optional[int] = header.index(columns["time"])
    else:
        time_col = next((header.index(n) for n in extra if n in TIME_COLUMNS), None)
    ignored = [n for n in extra if time_col is None or n != header[time_col]]
    if ignored:
        warnings.warn(f"{path}: ignoring the column{'s' * (len(ignored) > 1)} "
                      f"{', '.join(map(repr, ignored))} (not {system.name} data: "
                      f"{', '.join(expected)})", stacklevel=4)
    order = [header.index(name) for name in expected[1:]]
    n_x = system.n_x
    rows: List[List[float]] = []
    times: List[float] = []
    for lineno, row in zip(table.lines, table.rows):
        values: List[float] = []
        for j, col in enumerate(order, start=1):
            name, cell = expected[j], row[col].strip()
            if cell == "" and j > n_x:
                values.append(math.nan)  # no input: the last row of an episode
                continue
            try:
                v = float(cell)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                raise DataFileError(f"line {lineno}, column {name!r}: must be a finite number, "
                                    f"got {cell!r}")
            values.append(v)
        if time_col is not None:
            cell = row[time_col].strip()
            try:
                times.append(float(cell))
            except ValueError:
                times.append(math.nan)
            if not math.isfinite(times[-1]):
                raise DataFileError(f"line {lineno}, column {header[time_col]!r}: must be a "
                                    f"finite number of seconds, got {cell!r}")
        rows.append(values)
    if not rows:
        raise DataFileError("no data rows after the header")
    if table.episodes is None:   # read for another episode column than --columns names
        raise DataFileError(f"line 1: missing column {expected[0]!r}")
    table_values = np.array(rows, dtype=float)
    timing = None if time_col is None else (header[time_col], np.array(times))
    lines = table.lines
    return (table.episodes, table_values[:, :n_x], table_values[:, n_x:], lambda i: f"line {lines[i]}", timing)


def _read_npz(arrays: Dict[str, np.ndarray], system: System, columns: Dict[str, str]):
    for key in ("episode", "states", "inputs", "state_names", "input_names"):
        if key not in arrays:
            raise DataFileError(f"missing array {key!r}")
    order = {}
    for key, names in (("state_names", system.state_names), ("input_names", system.input_names)):
        got = arrays[key].tolist() if arrays[key].dtype.kind == "U" and arrays[key].ndim == 1 else None
        wanted = [columns.get(n, n) for n in names]   # the file's names of the system's
        if got is None or sorted(got) != sorted(wanted) or len(set(got)) != len(got):
            raise DataFileError(f"{key} are {got}, {system.name} has {wanted}"
                                + (" (after --columns)" if columns else ""))
        order[key] = [got.index(n) for n in wanted]
    episode, X, U = arrays["episode"], arrays["states"], arrays["inputs"]
    if X.ndim == 2 and X.shape[1] == system.n_x:
        X = X[:, order["state_names"]]
    if U.ndim == 2 and U.shape[1] == system.n_u:
        U = U[:, order["input_names"]]
    if episode.ndim != 1 or episode.dtype.kind not in "iu":
        raise DataFileError(f"'episode' must be a 1-d integer array, got {episode.dtype} {episode.shape}")
    if episode.size and np.abs(episode.astype(float)).max() > MAX_EPISODE_ID:
        raise DataFileError("'episode': ids must be at most 2^53 in magnitude")
    n = len(episode)
    for key, a, width in (("states", X, system.n_x), ("inputs", U, system.n_u)):
        if a.shape != (n, width) or a.dtype.kind != "f":
            raise DataFileError(f"{key!r} must be a float array of shape ({n}, {width}), got "
                                f"{a.dtype} {a.shape}")
    if n == 0:
        raise DataFileError("no rows")
    bad = np.argwhere(~np.isfinite(X))
    if len(bad):
        i, j = bad[0]
        raise DataFileError(f"row {i}, column {system.state_names[j]!r}: must be a finite number, got {X[i, j]}")
    bad = np.argwhere(np.isinf(U))
    if len(bad):
        i, j = bad[0]
        raise DataFileError(f"row {i}, column {system.input_names[j]!r}: must be a finite number, got {U[i, j]}")
    return episode.astype(np.int64), X.astype(float), U.astype(float), lambda i: f"row {i}"


def _episodes(episode, X, U, system: System, where, timing=None) -> Trajectories:
    """Rows (finite states; inputs finite or NaN = empty) to episodes: an episode's rows are
    consecutive, at least two, inputs on every row but the last, none on the last; with
    ``timing`` (the time column's name and values) each is split at its gaps (``_timed_pieces``)."""
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    ends = np.r_[starts[1:], len(episode)]
    seen = set()
    out = Trajectories()
    for a, b in zip(starts, ends):
        e = int(episode[a])
        if e in seen:
            raise DataFileError(f"{where(a)}: episode {e} appears again after other episodes "
                                f"(the rows of an episode must be consecutive)")
        seen.add(e)
        if b - a < 2:
            raise DataFileError(f"{where(a)}: episode {e} has a single row; it needs at least two "
                                f"(one transition)")
        missing = np.argwhere(np.isnan(U[a:b - 1]))
        if len(missing):
            i, j = missing[0]
            raise DataFileError(f"{where(a + i)}, column {system.input_names[j]!r}: empty, but only "
                                f"the last row of episode {e} may have no input")
        if not np.all(np.isnan(U[b - 1])):
            raise DataFileError(f"{where(b - 1)}: the last row of episode {e} has an input; it "
                                f"must be empty (no transition follows it)")
        for lo, hi in _timed_pieces(int(a), int(b), system.dt, where, timing):
            if hi - lo >= 2:  # a piece of one row between two gaps holds no transition
                out.append(X[lo:hi], U[lo:hi - 1])
    return out


def _timed_pieces(a: int, b: int, dt: float, where, timing) -> List[Tuple[int, int]]:
    """The rows [a, b) of an episode split at the gaps of the file's time column (none: the
    whole episode): each step must be dt (within ``TIME_TOLERANCE``) or a gap longer than
    ``GAP_STEPS`` dt; anything else (time going back, a step off dt) is a ``DataFileError``
    asking for data resampled to dt."""
    if timing is None:
        return [(a, b)]
    name, times = timing
    steps = np.diff(times[a:b])
    pieces, start = [], a
    for i, step in enumerate(steps):
        row = a + i + 1
        if step > GAP_STEPS * dt:
            pieces.append((start, row))
            start = row
        elif abs(step - dt) > TIME_TOLERANCE * dt:
            raise DataFileError(f"{where(row)}, column {name!r}: a step of {step:.6g} s, the "
                                f"system's dt is {dt:g} s; resample the data to dt (zero-order "
                                f"hold on the inputs) first")
    pieces.append((start, b))
    return pieces


class RandomInputs:
    """The random-input recorder as a closed-loop ``Controller``: inputs uniform in the system's
    bounds, each held for a random number of steps in ``hold`` (zero-order hold excites the slow
    modes too), drawn from ``rng`` at the step that needs them."""

    def __init__(self, system: System, rng: np.random.Generator, hold: Tuple[int, int] = (1, 5)):
        self.system, self.rng, self.hold = system, rng, hold
        self._u = np.zeros(system.n_u)
        self._left = 0

    def reset(self) -> None:
        self._left = 0

    def draw(self) -> np.ndarray:
        """The next command (before its hold is drawn): uniform in the system's bounds."""
        return self.rng.uniform(self.system.u_lower, self.system.u_upper)

    def step(self, observation: Observation) -> ControlStep:
        if self._left == 0:
            self._u = self.draw()
            self._left = int(self.rng.integers(self.hold[0], self.hold[1] + 1))
        self._left -= 1
        return ControlStep(u=self._u.copy())


class FeedbackInputs:
    """A feedback law ``law(x, k) -> u`` as a closed-loop ``Controller`` (k counts the steps
    since ``reset``); the input is clipped to the system's bounds."""

    def __init__(self, system: System, law: "FeedbackLaw"):
        self.system, self.law = system, law
        self._k = 0

    def reset(self) -> None:
        self._k = 0

    def step(self, observation: Observation) -> ControlStep:
        u = self.system.clip_input(np.asarray(self.law(observation.x, self._k), dtype=float))
        self._k += 1
        return ControlStep(u=u)


def record_episode(controller: Controller, plant: Plant, system: System, x0: np.ndarray,
                   steps: int, seed=None) -> Tuple[np.ndarray, np.ndarray]:
    """One episode of ``controller`` on ``plant`` from ``x0`` (the plant reset with ``seed``)
    through the closed loop, ``steps`` long: (states (steps + 1, n_x), inputs (steps, n_u))."""
    res = run(controller, plant, Task("recording", system), seed=seed, x0=x0, max_steps=steps,
              stall_time=None)
    return res.trajectory, res.inputs


def collect_random(system: System, n_episodes: int = 100, steps: int = 50, seed: int = 0,
                   hold: Tuple[int, int] = (1, 5), state_lower: Sequence[float] | None = None,
                   state_upper: Sequence[float] | None = None,
                   process_std: Sequence[float] | None = None,
                   input_std: Sequence[float] | None = None,
                   plant: Optional[Plant] = None) -> Trajectories:
    """Random excitation: initial states uniform in a box (default the system's sample box,
    clipped to its declared ``state_limits``),
    ``RandomInputs`` applied to ``plant`` (default a ``SystemPlant`` of the system with the given
    noise) through the closed loop (``kcpmpc.loop.closedloop.run``). The plant is reset with this
    function's generator, so its noise draws interleave with the excitation's: one seed gives
    the whole data set."""
    if n_episodes < 1 or steps < 1:
        raise ValueError(f"n_episodes and steps must be >= 1, got {n_episodes} and {steps}")
    if hold[0] < 1 or hold[1] < hold[0]:
        raise ValueError(f"hold must be (min, max) with 1 <= min <= max, got {hold}")
    box = [system.sample_lower if state_lower is None else state_lower,
           system.sample_upper if state_upper is None else state_upper]
    if box[0] is None or box[1] is None:
        raise ValueError(f"system {system.name!r} has no box of initial states (sample_lower, "
                         f"sample_upper): pass state_lower and state_upper")
    lo, hi = (np.asarray(b, dtype=float) for b in box)
    if lo.shape != (system.n_x,) or hi.shape != (system.n_x,) or np.any(lo > hi):
        raise ValueError(f"state box must be two vectors of {system.n_x} with lower <= upper")
    limit_lo, limit_hi = system.state_bounds()  # initial states within the declared limits
    lo, hi = np.clip(lo, limit_lo, limit_hi), np.clip(hi, limit_lo, limit_hi)
    the_plant: Plant = (SystemPlant(system, process_std=process_std, input_std=input_std)
                        if plant is None else plant)
    rng = np.random.default_rng(seed)
    controller = RandomInputs(system, rng, hold)
    data = Trajectories()
    for _ in range(n_episodes):
        data.append(*record_episode(controller, the_plant, system, rng.uniform(lo, hi), steps, rng))
    return data


FeedbackLaw = Callable[[np.ndarray, int], np.ndarray]


def collect_closed_loop(system: System, controller: FeedbackLaw, initial_states: Sequence[np.ndarray],
                        steps: int, seed: int = 0, process_std: Sequence[float] | None = None,
                        input_std: Sequence[float] | None = None,
                        plant: Optional[Plant] = None) -> Trajectories:
    """Run ``controller(x, k) -> u`` (``FeedbackInputs``) from each initial state on ``plant``
    (default a ``SystemPlant`` of the system with the given noise) through the closed loop and
    record it.

    This is the deployment-like data of Algorithm 1, line 3: the recorded input is the commanded
    one (clipped to the bounds), the noise acts on the plant only.
    """
    the_plant: Plant = (SystemPlant(system, process_std=process_std, input_std=input_std)
                        if plant is None else plant)
    rng = np.random.default_rng(seed)
    law = FeedbackInputs(system, controller)
    data = Trajectories()
    for x0 in initial_states:
        start = check_finite("initial state", x0, ndim=1, width=system.n_x)
        data.append(*record_episode(law, the_plant, system, start, steps, rng))
    return data
