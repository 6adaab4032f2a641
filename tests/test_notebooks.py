"""The notebooks in ``notebooks/`` run top to bottom, and are stored without outputs.

Each notebook is executed with nbclient in a copy under a temporary directory (the kernel's working
directory too), so nothing is written back into the repository. The kernel inherits the
environment, hence the session's ``KCPMPC_CACHE`` of ``conftest.py``: the default models that one
notebook trains are reused by the next ones and never leave the test session. With
``$KCPMPC_NOTEBOOKS_OUT`` set, each executed notebook is also written there (the documentation
site renders those copies: ``docs/gen_pages.py``); the repository's notebooks stay without outputs.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
EXPECTED = ["01_learning_the_lift", "02_conformal_calibration", "03_safe_navigation", "04_timing",
            "05_your_own_robot", "06_from_scan_to_action"]
KERNEL = "python3"
CELL_TIMEOUT = 300  # seconds per cell


def _resolves_to_this_python(argv0: str) -> bool:
    """True if a kernelspec's argv[0] starts this interpreter: jupyter_client replaces a bare
    ``python``/``python3``/``pythonX.Y`` by ``sys.executable``; anything else must be this file."""
    bare = {"python", f"python{sys.version_info[0]}", "python%d.%d" % sys.version_info[:2]}
    if argv0 in bare:
        return True
    found = shutil.which(argv0) or argv0
    return os.path.realpath(found) == os.path.realpath(sys.executable)


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """Make sure the ``python3`` kernel runs this interpreter (the one with kcpmpc installed).

    ipykernel installs its kernelspec into the environment; if the spec found first points at
    another Python, a spec for ``sys.executable`` is written into a temporary Jupyter data
    directory and put first on ``JUPYTER_PATH`` for this module.
    """
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        argv0 = KernelSpecManager().get_kernel_spec(KERNEL).argv[0]
    except NoSuchKernel:
        argv0 = None
    if argv0 is not None and _resolves_to_this_python(argv0):
        yield None
        return
    data = tmp_path_factory.mktemp("jupyter-data")
    spec = data / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": f"Python 3 ({sys.executable})", "language": "python"}))
    old = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = os.pathsep.join([str(data)] + ([old] if old else []))
    try:
        assert _resolves_to_this_python(KernelSpecManager().get_kernel_spec(KERNEL).argv[0])
        yield data
    finally:
        if old is None:
            os.environ.pop("JUPYTER_PATH", None)
        else:
            os.environ["JUPYTER_PATH"] = old


def test_the_notebooks_are_there():
    assert [p.stem for p in NOTEBOOKS] == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_stripped(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "a notebook without code"
    for i, cell in enumerate(code):
        assert cell.get("outputs") == [], f"code cell {i} has stored outputs"
        assert cell.get("execution_count") is None, f"code cell {i} has an execution count"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, kernel_env):
    copy = tmp_path / path.name
    shutil.copyfile(path, copy)
    nb = nbformat.read(copy, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name=KERNEL, timeout=CELL_TIMEOUT,
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on the first cell that fails
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors, errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if "image/png" in o.get("data", {})]
    assert images, "no figure was rendered as PNG"
    out = os.environ.get("KCPMPC_NOTEBOOKS_OUT")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        nbformat.write(nb, str(Path(out) / path.name))
