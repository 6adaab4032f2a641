"""Figures quoted in the README and the results pages, checked against the committed benchmark JSON.

The markup (HTML comments, invisible on GitHub and in the site):

- ``<!-- results: NAME -->`` (results pages): the build puts the tables of
  ``benchmarks/results/NAME.json`` there; every figure quoted elsewhere on the page must be one of
  that JSON's numbers.
- ``<!-- source: NAME [NAME ...] -->``: the figures after it (to the next tag) come from these
  JSON files; ``NAME:key.key`` names the part of one under those keys (list items by index), as a
  table row's first cell does for the figures of its row.
- ``<!-- measured: COMMAND -->`` ... ``<!-- /measured -->``: figures measured by COMMAND and not
  stored in a committed JSON (a run of the command line, an earlier run of a benchmark, a time
  taken by hand); they are exempt, and the command is named.

A *figure* is a decimal number (``0.218``, ``3e-7``) or a percentage (``98 %``) in prose; integers
(counts, settings), code spans, code blocks, links' targets and comments are not figures. A figure
matches a JSON number x if it equals x times 1, 100 (a percentage), 1000 or 1/1000 (a unit
change) rounded to the figure's own precision.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, Iterator, List, Sequence

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
SCALES = (1.0, 100.0, 1000.0, 1e-3)

TAG = re.compile(r"<!--\s*(results|source|measured|/measured)\s*:?\s*(.*?)\s*-->", re.S)
FENCE = re.compile(r"^```.*?^```", re.S | re.M)
CODE = re.compile(r"`[^`\n]*`")
LINK_TARGET = re.compile(r"\]\([^)]*\)")
FIGURE = re.compile(r"(?<![\w.\-/])(-?\d+(?:\.\d+)?(?:e-?\d+)?)(\s?%)?(?![\w.]*\d)")


@dataclass(frozen=True)
class Figure:
    text: str
    value: float
    tolerance: float
    line: int


def parse_figure(text: str, percent: bool) -> "Figure | None":
    """A quoted number with the half-unit of its last digit, or None for an integer."""
    mantissa, _, exponent = text.partition("e")
    if "." not in mantissa and not exponent and not percent:
        return None
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    scale = 10.0 ** (int(exponent) if exponent else 0)
    return Figure(text + ("%" if percent else ""), float(text), 0.5 * 10.0 ** -decimals * scale * (1 + 1e-9), 0)


def json_numbers(names: Iterable[str], results: Path = RESULTS) -> List[float]:
    """Every number of the named benchmark summaries: ``NAME`` for a whole file, ``NAME:a.b.0``
    for the part under keys (and list indices) a, b, 0."""
    out: List[float] = []

    def walk(obj) -> None:
        if isinstance(obj, dict):
            for v in obj.values():
                walk(v)
        elif isinstance(obj, list):
            for v in obj:
                walk(v)
        elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
            out.append(float(obj))

    for source in names:
        name, _, keys = source.partition(":")
        path = results / f"{name}.json"
        if not path.is_file():
            raise FileNotFoundError(f"claims: {path} named by a tag does not exist")
        part = json.loads(path.read_text())
        for key in filter(None, keys.split(".")):
            try:
                part = part[int(key)] if isinstance(part, list) else part[key]
            except (KeyError, IndexError, ValueError):
                raise KeyError(f"claims: {source}: no {key!r} in {path.name}") from None
        walk(part)
    return out


def matches(figure: Figure, numbers: Sequence[float]) -> bool:
    return any(abs(x * k - figure.value) <= figure.tolerance for x in numbers for k in SCALES)


def _blank(match: "re.Match[str]") -> str:
    return re.sub(r"[^\n]", " ", match.group(0))


def figures(text: str) -> Iterator[Figure]:
    """The figures of a Markdown text outside code, link targets and comments."""
    text = FENCE.sub(_blank, text)
    text = TAG.sub(_blank, text)
    text = re.sub(r"<!--.*?-->", _blank, text, flags=re.S)
    text = CODE.sub(_blank, text)
    text = LINK_TARGET.sub(_blank, text)
    for m in FIGURE.finditer(text):
        fig = parse_figure(m.group(1), bool(m.group(2)))
        if fig is not None:
            yield Figure(fig.text, fig.value, fig.tolerance, text.count("\n", 0, m.start()) + 1)


@dataclass
class Segment:
    sources: tuple
    measured: "str | None"
    text: str
    first_line: int


def segments(markdown: str, page_sources: Sequence[str] = ()) -> List[Segment]:
    """The text cut at the tags, each piece with its sources and whether it is a measured block."""
    out: List[Segment] = []
    sources: tuple = tuple(page_sources)
    measured = None
    pos = 0
    for m in TAG.finditer(markdown):
        out.append(Segment(sources, measured, markdown[pos:m.start()], markdown.count("\n", 0, pos) + 1))
        kind, arg = m.group(1), m.group(2).strip()
        if kind == "source":
            sources = tuple(arg.split())
        elif kind == "measured":
            if not arg:
                raise ValueError(f"claims: a measured tag without its command (line {markdown.count(chr(10), 0, m.start()) + 1})")
            measured = arg
        elif kind == "/measured":
            measured = None
        pos = m.end()
    out.append(Segment(sources, measured, markdown[pos:], markdown.count("\n", 0, pos) + 1))
    return out


def unsupported(markdown: str, results: Path = RESULTS) -> List[str]:
    """The figures of a page that no named JSON holds: ``line N: FIGURE`` each (empty when all check).

    A page's ``results`` tags are its sources everywhere on it; ``source`` tags override them for
    the text after them; ``measured`` blocks are exempt.
    """
    markdown = CODE.sub(_blank, FENCE.sub(_blank, markdown))   # a tag quoted in code is no tag
    page_sources = [m.group(2).strip() for m in TAG.finditer(markdown) if m.group(1) == "results"]
    cache: Dict[tuple, List[float]] = {}
    bad = []
    for seg in segments(markdown, page_sources):
        if seg.measured is not None:
            continue
        if seg.sources not in cache:
            cache[seg.sources] = json_numbers(seg.sources, results)
        for fig in figures(seg.text):
            if not matches(fig, cache[seg.sources]):
                where = seg.first_line + fig.line - 1
                bad.append(f"line {where}: {fig.text}" + ("" if seg.sources else " (no source tag)"))
    return bad
