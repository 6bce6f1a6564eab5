"""Helpers of the real-time loop (`cosim.hil.wallclock`): deadline margins and jitter percentiles,
the errors that end a real-time run (`ControllersMissing`, `BusLost`), garbage collection kept out
of the step loop (`QuietGC`, `AutoGC`, `loop_gc`), and what a python-can bus offers (`tcp_nodelay`,
`selectable`). `wallclock` re-exports every public name."""
from __future__ import annotations

import gc
import queue
import socket
import time

import numpy as np
from can.interfaces.virtual import VirtualBus

from wmr_cosim.errors import UserError


__all__ = ["deadline_margin", "percentiles", "ControllersMissing", "BusLost", "QuietGC", "AutoGC", "loop_gc",
           "tcp_nodelay", "selectable"]


# ---------------------------------------------------------------------------------------
# the wall clock


def deadline_margin(dt: float) -> float:
    """Time reserved at the end of a step for recording and doStep (~0.1 ms for 3 robots) [s]."""
    return min(2e-4, 0.1 * dt)


def percentiles(a: np.ndarray) -> dict:
    """p50/p90/p99/max/mean of a sample (None for an empty one), as in metrics.json."""
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max()), "mean": float(a.mean())}


class ControllersMissing(UserError):
    """The plant side saw no frame from some robots' controllers within the wait time."""


class BusLost(UserError):
    """The bus went away (the relay stopped, the interface went down): one line, exit 3.

    Not a mistake in the input (exit 2) but the loss of the run's environment. If it
    happens during the steps, the plant side still writes its run directory, marked
    incomplete (metrics.json "complete": false, "incomplete_reason"); `steps` is the number
    of steps done (None before the run). `written` says whether the run files were staged."""

    exit_code = 3

    def __init__(self, text: str, steps: int | None = None):
        super().__init__(text)
        self.steps = steps
        self.written = False


def _s(x: float) -> float | None:
    return round(float(x), 3) if np.isfinite(x) else None


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class QuietGC:
    """Automatic garbage collection off inside a real-time loop; `maybe_collect` in slack time.

    A generation-2 collection of a process holding numpy/numba/cantools state costs
    10-25 ms: a dozen missed steps. Setup objects are frozen (never scanned again),
    the automatic collector is off, and the loop calls `maybe_collect()` where it has
    slack: a young-generation collection (~0.1 ms) at most every `every_s`.
    """

    def __init__(self, every_s: float = 0.5):
        self.every_s = every_s
        self.next = 0.0
        self.collections = 0
        self.max_s = 0.0
        self._was_enabled = gc.isenabled()

    def __enter__(self) -> "QuietGC":
        gc.collect()
        gc.freeze()
        gc.disable()
        self.next = time.perf_counter() + self.every_s
        return self

    def maybe_collect(self, now: float) -> None:
        if now >= self.next:
            gc.collect(1)
            t = time.perf_counter()
            self.max_s = max(self.max_s, t - now)
            self.collections += 1
            self.next = t + self.every_s

    def __exit__(self, *exc) -> None:
        if self._was_enabled:
            gc.enable()
        gc.unfreeze()


class AutoGC:
    """`QuietGC`'s interface with Python's automatic collector left as it is (``--rt gc=auto``)."""

    collections = 0
    max_s = 0.0

    def __enter__(self) -> "AutoGC":
        return self

    def maybe_collect(self, now: float) -> None:
        pass

    def __exit__(self, *exc) -> None:
        pass


def loop_gc(quiet: bool = True):
    """The collector policy of a real-time loop, entered: `QuietGC` or `AutoGC`."""
    return (QuietGC() if quiet else AutoGC()).__enter__()


def tcp_nodelay(bus) -> None:
    """python-can-remote clients write small frames back to back: switch Nagle off (no-op otherwise)."""
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass


def selectable(bus) -> bool:
    """True if `bus.recv(timeout)` is a wait that ends at its timeout: select() on a file
    descriptor (python-can-remote, SocketCAN) or python-can's own virtual bus (`queue.Queue`).

    Other buses are polled (`recv(0)` and short sleeps). `bus.virtual.FastVirtualBus`
    receives into a `queue.SimpleQueue`, whose `get(timeout)` in CPython 3.11 waits with a
    negative timeout, i.e. until the next frame, when its remaining time has run out by the
    time it re-checks (a sub-millisecond timeout, or the thread preempted at that instant):
    a loop waiting for a frame nobody sends before it sends its own next one hangs there.
    """
    if isinstance(bus, VirtualBus):
        return type(bus.queue) is queue.Queue
    if getattr(bus, "timed_recv_ends", False):  # bus.shm.ShmBus: a futex wait with a timeout
        return True
    try:
        return bus.fileno() >= 0
    except Exception:  # noqa: BLE001 - NotImplementedError for buses without a descriptor
        return False
