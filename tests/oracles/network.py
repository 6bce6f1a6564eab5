"""Several modelled CAN buses in one bus-time event loop (a scenario's ``bus.topology``).

Each bus (a *wire*) is a :class:`bus.timing.BusScheduler` for its frame times, queues and
statistics: whenever it is idle it starts the pending frame with the lowest ID among its
own frames (arbitration is per bus; a frame never waits for another bus). The network plays
the step's bus time for every wire at once, in time order of three kinds of events:

1. a frame's transmission ends (its delivery: the receivers react at that bus time, and
   what they queue competes on every bus from then on);
2. a node timer (`add_timer`, the controllers' sensor deadline);
3. an idle wire arbitrates among its frames queued by then.

At equal times deliveries come first, then timers, then arbitrations (lower wire index
first), which is the order of the single-bus scheduler. Playing deliveries at their end time,
not when the frame starts, keeps causality across buses: a node never sees a frame from one bus
before an earlier event of another. (The single-bus scheduler may fire a timer that falls in a
transmission after that frame's delivery; with one wire and no timers both give the same
deliveries: tests/test_bus_network.py.)

`route(arbitration_id)` gives a frame's wire, or None for SYNC, which the master sends on
every wire that carries steps (one frame on each). Deliveries are reported as
``on_delivery(d, wire)``.
"""
from __future__ import annotations

import heapq
import math
from typing import Any, Callable

from wmr_cosim.bus.timing import Delivery, KindStats

from .timing import BusScheduler

__all__ = ["BusNetwork"]


