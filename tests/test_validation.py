"""Tests for kcpmpc.core.validation: what passes, what is refused, and the one-line message."""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from sklearn.linear_model import Ridge

from kcpmpc.core.validation import (NotFittedError, check_array, check_choice, check_is_fitted,
                               check_number, check_point, check_points, check_vector, is_number,
                               show)


# -- numbers ------------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [0, 1.5, -3, np.float32(2.5), np.int64(7), Fraction(1, 3)])
def test_numbers_pass_as_float(value):
    x = check_number("x", value)
    assert type(x) is float and x == float(value)


@pytest.mark.parametrize("value", [True, False, np.bool_(True), "1", None, [1.0], 1j, b"1"])
def test_non_numbers_refused(value):
    assert not is_number(value)
    with pytest.raises(ValueError, match=r"^x: must be a number, got "):
        check_number("x", value)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float64("nan")])
def test_non_finite_refused_by_default(value):
    with pytest.raises(ValueError, match=r"^x: must be finite, got "):
        check_number("x", value)


def test_infinity_allowed_on_request_but_never_nan():
    assert check_number("delta", math.inf, finite=False, at_least=0) == math.inf
    with pytest.raises(ValueError, match=r"^delta: must be finite, got NaN"):
        check_number("delta", math.nan, finite=False, at_least=0)
    with pytest.raises(ValueError, match=r"^delta: must be >= 0, got -Infinity"):
        check_number("delta", -math.inf, finite=False, at_least=0)


@pytest.mark.parametrize("kwargs, ok, bad", [
    (dict(greater_than=0), [1e-300, 5], [0, -1]),
    (dict(at_least=0), [0, 2], [-1e-300]),
    (dict(less_than=1), [0.999], [1, 2]),
    (dict(at_most=1), [1, -5], [1.0000001]),
    (dict(greater_than=0, less_than=1), [0.5], [0, 1]),
    (dict(at_least=0, at_most=1), [0, 1], [-0.1, 1.1]),
])
def test_bounds(kwargs, ok, bad):
    for v in ok:
        assert check_number("a", v, **kwargs) == v
    for v in bad:
        with pytest.raises(ValueError) as err:
            check_number("a", v, **kwargs)
        assert str(err.value).startswith("a: must be ")
        assert str(err.value).endswith(f", got {show(v)}")


def test_bound_message_names_every_bound():
    with pytest.raises(ValueError, match=r"^alpha: must be > 0 and < 1, got 1\.5$"):
        check_number("alpha", 1.5, greater_than=0, less_than=1)


def test_integers():
    assert check_number("horizon", 3, integer=True, at_least=1) == 3
    assert type(check_number("horizon", np.int32(3), integer=True)) is int
    for bad in (3.0, 2.5, True, "3", 0, -2):
        with pytest.raises(ValueError, match=r"^horizon: must be a positive integer, got "):
            check_number("horizon", bad, integer=True, at_least=1)
    with pytest.raises(ValueError, match=r"^n: must be >= 0 and <= 9, got 10$"):
        check_number("n", 10, integer=True, at_least=0, at_most=9)
    with pytest.raises(ValueError, match=r"^n: must be an integer, got 1.5$"):
        check_number("n", 1.5, integer=True, at_least=0, at_most=9)


@given(st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True)))
def test_check_number_agrees_with_its_definition(value):
    """An independent oracle: finite floats > 0 pass, everything else is refused."""
    expected = math.isfinite(value) and value > 0
    try:
        check_number("x", value, greater_than=0)
        passed = True
    except ValueError:
        passed = False
    assert passed == expected


def test_show_shortens_long_values():
    text = show(list(range(1000)))
    assert len(text) == 60 and text.endswith("...")
    assert show(np.array([1.0, 2.0])) == "[1.0, 2.0]"
    assert show(np.float64(0.5)) == "0.5"
    assert show(object()).startswith("<object")


# -- choices ------------------------------------------------------------------------------------
def test_choice_lists_the_options():
    assert check_choice("method", "max", ("union", "max")) == "max"
    with pytest.raises(ValueError, match=r'^method: must be one of "union", "max", got "min"$'):
        check_choice("method", "min", ("union", "max"))
    with pytest.raises(ValueError):
        check_choice("flag", 1, (True, False))   # 1 == True, but it is not a bool


