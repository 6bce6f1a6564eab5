"""The compiled fault manipulator (`cosim.step.faults` on the arrays of
`cosim.step.faultview.FaultManipulator`) behind the call interface of the Python twin
(`oracles.faults.FaultInjector`), for the unit tests of test_mut_faults.py.

The compiled functions are called as the lockstep chunk and `cosim.hil.faults.RealtimeFaults`
call them: `begin_step(k)` is `fault_begin_step` and then, when due, the injected arrays of
step k (`FaultManipulator.inject`); `send(origin, msg, t_ns)` is `fault_send`;
`deliver(origin, msg, k, t_ns)` is `fault_deliver` (None: lost; `msg` itself: delivered as it
is; a new message with the flipped copy `F.flip`); `end_step(k)` is `fault_end_step`. Whatever
the manipulator queues (the compiled queue `Frames`, or the frames of an injected array) goes
to `enqueue(fid, n_bytes, t_ns, (origin, msg))` in order, as a new `can.Message` of the bytes
and flags the compiled code wrote; events (`E`) go to `event(t, text, level)` with the
view's texts; a change of `F.offline` to `set_offline(side, r, bool)`.

Nothing here decides anything: every decision is the compiled code's. The records are the
view's (`counts`, `totals()`, `report()`, `corrupted_weights`, ...). Two helpers set the
compiled state where a unit test needs a known draw or probability: `fix_draws(u)` (the
current block of uniforms all `u`) and `set_probability(row, values)`.
"""
from __future__ import annotations

from typing import Callable

import heapq

import can
import numpy as np

from wmr_cosim.bus.compiled.frames import FL_BRS, FL_ESI, FL_EXT, FL_FD, FL_RTR, make_frames
from wmr_cosim.cosim.step import faults as kf
from wmr_cosim.cosim.step.events import format_events, make_events
from wmr_cosim.cosim.step.faultview import FaultManipulator

__all__ = ["CompiledFaults", "drive_one_wire", "flags", "message", "key"]

SIDES = ("controller", "plant")


def flags(msg: can.Message) -> int:
    return ((FL_FD if msg.is_fd else 0) | (FL_BRS if msg.bitrate_switch else 0)
            | (FL_ESI if msg.error_state_indicator else 0) | (FL_EXT if msg.is_extended_id else 0)
            | (FL_RTR if msg.is_remote_frame else 0))


def message(fid: int, fl: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=int(fid), is_extended_id=bool(fl & FL_EXT), is_fd=bool(fl & FL_FD),
                       bitrate_switch=bool(fl & FL_BRS), error_state_indicator=bool(fl & FL_ESI),
                       is_remote_frame=bool(fl & FL_RTR), dlc=len(data), data=bytearray(data))


def key(msg: can.Message | None) -> tuple | None:
    """What a frame is on the bus: ID, flags, bytes (python-can compares messages by identity)."""
    return None if msg is None else (msg.arbitration_id, flags(msg), bytes(msg.data))


