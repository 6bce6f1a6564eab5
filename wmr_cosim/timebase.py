"""One time base: integer nanoseconds and step indices.

Simulated time is an integer count of nanoseconds (libcosim's habit: no float drift over
long runs); step k of a run with step `dt_ns` starts at k * dt_ns. Every duration given
in seconds (a period, a timeout, a checkpoint interval, a run's length) becomes a whole
number of steps by the one rule of :func:`steps`:

    steps(seconds, dt) = round(seconds / dt)   if seconds / dt is within 1e-9 of an integer
                         ceil(seconds / dt)    otherwise

so that a duration meant as a multiple of dt (0.7 s at 0.1 s: 7 steps) is exactly that
multiple despite binary floating point (0.7 / 0.1 = 6.999999999999999), and any other
duration is covered in full (a 5 ms timeout at 2 ms waits 3 steps, not 2). Periods use
:func:`period_steps`, which is the same rule but at least one step.
"""
from __future__ import annotations

import math

__all__ = ["NS_PER_S", "to_ns", "steps", "period_steps"]

NS_PER_S = 1_000_000_000
_TOL = 1e-9


def to_ns(seconds: float) -> int:
    """Seconds -> the nearest integer nanosecond."""
    return int(round(seconds * NS_PER_S))


def steps(seconds: float, dt: float) -> int:
    """Whole steps of `dt` that cover `seconds` (the module's rule); 0 for seconds <= 0."""
    if not seconds > 0:
        return 0
    x = seconds / dt
    n = round(x)
    if abs(x - n) <= _TOL * max(1.0, abs(x)):
        return int(n)
    return int(math.ceil(x))


def period_steps(seconds: float, dt: float) -> int:
    """A period in whole steps: `steps(seconds, dt)`, at least 1."""
    return max(1, steps(seconds, dt))

