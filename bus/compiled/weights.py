"""NN-weight transport (WSEG frames) as compiled code, byte for byte as `bus.weights`.

The rules are those of `bus.weights` (its module docstring): descriptor + body, float32 /
float16 / delta pairs / delta bitmap, key-frames, error feedback under ``max_frames``,
zlib CRC-32 over the descriptor head and the reconstructed float64 array, zero padding,
the optional SecOC prefix (4-byte freshness + truncated HMAC-SHA256, `bus.secoc`). This
module holds the shared numbers and the sender; `bus.compiled.weights_rx` the receiver
(re-exported here).

Sender::

    cfg, S = make_sender(robot, shape, encoding, threshold=, keyframe_every=, max_frames=,
                         catalog=, secoc=)             # or sender_from_config(robot, shape, bus_cfg, ...)
    K = make_weight_mac(secoc)                          # HMAC key state (a dummy without SecOC)
    status = sender_encode(S, cfg, W, out, t_ns, K)     # W float64 C-contiguous (rows, cols) or (n,)

`sender_encode` appends the exchange's frames to the `bus.compiled.frames.Frames` buffer
``out`` (fid = WSEG ID of the robot, flags FL_FD (| FL_BRS), dlen 64, origin = robot, wire 0,
t = t_ns), exactly the frames of `WeightSender.encode`, and updates S as it does. Status
codes (`ENCODE_STATUS`): 0 ok; E_SHAPE, E_NONFINITE, E_F16_RANGE, E_F16_INF (Python's check
that nothing rounds to inf; unreachable after the range check) where Python raises ValueError: nothing sent and nothing changed, except that a key-frame that was due
stays "taken" (Python clears its force-key flag before the float16 range check raises);
E_FULL (``out`` lacks room for the exchange: nothing sent, nothing changed); E_ENTRIES (a
delta of more than 65535 entries, possible only beyond 65536 values, where Python's
``struct.pack`` raises struct.error).

Sender state ``S.v`` (int64, index constants): S_SEQ, S_EXCHANGES, S_FORCE_KEY, S_FRESH
(SecOC freshness counter), S_HAS_MIRROR, and the last exchange (`WeightSender.last`):
S_HAS_LAST, L_SEQ, L_FMT (FMT_* code), L_FRAMES, L_STREAM_BYTES, L_ENTRIES, L_BITS,
L_TRUNCATED; ``S.mirror`` float64[n] (what the receivers hold). The rest is scratch.
``last_stats(S)`` is `WeightSender.last`; ``state(X)`` / ``load_state(X, d)`` turn any of
the compiled states (sender, receiver, erasure decoder, outcomes) into a dict of arrays
(scratch left out) and back, for checkpoints.

These functions are meant to be called from compiled code (the node's step); a call from
Python pays numba's unboxing of the named tuples (about 5-10 us), more than Python's own
`WeightReceiver.feed` of one frame: from Python, feed frames in batches
(`receiver_feed_frames`).

The ``max_frames`` cap. Python takes the m_max largest |diff| with ``np.argpartition``
(introselect), whose choice among entries of equal |diff| at the boundary is an accident
of the algorithm. Here the entries are ranked by (|diff| descending, index ascending)
and the first m_max are taken: on a tie at the boundary the lower indices win. The set
is therefore the same as Python's whenever the m_max-th and (m_max+1)-th largest |diff|
differ (no tie at the boundary), and the frames are then byte-identical. The selection is
a radix select over the IEEE bits of |diff| (non-negative doubles order as their bits): one
pass of a 1024-bin histogram (64 bins a binade, the 16 binades below the largest |diff|) over
every entry, then 8-bit passes over the few entries left in the boundary bin
(`_select_largest`); O(n), no recursion, deterministic.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..catalog import Catalog
from ..timing import frame_bits
from ..weights import (
    DESCRIPTOR_BYTES, ENCODINGS, F16_MAX, F16_REL, FMT_BITMAP, FMT_FLOAT16, FMT_FLOAT32, FMT_NAMES, FMT_PAIRS,
    ExchangeStats, check_sender, full_frames,
)
from .crc import crc32_array, crc32_update, simd_crc32
from .frames import FL_BRS, FL_FD
from .half import all_finite, f16_bits_to_f64, f32_bits, f64_bits, f64_to_f16_bits
from .le import put16, put32
from .sha256 import hmac_begin, hmac_final, hmac_update, make_hmac_key, make_sha256

__all__ = [
    "SenderConfig", "SenderState", "make_sender", "sender_from_config", "make_weight_mac", "sender_encode",
    "sender_force_keyframe", "last_stats", "state", "load_state", "ENCODE_STATUS", "ENCODINGS",
    "E_OK", "E_SHAPE", "E_NONFINITE", "E_F16_RANGE", "E_F16_INF", "E_FULL", "E_ENTRIES",
    "S_SEQ", "S_EXCHANGES", "S_FORCE_KEY", "S_FRESH", "S_HAS_MIRROR", "S_HAS_LAST", "L_SEQ", "L_FMT", "L_FRAMES",
    "L_STREAM_BYTES", "L_ENTRIES", "L_BITS", "L_TRUNCATED",
]

ENC_FLOAT32, ENC_FLOAT16, ENC_DELTA = 0, 1, 2  # ENCODINGS order
ENCODE_STATUS = ("ok", "shape", "nonfinite", "f16_range", "f16_inf", "frames_full", "too_many_entries")
E_OK, E_SHAPE, E_NONFINITE, E_F16_RANGE, E_F16_INF, E_FULL, E_ENTRIES = range(7)
(S_SEQ, S_EXCHANGES, S_FORCE_KEY, S_FRESH, S_HAS_MIRROR, S_HAS_LAST, L_SEQ, L_FMT, L_FRAMES, L_STREAM_BYTES,
 L_ENTRIES, L_BITS, L_TRUNCATED) = range(13)
_S_SIZE = 13
_DESC = DESCRIPTOR_BYTES  # 12
FRESHNESS_BYTES = 4
# int64 (not literal) arguments: a compiled call with a literal int compiles a specialisation per literal
_0, _8, _10 = np.int64(0), np.int64(8), np.int64(10)


class SenderConfig(NamedTuple):
    robot: int
    fid: int  # WSEG ID of the robot
    flags: int  # frame flags: FL_FD | (FL_BRS if the catalog's brs)
    encoding: int  # ENC_FLOAT32 | ENC_FLOAT16 | ENC_DELTA
    rows: int
    cols: int
    n: int  # rows * cols
    threshold: float
    keyframe_every: int
    max_frames: int
    per_frame: int  # stream bytes per frame (59)
    header_bytes: int  # 5
    length: int  # frame data bytes (64)
    seq_shift: int
    seq_mask: int
    index_shift: int
    count_shift: int
    prefix: int  # SecOC prefix bytes (4 + mac_bytes), 0 without SecOC
    mac_bytes: int
    frame_bits: int  # worst-case bits of one 64-byte FD frame (ExchangeStats.bits)
    crc_fn: int  # address of a library CRC-32 (bus.compiled.crc.simd_crc32), 0: the table CRC


class SenderState(NamedTuple):
    v: np.ndarray  # int64[13]: S_* and L_* above
    mirror: np.ndarray  # float64[n]
    recon: np.ndarray  # float64[n] scratch: the array of this exchange
    absd: np.ndarray  # float64[n] scratch: |diff|
    idx: np.ndarray  # int64[n] scratch: entries of a delta
    hist: np.ndarray  # int64[2048] scratch: radix select
    stream: np.ndarray  # uint8[frames * per_frame] scratch: prefix + stream + padding
    head: np.ndarray  # uint8[16] scratch: the MAC's ID/seq/count/freshness head
    mac: np.ndarray  # uint8[32] scratch


# fields of each state type that are scratch (not saved by `state`)
_SCRATCH = {"SenderState": ("recon", "absd", "idx", "hist", "stream", "head", "mac"),
            "ReceiverState": ("cand", "head", "mac"),
            "FecState": ("A", "B", "missing", "prow", "out", "nout")}


def _layout_numbers(cat: Catalog) -> dict:
    wl = cat.weight_layout
    return dict(per_frame=wl.payload_bytes, header_bytes=wl.header_bytes, length=wl.length)


def make_sender(robot: int, shape: tuple[int, int] = (2160, 2), encoding: str = "float16", *,
                threshold: float = 1e-3, keyframe_every: int = 10, max_frames: int = 0,
                catalog: Catalog | None = None, secoc=None) -> tuple[SenderConfig, SenderState]:
    """Config and state of one robot's sender (ValueError for bad arguments: `bus.weights.check_sender`)."""
    cat = catalog if catalog is not None else Catalog()
    check_sender(robot, shape, encoding, threshold=threshold, keyframe_every=keyframe_every,
                 max_frames=max_frames, catalog=cat, secoc=secoc)
    wl = cat.weight_layout
    rows, cols = int(shape[0]), int(shape[1])
    n = rows * cols
    prefix = secoc.weight_prefix_bytes if secoc is not None else 0
    cfg = SenderConfig(
        robot=int(robot), fid=int(cat.frame_id("weight", robot)), flags=FL_FD | (FL_BRS if cat.brs else 0),
        encoding=ENCODINGS.index(encoding), rows=rows, cols=cols, n=n, threshold=float(threshold),
        keyframe_every=int(keyframe_every), max_frames=int(max_frames), seq_shift=int(wl.seq[0]),
        seq_mask=int(wl.seq[1]),
        index_shift=int(wl.index[0]), count_shift=int(wl.count[0]), prefix=int(prefix),
        mac_bytes=int(secoc.mac_bytes) if secoc is not None else 0, frame_bits=int(frame_bits(64)),
        crc_fn=simd_crc32(), **_layout_numbers(cat))
    frames = full_frames(n, "float32" if encoding == "float32" else "float16", wl.payload_bytes, prefix)
    S = SenderState(np.zeros(_S_SIZE, np.int64), np.zeros(n), np.zeros(n), np.zeros(n),
                    np.zeros(n, np.int64), np.zeros(2048, np.int64), np.zeros(frames * wl.payload_bytes, np.uint8),
                    np.zeros(16, np.uint8), np.zeros(32, np.uint8))
    return cfg, S


