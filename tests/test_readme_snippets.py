"""The README's code blocks as written: every ``python`` block runs, and every ``kcpmpc ...``
command of a ``bash`` block is accepted by the command line's parser (parsed, not run). The
self-contained Python blocks of the docs pages in ``DOC_PAGES`` run too (slow tier: one trains
and calibrates the default model)."""
from __future__ import annotations

import functools
import re
import shlex
from pathlib import Path

import pytest

from kcpmpc.app import cli

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOC_PAGES = [ROOT / "docs" / "getting-started.md", ROOT / "docs" / "guide" / "safety.md"]
# pages whose commands parse with kcpmpc alone (robots.md's name the example plugin's robots)
COMMAND_PAGES = [ROOT / "docs" / name for name in ("getting-started.md", "cluster.md", "guide/cli.md",
                                                    "guide/irsim.md", "guide/physics.md", "guide/sensing.md",
                                                    "guide/prediction.md")]
BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)


def blocks(language: str, text: str = "") -> list:
    return [body for lang, body in BLOCK.findall(text or README.read_text(encoding="utf-8")) if lang == language]


def commands(text: str = "") -> list:
    """The ``kcpmpc`` invocations of the bash blocks (each part of ``a && b``), without comments."""
    found = []
    for body in blocks("bash", text):
        for line in body.splitlines():
            for part in line.split("&&"):
                words = shlex.split(part, comments=True)
                if words and words[0] == "kcpmpc":
                    found.append(words[1:])
    return found


@functools.lru_cache(maxsize=1)
def parser():
    """The command line's parser, built once (parsing does not change it)."""
    build = cli.build_parser
    return build()


def test_the_readme_has_python_and_command_line_blocks():
    assert blocks("python") and len(commands()) >= 4


@pytest.mark.parametrize("words", commands(), ids=lambda w: " ".join(w[:2]))
def test_a_readme_command_parses(words):
    args = parser().parse_args(words)
    assert args.command == words[0]


DOC_COMMANDS = [(page.name, words) for page in COMMAND_PAGES for words in commands(page.read_text(encoding="utf-8"))]


@pytest.mark.parametrize("page, words", DOC_COMMANDS, ids=[f"{p}-{' '.join(w[:2])}" for p, w in DOC_COMMANDS])
def test_a_docs_command_parses(page, words):
    args = parser().parse_args(words)
    assert args.command == words[0]


def test_the_command_check_fails_on_a_misspelled_option():
    words = commands("```bash\nkcpmpc run dynamic_sequence --confidnce 0.98  # typo\n```\n")
    assert words == [["run", "dynamic_sequence", "--confidnce", "0.98"]]
    with pytest.raises(Exception, match="confidnce"):
        parser().parse_args(words[0])


@pytest.mark.parametrize("index", range(len(blocks("python"))))
def test_a_readme_python_block_runs(index, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = blocks("python")[index]
    exec(compile(code, f"README.md python block {index}", "exec"), {"__name__": "__readme__"})


DOC_BLOCKS = [(page, i) for page in DOC_PAGES for i in range(len(blocks("python", page.read_text(encoding="utf-8"))))]


@pytest.mark.slow
@pytest.mark.parametrize("page, index", DOC_BLOCKS, ids=[f"{p.stem}-{i}" for p, i in DOC_BLOCKS])
def test_a_docs_python_block_runs(page, index, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = blocks("python", page.read_text(encoding="utf-8"))[index]
    exec(compile(code, f"{page.name} python block {index}", "exec"), {"__name__": "__docs__"})
