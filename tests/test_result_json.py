"""Result files hold floats to the precision measured (``kcpmpc.core.jsonsafe.dumps``): no float
noise such as 9.700000000000001, nothing measured lost."""
import json
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from kcpmpc.core import RESULT_DIGITS, dumps, rounded


def test_float_noise_is_gone_and_types_are_plain():
    assert 97 * 0.1 == 9.700000000000001
    text = dumps({"time_s": 97 * 0.1, "sum": np.float64(0.1) + 0.2, "n": np.int64(3),
                  "ok": np.bool_(True), "plan": np.array([[1 / 3, 0.5]]), "tags": ("a", None)})
    assert text == ('{"time_s": 9.7, "sum": 0.3, "n": 3, "ok": true, "plan": [[0.333333333333, 0.5]], '
                    '"tags": ["a", null]}')
    with pytest.raises(ValueError):   # JSON has no infinity: the writers say null themselves
        dumps({"x": math.inf})


@given(st.floats(min_value=1e-7, max_value=1e5))
def test_times_keep_a_tenth_of_a_microsecond(seconds):
    assert abs(json.loads(dumps(seconds)) - seconds) <= 0.05e-6


@given(st.floats(min_value=-1e3, max_value=1e3))
def test_distances_keep_a_nanometre(metres):
    assert abs(rounded(metres) - metres) <= 0.5e-9
    assert RESULT_DIGITS == 12


def test_a_run_result_file_has_no_float_noise(tmp_path):
    from kcpmpc.app.cli import main

    out = tmp_path / "r.json"
    assert main(["run", "single_obstacle", "--controller", "cbf", "--out", str(out), "-q"]) == 0
    text = out.read_text()
    result = json.loads(text)
    assert result["time_s"] == round(result["steps"] * 0.1, 9)
    numbers = [float(t) for t in __import__("re").findall(r"-?\d+\.\d+(?:e-?\d+)?", text)]
    assert all(len(repr(x).split("e")[0].replace("-", "").replace(".", "").lstrip("0")) <= RESULT_DIGITS
               for x in numbers)
