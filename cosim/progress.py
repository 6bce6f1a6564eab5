"""Progress of one long task: a bar on a terminal, a few plain lines anywhere else, or nothing.

    from wmr_cosim.cosim.progress import Progress

    p = Progress("cooperative", total_steps=250_000)   # on sys.stderr
    for k in range(1, 250_001):
        ...                                             # one step
        p.update(k, extra="t = 12.3 s")                 # cheap (a clock read) unless a line is due
    p.close()                                           # (or `with Progress(...) as p:`)

The whole API is `Progress(label, total_steps, stream=sys.stderr, *, quiet=False, start=0, unit="step",
line_every=(LINE_FRACTION, LINE_SECONDS))`,
`update(k, extra="")` (k: steps done, absolute, `start` <= k <= total_steps; `extra`: a short status
shown after the figures, or a function returning it, called only when it is shown: at most every
0.2 s on a terminal, once per plain line otherwise), `write(line)` (a line that stays: above the bar on a terminal) and
`close()`. The engine, the sweep and any replacement step loop call it the same way.

What it prints, on `stream`:

* a terminal (`stream.isatty()`): a tqdm bar (label, percentage, steps, elapsed and remaining
  time, `extra`), redrawn at most every 0.2 s, left on its line at `close()`;
* anything else (a log file, a pipe, CI): never a carriage return; one plain line when at least
  `LINE_FRACTION` (10 %) of the steps *and* `LINE_SECONDS` (30 s) have passed since the last
  line, whichever is rarer (a 10 s run prints none, a 1 h run one every 6 min), and one line at
  `close()` (how far it got, the wall time) unless the last line already said it. `line_every`
  sets the two (the sweep, whose steps are whole runs, uses (0, 0): a line per finished run);
* `quiet=True`: nothing at all (`write` too).

tqdm (a maintained, dependency-free progress-bar library) draws the bar: the terminal width, the
remaining-time estimate, and clearing and redrawing the bar around `write`'s lines are its; its
monitor thread is switched off (`_Bar.monitor_interval = 0`), so a real-time loop gets no extra
thread.
"""
from __future__ import annotations

import os
import sys
import time
from typing import Callable, TextIO

from tqdm import tqdm

__all__ = ["Progress", "LINE_FRACTION", "LINE_SECONDS"]

LINE_FRACTION = 0.10  # not a terminal: a line after at least this share of the steps ...
LINE_SECONDS = 30.0  # ... and at least this many seconds since the last line
BAR_SECONDS = 0.2  # terminal: the bar is redrawn at most this often


class _Bar(tqdm):
    monitor_interval = 0  # no monitor thread (tqdm's default starts one per process)


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed file
        return False


def _size(stream) -> tuple[int, int]:
    """(columns, lines) of the terminal `stream` is on; (0, 0) where unknown."""
    try:
        size = os.get_terminal_size(stream.fileno())
    except (AttributeError, ValueError, OSError):
        return 0, 0
    return size.columns, size.lines


def _clock_text(s: float) -> str:
    s = max(0.0, s)
    if s < 600:
        return f"{s:.0f} s"
    return f"{s / 60:.0f} min" if s < 36000 else f"{s / 3600:.1f} h"


class Progress:
    """Progress of one task of `total_steps` steps (module docstring)."""

    def __init__(self, label: str, total_steps: int, stream: TextIO | None = None, *, quiet: bool = False,
                 start: int = 0, unit: str = "step", line_every: tuple[float, float] = (LINE_FRACTION, LINE_SECONDS),
                 clock: Callable[[], float] = time.monotonic):
        self.label = str(label)
        self.total = max(0, int(total_steps))
        self.stream = sys.stderr if stream is None else stream
        self.quiet = bool(quiet)
        self.unit = unit
        self.line_fraction, self.line_seconds = float(line_every[0]), float(line_every[1])
        self.start = self.k = min(max(0, int(start)), self.total)
        self.extra = ""
        self._extra_src: str | Callable[[], str] = ""
        self._extra_due = 0.0
        self._clock = clock
        self.t0 = self._last_t = clock()
        self._last_k = self.start
        self._closed = False
        self.lines = 0  # plain lines printed (not a terminal)
        self.bar = None
        if not self.quiet and _is_tty(self.stream):
            # a pty nobody sized (some CI runners, tests) has 0 x 0 cells, where tqdm would draw nothing
            sized = min(_size(self.stream)) > 0
            self.bar = _Bar(total=self.total, initial=self.start, desc=self.label, file=self.stream, unit=unit,
                            mininterval=BAR_SECONDS, dynamic_ncols=sized, ncols=None if sized else 100,
                            nrows=None if sized else 24, leave=True, smoothing=0.1)
            self._due = float("inf")  # tqdm decides when to redraw
        else:
            self._due = self.t0 + self.line_seconds

    # -- the three calls ------------------------------------------------------------------
    def update(self, k: int, extra: str | Callable[[], str] = "") -> None:
        """`k` steps are done (absolute, not an increment); `extra`: a short status after the
        figures, or a function giving it (called only when it is shown)."""
        if self.quiet or self._closed:
            return
        k = min(max(int(k), self.k), self.total)
        if self.bar is not None:
            now = self._clock()
            if now >= self._extra_due:
                self._extra_due = now + BAR_SECONDS
                text = extra() if callable(extra) else str(extra)
                if text != self.extra:
                    self.extra = text
                    self.bar.set_postfix_str(text, refresh=False)
            self.bar.update(k - self.k)
            self.k = k
            return
        self.k, self._extra_src = k, extra
        if self._clock() < self._due:
            return
        span = max(1, self.total - self.start)
        if k > self._last_k and (k - self._last_k) / span >= self.line_fraction - 1e-12:
            self._line()

    def write(self, line: str) -> None:
        """A line that stays (a failure, a result): above the bar on a terminal, as is elsewhere."""
        if self.quiet:
            return
        if self.bar is not None and not self._closed:
            self.bar.write(str(line), file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def close(self) -> None:
        """The last state: the bar left on its line, or one plain line (steps done, wall time)."""
        if self._closed:
            return
        self._closed = True
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.close()
            return
        if not (self.lines and self._last_k == self.k == self.total):  # else the last line said it
            self._line(final=True)

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- plain lines ----------------------------------------------------------------------
    def _line(self, final: bool = False) -> None:
        now = self._clock()
        elapsed = now - self.t0
        done = self.k - self.start
        span = self.total - self.start
        pct = 100.0 * self.k / self.total if self.total else 100.0
        figures = f"{pct:.0f} % ({self.k}/{self.total} {self.unit}s)"
        if final:
            state = "done" if self.k >= self.total else "stopped at"
            text = f"  [{self.label}] {state} {figures}, wall {_clock_text(elapsed)}"
        else:
            eta = elapsed / done * (span - done) if done > 0 else float("nan")
            text = (f"  [{self.label}] {figures}, wall {_clock_text(elapsed)}"
                    + (f", eta {_clock_text(eta)}" if eta == eta else ""))
        src = self._extra_src
        self.extra = src() if callable(src) else str(src)
        if self.extra:
            text += f", {self.extra}"
        print(text, file=self.stream, flush=True)
        self.lines += 1
        self._last_t, self._last_k = now, self.k
        self._due = now + self.line_seconds
