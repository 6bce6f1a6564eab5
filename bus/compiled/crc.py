"""zlib's CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320) for compiled code.

``crc32_update(crc, buf, start, n)`` continues a CRC over ``buf[start:start + n]`` exactly as
``zlib.crc32(bytes(buf[start:start + n]), crc)`` does: start with ``crc = 0``, chain calls to
CRC a message in pieces. Values are unsigned 32-bit numbers held in int64.

``crc32_f64(crc, a)`` continues it over the little-endian bytes of a C-contiguous float64
array (1-D or 2-D), i.e. ``zlib.crc32(a.astype('<f8').tobytes(), crc)``, from the IEEE bits
of each value (no copy, no allocation).

Table-driven, eight bytes per step ("slicing-by-8": eight 256-entry tables, table 0 the
classic byte-wise one); the tail and short messages go byte by byte through table 0.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from .half import f64_bits

__all__ = ["crc32_update", "crc32_f64", "crc32_array", "simd_crc32", "CRC_TABLES"]


def _tables() -> np.ndarray:
    t = np.zeros((8, 256), dtype=np.int64)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        t[0, i] = c
    for k in range(1, 8):
        for i in range(256):
            p = t[k - 1, i]
            t[k, i] = (p >> 8) ^ t[0, p & 0xFF]
    return t


CRC_TABLES = _tables()


@njit(cache=True, nogil=True, _nrt=False)
def crc32_update(crc, buf, start, n):
    """zlib.crc32(buf[start:start + n], crc) for a uint8 array `buf`; int64 result in 0..2^32-1."""
    T = CRC_TABLES
    c = (np.int64(crc) ^ 0xFFFFFFFF) & 0xFFFFFFFF
    i = np.int64(start)
    end = i + np.int64(n)
    while i + 8 <= end:
        one = c ^ (np.int64(buf[i]) | (np.int64(buf[i + 1]) << 8) | (np.int64(buf[i + 2]) << 16)
                   | (np.int64(buf[i + 3]) << 24))
        c = (T[7, one & 0xFF] ^ T[6, (one >> 8) & 0xFF] ^ T[5, (one >> 16) & 0xFF] ^ T[4, (one >> 24) & 0xFF]
             ^ T[3, buf[i + 4]] ^ T[2, buf[i + 5]] ^ T[1, buf[i + 6]] ^ T[0, buf[i + 7]])
        i += 8
    while i < end:
        c = T[0, (c ^ np.int64(buf[i])) & 0xFF] ^ (c >> 8)
        i += 1
    return c ^ 0xFFFFFFFF


@njit(cache=True, nogil=True, _nrt=False)
def crc32_f64(crc, a):
    """zlib.crc32 of the little-endian float64 bytes of the C-contiguous array `a`, continuing `crc`."""
    T = CRC_TABLES
    x = a.reshape(a.size)
    c = (np.int64(crc) ^ 0xFFFFFFFF) & 0xFFFFFFFF
    for i in range(x.size):
        b = f64_bits(x[i])  # the eight bytes, little-endian: one slicing-by-8 step
        one = c ^ (b & 0xFFFFFFFF)
        two = (b >> 32) & 0xFFFFFFFF
        c = (T[7, one & 0xFF] ^ T[6, (one >> 8) & 0xFF] ^ T[5, (one >> 16) & 0xFF] ^ T[4, (one >> 24) & 0xFF]
             ^ T[3, two & 0xFF] ^ T[2, (two >> 8) & 0xFF] ^ T[1, (two >> 16) & 0xFF] ^ T[0, (two >> 24) & 0xFF])
    return c ^ 0xFFFFFFFF


# -- a SIMD CRC-32 by address (ISA-L's crc32_gzip_refl, the same polynomial and conventions) ---------
from llvmlite import ir as _ir  # noqa: E402
from numba import types as _types  # noqa: E402
from numba.extending import intrinsic as _intrinsic  # noqa: E402


@_intrinsic
def _crc_call(typingctx, fn, crc, a):
    """uint32 fn(uint32 crc, const uint8 *buf, uint64 n) over the bytes of the C-contiguous array a."""
    if not (isinstance(a, _types.Array) and a.layout == "C"):
        return None
    sig = _types.int64(_types.int64, _types.int64, a)

    def codegen(context, builder, signature, args):
        fn_, crc_, a_ = args
        i8p = _ir.IntType(8).as_pointer()
        i32, i64 = _ir.IntType(32), _ir.IntType(64)
        arr = context.make_array(signature.args[2])(context, builder, a_)
        nbytes = builder.mul(arr.nitems, arr.itemsize)
        fnty = _ir.FunctionType(i32, [i32, i8p, i64])
        f = builder.inttoptr(fn_, fnty.as_pointer())
        r = builder.call(f, [builder.trunc(crc_, i32), builder.bitcast(arr.data, i8p), nbytes])
        return builder.zext(r, i64)

    return sig, codegen


@njit(cache=True, nogil=True, _nrt=False)
def crc32_array(fn, crc, a):
    """`crc32_f64(crc, a)`, through the library CRC at address fn when fn != 0 (`simd_crc32`)."""
    if fn != 0:
        return _crc_call(fn, crc, a)
    return crc32_f64(crc, a)


def simd_crc32() -> int:
    """The address of ISA-L's crc32_gzip_refl (the `isal` package, a dependency: 5-7x faster than the
    table CRC on the weight arrays), checked against zlib; 0 where it is missing (the table CRC then)."""
    import ctypes
    import sys
    import zlib

    if sys.byteorder != "little":
        return 0
    try:
        import isal.isal_zlib as z

        lib = ctypes.CDLL(z.__file__)
        f = lib.crc32_gzip_refl
    except (ImportError, OSError, AttributeError):
        return 0
    f.restype = ctypes.c_uint32
    f.argtypes = [ctypes.c_uint32, ctypes.c_char_p, ctypes.c_uint64]
    probe = bytes(range(256)) * 3
    if f(0, probe, len(probe)) != zlib.crc32(probe) or f(zlib.crc32(b"x"), probe, 7) != zlib.crc32(probe[:7], zlib.crc32(b"x")):
        return 0
    _keep.append(lib)
    return ctypes.cast(f, ctypes.c_void_p).value or 0


_keep: list = []  # the library stays loaded while its address is in use
