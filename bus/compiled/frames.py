"""Frame buffers for compiled code: structure-of-arrays records, never `can.Message` objects.

A `Frames` buffer of capacity N holds frames as arrays (docs/compiled-step.md, "Frame
records"). `frames_append` and `frames_clear` are compiled; `to_messages` and
`from_messages` are the Python edges (python-can in real time, log readers, tests).
"""
from __future__ import annotations

from typing import Iterable, NamedTuple

import can
import numpy as np
from numba import njit

__all__ = ["Frames", "make_frames", "frames_append", "frames_clear", "to_messages", "from_messages",
           "FL_FD", "FL_BRS", "FL_ESI", "FL_EXT", "FL_RTR", "FL_ERR", "FL_TX", "flags_of", "MAX_DATA"]

FL_FD, FL_BRS, FL_ESI, FL_EXT, FL_RTR, FL_ERR = 1, 2, 4, 8, 16, 32
FL_TX = 64  # a frame this node sent (python-can ``is_rx`` False; candump's " T"): logs only
MAX_DATA = 64


class Frames(NamedTuple):
    n: np.ndarray  # int64[1]: frames in use
    fid: np.ndarray  # int32[N]
    flags: np.ndarray  # uint8[N]
    dlen: np.ndarray  # int16[N]
    origin: np.ndarray  # int16[N]: -1 master, r >= 0 node r, -2 injected, -3 - i babbler i
    wire: np.ndarray  # int16[N]
    t: np.ndarray  # int64[N] ns
    t2: np.ndarray  # int64[N] ns
    data: np.ndarray  # uint8[N, 64]


def make_frames(capacity: int) -> Frames:
    n = int(capacity)
    return Frames(np.zeros(1, np.int64), np.zeros(n, np.int32), np.zeros(n, np.uint8), np.zeros(n, np.int16),
                  np.zeros(n, np.int16), np.zeros(n, np.int16), np.zeros(n, np.int64), np.zeros(n, np.int64),
                  np.zeros((n, MAX_DATA), np.uint8))


@njit(cache=True, nogil=True, inline="always")
def frames_append(F, fid, flags, dlen, data, origin, wire, t):
    """Append one frame (the first `dlen` bytes of `data`); its index, or -1 if F is full."""
    i = F.n[0]
    if i >= F.fid.shape[0]:
        return -1
    F.fid[i] = fid
    F.flags[i] = flags
    F.dlen[i] = dlen
    F.origin[i] = origin
    F.wire[i] = wire
    F.t[i] = t
    F.t2[i] = 0
    row = F.data[i]
    for j in range(dlen):
        row[j] = data[j]
    for j in range(dlen, row.shape[0]):
        row[j] = 0
    F.n[0] = i + 1
    return i


@njit(cache=True, nogil=True, inline="always")
def frames_clear(F):
    F.n[0] = 0


def flags_of(msg: can.Message) -> int:
    return ((FL_FD if msg.is_fd else 0) | (FL_BRS if msg.bitrate_switch else 0)
            | (FL_ESI if msg.error_state_indicator else 0) | (FL_EXT if msg.is_extended_id else 0)
            | (FL_RTR if msg.is_remote_frame else 0) | (FL_ERR if msg.is_error_frame else 0)
            | (0 if msg.is_rx else FL_TX))


def to_messages(F: Frames, start: int = 0, stop: int | None = None, *, time_scale: float = 1e-9) -> list[can.Message]:
    """The frames [start, stop) as python-can messages (timestamp = t * time_scale)."""
    stop = int(F.n[0]) if stop is None else stop
    out = []
    for i in range(start, stop):
        fl = int(F.flags[i])
        n = int(F.dlen[i])
        out.append(can.Message(timestamp=int(F.t[i]) * time_scale, arbitration_id=int(F.fid[i]),
                               is_extended_id=bool(fl & FL_EXT), is_remote_frame=bool(fl & FL_RTR),
                               is_error_frame=bool(fl & FL_ERR), is_fd=bool(fl & FL_FD),
                               bitrate_switch=bool(fl & FL_BRS), error_state_indicator=bool(fl & FL_ESI),
                               is_rx=not fl & FL_TX, dlc=n, data=bytearray(F.data[i, :n].tobytes())))
    return out


def from_messages(msgs: Iterable[can.Message], capacity: int | None = None, *, origin: int = -1,
                  time_scale: float = 1e-9) -> Frames:
    """A buffer holding `msgs` (data beyond 64 bytes is cut: callers count such frames first)."""
    msgs = list(msgs)
    F = make_frames(len(msgs) if capacity is None else capacity)
    for m in msgs:
        d = np.frombuffer(bytes(m.data[:MAX_DATA]), np.uint8)
        t = int(round((m.timestamp or 0.0) / time_scale))
        if frames_append(F, m.arbitration_id, flags_of(m), len(d), d, origin, 0, t) < 0:
            raise ValueError("frame buffer full")
    return F
