"""SHA-256 (FIPS 180-4) and HMAC-SHA256 (RFC 2104) over uint8 arrays, for compiled code.

A `Sha256` context holds everything a hash needs (state, a 64-byte block buffer, the
message schedule, the byte counts and a digest buffer), so hashing allocates nothing:

    C = make_sha256()                                  # plain hashing
    sha256_init(C); sha256_update(C, buf, start, n); ...; sha256_final(C, out, o)   # 32 bytes at out[o:]

    K = make_hmac_key(key)                             # HMAC with a fixed key (any length)
    hmac_sha256(K, buf, start, n, out, o)              # one-shot; or, for a message in pieces:
    hmac_begin(K); hmac_update(K, buf, start, n); ...; hmac_final(K, out, o)

The key form keeps the inner and outer midstates (the compressions of key XOR ipad and
key XOR opad, computed once by `make_hmac_key`), so each MAC costs the message's blocks
plus two compressions (inner padding block, outer block). A key longer than the 64-byte
block is first hashed, as RFC 2104 says. Words are int64 holding 32-bit values.
"""
from __future__ import annotations

import hashlib
from typing import NamedTuple

import numpy as np
from numba import njit

__all__ = ["Sha256", "make_sha256", "make_hmac_key", "sha256_init", "sha256_update", "sha256_final",
           "sha256", "hmac_begin", "hmac_update", "hmac_final", "hmac_sha256"]

_K = np.array([
    0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
    0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
    0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
    0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
    0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
    0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
    0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
    0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2,
], dtype=np.int64)
_IV = np.array([0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19],
               dtype=np.int64)
_M = 0xFFFFFFFF
N_BUF, N_TOTAL = 0, 1  # indices into Sha256.n
_0 = np.int64(0)  # (calls with literal ints would compile one specialisation per literal)


class Sha256(NamedTuple):
    h: np.ndarray  # int64[8]: chaining state
    buf: np.ndarray  # uint8[64]: bytes of the block being filled
    w: np.ndarray  # int64[64]: message schedule (scratch)
    n: np.ndarray  # int64[2]: bytes in buf, bytes hashed so far (total)
    inner: np.ndarray  # int64[8]: HMAC midstate after key ^ ipad (unused for plain hashing)
    outer: np.ndarray  # int64[8]: HMAC midstate after key ^ opad
    digest: np.ndarray  # uint8[32]: scratch (the inner hash of an HMAC)


def make_sha256() -> Sha256:
    return Sha256(_IV.copy(), np.zeros(64, np.uint8), np.zeros(64, np.int64), np.zeros(2, np.int64),
                  np.zeros(8, np.int64), np.zeros(8, np.int64), np.zeros(32, np.uint8))


def make_hmac_key(key: bytes) -> Sha256:
    """An HMAC-SHA256 context for `key`: the midstates of key ^ ipad and key ^ opad, computed
    once here (a key longer than the 64-byte block is hashed first, RFC 2104)."""
    key = bytes(key)
    if len(key) > 64:
        key = hashlib.sha256(key).digest()
    k0 = np.zeros(64, np.uint8)
    k0[:len(key)] = np.frombuffer(key, np.uint8)
    C = make_sha256()
    for pad, mid in ((0x36, C.inner), (0x5C, C.outer)):
        mid[:] = _IV
        _compress(mid, C.w, k0 ^ np.uint8(pad), 0)
    return C


@njit(cache=True, nogil=True, _nrt=False)
def _compress(h, w, src, o):
    """One 64-byte block src[o:o + 64] into the state h."""
    for t in range(16):
        j = o + 4 * t
        w[t] = ((np.int64(src[j]) << 24) | (np.int64(src[j + 1]) << 16) | (np.int64(src[j + 2]) << 8)
                | np.int64(src[j + 3]))
    for t in range(16, 64):
        x = w[t - 15]
        y = w[t - 2]
        s0 = (((x >> 7) | (x << 25)) ^ ((x >> 18) | (x << 14)) ^ (x >> 3)) & _M  # rotations of 32-bit words
        s1 = (((y >> 17) | (y << 15)) ^ ((y >> 19) | (y << 13)) ^ (y >> 10)) & _M
        w[t] = (w[t - 16] + s0 + w[t - 7] + s1) & _M
    a, b, c, d, e, f, g, hh = h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]
    for t in range(64):
        S1 = (((e >> 6) | (e << 26)) ^ ((e >> 11) | (e << 21)) ^ ((e >> 25) | (e << 7))) & _M
        ch = (e & f) ^ ((e ^ _M) & g)
        t1 = hh + S1 + ch + _K[t] + w[t]
        S0 = (((a >> 2) | (a << 30)) ^ ((a >> 13) | (a << 19)) ^ ((a >> 22) | (a << 10))) & _M
        maj = (a & b) ^ (a & c) ^ (b & c)
        hh = g
        g = f
        f = e
        e = (d + t1) & _M
        d = c
        c = b
        b = a
        a = (t1 + S0 + maj) & _M
    h[0] = (h[0] + a) & _M
    h[1] = (h[1] + b) & _M
    h[2] = (h[2] + c) & _M
    h[3] = (h[3] + d) & _M
    h[4] = (h[4] + e) & _M
    h[5] = (h[5] + f) & _M
    h[6] = (h[6] + g) & _M
    h[7] = (h[7] + hh) & _M


