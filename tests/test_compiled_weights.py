"""The compiled weight sender and receiver (`bus.compiled.weights`) against `bus.weights`, bit for bit.

The oracle is the Python implementation itself: both are driven with the same arrays and
frames (`weights_twins`), and after every call the frames, per-frame results, outcomes,
reject counters, mirrors, delivered arrays and states must be identical. The one place
where they may differ by design (ties at the boundary of a capped delta) is held to the
documented rule, computed here with numpy.
"""
from __future__ import annotations

import random
import struct
import zlib

from typing import NamedTuple

import numpy as np
import pytest
from conftest import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba import njit
from weights_twins import CAT, SHAPE, RxTwin, SenderTwin, frame, secoc

from wmr_cosim.bus.compiled.frames import make_frames, to_messages
from wmr_cosim.bus.compiled.half import f64_bits
from wmr_cosim.bus.compiled.weights import (
    E_ENTRIES, E_F16_RANGE, E_FULL, E_NONFINITE, E_OK, E_SHAPE, S_FORCE_KEY, load_state, make_receiver, make_sender,
    make_weight_mac, sender_encode, sender_force_keyframe, state,
)
from wmr_cosim.bus.compiled.weights import _select_largest  # noqa: PLC2701 - its own property test
from wmr_cosim.bus.weights import float16_stream
from oracles.weights import WeightReceiver, WeightSender


def smooth(rng: np.random.Generator, shape=SHAPE, scale=3.0) -> np.ndarray:
    t = np.linspace(0.0, 1.0, shape[0])
    W = np.zeros(shape)
    for c in range(shape[1]):
        for k in range(1, 8):
            W[:, c] += rng.normal() / k * np.sin(2 * np.pi * k * t + rng.uniform(0, 6))
    return scale * W


def drift(rng, W, ex):
    """A slowly changing W: a few local updates, sometimes broad ones, once everything."""
    W = W.copy()
    kind = ex % 7
    if kind in (1, 4):  # local: pairs
        i = rng.integers(0, W.shape[0] - 40)
        W[i:i + 30] += rng.normal(0, 0.01, (30, W.shape[1]))
    elif kind in (2, 5):  # broad, small: bitmap (or truncated)
        W += rng.normal(0, 0.004, W.shape) * (rng.random(W.shape) < 0.4)
    elif kind == 3:  # everything: the delta path chooses a key-frame (base = seq - 1)
        W += rng.normal(0, 0.05, W.shape)
    else:
        W += rng.normal(0, 1e-4, W.shape)  # below the threshold mostly
    return W


@pytest.mark.parametrize("auth", [False, True], ids=["plain", "secoc"])
@pytest.mark.parametrize("max_frames", [0, 16])
@pytest.mark.parametrize("encoding", ["float32", "float16", "delta"])
def test_every_encoding_over_many_exchanges(encoding, max_frames, auth):
    rng = np.random.default_rng(17 + 3 * ["float32", "float16", "delta"].index(encoding) + max_frames + auth)
    sec = secoc(auth, mac_bytes=6 if max_frames else 8)
    tw = SenderTwin(2, encoding, sec=sec, keyframe_every=6, max_frames=max_frames)
    rx = RxTwin((0, 2), sec=sec)
    W = smooth(rng)
    fmts = set()
    truncated = 0
    n_ex = 24 if encoding == "delta" else 6
    for ex in range(n_ex):
        if ex == 15:
            tw.py.force_keyframe()
            sender_force_keyframe(tw.S)
        W = drift(rng, W, ex)
        msgs = tw.encode(W, t=0.002 * ex)
        fmts.add(tw.py.last.fmt)
        truncated += tw.py.last.truncated
        rx.feed_all(msgs)
    assert rx.accepted == n_ex  # every array delivered, and identical (RxTwin.check)
    if encoding == "delta":  # capped at 16 frames, pairs (233 entries) always beat the 540-byte bitmap
        assert fmts == ({"float16", "delta-pairs"} if max_frames else {"float16", "delta-pairs", "delta-bitmap"})
        assert (truncated > 0) == (max_frames > 0)
    else:
        assert fmts == {encoding}


