"""The modelled CAN FD bus for what a real-time plant side sees: the compiled bus model
(`bus.compiled.sched`) fed with the frames of each step, for the load and latency statistics.

In real time the frames travel on a real bus (python-can); their load and latency on a CAN FD
wire of the scenario's bit rates are what the modelled bus gives them: every frame seen during
step k (sent or received) is queued at the step's start, the step's bus time is played, and the
statistics accumulate exactly as in lockstep (one wire, `BusScheduler` rules). `ModelledBus`
has the attributes the records read (`stats`, `max_backlog`, `busy_ns`, `pending`,
`kind_names`, `observer` for the trace's bus series).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from numba import njit

from wmr_cosim.bus.compiled import sched as cs
from wmr_cosim.bus.compiled import sched_stats
from wmr_cosim.timebase import to_ns

__all__ = ["ModelledBus", "play_step"]


@njit(cache=True, nogil=True, _nrt=False)
def play_step(S, fids, dlens, n, ev):
    """Queue frames [0, n) at the step start, play the step's bus time, release every delivery;
    the number of frames the pool refused (full)."""
    t0 = S.ctr[cs.C_K] * S.cfg[cs.CF_STEP]
    lost = 0
    for i in range(n):
        if cs.sched_enqueue(S, fids[i], np.int64(1), dlens[i], ev[4:].view(np.uint8), np.int64(-1), t0) < 0:
            lost += 1
    cs.sched_begin_step(S)
    while True:
        e = cs.sched_next(S, ev)
        if e == cs.EV_END:
            break
        if e == cs.EV_DELIVERY:
            cs.sched_release(S, ev[0])
    cs.sched_end_step(S)
    return lost


class ModelledBus:
    """The modelled bus of a real-time plant side (module docstring)."""

    def __init__(self, sc, cat, capacity: int = 4096):
        b = sc.bus
        kind_of_id, self.kind_names = cs.kind_table(cat.kind_map())
        self.step_ns = to_ns(sc.run.dt)
        per = cs.max_deliveries_per_step(self.step_ns, b.nominal_bitrate, b.data_bitrate, b.brs, True, 1)
        self.S = cs.make_sched(1, self.step_ns, b.nominal_bitrate, b.data_bitrate, b.brs, True, kind_of_id,
                               len(self.kind_names), None, [0], pool_capacity=int(capacity), timer_capacity=1,
                               obs_capacity=64 * per)
        self._fids = np.zeros(int(capacity), np.int64)
        self._dlens = np.zeros(int(capacity), np.int64)
        self._n = 0
        self._ev = np.zeros(12, np.int64)  # sched_next's out, then 64 bytes of (zero) data
        self.frames_lost = 0
        self.observer = None  # observer((kind, id, t_enq, t_start, t_done, item)) per delivery (records.sampler)

    def enqueue(self, arbitration_id: int, n_bytes: int, t_ns=None, item=None) -> None:
        """A frame seen in the current step (its time: the step's start)."""
        if self._n < self._fids.shape[0]:
            self._fids[self._n] = arbitration_id if 0 <= arbitration_id < 2048 else 2047
            self._dlens[self._n] = min(max(int(n_bytes), 0), 64)
            self._n += 1
        else:
            self.frames_lost += 1

    def advance(self, on_delivery=None) -> None:
        S = self.S
        self.frames_lost += int(play_step(S, self._fids, self._dlens, np.int64(self._n), self._ev))
        self._n = 0
        n = int(S.ctr[cs.C_OBS_N])
        if self.observer is not None:
            for row in S.obs[:n]:
                data = int(row[cs.OB_DATA8]).to_bytes(8, "little", signed=True)[:int(row[cs.OB_DLEN])]
                self.observer((int(row[cs.OB_KIND]), int(row[cs.OB_FID]), int(row[cs.OB_T_ENQ]),
                               int(row[cs.OB_T_START]), int(row[cs.OB_T_DONE]), (-1, SimpleNamespace(data=data))))
        S.ctr[cs.C_OBS_N] = 0

    # -- what the records read ------------------------------------------------------------
    @property
    def k(self) -> int:
        return int(self.S.ctr[cs.C_K])

    @property
    def busy_ns(self) -> int:
        return cs.busy_ns(self.S)

    def pending(self) -> int:
        return cs.pending(self.S) + self._n

    @property
    def max_backlog(self) -> int:
        return int(self.S.ctr[cs.C_MAX_BACKLOG])

    def stats(self) -> dict:
        return sched_stats.stats_dict(self.S, self.kind_names)