def sender_from_config(robot: int, shape: tuple[int, int], cfg, catalog: Catalog | None = None,
                       secoc=None) -> tuple[SenderConfig, SenderState]:
    """From a `bus.config.BusConfig`, as `WeightSender.from_config`."""
    return make_sender(robot, shape, cfg.weight_encoding, threshold=cfg.weight_threshold,
                       keyframe_every=cfg.weight_keyframe_every, max_frames=cfg.weight_max_frames,
                       catalog=catalog if catalog is not None else Catalog.for_bus(cfg), secoc=secoc)


def make_weight_mac(secoc=None):
    """The HMAC key state of SecOC's weight key (`bus.secoc.SecOC`), or a dummy without SecOC.
    One per thread: a MAC uses the state's scratch (the key midstates stay)."""
    if secoc is None:
        return make_sha256()
    return make_hmac_key(secoc._kw)  # noqa: SLF001 - the derived weight key K_w (bus.secoc docstring)


def last_stats(S: SenderState) -> ExchangeStats | None:
    """`WeightSender.last` of the compiled sender."""
    v = S.v
    if not v[S_HAS_LAST]:
        return None
    return ExchangeStats(int(v[L_SEQ]), FMT_NAMES[int(v[L_FMT])], int(v[L_FRAMES]), int(v[L_STREAM_BYTES]),
                         int(v[L_ENTRIES]), int(v[L_BITS]), bool(v[L_TRUNCATED]))