def test_key_frame_chosen_by_the_delta_path_has_the_previous_seq_as_base():
    rng = np.random.default_rng(3)
    tw = SenderTwin(1, "delta", keyframe_every=100)
    W = smooth(rng)
    tw.encode(W)
    msgs = tw.encode(W + 0.5)  # every entry changes: a float16 key-frame from the delta path
    assert tw.py.last.fmt == "float16"
    assert struct.unpack_from("<H", bytes(msgs[0].data), 5 + 4)[0] == 0  # base_seq = seq - 1 = 0


@njit(cache=True)
def _select(absd, m_max):
    S = _SelState(absd, np.zeros(2048, np.int64), np.zeros(absd.size), np.zeros(absd.size, np.int64))
    top = np.int64(0)
    for a in absd:
        top = max(top, f64_bits(a))
    j = _select_largest(S, absd.size, m_max, top)
    return S.idx[:j].copy()


class _SelState(NamedTuple):  # the fields of SenderState that the selection uses
    absd: np.ndarray
    hist: np.ndarray
    recon: np.ndarray
    idx: np.ndarray


_MAGNITUDES = {
    "one binade": lambda rng, n: rng.uniform(1.0, 2.0, n),
    "normal": lambda rng, n: np.abs(rng.normal(0, 0.01, n)),
    "a bump": lambda rng, n: 0.01 * np.exp(-((np.arange(n) - n / 3) / (n / 8)) ** 2) * rng.uniform(0.8, 1.2, n),
    "every exponent": lambda rng, n: rng.uniform(1, 2, n) * 2.0 ** rng.integers(-1074, 1023, n),
    "a few large, many tiny": lambda rng, n: np.where(rng.random(n) < 0.02, 1e3, 1e-9) * rng.uniform(1, 2, n),
    "ties": lambda rng, n: rng.choice([0.0, 2.0 ** -30, 0.25, 0.5, 1.0], n),
    "subnormals and zeros": lambda rng, n: rng.choice([0.0, 5e-324, 1e-310, 2.0 ** -1022], n),
}


@settings(max_examples=examples(300), deadline=None)
@given(st.sampled_from(sorted(_MAGNITUDES)), st.integers(1, 900), st.integers(0, 2**32 - 1), st.floats(0.0, 1.0))
def test_capped_selection_is_the_largest_then_the_lower_indices(kind, n, seed, frac):
    """The select of a capped delta (`_select_largest`) against numpy: the m_max first entries in
    the order (|diff| descending, index ascending), as a sorted list. The magnitudes reach every
    path: the boundary in a fine bin, below the 16 binades the fine bins span (every exponent;
    a few large, many tiny), one candidate or many, and ties at the boundary."""
    rng = np.random.default_rng(seed)
    absd = _MAGNITUDES[kind](rng, n).astype(np.float64)
    m_max = max(1, int(round(frac * n)))
    order = np.lexsort((np.arange(n), -absd))
    assert np.array_equal(_select(absd, m_max), np.sort(order[:m_max]))


