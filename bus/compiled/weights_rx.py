"""The compiled weight receiver: `bus.weights.WeightReceiver._feed` / `_complete`, rule for rule.

One `ReceiverState` per receiving node, with a *peer slot* per configured sender
(``make_receiver(senders, ...)``: slot p is ``senders[p]``). The caller maps frames to
slots: it calls `receiver_feed` only for WSEG frames (ID 0x400 + robot, 11-bit, not
remote, not error: what `WeightReceiver.feed` ignores without counting it is the caller's
to skip), with ``peer_slot = slot_of(robot)``, or -1 for the WSEG frame of a robot that is
not among the senders (counted as "unexpected_sender", as Python does).
``peer_slots(cfg)`` gives ``{frame_id: slot}``; in compiled code ``cfg.id_slot[fid]`` (11-bit
IDs) is the slot, -1 for the WSEG ID of another robot, -2 for an ID that is not a WSEG ID.
``receiver_feed_frames(R, cfg, F, start, stop, O, K)`` is `WeightReceiver.feed_many` over the
frames F[start:stop] of a `bus.compiled.frames.Frames` buffer, that filter included (frames
that are not WSEG frames, extended, remote or error frames are skipped, not counted).

    cfg, R = make_receiver(senders, shape, catalog=, stale_window=16, secoc=)
    O = make_outcomes(capacity)
    code = receiver_feed(R, cfg, peer_slot, data, dlen, O, K)   # K = make_weight_mac(secoc)

Return codes: FEED_TAKEN (1), FEED_ACCEPTED (2: this frame completed an accepted array, now
in ``R.latest[p]``), FEED_REFUSED (3: it completed an array that was rejected): these
are Python's True; a rejected frame returns minus its reject code (Python's False).
Reject codes are `WEIGHT_REJECT_REASONS` index + 1 (``R.rejects[code - 1]`` counts them);
outcome code 0 is "accepted".

Every array decision (`WeightReceiver.on_outcome`) is a row ``(sender robot, seq, frames,
outcome code)`` appended to the `Outcomes` buffer (``O.n[0]`` rows used, ``O.n[1]`` rows
dropped because it was full); "incomplete" rows come when a newer array of the sender
starts before the old one completed, as in Python.

Per-peer numbers ``R.pv[p]`` (int64, -1 for Python's None): PV_ASM_SEQ, PV_ASM_COUNT,
PV_HAVE, PV_DONE_SEQ, PV_MIRROR_SEQ, PV_LATEST_SEQ, PV_PENDING (set on acceptance: the
caller clears it when it takes the array, as `poll`), PV_FRESH (SecOC freshness of the
last accepted array, -1 at start). PV_DONE_SEQ (duplicates, the stale window) and PV_FRESH
(replays) move only when an array is accepted (MAC, freshness, CRC and every other check
good): an array that is refused (a forged one with a higher seq or freshness, a broken one)
locks no genuine array out. With SecOC a frame of a seq older than the assembly in progress
(within the stale window) is not refused either: it replaces the assembly (an "incomplete"
outcome), since a single unauthenticated frame with a higher seq would otherwise lock the
sender's genuine arrays out. ``R.segs[p, i]`` segment payloads, ``R.have[p, i]``
which are there, ``R.mirror[p]`` the delta base, ``R.latest[p]`` the last accepted array;
``R.counts`` = (frames_in, arrays_in).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np
from numba import njit

from ..catalog import Catalog
from ..weights import DESCRIPTOR_BYTES, FMT_BITMAP, FMT_FLOAT16, FMT_FLOAT32, FMT_PAIRS, WEIGHT_REJECT_REASONS
from .crc import crc32_array, crc32_update, simd_crc32
from .frames import FL_ERR, FL_EXT, FL_RTR
from .half import all_finite, f16_bits_to_f64, f32_from_bits
from .le import get16, get32
from .sha256 import hmac_begin, hmac_final, hmac_update

__all__ = ["ReceiverConfig", "ReceiverState", "Outcomes", "make_receiver", "make_outcomes", "receiver_feed",
           "receiver_feed_frames", "peer_slots", "rejects_dict", "outcome_rows", "FEED_TAKEN", "FEED_ACCEPTED",
           "FEED_REFUSED",
           "OUTCOMES", "PV_ASM_SEQ", "PV_ASM_COUNT", "PV_HAVE", "PV_DONE_SEQ", "PV_MIRROR_SEQ", "PV_LATEST_SEQ",
           "PV_PENDING", "PV_FRESH", "C_FRAMES_IN", "C_ARRAYS_IN"] + [f"R_{r.upper()}" for r in WEIGHT_REJECT_REASONS]

OUTCOMES = ("accepted",) + WEIGHT_REJECT_REASONS  # outcome code -> name
(R_UNEXPECTED_SENDER, R_WRONG_LENGTH, R_BAD_HEADER, R_STALE, R_DUPLICATE, R_INCONSISTENT, R_INCOMPLETE,
 R_MALFORMED, R_SHAPE, R_NO_BASE, R_CHECKSUM, R_NONFINITE, R_BAD_MAC, R_REPLAY) = range(1, 15)
assert OUTCOMES[R_REPLAY] == "replay" and OUTCOMES[R_INCOMPLETE] == "incomplete"
FEED_TAKEN, FEED_ACCEPTED, FEED_REFUSED = 1, 2, 3
PV_ASM_SEQ, PV_ASM_COUNT, PV_HAVE, PV_DONE_SEQ, PV_MIRROR_SEQ, PV_LATEST_SEQ, PV_PENDING, PV_FRESH = range(8)
_PV_SIZE = 8
C_FRAMES_IN, C_ARRAYS_IN = 0, 1
_DESC = DESCRIPTOR_BYTES
FRESHNESS_BYTES = 4
# int64 (not literal) arguments: a compiled call with a literal int compiles a specialisation per literal
_0, _8, _10 = np.int64(0), np.int64(8), np.int64(10)


class ReceiverConfig(NamedTuple):
    rows: int
    cols: int
    n: int
    per_frame: int  # 59
    header_bytes: int  # 5
    length: int  # 64
    seq_shift: int
    seq_mask: int
    index_shift: int
    index_mask: int
    count_shift: int
    count_mask: int
    max_count: int  # 4095
    stale_window: int
    prefix: int  # SecOC prefix bytes, 0 without SecOC
    mac_bytes: int
    n_peers: int
    crc_fn: int  # address of a library CRC-32 (bus.compiled.crc.simd_crc32), 0: the table CRC
    senders: np.ndarray  # int64[P]: robot of each peer slot
    fids: np.ndarray  # int64[P]: its WSEG ID
    id_slot: np.ndarray  # int64[2048]: peer slot of each 11-bit ID (-1 WSEG of another robot, -2 not WSEG)


class ReceiverState(NamedTuple):
    pv: np.ndarray  # int64[P, 8]: PV_* above
    segs: np.ndarray  # uint8[P, max_count, per_frame]
    have: np.ndarray  # uint8[P, max_count]
    mirror: np.ndarray  # float64[P, n]
    latest: np.ndarray  # float64[P, n]
    rejects: np.ndarray  # int64[14]: WEIGHT_REJECT_REASONS order
    counts: np.ndarray  # int64[2]: frames_in, arrays_in
    cand: np.ndarray  # float64[n] scratch: the array being checked
    head: np.ndarray  # uint8[16] scratch
    mac: np.ndarray  # uint8[32] scratch


class Outcomes(NamedTuple):
    n: np.ndarray  # int64[2]: rows used, rows dropped (full)
    rows: np.ndarray  # int64[N, 4]: sender robot, seq, frames, outcome code (OUTCOMES)


def make_receiver(senders: Sequence[int], shape: tuple[int, int] = (2160, 2), *, catalog: Catalog | None = None,
                  stale_window: int = 16, secoc=None) -> tuple[ReceiverConfig, ReceiverState]:
    """Config and state of one node's receiver for `senders` (slot p = senders[p], in the given order)."""
    cat = catalog if catalog is not None else Catalog()
    senders = [int(s) for s in senders]
    if len(set(senders)) != len(senders):
        raise ValueError(f"senders must be distinct: {senders}")
    fids = [cat.frame_id("weight", s) for s in senders]  # validates the robots
    wl = cat.weight_layout
    rows, cols = int(shape[0]), int(shape[1])
    n = rows * cols
    P = len(senders)
    id_slot = np.full(2048, -2, np.int64)
    for fid in cat.kind_map():
        if cat.kind_of(fid)[0] == "weight" and fid < 2048:
            id_slot[fid] = -1
    id_slot[fids] = np.arange(P)
    cfg = ReceiverConfig(rows, cols, n, wl.payload_bytes, wl.header_bytes, wl.length, wl.seq[0], wl.seq[1],
                         wl.index[0], wl.index[1], wl.count[0], wl.count[1], wl.max_count, int(stale_window),
                         secoc.weight_prefix_bytes if secoc is not None else 0,
                         int(secoc.mac_bytes) if secoc is not None else 0, P, simd_crc32(),
                         np.array(senders, np.int64).reshape(P), np.array(fids, np.int64).reshape(P), id_slot)
    pv = np.zeros((P, _PV_SIZE), np.int64)
    pv[:, [PV_ASM_SEQ, PV_DONE_SEQ, PV_MIRROR_SEQ, PV_LATEST_SEQ, PV_FRESH]] = -1
    R = ReceiverState(pv, np.zeros((P, wl.max_count, wl.payload_bytes), np.uint8),
                      np.zeros((P, wl.max_count), np.uint8),
                      np.zeros((P, n)), np.zeros((P, n)), np.zeros(len(WEIGHT_REJECT_REASONS), np.int64),
                      np.zeros(2, np.int64), np.zeros(n), np.zeros(16, np.uint8), np.zeros(32, np.uint8))
    return cfg, R


