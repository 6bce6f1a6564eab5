"""The compiled fault manipulator as an object: its arrays from a scenario's `[faults]`, the
injected weight arrays (built in Python between the two phases of a step start), reports,
events and checkpoints.

`FaultManipulator(cfg, seed=..., dt=..., names=..., catalog=..., weight_shape=...)` holds the
`cosim.step.faults.FaultState` the compiled step works on. Injected weight arrays (`[[faults.
foreign_weights]]`) draw from the normal distribution: `inject(k, enqueue)` moves the PCG64
state into a numpy Generator, draws and builds the frames exactly as before (a float16
sender for the robot's ID, a stale replay of the captured exchange, incomplete, corrupted or
non-finite arrays), moves the state back, and hands every frame to `enqueue(fid, flags, data,
origin, t_ns)`. `next_injection(k)` says at which step that is due next.
"""
from __future__ import annotations

import numpy as np

from wmr_cosim.bus.compiled import weights as cw
from wmr_cosim.bus.compiled.frames import FL_BRS, FL_FD, make_frames
from wmr_cosim.bus.weights import float16_stream
from wmr_cosim.timebase import period_steps, steps, to_ns

from . import faults as kf
from .events import TIME_NS, TIME_STEP
from .pcg import from_numpy, make_pcg, to_numpy

__all__ = ["FaultManipulator", "dummy_faults", "FAULT_EVENTS"]

KINDS = ("sync", "command", "sensor", "weight", "heartbeat")
FOREIGN_KINDS = ("valid", "stale", "incomplete", "corrupted", "nonfinite")
FAULT_STREAM = 0x6661756C74  # "fault": the fault Generator's stream, apart from any other use of run.seed
MAX_TIME = 1e6
ORIGIN_INJECT = -2
NEVER = 2**62


def _state(n_robots: int, n_sil: int, n_bab: int, n_cap: int, max_count: int) -> kf.FaultState:
    return kf.FaultState(np.zeros(kf.N_FIV, np.int64), np.zeros(6, np.uint64), np.zeros(kf.UBLOCK),
                         np.full(2048, -1, np.int8), np.zeros((4, 5)), np.zeros((2, 5), np.int64),
                         np.zeros((6, 5), np.int64), np.zeros((max(1, n_sil), 4), np.int64),
                         np.zeros((2, max(1, n_robots)), np.uint8), np.zeros((max(1, n_bab), 10), np.int64),
                         np.zeros(max(1, n_bab)), np.zeros((2048, 8), np.int64), np.zeros((2048, 64), np.uint8),
                         np.full(2048, -1, np.int64), np.zeros((max(1, n_cap), 3), np.int64),
                         np.zeros((max(1, n_cap), max_count if n_cap else 1, 64), np.uint8),
                         np.zeros((max(1, n_cap), max_count if n_cap else 1, 64), np.uint8),
                         np.zeros((65536, 2), np.int64), np.zeros(64, np.uint8), np.full(2048, -1, np.int16),
                         np.zeros(8, np.int64))


def dummy_faults(n_robots: int) -> kf.FaultState:
    """The arrays of a run without injected faults (the compiled step never touches them)."""
    return _state(n_robots, 0, 0, 0, 1)


def _fault_events(names: list[str]) -> dict:
    def who(row):
        side = ("controller", "plant")[int(row[2])]
        r = int(row[3])
        return f"{side}:{names[r] if r < len(names) else r + 1}"

    return {
        kf.EV_SILENT: (TIME_STEP, lambda row, v: (f"{who(row)} goes silent", "WARN")),
        kf.EV_BACK: (TIME_STEP, lambda row, v: (f"{who(row)} is back on the bus", "WARN")),
        kf.EV_BABBLE_START: (TIME_STEP, lambda row, v: (f"babbling node starts on ID 0x{int(row[2]):03X} at "
                                                        f"{v[0]:g} Hz", "WARN")),
        kf.EV_BABBLE_STOP: (TIME_NS, lambda row, v: (f"babbling node on ID 0x{int(row[2]):03X} stops "
                                                     f"({int(row[3])} frames delivered)", "INFO")),
    }


FAULT_EVENTS = _fault_events


