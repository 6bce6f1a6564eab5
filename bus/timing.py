"""Worst-case CAN / CAN FD frame timing and a per-step bus scheduler.

vcan and python-can's virtual bus deliver instantly; this module models the wire.

Frame length (worst-case bit stuffing, as Linux ``include/linux/can/length.h``)::

    stuff(L)  = L + floor((L - 1) / 4)
    classic:  stuff(H + 8n + 16) + 12          H = 19 (11-bit ID), 39 (29-bit ID)
    CAN FD:   stuff(H + 8n) + CRC + 12         H = 22 (11-bit ID), 41 (29-bit ID)
              CRC = 28 bits for n <= 16, 33 bits for n >= 20

(+12 = ACK slot, ACK delimiter, EOF and the 3-bit intermission.) n is rounded up to
the next valid CAN FD data length (0..8, 12, 16, 20, 24, 32, 48, 64): that is what
goes on the wire.

Bit-rate switch: with BRS, 34 bits of an 11-bit-ID FD frame run at the nominal rate
and the rest at the data rate. The 34 are the arbitration field up to the BRS bit
(SOF, 11 ID bits, RRS, IDE, FDF, res, BRS = 17 bits, plus floor(16/4) = 4 worst-case
stuff bits = 21) and the tail after the CRC delimiter sample point (CRC delimiter,
ACK slot, ACK delimiter, 7 EOF, 3 intermission = 13). This split reproduces every
entry of the usual CAN FD frame-time table exactly (docs/design.md, "The bus"): FD 1M/5M 8 B = 34 + 113/5 = 56.6 us,
64 B = 34 + 678/5 = 169.6 us; FD 1M/8M 64 B = 118.75 us, 8 B = 48.125 us;
FD 500k/2M 8 B = 124.5 us, 64 B = 407 us. For a 29-bit ID the arbitration part is
36 bits + 8 stuff bits, so 57 nominal bits. Without BRS (or classic CAN) every bit
runs at the nominal rate.

Scheduler (:class:`BusScheduler`): the co-simulation master enqueues the frames
sent during communication step k (with their send times), then calls
:meth:`BusScheduler.advance` once per step. Within the step's bus time
[k dt, (k+1) dt) the bus, whenever idle, starts the pending frame with the lowest ID
among those already enqueued (arbitration; equal IDs keep FIFO order); a frame on
the wire is never pre-empted. A frame that cannot start before the step ends stays
queued; one that starts but ends after the step boundary is delivered in the next
step. So an overloaded bus delays frames in the co-simulation as on the wire. Every
node is assumed to queue its frames by priority (no FIFO inversion inside a node).
Times are integer nanoseconds (bit times are whole ns for every usual bit rate).
"""
from __future__ import annotations

import heapq
import math
from typing import Any, Callable, Iterable, Mapping, NamedTuple

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
NOMINAL_BITS_BRS = 34  # 11-bit ID, see module docstring
NOMINAL_BITS_BRS_EXT = 57  # 29-bit ID


def fd_length(n_bytes: int) -> int:
    """Smallest valid CAN FD data length >= n_bytes."""
    for n in FD_LENGTHS:
        if n >= n_bytes:
            return n
    raise ValueError(f"CAN FD frames carry at most 64 bytes, not {n_bytes}")


def _stuff(bits: int) -> int:
    return bits + (bits - 1) // 4


def frame_bits(n_bytes: int, fd: bool = True, extended: bool = False) -> int:
    """Worst-case length of a data frame on the wire [bits], stuff bits included."""
    if fd:
        n = fd_length(n_bytes)
        h = 41 if extended else 22
        crc = 28 if n <= 16 else 33
        return _stuff(h + 8 * n) + crc + 12
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN frames carry 0..8 bytes, not {n_bytes}")
    h = 39 if extended else 19
    return _stuff(h + 8 * n_bytes + 16) + 12


def frame_bits_split(n_bytes: int, fd: bool = True, brs: bool = True, extended: bool = False) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of a worst-case frame."""
    total = frame_bits(n_bytes, fd, extended)
    if not (fd and brs):
        return total, 0
    nom = NOMINAL_BITS_BRS_EXT if extended else NOMINAL_BITS_BRS
    return nom, total - nom


def frame_time(n_bytes: int, nominal_bitrate: float = 1_000_000, data_bitrate: float = 5_000_000,
               fd: bool = True, brs: bool = True, extended: bool = False) -> float:
    """Worst-case duration of a frame on the wire [s]."""
    nom, dat = frame_bits_split(n_bytes, fd, brs, extended)
    return nom / nominal_bitrate + (dat / data_bitrate if dat else 0.0)


def frame_time_ns(n_bytes: int, nominal_bitrate: int = 1_000_000, data_bitrate: int = 5_000_000,
                  fd: bool = True, brs: bool = True, extended: bool = False) -> int:
    """Worst-case frame duration in integer ns (rounded up; exact for usual bit rates)."""
    nom, dat = frame_bits_split(n_bytes, fd, brs, extended)
    num = nom * 10**9 * data_bitrate + dat * 10**9 * nominal_bitrate
    den = nominal_bitrate * data_bitrate
    return -(-num // den)


class Delivery(NamedTuple):
    item: Any  # whatever the caller enqueued (e.g. the can.Message)
    arbitration_id: int
    t_enqueue: int  # ns
    t_start: int  # ns, start of transmission
    t_done: int  # ns, end of frame = delivery time
    latency: int  # ns, t_done - t_enqueue


class KindStats(NamedTuple):
    frames: int
    bits: int
    busy_s: float
    frames_per_s: float
    load_pct: float
    mean_latency_us: float
    worst_latency_us: float
    worst_latency_steps: int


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
            from .catalog import Catalog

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