def make_outcomes(capacity: int) -> Outcomes:
    return Outcomes(np.zeros(2, np.int64), np.zeros((int(capacity), 4), np.int64))


def peer_slots(cfg: ReceiverConfig) -> dict[int, int]:
    """{WSEG frame ID: peer slot}."""
    return {int(f): p for p, f in enumerate(cfg.fids)}


def rejects_dict(R: ReceiverState) -> dict[str, int]:
    """The receiver's rejects as `WeightReceiver.rejects.as_dict()` (non-zero reasons, sorted)."""
    return dict(sorted((WEIGHT_REJECT_REASONS[i], int(c)) for i, c in enumerate(R.rejects) if c))


def outcome_rows(O: Outcomes, start: int = 0) -> list[tuple[int, int, int, str]]:
    """Rows [start, n) as `on_outcome` arguments (sender, seq, frames, outcome name)."""
    return [(int(a), int(b), int(c), OUTCOMES[int(d)]) for a, b, c, d in O.rows[start:int(O.n[0])]]


@njit(cache=True, nogil=True, _nrt=False)
def _outcome(O, sender, seq, frames, code):
    i = O.n[0]
    if i >= O.rows.shape[0]:
        O.n[1] += 1
        return
    O.rows[i, 0] = sender
    O.rows[i, 1] = seq
    O.rows[i, 2] = frames
    O.rows[i, 3] = code
    O.n[0] = i + 1


