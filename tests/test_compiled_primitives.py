"""The compiled primitives under the weight transport: CRC-32, float16, SHA-256 / HMAC-SHA256.

Independent expectations: `zlib.crc32`, numpy's float64 <-> float16 casts (every half value,
every tie between neighbouring halves and the doubles next to it, random bit patterns),
`hashlib.sha256` and `hmac.digest`.
"""
from __future__ import annotations

import hashlib
import hmac
import zlib

import numpy as np
from conftest import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from wmr_cosim.bus.compiled.crc import crc32_f64, crc32_update
from wmr_cosim.bus.compiled.half import all_finite, f16_bits_to_f64, f64_to_f16_bits
from wmr_cosim.bus.compiled.sha256 import (
    hmac_begin, hmac_final, hmac_sha256, hmac_update, make_hmac_key, make_sha256, sha256, sha256_final,
    sha256_init, sha256_update,
)


# ----------------------------------------------------------------------------- CRC-32
@settings(max_examples=examples(200))
@given(st.binary(max_size=300), st.integers(0, 2**32 - 1), st.integers(0, 20), st.integers(0, 20))
def test_crc32_matches_zlib(data, crc0, lead, tail):
    buf = np.frombuffer(bytes(lead) + data + bytes(tail), np.uint8)
    assert crc32_update(crc0, buf, lead, len(data)) == zlib.crc32(data, crc0)


def test_crc32_in_pieces_and_of_float64_arrays():
    rng = np.random.default_rng(5)
    data = rng.integers(0, 256, 5000).astype(np.uint8)
    c = 0
    for a, b in ((0, 3), (3, 11), (11, 1000), (1000, 4997), (4997, 5000)):
        c = crc32_update(c, data, a, b - a)
    assert c == zlib.crc32(data.tobytes())
    for shape in ((4320,), (2160, 2), (7, 3), (0,)):
        a = rng.normal(size=shape) * 10.0 ** rng.integers(-300, 300, size=shape)
        assert crc32_f64(123, a) == zlib.crc32(a.astype("<f8").tobytes(), 123)


# ----------------------------------------------------------------------------- float16
@njit(cache=True)
def _to_half(x, out):
    for i in range(x.size):
        out[i] = f64_to_f16_bits(x[i])


@njit(cache=True)
def _from_half(h, out):
    for i in range(h.size):
        out[i] = f16_bits_to_f64(h[i])


def _np_half_bits(x: np.ndarray) -> np.ndarray:
    with np.errstate(all="ignore"):
        return x.astype("<f2").view(np.uint16).astype(np.int64)


def _half(x: np.ndarray) -> np.ndarray:
    out = np.empty(x.size, np.int64)
    _to_half(np.ascontiguousarray(x, np.float64), out)
    return out


def test_every_half_value_both_ways():
    h = np.arange(65536, dtype=np.int64)
    d = np.empty(65536)
    _from_half(h, d)
    ref = h.astype(np.uint16).view(np.float16).astype(np.float64)
    assert np.array_equal(d.view(np.int64), ref.view(np.int64))  # NaN payloads included
    assert np.array_equal(_half(ref), _np_half_bits(ref))
    assert np.array_equal(_half(ref), h)  # every half survives the round trip, bit for bit


def test_ties_and_their_neighbours_round_as_numpy():
    h = np.arange(0x7C00, dtype=np.int64)  # the non-negative finite halves
    v = h.astype(np.uint16).view(np.float16).astype(np.float64)
    nxt = np.append(v[1:], 65520.0)  # 65520: the tie between the largest half and the next power of two
    mid = (v + nxt) / 2  # exact in float64: the ties
    x = np.concatenate([mid, np.nextafter(mid, 0), np.nextafter(mid, np.inf), v, np.nextafter(v, np.inf),
                        np.nextafter(v, -np.inf), [2.0**-25, 2.0**-26, 3 * 2.0**-26, 65519.99, 65536.0, 1e300,
                                                   5e-324, np.inf, np.nan]])
    x = np.concatenate([x, -x])
    assert np.array_equal(_half(x), _np_half_bits(x))
    # sanity of the test itself: ties to even do occur (half of the ties round down)
    assert np.count_nonzero(_half(mid) == h) > 0.4 * h.size


@settings(max_examples=examples(300))
@given(st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True, width=64))
def test_random_doubles_round_as_numpy(x):
    a = np.array([x, x * 2.0**-20, x * 2.0**-40, x * 2.0**20])
    assert np.array_equal(_half(a), _np_half_bits(a))


