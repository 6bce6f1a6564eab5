"""Process set-up for real-time runs: scheduling class, CPU affinity, locked memory, GC, pacing.

`RtOptions` holds the levers of `wmr-cosim run --realtime` (``--rt KEY=VALUE``, repeatable)
and of `wmr-cosim plant` / `controller` (the environment variable ``WMR_RT``, the same
``KEY=VALUE`` pairs separated by commas; `run --realtime` hands its options to its
controller processes that way):

    transport  shm | relay   virtual:// scenarios: shared-memory rings (`bus.shm`) or the
                             python-can-remote relay on 127.0.0.1 (default shm)
    sched      auto | fifo | other  SCHED_FIFO (plant priority+1, controllers priority) or
                             the normal time-sharing class; auto (default): fifo on shm://,
                             other on any other bus (measured: at FIFO every command came
                             through the relay late, 100 % held)
    priority   1..98         SCHED_FIFO priority of the controllers (default 10)
    pin        none | split  split: the plant on the last CPU, the controllers on the others
                             (default none: the kernel places them)
    mlock      auto | on | off  mlockall(MCL_CURRENT | MCL_FUTURE); auto (default): on where the
                             process runs SCHED_FIFO (shm://), off elsewhere (in the SocketCAN
                             guest a locked plant faulted in every later mapping: too slow there)
    gc         quiet | auto  quiet: setup objects frozen, no automatic collection in the
                             loop (cosim.hil.wallclock.QuietGC); auto: Python's collector (default quiet)
    spin_us    0..2000       busy-wait tail before each step start (default 300)
    bus_spin_us 0..1000      shm:// receive spin before sleeping on the futex (default 20)
    nodelay    on | off      TCP_NODELAY on the relay's client sockets (default on)

What the OS refuses (no CAP_SYS_NICE, no RLIMIT_MEMLOCK, a CPU not in the set) is one line
on stderr, the run goes on without it, and `apply()` returns what was obtained
(metrics.json ``realtime.process_setup``).

A SCHED_FIFO process that never blocks would starve everything else on its CPU: every
wait in these loops blocks (select, futex, sleep) except the spin tails, which are bounded
(``spin_us`` before a step start, ``bus_spin_us`` in a receive); the kernel's RT throttling
(``kernel.sched_rt_runtime_us``, 95 % by default) is the last resort. The levers last only
as long as the loop they are for, and nothing heavy runs at SCHED_FIFO: a process takes them
after its warm-up, locks its memory before it raises its priority (mlockall faults in every
mapped page), and gives them back (`releaser`) as soon as its last step is done, before the work
after it (merging the controllers' records, writing the recording and the log: seconds of CPU).
Measured: a run's controllers, at SCHED_FIFO 10, went 20-200 ms without a command, every robot
at once, while their plant side (priority 11) kept time, whenever the controllers of another
real-time run on the machine called mlockall at that same priority.
"""
from __future__ import annotations

import ctypes
import gc
import os
import sys
import threading
from dataclasses import asdict, dataclass, fields, replace

from wmr_cosim.errors import UserError

__all__ = ["RtOptions", "parse_rt_options", "apply", "releaser", "ENV"]

ENV = "WMR_RT"
_CHOICES = {"transport": ("shm", "relay"), "sched": ("auto", "fifo", "other"), "pin": ("none", "split"),
            "mlock": ("auto", "on", "off"), "gc": ("quiet", "auto"), "nodelay": ("on", "off")}
_RANGES = {"priority": (1, 98), "spin_us": (0, 2000), "bus_spin_us": (0, 1000)}
MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RtOptions:
    transport: str = "shm"
    sched: str = "auto"
    priority: int = 10
    pin: str = "none"
    mlock: str = "auto"
    gc: str = "quiet"
    spin_us: int = 300
    bus_spin_us: int = 20
    nodelay: str = "on"

    def env(self) -> str:
        return ",".join(f"{k}={v}" for k, v in asdict(self).items())

    @property
    def spin_s(self) -> float:
        return self.spin_us * 1e-6

    def fifo(self, bus_url: str = "") -> bool:
        """SCHED_FIFO for a process on `bus_url`? auto: on shm:// only (a `virtual://` scenario's
        all-in-one run is on shm:// unless transport=relay)."""
        if self.sched != "auto":
            return self.sched == "fifo"
        return bus_url.startswith("shm://") or (bus_url.startswith("virtual://") and self.transport == "shm")

    def locks(self, bus_url: str = "") -> bool:
        """mlockall for a process on `bus_url`? auto: with SCHED_FIFO (`fifo`)."""
        if self.mlock != "auto":
            return self.mlock == "on"
        return self.fifo(bus_url)

    @property
    def quiet_gc(self) -> bool:
        return self.gc == "quiet"


