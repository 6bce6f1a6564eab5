"""The compiled erasure code (`bus.compiled.fec`) against `bus.fec`, bit for bit.

Parity frames are compared byte for byte with `parity_frames`; the compiled decoder, in front
of the compiled receiver, is driven with the same frames as `ErasureDecoder` in front of
`WeightReceiver` (`weights_twins.RxTwin`), under loss, reordering, parity first, duplicates,
corrupted parity and garbage, with its counters, held segments, and the receivers' outcomes,
rejects and arrays compared after every exchange.
"""
from __future__ import annotations

import random

import numpy as np
from conftest import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from weights_twins import CAT, SHAPE, RxTwin, assert_frames_equal, frame, secoc

from wmr_cosim.bus.compiled.fec import fec_parity, make_fec, parity_count
from wmr_cosim.bus.compiled.frames import from_messages
from wmr_cosim.bus.compiled.weights import load_state, make_sender, state
from wmr_cosim.bus.fec import parity_count as py_parity_count
from oracles.fec import parity_frames
from oracles.weights import WeightSender


class ParitySender:
    """A Python WeightSender whose exchanges get parity frames from both implementations (compared).
    (The compiled sender is `test_compiled_weights.py`'s; the data frames here are Python's.)"""

    def __init__(self, robot, encoding, shape=SHAPE, *, sec=None, **kw) -> None:
        self.py = WeightSender(robot, shape, encoding, catalog=CAT, secoc=sec, **kw)
        self.cfg, _ = make_sender(robot, shape, encoding, catalog=CAT, secoc=sec, **kw)

    def encode(self, W, t: float = 0.0, parity: float = 0.0):
        msgs = self.py.encode(W, t)
        par = parity_frames(msgs, parity, CAT.weight_layout)
        n, p = len(msgs), parity_count(len(msgs), parity)
        F = from_messages(msgs, capacity=n + p, origin=self.py.robot)
        assert fec_parity(F, 0, n, p, self.cfg) == p == len(par)
        assert_frames_equal(F, msgs + par)
        return msgs + par


def test_parity_count_and_parity_bytes_match_bus_fec():
    for n in range(0, 258):
        for ratio in (0.0, -1.0, 0.01, 0.1, 0.2, 0.25, 1 / 3, 0.5, 1.0, 3.0, 1e30):
            assert parity_count(n, ratio) == py_parity_count(n, ratio), (n, ratio)
    rng = random.Random(1)
    cfg, _ = make_sender(3, SHAPE, "float16", catalog=CAT)
    for n, ratio in ((1, 1.0), (2, 0.5), (5, 3.0), (16, 0.25), (147, 0.2), (200, 0.5), (250, 1.0), (255, 0.1)):
        seq = rng.randrange(65536)
        msgs = [CAT.encode_segment(3, seq, i, n, rng.randbytes(59), timestamp=0.25) for i in range(n)]
        expect = parity_frames(msgs, ratio, CAT.weight_layout)
        p = parity_count(n, ratio)
        assert p == len(expect) > 0
        F = from_messages(msgs, capacity=n + p, origin=3)
        assert fec_parity(F, 0, n, p, cfg) == p and F.n[0] == n + p
        for j, m in enumerate(expect):
            q = n + j
            assert F.data[q].tobytes() == bytes(m.data) and F.fid[q] == m.arbitration_id and F.dlen[q] == 64
            assert F.flags[q] == F.flags[0] and F.t[q] == F.t[0] and F.origin[q] == 3
        small = from_messages(msgs, capacity=n + p - 1)
        assert fec_parity(small, 0, n, p, cfg) == -1 and small.n[0] == n  # no room: nothing appended