def state(X) -> dict:
    """The evolving arrays of a compiled state (sender, receiver, erasure decoder, outcomes), copied."""
    skip = _SCRATCH.get(type(X).__name__, ())
    return {k: np.array(getattr(X, k), copy=True) for k in X._fields if k not in skip}


def load_state(X, st: dict) -> None:
    """Copy a `state` dict back into the arrays of X (same shapes)."""
    skip = _SCRATCH.get(type(X).__name__, ())
    for k in X._fields:
        if k in skip:
            continue
        a = getattr(X, k)
        b = np.asarray(st[k])
        if b.shape != a.shape:
            raise ValueError(f"state field {k!r}: shape {b.shape}, expected {a.shape}")
        a[...] = b


# ----------------------------------------------------------------------------------- compiled helpers
@njit(cache=True, nogil=True, _nrt=False)
def sender_force_keyframe(S):
    """`WeightSender.force_keyframe`: the next delta exchange is a key-frame."""
    S.v[S_FORCE_KEY] = 1


@njit(cache=True, nogil=True, _nrt=False)
def _f16_body(w, recon, stream, o, n):
    """Float16 body of w at stream[o:]; recon = its values. `WeightSender._f16`'s checks."""
    mx = 0.0
    for i in range(n):
        a = abs(w[i])
        if a > mx:
            mx = a
    if mx > F16_MAX:
        return E_F16_RANGE
    for i in range(n):
        h = f64_to_f16_bits(w[i])
        recon[i] = f16_bits_to_f64(h)
        put16(stream, o + 2 * i, h)
    if not all_finite(recon, n):
        return E_F16_INF
    return E_OK


