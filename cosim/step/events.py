"""Events of compiled code: integer rows in a capped buffer, turned into text by Python.

Compiled code never builds strings (docs/compiled-step.md). A part that reports an event
appends one row `(time, code, a, b, c, d)` and up to three floats to an `Events` buffer;
Python turns the rows into `(t [s], text, level)` after a chunk with the part's table of
formats (`format_events`). The time column is an integer whose meaning the code's entry
says: a step index (t = step * dt, as the Python parts computed it) or a bus time in ns
(t = ns * 1e-9).

A buffer keeps `capacity` rows; later rows are counted in `dropped` (the parts' former
`max_events` caps: the same rows are kept, the same number is dropped).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
from numba import njit

__all__ = ["Events", "make_events", "ev_add", "format_events", "events_state", "load_events_state",
           "TIME_STEP", "TIME_NS"]

TIME_STEP, TIME_NS = 0, 1


class Events(NamedTuple):
    n: np.ndarray  # int64[1] rows kept
    dropped: np.ndarray  # int64[1] rows not kept (buffer full)
    rows: np.ndarray  # int64[cap, 6]: time, code, a, b, c, d
    vals: np.ndarray  # float64[cap, 3]


def make_events(capacity: int) -> Events:
    cap = max(0, int(capacity))
    return Events(np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros((cap, 6), np.int64),
                  np.zeros((cap, 3), np.float64))


@njit(cache=True, nogil=True, _nrt=False)
def ev_add(E, time, code, a, b, c, d, x, y, z):
    """Append one event row (or count it as dropped when the buffer is full)."""
    i = E.n[0]
    if i >= E.rows.shape[0]:
        E.dropped[0] += 1
        return
    r = E.rows[i]
    r[0] = time
    r[1] = code
    r[2] = a
    r[3] = b
    r[4] = c
    r[5] = d
    v = E.vals[i]
    v[0] = x
    v[1] = y
    v[2] = z
    E.n[0] = i + 1


Formatter = Callable[[np.ndarray, np.ndarray], tuple[str, str]]  # (row, vals) -> (text, level)


def format_events(E: Events, table: dict[int, tuple[int, Formatter]], dt: float,
                  start: int = 0) -> list[tuple[float, str, str]]:
    """Rows [start, n) as (t [s], text, level); `table[code] = (TIME_STEP | TIME_NS, formatter)`."""
    out = []
    for i in range(start, int(E.n[0])):
        row, vals = E.rows[i], E.vals[i]
        kind, fmt = table[int(row[1])]
        t = int(row[0]) * dt if kind == TIME_STEP else int(row[0]) * 1e-9
        text, level = fmt(row, vals)
        out.append((t, text, level))
    return out


def events_state(E: Events) -> dict:
    n = int(E.n[0])
    return {"n": n, "dropped": int(E.dropped[0]), "rows": E.rows[:n].copy(), "vals": E.vals[:n].copy()}


def load_events_state(E: Events, st: dict) -> None:
    n = int(st["n"])
    E.n[0] = n
    E.dropped[0] = int(st["dropped"])
    E.rows[:n] = st["rows"]
    E.vals[:n] = st["vals"]
