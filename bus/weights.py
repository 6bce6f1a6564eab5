"""NN-weight sharing over CAN FD: segmentation, checksums, reassembly, delta coding.

One robot's weight matrix W (N x 2 = 2160 x 2 float64) is far too big for one frame.
Each exchange turns it into a byte *stream*, cut into WSEG frames (ID 0x400 + robot,
64 bytes: 5-byte header ``seq:16 | index:12 | count:12`` + 59 stream bytes, layout
from the DBC)::

    stream = descriptor (12 B) + body, zero-padded to count * 59 bytes
    descriptor = <fmt:u8 cols:u8 rows:u16 base_seq:u16 n_entries:u16 crc32:u32>

    fmt 1  float32   body = N*cols float32                     (full array)
    fmt 2  float16   body = N*cols float16                     (full array / key-frame)
    fmt 3  delta     body = n x u16 flat index, n x f16 diff    (sparse, "pairs")
    fmt 4  delta     body = ceil(N*cols/8) B bitmap, n x f16    (sparse, "bitmap")

``crc32`` is zlib's CRC-32 over the first 8 descriptor bytes followed by the
*reconstructed* array as little-endian float64 (what the receiver will hold after this
exchange), and the padding must be zero, so a bit flip anywhere in the stream, a
segment from another array, and a delta applied to the wrong base are all detected.
``seq`` (16 bit, wraps) increments every exchange.

Encodings (``BusConfig.weight_encoding``):

* ``float32`` / ``float16``: the full array every exchange (294 / 147 frames for
  4320 values). float16 keeps 11 significant bits (relative error <= 2^-11); values
  beyond +-65504 are refused.
* ``delta``: sender and receivers keep a *mirror* (the last reconstructed array). Every
  ``keyframe_every``-th exchange (and the first, and after :meth:`WeightSender.force_keyframe`)
  is a float16 key-frame; the others send ``diff = W - mirror`` (as float16) for the
  entries with ``|diff| > threshold + 2^-11 |W|`` (the absolute threshold plus float16's
  own rounding, so a key-frame's rounding is not re-sent), pairs or bitmap, whichever is
  shorter (a key-frame if that is shorter still). With ``max_frames > 0`` a delta never exceeds that many
  frames: the largest differences go first and the rest stays in ``W - mirror`` for the
  next exchanges (error feedback), so the worst-case bus load is bounded. The receiver
  applies a delta only to the mirror whose seq equals ``base_seq`` and checks the CRC, so
  a receiver that joined late or lost a frame rejects deltas ("no_base"/"checksum") until
  the next key-frame, and never holds a silently wrong array. Mirror error is at most
  ``threshold + 2^-11 |W|`` per entry (float16 accuracy plus the threshold) whenever a
  delta is not truncated.

Authenticated arrays (``secoc``, :mod:`bus.secoc`): the stream is prefixed with a
4-byte freshness value (the sender's exchange counter) and a truncated MAC over the WSEG
ID, seq, segment count, freshness and the rest of the padded stream. The receiver checks
the MAC before anything else ("bad_mac": a forged array, a spoofed neighbour, a frame
spliced in) and then that the freshness value is newer than the last accepted one from
that sender ("replay"). The prefix costs 4 + mac_bytes bytes per exchange.

Receiver (:class:`WeightReceiver`): accepts only configured senders; keeps one
reassembly per sender; delivers only complete, CRC-verified, finite arrays, newer
than anything seen from that sender; everything else is counted in
``receiver.rejects`` (reasons in ``WEIGHT_REJECT_REASONS``; frame-level reasons count
frames, array-level ones count arrays). A frame that is not a weight frame at all is
ignored (``feed`` returns False) and not counted. ``on_outcome(sender, seq, frames, outcome)``,
if set, hears every array decision ("accepted" or the array-level reason) for the trace's
weight-exchange events.

Decoded arrays are new float64 arrays of the configured shape, owned by the caller.
"""
from __future__ import annotations

import math
import struct
import zlib
from typing import Callable, Iterable, NamedTuple

import can
import numpy as np

from .catalog import Catalog, RejectCounter
from .timing import frame_bits, frame_time

ENCODINGS = ("float32", "float16", "delta")
FMT_FLOAT32, FMT_FLOAT16, FMT_PAIRS, FMT_BITMAP = 1, 2, 3, 4
FMT_NAMES = {FMT_FLOAT32: "float32", FMT_FLOAT16: "float16", FMT_PAIRS: "delta-pairs", FMT_BITMAP: "delta-bitmap"}
_DESC = struct.Struct("<BBHHHI")
DESCRIPTOR_BYTES = _DESC.size  # 12
F16_MAX = 65504.0
WEIGHT_REJECT_REASONS = (
    # per frame
    "unexpected_sender", "wrong_length", "bad_header", "stale", "duplicate", "inconsistent",
    # per array
    "incomplete", "malformed", "shape", "no_base", "checksum", "nonfinite",
    # per array, authenticated streams (bus.secoc)
    "bad_mac", "replay",
)


class ExchangeStats(NamedTuple):
    seq: int
    fmt: str  # float32 | float16 | delta-pairs | delta-bitmap
    frames: int
    stream_bytes: int  # descriptor + body (before padding)
    entries: int  # values carried (N*cols for full arrays)
    bits: int  # worst-case stuffed bits on the wire
    truncated: bool  # a delta limited by max_frames

    def bus_time(self, nominal_bitrate: float, data_bitrate: float, brs: bool = True) -> float:
        """Worst-case bus time of this exchange [s]."""
        return self.frames * frame_time(64, nominal_bitrate, data_bitrate, True, brs)


