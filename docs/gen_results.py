"""The results pages' figures, generated from the benchmarks' committed JSON.

A results page (``docs/results/*.md``) places ``<!-- results: NAME -->`` where the figures of
``benchmarks/results/NAME.json`` go; the docs build (``docs/hooks.py``) replaces the marker with
the tables this module renders, so a number on a results page is the number the benchmark wrote.
``tests/test_claims.py`` checks the figures quoted in prose against the same JSON.

Run it on its own to print one benchmark's tables: ``python docs/gen_results.py coverage``.
"""
from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path
from typing import Any, Iterator

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
MARKER = re.compile(r"^<!--\s*results:\s*([\w.-]+)\s*-->[ \t]*$", re.M)   # on a line of its own
MAX_ROWS = 60          # longer lists are summarised (the JSON holds them all)
MAX_DEPTH = 4          # deeper structures are flattened into dotted keys
SKIP = {"provenance", "git_head", "kcpmpc_uncommitted"}   # where it ran, not what it measured

__all__ = ["RESULTS", "MARKER", "benchmarks", "load", "leaves", "render", "render_page", "fmt"]


def benchmarks() -> list[str]:
    """The names of the committed benchmark summaries (``benchmarks/results/NAME.json``)."""
    return sorted(p.stem for p in RESULTS.glob("*.json") if not p.name.endswith(".runs.json"))


def load(name: str) -> Any:
    """One benchmark's committed summary."""
    return json.loads((RESULTS / f"{name}.json").read_text())


def leaves(obj: Any) -> Iterator[float]:
    """Every number in a JSON document (booleans excluded)."""
    if isinstance(obj, dict):
        for value in obj.values():
            yield from leaves(value)
    elif isinstance(obj, list):
        for value in obj:
            yield from leaves(value)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield float(obj)


def fmt(value: Any) -> str:
    """A JSON value as a table cell: floats to 4 significant digits, the rest as written."""
    if isinstance(value, bool) or value is None:
        return str(value).lower() if value is not None else ""
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e6):
            return f"{value:.3e}"
        return f"{value:.4g}"
    if isinstance(value, list):
        return ", ".join(fmt(v) for v in value)
    return str(value).replace("|", "\\|").replace("\n", " ")


def _scalar(value: Any) -> bool:
    return not isinstance(value, (dict, list)) or (
        isinstance(value, list) and len(value) <= MAX_ROWS and all(not isinstance(v, (dict, list)) for v in value))


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in SKIP}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _flat(obj: dict, prefix: str = "", depth: int = 0) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in obj.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and depth < MAX_DEPTH:
            out.update(_flat(value, name + ".", depth + 1))
        elif _scalar(value):
            out[name] = value
    return out


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _records(records: list[tuple[str, dict]], first: str) -> str:
    columns: list[str] = []
    flats = []
    for _, record in records[:MAX_ROWS]:
        flat = _flat(record)
        flats.append(flat)
        columns += [c for c in flat if c not in columns]
    rows = [[label] + [fmt(flat.get(c, "")) for c in columns] for (label, _), flat in zip(records, flats)]
    text = _table([first] + columns, rows)
    if len(records) > MAX_ROWS:
        text += f"\n\n({len(records) - MAX_ROWS} more records in the JSON.)"
    return text


def _render(obj: Any, title: str, level: int) -> list[str]:
    head = "#" * min(level, 6) + " " + title
    if _scalar(obj):
        return [f"{head}\n\n{fmt(obj)}"]
    if isinstance(obj, list):
        if all(isinstance(v, dict) for v in obj):
            return [head, _records([(str(i), v) for i, v in enumerate(obj)], "#")]
        return [head, _table(["#", "value"], [[str(i), fmt(v)] for i, v in enumerate(obj[:MAX_ROWS])])]
    scalars = {k: v for k, v in obj.items() if _scalar(v)}
    nested = {k: v for k, v in obj.items() if not _scalar(v)}
    parts = [head]
    if scalars:
        parts.append(_table(["key", "value"], [[str(k), fmt(v)] for k, v in scalars.items()]))
    if nested and all(isinstance(v, dict) for v in nested.values()) and (
            level >= MAX_DEPTH or len({c for v in nested.values() for c in _flat(v)}) <= 16):
        parts.append(_records([(str(k), v) for k, v in nested.items()], "key"))
    else:
        for key, value in nested.items():
            parts += _render(value, f"`{key}`", level + 1)
    return parts


def render(name: str, level: int = 2) -> str:
    """The tables of ``benchmarks/results/NAME.json`` as Markdown (its provenance left out)."""
    data = load(name)
    if isinstance(data, dict):
        command = (data.get("settings") or {}).get("command") if isinstance(data.get("settings"), dict) else None
    else:
        command = None
    intro = f"Generated from `benchmarks/results/{name}.json`, the benchmark's committed summary"
    intro += f" (written by `{command}`)." if command else "."
    parts = _render(_strip(data), f"Figures of `{name}.json`", level)
    return "\n\n".join([parts[0], intro] + parts[1:]) + "\n"


def render_page(markdown: str) -> str:
    """A page with every ``<!-- results: NAME -->`` marker replaced by NAME's tables."""
    return MARKER.sub(lambda m: render(m.group(1)), markdown)


if __name__ == "__main__":
    for arg in sys.argv[1:] or benchmarks():
        print(render(arg))