@njit(cache=True, nogil=True, _nrt=False, inline="always")  # one call site: no library of its own
def _complete(R, cfg, p, seq, count, K):
    """`WeightReceiver._complete` on the stream R.segs[p, :count]: 0 or the reject code."""
    per = cfg.per_frame
    stream = R.segs[p].reshape(R.segs.shape[1] * per)
    L = count * per
    P = cfg.prefix
    pv = R.pv[p]
    if P:
        hd = R.head
        fid = cfg.fids[p]
        for k in range(2):
            hd[k] = (fid >> (8 * k)) & 0xFF
            hd[2 + k] = (seq >> (8 * k)) & 0xFF
            hd[4 + k] = (count >> (8 * k)) & 0xFF
        fresh = np.int64(0)
        for k in range(FRESHNESS_BYTES):
            hd[6 + k] = stream[k]
            fresh |= np.int64(stream[k]) << (8 * k)
        hmac_begin(K)
        hmac_update(K, hd, _0, _10)
        hmac_update(K, stream, P, L - P)
        hmac_final(K, R.mac, _0)
        for k in range(cfg.mac_bytes):
            if stream[FRESHNESS_BYTES + k] != R.mac[k]:
                return R_BAD_MAC
        if fresh <= pv[PV_FRESH]:
            return R_REPLAY
    n = cfg.n
    fmt = np.int64(stream[P])
    cols = np.int64(stream[P + 1])
    rows = get16(stream, P + 2)
    base = get16(stream, P + 4)
    ne = get16(stream, P + 6)
    crc = get32(stream, P + 8)
    if rows != cfg.rows or cols != cfg.cols:
        return R_SHAPE
    bm = (n + 7) // 8
    if fmt == FMT_FLOAT32:
        blen = 4 * n
    elif fmt == FMT_FLOAT16:
        blen = 2 * n
    elif fmt == FMT_PAIRS:
        blen = 4 * ne
    elif fmt == FMT_BITMAP:
        blen = bm + 2 * ne
    else:
        return R_MALFORMED
    if (P + _DESC + blen + per - 1) // per != count:
        return R_MALFORMED
    for j in range(P + _DESC + blen, L):
        if stream[j] != 0:
            return R_MALFORMED
    o = P + _DESC
    cand = R.cand
    if fmt == FMT_FLOAT32:
        for i in range(n):
            cand[i] = np.float64(f32_from_bits(np.int32(np.uint32(get32(stream, o + 4 * i)))))
    elif fmt == FMT_FLOAT16:
        for i in range(n):
            cand[i] = f16_bits_to_f64(get16(stream, o + 2 * i))
    else:
        if pv[PV_MIRROR_SEQ] < 0 or pv[PV_MIRROR_SEQ] != base:
            return R_NO_BASE
        mirror = R.mirror[p]
        if fmt == FMT_PAIRS:
            if ne > 0:
                if get16(stream, o + 2 * (ne - 1)) >= n:
                    return R_MALFORMED
                for k in range(1, ne):
                    if get16(stream, o + 2 * k) <= get16(stream, o + 2 * (k - 1)):
                        return R_MALFORMED
            for i in range(n):
                cand[i] = mirror[i]
            vo = o + 2 * ne
            for k in range(ne):
                i = get16(stream, o + 2 * k)
                cand[i] += f16_bits_to_f64(get16(stream, vo + 2 * k))
        else:
            ones = 0
            for j in range(bm):
                b = np.int64(stream[o + j])
                for t in range(8):
                    if (b >> t) & 1:
                        if 8 * j + t >= n:
                            return R_MALFORMED
                        ones += 1
            if ones != ne:
                return R_MALFORMED
            for i in range(n):
                cand[i] = mirror[i]
            vo = o + bm
            k = 0
            for i in range(n):
                if (stream[o + (i >> 3)] >> (i & 7)) & 1:
                    cand[i] += f16_bits_to_f64(get16(stream, vo + 2 * k))
                    k += 1
    if not all_finite(cand, n):
        return R_NONFINITE
    if crc32_array(cfg.crc_fn, crc32_update(_0, stream, P, _8), cand) != crc:
        return R_CHECKSUM
    return 0


