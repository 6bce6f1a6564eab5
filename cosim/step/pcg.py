"""numpy's PCG64 bit generator in compiled code, state for state.

The fault manipulator draws from one `numpy.random.Generator(PCG64(...))`. numba can take a
Generator as an argument, but not from its on-disk cache (a new compilation every process),
so the compiled step carries the generator's state in an array and steps it itself: the
128-bit LCG of PCG64 (multiplier 0x2360ED051FC65DA44385DF649FCCF645, the stream's odd
increment) with the XSL-RR output, and numpy's buffered 32-bit half-words (`has_uint32`).
`to_numpy` / `from_numpy` move the state to and from a Generator, so Python can draw what
numba does not (the normal distribution of injected arrays) in the same stream.

Draws implemented here, each exactly numpy's: `next_uint64`, `next_uint32`, `next_double`
(``Generator.random``), `uint8_full` (``Generator.integers(0, 256, n, dtype=np.uint8)``).
State layout (uint64[6]): state high, state low, increment high, increment low,
has_uint32, uinteger.
"""
from __future__ import annotations

import numpy as np
from numba import njit, uint64

__all__ = ["make_pcg", "to_numpy", "from_numpy", "next_uint64", "next_uint32", "next_double", "uint8_full"]

_MUL_HI = np.uint64(0x2360ED051FC65DA4)
_MUL_LO = np.uint64(0x4385DF649FCCF645)
_M32 = np.uint64(0xFFFFFFFF)


def make_pcg(gen: np.random.Generator) -> np.ndarray:
    s = np.zeros(6, np.uint64)
    from_numpy(s, gen)
    return s


def from_numpy(s: np.ndarray, gen: np.random.Generator) -> None:
    st = gen.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise ValueError("only PCG64")
    state, inc = int(st["state"]["state"]), int(st["state"]["inc"])
    m = (1 << 64) - 1
    s[0], s[1], s[2], s[3] = state >> 64, state & m, inc >> 64, inc & m
    s[4], s[5] = int(st["has_uint32"]), int(st["uinteger"])


def to_numpy(s: np.ndarray, gen: np.random.Generator) -> None:
    gen.bit_generator.state = {"bit_generator": "PCG64",
                               "state": {"state": (int(s[0]) << 64) | int(s[1]), "inc": (int(s[2]) << 64) | int(s[3])},
                               "has_uint32": int(s[4]), "uinteger": int(s[5])}


@njit(cache=True, nogil=True, _nrt=False)
def _mul64(a, b):
    """(high, low) 64-bit halves of the 128-bit product of two uint64."""
    a_lo = a & _M32
    a_hi = a >> uint64(32)
    b_lo = b & _M32
    b_hi = b >> uint64(32)
    p0 = a_lo * b_lo
    p1 = a_lo * b_hi
    p2 = a_hi * b_lo
    p3 = a_hi * b_hi
    mid = (p0 >> uint64(32)) + (p1 & _M32) + (p2 & _M32)
    lo = (p0 & _M32) | (mid << uint64(32))
    hi = p3 + (p1 >> uint64(32)) + (p2 >> uint64(32)) + (mid >> uint64(32))
    return hi, lo


@njit(cache=True, nogil=True, _nrt=False)
def next_uint64(s):
    """Advance the LCG and return the XSL-RR output of the new state (numpy's pcg64_next64)."""
    hi, lo = s[0], s[1]
    # state = state * MUL + inc (mod 2^128)
    ph, pl = _mul64(lo, _MUL_LO)
    ph = ph + lo * _MUL_HI + hi * _MUL_LO
    nl = pl + s[3]
    carry = uint64(1) if nl < pl else uint64(0)
    nh = ph + s[2] + carry
    s[0] = nh
    s[1] = nl
    x = nh ^ nl
    rot = nh >> uint64(58)
    return (x >> rot) | (x << ((uint64(64) - rot) & uint64(63)))


@njit(cache=True, nogil=True, _nrt=False)
def next_uint32(s):
    if s[4] != 0:
        s[4] = uint64(0)
        return s[5] & _M32
    v = next_uint64(s)
    s[4] = uint64(1)
    s[5] = v >> uint64(32)
    return v & _M32


@njit(cache=True, nogil=True, _nrt=False)
def next_double(s):
    return np.float64(next_uint64(s) >> uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True, _nrt=False)
def uint8_full(s, out, n):
    """out[:n] = Generator.integers(0, 256, n, dtype=np.uint8): 32-bit draws used a byte at a time."""
    buf = uint64(0)
    cnt = 0
    for i in range(n):
        if cnt == 0:
            buf = next_uint32(s)
            cnt = 3
        else:
            buf = buf >> uint64(8)
            cnt -= 1
        out[i] = np.uint8(buf & uint64(0xFF))
