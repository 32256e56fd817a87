"""amber_env.checked.check_int / check_flag: the shared checks of plain arguments."""

import re

import pytest
from hypothesis import given
from hypothesis import strategies as st

from amber_env.checked import check_flag, check_int

bounds = st.one_of(st.none(), st.integers(-1000, 1000))


@given(st.integers(-2000, 2000), bounds, bounds)
def test_check_int_returns_accepted_values_and_names_the_rule_otherwise(value, lo, hi):
    inside = (lo is None or value >= lo) and (hi is None or value <= hi)
    if inside:
        assert check_int("n", value, lo, hi) == value
        return
    with pytest.raises(ValueError) as err:
        check_int("n", value, lo, hi, what="a count")
    msg = str(err.value)
    assert msg.startswith(f"n={value!r} must be an integer") and msg.endswith("(a count)")
    if lo is not None and hi is not None:
        assert f"in [{lo}, {hi}]" in msg
    elif lo is not None:
        assert f">= {lo}" in msg
    else:
        assert f"<= {hi}" in msg


@given(st.integers(-100, 100), st.integers(0, 50))
def test_check_int_bounds_are_inclusive(lo, width):
    hi = lo + width
    assert check_int("n", lo, lo, hi) == lo
    assert check_int("n", hi, lo, hi) == hi
    for bad in (lo - 1, hi + 1):
        with pytest.raises(ValueError, match=re.escape(f"n={bad} must be an integer in [{lo}, "
                                                       f"{hi}]")):
            check_int("n", bad, lo, hi)


@given(st.one_of(st.booleans(), st.floats(allow_nan=True), st.text(max_size=3),
                 st.just([1]), st.just(None)))
def test_check_int_refuses_non_ints(value):
    with pytest.raises(ValueError, match=r"^x=.* must be an integer"):
        check_int("x", value)


def test_check_int_refuses_bools_integral_floats_and_none_unless_optional():
    for bad in (True, False, 1.0, 0.0, None):
        with pytest.raises(ValueError, match=re.escape(f"k={bad!r} must be an integer >= 0")):
            check_int("k", bad, 0)
    assert check_int("k", None, 0, optional=True) is None
    with pytest.raises(ValueError, match=re.escape("k=-1 must be None or an integer >= 0")):
        check_int("k", -1, 0, optional=True)
    with pytest.raises(ValueError, match=re.escape("k=1.0 must be None or an integer >= 0")):
        check_int("k", 1.0, 0, optional=True)
    assert check_int("k", 10**30, 0) == 10**30  # beyond the float range: no overflow


def test_check_int_message_examples():
    with pytest.raises(ValueError, match=re.escape(
            "workers=0 must be an integer >= 1 (processes that run the episodes)")):
        check_int("workers", 0, 1, what="processes that run the episodes")
    with pytest.raises(ValueError, match=re.escape("refine=11 must be an integer in [0, 10]")):
        check_int("refine", 11, 0, 10)
    with pytest.raises(ValueError, match=re.escape("n=5 must be an integer <= 3")):
        check_int("n", 5, hi=3)


@given(st.booleans())
def test_check_flag_returns_bools(value):
    assert check_flag("f", value) is value
    assert check_flag("f", value, error=TypeError) is value


@given(st.one_of(st.integers(), st.floats(allow_nan=False), st.none(), st.text(max_size=3)))
def test_check_flag_refuses_everything_else(value):
    with pytest.raises(ValueError, match=re.escape(f"f={value!r} must be a bool (True or "
                                                   "False) (a switch)")):
        check_flag("f", value, "a switch")
    with pytest.raises(TypeError, match=re.escape(f"f={value!r} must be a bool")):
        check_flag("f", value, error=TypeError)