@njit(cache=True, nogil=True, _nrt=False)
def sha256_init(C):
    for i in range(8):
        C.h[i] = _IV[i]
    C.n[N_BUF] = 0
    C.n[N_TOTAL] = 0


@njit(cache=True, nogil=True, _nrt=False)
def sha256_update(C, src, start, n):
    """Hash src[start:start + n] (uint8) into C."""
    i = np.int64(start)
    end = i + np.int64(n)
    C.n[N_TOTAL] += n
    k = C.n[N_BUF]
    if k > 0:
        while k < 64 and i < end:
            C.buf[k] = src[i]
            k += 1
            i += 1
        if k < 64:
            C.n[N_BUF] = k
            return
        _compress(C.h, C.w, C.buf, _0)
        k = 0
    while i + 64 <= end:
        _compress(C.h, C.w, src, i)
        i += 64
    while i < end:
        C.buf[k] = src[i]
        k += 1
        i += 1
    C.n[N_BUF] = k


@njit(cache=True, nogil=True, _nrt=False)
def sha256_final(C, out, o):
    """Pad, finish, and write the 32-byte digest to out[o:o + 32]."""
    bits = C.n[N_TOTAL] * 8
    k = C.n[N_BUF]
    C.buf[k] = 0x80
    k += 1
    if k > 56:
        for j in range(k, 64):
            C.buf[j] = 0
        _compress(C.h, C.w, C.buf, _0)
        k = 0
    for j in range(k, 56):
        C.buf[j] = 0
    for j in range(8):
        C.buf[56 + j] = (bits >> (56 - 8 * j)) & 0xFF
    _compress(C.h, C.w, C.buf, _0)
    for i in range(8):
        v = C.h[i]
        out[o + 4 * i] = (v >> 24) & 0xFF
        out[o + 4 * i + 1] = (v >> 16) & 0xFF
        out[o + 4 * i + 2] = (v >> 8) & 0xFF
        out[o + 4 * i + 3] = v & 0xFF
    C.n[N_BUF] = 0


@njit(cache=True, nogil=True, _nrt=False)
def sha256(C, src, start, n, out, o):
    """SHA-256 of src[start:start + n] into out[o:o + 32] (C: scratch context)."""
    sha256_init(C)
    sha256_update(C, src, start, n)
    sha256_final(C, out, o)


@njit(cache=True, nogil=True, _nrt=False)
def hmac_begin(C):
    for i in range(8):
        C.h[i] = C.inner[i]
    C.n[N_BUF] = 0
    C.n[N_TOTAL] = 64


@njit(cache=True, nogil=True, _nrt=False)
def hmac_update(C, src, start, n):
    sha256_update(C, src, start, n)


@njit(cache=True, nogil=True, _nrt=False)
def hmac_final(C, out, o):
    """Finish the MAC begun with hmac_begin: 32 bytes at out[o:o + 32]."""
    sha256_final(C, C.digest, _0)
    for i in range(8):
        C.h[i] = C.outer[i]
    C.n[N_BUF] = 0
    C.n[N_TOTAL] = 64
    sha256_update(C, C.digest, _0, np.int64(32))
    sha256_final(C, out, o)


@njit(cache=True, nogil=True, _nrt=False)
def hmac_sha256(C, src, start, n, out, o):
    """HMAC-SHA256 of src[start:start + n] with C's key into out[o:o + 32]."""
    hmac_begin(C)
    sha256_update(C, src, start, n)
    hmac_final(C, out, o)
