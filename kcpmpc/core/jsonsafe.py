"""JSON from untrusted files: size and nesting bounded before parsing, duplicate keys refused.

Python's ``json`` recurses once per nesting level, so a file of a million ``[`` ends in a
``RecursionError`` (or worse) inside the parser. ``nesting_depth`` measures the depth of the raw
text first, without parsing: string literals are blanked out, then the running count of open
brackets is a cumulative sum (numpy, linear time). Every reader of JSON files (scenarios, model
headers) calls ``loads`` with its own documented limits; each violation is a ``ValueError`` with
one line, which the reader prefixes with the file's name.

Result files go the other way: ``dumps`` writes floats rounded to ``RESULT_DIGITS`` significant
digits, the precision kcpmpc measures, so that a time of 97 steps of 0.1 s reads 9.7, not the
float noise 9.700000000000001.
"""
from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

__all__ = ["nesting_depth", "value_depth", "loads", "RESULT_DIGITS", "rounded", "dumps"]

#: significant digits of the floats in result files: 12 keep 0.1 us of a time under 1e5 s and
#: 1e-9 m of a distance under 1 km (finer than anything measured) and drop the last bits of
#: float arithmetic (the shortest repr of a rounded float is what is written)
RESULT_DIGITS = 12

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)


def nesting_depth(text: str | bytes) -> int:
    """Deepest bracket nesting of JSON text ([] and {} alike), strings ignored; 0 for a scalar."""
    raw = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else bytes(text)
    raw = _STRING.sub(b'""', raw)
    b = np.frombuffer(raw, dtype=np.uint8)
    opens = (b == ord("[")) | (b == ord("{"))
    closes = (b == ord("]")) | (b == ord("}"))
    if not opens.any():
        return 0
    return int(np.cumsum(opens.astype(np.int64) - closes.astype(np.int64)).max())


def value_depth(value: Any, limit: int) -> int:
    """Nesting depth of a parsed value (lists and dicts count one level each), computed without
    recursion; stops counting once ``limit`` is exceeded and returns ``limit + 1``."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, (list, tuple, dict)):
            if d > limit:
                return limit + 1
            deepest = max(deepest, d)
            stack.extend((c, d + 1) for c in (v.values() if isinstance(v, dict) else v))
    return deepest


def _no_duplicates(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {key!r} in one JSON object")
        out[key] = value
    return out


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a JSON number")


def loads(text: str | bytes, *, max_bytes: int, max_depth: int, allow_constants: bool = False) -> Any:
    """Parse JSON after checking its size (bytes) and nesting depth; a repeated key in one object
    is an error. NaN/Infinity literals become floats when ``allow_constants`` (so the field that
    holds them can name the problem), else they are an error. Raises ``ValueError`` (one line)."""
    size = len(text.encode("utf-8", "surrogatepass")) if isinstance(text, str) else len(text)
    if size > max_bytes:
        raise ValueError(f"{size} bytes, more than the limit of {max_bytes}")
    depth = nesting_depth(text)
    if depth > max_depth:
        raise ValueError(f"JSON nested {depth} levels deep, more than the limit of {max_depth}")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates,
                          parse_constant=float if allow_constants else _refuse_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:  # a depth the bracket count missed cannot happen; never a traceback
        raise ValueError("JSON nested too deeply") from None


def rounded(value: Any, digits: int = RESULT_DIGITS) -> Any:
    """``value`` with every float (Python or numpy, in dicts, lists, tuples and arrays) rounded to
    ``digits`` significant digits; numpy integers and bools become Python ones, non-finite floats
    are left as they are."""
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, digits) for v in value]
    if isinstance(value, np.ndarray):
        return rounded(value.tolist(), digits)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (float, np.floating)):
        x = float(value)
        return float(f"{x:.{digits}g}") if np.isfinite(x) else x
    return value


def dumps(obj: Any, digits: int = RESULT_DIGITS, **kwargs: Any) -> str:
    """JSON text of a result (``json.dumps`` with ``allow_nan=False``) with its floats
    ``rounded`` to ``digits`` significant digits."""
    return json.dumps(rounded(obj, digits), allow_nan=False, **kwargs)
