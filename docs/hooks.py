"""MkDocs hooks: the results pages' ``<!-- results: NAME -->`` markers become the tables of
``benchmarks/results/NAME.json`` (``docs/gen_results.py``)."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gen_results  # noqa: E402


def on_page_markdown(markdown: str, page, config, files) -> str:
    return gen_results.render_page(markdown)