@njit(cache=True, nogil=True, _nrt=False, inline="always")  # one call site: no library of its own
def _select_largest(S, n, m_max, top_bits):
    """S.idx[:m_max] = the m_max largest S.absd, ties at the boundary to the lower indices, ascending;
    top_bits: the bits of the largest S.absd.

    Non-negative doubles order as their bits: a radix select over the bits. The first pass, over
    every entry, counts the top 17 bits (the exponent and 6 bits of the significand: 64 bins a
    binade) of the 16 binades below the largest |diff|, 1024 bins. A capped delta takes a few
    per cent of the entries, so its boundary lies in one of these bins, which holds a few entries
    (the candidates). Where it does not (fewer than m_max entries within 16 binades of the largest),
    the pass is done again on the 11 exponent bits of every entry (2048 bins). The passes after it
    take 8 bits at a time over the candidates only, in S.recon's scratch, and stop when one is
    left. The last pass, over every entry, lists the entries at or above the boundary; only
    where more entries equal the boundary than are to be taken does a pass over that list drop
    the ones of the higher indices. The passes over every entry are branch-free: which entries
    pass is data, and a branch on it mispredicts."""
    absd, hist, cand, idx = S.absd, S.hist, S.recon, S.idx
    k = np.int64(m_max)
    base = (top_bits >> 46) - 1023
    for d in range(1024):
        hist[d] = 0
    for i in range(n):
        hist[max((f64_bits(absd[i]) >> 46) - base, 0)] += 1
    top = 1023
    while top > 0 and k > hist[top]:
        k -= hist[top]
        top -= 1
    if top > 0:  # the boundary in a bin of 1/64 binade
        prefix = (base + top) << 46
        mask = np.int64(0x1FFFF) << 46
        hi = 46
    else:  # below the 16 binades: the exponents of every entry
        k = np.int64(m_max)
        for d in range(2048):
            hist[d] = 0
        for i in range(n):
            hist[f64_bits(absd[i]) >> 52] += 1
        top = 2047
        while top > 0 and k > hist[top]:
            k -= hist[top]
            top -= 1
        prefix = np.int64(top) << 52
        mask = np.int64(0x7FF) << 52
        hi = 52
    nc = 0
    for i in range(n):  # (a branch: a few entries are in the boundary bin, or many in the rare case above)
        if (f64_bits(absd[i]) & mask) == prefix:
            cand[nc] = i  # (float64 scratch holds the index exactly)
            nc += 1
    while hi > 0:  # the bits below hi, 8 at a time
        if nc == 1:  # one candidate left (and so k == 1): it is the boundary
            prefix = f64_bits(absd[np.int64(cand[0])])
            break
        lo = max(hi - 8, 0)
        dm = (np.int64(1) << (hi - lo)) - 1
        for d in range(dm + 1):
            hist[d] = 0
        for c in range(nc):
            hist[(f64_bits(absd[np.int64(cand[c])]) >> lo) & dm] += 1
        for d in range(dm, -1, -1):
            if k <= hist[d]:
                prefix |= np.int64(d) << lo
                break
            k -= hist[d]
        mask |= dm << lo
        w = 0
        for c in range(nc):  # (branch-free: which candidates match is data)
            i = np.int64(cand[c])
            cand[w] = i
            w += np.int64((f64_bits(absd[i]) & mask) == prefix)
        nc = w
        hi = lo
    # prefix: the bits of the m_max-th largest |diff|; k: how many entries equal to it to take
    j = 0
    for i in range(n):
        idx[j] = i  # (j <= i < n: idx has n entries)
        j += np.int64(f64_bits(absd[i]) >= prefix)
    if j > m_max:  # more entries equal the boundary than k: the first k of them stay
        w = 0
        for c in range(j):
            i = idx[c]
            b = f64_bits(absd[i])
            tie = np.int64(b == prefix) & np.int64(k > 0)
            idx[w] = i
            w += np.int64(b > prefix) | tie
            k -= tie
        j = w
    return j


