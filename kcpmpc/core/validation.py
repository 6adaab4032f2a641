"""Input validation shared by every module: one function per kind of value, one message style.

Every check raises ``ValueError`` with one line of the form ``"<name>: must be <what>, got <value>"``
(or ``"<name>: needs ..."``; the value shortened as it would read in a JSON file), the style of
the scenario-file messages, so the command line can print it and exit with status 2. ``name`` is
what the user wrote: a parameter (``"dt"``) or a path into a file (``"obstacles[2].radius"``). Checks return the value converted (a float, an int, a float array),
in the spirit of scikit-learn's ``check_scalar`` / ``check_array`` / ``check_is_fitted``.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
from typing import Any, Iterable, Literal, Optional, Sequence, Tuple, Union, overload

import numpy as np

__all__ = ["show", "did_you_mean", "one_line", "format_number", "is_number", "check_number",
           "check_choice", "check_array", "check_vector", "check_point", "check_points",
           "check_is_fitted", "check_model_fits", "NotFittedError", "available_memory", "check_memory",
           "MPC_OPTIONS", "check_mpc_options", "check_terminal", "bounded", "check_fields"]

_SHOW_CHARS = 60


class NotFittedError(ValueError, AttributeError):
    """An estimator used before ``fit``: a ``ValueError`` and an ``AttributeError``, as
    scikit-learn's ``NotFittedError`` (defined here so that importing ``kcpmpc.core``, and so the
    command line's parser, does not import scikit-learn)."""