def test_capped_delta_without_ties_is_identical_and_with_ties_takes_the_lower_indices():
    rng = np.random.default_rng(4)
    # no ties: random float differences (identical bytes, checked by SenderTwin)
    tw = SenderTwin(0, "delta", keyframe_every=1000, max_frames=5)
    W = smooth(rng)
    tw.encode(W)
    for _ in range(6):
        W = W + rng.normal(0, 0.01, SHAPE)
        tw.encode(W)
        assert tw.py.last.truncated and tw.py.last.frames == 5
    # ties: 600 entries change by exactly the same amount; 5 frames hold m_max = (5 * 59 - 12) // 4 = 70
    cfg, S = make_sender(0, SHAPE, "delta", keyframe_every=1000, max_frames=5, catalog=CAT)
    K = make_weight_mac(None)
    F = make_frames(200)
    W0 = np.zeros(SHAPE)
    assert sender_encode(S, cfg, W0, F, 0, K) == E_OK
    W1 = W0.copy()
    flat = W1.reshape(-1)
    tied = np.sort(rng.choice(flat.size, 600, replace=False))
    flat[tied] = 0.25
    flat[tied[:20]] = 0.5  # 20 larger ones go first, then 50 of the ties
    F.n[0] = 0
    assert sender_encode(S, cfg, W1, F, 0, K) == E_OK
    absd = np.abs(flat - 0.0)
    m_max = (5 * 59 - 12) // 4
    order = np.lexsort((np.arange(flat.size), -absd))  # |diff| descending, then index ascending
    expect_idx = np.sort(order[:m_max])
    expect = np.zeros(flat.size)
    expect[expect_idx] = flat[expect_idx]  # float16-exact values
    assert np.array_equal(S.mirror, expect)
    assert np.array_equal(np.flatnonzero(S.mirror), np.sort(np.r_[tied[:20], tied[20:70]]))
    # the frames are a valid exchange: Python's receiver accepts them and holds the same array
    r = WeightReceiver((0,), SHAPE, catalog=CAT)
    F0 = make_frames(200)
    S2 = make_sender(0, SHAPE, "delta", keyframe_every=1000, max_frames=5, catalog=CAT)[1]
    sender_encode(S2, cfg, W0, F0, 0, K)
    r.feed_many(to_messages(F0) + to_messages(F))
    got = r.poll()
    assert [d.seq for d in got] == [1] and np.array_equal(got[0].array.ravel(), expect)
    # Python picks the same values (its set may differ only among the tied entries)
    tw = SenderTwin(0, "delta", keyframe_every=1000, max_frames=5)
    tw.py.encode(W0)
    tw.py.encode(W1)
    assert np.array_equal(np.sort(tw.py.mirror.ravel()), np.sort(expect))


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")  # 1e39 to float32, on purpose
def test_encode_errors_send_nothing_and_change_what_python_changes():
    rng = np.random.default_rng(5)
    for encoding in ("float16", "delta", "float32"):
        tw = SenderTwin(1, encoding, keyframe_every=100)
        W = smooth(rng)
        tw.encode(W)
        bad = W.copy()
        bad[7, 1] = np.nan
        assert tw.encode(bad) == E_NONFINITE
        bad[7, 1] = -np.inf
        assert tw.encode(bad) == E_NONFINITE
        assert tw.encode(W[:100]) == E_SHAPE
        assert tw.encode(W.T.copy()) == E_SHAPE
        big = W.copy()
        big[3, 0] = 7e4
        if encoding == "float32":
            tw.encode(big)  # float32 carries it
            huge = W.copy()
            huge[0, 0] = 1e39  # rounds to inf in float32: Python sends it, receivers refuse it
            rx = RxTwin((1,))
            rx.feed_all(tw.encode(huge))
            assert rx.py.rejects["nonfinite"] == 1
            continue
        if encoding == "delta":
            tw.encode(W + 1e-3)  # exchange 1: a delta
            tw.encode(big)  # exchange 2: a delta carrying 7e4 - w clipped to 65504: Python sends it
            tw.encode(big)  # the remainder: one more delta
            tw.py.force_keyframe()
            sender_force_keyframe(tw.S)
            assert tw.encode(big) == E_F16_RANGE  # a key-frame was due: refused, force flag taken (as Python)
            assert tw.S.v[S_FORCE_KEY] == 0
        else:
            assert tw.encode(big) == E_F16_RANGE
        tw.encode(W)  # and it goes on identically
    # flat input is the same exchange as (rows, cols)
    a, b = SenderTwin(1, "delta"), SenderTwin(1, "delta")
    W = smooth(rng)
    for k in range(3):
        a.encode(W + k * 0.01)
        b.F.n[0] = 0
        assert sender_encode(b.S, b.cfg, (W + k * 0.01).reshape(-1), b.F, 0, b.K) == E_OK
        assert np.array_equal(a.F.data[:a.F.n[0]], b.F.data[:b.F.n[0]])