class CompiledFaults:
    """The compiled manipulator with `FaultInjector`'s calls (module docstring)."""

    def __init__(self, cfg, *, seed: int, dt: float, names: list[str], catalog, enqueue: Callable,
                 weight_shape: tuple[int, int], event: Callable, set_offline: Callable, stream: tuple[int, ...] = ()):
        self.fm = FaultManipulator(cfg, seed=seed, dt=dt, names=names, catalog=catalog, weight_shape=weight_shape,
                                   stream=stream)
        self.F = self.fm.F
        self.dt = dt
        self.enqueue, self.event, self.set_offline = enqueue, event, set_offline
        self.E = make_events(1000)
        self.Q = make_frames(4096)
        self._buf = np.zeros(64, np.uint8)
        self._offline = self.F.offline.copy()

    # -- the calls ----------------------------------------------------------------------------
    def _data(self, msg) -> tuple[int, np.ndarray]:
        n = min(len(msg.data), 64)
        self._buf[:] = 0
        self._buf[:n] = np.frombuffer(bytes(msg.data[:n]), np.uint8)
        return n, self._buf

    def _drain(self) -> None:
        Q = self.Q
        for i in range(int(Q.n[0])):
            n = int(Q.dlen[i])
            m = message(int(Q.fid[i]), int(Q.flags[i]), Q.data[i, :n].tobytes())
            self.enqueue(int(Q.fid[i]), n, int(Q.t[i]), (int(Q.origin[i]), m))
        Q.n[0] = 0
        E = self.E
        if int(E.n[0]):
            for t, text, level in format_events(E, self.fm.event_table, self.dt):
                self.event(t, text, level)
            E.n[0] = 0
        F = self.F
        if F.iv[kf.F_OFF_CHANGED]:
            F.iv[kf.F_OFF_CHANGED] = 0
            for side, r in zip(*np.nonzero(F.offline != self._offline)):
                self.set_offline(SIDES[side], int(r), bool(F.offline[side, r]))
            self._offline[:] = F.offline

    def begin_step(self, k: int) -> None:
        kf.fault_begin_step(self.F, self.E, np.int64(k), self.Q)
        self._drain()
        if self.fm.next_injection(k) == k:
            self.fm.inject(k, lambda fid, fl, data, origin, t_ns: self.enqueue(
                int(fid), len(data), int(t_ns), (int(origin), message(fid, fl, data))))

    def end_step(self, k: int) -> None:
        kf.fault_end_step(self.F, np.int64(k), self.Q)
        self._drain()

    def send(self, origin: int, msg, t_ns: int) -> None:
        n, data = self._data(msg)
        kf.fault_send(self.F, np.int64(origin), np.int64(msg.arbitration_id), np.int64(flags(msg)), np.int64(n), data,
                      np.int64(t_ns), self.Q)
        self._drain()

    def deliver(self, origin: int, msg, k: int, t_ns: int):
        n, data = self._data(msg)
        got = kf.fault_deliver(self.F, self.E, np.int64(origin), np.int64(msg.arbitration_id), np.int64(n), data,
                               np.int64(k), np.int64(t_ns), self.Q)
        self._drain()  # a babbler's next frame, its stop event
        if got == 0:
            return None
        if got == 2:
            return message(msg.arbitration_id, flags(msg), self.F.flip[:n].tobytes())
        return msg

    # -- records (the view's) -----------------------------------------------------------------
    counts = property(lambda self: self.fm.counts)
    corrupted_weights = property(lambda self: self.fm.corrupted_weights)
    babble_frames = property(lambda self: self.fm.babble_frames)
    injected_arrays = property(lambda self: self.fm.injected_arrays)
    injected_frames = property(lambda self: self.fm.injected_frames)
    injected_log = property(lambda self: self.fm.injected_log)
    rng = property(lambda self: self.fm.rng)
    k_start = property(lambda self: int(self.F.iv[kf.F_K_START]))
    k_stop = property(lambda self: int(self.F.iv[kf.F_K_STOP]))
    n_held = property(lambda self: int(self.F.iv[kf.F_N_HELD]))

    def is_silent(self, side: str, r: int) -> bool:
        return self.fm.is_silent(side, r)

    def report(self) -> dict:
        return self.fm.report()

    def totals(self) -> dict[str, int]:
        return self.fm.totals()

    def state(self) -> dict:
        return self.fm.state()

    def load_state(self, st: dict) -> None:
        """The manipulator's state; the sides offline in it are reported to `set_offline` (as the
        Python twin's `load_state` does)."""
        self.fm.load_state(st)
        F = self.F
        for side, r in zip(*np.nonzero(F.offline)):
            self.set_offline(SIDES[side], int(r), True)
        self._offline[:] = F.offline
        F.iv[kf.F_OFF_CHANGED] = 0

    # -- test settings of the compiled state ----------------------------------------------------
    def fix_draws(self, u: float) -> None:
        """Every uniform of the current block is `u` (the next draws, until the block is used up)."""
        self.F.ubuf[:] = u
        self.F.iv[kf.F_UPOS] = 0

    def set_probability(self, row: str, values) -> None:
        """Per-kind probabilities of "loss", "bitflip", "duplicate" or "reorder" (KINDS order)."""
        self.F.p[("loss", "bitflip", "duplicate", "reorder").index(row)] = values


def drive_one_wire(rig, frames_of_step, n_steps: int, dt_ns: int) -> list[tuple]:
    """A one-wire bus in front of a manipulator (`rig.fi`, its queue `rig.queued`): the frames of
    step k (`frames_of_step(k)`: (origin, msg, t_ns)) are sent, then what is due in the step is
    delivered in (time, queue order), 100 us per frame; returns (t_done, origin, key of the frame
    or None) of every delivery."""
    heap, seq, got = [], [0], []

    def take():
        for fid, n, t, (origin, msg) in rig.queued:
            seq[0] += 1
            heapq.heappush(heap, (t, seq[0], origin, msg))
        rig.queued.clear()

    now = 0
    for k in range(n_steps):
        rig.fi.begin_step(k)
        for origin, msg, t in frames_of_step(k):
            rig.fi.send(origin, msg, t)
        take()
        end = (k + 1) * dt_ns
        while heap and heap[0][0] < end:
            t, _, origin, msg = heapq.heappop(heap)
            now = max(now, t) + 100_000
            out = rig.fi.deliver(origin, msg, k, now)
            got.append((now, origin, key(out)))
            take()
        rig.fi.end_step(k)
        take()
    return got
