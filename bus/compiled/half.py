"""IEEE half precision (float16) for compiled code, bit for bit as numpy.

``f64_to_f16_bits(x)`` gives the 16 bits of ``np.float64(x).astype('<f2')`` (a direct cast
from float64, not through float32, so there is no double rounding): round to nearest, ties
to even; results below half the smallest subnormal (2^-25, the tie itself included) become
a signed zero, subnormals are rounded like normals, values from 65520 up (and overflows of
the rounding) become a signed infinity, a NaN keeps its sign and the top ten bits of its
payload (a payload that would vanish becomes 1, so it stays a NaN): numpy's
``npy_doublebits_to_halfbits``.

``f16_bits_to_f64(h)`` is the exact inverse direction (every half is a double): numpy's
``npy_halfbits_to_doublebits`` (NaN payloads shifted into the top of the double's).

Bit casts between floats and integers (`f64_bits`, `f64_from_bits`, `f32_bits`,
`f32_from_bits`) are numba intrinsics (an LLVM bitcast, nothing allocated).
"""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["f64_to_f16_bits", "f16_bits_to_f64", "all_finite", "f64_bits", "f64_from_bits", "f32_bits", "f32_from_bits"]


@intrinsic
def f64_bits(typingctx, x):
    """The IEEE bits of a float64 as int64."""
    if x != types.float64:
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.int64(types.float64), codegen


@njit(cache=True, nogil=True, inline="always")
def all_finite(x, n):
    """np.isfinite(x[:n]).all(), in one pass without an early exit or a branch, so that LLVM
    vectorizes it (a loop that returns at the first non-finite value runs one scalar compare and
    branch an entry): the exponent bits of every value, all ones for inf and NaN."""
    bad = np.int64(0)
    for i in range(n):
        bad |= np.int64(((f64_bits(x[i]) >> 52) & 0x7FF) == 0x7FF)
    return bad == 0


@intrinsic
def f64_from_bits(typingctx, i):
    """The float64 whose IEEE bits are the int64 `i`."""
    if i != types.int64:
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.int64), codegen


@intrinsic
def f32_bits(typingctx, x):
    """The IEEE bits of a float32 as int32."""
    if x != types.float32:
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.int32(types.float32), codegen


@intrinsic
def f32_from_bits(typingctx, i):
    """The float32 whose IEEE bits are the int32 `i`."""
    if i != types.int32:
        return None

    def codegen(context, builder, sig, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@njit(cache=True, nogil=True)
def f64_to_f16_bits(x):
    """Bits (0..65535, int64) of the float16 nearest to the float64 `x` (numpy's rounding)."""
    d = f64_bits(x)
    sgn = (d >> 48) & 0x8000
    e = (d >> 52) & 0x7FF
    sig = d & 0x000FFFFFFFFFFFFF
    if e >= 0x40F:  # |x| >= 65536, inf, NaN
        if e == 0x7FF and sig != 0:
            ret = 0x7C00 + (sig >> 42)
            if ret == 0x7C00:
                ret += 1
            return sgn + ret
        return sgn + 0x7C00
    if e <= 0x3F0:  # half subnormals (or zero)
        if e < 0x3E6:  # below 2^-25: signed zero
            return sgn
        m = sig + 0x0010000000000000  # 53-bit significand, value m * 2^(e - 1075)
        s = 1051 - e  # half subnormal unit 2^-24: h = m >> s, s in 43..53
        q = m >> s
        r = m & ((np.int64(1) << s) - 1)
        half = np.int64(1) << (s - 1)
        if r > half or (r == half and (q & 1) == 1):
            q += 1  # a carry to 0x400 is the smallest normal: correct
        return sgn + q
    h_exp = (e - 0x3F0) << 10
    if (sig & 0x000007FFFFFFFFFF) != 0x0000020000000000:  # not a tie to an even result
        sig += 0x0000020000000000
    return sgn + ((sig >> 42) + h_exp)  # a carry rounds up the exponent (to inf at the top)


@njit(cache=True, nogil=True)
def f16_bits_to_f64(h):
    """The float64 value of the float16 with bits `h` (0..65535)."""
    h = np.int64(h) & 0xFFFF
    e = h & 0x7C00
    d_sgn = (h & 0x8000) << 48
    if e == 0:
        s = h & 0x03FF
        if s == 0:
            return f64_from_bits(d_sgn)
        s <<= 1
        k = 0
        while (s & 0x0400) == 0:
            s <<= 1
            k += 1
        return f64_from_bits(d_sgn + ((1023 - 15 - k) << 52) + ((s & 0x03FF) << 42))
    if e == 0x7C00:
        return f64_from_bits(d_sgn + 0x7FF0000000000000 + ((h & 0x03FF) << 42))
    return f64_from_bits(d_sgn + (((h & 0x7FFF) + 0xFC000) << 42))