@njit(cache=True, nogil=True, _nrt=False, inline="always")  # one call site: no library of its own
def _delta_body(S, cfg, w, o):
    """`WeightSender._delta`: (status, fmt, body bytes, entries, truncated)."""
    n = cfg.n
    P = cfg.prefix
    mirror, absd, idx, recon, stream = S.mirror, S.absd, S.idx, S.recon, S.stream
    thr = cfg.threshold
    m = 0
    top_bits = np.int64(0)
    for i in range(n):  # |diff|, the count and the largest only: LLVM vectorizes this (the list is a second pass)
        a = abs(w[i] - mirror[i])
        absd[i] = a
        m += np.int64(a > thr + F16_REL * abs(w[i]))
        top_bits = max(top_bits, f64_bits(a))
    bm = (n + 7) // 8
    pairs_ok = n <= 65536
    cost = bm + 2 * m
    if pairs_ok and 4 * m < cost:
        cost = 4 * m
    key_cost = 2 * n
    capped = cfg.max_frames > 0
    cap = cfg.max_frames * cfg.per_frame - _DESC - P
    if key_cost <= cost and (not capped or key_cost <= cap):
        st = _f16_body(w, recon, stream, o, n)
        return st, FMT_FLOAT16, 2 * n, n, 0
    truncated = 0
    if capped and cost > cap:
        m_max = (cap - bm) // 2
        if pairs_ok and cap // 4 > m_max:
            m_max = cap // 4
        m_max = max(0, min(m_max, m, 0xFFFF))
        m = _select_largest(S, n, m_max, top_bits) if m_max > 0 else 0
        truncated = 1
    if m > 0xFFFF:
        return E_ENTRIES, 0, 0, 0, 0
    if not truncated:
        m = 0
        for i in range(n):  # branch-free: which entries pass is data, and a branch on it mispredicts
            idx[m] = i  # (m <= i < n: idx has n entries)
            m += np.int64(absd[i] > thr + F16_REL * abs(w[i]))
    for i in range(n):
        recon[i] = mirror[i]
    pairs = pairs_ok and 4 * m <= bm + 2 * m
    if pairs:
        vo = o + 2 * m
        for k in range(m):
            put16(stream, o + 2 * k, idx[k])
    else:
        vo = o + bm
        for j in range(bm):
            stream[o + j] = 0
        for k in range(m):
            i = idx[k]
            stream[o + (i >> 3)] |= np.uint8(1 << (i & 7))
    for k in range(m):
        i = idx[k]
        v = min(max(w[i] - mirror[i], -F16_MAX), F16_MAX)  # (diff[i], as counted)
        h = f64_to_f16_bits(v)
        put16(stream, vo + 2 * k, h)
        recon[i] += f16_bits_to_f64(h)
    if pairs:
        return E_OK, FMT_PAIRS, 4 * m, m, truncated
    return E_OK, FMT_BITMAP, bm + 2 * m, m, truncated


