"""FMI-LS-BUS CAN operations, compiled: decoder into `Frames` + operation rows, and encoders.

The byte layouts and the problem rules are those of `bus.lsbus` (the readable twin, which
the tests hold this module to, byte for byte and problem for problem).

Decoding one Binary value (``Rx`` of a bus simulation, ``Tx_Data`` of a Network FMU)::

    R = make_op_rows(64); F = make_frames(64)
    pos = lsbus_decode(buf, 0, nbytes, F, R, origin, wire, t_ns)
    # pos == nbytes: everything read; pos < nbytes: F or R was full, clear and call again from pos

Every operation and every problem appends one row to ``R.rows`` (int64, ``R.n[0]`` in use), in
buffer order; CAN and CAN FD Transmit operations also append their frame to ``F`` (with
``origin``, ``wire`` and ``t``), so the rows keep the order of frames and other operations::

    column   OP_CODE          OP_A          OP_B             OP_C               OP_D        OP_OFF  OP_LEN
    0x10/11  op code          frame index   id               flags (FL_*)       DL          offset  length
    0x12     0x12             id            ide | sec << 1   sdt | vcid << 8    af          offset  length  (data at offset + 22)
    0x20/30  op code          id            0                0                  0           offset  length
    0x31     0x31             id            error code       error flag         is sender   offset  length
    0x40     0x40             kind          value            0                  0           offset  length
    0x41     0x41             status        0                0                  0           offset  length
    0x42     0x42             0             0                0                  0           offset  length
    0x01     0x01             DL            0                0                  0           offset  length  (data at offset + 10)
    problem  -(reason code)   op code (-1 if none could be read)                                offset  length

Reason codes are ``bus.lsbus.PROBLEMS`` index + 1. A problem row's bytes (``buf[off:off+len]``)
are what the receiver returns in a Format Error (`lsbus_put_format_error`).

Encoders append one operation to ``out`` at ``pos`` and return the new end, or -1 (and write
nothing) when ``out`` has no room: `lsbus_put_frame` (frame i of a `Frames` buffer: CAN FD
Transmit if FL_FD, else CAN Transmit with FL_RTR), `lsbus_put_transmit` (the same from
values), `lsbus_put_confirm`, `lsbus_put_arbitration_lost`, `lsbus_put_bus_error`,
`lsbus_put_configuration`, `lsbus_put_status`, `lsbus_put_wakeup`, `lsbus_put_format_error`,
`lsbus_put_xl`. No allocation, no exceptions.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from .frames import FL_BRS, FL_ESI, FL_EXT, FL_FD, FL_RTR, Frames, frames_append

__all__ = ["OpRows", "make_op_rows", "lsbus_decode", "lsbus_put_frame", "lsbus_put_transmit", "lsbus_put_confirm",
           "lsbus_put_arbitration_lost", "lsbus_put_bus_error", "lsbus_put_configuration", "lsbus_put_status",
           "lsbus_put_wakeup", "lsbus_put_format_error", "lsbus_put_xl", "decoded_of",
           "OP_CODE", "OP_A", "OP_B", "OP_C", "OP_D", "OP_OFF", "OP_LEN", "NCOL"]

OP_CODE, OP_A, OP_B, OP_C, OP_D, OP_OFF, OP_LEN = 0, 1, 2, 3, 4, 5, 6
NCOL = 7

# reason codes: bus.lsbus.PROBLEMS index + 1
_TRUNCATED, _BAD_LENGTH, _UNKNOWN, _LEN_MISMATCH, _BAD_BOOL, _BAD_ID, _BAD_DL, _BAD_EC, _BAD_EF, _BAD_STATUS, \
    _BAD_KIND, _BAD_VALUE = 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12


class OpRows(NamedTuple):
    n: np.ndarray  # int64[1]: rows in use
    rows: np.ndarray  # int64[M, NCOL]


def make_op_rows(capacity: int) -> OpRows:
    return OpRows(np.zeros(1, np.int64), np.zeros((int(capacity), NCOL), np.int64))


@njit(cache=True, nogil=True)
def _u16(b, p):
    return np.int64(b[p]) | (np.int64(b[p + 1]) << 8)


@njit(cache=True, nogil=True)
def _u32(b, p):
    return np.int64(b[p]) | (np.int64(b[p + 1]) << 8) | (np.int64(b[p + 2]) << 16) | (np.int64(b[p + 3]) << 24)


@njit(cache=True, nogil=True)
def _w16(b, p, v):
    b[p] = v & 0xFF
    b[p + 1] = (v >> 8) & 0xFF


@njit(cache=True, nogil=True)
def _w32(b, p, v):
    b[p] = v & 0xFF
    b[p + 1] = (v >> 8) & 0xFF
    b[p + 2] = (v >> 16) & 0xFF
    b[p + 3] = (v >> 24) & 0xFF


@njit(cache=True, nogil=True)
def _row(R, code, a, b, c, d, off, ln):
    i = R.n[0]
    r = R.rows[i]
    r[OP_CODE] = code
    r[OP_A] = a
    r[OP_B] = b
    r[OP_C] = c
    r[OP_D] = d
    r[OP_OFF] = off
    r[OP_LEN] = ln
    R.n[0] = i + 1


@njit(cache=True, nogil=True)
def _fd_length_ok(dl):
    if dl <= 8:
        return True
    return dl == 12 or dl == 16 or dl == 20 or dl == 24 or dl == 32 or dl == 48 or dl == 64


@njit(cache=True, nogil=True)
def _id_ok(ident, ide):
    if ide:
        return ident <= 0x1FFFFFFF
    return ident <= 0x7FF


@njit(cache=True, nogil=True)
def _check(buf, p, code, n):
    """0 or the reason code of one framed operation (the rules of bus.lsbus._decode_one)."""
    if code == 0x10:
        if n < 16:
            return _LEN_MISMATCH
        dl = _u16(buf, p + 14)
        if n != 16 + dl:
            return _LEN_MISMATCH
        if buf[p + 12] > 1 or buf[p + 13] > 1:
            return _BAD_BOOL
        if not _id_ok(_u32(buf, p + 8), buf[p + 12]):
            return _BAD_ID
        if dl > 8:
            return _BAD_DL
        return 0
    if code == 0x11:
        if n < 17:
            return _LEN_MISMATCH
        dl = _u16(buf, p + 15)
        if n != 17 + dl:
            return _LEN_MISMATCH
        if buf[p + 12] > 1 or buf[p + 13] > 1 or buf[p + 14] > 1:
            return _BAD_BOOL
        if not _id_ok(_u32(buf, p + 8), buf[p + 12]):
            return _BAD_ID
        if not _fd_length_ok(dl):
            return _BAD_DL
        return 0
    if code == 0x12:
        if n < 22:
            return _LEN_MISMATCH
        dl = _u16(buf, p + 20)
        if n != 22 + dl:
            return _LEN_MISMATCH
        if buf[p + 12] > 1 or buf[p + 13] > 1:
            return _BAD_BOOL
        if not _id_ok(_u32(buf, p + 8), buf[p + 12]):
            return _BAD_ID
        if dl < 1 or dl > 2048:
            return _BAD_DL
        return 0
    if code == 0x20 or code == 0x30:
        if n != 12:
            return _LEN_MISMATCH
        if _u32(buf, p + 8) > 0x1FFFFFFF:
            return _BAD_ID
        return 0
    if code == 0x31:
        if n != 15:
            return _LEN_MISMATCH
        if _u32(buf, p + 8) > 0x1FFFFFFF:
            return _BAD_ID
        if buf[p + 12] < 1 or buf[p + 12] > 6:
            return _BAD_EC
        if buf[p + 13] < 1 or buf[p + 13] > 2:
            return _BAD_EF
        if buf[p + 14] > 1:
            return _BAD_BOOL
        return 0
    if code == 0x40:
        if n < 9:
            return _LEN_MISMATCH
        kind = buf[p + 8]
        if kind >= 1 and kind <= 3:
            if n != 13:
                return _LEN_MISMATCH
            if _u32(buf, p + 9) == 0:
                return _BAD_VALUE
            return 0
        if kind == 4:
            if n != 10:
                return _LEN_MISMATCH
            if buf[p + 9] < 1 or buf[p + 9] > 2:
                return _BAD_VALUE
            return 0
        return _BAD_KIND
    if code == 0x41:
        if n != 9:
            return _LEN_MISMATCH
        if buf[p + 8] < 1 or buf[p + 8] > 3:
            return _BAD_STATUS
        return 0
    if code == 0x42:
        return 0 if n == 8 else _LEN_MISMATCH
    if code == 0x01:
        if n < 10:
            return _LEN_MISMATCH
        if n != 10 + _u16(buf, p + 8):
            return _LEN_MISMATCH
        return 0
    return _UNKNOWN


@njit(cache=True, nogil=True)
def lsbus_decode(buf, start, stop, F, R, origin, wire, t):
    """Read the operations in buf[start:stop] into F and R; return where reading stopped.

    The return value is `stop` when every byte was read (as operations or problem rows), less
    when F or R filled up: the operation there was not read and the caller continues from it."""
    pos = start
    cap = R.rows.shape[0]
    fcap = F.fid.shape[0]
    while pos < stop:
        if R.n[0] >= cap:
            return pos
        left = stop - pos
        if left < 8:
            _row(R, -_TRUNCATED, -1, 0, 0, 0, pos, left)
            return stop
        code = _u32(buf, pos)
        n = _u32(buf, pos + 4)
        if n < 8 or n > left:
            _row(R, -_BAD_LENGTH, code, 0, 0, 0, pos, left)
            return stop
        why = _check(buf, pos, code, n)
        if why != 0:
            _row(R, -why, code, 0, 0, 0, pos, n)
        elif code == 0x10 or code == 0x11:
            if F.n[0] >= fcap:
                return pos
            ident = _u32(buf, pos + 8)
            if code == 0x11:
                dl = _u16(buf, pos + 15)
                fl = FL_FD
                if buf[pos + 13]:
                    fl |= FL_BRS
                if buf[pos + 14]:
                    fl |= FL_ESI
                d0 = pos + 17
            else:
                dl = _u16(buf, pos + 14)
                fl = 0
                if buf[pos + 13]:
                    fl |= FL_RTR
                d0 = pos + 16
            if buf[pos + 12]:
                fl |= FL_EXT
            i = frames_append(F, ident, fl, dl, buf[d0:d0 + dl], origin, wire, t)
            _row(R, code, i, ident, fl, dl, pos, n)
        elif code == 0x12:
            _row(R, code, _u32(buf, pos + 8), np.int64(buf[pos + 12]) | (np.int64(buf[pos + 13]) << 1),
                 np.int64(buf[pos + 14]) | (np.int64(buf[pos + 15]) << 8), _u32(buf, pos + 16), pos, n)
        elif code == 0x20 or code == 0x30:
            _row(R, code, _u32(buf, pos + 8), 0, 0, 0, pos, n)
        elif code == 0x31:
            _row(R, code, _u32(buf, pos + 8), buf[pos + 12], buf[pos + 13], buf[pos + 14], pos, n)
        elif code == 0x40:
            if buf[pos + 8] == 4:
                _row(R, code, 4, buf[pos + 9], 0, 0, pos, n)
            else:
                _row(R, code, buf[pos + 8], _u32(buf, pos + 9), 0, 0, pos, n)
        elif code == 0x41:
            _row(R, code, buf[pos + 8], 0, 0, 0, pos, n)
        elif code == 0x42:
            _row(R, code, 0, 0, 0, 0, pos, n)
        else:  # 0x01
            _row(R, code, _u16(buf, pos + 8), 0, 0, 0, pos, n)
        pos += n
    return pos


@njit(cache=True, nogil=True)
def _head(out, pos, code, n):
    if pos < 0 or pos + n > out.shape[0]:
        return -1
    _w32(out, pos, code)
    _w32(out, pos + 4, n)
    return pos


@njit(cache=True, nogil=True)
def lsbus_put_transmit(out, pos, fid, flags, dlen, data):
    """CAN FD Transmit (FL_FD) or CAN Transmit of one frame's values; the new end or -1."""
    if flags & FL_FD:
        if _head(out, pos, 0x11, 17 + dlen) < 0:
            return -1
        _w32(out, pos + 8, fid)
        out[pos + 12] = 1 if flags & FL_EXT else 0
        out[pos + 13] = 1 if flags & FL_BRS else 0
        out[pos + 14] = 1 if flags & FL_ESI else 0
        _w16(out, pos + 15, dlen)
        d0 = pos + 17
    else:
        if _head(out, pos, 0x10, 16 + dlen) < 0:
            return -1
        _w32(out, pos + 8, fid)
        out[pos + 12] = 1 if flags & FL_EXT else 0
        out[pos + 13] = 1 if flags & FL_RTR else 0
        _w16(out, pos + 14, dlen)
        d0 = pos + 16
    for j in range(dlen):
        out[d0 + j] = data[j]
    return d0 + dlen


