"""The Python fault manipulator: `FaultInjector`, the twin of `cosim.step.faults`, and the former
`RealtimeFaults` (the rules: `cosim.faults`' and `cosim.step.faults`' docstrings)."""
from __future__ import annotations

import heapq
import time
from typing import Callable

import can
import numpy as np

from wmr_cosim.bus.weights import float16_stream
from wmr_cosim.cosim.faults import (FAULT_STREAM, FOREIGN_KINDS, INJECTED, KINDS, MAX_TIME, ORIGIN_INJECT,
                                    FaultConfig, origin_babble, parse_node)
from wmr_cosim.timebase import period_steps, steps, to_ns

from .weights import WeightSender

__all__ = ["FaultInjector", "RealtimeFaults"]


class _Uniform:
    """Uniform [0, 1) draws from a Generator in blocks (cheap per draw, same sequence every run)."""

    BLOCK = 4096

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.buf = np.zeros(0)
        self.pos = 0

    def __call__(self) -> float:
        if self.pos >= len(self.buf):
            self.buf = self.rng.random(self.BLOCK)
            self.pos = 0
        v = self.buf[self.pos]
        self.pos += 1
        return float(v)


class FaultInjector:
    """The manipulator of one Cosimulation (see the module docstring).

    The master calls `begin_step(k)` at the start of each step, `send(origin, msg, t_ns)`
    for every frame handed to the bus, `deliver(origin, msg, t_ns)` for every frame whose
    transmission ended (returns the frame the receivers get, or None), `delivered_babble`
    and `end_step(k)`.
    """

    def __init__(self, cfg: FaultConfig, *, seed: int, dt: float, names: list[str], catalog,
                 enqueue: Callable, weight_shape: tuple[int, int], event: Callable, set_offline: Callable,
                 stream: tuple[int, ...] = ()):
        self.cfg = cfg
        self.dt = dt
        self.dt_ns = to_ns(dt)
        self.names = list(names)
        self.cat = catalog
        self.enqueue = enqueue  # enqueue(fid, n_bytes, t_ns, item)
        self.event = event  # event(t, text, level): the plant bridge's capped event list
        self.set_offline = set_offline  # set_offline(side, r, bool)
        # `stream`: one more key per real-time process (`RealtimeFaults`), so processes draw apart
        self.rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), FAULT_STREAM, *stream])))
        self.u = _Uniform(self.rng)
        self.k_start = self._step(cfg.start)
        self.k_stop = self._step(cfg.stop)
        self.kind_idx = {fid: KINDS.index(kind) for fid, (kind, _) in ((f, catalog.kind_of(f))
                                                                         for f in catalog.kind_map())
                         if kind in KINDS}  # not the start-up HELLO of real-time runs
        self.p_loss = cfg.loss.values()
        self.p_flip = cfg.bitflip.values()
        self.p_dup = cfg.duplicate.values()
        self.p_reo = cfg.reorder.values()
        self.d_fix = cfg.delay_steps.values()
        self.d_rnd = cfg.delay_random_steps.values()
        self.any_send = cfg.delay_steps.any() or cfg.delay_random_steps.any() or cfg.duplicate.any() or cfg.reorder.any()
        self.any_deliver = cfg.loss.any() or cfg.bitflip.any()
        self.counts = {name: [0] * len(KINDS) for name in INJECTED}
        self.babble_frames = [0] * len(cfg.babble)
        self.injected_arrays = {k: 0 for k in FOREIGN_KINDS}
        self.injected_frames = 0
        self.injected_log: list[tuple[int, int, str]] = []  # (robot 0-based, seq, kind) of injected arrays
        self.corrupted_weights: list[tuple[int, int]] = []  # (sender, seq) of weight frames with a flipped bit
        # silences: (side, r, k_start, k_stop)
        self.silences = []
        for s in cfg.silent:
            side, r = parse_node(s.node, self.names)
            self.silences.append((side, r, self._step(s.start), self._step(s.stop)))
        self.offline = {("controller", r): False for r in range(len(names))}
        self.offline.update({("plant", r): False for r in range(len(names))})
        # babblers: next send time, pending flag
        self.babblers = [{"cfg": b, "k0": self._step(b.start), "t_stop": self._ns(b.stop),
                          "period": max(1, int(round(1e9 / b.rate_hz))), "next": self._ns(b.start),
                          "pending": False, "n": 0} for b in cfg.babble]
        # weight injections
        self.weight_shape = weight_shape
        self.foreign = []
        for f in cfg.foreign_weights:
            self.foreign.append({"cfg": f, "r": f.robot - 1, "k0": self._step(f.start), "k1": self._step(f.stop),
                                 "every": period_steps(f.period, dt), "seq": 0x8000, "sender": None})
        self._capture_ids = {catalog.frame_id("weight", f["r"]): f["r"] for f in self.foreign
                             if f["cfg"].kind == "stale"}
        self.captured: dict[int, dict] = {r: {"seq": None, "frames": [], "complete": None}
                                          for r in self._capture_ids.values()}
        self.held: dict[int, tuple] = {}  # reorder: fid -> (origin, msg, t_ns, k_held)

    def _step(self, t: float) -> int:
        return steps(t, self.dt) if t < MAX_TIME else 2**62

    def _ns(self, t: float) -> int:
        return to_ns(t) if t < MAX_TIME else 2**62

    def _event(self, t: float, text: str, level: str = "WARN") -> None:
        self.event(t, text, level)

    # -- per step -----------------------------------------------------------------------
    def begin_step(self, k: int) -> None:
        t0 = k * self.dt_ns
        for side, r, ka, kb in self.silences:
            want = ka <= k < kb
            key = (side, r)
            if want != self.offline[key]:
                self.offline[key] = want
                self.set_offline(side, r, want)
                self._event(k * self.dt, f"{side}:{self.names[r]} {'goes silent' if want else 'is back on the bus'}")
        for i, b in enumerate(self.babblers):
            if k == b["k0"]:
                self._event(k * self.dt, f"babbling node starts on ID 0x{b['cfg'].id:03X} at {b['cfg'].rate_hz:g} Hz")
            if not b["pending"] and k >= b["k0"] and b["next"] < b["t_stop"] and b["next"] < t0 + self.dt_ns:
                self._babble(i, max(b["next"], t0))
        for f in self.foreign:
            if f["k0"] <= k < f["k1"] and (k - f["k0"]) % f["every"] == 0:
                self._inject(f, t0)

    def end_step(self, k: int) -> None:
        if self.held:  # reordered frames whose successor never came: out at the end of the next step
            t_end = (k + 1) * self.dt_ns
            for fid in [f for f, h in self.held.items() if h[3] < k]:
                origin, msg, _, _ = self.held.pop(fid)
                self.enqueue(fid, len(msg.data), t_end, (origin, msg))

    # -- enqueue side -----------------------------------------------------------------------
    def is_silent(self, side: str, r: int) -> bool:
        return self.offline[(side, r)]

    def send(self, origin: int, msg, t_ns: int) -> None:
        """A frame handed to the bus by a node (origin r >= 0) or the bridge (ORIGIN_MASTER)."""
        fid = msg.arbitration_id
        ki = self.kind_idx.get(fid)
        if origin >= 0 and self.offline[("controller", origin)]:
            if ki is not None:
                self.counts["silenced"][ki] += 1
            return
        k = t_ns // self.dt_ns
        if ki is None or not self.any_send or not (self.k_start <= k < self.k_stop):
            self._release_held(fid, t_ns)
            self.enqueue(fid, len(msg.data), t_ns, (origin, msg))
            return
        u = self.u
        extra = self.d_fix[ki]
        if self.d_rnd[ki]:
            extra += int(u() * (self.d_rnd[ki] + 1))
        if extra:
            self.counts["delayed"][ki] += 1
            t_ns += extra * self.dt_ns
        if self.p_reo[ki] and fid not in self.held and u() < self.p_reo[ki]:
            self.counts["reordered"][ki] += 1
            self.held[fid] = (origin, msg, t_ns, k)
            return
        self.enqueue(fid, len(msg.data), t_ns, (origin, msg))
        self._release_held(fid, t_ns)
        if self.p_dup[ki] and u() < self.p_dup[ki]:
            self.counts["duplicated"][ki] += 1
            self.enqueue(fid, len(msg.data), t_ns, (origin, _copy(msg)))

    def _release_held(self, fid: int, t_ns: int) -> None:
        if self.held and fid in self.held:
            origin, msg, t_held, _ = self.held.pop(fid)
            self.enqueue(fid, len(msg.data), max(t_ns, t_held), (origin, msg))

    # -- delivery side ----------------------------------------------------------------------
    def deliver(self, origin: int, msg, k: int, t_ns: int):
        """The frame the receivers get (None: lost); k is the current step, t_ns the end of the frame."""
        fid = msg.arbitration_id
        if origin <= -3:
            self._babble_done(-3 - origin, t_ns)
        ki = self.kind_idx.get(fid)
        if self._capture_ids and fid in self._capture_ids and origin >= 0:
            self._capture(self._capture_ids[fid], msg)
        if ki is None or not self.any_deliver or not (self.k_start <= k < self.k_stop):
            return msg
        u = self.u
        if self.p_loss[ki] and u() < self.p_loss[ki]:
            self.counts["lost"][ki] += 1
            return None
        if self.p_flip[ki] and u() < self.p_flip[ki]:
            self.counts["corrupted"][ki] += 1
            n_bits = 8 * len(msg.data)
            if n_bits:
                bit = min(n_bits - 1, int(u() * n_bits))
                data = bytearray(msg.data)
                data[bit // 8] ^= 1 << (bit % 8)
                if ki == 3:  # weight: remember which array the flipped frame belonged to (header as sent)
                    wl = self.cat.weight_layout
                    h = int.from_bytes(bytes(msg.data[:wl.header_bytes]), "little")
                    self.corrupted_weights.append((self.cat.kind_of(fid)[1], (h >> wl.seq[0]) & wl.seq[1]))
                msg = _copy(msg, data)
        return msg

    def observe(self, msg) -> None:
        """A frame another process sent, as this one received it (real time: the weight frames a
        stale replay repeats are captured where they arrive)."""
        fid = msg.arbitration_id
        if self._capture_ids and fid in self._capture_ids:
            self._capture(self._capture_ids[fid], msg)

    # -- babbling node ----------------------------------------------------------------------
    def _babble(self, i: int, t_ns: int) -> None:
        b = self.babblers[i]
        c = b["cfg"]
        if c.payload == "random":
            data = self.rng.integers(0, 256, c.dlc, dtype=np.uint8).tobytes()
        else:
            data = (b"\xff" if c.payload == "ones" else b"\x00") * c.dlc
        msg = can.Message(arbitration_id=c.id, is_extended_id=False, is_fd=True, bitrate_switch=self.cat.brs,
                          data=data)
        b["pending"] = True
        b["next"] = t_ns + b["period"]
        b["n"] += 1
        self.enqueue(c.id, c.dlc, t_ns, (origin_babble(i), msg))

    def _babble_done(self, i: int, t_ns: int) -> None:
        b = self.babblers[i]
        b["pending"] = False
        self.babble_frames[i] += 1
        # the babbler queues its next frame as soon as the last one is out (at most rate_hz)
        if b["next"] < b["t_stop"]:
            self._babble(i, max(b["next"], t_ns))
        else:
            self._event(t_ns * 1e-9, f"babbling node on ID 0x{b['cfg'].id:03X} stops "
                                     f"({self.babble_frames[i]} frames delivered)", "INFO")

    # -- injected weight arrays ---------------------------------------------------------------
    def _capture(self, r: int, msg) -> None:
        """Keep the frames of robot r's last complete exchange (for stale replays)."""
        hdr = self.cat.decode_segment_header(msg.data)
        if hdr is None:
            return
        c = self.captured[r]
        if c["seq"] != hdr["seq"]:
            c["seq"], c["frames"] = hdr["seq"], []
        c["frames"].append(bytes(msg.data))
        if len(c["frames"]) >= hdr["count"] and hdr["index"] < hdr["count"]:
            c["complete"] = list(c["frames"])

    def _inject(self, f: dict, t_ns: int) -> None:
        kind, r = f["cfg"].kind, f["r"]
        fid = self.cat.frame_id("weight", r)
        if kind == "stale":
            c = self.captured.get(r)
            if not c or not c["complete"]:
                return
            datas = c["complete"]
            wl = self.cat.weight_layout
            seq = (int.from_bytes(datas[0][:wl.header_bytes], "little") >> wl.seq[0]) & wl.seq[1]
        else:
            if f["sender"] is None:
                f["sender"] = WeightSender(r, self.weight_shape, "float16", catalog=self.cat)
            snd = f["sender"]
            snd._seq = f["seq"]  # far from the real sender's sequence numbers
            W = self.rng.normal(0.0, 0.5, self.weight_shape)
            seq = f["seq"]
            if kind == "nonfinite":
                datas = _nonfinite_stream(self.cat, r, seq, W, self.rng)
            else:
                datas = [bytes(m.data) for m in snd.encode(W)]
            f["seq"] = (f["seq"] + 1) & 0xFFFF
            if kind == "incomplete":
                keep = max(1, len(datas) // 2)
                datas = datas[:keep]
            elif kind == "corrupted":
                j = int(self.u() * len(datas))
                d = bytearray(datas[j])
                hb = self.cat.weight_layout.header_bytes
                d[hb + int(self.u() * (len(d) - hb))] ^= 1 << int(self.u() * 8)
                datas[j] = bytes(d)
        self.injected_arrays[kind] += 1
        self.injected_frames += len(datas)
        self.injected_log.append((r, seq, kind))
        for d in datas:
            msg = can.Message(arbitration_id=fid, is_extended_id=False, is_fd=True, bitrate_switch=self.cat.brs,
                              data=d)
            self.enqueue(fid, len(d), t_ns, (ORIGIN_INJECT, msg))

    # -- reporting ----------------------------------------------------------------------------
    def report(self) -> dict:
        by_kind = {name: {KINDS[i]: n for i, n in enumerate(v) if n} for name, v in self.counts.items()}
        out = {name: d for name, d in by_kind.items()}
        out["babble_frames"] = {f"0x{b['cfg'].id:03X}": self.babble_frames[i] for i, b in enumerate(self.babblers)}
        out["foreign_weight_arrays"] = {k: v for k, v in self.injected_arrays.items() if v}
        out["foreign_weight_frames"] = self.injected_frames
        out["corrupted_weight_arrays"] = len(set(self.corrupted_weights))
        return out

    def totals(self) -> dict[str, int]:
        """Cumulative counters for the recording's fault series."""
        return {"lost": sum(self.counts["lost"]), "corrupted": sum(self.counts["corrupted"]),
                "delayed": sum(self.counts["delayed"]), "duplicated": sum(self.counts["duplicated"]),
                "reordered": sum(self.counts["reordered"]), "silenced": sum(self.counts["silenced"]),
                "babble": sum(self.babble_frames), "injected": self.injected_frames}

    # -- checkpoints ----------------------------------------------------------------------------
    def state(self, encode_msg: Callable) -> dict:
        return {
            "rng": self.rng.bit_generator.state, "u_buf": self.u.buf.copy(), "u_pos": self.u.pos,
            "counts": {k: list(v) for k, v in self.counts.items()},
            "babble_frames": list(self.babble_frames),
            "injected_arrays": dict(self.injected_arrays), "injected_frames": self.injected_frames,
            "injected_log": [list(x) for x in self.injected_log],
            "corrupted_weights": [list(x) for x in self.corrupted_weights],
            "offline": [[side, r, v] for (side, r), v in self.offline.items()],
            "babblers": [{k: b[k] for k in ("next", "pending", "n")} for b in self.babblers],
            "foreign": [f["seq"] for f in self.foreign],
            "captured": {str(r): {"seq": c["seq"], "frames": list(c["frames"]),
                                  "complete": list(c["complete"]) if c["complete"] is not None else None}
                         for r, c in self.captured.items()},
            "held": [[fid, origin, encode_msg(msg), t, kh] for fid, (origin, msg, t, kh) in self.held.items()],
        }

    def load_state(self, st: dict, decode_msg: Callable) -> None:
        self.rng.bit_generator.state = st["rng"]
        self.u.buf = np.asarray(st["u_buf"], dtype=float)
        self.u.pos = int(st["u_pos"])
        self.counts = {k: [int(x) for x in v] for k, v in st["counts"].items()}
        self.babble_frames = [int(x) for x in st["babble_frames"]]
        self.injected_arrays = {k: int(v) for k, v in st["injected_arrays"].items()}
        self.injected_frames = int(st["injected_frames"])
        self.injected_log = [tuple(x) for x in st["injected_log"]]
        self.corrupted_weights = [tuple(x) for x in st["corrupted_weights"]]
        for side, r, v in st["offline"]:
            self.offline[(side, int(r))] = bool(v)
            if v:
                self.set_offline(side, int(r), True)
        for b, bs in zip(self.babblers, st["babblers"]):
            b.update(next=int(bs["next"]), pending=bool(bs["pending"]), n=int(bs["n"]))
        for f, seq in zip(self.foreign, st["foreign"]):
            f["seq"] = int(seq)
        for r, c in st["captured"].items():
            self.captured[int(r)] = {"seq": c["seq"], "frames": [bytes(b) for b in c["frames"]],
                                     "complete": [bytes(b) for b in c["complete"]] if c["complete"] is not None else None}
        self.held = {int(fid): (int(origin), decode_msg(m), int(t), int(kh)) for fid, origin, m, t, kh in st["held"]}


def _copy(msg, data=None):
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                       is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, is_fd=msg.is_fd,
                       bitrate_switch=msg.bitrate_switch, error_state_indicator=msg.error_state_indicator,
                       dlc=len(msg.data) if data is None else len(data),
                       data=bytearray(msg.data) if data is None else data)


def _nonfinite_stream(cat, r: int, seq: int, W: np.ndarray, rng) -> list[bytes]:
    """A well-formed float16 weight exchange (correct CRC) whose array holds NaN and inf."""
    h = W.astype("<f2")
    flat = h.reshape(-1)
    flat[int(rng.integers(0, flat.size))] = np.float16(np.nan)
    flat[int(rng.integers(0, flat.size))] = np.float16(np.inf)
    stream = float16_stream(h)
    per = cat.weight_layout.payload_bytes
    count = -(-len(stream) // per)
    stream = stream.ljust(count * per, b"\0")
    return [cat.segment_bytes(seq, i, count, stream[i * per:(i + 1) * per]) for i in range(count)]


class RealtimeFaults:
    """`FaultInjector` in front of one real-time process's bus: both of its points (enqueue and
    delivery) sit at the sender, since a process applies the faults of its own transmissions.

    `send(origin, msg)` replaces the bus's send: the enqueue side (delay, duplication,
    reordering, silence) and, once the frame is due, the delivery side (loss: the frame is
    never sent; a bit flip: a flipped copy is sent) before `transmit(msg)`. The injector's
    bus time is the process's step k (`step`) plus the wall time since that step began, so a
    delay of d steps holds a frame d * dt of wall time in a heap; `release()` lets out what
    is due (the loop calls it whenever it wakes; `wait(now, longest)`: how long it may
    sleep). `step(k)` when the process learns that step k has begun (the plant side at the
    step's start, a controller at SYNC(k) or its own sensor frame), before the step's
    frames: silences, babbling and injected arrays start and stop there, and a reordered
    frame whose successor never came goes out after the step following its own, as in
    lockstep. Same seed, same stream: the same decisions for the same frames in the same
    order (the order itself follows the wall clock, so runs are not bit-identical)."""

    def __init__(self, cfg: FaultConfig, *, seed: int, dt: float, names: list[str], catalog,
                 weight_shape: tuple[int, int], event: Callable, set_offline: Callable,
                 transmit: Callable, stream: tuple[int, ...] = (), clock: Callable[[], float] = time.monotonic):
        self.transmit = transmit
        self.clock = clock
        self.dt_ns = to_ns(dt)
        self.k = -1
        self.wall_k = clock()
        self.heap: list[tuple[int, int, tuple]] = []
        self._seq = 0
        self.inj = FaultInjector(cfg, seed=seed, dt=dt, names=names, catalog=catalog, enqueue=self._enqueue,
                                 weight_shape=weight_shape, event=event, set_offline=set_offline, stream=stream)

    def now_ns(self, wall: float | None = None) -> int:
        wall = self.clock() if wall is None else wall
        return max(0, self.k) * self.dt_ns + max(0, int((wall - self.wall_k) * 1e9))

    def step(self, k: int) -> None:
        if k <= self.k:
            return
        self.k, self.wall_k = k, self.clock()
        if k > 0:
            self.inj.end_step(k - 1)
        self.inj.begin_step(k)
        self.release()

    def send(self, origin: int, msg) -> None:
        self.inj.send(origin, msg, self.now_ns())
        self.release()

    def _enqueue(self, fid: int, n_bytes: int, t_ns: int, item: tuple) -> None:
        self._seq += 1
        heapq.heappush(self.heap, (int(t_ns), self._seq, item))

    def release(self, wall: float | None = None) -> int:
        """Send every frame that is due; returns how many went out."""
        heap = self.heap
        if not heap:
            return 0
        lim = self.now_ns(wall)
        n = 0
        while heap and heap[0][0] <= lim:
            t_ns, _, (origin, msg) = heapq.heappop(heap)
            out = self.inj.deliver(origin, msg, self.k, t_ns)  # (a babbler queues its next frame here)
            if out is not None:
                self.transmit(out)
                n += 1
        return n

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
        return self.inj.report()

    def totals(self) -> dict[str, int]:
        return self.inj.totals()