@njit(cache=True, nogil=True, _nrt=False)
def sender_encode(S, cfg, W, out, t_ns, K):
    """One exchange of W into the frame buffer `out` (module docstring); a status code."""
    n = cfg.n
    nd = W.ndim
    if W.size != n or not (nd == 1 or (nd == 2 and W.shape[0] == cfg.rows and W.shape[nd - 1] == cfg.cols)):
        return E_SHAPE
    w = W.reshape(n)
    if not all_finite(w, n):
        return E_NONFINITE
    v = S.v
    seq = v[S_SEQ]
    P = cfg.prefix
    o = P + _DESC
    stream, recon = S.stream, S.recon
    force_was = v[S_FORCE_KEY]
    base = 0
    entries = n
    truncated = 0
    if cfg.encoding == ENC_FLOAT32:
        for i in range(n):
            f = np.float32(w[i])
            recon[i] = np.float64(f)
            put32(stream, o + 4 * i, np.int64(f32_bits(f)))
        fmt, blen = FMT_FLOAT32, 4 * n
    else:
        key = cfg.encoding == ENC_FLOAT16
        if not key:
            key = v[S_HAS_MIRROR] == 0 or v[S_FORCE_KEY] != 0 or v[S_EXCHANGES] % cfg.keyframe_every == 0
            if key:
                v[S_FORCE_KEY] = 0  # as WeightSender._key_due, before the float16 checks
        if key:
            st = _f16_body(w, recon, stream, o, n)
            fmt, blen = FMT_FLOAT16, 2 * n
        else:
            st, fmt, blen, entries, truncated = _delta_body(S, cfg, w, o)
            base = (seq - 1) & 0xFFFF
        if st != E_OK:
            return st
    stream[P] = fmt
    stream[P + 1] = cfg.cols
    put16(stream, P + 2, cfg.rows)
    put16(stream, P + 4, base)
    put16(stream, P + 6, entries if fmt >= FMT_PAIRS else 0)
    crc = crc32_array(cfg.crc_fn, crc32_update(_0, stream, P, _8), recon)
    put32(stream, P + 8, crc)
    slen = _DESC + blen
    per = cfg.per_frame
    count = (P + slen + per - 1) // per
    j0 = out.n[0]
    if j0 + count > out.fid.shape[0] or count * per > stream.shape[0]:
        v[S_FORCE_KEY] = force_was
        return E_FULL
    for j in range(P + slen, count * per):
        stream[j] = 0
    if P:
        fresh = (v[S_FRESH] + 1) & 0xFFFFFFFF
        v[S_FRESH] = fresh
        hd = S.head
        for k in range(2):
            hd[k] = (cfg.fid >> (8 * k)) & 0xFF
            hd[2 + k] = (seq >> (8 * k)) & 0xFF
            hd[4 + k] = (count >> (8 * k)) & 0xFF
        for k in range(FRESHNESS_BYTES):
            hd[6 + k] = (fresh >> (8 * k)) & 0xFF
            stream[k] = hd[6 + k]
        hmac_begin(K)
        hmac_update(K, hd, _0, _10)
        hmac_update(K, stream, P, count * per - P)
        hmac_final(K, S.mac, _0)
        for k in range(cfg.mac_bytes):
            stream[FRESHNESS_BYTES + k] = S.mac[k]
    hb = cfg.header_bytes
    for i in range(count):
        j = j0 + i
        out.fid[j] = cfg.fid
        out.flags[j] = cfg.flags
        out.dlen[j] = cfg.length
        out.origin[j] = cfg.robot
        out.wire[j] = 0
        out.t[j] = t_ns
        out.t2[j] = 0
        row = out.data[j]
        h = (seq << cfg.seq_shift) | (np.int64(i) << cfg.index_shift) | (np.int64(count) << cfg.count_shift)
        for k in range(hb):
            row[k] = (h >> (8 * k)) & 0xFF
        s0 = i * per
        for k in range(per):
            row[hb + k] = stream[s0 + k]
        for k in range(hb + per, row.shape[0]):
            row[k] = 0
    out.n[0] = j0 + count
    for i in range(n):
        S.mirror[i] = recon[i]
    v[S_HAS_MIRROR] = 1
    v[S_SEQ] = (seq + 1) & 0xFFFF
    v[S_EXCHANGES] += 1
    v[S_HAS_LAST] = 1
    v[L_SEQ] = seq
    v[L_FMT] = fmt
    v[L_FRAMES] = count
    v[L_STREAM_BYTES] = P + slen
    v[L_ENTRIES] = entries
    v[L_BITS] = count * cfg.frame_bits
    v[L_TRUNCATED] = truncated
    return E_OK


from .weights_rx import *  # noqa: E402,F401,F403 - the receiver (uses the helpers above)
from .weights_rx import __all__ as _rx_all  # noqa: E402

__all__ += _rx_all