class BusNetwork:
    """Wires of one topology (module docstring); a BusScheduler look-alike for the clock."""

    def __init__(self, wires: list[BusScheduler], names: list[str], route: Callable[[int], int | None],
                 sync_wires: list[int], copy_item: Callable[[Any], Any] = lambda item: item,
                 wire_robot: list[int | None] | None = None):
        if not wires or len({w.step_ns for w in wires}) != 1:
            raise ValueError("a network needs wires with one step length")
        self.wires, self.names = wires, list(names)
        self.route = route
        self.sync_wires = list(sync_wires)
        self.copy_item = copy_item  # SYNC goes out on several wires: each gets its own frame object
        self.wire_robot = list(wire_robot) if wire_robot is not None else [None] * len(wires)
        self.loggers: list = [None] * len(wires)  # each bus's log (set by cosim.assembly)
        self.step_ns = wires[0].step_ns
        self.k = 0
        self._busy: list[bool] = [False] * len(wires)  # a frame of this wire is on the wire
        self._deliveries: list = []  # heap (t_done, seqno, wire, Delivery-args)
        self._dseq = 0
        self._arb: list = []  # heap (arbitration time, wire, version): idle wires with frames (lazy)
        self._ver = [0] * len(wires)
        self._timers: list = []  # heap [t_ns, seqno, node mask, step]
        self._tseq = 0
        self.on_timer: Callable[[int, int, int], None] | None = None
        self.max_backlog = 0

    # -- the BusScheduler interface the clock and the records use ---------------------------
    @property
    def now_ns(self) -> int:
        return self.k * self.step_ns

    @property
    def kind_names(self) -> list[str]:
        return self.wires[0].kind_names

    @property
    def observer(self):
        return self.wires[0].observer

    @observer.setter
    def observer(self, fn) -> None:
        for w in self.wires:  # per frame kind over every bus (latency, arbitration delay, rates)
            w.observer = fn

    @property
    def busy_ns(self) -> int:
        """Bus time of every frame delivered so far, summed over the wires, divided by their
        number: the trace's bus load of a network is the mean load of its buses (metrics.json
        has each bus's own)."""
        return sum(w.busy_ns for w in self.wires) // len(self.wires)

    def pending(self) -> int:
        return sum(len(w._ready) + len(w._future) for w in self.wires) + len(self._deliveries)

    def enqueue(self, arbitration_id: int, n_bytes: int, t_ns: int | None = None, item: Any = None) -> None:
        w = self.route(arbitration_id)
        if w is None:
            for j, i in enumerate(self.sync_wires):
                self.wires[i].enqueue(arbitration_id, n_bytes, t_ns, item if j == 0 else self.copy_item(item))
                self._mark(i)
        else:
            self.wires[w].enqueue(arbitration_id, n_bytes, t_ns, item)
            self._mark(w)

    def _mark(self, i: int) -> None:
        """Wire i's next arbitration may have changed: (re)schedule it if the wire is idle."""
        if self._busy[i]:
            return
        a = self._arbitration_time(self.wires[i], self.k * self.step_ns)
        if a is not None:
            self._ver[i] += 1
            heapq.heappush(self._arb, (a, i, self._ver[i]))

    def add_timer(self, t_ns: int, node: int, step: int) -> None:
        """`on_timer(t_ns, 1 << node, step)` at bus time t_ns (between events, see the module docstring)."""
        self._tseq += 1
        heapq.heappush(self._timers, [int(t_ns), self._tseq, 1 << node, step])

    def advance(self, on_delivery: Callable[[Delivery, int], None]) -> None:
        """Play step k's bus time on every wire (module docstring); k += 1."""
        step = self.step_ns
        t0 = self.k * step
        t_end = t0 + step
        wires, busy, deliveries, timers = self.wires, self._busy, self._deliveries, self._timers
        for w in wires:
            w.k = self.k  # enqueue(): frames at or before the step start are ready at once
            backlog = len(w._ready) + len(w._future)
            if backlog > w.max_backlog:
                w.max_backlog = backlog
        backlog = self.pending()
        if backlog > self.max_backlog:
            self.max_backlog = backlog
        pop, push = heapq.heappop, heapq.heappush
        arb, ver = self._arb, self._ver
        arb.clear()
        for i in range(len(wires)):
            self._mark(i)
        while True:
            # the earliest event: (time, priority, wire)
            best = (deliveries[0][0], 0, deliveries[0][2]) if deliveries and deliveries[0][0] <= t_end else None
            if timers and timers[0][0] < t_end and (best is None or timers[0][0] < best[0]):
                best = (timers[0][0], 1, -1)
            while arb and (busy[arb[0][1]] or arb[0][2] != ver[arb[0][1]]):
                pop(arb)  # stale: the wire started a frame or was rescheduled since
            if arb and arb[0][0] < t_end and (best is None or (arb[0][0], 2, arb[0][1]) < best):
                best = (arb[0][0], 2, arb[0][1])
            if best is None:
                break
            t, prio, i = best
            if prio == 0:
                _, _, i, args = pop(deliveries)
                busy[i] = False
                d = wires[i]._record(*args)
                self._mark(i)
                on_delivery(d, i)
            elif prio == 1:
                _, _, mask, stp = pop(timers)
                self.on_timer(t, mask, stp)
            else:
                pop(arb)
                w = wires[i]
                ready, future = w._ready, w._future
                while future and future[0][0] <= t:
                    ft, sn, fid, nb, item = pop(future)
                    push(ready, (fid, sn, ft, nb, item))
                fid, sn, tq, nb, item = pop(ready)
                dur, bits = w._frame(nb)
                done = t + dur
                w._bus_free = done
                busy[i] = True
                ver[i] += 1
                self._dseq += 1
                push(deliveries, (done, self._dseq, i, (item, fid, tq, t, done, bits, dur)))
        self.k += 1
        for w in wires:
            w.k = self.k

    @staticmethod
    def _arbitration_time(w: BusScheduler, t0: int) -> int | None:
        """When idle wire `w` next starts a frame: once it is free and a frame is queued."""
        if w._ready:  # queued at or before the step start (BusScheduler.enqueue)
            return max(w._bus_free, t0)
        if w._future:
            return max(w._bus_free, t0, w._future[0][0])
        return None

    # -- statistics ----------------------------------------------------------------------------
    def stats(self) -> dict[str, KindStats]:
        """Per frame kind over every bus; "total" is the mean over the buses for the load
        (`busy_ns`), the sums for frames and bits, the worst for latencies."""
        per = [w.stats() for w in self.wires]
        out: dict[str, KindStats] = {}
        n_w = len(self.wires)
        for name in self.kind_names + ["total"]:
            rows = [p[name] for p in per if name in p]
            if not rows:
                continue
            frames = sum(r.frames for r in rows)
            elapsed = self.k * self.step_ns * 1e-9
            busy = sum(r.busy_s for r in rows)
            out[name] = KindStats(
                frames=frames, bits=sum(r.bits for r in rows), busy_s=busy,
                frames_per_s=frames / elapsed if elapsed else math.nan,
                load_pct=100.0 * busy / elapsed / n_w if elapsed else math.nan,
                mean_latency_us=(sum(r.mean_latency_us * r.frames for r in rows) / frames) if frames else math.nan,
                worst_latency_us=max(r.worst_latency_us for r in rows),
                worst_latency_steps=max(r.worst_latency_steps for r in rows))
        return out

    def per_bus(self) -> dict[str, dict]:
        """metrics.json's `bus.buses`: each bus's own load, frames, latencies and backlog."""
        out = {}
        for name, w in zip(self.names, self.wires):
            st = w.stats()
            tot = st["total"]
            out[name] = {"load_pct": tot.load_pct, "frames": {k: s.frames for k, s in st.items()},
                         "worst_latency_us": {k: s.worst_latency_us for k, s in st.items()},
                         "max_backlog_frames": int(w.max_backlog)}
        return out

    def state(self, encode_item) -> dict:
        raise NotImplementedError("checkpoints of a multi-bus topology")  # refused before a run starts

    def load_state(self, st: dict, decode_item) -> None:
        raise NotImplementedError("checkpoints of a multi-bus topology")