@njit(cache=True, nogil=True)
def lsbus_put_frame(out, pos, F, i):
    """Frame i of F as a Transmit operation; the new end or -1."""
    return lsbus_put_transmit(out, pos, F.fid[i], F.flags[i], F.dlen[i], F.data[i])


@njit(cache=True, nogil=True)
def lsbus_put_confirm(out, pos, fid):
    if _head(out, pos, 0x20, 12) < 0:
        return -1
    _w32(out, pos + 8, fid)
    return pos + 12


@njit(cache=True, nogil=True)
def lsbus_put_arbitration_lost(out, pos, fid):
    if _head(out, pos, 0x30, 12) < 0:
        return -1
    _w32(out, pos + 8, fid)
    return pos + 12


@njit(cache=True, nogil=True)
def lsbus_put_bus_error(out, pos, fid, error_code, error_flag, is_sender):
    if _head(out, pos, 0x31, 15) < 0:
        return -1
    _w32(out, pos + 8, fid)
    out[pos + 12] = error_code
    out[pos + 13] = error_flag
    out[pos + 14] = 1 if is_sender else 0
    return pos + 15


@njit(cache=True, nogil=True)
def lsbus_put_configuration(out, pos, kind, value):
    """Kinds 1..3: a baud rate (u32 bit/s); kind 4: the arbitration-lost behaviour (u8)."""
    if kind == 4:
        if _head(out, pos, 0x40, 10) < 0:
            return -1
        out[pos + 8] = 4
        out[pos + 9] = value
        return pos + 10
    if _head(out, pos, 0x40, 13) < 0:
        return -1
    out[pos + 8] = kind
    _w32(out, pos + 9, value)
    return pos + 13