class FaultManipulator:
    """The compiled manipulator of one run (module docstring)."""

    def __init__(self, cfg, *, seed: int, dt: float, names: list[str], catalog, weight_shape: tuple[int, int],
                 stream: tuple[int, ...] = ()):
        from wmr_cosim.cosim.faults import parse_node

        self.cfg = cfg
        self.dt = dt
        self.dt_ns = dt_ns = to_ns(dt)
        self.names = list(names)
        self.cat = catalog
        self.weight_shape = weight_shape
        R = len(names)
        self.rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), FAULT_STREAM, *stream])))
        self.foreign = []
        for f in cfg.foreign_weights:
            self.foreign.append({"cfg": f, "r": f.robot - 1, "k0": self._step(f.start), "k1": self._step(f.stop),
                                 "every": period_steps(f.period, dt), "seq": 0x8000, "sender": None})
        cap_robots = sorted({f["r"] for f in self.foreign if f["cfg"].kind == "stale"})
        wl = catalog.weight_layout
        F = _state(R, len(cfg.silent), len(cfg.babble), len(cap_robots), wl.max_count)
        self.F = F
        F.pcg[:] = make_pcg(self.rng)
        iv = F.iv
        iv[kf.F_K_START] = self._step(cfg.start)
        iv[kf.F_K_STOP] = self._step(cfg.stop)
        iv[kf.F_DT_NS] = dt_ns
        iv[kf.F_ANY_SEND] = int(cfg.delay_steps.any() or cfg.delay_random_steps.any() or cfg.duplicate.any()
                                or cfg.reorder.any())
        iv[kf.F_ANY_DELIVER] = int(cfg.loss.any() or cfg.bitflip.any())
        iv[kf.F_UPOS] = kf.UBLOCK  # the first draw fetches a block, as the Python manipulator did
        iv[kf.F_BRS_FLAGS] = FL_FD | (FL_BRS if catalog.brs else 0)
        for fid, (kind, robot) in ((f, catalog.kind_of(f)) for f in catalog.kind_map()):
            if kind in KINDS:
                F.kind[fid] = KINDS.index(kind)  # not the start-up HELLO of real-time runs
            F.robot[fid] = -1 if robot is None else robot
        F.p[0], F.p[1] = cfg.loss.values(), cfg.bitflip.values()
        F.p[2], F.p[3] = cfg.duplicate.values(), cfg.reorder.values()
        F.d[0], F.d[1] = cfg.delay_steps.values(), cfg.delay_random_steps.values()
        for i, s in enumerate(cfg.silent):
            side, r = parse_node(s.node, self.names)
            F.sil[i] = (0 if side == "controller" else 1, r, self._step(s.start), self._step(s.stop))
        iv[kf.F_N_SIL] = len(cfg.silent)
        for i, b in enumerate(cfg.babble):
            F.bab[i, kf.B_ID], F.bab[i, kf.B_DLC] = b.id, b.dlc
            F.bab[i, kf.B_PAYLOAD] = ("random", "zeros", "ones").index(b.payload)
            F.bab[i, kf.B_K0], F.bab[i, kf.B_T_STOP] = self._step(b.start), self._ns(b.stop)
            F.bab[i, kf.B_PERIOD] = max(1, int(round(1e9 / b.rate_hz)))
            F.bab[i, kf.B_NEXT] = self._ns(b.start)
            F.bab_rate[i] = b.rate_hz
        iv[kf.F_N_BAB] = len(cfg.babble)
        self.cap_slot = {}
        for c, r in enumerate(cap_robots):
            F.cap_robot[catalog.frame_id("weight", r)] = c
            F.cap_iv[c, 0] = -1
            self.cap_slot[r] = c
        F.wl[:] = (wl.seq[0], wl.seq[1], wl.header_bytes, wl.index[0], wl.index[1], wl.count[0], wl.count[1],
                   wl.max_count)
        self.injected_arrays = {k: 0 for k in FOREIGN_KINDS}
        self.injected_log: list[tuple[int, int, str]] = []  # (robot 0-based, seq, kind) of injected arrays
        self.event_table = _fault_events(self.names)

    def _step(self, t: float) -> int:
        return steps(t, self.dt) if t < MAX_TIME else NEVER

    def _ns(self, t: float) -> int:
        return to_ns(t) if t < MAX_TIME else NEVER

    # -- injected weight arrays (Python, between the phases of a step start) ------------------
    def next_injection(self, k: int) -> int:
        """The first step >= k at which an injected array is due (NEVER if none)."""
        best = NEVER
        for f in self.foreign:
            k0, k1, ev = f["k0"], f["k1"], f["every"]
            if k >= k1:
                continue
            kk = k0 if k <= k0 else k0 + -(-(k - k0) // ev) * ev
            if kk < k1:
                best = min(best, kk)
        return best

    def _u(self) -> float:
        """`faults._u` on the same arrays (a new block of uniforms from the generator when used up)."""
        F = self.F
        pos = int(F.iv[kf.F_UPOS])
        if pos >= kf.UBLOCK:
            F.ubuf[:] = self.rng.random(kf.UBLOCK)
            pos = 0
        F.iv[kf.F_UPOS] = pos + 1
        return float(F.ubuf[pos])

    def inject(self, k: int, enqueue) -> None:
        """The injected arrays due at step k, in the scenario's order, each frame to `enqueue`."""
        F = self.F
        to_numpy(F.pcg, self.rng)
        try:
            t0 = k * self.dt_ns
            for f in self.foreign:
                if f["k0"] <= k < f["k1"] and (k - f["k0"]) % f["every"] == 0:
                    self._inject(f, t0, enqueue)
        finally:
            from_numpy(F.pcg, self.rng)

    def _inject(self, f: dict, t_ns: int, enqueue) -> None:
        kind, r = f["cfg"].kind, f["r"]
        cat = self.cat
        fid = cat.frame_id("weight", r)
        wl = cat.weight_layout
        if kind == "stale":
            c = self.cap_slot.get(r)
            n = int(self.F.cap_iv[c, 2]) if c is not None else 0
            if not n:
                return
            datas = [bytes(self.F.cap_complete[c, i]) for i in range(n)]
            seq = (int.from_bytes(datas[0][:wl.header_bytes], "little") >> wl.seq[0]) & wl.seq[1]
        else:
            W = self.rng.normal(0.0, 0.5, self.weight_shape)
            seq = f["seq"]
            if kind == "nonfinite":
                datas = self._nonfinite(r, seq, W)
            else:
                if f["sender"] is None:
                    f["sender"] = cw.make_sender(r, self.weight_shape, "float16", catalog=cat)
                cfg, S = f["sender"]
                S.v[cw.S_SEQ] = seq  # far from the real sender's sequence numbers
                out = make_frames(4096)
                cw.sender_encode(S, cfg, np.ascontiguousarray(W), out, 0, cw.make_weight_mac(None))
                datas = [bytes(out.data[i, :out.dlen[i]]) for i in range(int(out.n[0]))]
            f["seq"] = (f["seq"] + 1) & 0xFFFF
            if kind == "incomplete":
                datas = datas[:max(1, len(datas) // 2)]
            elif kind == "corrupted":
                j = int(self._u() * len(datas))
                d = bytearray(datas[j])
                hb = wl.header_bytes
                d[hb + int(self._u() * (len(d) - hb))] ^= 1 << int(self._u() * 8)
                datas[j] = bytes(d)
        self.injected_arrays[kind] += 1
        self.F.iv[kf.F_INJECTED_FRAMES] += len(datas)
        self.injected_log.append((r, seq, kind))
        flags = FL_FD | (FL_BRS if cat.brs else 0)
        for d in datas:
            enqueue(fid, flags, d, ORIGIN_INJECT, t_ns)

    def _nonfinite(self, r: int, seq: int, W: np.ndarray) -> list[bytes]:
        """A well-formed float16 weight exchange (correct CRC) whose array holds NaN and inf."""
        h = W.astype("<f2")
        flat = h.reshape(-1)
        flat[int(self.rng.integers(0, flat.size))] = np.float16(np.nan)
        flat[int(self.rng.integers(0, flat.size))] = np.float16(np.inf)
        stream = float16_stream(h)
        per = self.cat.weight_layout.payload_bytes
        count = -(-len(stream) // per)
        stream = stream.ljust(count * per, b"\0")
        return [self.cat.segment_bytes(seq, i, count, stream[i * per:(i + 1) * per]) for i in range(count)]

    # -- what tests read (read-only views of the compiled arrays) ---------------------------------
    @property
    def offline(self) -> dict[tuple[str, int], bool]:
        """(side, robot 0-based) -> off the bus now, side "controller" or "plant" (the Python
        manipulator's `offline`)."""
        off = self.F.offline
        return {(side, r): bool(off[s, r]) for s, side in enumerate(("controller", "plant"))
                for r in range(len(self.names))}

    @property
    def babblers(self) -> list[dict]:
        """Each babbling node: its ID, next send time [ns], whether its frame is pending in the bus
        model, frames sent and delivered (the Python manipulator's `babblers`)."""
        F = self.F
        return [{"id": int(b[kf.B_ID]), "next": int(b[kf.B_NEXT]), "pending": bool(b[kf.B_PENDING]),
                 "n": int(b[kf.B_N]), "delivered": int(b[kf.B_DELIVERED])} for b in F.bab[:int(F.iv[kf.F_N_BAB])]]

    # -- reports ----------------------------------------------------------------------------------
    def report(self) -> dict:
        F = self.F
        out = {name: {KINDS[i]: int(n) for i, n in enumerate(F.counts[c]) if n} for c, name in enumerate(kf.INJECTED)}
        out["babble_frames"] = {f"0x{b.id:03X}": int(F.bab[i, kf.B_DELIVERED]) for i, b in enumerate(self.cfg.babble)}
        out["foreign_weight_arrays"] = {k: v for k, v in self.injected_arrays.items() if v}
        out["foreign_weight_frames"] = int(F.iv[kf.F_INJECTED_FRAMES])
        n = int(F.iv[kf.F_CORR_N])
        out["corrupted_weight_arrays"] = len({(int(a), int(b)) for a, b in F.corrupted[:n]})
        return out

    @property
    def counts(self) -> dict[str, list[int]]:
        """Frames manipulated, per kind of fault (`INJECTED`) and frame kind (`KINDS` order)."""
        return {name: [int(n) for n in self.F.counts[c]] for c, name in enumerate(kf.INJECTED)}

    @property
    def corrupted_weights(self) -> list[tuple[int, int]]:
        """(sender, seq) of every weight frame delivered with a flipped bit, in delivery order."""
        F = self.F
        return [(int(a), int(b)) for a, b in F.corrupted[:int(F.iv[kf.F_CORR_N])]]

    @property
    def babble_frames(self) -> list[int]:
        """Frames each babbling node got onto the bus (delivered)."""
        return [int(n) for n in self.F.bab[:int(self.F.iv[kf.F_N_BAB]), kf.B_DELIVERED]]

    @property
    def injected_frames(self) -> int:
        return int(self.F.iv[kf.F_INJECTED_FRAMES])

    def is_silent(self, side: str, r: int) -> bool:
        return bool(self.F.offline[("controller", "plant").index(side), r])

    def totals(self) -> dict[str, int]:
        F = self.F
        tot = {name: int(F.counts[c].sum()) for c, name in enumerate(kf.INJECTED)}
        tot["babble"] = int(F.bab[:int(F.iv[kf.F_N_BAB]), kf.B_DELIVERED].sum())
        tot["injected"] = int(F.iv[kf.F_INJECTED_FRAMES])
        return tot

    def state(self) -> dict:
        F = self.F
        return {"F": {f: np.array(getattr(F, f), copy=True) for f in kf.FaultState._fields},
                "injected_arrays": dict(self.injected_arrays), "injected_log": [list(x) for x in self.injected_log],
                "foreign": [f["seq"] for f in self.foreign]}

    def load_state(self, st: dict) -> None:
        for f, a in st["F"].items():
            getattr(self.F, f)[...] = a
        self.injected_arrays = {k: int(v) for k, v in st["injected_arrays"].items()}
        self.injected_log = [(int(r), int(s), str(k)) for r, s, k in st["injected_log"]]
        for f, seq in zip(self.foreign, st["foreign"]):
            f["seq"] = int(seq)
