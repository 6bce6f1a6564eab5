"""The Python bus model: `BusScheduler` (one wire), the twin of `bus.compiled.sched`.

The frame-time rules are `bus.timing`'s (module docstring there)."""
from __future__ import annotations

import heapq
import math
from typing import Any, Callable, Iterable, Mapping

from wmr_cosim.bus.timing import Delivery, KindStats, frame_bits, frame_time_ns

__all__ = ["BusScheduler", "Delivery", "KindStats"]


class BusScheduler:
    """Per-step arbitration and spill-over model (see module docstring).

    ``kinds`` maps arbitration IDs to a kind name for the statistics (default: the
    catalog's ID map); unknown IDs count as "other". ``step_ns`` is the
    communication step dt in ns.
    """

    def __init__(self, step_ns: int, nominal_bitrate: int = 1_000_000, data_bitrate: int = 5_000_000,
                 brs: bool = True, fd: bool = True, kinds: Mapping[int, str] | None = None) -> None:
        if step_ns <= 0:
            raise ValueError("step_ns must be > 0")
        self.step_ns = int(step_ns)
        self.nominal_bitrate, self.data_bitrate = int(nominal_bitrate), int(data_bitrate)
        self.brs, self.fd = bool(brs), bool(fd)
        if kinds is None:
            from wmr_cosim.bus.catalog import Catalog

            kinds = Catalog().kind_map()
        self._kind_names: list[str] = sorted(set(kinds.values())) + ["other"]
        idx = {k: i for i, k in enumerate(self._kind_names)}
        self._kind_idx = {fid: idx[k] for fid, k in kinds.items()}
        self._other = idx["other"]
        self._ft: dict[int, tuple[int, int]] = {}  # n_bytes -> (ns, bits)
        self.k = 0  # index of the step the next advance() models
        self._ready: list = []  # heap (id, seqno, t_enq, n_bytes, item)
        self._future: list = []  # heap (t_enq, seqno, id, n_bytes, item)
        self._seqno = 0
        self._bus_free = 0
        self._inflight: tuple | None = None  # (t_done, Delivery-args) of a frame crossing the step end
        nk = len(self._kind_names)
        self._frames = [0] * nk
        self._bits = [0] * nk
        self._busy = [0] * nk
        self._lat_sum = [0] * nk
        self._lat_max = [0] * nk
        self._lat_max_steps = [0] * nk
        self.max_backlog = 0
        # timers: [t_ns, seqno, node mask, step, pending] fired at their bus time, between frames
        self._timers: list = []
        self._tseq = 0
        self._tlast: list | None = None
        self.on_timer: Callable[[int, int, int], None] | None = None  # on_timer(t_ns, node mask, step)
        # observer((kind index, id, t_enqueue, t_start, t_done, item)) at every delivery; must only read
        # (one tuple, so that a list's append can be the observer)
        self.observer: Callable[[tuple], None] | None = None

    def add_timer(self, t_ns: int, node: int, step: int) -> None:
        """Call ``on_timer(t_ns, 1 << node, step)`` when the bus model reaches t_ns.

        Timers fire whenever the wire is idle and about to arbitrate at a time >= t_ns,
        before that arbitration (the callback may queue frames that then compete), and an
        idle wire waits for the next timer as for the next queued frame. Timers of several
        nodes for the same time and step share one entry (a bit mask of nodes): every node
        receives SYNC at the same instant, so their sensor deadlines coincide.
        """
        last = self._tlast
        if last is not None and last[4] and last[0] == t_ns and last[3] == step:
            last[2] |= 1 << node
            return
        self._tseq += 1
        self._tlast = entry = [t_ns, self._tseq, 1 << node, step, True]
        heapq.heappush(self._timers, entry)

    def _fire(self, now: int) -> None:
        timers = self._timers
        while timers and timers[0][0] <= now:
            entry = heapq.heappop(timers)
            entry[4] = False
            self.on_timer(entry[0], entry[2], entry[3])

    def _frame(self, n_bytes: int) -> tuple[int, int]:
        ft = self._ft.get(n_bytes)
        if ft is None:
            ft = (frame_time_ns(n_bytes, self.nominal_bitrate, self.data_bitrate, self.fd, self.brs),
                  frame_bits(n_bytes, self.fd))
            self._ft[n_bytes] = ft
        return ft

    @property
    def now_ns(self) -> int:
        """Start of the step the next :meth:`advance` models."""
        return self.k * self.step_ns

    def enqueue(self, arbitration_id: int, n_bytes: int, t_ns: int | None = None, item: Any = None) -> None:
        """Queue a frame sent at t_ns (default: start of the current step)."""
        t = self.k * self.step_ns if t_ns is None else int(t_ns)
        self._seqno += 1
        if t <= self.k * self.step_ns:
            heapq.heappush(self._ready, (arbitration_id, self._seqno, t, n_bytes, item))
        else:
            heapq.heappush(self._future, (t, self._seqno, arbitration_id, n_bytes, item))

    def enqueue_messages(self, msgs: Iterable, t_ns: int | None = None) -> None:
        for m in msgs:
            self.enqueue(m.arbitration_id, len(m.data), t_ns, m)

    def pending(self) -> int:
        return len(self._ready) + len(self._future) + (self._inflight is not None)

    def advance(self, on_delivery: Callable[[Delivery], None] | None = None) -> list[Delivery]:
        """Model step k's bus time; return the frames delivered in it (in time order); k += 1.

        ``on_delivery(d)`` is called at each delivery, before the bus arbitrates again,
        so a node's reaction (e.g. a command answering SYNC + sensor frame) may be
        enqueued at ``t_ns = d.t_done`` and still compete within this step. Timers
        (:meth:`add_timer`) fire between frames at their bus time.
        """
        step = self.step_ns
        t0 = self.k * step
        t_end = t0 + step
        out: list[Delivery] = []
        ready, future = self._ready, self._future
        backlog = len(ready) + len(future)
        if backlog > self.max_backlog:
            self.max_backlog = backlog
        if self._inflight is not None:
            t_done, args = self._inflight
            if t_done <= t_end:
                self._inflight = None
                d = self._record(*args)
                out.append(d)
                if on_delivery is not None:
                    on_delivery(d)
            else:  # a frame longer than a whole step: still on the wire
                self.k += 1
                return out
        now = max(self._bus_free, t0)
        pop, push = heapq.heappop, heapq.heappush
        timers = self._timers
        while now < t_end:
            if timers and timers[0][0] <= now:
                self._fire(now)
            while future and future[0][0] <= now:
                t, sn, fid, nb, item = pop(future)
                push(ready, (fid, sn, t, nb, item))
            if not ready:
                nxt = future[0][0] if future else t_end
                if timers and timers[0][0] < nxt:
                    nxt = timers[0][0]
                if nxt < t_end:
                    now = nxt
                    continue
                break
            fid, sn, t, nb, item = pop(ready)
            dur, bits = self._frame(nb)
            done = now + dur
            args = (item, fid, t, now, done, bits, dur)
            self._bus_free = done
            if done <= t_end:
                d = self._record(*args)
                out.append(d)
                if on_delivery is not None:
                    on_delivery(d)
            else:
                self._inflight = (done, args)
                break
            now = done
        self.k += 1
        return out

    def _record(self, item, fid, t, start, done, bits, dur) -> Delivery:
        i = self._kind_idx.get(fid, self._other)
        lat = done - t
        self._frames[i] += 1
        self._bits[i] += bits
        self._busy[i] += dur
        self._lat_sum[i] += lat
        if lat > self._lat_max[i]:
            self._lat_max[i] = lat
        steps = done // self.step_ns - t // self.step_ns
        if done % self.step_ns == 0:
            steps -= 1  # ending exactly on the boundary still belongs to the earlier step
        if steps > self._lat_max_steps[i]:
            self._lat_max_steps[i] = steps
        if self.observer is not None:
            self.observer((i, fid, t, start, done, item))
        return Delivery(item, fid, t, start, done, lat)

    def state(self, encode_item: Callable[[Any], Any]) -> dict:
        """Queued and in-flight frames and the statistics (for checkpoints); items via encode_item."""
        inflight = None
        if self._inflight is not None:
            done, (item, fid, t, start, d, bits, dur) = self._inflight
            inflight = [done, encode_item(item), fid, t, start, d, bits, dur]
        return {
            "k": self.k, "seqno": self._seqno, "bus_free": self._bus_free, "max_backlog": self.max_backlog,
            "ready": [[fid, sn, t, nb, encode_item(it)] for fid, sn, t, nb, it in self._ready],
            "future": [[t, sn, fid, nb, encode_item(it)] for t, sn, fid, nb, it in self._future],
            "inflight": inflight,
            "stats": [list(self._frames), list(self._bits), list(self._busy), list(self._lat_sum),
                      list(self._lat_max), list(self._lat_max_steps)],
            "timers": [[int(v) for v in t[:4]] for t in self._timers],  # heap order
            "tseq": self._tseq,
            "tlast": next((i for i, t in enumerate(self._timers) if t is self._tlast), None),
        }

    def load_state(self, st: dict, decode_item: Callable[[Any], Any]) -> None:
        """Restore `state()` (heap lists are stored in heap order, so they stay valid heaps)."""
        self.k, self._seqno, self._bus_free = int(st["k"]), int(st["seqno"]), int(st["bus_free"])
        self.max_backlog = int(st["max_backlog"])
        self._ready = [(int(fid), int(sn), int(t), int(nb), decode_item(it)) for fid, sn, t, nb, it in st["ready"]]
        self._future = [(int(t), int(sn), int(fid), int(nb), decode_item(it)) for t, sn, fid, nb, it in st["future"]]
        fl = st["inflight"]
        if fl is None:
            self._inflight = None
        else:
            done, it, fid, t, start, d, bits, dur = fl
            self._inflight = (int(done), (decode_item(it), int(fid), int(t), int(start), int(d), int(bits), int(dur)))
        names = ("_frames", "_bits", "_busy", "_lat_sum", "_lat_max", "_lat_max_steps")
        for name, vals in zip(names, st["stats"]):
            if len(vals) != len(getattr(self, name)):
                raise ValueError("scheduler state has a different set of frame kinds")
            setattr(self, name, [int(v) for v in vals])
        self._timers = [[int(t), int(sn), int(mask), int(step), True] for t, sn, mask, step in st.get("timers", [])]
        self._tseq = int(st.get("tseq", 0))
        i = st.get("tlast")
        self._tlast = self._timers[i] if i is not None else None

    @property
    def kind_names(self) -> list[str]:
        """Frame kinds in statistics order (the observer's kind index), "other" last."""
        return list(self._kind_names)

    @property
    def busy_ns(self) -> int:
        """Total bus time of all frames delivered so far [ns] (cheap; for per-window load)."""
        return sum(self._busy)

    def stats(self) -> dict[str, KindStats]:
        """Per frame kind (and "total"): frames, bits, busy time, load %, latencies."""
        elapsed = self.k * self.step_ns * 1e-9
        res: dict[str, KindStats] = {}
        tot = [0, 0, 0, 0, 0, 0]
        for i, name in enumerate(self._kind_names):
            n = self._frames[i]
            if n == 0:
                continue
            res[name] = self._ks(n, self._bits[i], self._busy[i], self._lat_sum[i], self._lat_max[i],
                                 self._lat_max_steps[i], elapsed)
            tot = [tot[0] + n, tot[1] + self._bits[i], tot[2] + self._busy[i], tot[3] + self._lat_sum[i],
                   max(tot[4], self._lat_max[i]), max(tot[5], self._lat_max_steps[i])]
        res["total"] = self._ks(*tot, elapsed)
        return res

    @staticmethod
    def _ks(n, bits, busy, lat_sum, lat_max, lat_steps, elapsed) -> KindStats:
        return KindStats(
            frames=n, bits=bits, busy_s=busy * 1e-9,
            frames_per_s=n / elapsed if elapsed else math.nan,
            load_pct=100.0 * busy * 1e-9 / elapsed if elapsed else math.nan,
            mean_latency_us=lat_sum / n / 1e3 if n else math.nan,
            worst_latency_us=lat_max / 1e3, worst_latency_steps=lat_steps,
        )
