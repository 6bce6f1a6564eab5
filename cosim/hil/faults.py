"""Injected faults in real time: the compiled manipulator (`cosim.step.faults`) in front of one
process's bus.

Both points of the manipulator (enqueue and delivery) sit at the sender, since a process applies
the faults of its own transmissions. `send(origin, msg)` replaces the bus's send: the enqueue
side (delay, duplication, reordering, silence) and, once the frame is due, the delivery side
(loss: the frame is never sent; a bit flip: a flipped copy is sent) before `transmit(msg)`. The
manipulator's bus time is the process's step k (`step`) plus the wall time since that step
began, so a delay of d steps holds a frame d * dt of wall time in a heap; `release()` lets out
what is due (the loop calls it whenever it wakes; `wait(now, longest)`: how long it may sleep).
`step(k)` when the process learns that step k has begun (the plant side at the step's start, a
controller at SYNC(k) or its own sensor frame), before the step's frames: silences, babbling and
injected arrays start and stop there, and a reordered frame whose successor never came goes out
after the step following its own, as in lockstep. Same seed, same stream: the same decisions for
the same frames in the same order (the order itself follows the wall clock, so runs are not
bit-identical).
"""
from __future__ import annotations

import heapq
import time
from typing import Callable

import can
import numpy as np

from wmr_cosim.bus.compiled.frames import FL_BRS, FL_ESI, FL_EXT, FL_FD, FL_RTR, make_frames
from wmr_cosim.timebase import to_ns

from ..step import faults as kf
from ..step.events import format_events, make_events
from ..step.faultview import FaultManipulator

__all__ = ["RealtimeFaults"]


def _flags(msg: can.Message) -> int:
    return ((FL_FD if msg.is_fd else 0) | (FL_BRS if msg.bitrate_switch else 0)
            | (FL_ESI if msg.error_state_indicator else 0) | (FL_EXT if msg.is_extended_id else 0)
            | (FL_RTR if msg.is_remote_frame else 0))


def _message(fid: int, flags: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=int(fid), is_extended_id=bool(flags & FL_EXT), is_fd=bool(flags & FL_FD),
                       bitrate_switch=bool(flags & FL_BRS), error_state_indicator=bool(flags & FL_ESI),
                       is_remote_frame=bool(flags & FL_RTR), dlc=len(data), data=bytearray(data))


class RealtimeFaults:
    """The compiled manipulator in front of one real-time process's bus (module docstring)."""

    def __init__(self, cfg, *, seed: int, dt: float, names: list[str], catalog, weight_shape: tuple[int, int],
                 event: Callable, set_offline: Callable, transmit: Callable, stream: tuple[int, ...] = (),
                 clock: Callable[[], float] = time.monotonic):
        self.transmit = transmit
        self.clock = clock
        self.event = event  # event(t [s], text, level)
        self.set_offline = set_offline  # set_offline(side, r, bool)
        self.dt = dt
        self.dt_ns = to_ns(dt)
        self.names = list(names)
        self.k = -1
        self.wall_k = clock()
        self.heap: list[tuple[int, int, int, can.Message]] = []
        self._seq = 0
        self.fm = FaultManipulator(cfg, seed=seed, dt=dt, names=names, catalog=catalog, weight_shape=weight_shape,
                                   stream=stream)
        self.F = self.fm.F
        self.E = make_events(10_000)
        self.Q = make_frames(64)
        self._buf = np.zeros(64, np.uint8)
        self._offline = self.F.offline.copy()

    def now_ns(self, wall: float | None = None) -> int:
        wall = self.clock() if wall is None else wall
        return max(0, self.k) * self.dt_ns + max(0, int((wall - self.wall_k) * 1e9))

    # -- the compiled calls and what comes out of them -----------------------------------------
    def _data(self, msg) -> tuple[int, np.ndarray]:
        n = min(len(msg.data), 64)
        self._buf[:n] = np.frombuffer(bytes(msg.data[:n]), np.uint8)
        return n, self._buf

    def _push_q(self) -> None:
        Q = self.Q
        for i in range(int(Q.n[0])):
            n = int(Q.dlen[i])
            self._push(int(Q.t[i]), int(Q.origin[i]), _message(int(Q.fid[i]), int(Q.flags[i]), Q.data[i, :n].tobytes()))
        Q.n[0] = 0

    def _push(self, t_ns: int, origin: int, msg: can.Message) -> None:
        self._seq += 1
        heapq.heappush(self.heap, (int(t_ns), self._seq, origin, msg))

    def _events(self) -> None:
        E = self.E
        if int(E.n[0]):
            for t, text, level in format_events(E, self.fm.event_table, self.dt):
                self.event(t, text, level)
            E.n[0] = 0
        F = self.F
        if F.iv[kf.F_OFF_CHANGED]:
            F.iv[kf.F_OFF_CHANGED] = 0
            for side in range(2):
                for r in range(F.offline.shape[1]):
                    if F.offline[side, r] != self._offline[side, r]:
                        self.set_offline(("controller", "plant")[side], r, bool(F.offline[side, r]))
            self._offline[:] = F.offline

    # -- the interface ---------------------------------------------------------------------------
    def step(self, k: int) -> None:
        if k <= self.k:
            return
        self.k, self.wall_k = k, self.clock()
        if k > 0:
            kf.fault_end_step(self.F, np.int64(k - 1), self.Q)
            self._push_q()
        kf.fault_begin_step(self.F, self.E, np.int64(k), self.Q)
        self._push_q()
        self._events()
        if self.fm.next_injection(k) == k:
            self.fm.inject(k, lambda fid, flags, data, origin, t_ns: self._push(t_ns, origin, _message(fid, flags, data)))
        self.release()

    def send(self, origin: int, msg) -> None:
        n, data = self._data(msg)
        kf.fault_send(self.F, np.int64(origin), np.int64(msg.arbitration_id), np.int64(_flags(msg)), np.int64(n),
                      data, np.int64(self.now_ns()), self.Q)
        self._push_q()
        self.release()

    def observe(self, msg) -> None:
        n, data = self._data(msg)
        kf.fault_observe(self.F, np.int64(msg.arbitration_id), np.int64(n), data)

    def release(self, wall: float | None = None) -> int:
        """Send every frame that is due; returns how many went out."""
        heap = self.heap
        if not heap:
            return 0
        lim = self.now_ns(wall)
        out = 0
        while heap and heap[0][0] <= lim:
            t_ns, _, origin, msg = heapq.heappop(heap)
            n, data = self._data(msg)
            keep = kf.fault_deliver(self.F, self.E, np.int64(origin), np.int64(msg.arbitration_id), np.int64(n), data,
                                    np.int64(self.k), np.int64(t_ns), self.Q)
            self._push_q()  # a babbler's next frame
            self._events()
            if keep == 0:
                continue
            if keep == 2:
                msg = _message(msg.arbitration_id, _flags(msg), self.F.flip[:n].tobytes())
            self.transmit(msg)
            out += 1
        return out

    def wait(self, now: float, longest: float) -> float:
        """How long the loop may block before the next delayed frame is due."""
        if not self.heap:
            return longest
        due = self.wall_k + (self.heap[0][0] - max(0, self.k) * self.dt_ns) * 1e-9
        return min(longest, max(0.0, due - now))

    @property
    def pending(self) -> int:
        return len(self.heap)

    def report(self) -> dict:
        return self.fm.report()

    def totals(self) -> dict[str, int]:
        return self.fm.totals()
