"""JSON from untrusted files: size and nesting bounded before parsing, duplicate keys refused.

Python's ``json`` recurses once per nesting level, so a file of a million ``[`` ends in a
``RecursionError`` (or worse) inside the parser. ``nesting_depth`` measures the depth of the raw
text first, without parsing: string literals are blanked out, then the running count of open
brackets is a cumulative sum (numpy, linear time). Every reader of JSON files (scenarios, model
headers) calls ``loads`` with its own documented limits; each violation is a ``ValueError`` with
one line, which the reader prefixes with the file's name.
"""
from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

__all__ = ["nesting_depth", "value_depth", "loads"]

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