class Delivered(NamedTuple):
    sender: int
    seq: int
    array: np.ndarray


F16_REL = 2.0**-11  # float16 round-to-nearest relative error bound


def _crc(head: bytes, a: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(a, dtype="<f8").tobytes(), zlib.crc32(head))


def float16_stream(h: np.ndarray) -> bytes:
    """The byte stream of a float16 key-frame exchange of the (rows, cols) array `h`: descriptor,
    CRC over descriptor + values, values; for any values, non-finite ones included (the fault
    manipulator injects such arrays to test that receivers refuse them)."""
    h = np.ascontiguousarray(h, dtype="<f2")
    rows, cols = h.shape
    head = _DESC.pack(FMT_FLOAT16, cols, rows, 0, 0, 0)[:8]
    return head + struct.pack("<I", _crc(head, h.astype(np.float64))) + h.tobytes()


def _frames_for(stream_bytes: int, per_frame: int = 59) -> int:
    return -(-stream_bytes // per_frame)


def body_bytes(fmt: int, n_values: int, n_entries: int = 0) -> int:
    if fmt == FMT_FLOAT32:
        return 4 * n_values
    if fmt == FMT_FLOAT16:
        return 2 * n_values
    if fmt == FMT_PAIRS:
        return 4 * n_entries
    if fmt == FMT_BITMAP:
        return (n_values + 7) // 8 + 2 * n_entries
    raise ValueError(f"unknown weight format {fmt}")


def full_frames(n_values: int, encoding: str, per_frame: int = 59, prefix: int = 0) -> int:
    """Frames of one full-array exchange (float32 / float16; delta key-frames are float16).
    `prefix`: bytes in front of the stream (freshness + MAC of authenticated arrays)."""
    fmt = FMT_FLOAT32 if encoding == "float32" else FMT_FLOAT16
    return _frames_for(prefix + DESCRIPTOR_BYTES + body_bytes(fmt, n_values), per_frame)


def delta_frames(n_values: int, n_entries: int, per_frame: int = 59, prefix: int = 0) -> int:
    """Frames of a delta carrying n_entries changed values (shorter of pairs and bitmap)."""
    pairs = body_bytes(FMT_PAIRS, n_values, n_entries) if n_values <= 65536 else math.inf
    return _frames_for(prefix + DESCRIPTOR_BYTES + min(pairs, body_bytes(FMT_BITMAP, n_values, n_entries)), per_frame)


def worst_case_frames(n_values: int, encoding: str, keyframe_every: int = 10, max_frames: int = 0,
                      per_frame: int = 59, prefix: int = 0) -> tuple[float, int]:
    """(worst-case mean frames per exchange, largest single exchange) for one sender."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown weight encoding {encoding!r}; expected one of {ENCODINGS}")
    if encoding != "delta":
        f = full_frames(n_values, encoding, per_frame, prefix)
        return float(f), f
    key = full_frames(n_values, "float16", per_frame, prefix)
    k = max(1, int(keyframe_every))
    d = min(key, max_frames) if max_frames > 0 else key
    return (key + (k - 1) * d) / k, key


class WeightSender:
    """Turns one robot's weight array into the WSEG frames of one exchange."""

    def __init__(self, robot: int, shape: tuple[int, int] = (2160, 2), encoding: str = "float16", *,
                 threshold: float = 1e-3, keyframe_every: int = 10, max_frames: int = 0,
                 catalog: Catalog | None = None, secoc=None) -> None:
        if encoding not in ENCODINGS:
            raise ValueError(f"unknown weight encoding {encoding!r}; expected one of {ENCODINGS}")
        rows, cols = (int(shape[0]), int(shape[1]))
        if not (1 <= rows <= 0xFFFF and 1 <= cols <= 0xFF):
            raise ValueError(f"weight shape {shape} not supported (rows <= 65535, cols <= 255)")
        if not (threshold >= 0 and math.isfinite(threshold)):
            raise ValueError("threshold must be finite and >= 0")
        if keyframe_every < 1 or max_frames < 0:
            raise ValueError("keyframe_every must be >= 1 and max_frames >= 0")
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
        if full_frames(self.n_values, "float32" if encoding == "float32" else "float16", self._per_frame,
                       self._prefix) > wl.max_count:
            raise ValueError(f"weight array of {self.n_values} values needs more than {wl.max_count} segments")
        if encoding == "delta" and self.max_frames and self.n_values > 65536:
            # no pairs format (16-bit indices): every delta carries the whole bitmap
            least = _frames_for(self._prefix + DESCRIPTOR_BYTES + body_bytes(FMT_BITMAP, self.n_values, 1),
                                self._per_frame)
            if self.max_frames < least:
                raise ValueError(f"max_frames = {self.max_frames} cannot hold a delta of {self.n_values} values "
                                 f"(the bitmap alone needs {least} frames)")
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
        self.done_seq = None  # seq of the last completed (accepted or rejected) array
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
                if age <= self.stale_window:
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
        peer.done_seq = seq
        try:
            arr = self._complete(peer, stream, count, sender, seq)
        except Exception:  # noqa: BLE001 - a stream whose fields do not fit its length
            arr = "malformed"
        if isinstance(arr, str):
            rej.add(arr)
            if self.on_outcome is not None:
                self.on_outcome(sender, seq, count, arr)
            return True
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
            peer.fresh = fresh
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
