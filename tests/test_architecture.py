"""The layering contract of docs/architecture.md that import-linter does not see: no private names
across modules, no reads of another object's private attributes, a public surface per layer."""
import ast
import importlib
import re
from pathlib import Path

import pytest

import kcpmpc

PACKAGE = Path(kcpmpc.__file__).parent
MODULES = sorted(p for p in PACKAGE.rglob("*.py") if "examples" not in p.relative_to(PACKAGE).parts)
LAYERS = sorted(p.parent.name for p in PACKAGE.glob("*/__init__.py"))
#: a line that reads a third-party library's private attribute says so (and names the test that
#: fails when the library changes it)
THIRD_PARTY = re.compile(r"#.*third-party private")


def _name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def test_the_package_is_layered():
    """Every module but the package's own entry points lives in a layer."""
    loose = [p.name for p in PACKAGE.glob("*.py") if p.name not in ("__init__.py", "__main__.py")]
    assert loose == [] and len(LAYERS) >= 8, (loose, LAYERS)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: _name(p))
def test_no_private_names_cross_modules(path):
    """``from .x import _y`` (or kcpmpc.x) is refused: a name used by another module is public."""
    bad = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("kcpmpc")):
            bad += [f"line {node.lineno}: {a.name}" for a in node.names if _private(a.name)]
    assert bad == []


@pytest.mark.parametrize("path", MODULES, ids=lambda p: _name(p))
def test_no_reads_of_other_objects_private_attributes(path):
    """``other._x`` only on ``self`` or ``cls``; a third-party private attribute only on a line that
    says so."""
    lines = path.read_text().splitlines()
    bad = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            owner = node.value
            if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
                continue
            if isinstance(owner, ast.Call) and getattr(owner.func, "id", None) == "super":
                continue
            if THIRD_PARTY.search(lines[node.lineno - 1]):
                continue
            bad.append(f"line {node.lineno}: {ast.unparse(node)}")
    assert bad == []


@pytest.mark.parametrize("layer", LAYERS)
def test_each_layer_exports_its_modules_public_names(layer):
    """A layer's surface (``__all__``) is what its modules export: each module's public name is the
    same object from the layer, and the layer exports nothing that no module of it defines. The
    application layer, which no other layer imports, exports nothing."""
    surface = importlib.import_module(f"kcpmpc.{layer}")
    assert surface.__doc__ and surface.__doc__.strip()
    exported = {}
    # the layer's modules and its subpackages' surfaces (a package of obstacle kinds)
    parts = [p for p in (PACKAGE / layer).glob("*.py") if p.name != "__init__.py"]
    parts += sorted((PACKAGE / layer).glob("*/__init__.py"))
    for path in sorted(parts):
        mod = importlib.import_module(_name(path))
        for name in getattr(mod, "__all__", []):
            exported.setdefault(name, getattr(mod, name))
    names = list(surface.__all__)
    assert len(names) == len(set(names))
    if layer == "app":
        assert names == []
        return
    missing = sorted(n for n, obj in exported.items() if getattr(surface, n, None) is not obj)
    assert missing == [] and set(names) == set(exported), (missing, set(names) ^ set(exported))
