"""candump ``-L`` text of a frame buffer, compiled: byte for byte the lines of `bus.log.CandumpWriter`.

``candump_lines(F, start, stop, chan, first, out, pos, epoch=0) -> (end, i)`` writes the lines of frames
[start, stop) of a `Frames` buffer into ``out[pos:]`` and returns the end of the text and the
first frame not written (``stop`` unless ``out`` had no room for a longest line, `line_max`).
A frame's line is what `CandumpWriter` writes for it as the `can.Message` of
``bus.compiled.frames.to_messages`` (``timestamp = t_ns * 1e-9``)::

    (1.234567) vcan0 123#DEADBEEF R          classic: 3 hex digits, or 8 with FL_EXT
    (1.234567) vcan0 1ABCDEF0##1DEADBEEF T   FD: '#' and the flag digit (BRS 1 | ESI 2); FL_TX: T
    (1.234567) vcan0 123#R R                 remote (no data)
    (1.234567) vcan0 20000080#0011           error frame (CAN_ERR_FLAG | CAN_ERR_BUSERROR), no R/T

* The time stamp is ``'%f' % ts`` of the double ``ts = float(t_ns) * 1e-9``: the exact binary
  value of that double rounded to 6 decimals, ties to even (Python's correctly rounded
  formatting), computed here in integers (`format_time`), for every int64 ``t_ns``.
* ``epoch`` (whole seconds, `bus.logtime`): the stamp is that text with ``epoch`` added in
  decimal (`format_stamp`: ``bus.logtime.stamp_text(ts, epoch)``, `CandumpWriter`'s ``epoch``);
  0 writes ``'%f' % ts`` itself.
* The first-time-stamp rule: ``first[0]`` (float64, NaN = no frame yet) is set to the first
  frame's time stamp; a later frame stamped before it is written with it.
* ``chan`` is the interface name as bytes (`channel_bytes`: python-can's ``can<N>`` for a
  number). Data bytes are upper-case hex, ``dlen`` of them (clamped to 0..64).

No allocation, no exceptions: the caller sizes ``out`` (`line_max` bytes a frame at most).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .frames import FL_BRS, FL_ERR, FL_ESI, FL_EXT, FL_FD, FL_RTR, FL_TX, MAX_DATA

__all__ = ["candump_lines", "format_time", "format_stamp", "channel_bytes", "line_max", "ERR_ID"]

ERR_ID = 0x20000080  # python-can: CAN_ERR_FLAG | CAN_ERR_BUSERROR
_LINE_FIXED = 24 + 2 + 12 + 3 + 2 * MAX_DATA + 3  # '(' time ')' ' ' ... ' ' id '#' '#F' data ' R\n'
_HEX = np.frombuffer(b"0123456789ABCDEF", np.uint8).copy()


def channel_bytes(channel: str | int) -> np.ndarray:
    """The interface name of the lines (CandumpWriter's rule: a number N is ``canN``) as uint8."""
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        channel = f"can{channel}"
    return np.frombuffer(str(channel).encode("utf-8"), np.uint8).copy()


def line_max(chan: np.ndarray) -> int:
    """The longest line a frame can give on interface `chan`."""
    return _LINE_FIXED + int(chan.shape[0])


@njit(cache=True, nogil=True)
def _round_micro(a):
    """round-half-even(a * 10**6) of a finite double a >= 0 with a * 10**6 < 2**62, exactly."""
    if a == 0.0:
        return np.int64(0)
    mant, ex = math.frexp(a)  # a = mant * 2**ex, 0.5 <= mant < 1
    m = np.int64(mant * 9007199254740992.0)  # 53-bit integer, exact
    e = ex - 53
    # a * 10**6 = P * 2**(e + 6) with P = m * 5**6 (< 2**67): P in two limbs, hi * 2**32 + lo
    ml = m & 0x3FFFFFF
    mh = m >> 26
    pa = ml * 15625
    pb = mh * 15625
    c = ((pb & 63) << 26) + pa
    hi = (pb >> 6) + (c >> 32)
    lo = c & 0xFFFFFFFF
    s = -(e + 6)
    if s <= 0:
        return ((hi << 32) | lo) << (-s)
    if s >= 68:  # P < 2**67 <= half of 2**s
        return np.int64(0)
    cmp = 0  # remainder vs half of 2**s: -1 below, 0 equal, 1 above
    if s >= 32:
        k = s - 32
        q = hi >> k
        if k == 0:
            cmp = 1 if lo > 0x80000000 else (0 if lo == 0x80000000 else -1)
        else:
            rh = hi & ((np.int64(1) << k) - 1)
            hh = np.int64(1) << (k - 1)
            if rh > hh or (rh == hh and lo > 0):
                cmp = 1
            elif rh == hh and lo == 0:
                cmp = 0
            else:
                cmp = -1
    else:
        q = (hi << (32 - s)) | (lo >> s)
        rem = lo & ((np.int64(1) << s) - 1)
        half = np.int64(1) << (s - 1)
        cmp = 1 if rem > half else (0 if rem == half else -1)
    if cmp > 0 or (cmp == 0 and (q & 1) == 1):
        q += 1
    return q


@njit(cache=True, nogil=True)
def format_time(x, out, pos):
    """``'%f' % x`` of a finite double with |x| < 4.6e12 into out[pos:]; the end."""
    neg = x < 0.0 or (x == 0.0 and math.copysign(1.0, x) < 0.0)
    n = _round_micro(abs(x))
    if neg:
        out[pos] = 45  # '-'
        pos += 1
    ip = n // 1000000
    fp = n - ip * 1000000
    # integer part
    digits = 1
    v = ip
    while v >= 10:
        v //= 10
        digits += 1
    v = ip
    for j in range(digits - 1, -1, -1):
        out[pos + j] = 48 + v % 10
        v //= 10
    pos += digits
    out[pos] = 46  # '.'
    pos += 1
    for j in range(5, -1, -1):
        out[pos + j] = 48 + fp % 10
        fp //= 10
    return pos + 6


@njit(cache=True, nogil=True)
def format_stamp(x, epoch, out, pos):
    """``bus.logtime.stamp_text(x, epoch)`` of a finite double with |x| < 4.6e12 into out[pos:]; the end.
    ``'%f' % x`` rounded to whole microseconds (`_round_micro`), ``epoch`` seconds added to them."""
    if epoch == 0:
        return format_time(x, out, pos)
    n = _round_micro(abs(x))
    if x < 0.0:
        n = -n
    n += np.int64(epoch) * 1000000
    if n < 0:
        out[pos] = 45  # '-'
        pos += 1
        n = -n
    ip = n // 1000000
    fp = n - ip * 1000000
    digits = 1  # (counted by powers of ten and written with one division a digit: the epoch's ten digits)
    p = np.int64(10)
    while p <= ip and digits < 18:
        p *= 10
        digits += 1
    v = ip
    for j in range(digits - 1, -1, -1):
        q = v // 10
        out[pos + j] = 48 + (v - 10 * q)
        v = q
    pos += digits
    out[pos] = 46  # '.'
    pos += 1
    for j in range(5, -1, -1):
        q = fp // 10
        out[pos + j] = 48 + (fp - 10 * q)
        fp = q
    return pos + 6


@njit(cache=True, nogil=True)
def _hex(v, width, out, pos):
    """``f"{v:0{width}X}"`` (a negative v: '-' and width - 1 digits, as Python)."""
    if v < 0:
        out[pos] = 45
        pos += 1
        v = -v
        width -= 1
    digits = 1
    w = v
    while w >= 16:
        w >>= 4
        digits += 1
    if digits < width:
        digits = width
    for j in range(digits - 1, -1, -1):
        out[pos + j] = _HEX[v & 15]
        v >>= 4
    return pos + digits


@njit(cache=True, nogil=True)
def candump_lines(F, start, stop, chan, first, out, pos, epoch=0):
    """The candump -L lines of frames [start, stop) into out[pos:]: (end of text, next frame)."""
    room = out.shape[0]
    need = _LINE_FIXED + chan.shape[0]
    nch = chan.shape[0]
    i = start
    while i < stop:
        if pos + need > room:
            break
        ts = np.float64(F.t[i]) * 1e-9
        if math.isnan(first[0]):
            first[0] = ts
        elif ts < first[0]:
            ts = first[0]
        fl = np.int64(F.flags[i])
        out[pos] = 40  # '('
        pos = format_stamp(ts, epoch, out, pos + 1)
        out[pos] = 41  # ')'
        out[pos + 1] = 32
        pos += 2
        for j in range(nch):
            out[pos + j] = chan[j]
        pos += nch
        out[pos] = 32
        pos += 1
        err = (fl & FL_ERR) != 0
        if err:
            pos = _hex(np.int64(ERR_ID), 8, out, pos)
        elif fl & FL_EXT:
            pos = _hex(np.int64(F.fid[i]), 8, out, pos)
        else:
            pos = _hex(np.int64(F.fid[i]), 3, out, pos)
        out[pos] = 35  # '#'
        pos += 1
        if fl & FL_RTR:
            out[pos] = 82  # 'R'
            pos += 1
        else:
            if fl & FL_FD:
                out[pos] = 35
                out[pos + 1] = _HEX[(1 if fl & FL_BRS else 0) | (2 if fl & FL_ESI else 0)]
                pos += 2
            n = np.int64(F.dlen[i])
            if n < 0:
                n = 0
            elif n > MAX_DATA:
                n = MAX_DATA
            row = F.data[i]
            for j in range(n):
                b = row[j]
                out[pos] = _HEX[b >> 4]
                out[pos + 1] = _HEX[b & 15]
                pos += 2
        if not err:
            out[pos] = 32
            out[pos + 1] = 84 if fl & FL_TX else 82  # 'T' sent, 'R' received
            pos += 2
        out[pos] = 10
        pos += 1
        i += 1
    return pos, i
