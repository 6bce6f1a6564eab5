"""The Python weight transport: `WeightSender`, `WeightReceiver`, the twins of `bus.compiled.weights`
and `bus.compiled.weights_rx` (the rules: `bus.weights`' module docstring)."""
from __future__ import annotations

import math
import struct
from typing import Callable, Iterable

import can
import numpy as np

from wmr_cosim.bus.catalog import Catalog, RejectCounter
from wmr_cosim.bus.timing import frame_bits
from wmr_cosim.bus.weights import (DESCRIPTOR_BYTES, ENCODINGS, F16_MAX, F16_REL, FMT_BITMAP, FMT_FLOAT16,
                                   FMT_FLOAT32, FMT_NAMES, FMT_PAIRS, _DESC, Delivered, ExchangeStats, _crc,
                                   _frames_for, body_bytes, check_sender)

__all__ = ["WeightSender", "WeightReceiver", "Delivered", "ExchangeStats"]


class WeightSender:
    """Turns one robot's weight array into the WSEG frames of one exchange."""

    def __init__(self, robot: int, shape: tuple[int, int] = (2160, 2), encoding: str = "float16", *,
                 threshold: float = 1e-3, keyframe_every: int = 10, max_frames: int = 0,
                 catalog: Catalog | None = None, secoc=None) -> None:
        check_sender(robot, shape, encoding, threshold=threshold, keyframe_every=keyframe_every,
                     max_frames=max_frames, catalog=catalog, secoc=secoc)
        rows, cols = (int(shape[0]), int(shape[1]))
        self.catalog = catalog if catalog is not None else Catalog()
        self.catalog.frame_id("weight", robot)  # validates robot
        self.robot, self.shape, self.encoding = robot, (rows, cols), encoding
        self.n_values = rows * cols
        self.threshold, self.keyframe_every, self.max_frames = float(threshold), int(keyframe_every), int(max_frames)
        wl = self.catalog.weight_layout
        self._per_frame = wl.payload_bytes
        self.secoc = secoc  # bus.secoc.SecOC: authenticated arrays, or None
        self._prefix = secoc.weight_prefix_bytes if secoc is not None else 0
        self._fresh = 0  # freshness counter of authenticated arrays (one per exchange)
        self._fid = self.catalog.frame_id("weight", robot)
        self._seq = 0
        self._exchanges = 0
        self._force_key = False
        self._mirror: np.ndarray | None = None
        self.last: ExchangeStats | None = None

    @classmethod
    def from_config(cls, robot: int, shape: tuple[int, int], cfg, catalog: Catalog | None = None,
                    secoc=None) -> "WeightSender":
        """From a :class:`bus.config.BusConfig`."""
        return cls(robot, shape, cfg.weight_encoding, threshold=cfg.weight_threshold,
                   keyframe_every=cfg.weight_keyframe_every, max_frames=cfg.weight_max_frames,
                   catalog=catalog if catalog is not None else Catalog.for_bus(cfg), secoc=secoc)

    @property
    def mirror(self) -> np.ndarray | None:
        """What the receivers hold after the last exchange (copy)."""
        return None if self._mirror is None else self._mirror.copy()

    def force_keyframe(self) -> None:
        """Make the next delta exchange a key-frame (e.g. a node joined)."""
        self._force_key = True

    def state(self) -> dict:
        """Everything that evolves (for checkpoints): seq, exchange count, pending key-frame, mirror.

        The error-feedback residual of capped deltas is W - mirror, so the mirror is all of it.
        """
        return {"seq": self._seq, "exchanges": self._exchanges, "force_key": self._force_key,
                "mirror": None if self._mirror is None else self._mirror.copy(),
                "last": None if self.last is None else list(self.last), "fresh": self._fresh}

    def load_state(self, st: dict) -> None:
        self._seq = int(st["seq"]) & 0xFFFF
        self._exchanges = int(st["exchanges"])
        self._force_key = bool(st["force_key"])
        m = st["mirror"]
        self._mirror = None if m is None else np.array(m, dtype=np.float64).reshape(self.shape)
        self.last = None if st["last"] is None else ExchangeStats(*st["last"])
        self._fresh = int(st.get("fresh", 0))

    def encode(self, weights, timestamp: float = 0.0) -> list[can.Message]:
        """Frames of one exchange; increments seq. Raises ValueError for bad input."""
        W = np.asarray(weights, dtype=np.float64)
        if W.shape != self.shape:
            raise ValueError(f"weights must have shape {self.shape}, got {W.shape}")
        if not np.isfinite(W).all():
            raise ValueError("weights contain NaN or inf: refusing to send")
        seq = self._seq
        n = self.n_values
        base, n_entries, truncated = 0, n, False
        if self.encoding == "float32":
            body = W.astype("<f4")
            recon = body.astype(np.float64)
            fmt, body_b = FMT_FLOAT32, body.tobytes()
        elif self.encoding == "float16" or self._key_due():
            fmt, body_b, recon = FMT_FLOAT16, *self._f16(W)
        else:
            fmt, body_b, recon, n_entries, truncated = self._delta(W)
            base = (seq - 1) & 0xFFFF
        head = _DESC.pack(fmt, self.shape[1], self.shape[0], base, n_entries if fmt >= FMT_PAIRS else 0, 0)[:8]
        stream = head + struct.pack("<I", _crc(head, recon)) + body_b
        msgs = self._segments(seq, stream, timestamp)
        self._mirror = recon.reshape(self.shape)
        self._seq = (seq + 1) & 0xFFFF
        self._exchanges += 1
        self.last = ExchangeStats(seq, FMT_NAMES[fmt], len(msgs), self._prefix + len(stream), n_entries,
                                  len(msgs) * frame_bits(64), truncated)
        return msgs

    def _key_due(self) -> bool:
        due = self._mirror is None or self._force_key or self._exchanges % self.keyframe_every == 0
        if due:
            self._force_key = False
        return due

    @staticmethod
    def _f16(W: np.ndarray) -> tuple[bytes, np.ndarray]:
        if np.abs(W).max(initial=0.0) > F16_MAX:
            raise ValueError(f"weights exceed the float16 range (|w| > {F16_MAX}); use weight_encoding = 'float32'")
        h = W.astype("<f2")
        recon = h.astype(np.float64)
        if not np.isfinite(recon).all():
            raise ValueError("weights round to inf in float16; use weight_encoding = 'float32'")
        return h.tobytes(), recon

    def _delta(self, W: np.ndarray):
        n = self.n_values
        mirror = self._mirror.ravel()
        diff = W.ravel() - mirror
        absd = np.abs(diff)
        idx = np.flatnonzero(absd > self.threshold + F16_REL * np.abs(W.ravel()))
        m = int(idx.size)
        bm = (n + 7) // 8
        pairs_ok = n <= 65536
        cost = min(4 * m if pairs_ok else math.inf, bm + 2 * m)
        key_cost = 2 * n
        cap = self.max_frames * self._per_frame - DESCRIPTOR_BYTES - self._prefix if self.max_frames else math.inf
        truncated = False
        if key_cost <= cost and key_cost <= cap:
            body_b, recon = self._f16(W)
            return FMT_FLOAT16, body_b, recon, n, False
        if cost > cap:
            m_max = max((cap // 4) if pairs_ok else 0, (cap - bm) // 2)
            m_max = int(max(0, min(m_max, m, 0xFFFF)))
            sel = np.argpartition(absd, n - m_max)[n - m_max:] if m_max else idx[:0]
            idx = np.sort(sel)
            m, truncated = m_max, True
        vals = np.clip(diff[idx], -F16_MAX, F16_MAX).astype("<f2")
        recon = mirror.copy()
        recon[idx] += vals.astype(np.float64)
        if pairs_ok and 4 * m <= bm + 2 * m:
            fmt, body_b = FMT_PAIRS, idx.astype("<u2").tobytes() + vals.tobytes()
        else:
            bits = np.zeros(n, dtype=np.uint8)
            bits[idx] = 1
            fmt, body_b = FMT_BITMAP, np.packbits(bits, bitorder="little").tobytes() + vals.tobytes()
        return fmt, body_b, recon, m, truncated

    def _segments(self, seq: int, stream: bytes, timestamp: float) -> list[can.Message]:
        per = self._per_frame
        P = self._prefix
        count = _frames_for(P + len(stream), per)
        stream = stream.ljust(count * per - P, b"\0")
        if P:
            self._fresh = (self._fresh + 1) & 0xFFFFFFFF
            stream = self.secoc.weight_prefix(self._fid, seq, count, self._fresh, stream) + stream
        seg = self.catalog.segment_bytes
        brs = self.catalog.brs
        fid = self._fid
        return [
            can.Message(timestamp=timestamp, arbitration_id=fid, is_extended_id=False, is_fd=True,
                        bitrate_switch=brs, data=seg(seq, i, count, stream[i * per:(i + 1) * per]))
            for i in range(count)
        ]


class _Peer:
    __slots__ = ("asm_seq", "asm_count", "segs", "have", "done_seq", "mirror", "mirror_seq", "latest", "fresh")

    def __init__(self) -> None:
        self.asm_seq = None
        self.asm_count = 0
        self.segs: list = []
        self.have = 0
        self.done_seq = None  # seq of the last accepted array
        self.mirror = None  # last delivered array (base for deltas)
        self.mirror_seq = None
        self.latest = None  # Delivered
        self.fresh = -1  # freshness value of the last authentic array (bus.secoc)


class WeightReceiver:
    """Reassembles and verifies the weight arrays of the configured senders."""

    def __init__(self, senders: Iterable[int], shape: tuple[int, int] = (2160, 2), *,
                 catalog: Catalog | None = None, on_array: Callable[[int, int, np.ndarray], None] | None = None,
                 stale_window: int = 16, secoc=None) -> None:
        self.catalog = catalog if catalog is not None else Catalog()
        self.shape = (int(shape[0]), int(shape[1]))
        self.n_values = self.shape[0] * self.shape[1]
        self._peers = {int(s): _Peer() for s in senders}
        for s in self._peers:
            self.catalog.frame_id("weight", s)  # validates the robot index
        self.on_array = on_array
        # on_outcome(sender, seq, frames, outcome): once per array this receiver decides on, before
        # on_array: "accepted" (verified), or its array-level reject reason ("incomplete" when a
        # newer array of the sender starts first); the trace's weight-exchange events
        self.on_outcome: Callable[[int, int, int, str], None] | None = None
        self.stale_window = int(stale_window)
        self.rejects = RejectCounter()
        self._pending: dict[int, Delivered] = {}
        self._wl = self.catalog.weight_layout
        self._per_frame = self._wl.payload_bytes
        self.secoc = secoc  # bus.secoc.SecOC: only authentic, fresh arrays; or None
        self._prefix = secoc.weight_prefix_bytes if secoc is not None else 0
        self.frames_in = 0
        self.arrays_in = 0

    @property
    def senders(self) -> tuple[int, ...]:
        return tuple(sorted(self._peers))

    def feed(self, msg: can.Message) -> bool:
        """Take one frame; True if it was a weight frame accepted into a reassembly."""
        try:
            kr = self.catalog.kind_of(msg.arbitration_id)
            if kr is None or kr[0] != "weight" or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                return False
            done = self._feed(kr[1], msg.data)
        except Exception:  # noqa: BLE001 - a receive loop must never raise
            self.rejects.add("malformed")
            return False
        if isinstance(done, Delivered):
            if self.on_array is not None:
                self.on_array(done.sender, done.seq, done.array)
            return True
        return bool(done)

    def feed_many(self, msgs: Iterable[can.Message]) -> int:
        return sum(self.feed(m) for m in msgs)

    def poll(self) -> list[Delivered]:
        """Arrays completed since the last poll: the newest per sender, in sender order."""
        out = [self._pending[s] for s in sorted(self._pending)]
        self._pending.clear()
        return out

    def latest(self, sender: int) -> Delivered | None:
        p = self._peers.get(sender)
        return None if p is None else p.latest

    def state(self) -> dict:
        """Per-sender reassembly buffers, delta bases and latest arrays, rejects (for checkpoints)."""
        peers = {}
        for j, p in self._peers.items():
            peers[str(j)] = {
                "asm_seq": p.asm_seq, "asm_count": p.asm_count, "have": p.have, "done_seq": p.done_seq,
                "segs": [b"" if x is None else bytes(x) for x in p.segs], "seg_set": [x is not None for x in p.segs],
                "mirror": None if p.mirror is None else p.mirror.copy(), "mirror_seq": p.mirror_seq,
                "latest": None if p.latest is None else {"seq": p.latest.seq, "array": p.latest.array.copy()},
                "fresh": p.fresh,
            }
        return {"peers": peers, "rejects": dict(self.rejects.counts), "pending": sorted(self._pending),
                "frames_in": self.frames_in, "arrays_in": self.arrays_in}

    def load_state(self, st: dict) -> None:
        for j, pd in st["peers"].items():
            p = self._peers[int(j)]
            p.asm_seq, p.asm_count, p.have, p.done_seq = pd["asm_seq"], int(pd["asm_count"]), int(pd["have"]), pd["done_seq"]
            p.segs = [bytes(b) if ok else None for b, ok in zip(pd["segs"], pd["seg_set"])]
            p.mirror = None if pd["mirror"] is None else np.array(pd["mirror"], dtype=np.float64).reshape(self.shape)
            p.mirror_seq = pd["mirror_seq"]
            p.fresh = int(pd.get("fresh", -1))
            lt = pd["latest"]
            p.latest = None if lt is None else Delivered(int(j), int(lt["seq"]),
                                                        np.array(lt["array"], dtype=np.float64).reshape(self.shape))
        self.rejects.counts = {k: int(v) for k, v in st["rejects"].items()}
        self._pending = {int(j): self._peers[int(j)].latest for j in st["pending"]
                         if self._peers[int(j)].latest is not None}
        self.frames_in, self.arrays_in = int(st["frames_in"]), int(st["arrays_in"])

    def _feed(self, sender: int, data):
        rej = self.rejects
        peer = self._peers.get(sender)
        if peer is None:
            rej.add("unexpected_sender")
            return False
        if len(data) != self._wl.length:
            rej.add("wrong_length")
            return False
        hdr = self.catalog.decode_segment_header(data)
        if hdr is None or hdr["index"] >= hdr["count"]:
            rej.add("bad_header")
            return False
        seq, index, count = hdr["seq"], hdr["index"], hdr["count"]
        self.frames_in += 1
        if peer.done_seq is not None:
            age = (peer.done_seq - seq) & 0xFFFF
            if age == 0:
                rej.add("duplicate")
                return False
            if age <= self.stale_window:
                rej.add("stale")
                return False
        if peer.asm_seq != seq:
            if peer.asm_seq is not None:
                age = (peer.asm_seq - seq) & 0xFFFF
                if age <= self.stale_window and not self._prefix:  # with SecOC: the assembly's seq is untrusted
                    rej.add("stale")
                    return False
                rej.add("incomplete")  # a newer array started before this one completed
                if self.on_outcome is not None:
                    self.on_outcome(sender, peer.asm_seq, peer.asm_count, "incomplete")
            peer.asm_seq, peer.asm_count, peer.segs, peer.have = seq, count, [None] * count, 0
        elif count != peer.asm_count:
            rej.add("inconsistent")
            return False
        if peer.segs[index] is not None:
            rej.add("duplicate")
            return False
        peer.segs[index] = hdr["payload"]
        peer.have += 1
        if peer.have < count:
            return True
        stream = b"".join(peer.segs)
        peer.asm_seq, peer.segs = None, []
        try:
            arr = self._complete(peer, stream, count, sender, seq)
        except Exception:  # noqa: BLE001 - a stream whose fields do not fit its length
            arr = "malformed"
        if isinstance(arr, str):
            rej.add(arr)
            if self.on_outcome is not None:
                self.on_outcome(sender, seq, count, arr)
            return True
        peer.done_seq = seq  # the marks move only for an accepted array
        if self._prefix:
            peer.fresh = int.from_bytes(stream[:4], "little")
        self.arrays_in += 1
        if self.on_outcome is not None:
            self.on_outcome(sender, seq, count, "accepted")
        d = Delivered(sender, seq, arr)
        peer.mirror, peer.mirror_seq, peer.latest = arr.copy(), seq, d  # private base for deltas
        self._pending[sender] = d
        return d

    def _complete(self, peer: _Peer, stream: bytes, count: int, sender: int, seq: int) -> np.ndarray | str:
        """The verified array, or the reason it is rejected (a `WEIGHT_REJECT_REASONS` entry)."""
        P = self._prefix
        if P:
            fresh = self.secoc.verify_weights(self.catalog.frame_id("weight", sender), seq, count, stream)
            if fresh is None:
                return "bad_mac"
            if fresh <= peer.fresh:
                return "replay"
            stream = stream[P:]
        fmt, cols, rows, base, n_entries, crc = _DESC.unpack_from(stream, 0)
        if (rows, cols) != self.shape:
            return "shape"
        n = self.n_values
        try:
            blen = body_bytes(fmt, n, n_entries)
        except ValueError:
            return "malformed"
        if _frames_for(P + DESCRIPTOR_BYTES + blen, self._per_frame) != count or stream[DESCRIPTOR_BYTES + blen:].strip(b"\0"):
            return "malformed"  # wrong segment count for this body, or non-zero padding
        o = DESCRIPTOR_BYTES
        if fmt in (FMT_FLOAT32, FMT_FLOAT16):
            cand = np.frombuffer(stream, "<f4" if fmt == FMT_FLOAT32 else "<f2", n, o).astype(np.float64)
        else:
            if peer.mirror is None or peer.mirror_seq != base:
                return "no_base"
            if fmt == FMT_PAIRS:
                idx = np.frombuffer(stream, "<u2", n_entries, o).astype(np.intp)
                vals = np.frombuffer(stream, "<f2", n_entries, o + 2 * n_entries)
                if n_entries and (idx[-1] >= n or (n_entries > 1 and not (np.diff(idx) > 0).all())):
                    return "malformed"
            else:
                bm = (n + 7) // 8
                bits = np.unpackbits(np.frombuffer(stream, np.uint8, bm, o), bitorder="little")
                if bits[n:].any():
                    return "malformed"
                idx = np.flatnonzero(bits[:n])
                if idx.size != n_entries:
                    return "malformed"
                vals = np.frombuffer(stream, "<f2", n_entries, o + bm)
            cand = peer.mirror.ravel().copy()
            cand[idx] += vals.astype(np.float64)
        if not np.isfinite(cand).all():
            return "nonfinite"
        if _crc(stream[:8], cand) != crc:
            return "checksum"
        return cand.reshape(self.shape)
