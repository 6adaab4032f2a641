"""Pages generated at build time (mkdocs-gen-files runs this script; nothing is written to git).

- ``reference/api/<layer>.md``: the API reference of each layer of ``kcpmpc``, one section per
  public module (its ``__all__``), rendered by mkdocstrings from the docstrings.
- ``notebooks/<name>.ipynb``: the notebooks for mkdocs-jupyter, with their outputs when an executed
  copy exists in ``$KCPMPC_NOTEBOOKS_OUT`` (default ``/tmp/kcpmpc-notebooks``; written by
  ``KCPMPC_NOTEBOOKS_OUT=DIR python -m pytest -m slow tests/test_notebooks.py``), else as stored in
  git (without outputs). ``KCPMPC_DOCS_EXECUTED=1`` makes a missing executed copy an error (CI).
"""
from __future__ import annotations

import os
from pathlib import Path

import mkdocs_gen_files

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "kcpmpc"
LAYERS = ["core", "world", "perception", "loop", "models", "safety", "prediction", "planning", "control",
          "pipeline", "integrations", "app"]


def modules(folder: Path, prefix: str) -> list[str]:
    """The public modules under a layer, dotted, in file order (subpackages walked)."""
    found = []
    for path in sorted(folder.iterdir()):
        if path.name.startswith("_"):
            continue
        if path.is_dir() and (path / "__init__.py").is_file():
            found.append(prefix + path.name)
            found += modules(path, prefix + path.name + ".")
        elif path.suffix == ".py":
            found.append(prefix + path.stem)
    return found


for layer in LAYERS:
    page = f"reference/api/{layer}.md"
    with mkdocs_gen_files.open(page, "w") as f:
        f.write(f"# `kcpmpc.{layer}`\n\n")
        f.write(f"::: kcpmpc.{layer}\n    options:\n      members: false\n      show_root_heading: false\n\n")
        for name in modules(PACKAGE / layer, f"kcpmpc.{layer}."):
            f.write(f"::: {name}\n    options:\n      heading_level: 2\n\n")

executed = Path(os.environ.get("KCPMPC_NOTEBOOKS_OUT", "/tmp/kcpmpc-notebooks"))
require = os.environ.get("KCPMPC_DOCS_EXECUTED") == "1"
for notebook in sorted((ROOT / "notebooks").glob("*.ipynb")):
    source = executed / notebook.name
    if not source.is_file():
        if require:
            raise FileNotFoundError(f"{source}: no executed copy of {notebook.name} (KCPMPC_DOCS_EXECUTED=1)")
        source = notebook
    with mkdocs_gen_files.open(f"notebooks/{notebook.name}", "w") as f:
        f.write(source.read_text(encoding="utf-8"))

with mkdocs_gen_files.open("changelog.md", "w") as f:
    f.write((ROOT / "CHANGELOG.md").read_text(encoding="utf-8"))

for figure in sorted((ROOT / "benchmarks" / "results").glob("*.png")):
    with mkdocs_gen_files.open(f"img/{figure.name}", "wb") as f:
        f.write(figure.read_bytes())
