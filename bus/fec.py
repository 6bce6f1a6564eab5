"""Erasure coding for NN-weight exchanges: parity segments so that lost frames can be rebuilt.

One weight exchange is n WSEG frames (``bus.weights``); a receiver can use the array only
if every segment arrives: at a frame loss rate q that happens with probability (1 - q)^n,
about 6e-15 for a 147-frame float16 key-frame at q = 20 %. With ``weight_parity = f`` a
sender appends p = ceil(f n) parity frames (at most 255 - n) computed with a systematic
Cauchy Reed-Solomon code over GF(2^8), byte-wise across the 59-byte segment payloads:
any n of the n + p frames rebuild the exchange (an MDS code).

Parity frames travel on the sender's WSEG ID with the same ``seq`` and ``count = n`` and
``index = n + j`` (j = 0..p-1); a receiver without the decoder rejects them
("bad_header", index >= count), which is why only nodes that know the code should be
sent parity (a scenario's weight parity applies to every one of its nodes).

Code: data segment i has the element y_i = i, parity segment j the element x_j = 255 - j
(distinct while n + p <= 256); parity_j = sum_i D_i / (x_j + y_i) (Cauchy matrix; any
square sub-matrix is invertible). The decoder solves for the missing data segments from
as many parity segments, then the receiver checks the array's CRC as always: a corrupted
(not lost) segment or parity frame makes the rebuilt array fail its checksum, so the
code repairs erasures and never lets a wrong array through.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["parity_count", "MAX_SEGMENTS"]

MAX_SEGMENTS = 256  # data + parity segments per exchange (GF(2^8) elements)

# GF(2^8) with the primitive polynomial x^8 + x^4 + x^3 + x^2 + 1 (0x11d)
_EXP = np.zeros(512, dtype=np.int64)
_LOG = np.zeros(256, dtype=np.int64)
_x = 1
for _i in range(255):
    _EXP[_i] = _x
    _LOG[_x] = _i
    _x <<= 1
    if _x & 0x100:
        _x ^= 0x11D
_EXP[255:510] = _EXP[:255]
_a = np.arange(256)
MUL = np.where((_a[:, None] > 0) & (_a[None, :] > 0), _EXP[(_LOG[:, None] + _LOG[None, :]) % 255], 0).astype(np.uint8)
INV = np.zeros(256, dtype=np.uint8)
INV[1:] = _EXP[(255 - _LOG[1:]) % 255]
del _a, _x, _i

_CAUCHY: dict[tuple[int, int], np.ndarray] = {}


def parity_count(n_data: int, ratio: float) -> int:
    """Parity segments for an exchange of n_data segments (0 if ratio is 0 or there is no room)."""
    if ratio <= 0 or n_data < 1:
        return 0
    return max(0, min(MAX_SEGMENTS - n_data, int(math.ceil(ratio * n_data - 1e-9))))


def _header(layout, seq: int, index: int, count: int) -> bytes:
    h = (seq << layout.seq[0]) | (index << layout.index[0]) | (count << layout.count[0])
    return h.to_bytes(layout.header_bytes, "little")