def _scramble(rnd, msgs, n_data, loss, mode):
    data, par = msgs[:n_data], msgs[n_data:]
    keep = [m for m in data if rnd.random() >= loss]
    kpar = [m for m in par if rnd.random() >= loss / 2]
    if mode == 0:
        out = keep + kpar
    elif mode == 1:
        out = kpar + keep  # parity first
    elif mode == 2:
        out = keep + kpar
        rnd.shuffle(out)
    else:
        out = keep[: len(keep) // 2] + kpar + keep[len(keep) // 2:] + kpar[:2]  # interleaved, parity twice
    return out


def test_decoder_under_loss_reordering_and_parity_first():
    rng = np.random.default_rng(2)
    rnd = random.Random(2)
    # (float32 arrays of 2160 x 2 are 294 frames: more than a GF(2^8) code holds, so no parity)
    for encoding, auth, ratio, shape in (("delta", False, 0.25, SHAPE), ("float16", True, 0.2, SHAPE),
                                         ("float32", False, 0.4, (1000, 2))):
        sec = secoc(auth)
        tw = ParitySender(1, encoding, shape, sec=sec, keyframe_every=4, max_frames=30)
        rx = RxTwin((1, 2), shape, sec=sec, fec=True)
        W = rng.normal(size=shape)
        old = []
        for ex in range(14 if encoding == "delta" else 6):
            W = W + rng.normal(0, 0.01, shape) * (rng.random(shape) < 0.3)
            msgs = tw.encode(W, t=0.01 * ex, parity=ratio)
            n_data = tw.py.last.frames
            out = _scramble(rnd, msgs, n_data, loss=rnd.choice([0.0, 0.05, 0.15, 0.3]), mode=ex % 4)
            if old and ex % 3 == 2:
                out += old[-1][-3:]  # late parity (and data) of the previous exchange
            if ex % 5 == 4:  # one parity frame corrupted: a rebuilt array must fail its checks
                i = n_data + rnd.randrange(len(msgs) - n_data)
                d = bytearray(msgs[i].data)
                d[30] ^= 0x10
                out = [m for m in out if m is not msgs[i]] + [frame(msgs[i].arbitration_id, bytes(d))]
            old.append(msgs)
            rx.feed_all(out)
        D = rx.D.counts
        assert D[1] > 0 and D[2] > 0 and D[3] > 0, (encoding, D)  # frames rebuilt, arrays rebuilt, unused parity
        assert rx.accepted >= (8 if encoding == "delta" else 3), (encoding, rx.accepted, rx.py.rejects.as_dict())


def test_decoder_hostile_frames():
    rng = np.random.default_rng(3)
    rnd = random.Random(3)
    tw = ParitySender(0, "float16", SHAPE)
    rx = RxTwin((0, 4), fec=True)
    for ex in range(8):
        msgs = tw.encode(rng.normal(size=SHAPE), parity=0.3)
        n = tw.py.last.frames
        out = [m for i, m in enumerate(msgs) if i % 9 != 3]
        hb = 5
        for _ in range(6):
            kind = rnd.randrange(5)
            seq = tw.py.last.seq
            if kind == 0:  # parity index beyond the code (count + j >= 256)
                h = seq | (300 << 16) | (n << 28)
            elif kind == 1:  # same seq, another count: a new group
                h = seq | (rnd.randrange(20) << 16) | ((n + 1) << 28)
            elif kind == 2:  # out-of-range header (count 0)
                h = seq | (3 << 16)
            elif kind == 3:  # another seq's parity
                h = ((seq + 5) & 0xFFFF) | ((n + 1) << 16) | (n << 28)
            else:
                h = rnd.getrandbits(40)
            d = h.to_bytes(hb, "little") + rnd.randbytes(59)
            out.insert(rnd.randrange(len(out) + 1), frame(0x400 + rnd.choice([0, 0, 4, 5]), d))
        out.append(frame(0x400, bytes(msgs[-1].data)[:40]))  # wrong length
        rx.feed_all(out)
    assert rx.D.counts[0] > 0 and rx.py.rejects["unexpected_sender"] > 0 and rx.py.rejects["wrong_length"] > 0


def test_decoder_state_round_trip_mid_exchange():
    rng = np.random.default_rng(4)
    tw = ParitySender(1, "delta", keyframe_every=3)
    rx = RxTwin((1,), fec=True)
    W = rng.normal(size=SHAPE)
    for ex in range(3):
        W = W + 0.01 * (rng.random(SHAPE) < 0.2)
        rx.feed_all(tw.encode(W, parity=0.25)[1:])  # one data frame lost every time: rebuilt
    msgs = tw.encode(W + 0.02, parity=0.25)
    n = tw.py.last.frames
    rx.feed_all(msgs[n:] + msgs[2:5])  # parity first, then part of the data
    d_st, r_st = state(rx.D), state(rx.R)
    D2 = make_fec(rx.cfg)
    load_state(D2, d_st)
    load_state(rx.R, r_st)
    rx.D = D2
    rx.feed_all(msgs[5:n])
    assert rx.accepted == 4 and rx.D.counts[2] == 4


SMALL = (30, 2)


def _pool():
    rng = np.random.default_rng(5)
    tw = ParitySender(0, "delta", SMALL, keyframe_every=3)
    W = rng.normal(size=SMALL)
    out = []
    for _ in range(6):
        W = W + rng.normal(0, 0.01, SMALL) * (rng.random(SMALL) < 0.4)
        out.append(tw.encode(W, parity=1.0))
    return out


POOL = _pool()


@settings(max_examples=examples(50), suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(POOL) - 1), st.integers(0, 11), st.integers(0, 3),
                          st.integers(0, 511)), max_size=40))
def test_fuzzed_sequences_through_the_decoder(ops):
    rx = RxTwin((0,), SMALL, stale_window=3, fec=True)
    for ex, i, op, bit in ops:
        msgs = POOL[ex]
        m = msgs[i % len(msgs)]
        if op == 1:
            d = bytearray(m.data)
            d[bit // 8] ^= 1 << (bit % 8)
            m = frame(m.arbitration_id, bytes(d))
        elif op == 2:
            m = frame(m.arbitration_id, bytes(m.data)[: bit % 64])
        rx.feed(m)
    rx.check()