def show(value: Any) -> str:
    """``value`` as it would read in a JSON file, shortened for a one-line error message (an
    integer too long to print in full is described by its number of digits)."""
    if isinstance(value, int) and value.bit_length() > 200:
        return f"an integer of about {int(value.bit_length() * math.log10(2)) + 1} digits"
    try:
        text = json.dumps(value.tolist() if isinstance(value, (np.ndarray, np.generic)) else value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= _SHOW_CHARS else text[:_SHOW_CHARS - 3] + "..."


def did_you_mean(value: Any, choices: Iterable[Any]) -> str:
    """`` (did you mean 'x'?)`` with the closest of ``choices`` to ``value`` (difflib's ratio),
    or an empty string when none is close; the hint every "unknown name" message ends with."""
    close = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def one_line(text: str) -> str:
    """``text`` with every run of whitespace (newlines included) as one space: a message that stays
    one line whatever a file name or a value holds."""
    return " ".join(str(text).split())


def format_number(x: float) -> str:
    """``x`` as short as ``:g`` prints it when that reads back as the same float, else in full
    (``repr``): 0.98 is "0.98", 0.9999999999999999 is not "1"."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


def is_number(value: Any) -> bool:
    """A real number (Python or numpy), but not a bool and not a string."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _bounds_text(greater_than, at_least, less_than, at_most) -> str:
    parts = []
    if greater_than is not None:
        parts.append(f"> {greater_than:g}")
    if at_least is not None:
        parts.append(f">= {at_least:g}")
    if less_than is not None:
        parts.append(f"< {less_than:g}")
    if at_most is not None:
        parts.append(f"<= {at_most:g}")
    return " and ".join(parts)


@overload
def check_number(name: str, value: Any, *, greater_than: Optional[float] = None,
                 at_least: Optional[float] = None, less_than: Optional[float] = None,
                 at_most: Optional[float] = None, integer: Literal[True],
                 finite: bool = True) -> int: ...


@overload
def check_number(name: str, value: Any, *, greater_than: Optional[float] = None,
                 at_least: Optional[float] = None, less_than: Optional[float] = None,
                 at_most: Optional[float] = None, integer: Literal[False] = False,
                 finite: bool = True) -> float: ...


@overload
def check_number(name: str, value: Any, *, greater_than: Optional[float] = None,
                 at_least: Optional[float] = None, less_than: Optional[float] = None,
                 at_most: Optional[float] = None, integer: bool = False,
                 finite: bool = True) -> Union[float, int]: ...


def check_number(name: str, value: Any, *, greater_than: Optional[float] = None,
                 at_least: Optional[float] = None, less_than: Optional[float] = None,
                 at_most: Optional[float] = None, integer: bool = False,
                 finite: bool = True) -> Union[float, int]:
    """A real number (not a bool, not a string) within the given bounds, as a float (an int with
    ``integer``, which accepts only integral types: ``3`` but not ``3.0``).

    ``greater_than``/``less_than`` are strict bounds, ``at_least``/``at_most`` inclusive ones.
    ``finite=False`` lets +-inf through (NaN never passes); bounds still apply. The message says
    what is wrong: ``"must be a number"`` (``"a positive integer"``...), ``"must be finite"``, or
    the bounds (``"must be > 0 and < 1"``).
    """
    bounds = _bounds_text(greater_than, at_least, less_than, at_most)
    if integer:
        positive = (greater_than == 0 or at_least == 1) and bounds.count(" and ") == 0
        kind = "a positive integer" if positive else "an integer"
        if not (is_number(value) and isinstance(value, numbers.Integral)):
            raise ValueError(f"{name}: must be {kind}, got {show(value)}")
    elif not is_number(value):
        raise ValueError(f"{name}: must be a number, got {show(value)}")
    try:
        x = float(value)
    except OverflowError:  # an integer beyond the float range
        raise ValueError(f"{name}: must be finite (within +-1.8e308), got {show(value)}") from None
    if math.isnan(x) or (finite and not math.isfinite(x)):
        raise ValueError(f"{name}: must be finite, got {show(value)}")
    if ((greater_than is not None and not x > greater_than)
            or (at_least is not None and not x >= at_least)
            or (less_than is not None and not x < less_than)
            or (at_most is not None and not x <= at_most)):
        wanted = kind if integer and positive else bounds
        raise ValueError(f"{name}: must be {wanted}, got {show(value)}")
    return int(value) if integer else x


def bounded(default: Any, **bounds: Any) -> Any:
    """A dataclass field of a settings object with its ``check_number`` bounds (``greater_than``,
    ``at_least``, ``less_than``, ``at_most``, ``integer``) kept beside it, for ``check_fields``."""
    return dataclasses.field(default=default, metadata={"bounds": bounds})


def check_fields(prefix: str, settings: Any) -> None:
    """Check every ``bounded`` field of the dataclass instance ``settings`` by ``check_number``,
    named ``prefix.field`` in the message (the one check of every settings dataclass)."""
    for f in dataclasses.fields(settings):
        if "bounds" in f.metadata:
            check_number(f"{prefix}.{f.name}", getattr(settings, f.name), **f.metadata["bounds"])


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> Any:
    """One of ``choices`` (compared with ``==``); the message lists them."""
    options = list(choices)
    if not any(type(value) is type(c) and value == c for c in options):
        listed = ", ".join(show(c) for c in options)
        raise ValueError(f"{name}: must be one of {listed}, got {show(value)}")
    return value


def check_array(name: str, value: Any, *, ndim: Optional[int] = None, width: Optional[int] = None,
                shape: Optional[Sequence[int]] = None, allow_empty: bool = False,
                finite: bool = True) -> np.ndarray:
    """A float array (``check_array``-style) of the expected rank ``ndim``, last-axis size
    ``width`` or exact ``shape``, non-empty unless ``allow_empty``, finite unless ``finite=False``
    (NaN never passes)."""
    if value is None or isinstance(value, (bool, np.bool_, str, bytes, dict)):
        raise ValueError(f"{name}: must be an array of numbers, got {show(value)}")
    try:
        a = np.asarray(value, dtype=float)
    except OverflowError:  # an integer beyond a float
        raise ValueError(f"{name}: must be finite (within +-1.8e308), got an integer too big for a float") from None
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an array of numbers, got {show(value)}") from None
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name}: must be {ndim}-dimensional, got shape {a.shape}")
    if width is not None and (a.ndim == 0 or a.shape[-1] != width):
        raise ValueError(f"{name}: must have {width} columns, got shape {a.shape}")
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name}: must have shape {tuple(shape)}, got shape {a.shape}")
    if a.size == 0 and not allow_empty:
        raise ValueError(f"{name}: must not be empty")
    if not np.isfinite(a).all() and (finite or np.isnan(a).any()):
        raise ValueError(f"{name}: must be finite (it contains NaN or infinite values)")
    return a