# -- arrays -------------------------------------------------------------------------------------
def test_array_of_given_rank_and_width():
    a = check_array("X", [[1, 2, 3]], ndim=2, width=3)
    assert a.dtype == float and a.shape == (1, 3)
    with pytest.raises(ValueError, match=r"^X: must be 2-dimensional, got shape \(3,\)$"):
        check_array("X", [1, 2, 3], ndim=2)
    with pytest.raises(ValueError, match=r"^X: must have 4 columns, got shape \(1, 3\)$"):
        check_array("X", [[1, 2, 3]], width=4)
    with pytest.raises(ValueError, match=r"must have shape \(2, 2\)"):
        check_array("X", np.zeros((2, 3)), shape=(2, 2))


def test_array_refusals():
    for bad in ("abc", [[1, 2], [3]], None, {"a": 1}, True):
        with pytest.raises(ValueError, match="must be an array of numbers"):
            check_array("X", bad)
    with pytest.raises(ValueError, match="must not be empty"):
        check_array("X", np.zeros((0, 2)), ndim=2)
    assert check_array("X", np.zeros((0, 2)), allow_empty=True).shape == (0, 2)
    with pytest.raises(ValueError, match="NaN or infinite"):
        check_array("X", [1.0, np.inf])
    assert check_array("X", [1.0, np.inf], finite=False)[1] == np.inf
    with pytest.raises(ValueError, match="NaN or infinite"):
        check_array("X", [1.0, np.nan], finite=False)


# -- vectors and points -------------------------------------------------------------------------
def test_vector_names_the_bad_entry():
    assert check_vector("x0", np.array([1, 2, 3]), 3).tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match=r"^x0\[1\]: must be a number, got null$"):
        check_vector("x0", [1.0, None, 3.0], 3)
    with pytest.raises(ValueError, match=r"^x0: needs 3 numbers \(one per state\), got 2$"):
        check_vector("x0", [1.0, 2.0], 3, " (one per state)")
    with pytest.raises(ValueError, match=r"^x0: must be a list of 3 numbers, got \"abc\""):
        check_vector("x0", "abc", 3)


def test_points():
    assert check_point("target", (1, 2)).tolist() == [1.0, 2.0]
    pts = check_points("vertices", [[0, 0], [1, 0], [0, 1]], min_count=3)
    assert pts.shape == (3, 2)
    assert check_points("path", np.ones((2, 2))).shape == (2, 2)
    with pytest.raises(ValueError, match=r"^vertices: needs at least 3 points, got 2$"):
        check_points("vertices", [[0, 0], [1, 0]], min_count=3)
    with pytest.raises(ValueError, match=r"^vertices\[1\]: needs 2 numbers, got 3$"):
        check_points("vertices", [[0, 0], [1, 0, 2]])
    with pytest.raises(ValueError, match=r"^vertices\[0\]\[1\]: must be a number, got true"):
        check_points("vertices", [[0, True]])


# -- fitted estimators --------------------------------------------------------------------------
def test_is_fitted_like_sklearn():
    model = Ridge()
    with pytest.raises(NotFittedError, match=r"^model: not fitted \(an unfitted Ridge\); call fit first$"):
        check_is_fitted(model)
    with pytest.raises(ValueError):          # NotFittedError is a ValueError: the CLI prints it
        check_is_fitted(model, "coef_")
    model.fit(np.eye(3), np.arange(3.0))
    check_is_fitted(model)
    check_is_fitted(model, ["coef_", "intercept_"])
    with pytest.raises(NotFittedError, match=r"^estimator: not fitted"):
        check_is_fitted(model, "A_", name="estimator")


def test_is_fitted_ignores_private_attributes():
    class Thing:
        def __init__(self):
            self._cache_ = None

    with pytest.raises(NotFittedError):
        check_is_fitted(Thing())


def test_check_fields_checks_every_bounded_field_by_name():
    from dataclasses import dataclass, field
    from kcpmpc.core import bounded, check_fields

    @dataclass(frozen=True)
    class S:
        a: float = bounded(1.0, greater_than=0.0)
        n: int = bounded(2, integer=True, at_least=1)
        free: object = field(default=None)

        def __post_init__(self):
            check_fields("s", self)

    S(free="anything")
    with pytest.raises(ValueError, match=r"^s\.a: must be > 0, got 0"):
        S(a=0.0)
    with pytest.raises(ValueError, match=r"^s\.n: must be a positive integer, got 2\.0"):
        S(n=2.0)


def test_check_array_refuses_an_integer_too_big_for_a_float_in_one_line():
    """A 400-digit integer inside an array (found by fuzzing map files' origin) is one line, not
    numpy's OverflowError."""
    with pytest.raises(ValueError, match=r"^origin: must be finite \(within \+-1\.8e308\), got an integer too big"):
        check_array("origin", [10**400, 0, 0], ndim=1)
    with pytest.raises(ValueError, match="too big for a float"):
        check_array("origin", [[0.0, -10**309]])
