"""Erasure coding of weight exchanges as compiled code, byte for byte as `bus.fec`.

The code (systematic Cauchy Reed-Solomon over GF(2^8), parity j of n data segments =
sum_i D_i / (x_j + y_i), x_j = 255 - j, y_i = i) and the decoder's rules are those of
`bus.fec` (its module docstring); the GF tables are `bus.fec.MUL` and `bus.fec.INV`.

Sender side::

    p = parity_count(n, ratio)                       # as bus.fec.parity_count
    k = fec_parity(F, start, n, p, cfg)              # appends p parity frames for the data frames
                                                     # F[start:start + n] (one exchange); -1: no room

``cfg`` is the sender's `SenderConfig` (or a `ReceiverConfig`: the WSEG layout numbers).
Parity frames copy the first data frame's ID, BRS flag (FD always), origin, wire and time,
as `parity_frames` copies its ID, bit-rate switch and timestamp.

Receiving side: one `FecState` in front of one compiled receiver (`bus.compiled.weights`),
with the receiver's peer slots (-1: a WSEG frame of a robot that is not a sender). The
decoder does not call the receiver itself; the caller forwards, in this order, which is
the order in which `ErasureDecoder` calls ``forward``::

    D = make_fec(rcfg)
    kind = fec_take(D, rcfg, p, data, dlen)       # FT_FORWARD / FT_DATA / FT_PARITY
    if kind != FT_PARITY:                         # the frame itself goes on (at once)
        receiver_feed(R, rcfg, p, data, dlen, O, K)
    for i in range(D.nout[0]):                    # segments rebuilt by this frame, index order
        receiver_feed(R, rcfg, p, D.out[i], rcfg.length, O, K)

``kind`` FT_FORWARD is ErasureDecoder.feed's False (not a WSEG frame of a sender, a wrong
length, an out-of-range header: forwarded for the receiver to count), FT_DATA and FT_PARITY
its True. Rebuilt frames are complete 64-byte WSEG data (header + payload) in ``D.out``.
``D.counts`` = (parity_in, rebuilt_frames, rebuilt_arrays, unused_parity); per peer
``D.gv[p]`` = (seq (-1 none), count, done, data segments held, parity segments held),
``D.dmask`` / ``D.pmask`` which data / parity segments are held, ``D.dpay`` / ``D.ppay``
their payloads (data payloads only for index < 255: no larger exchange can have parity).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ..fec import INV, MAX_SEGMENTS, MUL
from .frames import FL_BRS, FL_FD

__all__ = ["FecState", "make_fec", "fec_take", "fec_parity", "parity_count", "FT_FORWARD", "FT_DATA", "FT_PARITY",
           "G_SEQ", "G_COUNT", "G_DONE", "G_NDATA", "G_NPARITY", "F_PARITY_IN", "F_REBUILT_FRAMES", "F_REBUILT_ARRAYS",
           "F_UNUSED_PARITY"]

FT_FORWARD, FT_DATA, FT_PARITY = 0, 1, 2
G_SEQ, G_COUNT, G_DONE, G_NDATA, G_NPARITY = range(5)
F_PARITY_IN, F_REBUILT_FRAMES, F_REBUILT_ARRAYS, F_UNUSED_PARITY = range(4)
_M = MAX_SEGMENTS  # 256


class FecState(NamedTuple):
    gv: np.ndarray  # int64[P, 5]: G_* above
    dmask: np.ndarray  # uint8[P, max_count]: data segments held
    dpay: np.ndarray  # uint8[P, 255, per]: their payloads (index < 255)
    pmask: np.ndarray  # uint8[P, 256]: parity segments held (j = index - count)
    ppay: np.ndarray  # uint8[P, 256, per]
    counts: np.ndarray  # int64[4]: F_* above
    A: np.ndarray  # uint8[256, 256] scratch: the system of a rebuild
    B: np.ndarray  # uint8[256, per] scratch: its right-hand sides, then the rebuilt payloads
    missing: np.ndarray  # int64[256] scratch
    prow: np.ndarray  # int64[256] scratch: the parity rows used
    out: np.ndarray  # uint8[255, 64]: the frames rebuilt by the last fec_take
    nout: np.ndarray  # int64[1]: how many


def make_fec(rcfg) -> FecState:
    """The erasure decoder for the receiver configured by `rcfg` (its peer slots)."""
    P, per = rcfg.n_peers, rcfg.per_frame
    gv = np.zeros((P, 5), np.int64)
    gv[:, G_SEQ] = -1
    return FecState(gv, np.zeros((P, rcfg.max_count), np.uint8), np.zeros((P, _M - 1, per), np.uint8),
                    np.zeros((P, _M), np.uint8), np.zeros((P, _M, per), np.uint8), np.zeros(4, np.int64),
                    np.zeros((_M, _M), np.uint8), np.zeros((_M, per), np.uint8),
                    np.zeros(_M, np.int64), np.zeros(_M, np.int64), np.zeros((_M - 1, rcfg.length), np.uint8),
                    np.zeros(1, np.int64))


@njit(cache=True, nogil=True, _nrt=False)
def parity_count(n_data, ratio):
    """bus.fec.parity_count (a NaN ratio, which Python refuses with ValueError, gives 0)."""
    if not ratio > 0 or n_data < 1:
        return 0
    f = ratio * n_data - 1e-9
    c = _M if f > _M else np.int64(math.ceil(f))  # (no integer overflow for huge ratios)
    return max(0, min(_M - n_data, c))


@njit(cache=True, nogil=True, _nrt=False)
def fec_parity(F, start, n, p, cfg):
    """Append the p parity frames of the n data frames F[start:start + n]; p, or -1 if F is full.
    (p is cut to 256 - n, the most the code has.)"""
    p = min(p, _M - n)
    if p <= 0 or n < 1:
        return 0
    j0 = F.n[0]
    if j0 + p > F.fid.shape[0]:
        return -1
    hb, per = cfg.header_bytes, cfg.per_frame
    h0 = np.int64(0)
    for k in range(hb):
        h0 |= np.int64(F.data[start, k]) << (8 * k)
    seq = (h0 >> cfg.seq_shift) & cfg.seq_mask
    for j in range(p):
        q = j0 + j
        row = F.data[q]
        for k in range(row.shape[0]):
            row[k] = 0
        x = 255 - j
        for i in range(n):
            mrow = MUL[INV[x ^ i]]
            src = F.data[start + i]
            for k in range(per):
                row[hb + k] ^= mrow[src[hb + k]]
        h = (seq << cfg.seq_shift) | (np.int64(n + j) << cfg.index_shift) | (np.int64(n) << cfg.count_shift)
        for k in range(hb):
            row[k] = (h >> (8 * k)) & 0xFF
        F.fid[q] = F.fid[start]
        F.flags[q] = FL_FD | (F.flags[start] & FL_BRS)
        F.dlen[q] = hb + per
        F.origin[q] = F.origin[start]
        F.wire[q] = F.wire[start]
        F.t[q] = F.t[start]
        F.t2[q] = 0
    F.n[0] = j0 + p
    return p


@njit(cache=True, nogil=True, _nrt=False, inline="always")  # one call site: no library of its own
def _solve(D, m, per):
    """D.A[:m, :m] X = D.B[:m] over GF(2^8), Gauss-Jordan; X in D.B. False if singular (never for Cauchy)."""
    A, B = D.A, D.B
    for c in range(m):
        piv = c
        while piv < m and A[piv, c] == 0:
            piv += 1
        if piv == m:
            return False
        if piv != c:
            for k in range(m):
                t = A[c, k]
                A[c, k] = A[piv, k]
                A[piv, k] = t
            for k in range(per):
                t = B[c, k]
                B[c, k] = B[piv, k]
                B[piv, k] = t
        mi = MUL[INV[A[c, c]]]
        for k in range(m):
            A[c, k] = mi[A[c, k]]
        for k in range(per):
            B[c, k] = mi[B[c, k]]
        for r in range(m):
            f = A[r, c]
            if r == c or f == 0:
                continue
            mf = MUL[f]
            for k in range(m):
                A[r, k] ^= mf[A[c, k]]
            for k in range(per):
                B[r, k] ^= mf[B[c, k]]
    return True


@njit(cache=True, nogil=True, _nrt=False)
def _rebuild(D, cfg, p):
    """ErasureDecoder._rebuild: solve for the missing data segments, into D.out."""
    g = D.gv[p]
    g[G_DONE] = 1
    n = g[G_COUNT]
    seq = g[G_SEQ]
    per, hb = cfg.per_frame, cfg.header_bytes
    m = 0
    for i in range(n):
        if D.dmask[p, i] == 0:
            D.missing[m] = i
            m += 1
    r = 0
    for j in range(_M):
        if r == m:
            break
        if D.pmask[p, j]:
            D.prow[r] = j
            r += 1
    for a in range(m):
        x = 255 - D.prow[a]
        for k in range(per):
            D.B[a, k] = D.ppay[p, D.prow[a], k]
        for i in range(n):  # subtract (XOR) the known data segments
            if D.dmask[p, i]:
                mrow = MUL[INV[x ^ i]]
                src = D.dpay[p, i]
                for k in range(per):
                    D.B[a, k] ^= mrow[src[k]]
        for c in range(m):
            D.A[a, c] = INV[x ^ D.missing[c]]
    if not _solve(D, m, per):
        return
    D.counts[F_REBUILT_ARRAYS] += 1
    D.counts[F_REBUILT_FRAMES] += m
    for c in range(m):
        i = D.missing[c]
        D.dmask[p, i] = 1
        g[G_NDATA] += 1
        fr = D.out[c]
        for k in range(per):
            D.dpay[p, i, k] = D.B[c, k]
            fr[hb + k] = D.B[c, k]
        h = (seq << cfg.seq_shift) | (np.int64(i) << cfg.index_shift) | (np.int64(n) << cfg.count_shift)
        for k in range(hb):
            fr[k] = (h >> (8 * k)) & 0xFF
    D.nout[0] = m


@njit(cache=True, nogil=True, _nrt=False)
def fec_take(D, cfg, p, data, dlen):
    """ErasureDecoder.feed for peer slot p (-1: not a configured sender), without the forwarding:
    FT_FORWARD, FT_DATA or FT_PARITY, and the rebuilt frames in D.out[:D.nout[0]] (module docstring)."""
    D.nout[0] = 0
    if p < 0 or p >= cfg.n_peers or dlen != cfg.length:
        return FT_FORWARD
    hb = cfg.header_bytes
    h = np.int64(0)
    for k in range(hb):
        h |= np.int64(data[k]) << (8 * k)
    seq = (h >> cfg.seq_shift) & cfg.seq_mask
    index = (h >> cfg.index_shift) & cfg.index_mask
    count = (h >> cfg.count_shift) & cfg.count_mask
    if not (1 <= count <= cfg.max_count and index < cfg.max_count):
        return FT_FORWARD
    g = D.gv[p]
    if g[G_SEQ] != seq or g[G_COUNT] != count:
        g[G_SEQ] = seq
        g[G_COUNT] = count
        g[G_DONE] = 0
        g[G_NDATA] = 0
        g[G_NPARITY] = 0
        for i in range(count):
            D.dmask[p, i] = 0
        for j in range(_M):
            D.pmask[p, j] = 0
    per = cfg.per_frame
    if index < count:
        if D.dmask[p, index] == 0:
            D.dmask[p, index] = 1
            g[G_NDATA] += 1
            if index < _M - 1:
                for k in range(per):
                    D.dpay[p, index, k] = data[hb + k]
        if g[G_NPARITY] > 0 and g[G_DONE] == 0 and g[G_NDATA] < count <= g[G_NDATA] + g[G_NPARITY]:
            _rebuild(D, cfg, p)  # parity came first (reordered frames): after this frame
        return FT_DATA
    D.counts[F_PARITY_IN] += 1
    j = index - count
    if count + j >= _M:
        return FT_PARITY  # not a parity index this code produces
    if g[G_DONE] != 0 or g[G_NDATA] >= count:
        D.counts[F_UNUSED_PARITY] += 1
        return FT_PARITY
    if D.pmask[p, j] == 0:
        D.pmask[p, j] = 1
        g[G_NPARITY] += 1
        for k in range(per):
            D.ppay[p, j, k] = data[hb + k]
    if g[G_NDATA] + g[G_NPARITY] >= count:
        _rebuild(D, cfg, p)
    return FT_PARITY