def test_random_bit_patterns_round_as_numpy():
    rng = np.random.default_rng(11)
    bits = rng.integers(-(2**63), 2**63 - 1, 200_000, dtype=np.int64)
    # concentrate the exponents on the float16 range (and just outside it)
    e = rng.integers(1023 - 30, 1023 + 18, bits.size)
    bits = (bits & ~(np.int64(0x7FF) << 52)) | (e.astype(np.int64) << 52)
    x = bits.view(np.float64)
    assert np.array_equal(_half(x), _np_half_bits(x))


@njit(cache=True)
def _all_finite(x, n):
    return all_finite(x, n)


@settings(max_examples=examples(200))
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True, width=64), max_size=40),
       st.integers(0, 40))
def test_all_finite_is_numpys_over_the_prefix(values, n):
    x = np.array(values + [np.nan], dtype=np.float64)  # a NaN just past every prefix but the whole
    n = min(n, len(values))
    assert _all_finite(x, n) == bool(np.isfinite(x[:n]).all())


def test_all_finite_finds_one_bad_value_anywhere_in_a_weight_array():
    rng = np.random.default_rng(5)
    w = rng.normal(size=4320) * 10.0 ** rng.integers(-300, 300, 4320)  # every exponent but all ones
    assert _all_finite(w, w.size)
    for bad in (np.inf, -np.inf, np.nan, np.float64(np.uint64(0x7FF0000000000001).view(np.float64))):
        for i in (0, 1, 7, 8, 2159, 4319):
            x = w.copy()
            x[i] = bad
            assert not _all_finite(x, x.size)
            assert _all_finite(x, i)  # the bad value just past the prefix


# ----------------------------------------------------------------------------- SHA-256, HMAC
def test_sha256_every_length_to_300():
    rng = np.random.default_rng(1)
    C = make_sha256()
    out = np.zeros(40, np.uint8)
    for n in range(301):
        buf = rng.integers(0, 256, n + 7).astype(np.uint8)
        sha256(C, buf, 3, n, out, 5)
        assert out[5:37].tobytes() == hashlib.sha256(buf[3:3 + n].tobytes()).digest(), n


@settings(max_examples=examples(100))
@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=6))
def test_sha256_in_pieces(data, cuts):
    buf = np.frombuffer(data, np.uint8) if data else np.zeros(0, np.uint8)
    C = make_sha256()
    sha256_init(C)
    pts = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    for a, b in zip(pts, pts[1:]):
        sha256_update(C, buf, a, b - a)
    out = np.zeros(32, np.uint8)
    sha256_final(C, out, 0)
    assert out.tobytes() == hashlib.sha256(data).digest()


def test_hmac_every_key_length_to_130():
    rng = np.random.default_rng(2)
    out = np.zeros(32, np.uint8)
    for klen in range(131):
        key = rng.integers(0, 256, klen).astype(np.uint8).tobytes()
        K = make_hmac_key(key)
        for n in (0, 1, 31, 55, 56, 63, 64, 65, 119, 120, 128, 300):
            msg = rng.integers(0, 256, n).astype(np.uint8)
            hmac_sha256(K, msg, 0, n, out, 0)
            assert out.tobytes() == hmac.digest(key, msg.tobytes(), "sha256"), (klen, n)
    # the same key state serves every message (midstates are not consumed)
    key = bytes(range(40))
    K = make_hmac_key(key)
    for n in range(0, 301, 7):
        msg = rng.integers(0, 256, n).astype(np.uint8)
        hmac_begin(K)
        hmac_update(K, msg, 0, n // 3)
        hmac_update(K, msg, n // 3, n - n // 3)
        hmac_final(K, out, 0)
        assert out.tobytes() == hmac.digest(key, msg.tobytes(), "sha256"), n


# ----------------------------------------------------------------------------- the sampler's weight norms
@settings(max_examples=examples(100))
@given(st.integers(0, 41), st.integers(0, 2**32 - 1), st.floats(1e-3, 1e3))
def test_the_samplers_column_norms_are_numpys(n, seed, scale):
    """`controller.fast.column_norms` (partial sums, any row count: the tail rows too) against
    numpy's norm, to the rounding of a sum of n squares."""
    W = np.random.default_rng(seed).normal(0.0, scale, (n, 2))
    from wmr_cosim.controller.fast import column_norms

    a, b = column_norms(W)
    ref = np.linalg.norm(W, axis=0)
    assert np.allclose([a, b], ref, rtol=4 * max(n, 1) * np.finfo(float).eps, atol=0.0)