def test_beyond_65536_values_only_bitmaps_and_a_delta_too_big_for_its_entry_count():
    big = (40000, 2)  # 80000 values: no pairs (16-bit indices), key-frames of 2713 frames
    rng = np.random.default_rng(12)
    for max_frames in (0, 200):
        tw = SenderTwin(4, "delta", big, capacity=3000, keyframe_every=100, max_frames=max_frames)
        rx = RxTwin((4,), big)
        W = rng.normal(size=big)
        rx.feed_all(tw.encode(W))
        for k in range(3):
            W = W.copy()
            W[rng.random(big) < 0.05] += 0.01
            rx.feed_all(tw.encode(W))
            assert tw.py.last.fmt == "delta-bitmap"
        assert rx.accepted == 4 and (tw.py.last.truncated == (max_frames > 0))
    # 70000 entries change: the bitmap delta (150012 B) is shorter than a key-frame, but its entry
    # count does not fit the descriptor's 16 bits: Python's struct.pack raises, the compiled sender
    # returns E_ENTRIES and changes nothing
    tw = SenderTwin(4, "delta", big, capacity=3000, keyframe_every=100)
    W = rng.normal(size=big)
    tw.encode(W)
    W2 = W.copy()
    W2.reshape(-1)[:70000] += 0.5
    with pytest.raises(struct.error):
        tw.py.encode(W2)
    before = state(tw.S)
    tw.F.n[0] = 0
    assert sender_encode(tw.S, tw.cfg, W2, tw.F, 0, tw.K) == E_ENTRIES and tw.F.n[0] == 0
    assert all(np.array_equal(before[k], v) for k, v in state(tw.S).items())
    tw.encode(W + 1e-2)  # and both go on alike


def test_a_full_frame_buffer_sends_nothing_and_changes_nothing():
    rng = np.random.default_rng(6)
    tw = SenderTwin(1, "delta", keyframe_every=4)
    W = smooth(rng)
    tw.encode(W)
    small = make_frames(10)
    before = state(tw.S)
    sender_force_keyframe(tw.S)
    forced = state(tw.S)
    assert sender_encode(tw.S, tw.cfg, W + 0.1, small, 0, tw.K) == E_FULL and small.n[0] == 0
    after = state(tw.S)
    assert all(np.array_equal(forced[k], after[k]) for k in after) and before["v"][S_FORCE_KEY] == 0
    tw.py.force_keyframe()
    tw.encode(W + 0.1)  # with room: identical to Python