def parse_rt_options(items, base: RtOptions | None = None, where: str = "--rt") -> RtOptions:
    """``["sched=other", "spin_us=100"]`` (or one comma-separated string) -> RtOptions; one-line
    UserError naming the key for anything else."""
    if isinstance(items, str):
        items = [i for i in items.split(",") if i.strip()]
    names = {f.name for f in fields(RtOptions)}
    over = {}
    for item in items or ():
        key, sep, val = item.partition("=")
        key, val = key.strip(), val.strip()
        if not sep or key not in names:
            raise UserError(f"{where} {item!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(names))}")
        if key in _CHOICES:
            if val not in _CHOICES[key]:
                raise UserError(f"{where} {key}={val!r}: expected one of {' | '.join(_CHOICES[key])}")
            over[key] = val
        else:
            lo, hi = _RANGES[key]
            try:
                n = int(val)
            except ValueError:
                n = None
            if n is None or not lo <= n <= hi:
                raise UserError(f"{where} {key}={val!r}: expected an integer {lo}..{hi}")
            over[key] = n
    return replace(base or RtOptions(), **over)


def from_env() -> RtOptions:
    return parse_rt_options(os.environ.get(ENV, ""), where=ENV)


def _mlockall() -> str | None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            return os.strerror(ctypes.get_errno())
    except (OSError, AttributeError) as exc:
        return str(exc)
    return None


def _threads() -> list[int]:
    """Every thread of this process (scheduling class and affinity are per thread on Linux)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def snapshot() -> dict:
    """Every thread's scheduling class, priority and CPU set now (for `restore`)."""
    out = {}
    for tid in _threads():
        try:
            out[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority, os.sched_getaffinity(tid))
        except (OSError, AttributeError):
            pass
    return out


def restore(before: dict, got: dict) -> None:
    """Undo `apply` in a process that goes on after the real-time part (an in-process
    `run_realtime`: tests, a notebook): the threads' scheduling class and CPU set of `before`
    (threads started since then: the calling thread's), and no more locked memory. Without this
    the caller would stay SCHED_FIFO with every later allocation locked and faulted in. The
    scheduling class goes back first: munlockall, like mlockall, is kernel work on every page."""
    default = before.get(threading.get_native_id()) or next(iter(before.values()), None)
    for tid in _threads():
        pol, prio, cpus = before.get(tid, default) or (os.SCHED_OTHER, 0, None)
        try:
            os.sched_setscheduler(tid, pol, os.sched_param(prio))
            if cpus:
                os.sched_setaffinity(tid, cpus)
        except (OSError, AttributeError):
            pass  # a thread that ended meanwhile
    if got.get("mlock"):
        try:
            ctypes.CDLL(None, use_errno=True).munlockall()
        except (OSError, AttributeError):
            pass


def releaser(before: dict, got: dict):
    """A function that undoes `apply` (`restore(before, got)`) the first time it is called and
    does nothing after: the end of the loop gives the levers back, the caller's `finally` makes
    sure of it on every other way out."""
    done = False

    def release() -> None:
        nonlocal done
        if not done:
            done = True
            restore(before, got)

    return release


def apply(opts: RtOptions, role: str, *, bus_url: str = "", quiet: bool = False) -> dict:
    """Set every thread of this process up for `role` ("plant" or "controller"); returns what
    was obtained. Processes started later do not inherit SCHED_FIFO (SCHED_RESET_ON_FORK).

    Refusals are one line each on stderr (unless `quiet`), never an error."""
    got: dict = {"sched": "other", "cpus": None, "mlock": False}
    notes = []
    tids = _threads()
    # the memory first, at the process's normal priority: mlockall faults in and locks every mapped
    # page (tens of ms of kernel time for a process with numba's code loaded); at SCHED_FIFO that
    # starved the controllers of another run on the machine (module docstring)
    if opts.locks(bus_url):
        why = _mlockall()
        if why is None:
            got["mlock"] = True
        else:
            notes.append(f"mlockall not permitted ({why}); pages may be swapped out")
    if opts.fifo(bus_url):
        prio = min(99, opts.priority + (1 if role == "plant" else 0))
        try:
            for tid in tids:
                os.sched_setscheduler(tid, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0),
                                      os.sched_param(prio))
            got["sched"] = f"fifo:{prio}"
        except (OSError, AttributeError) as exc:
            notes.append(f"SCHED_FIFO not permitted ({getattr(exc, 'strerror', None) or exc}); normal priority")
    if opts.pin == "split":
        try:
            cpus = sorted(os.sched_getaffinity(0))
            want = {cpus[-1]} if role == "plant" or len(cpus) == 1 else set(cpus[:-1])
            for tid in tids:
                os.sched_setaffinity(tid, want)
            got["cpus"] = sorted(want)
        except (OSError, AttributeError) as exc:
            notes.append(f"CPU affinity not set ({getattr(exc, 'strerror', None) or exc})")
    got["gc"] = opts.gc
    if not opts.quiet_gc:
        gc.enable()
    if notes and not quiet:
        print(f"wmr-cosim {role} (pid {os.getpid()}): real-time set-up: " + "; ".join(notes), file=sys.stderr)
    got["notes"] = notes
    return got
