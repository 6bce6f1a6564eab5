"""The time base of the CAN logs: simulated seconds shifted by a fixed epoch.

A lockstep run's frames carry simulated time (0 at the run's start). Its candump log stamps
them ``epoch + t``, with the fixed epoch `LOG_EPOCH` = 946 684 800 s, 2000-01-01 00:00:00 UTC,
in every run (so logs stay bit-reproducible)::

    (946684800.000049) vcan0 010##1... R         the SYNC of step 0, t = 49 us

Why an epoch: can-utils' ``log2asc`` takes a zero time stamp for "not started yet": on a log
stamped from 0 it repeats its ASC header before every frame of the first second and writes
0.000000 stamps; and tools that show absolute times showed 1970. Why this one:

* a round instant, midnight UTC: a tool's time of day (in UTC) is the simulated time
  (00:00:12.345 is t = 12.345 s), and a whole second, so ``stamp - epoch`` is exact in decimal;
* plainly no real date of this project: a real-time run or a capture of ``can0`` is stamped in
  wall-clock time (after 2001), a lockstep run on 2000-01-01; the review's rule (stamps from
  2001 on are wall-clock time, `cosim.review`) keeps telling them apart;
* below 2**31 (32-bit ``time_t`` tools) and small enough that a double still resolves 0.12 us.

The candump text is exact: the stamp is ``'%f' % t`` (the double t rounded to 6 decimals, as
before) with the epoch's whole seconds added in decimal (`stamp_text`; the compiled writer,
`bus.compiled.candump`, computes the same digits in integers). Readers take the epoch off again
(`parse_stamp`, exactly for candump text) when they know it: a run records it in its manifest
(``"log_epoch"``, `cosim.records.rundir.log_epoch_of`); a log without that record (runs made
before the epoch, real-time runs, hardware captures) is read with epoch 0, as written.
ASC, BLF and MF4 logs hold ``epoch + t`` as absolute times (their start dates are 2000-01-01);
an MF4 of a known epoch has the epoch as its start time and simulated seconds on its time axis.
"""
from __future__ import annotations

import math

__all__ = ["LOG_EPOCH", "stamp_text", "parse_stamp", "check_epoch"]

LOG_EPOCH = 946_684_800  # s, Unix time of 2000-01-01T00:00:00Z: the candump time of simulated t = 0
MAX_EPOCH = 4_102_444_800  # 2100-01-01: an epoch beyond is no time base any tool reads


def check_epoch(epoch) -> int:
    """`epoch` as an int: whole seconds, 0 <= epoch < 2100-01-01 (ValueError, one line, otherwise)."""
    if isinstance(epoch, bool) or not isinstance(epoch, int) or not 0 <= epoch < MAX_EPOCH:
        raise ValueError(f"log epoch {epoch!r}: must be whole seconds of Unix time, 0 <= epoch < {MAX_EPOCH}")
    return epoch


def stamp_text(ts: float, epoch: int = 0) -> str:
    """The candump time stamp of `ts` seconds after `epoch`: ``'%f' % ts`` with `epoch` added in decimal
    (epoch 0: ``'%f' % ts`` itself; a time stamp that is not finite is written as it is)."""
    s = f"{ts:f}"
    if not epoch or not math.isfinite(ts):
        return s
    neg = s[0] == "-"
    ip, _, fp = s.lstrip("-").partition(".")
    n = int(ip) * 1_000_000 + int(fp)
    v = (-n if neg else n) + epoch * 1_000_000
    sign = "-" if v < 0 else ""
    v = abs(v)
    return f"{sign}{v // 1_000_000}.{v % 1_000_000:06d}"


def parse_stamp(text: str, epoch: int = 0) -> float:
    """Seconds after `epoch` of a candump time stamp's text (without the parentheses): for a stamp
    at or after the epoch, the float of the decimal difference (the float a log written with epoch 0
    gave); ValueError for text that is no number."""
    if epoch:
        ip, dot, fp = text.partition(".")
        if ip.isdigit() and (not dot or fp.isdigit()) and int(ip) >= epoch:
            return float(f"{int(ip) - epoch}.{fp or '0'}")
        return float(text) - epoch
    return float(text)