def _finite_floats(value: Any, shape: Tuple[Optional[int], ...]) -> bool:
    """Whether ``value`` is already what a check returns: a float array (or a tuple of floats) of
    ``shape`` (None: any length), all finite (the fast path; anything else is checked entry by
    entry, so a message names the entry)."""
    if isinstance(value, tuple) and len(shape) == 1:
        return len(value) == shape[0] and all(type(v) is float and math.isfinite(v) for v in value)
    return (isinstance(value, np.ndarray) and value.dtype.kind == "f" and value.ndim == len(shape)
            and all(k is None or k == m for k, m in zip(shape, value.shape)) and bool(np.isfinite(value).all()))


def check_vector(name: str, value: Any, n: int, what: str = "") -> np.ndarray:
    """A list (or 1-D array) of exactly ``n`` finite numbers, as a float array; ``what`` explains
    ``n`` (for example ``" (unicycle state)"``). Each entry is checked with ``check_number``, so a
    message names the entry (``"x0[2]: must be a number, got null"``)."""
    if _finite_floats(value, (n,)):
        return np.array(value, dtype=float)
    if isinstance(value, np.ndarray) and value.ndim == 1:
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name}: must be a list of {n} numbers{what}, got {show(value)}")
    if len(value) != n:
        raise ValueError(f"{name}: needs {n} numbers{what}, got {len(value)}")
    return np.array([check_number(f"{name}[{i}]", v) for i, v in enumerate(value)], dtype=float)


def check_point(name: str, value: Any) -> np.ndarray:
    """A point [x, y] of finite numbers, as a (2,) float array."""
    return check_vector(name, value, 2)


def check_points(name: str, value: Any, min_count: int = 1) -> np.ndarray:
    """A list of at least ``min_count`` points [x, y], as a (K, 2) float array."""
    if _finite_floats(value, (None, 2)) and len(value) >= min_count:
        return np.array(value, dtype=float)
    if isinstance(value, np.ndarray) and value.ndim == 2:
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{name}: must be a list of [x, y] points, got {show(value)}")
    if len(value) < min_count:
        raise ValueError(f"{name}: needs at least {min_count} point{'s' * (min_count != 1)}, "
                         f"got {len(value)}")
    return np.array([check_point(f"{name}[{i}]", p) for i, p in enumerate(value)],
                    dtype=float).reshape(-1, 2)


def check_is_fitted(estimator: Any, attributes: Union[str, Sequence[str], None] = None,
                    name: str = "model") -> None:
    """Raise ``NotFittedError`` (a ``ValueError``) unless ``estimator`` is fitted.

    As scikit-learn's ``check_is_fitted``: fitted means it has every attribute in ``attributes``
    or, when none are given, at least one public attribute ending in ``"_"`` (set by ``fit``).
    """
    if isinstance(attributes, str):
        attributes = [attributes]
    if attributes is not None:
        fitted = all(hasattr(estimator, a) for a in attributes)
    else:
        fitted = any(k.endswith("_") and not k.startswith("_") for k in getattr(estimator, "__dict__", {}))
    if not fitted:
        raise NotFittedError(f"{name}: not fitted (an unfitted {type(estimator).__name__}); "
                             "call fit first")


def check_model_fits(model: Any, system: Any, source: str = "the model") -> None:
    """A model (``n_x_``, ``n_u_``) of the system's state and input sizes, else ``ValueError``
    naming ``source`` (a file, or "the model") and both sizes."""
    if (model.n_x_, model.n_u_) != (system.n_x, system.n_u):
        raise ValueError(f"{source}: a model of {model.n_x_} states and {model.n_u_} inputs, the "
                         f"system {system.name} has {system.n_x} and {system.n_u}")