@njit(cache=True, nogil=True)
def lsbus_put_status(out, pos, status):
    if _head(out, pos, 0x41, 9) < 0:
        return -1
    out[pos + 8] = status
    return pos + 9


@njit(cache=True, nogil=True)
def lsbus_put_wakeup(out, pos):
    if _head(out, pos, 0x42, 8) < 0:
        return -1
    return pos + 8


@njit(cache=True, nogil=True)
def lsbus_put_format_error(out, pos, src, off, n):
    """Format Error carrying src[off:off+n] (the operation that could not be read)."""
    if _head(out, pos, 0x01, 10 + n) < 0:
        return -1
    _w16(out, pos + 8, n)
    for j in range(n):
        out[pos + 10 + j] = src[off + j]
    return pos + 10 + n


@njit(cache=True, nogil=True)
def lsbus_put_xl(out, pos, fid, ide, sec, sdt, vcid, af, data, off, n):
    """CAN XL Transmit with data[off:off+n]."""
    if _head(out, pos, 0x12, 22 + n) < 0:
        return -1
    _w32(out, pos + 8, fid)
    out[pos + 12] = 1 if ide else 0
    out[pos + 13] = 1 if sec else 0
    out[pos + 14] = sdt
    out[pos + 15] = vcid
    _w32(out, pos + 16, af)
    _w16(out, pos + 20, n)
    for j in range(n):
        out[pos + 22 + j] = data[off + j]
    return pos + 22 + n


