"""The module table (``docs/reference/modules.md``, moved there from the README) lists every module
of the package and nothing else.

The table is the one whose header starts with ``| module |``; its first column names modules in
backticks by their dotted path (``kcpmpc.qp``, or ``kcpmpc.control.qp`` once modules live in
subpackages; several per cell allowed). Modules are the package's ``.py`` files other than
``__init__`` and ``__main__``; a subpackage (a folder with an ``__init__.py``, such as a package
of obstacle kinds) may be listed by its own name. Folders without an ``__init__.py`` are data
(``kcpmpc/examples``) and are not walked."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "kcpmpc"
MODULE_TABLE = ROOT / "docs" / "reference" / "modules.md"


def package_modules(package: Path = PACKAGE) -> tuple:
    """(modules, subpackages): dotted names relative to the package, e.g. ``qp``,
    ``obstacles.wall``, and ``obstacles``."""
    modules, packages = set(), set()

    def walk(folder: Path, prefix: str) -> None:
        for path in sorted(folder.iterdir()):
            if path.is_dir() and (path / "__init__.py").is_file():
                packages.add(prefix + path.name)
                walk(path, prefix + path.name + ".")
            elif path.suffix == ".py" and path.stem not in ("__init__", "__main__"):
                modules.add(prefix + path.stem)

    walk(package, "")
    return modules, packages


def readme_modules(text: str) -> list:
    """The names in the first column of the module table, relative to ``kcpmpc``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if re.match(r"\|\s*module\s*\|", line))
    names = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        first = line.split("|")[1]
        for name in re.findall(r"`([^`]+)`", first):
            assert name.startswith("kcpmpc."), f"module table: {name!r} is not a kcpmpc module"
            names.append(name[len("kcpmpc."):].replace("/", "."))
    return names


def test_the_walk_finds_modules_and_subpackages_and_skips_data_folders(tmp_path):
    pkg = tmp_path / "kcpmpc"
    for rel in ("__init__.py", "__main__.py", "qp.py", "control/__init__.py", "control/mpc.py",
                "obstacles/__init__.py", "obstacles/wall.py", "examples/x.py"):
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text("")
    assert package_modules(pkg) == ({"qp", "control.mpc", "obstacles.wall"}, {"control", "obstacles"})


def test_the_table_parser_reads_the_first_column_only():
    text = ("intro `kcpmpc.cli`\n\n| module | what |\n| --- | --- |\n"
            "| `kcpmpc.qp` | uses `kcpmpc.mpc` |\n| `kcpmpc.atomic`, `kcpmpc.control.mpc` | |\n\nafter\n"
            "| `kcpmpc.later` | |\n")
    assert readme_modules(text) == ["qp", "atomic", "control.mpc"]


def test_readme_module_table_lists_every_module_and_only_modules():
    modules, packages = package_modules()
    listed = readme_modules(MODULE_TABLE.read_text(encoding="utf-8"))
    assert len(listed) == len(set(listed)), f"listed twice: {sorted(n for n in listed if listed.count(n) > 1)}"
    missing = sorted(modules - set(listed))
    assert not missing, f"modules missing from the module table ({MODULE_TABLE.name}): {missing}"
    unknown = sorted(set(listed) - modules - packages)
    assert not unknown, f"the module table ({MODULE_TABLE.name}) lists what is not a module: {unknown}"
