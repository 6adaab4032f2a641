"""Claims that cannot drift: the figures quoted in the README and on the results pages are the
committed benchmark JSON's (``tests/claims.py`` defines the markup and the match), every committed
summary has a results page, and the checker itself fails on a figure its JSON does not hold."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from claims import RESULTS, TAG, figures, json_numbers, matches, parse_figure, unsupported

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs" / "results").glob("*.md"))
README = ROOT / "README.md"


@pytest.mark.parametrize("page", [README] + PAGES, ids=lambda p: p.name if p != README else "README")
def test_every_quoted_figure_comes_from_its_json(page):
    bad = unsupported(page.read_text(encoding="utf-8"))
    assert not bad, f"{page.relative_to(ROOT)}: figures that no named JSON holds: {bad}"


def test_every_committed_summary_has_a_results_page():
    named = {m for p in PAGES for m in re.findall(r"^<!--\s*results:\s*([\w.-]+)\s*-->\s*$", p.read_text(), re.M)}
    summaries = {p.stem for p in RESULTS.glob("*.json") if not p.name.endswith(".runs.json")}
    assert summaries - named == set(), f"benchmark summaries without a results page: {sorted(summaries - named)}"
    assert named - summaries == set(), f"results pages naming no committed JSON: {sorted(named - summaries)}"


def test_the_readme_quotes_figures_and_names_their_sources():
    text = README.read_text(encoding="utf-8")
    assert re.search(r"<!--\s*source:", text), "the README's results carry no source tag"
    assert len(list(figures(text))) >= 10, "the README's results table quotes fewer than 10 figures"


# -- the test of the test --------------------------------------------------------------------------
@pytest.fixture
def results(tmp_path):
    (tmp_path / "bench.json").write_text(json.dumps(
        {"qp": {"median_ms": 0.2179184998, "p99_ms": 0.6918}, "coverage": 0.978866, "n": 3123,
         "rows": [{"t_s": 7.8500000000000005}]}))
    return tmp_path


def test_the_checker_accepts_figures_of_the_json_at_their_precision(results):
    page = ("<!-- source: bench -->\nDAQP: 0.218 ms median, 0.692 ms p99, coverage 97.9 % (0.97887),"
            " 7.85 s to the goal, 7.9 s rounded, 2.18e-4 s; 3123 steps and `--confidence 0.98` are no figures.")
    assert unsupported(page, results) == []


@pytest.mark.parametrize("wrong", ["0.219 ms", "0.8 ms", "98.0 %", "7.84 s", "2.2e-3 s", "-0.218"])
def test_the_checker_fails_when_a_quoted_figure_differs_from_its_json(results, wrong):
    page = f"<!-- source: bench -->\nDAQP: 0.218 ms median; here {wrong}.\n"
    bad = unsupported(page, results)
    assert bad == [f"line 2: {wrong.split()[0]}" + ("%" if "%" in wrong else "")], bad


def test_the_checker_reads_the_part_of_a_json_a_tag_names(results):
    assert unsupported("<!-- source: bench:qp --> 0.218 ms; 0.692 ms", results) == []
    assert unsupported("<!-- source: bench:rows.0 --> 0.218 ms, 7.85 s", results) == ["line 1: 0.218"]
    with pytest.raises(KeyError, match="no 'nope'"):
        unsupported("<!-- source: bench:nope --> 1.5 s", results)


def test_the_checker_fails_on_figures_without_a_source_and_exempts_measured_blocks(results):
    assert unsupported("It took 6.7 s.", results) == ["line 1: 6.7 (no source tag)"]
    assert unsupported("A tag in code, `<!-- measured: x -->`, is none: 6.7 s.", results) == [
        "line 1: 6.7 (no source tag)"]
    assert unsupported("<!-- measured: kcpmpc demo -->\nIt took 6.7 s.\n<!-- /measured -->", results) == []
    with pytest.raises(ValueError, match="without its command"):
        unsupported("<!-- measured: -->\nIt took 6.7 s.\n<!-- /measured -->", results)
    with pytest.raises(FileNotFoundError):
        unsupported("<!-- source: missing -->\n1.5 s", results)


def _sources_at(text: str, line: int) -> list:
    """The source names in force on a line of a page (the last source tag at or before it)."""
    tags = [(text.count("\n", 0, m.start()) + 1, m.group(2).split()) for m in TAG.finditer(text)
            if m.group(1) == "source"]
    return [names for at, names in tags if at <= line][-1]


def test_every_figure_of_the_readme_is_caught_when_changed():
    """Each figure of the README's results table, changed to a value that none of its source's
    numbers rounds to, is reported (so no figure is accepted whatever it says)."""
    text = README.read_text(encoding="utf-8")
    assert unsupported(text) == []
    start = text.index("<!-- source:")
    checked = 0
    for fig in figures(text[start:]):
        line = text.count("\n", 0, start) + fig.line
        numbers = json_numbers(_sources_at(text, line))
        digits = fig.text.rstrip("%")
        for step in range(1, 10):
            changed = digits[:-1] + str((int(digits[-1]) + step) % 10)
            if not matches(parse_figure(changed, fig.text.endswith("%")), numbers):
                break
        lines = text.split("\n")
        lines[line - 1] = lines[line - 1].replace(digits, changed, 1)
        bad = unsupported("\n".join(lines))
        assert any(b.startswith(f"line {line}: {changed}") for b in bad), (fig, changed, bad)
        checked += 1
    assert checked >= 10


def test_the_generated_tables_hold_the_json_numbers():
    """The results pages' tables (docs/gen_results.py) render every committed summary, with its
    numbers as written to 4 significant digits."""
    import sys
    sys.path.insert(0, str(ROOT / "docs"))
    import gen_results

    for name in gen_results.benchmarks():
        assert gen_results.render(name).startswith(f"## Figures of `{name}.json`")
    timing = json.loads((RESULTS / "timing.json").read_text())
    table = gen_results.render("timing")
    assert f"| {timing['qp']['median_ms']:.4g} |" in table
    page = gen_results.render_page("intro\n\n<!-- results: dense -->\n\nquoted: `<!-- results: NAME -->`\n")
    assert page.startswith("intro\n\n## Figures of `dense.json`") and page.endswith("quoted: `<!-- results: NAME -->`\n")
    assert "git_head" not in table and "provenance" not in table