def decoded_of(buf: np.ndarray, F: Frames, R: OpRows):
    """The rows of R (after `lsbus_decode` of buf) as `bus.lsbus.Decoded` (the Python edge)."""
    from .. import lsbus as L

    raw = bytes(np.asarray(buf, np.uint8))
    ops, problems, offsets = [], [], []
    for r in R.rows[:int(R.n[0])]:
        code, a, b, c, d, off, ln = (int(v) for v in r)
        if code < 0:
            problems.append(L.Problem(off, L.PROBLEMS[-code - 1], raw[off:off + ln]))
            continue
        if code in (0x10, 0x11):
            data = bytes(F.data[a, :d])
            fl = c
            if code == 0x11:
                op = L.CanFdTransmit(b, bool(fl & FL_EXT), bool(fl & FL_BRS), bool(fl & FL_ESI), data)
            else:
                op = L.CanTransmit(b, bool(fl & FL_EXT), bool(fl & FL_RTR), data)
        elif code == 0x12:
            op = L.CanXlTransmit(a, bool(b & 1), bool(b & 2), c & 0xFF, c >> 8, d, raw[off + 22:off + ln])
        elif code == 0x20:
            op = L.Confirm(a)
        elif code == 0x30:
            op = L.ArbitrationLost(a)
        elif code == 0x31:
            op = L.BusError(a, b, c, bool(d))
        elif code == 0x40:
            op = L.Configuration(a, b)
        elif code == 0x41:
            op = L.Status(a)
        elif code == 0x42:
            op = L.Wakeup()
        else:
            op = L.FormatError(raw[off + 10:off + ln])
        ops.append(op)
        offsets.append(off)
    return L.Decoded(ops, problems, offsets)