@njit(cache=True, nogil=True, _nrt=False)
def receiver_feed(R, cfg, p, data, dlen, O, K):
    """One WSEG frame (data[:dlen]) of peer slot p (-1: not a configured sender); module docstring."""
    if p < 0 or p >= cfg.n_peers:
        R.rejects[R_UNEXPECTED_SENDER - 1] += 1
        return -R_UNEXPECTED_SENDER
    if dlen != cfg.length:
        R.rejects[R_WRONG_LENGTH - 1] += 1
        return -R_WRONG_LENGTH
    hb = cfg.header_bytes
    h = np.int64(0)
    for k in range(hb):
        h |= np.int64(data[k]) << (8 * k)
    seq = (h >> cfg.seq_shift) & cfg.seq_mask
    index = (h >> cfg.index_shift) & cfg.index_mask
    count = (h >> cfg.count_shift) & cfg.count_mask
    if not (1 <= count <= cfg.max_count and index < cfg.max_count) or index >= count:
        R.rejects[R_BAD_HEADER - 1] += 1
        return -R_BAD_HEADER
    R.counts[C_FRAMES_IN] += 1
    pv = R.pv[p]
    sw = cfg.stale_window
    if pv[PV_DONE_SEQ] >= 0:
        age = (pv[PV_DONE_SEQ] - seq) & 0xFFFF
        if age == 0:
            R.rejects[R_DUPLICATE - 1] += 1
            return -R_DUPLICATE
        if age <= sw:
            R.rejects[R_STALE - 1] += 1
            return -R_STALE
    if pv[PV_ASM_SEQ] != seq:
        if pv[PV_ASM_SEQ] >= 0:
            age = (pv[PV_ASM_SEQ] - seq) & 0xFFFF
            if age <= sw and cfg.prefix == 0:  # with SecOC the assembly's seq is not trusted: no lockout
                R.rejects[R_STALE - 1] += 1
                return -R_STALE
            R.rejects[R_INCOMPLETE - 1] += 1  # a newer array started before this one completed
            _outcome(O, cfg.senders[p], pv[PV_ASM_SEQ], pv[PV_ASM_COUNT], np.int64(R_INCOMPLETE))
        pv[PV_ASM_SEQ] = seq
        pv[PV_ASM_COUNT] = count
        pv[PV_HAVE] = 0
        hv = R.have[p]
        for i in range(count):
            hv[i] = 0
    elif count != pv[PV_ASM_COUNT]:
        R.rejects[R_INCONSISTENT - 1] += 1
        return -R_INCONSISTENT
    if R.have[p, index]:
        R.rejects[R_DUPLICATE - 1] += 1
        return -R_DUPLICATE
    seg = R.segs[p, index]
    for k in range(cfg.per_frame):
        seg[k] = data[hb + k]
    R.have[p, index] = 1
    pv[PV_HAVE] += 1
    if pv[PV_HAVE] < count:
        return FEED_TAKEN
    pv[PV_ASM_SEQ] = -1
    r = _complete(R, cfg, p, seq, count, K)
    if r != 0:  # the marks stay: a forged or broken array locks nothing out
        R.rejects[r - 1] += 1
        _outcome(O, cfg.senders[p], seq, count, r)
        return FEED_REFUSED
    # accepted (MAC, freshness, CRC and all): only now do the duplicate and replay marks move
    pv[PV_DONE_SEQ] = seq
    if cfg.prefix:
        fresh = np.int64(0)
        stream = R.segs[p].reshape(R.segs.shape[1] * cfg.per_frame)
        for k in range(FRESHNESS_BYTES):
            fresh |= np.int64(stream[k]) << (8 * k)
        pv[PV_FRESH] = fresh
    R.counts[C_ARRAYS_IN] += 1
    _outcome(O, cfg.senders[p], seq, count, _0)
    n = cfg.n
    for i in range(n):
        R.mirror[p, i] = R.cand[i]
        R.latest[p, i] = R.cand[i]
    pv[PV_MIRROR_SEQ] = seq
    pv[PV_LATEST_SEQ] = seq
    pv[PV_PENDING] = 1
    return FEED_ACCEPTED


@njit(cache=True, nogil=True, _nrt=False)
def receiver_feed_frames(R, cfg, F, start, stop, O, K):
    """`WeightReceiver.feed_many` over F[start:stop]: the number of frames taken (Python's True)."""
    taken = 0
    for i in range(start, stop):
        fid = F.fid[i]
        if (F.flags[i] & (FL_EXT | FL_RTR | FL_ERR)) != 0 or fid < 0 or fid >= cfg.id_slot.shape[0]:
            continue
        p = cfg.id_slot[fid]
        if p == -2:
            continue
        if receiver_feed(R, cfg, p, F.data[i], np.int64(F.dlen[i]), O, K) > 0:
            taken += 1
    return taken
