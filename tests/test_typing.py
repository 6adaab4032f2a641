"""The type checker sees through the ``QPBackend`` protocol: a user's back-end whose ``solve``
returns something other than a ``kcpmpc.control.qp.QPResult`` is a mypy error where it is registered or
used as a back-end; the same back-end returning a ``QPResult`` is clean (so the error is the
return type's, not a setup problem)."""
from pathlib import Path

import pytest

api = pytest.importorskip("mypy.api")

ROOT = Path(__file__).resolve().parents[1]

BACKEND = '''
import numpy as np

from kcpmpc.core.protocols import QPBackend
from kcpmpc.control.qp import QPResult, Status, register_qp_solver


class Mine:
    def setup(self, P, q: np.ndarray, A, l: np.ndarray, u: np.ndarray) -> None:
        self.n = len(q)

    def update(self, q=None, l=None, u=None, Px=None, Ax=None) -> None:
        pass

    def warm_start(self, x=None, y=None) -> None:
        pass

    def solve(self) -> {returns}:
        return {value}


register_qp_solver("mine", Mine)
backend: QPBackend = Mine()
'''


def mypy_errors(tmp_path, monkeypatch, returns: str, value: str) -> list:
    path = tmp_path / "mine.py"
    path.write_text(BACKEND.format(returns=returns, value=value))
    monkeypatch.chdir(ROOT)
    out, err, status = api.run([str(path), "--config-file", str(ROOT / "pyproject.toml"),
                                "--follow-imports", "silent", "--cache-dir", str(tmp_path / "cache")])
    assert status in (0, 1), err
    return [line for line in out.splitlines() if ": error:" in line]


@pytest.mark.slow
def test_mypy_refuses_a_backend_whose_solve_returns_the_wrong_type(tmp_path, monkeypatch):
    errors = mypy_errors(tmp_path, monkeypatch, "np.ndarray", "np.zeros(self.n)")
    lines = {int(e.split(":")[1]) for e in errors}
    source = BACKEND.splitlines()
    assert lines == {source.index('register_qp_solver("mine", Mine)') + 1,
                     source.index("backend: QPBackend = Mine()") + 1}, errors
    assert all("Mine" in e for e in errors)
    good = mypy_errors(tmp_path, monkeypatch, "QPResult",
                       "QPResult(Status.SOLVED, 0, np.zeros(self.n), np.zeros(0))")
    assert good == []
