"""The one seconds -> steps rule (wmr_cosim.timebase), against exact rational arithmetic."""
from __future__ import annotations

import math
from fractions import Fraction

from hypothesis import given, strategies as st

from wmr_cosim.timebase import period_steps, steps, to_ns


def _exact(seconds: float, dt: float) -> int:
    """Steps of dt that cover `seconds`, for the decimal values a user writes (exact fractions)."""
    x = Fraction(repr(seconds)) / Fraction(repr(dt))
    return math.ceil(x)


@given(n=st.integers(1, 10_000), dt_us=st.sampled_from([100, 500, 1000, 2000, 5000, 10000]))
def test_a_multiple_of_dt_is_exactly_that_many_steps(n, dt_us):
    dt = dt_us * 1e-6
    seconds = float(Fraction(n * dt_us, 1_000_000))  # e.g. 0.1 s at 2 ms, whose quotient is 50.000000000000007
    assert steps(seconds, dt) == n == period_steps(seconds, dt)


@given(ms=st.integers(1, 100_000), dt_us=st.sampled_from([100, 500, 1000, 2000, 5000, 10000]))
def test_any_duration_is_covered_in_full(ms, dt_us):
    seconds, dt = ms * 1e-3 + 1.7e-4, dt_us * 1e-6
    assert steps(seconds, dt) == _exact(seconds, dt)


def test_edges():
    assert steps(0.0, 0.002) == 0 and steps(-1.0, 0.002) == 0 and period_steps(0.0, 0.002) == 1
    assert steps(0.005, 0.002) == 3  # a 5 ms timeout at 2 ms waits 3 steps, not 2
    assert steps(0.7, 0.1) == 7 and 0.7 / 0.1 != 7  # the float quotient is off; the rule is not
    assert to_ns(0.002) == 2_000_000 and to_ns(1e-9) == 1
