"""Little-endian integer fields in uint8 arrays, for compiled code (values in int64; inlined)."""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["put16", "put32", "get16", "get32"]


@njit(cache=True, nogil=True, _nrt=False)
def put16(buf, o, v):
    buf[o] = v & 0xFF
    buf[o + 1] = (v >> 8) & 0xFF


@njit(cache=True, nogil=True, _nrt=False)
def put32(buf, o, v):
    for k in range(4):
        buf[o + k] = (v >> (8 * k)) & 0xFF


@njit(cache=True, nogil=True, _nrt=False)
def get16(buf, o):
    return np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8)


@njit(cache=True, nogil=True, _nrt=False)
def get32(buf, o):
    return get16(buf, o) | (get16(buf, o + 2) << 16)