def _stream_frames(robot, seq, stream):
    count = -(-len(stream) // 59)
    stream = stream.ljust(count * 59, b"\0")
    return [CAT.encode_segment(robot, seq, i, count, stream[i * 59:(i + 1) * 59]) for i in range(count)]


def test_hostile_frames_and_crafted_arrays():
    rng = np.random.default_rng(7)
    rnd = random.Random(7)
    n = SHAPE[0] * SHAPE[1]
    rx = RxTwin((0, 1, 3), batch=True)  # and a third receiver fed through receiver_feed_frames
    s1 = SenderTwin(1, "delta", keyframe_every=5, max_frames=20)
    s3 = SenderTwin(3, "float16")
    W1, W3 = smooth(rng), smooth(rng)
    history = []
    for ex in range(26):
        W1 = drift(rng, W1, ex)
        W3 = W3 + 0.01
        m1, m3 = s1.encode(W1), s3.encode(W3)
        history.append(m1)
        out = []
        for m in m1 + m3:
            p = rnd.random()
            if p < 0.002:
                continue  # lost
            if p < 0.012:
                out.append(m)  # duplicated
            if p > 0.996:  # a bit flip anywhere in the frame
                d = bytearray(m.data)
                b = rnd.randrange(len(d) * 8)
                d[b // 8] ^= 1 << (b % 8)
                m = frame(m.arbitration_id, bytes(d))
            if 0.993 < p <= 0.996:
                m = frame(m.arbitration_id, bytes(m.data)[:rnd.choice([0, 8, 63, 48])])  # wrong length
            out.append(m)
        if ex % 4 == 1:
            rnd.shuffle(out)
        if ex % 5 == 2:
            out = out[: len(out) // 2]  # truncated arrays
        if ex % 6 == 3 and len(history) > 3:
            out += history[-3][:7]  # frames of an old seq (stale)
        if ex % 9 == 4 and len(history) > 19:
            out += history[-19]  # an old array beyond the stale window
        for _ in range(5):  # garbage on WSEG IDs, of configured senders (after their arrays) or not
            robot = rnd.choice([0, 1, 2, 3, 5])
            junk = frame(0x400 + robot, rnd.randbytes(rnd.choice([64, 64, 64, 12])))
            out.insert(len(out) if robot in (1, 3) else rnd.randrange(len(out) + 1), junk)
        rx.feed_all(out)
    # crafted arrays: non-finite, shape, unknown format, too short, bad padding, bad entries
    nan = np.full(SHAPE, np.nan)
    rx.feed_all(_stream_frames(0, 100, float16_stream(nan)))
    h = np.ones(SHAPE, "<f2")
    h[5, 0] = np.inf
    rx.feed_all(_stream_frames(0, 101, float16_stream(h)))
    rx.feed_all(_stream_frames(0, 102, struct.pack("<BBHHHI", 2, 2, 5, 0, 0, 0) + np.ones(10, "<f2").tobytes()))
    body = np.zeros(n, "<f2").tobytes()
    rx.feed_all(_stream_frames(0, 103, struct.pack("<BBHHHI", 9, 2, 2160, 0, 0, 0) + body))
    rx.feed_all(_stream_frames(0, 104, struct.pack("<BBHHHI", 2, 2, 2160, 0, 0, 0) + body[:-200]))
    good = float16_stream(np.full(SHAPE, 0.5))
    rx.feed_all(_stream_frames(0, 105, good))  # accepted: a base for the deltas below
    rx.feed_all(_stream_frames(0, 106, good + b"\1"))  # non-zero padding
    for seq, idx, ne in ((107, [3, 2], 2), (108, [5, n], 2), (109, [4, 4], 2), (110, [1, 2, 3], 3)):
        head = struct.pack("<BBHHH", 3, 2, 2160, 105 if seq != 110 else 7, ne)
        vals = np.full(ne, 0.25, "<f2")
        recon = np.full(n, 0.5)
        recon[[i for i in idx if i < n]] += 0.25
        crc = zlib.crc32(recon.tobytes(), zlib.crc32(head))
        rx.feed_all(_stream_frames(0, seq, head + struct.pack("<I", crc) + np.array(idx, "<u2").tobytes()
                                   + vals.tobytes()))  # decreasing, beyond n, repeated, no base
    bm = np.zeros((n + 7) // 8, np.uint8)
    bm[0] = 0b101
    for seq, ne in ((111, 3), (112, 2)):
        head = struct.pack("<BBHHH", 4, 2, 2160, 105, ne)
        recon = np.full(n, 0.5)
        recon[[0, 2]] += 0.25
        crc = zlib.crc32(recon.tobytes(), zlib.crc32(head))
        rx.feed_all(_stream_frames(0, seq, head + struct.pack("<I", crc) + bm.tobytes()
                                   + np.full(ne, 0.25, "<f2").tobytes()))  # wrong entry count; then accepted
    rej = rx.py.rejects.as_dict()
    for reason in ("duplicate", "stale", "incomplete", "unexpected_sender", "wrong_length", "bad_header",
                   "checksum", "nonfinite", "shape", "malformed", "no_base"):
        assert rej.get(reason, 0) > 0, (reason, rej)
    assert rx.accepted > 10  # (17 with these seeds)
    assert [o[3] for o in rx.outs[-8:]] == ["accepted", "malformed", "malformed", "malformed", "malformed",
                                            "no_base", "malformed", "accepted"]


def test_every_single_bit_flip_is_caught_as_python_catches_it():
    rng = np.random.default_rng(8)
    rnd = random.Random(8)
    for auth in (False, True):
        sec = secoc(auth)
        tw = SenderTwin(1, "delta", sec=sec, keyframe_every=3)
        rx = RxTwin((1,), sec=sec)
        W = smooth(rng)
        for trial in range(30):
            W = drift(rng, W, trial)
            msgs = tw.encode(W)
            i = rnd.randrange(len(msgs))
            d = bytearray(msgs[i].data)
            b = rnd.randrange(5 * 8, 64 * 8)
            d[b // 8] ^= 1 << (b % 8)
            msgs[i] = frame(msgs[i].arbitration_id, bytes(d))
            rx.feed_all(msgs)
        assert rx.accepted == 0
        rej = rx.py.rejects.as_dict()
        if auth:
            assert rej == {"bad_mac": 30}
        else:
            assert sum(rej.get(k, 0) for k in ("checksum", "malformed", "shape", "nonfinite", "no_base")) == 30


def test_secoc_replay_and_forgery():
    rng = np.random.default_rng(9)
    sec = secoc(True, 4)
    tw = SenderTwin(0, "float16", sec=sec)
    rx = RxTwin((0,), sec=sec)
    old = [tw.encode(smooth(rng)) for _ in range(20)]
    rx.feed_all(old[0])
    rx.feed_all(old[19])
    rx.feed_all(old[1])  # seq 1: 18 behind seq 19, beyond the stale window; authentic but not fresh
    forged = WeightSender(0, SHAPE, "float16", catalog=CAT)  # a node without the key
    for _ in range(21):
        msgs = forged.encode(smooth(rng))
    rx.feed_all(msgs)  # seq 20, no prefix
    other = SenderTwin(0, "float16", sec=type(sec)(bytes(32), 4))  # another key
    rx.feed_all(other.encode(smooth(rng)))
    assert rx.py.rejects.as_dict() == {"replay": 1, "bad_mac": 2} and rx.accepted == 2


def test_state_round_trip_mid_exchange():
    rng = np.random.default_rng(10)
    tw = SenderTwin(1, "delta", keyframe_every=4, max_frames=12)
    rx = RxTwin((1,))
    W = smooth(rng)
    for ex in range(6):
        W = drift(rng, W, ex)
        rx.feed_all(tw.encode(W))
    msgs = tw.encode(drift(rng, W, 6))
    rx.feed_all(msgs[:3])  # an array in flight
    sst, rst = state(tw.S), state(rx.R)
    cfg2, S2 = make_sender(1, SHAPE, "delta", keyframe_every=4, max_frames=12, catalog=CAT)
    rcfg2, R2 = make_receiver((1,), SHAPE, catalog=CAT)
    load_state(S2, sst)
    load_state(R2, rst)
    tw.S, rx.R = S2, R2  # the twins go on with the restored compiled states
    rx.feed_all(msgs[3:])
    for ex in range(7, 12):
        W = drift(rng, W, ex)
        rx.feed_all(tw.encode(W))
    assert rx.accepted == 12
    with pytest.raises(ValueError, match="shape"):
        load_state(S2, {**sst, "mirror": np.zeros(3)})


# ------------------------------------------------------------------------ fuzz (small arrays)
SMALL = (30, 2)  # 60 values: float16 key-frames of 3 frames, float32 of 5


def _pool():
    rng = np.random.default_rng(11)
    out = []
    for robot, enc in ((0, "delta"), (1, "float32"), (0, "delta")):
        tw = SenderTwin(robot, enc, SMALL, keyframe_every=3, max_frames=2)
        W = rng.normal(size=SMALL)
        for ex in range(8):
            W = W + rng.normal(0, 0.01, SMALL) * (rng.random(SMALL) < 0.3)
            out.append(tw.encode(W))
    return out


POOL = _pool()


@settings(max_examples=examples(60), suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(POOL) - 1), st.integers(0, 4), st.integers(0, 7),
                          st.integers(0, 64 * 8 - 1), st.binary(min_size=0, max_size=64)), max_size=40))
def test_fuzzed_frame_sequences(ops):
    rx = RxTwin((0, 1), SMALL, stale_window=4)
    for ex, i, op, bit, junk in ops:
        msgs = POOL[ex]
        m = msgs[i % len(msgs)]
        if op == 0:  # the rest of an exchange, in order
            rx.feed_all(msgs[i % len(msgs):])
            continue
        d = bytearray(m.data)
        if op == 1:
            d[bit // 8] ^= 1 << (bit % 8)
        elif op == 2:
            d = d[: bit % 64]
        elif op == 3:
            d = bytearray(junk)
        elif op == 4:  # header fields changed
            d[bit % 5] = junk[0] if junk else 0xFF
        rx.feed(frame(0x400 + (bit % 3 if op == 5 else m.arbitration_id - 0x400), bytes(d)))
    rx.check()