def available_memory() -> Optional[int]:
    """Bytes of memory this machine can give a new allocation: ``MemAvailable`` of
    ``/proc/meminfo`` (Linux), else the physical memory (``sysconf``), else None (unknown)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import os
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(name: str, needed: float, what: str) -> None:
    """Refuse work whose memory estimate ``needed`` (bytes) exceeds what the machine has
    available (``available_memory``): one line naming the setting ``name`` and ``what`` needs it."""
    have = available_memory()
    if have is not None and needed > have:
        raise ValueError(f"{name}: {what} needs about {needed / 2**30:.3g} GiB of memory, this "
                         f"machine has {have / 2**30:.3g} GiB available")


#: the MPC settings a scenario file (``"mpc"``), the command line (``--mpc``) and a system
#: (``System.mpc_defaults``) may set, with what each must be: the horizon an integer >= 1,
#: ``length_scale`` (metres) a number > 0, the weights numbers >= 0 (``input_weight``,
#: ``rate_weight`` and ``proximal_weight`` also one per input)
MPC_OPTIONS = ("horizon", "position_weight", "terminal_weight", "input_weight", "rate_weight",
               "proximal_weight", "length_scale", "terminal")
_PER_INPUT = ("input_weight", "rate_weight", "proximal_weight")


def _mpc_option(name: str, key: str, value: Any) -> Any:
    if key == "terminal":
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{name}: must be true or false, got {show(value)}")
        return bool(value)
    if key == "horizon":
        return check_number(name, value, integer=True, at_least=1)
    if key == "length_scale":
        return check_number(name, value, greater_than=0)
    if key in _PER_INPUT and isinstance(value, (list, tuple, np.ndarray)):
        values = np.asarray(value).ravel().tolist() if isinstance(value, np.ndarray) else list(value)
        if not values:
            raise ValueError(f"{name}: must be a number >= 0 or one per input, got {show(value)}")
        return [check_number(f"{name}[{i}]", v, at_least=0) for i, v in enumerate(values)]
    return check_number(name, value, at_least=0)


def check_terminal(name: str, stop: np.ndarray, lower: np.ndarray, upper: np.ndarray, step: np.ndarray,
                   horizon: int, inputs: Sequence[str]) -> np.ndarray:
    """The MPC's terminal input ``stop`` (the plan's last input, ``MPCSettings.terminal``) checked
    against the input bounds [``lower``, ``upper``] and the largest change of each input per
    step ``step`` (inf: none): within the bounds, and reachable from every input within them in
    ``horizon`` (at least 2) steps (horizon * step_i >= the larger of upper_i - stop_i, stop_i - lower_i), so
    the rate limits never make a plan that ends at it infeasible; else ``ValueError`` naming the
    input (``inputs`` its names) and the horizon it needs."""
    if horizon < 2:
        raise ValueError(f"{name}: a horizon of {horizon} step would hold the robot at rest (its only "
                         f"planned input is the stop input); set terminal false or a longer horizon")
    stop = np.asarray(stop, dtype=float)
    lower, upper, step = (np.asarray(a, dtype=float) for a in (lower, upper, step))
    for i, label in enumerate(inputs):
        if not lower[i] <= stop[i] <= upper[i]:
            raise ValueError(f"{name}: the stop input {label} = {stop[i]:g} is outside its bounds "
                             f"[{lower[i]:g}, {upper[i]:g}]")
        far = max(upper[i] - stop[i], stop[i] - lower[i])
        if horizon * step[i] < far:
            raise ValueError(f"{name}: the stop input {label} = {stop[i]:g} is not reachable within the "
                             f"horizon of {horizon} steps at its rate limit ({step[i]:g} per step; "
                             f"needs a horizon of {math.ceil(far / step[i])}); set terminal false "
                             f"or a longer horizon")
    return stop


def check_mpc_options(name: str, options: Any) -> dict:
    """The MPC settings of ``MPC_OPTIONS`` in ``options`` (a dict), each checked (``"<name>.<key>:
    must be ..."``; an unknown key names the known ones, with a did-you-mean), as a new dict.
    ``name`` "" gives messages that start with the key."""
    where = f"{name}." if name else ""
    if not isinstance(options, dict):
        raise ValueError(f"{name or 'mpc'}: must be an object of MPC settings, got {show(options)}")
    out = {}
    for key, value in options.items():
        if key not in MPC_OPTIONS:
            raise ValueError(f"{where}{key}: unknown MPC setting{did_you_mean(key, MPC_OPTIONS)}; "
                             f"known: {', '.join(MPC_OPTIONS)}")
        out[key] = _mpc_option(f"{where}{key}", key, value)
    return out
