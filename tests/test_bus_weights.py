"""NN-weight transport: round trips, fault injection (loss, duplication, reordering, bit
flips), sender/staleness checks, delta coding with key-frames, caps and base checks."""
from __future__ import annotations

import math
import random
import struct
import zlib

import can
import cantools
import numpy as np
import pytest

from wmr_cosim.bus.catalog import DBC_PATH, Catalog
from wmr_cosim.bus.weights import DESCRIPTOR_BYTES, ENCODINGS, WEIGHT_REJECT_REASONS, delta_frames, full_frames, worst_case_frames
from oracles.weights import WeightReceiver, WeightSender

SHAPE = (2160, 2)
CAT = Catalog()


def smooth(rng: np.random.Generator, shape=SHAPE, scale=3.0) -> np.ndarray:
    """A smooth random array like learned RBF weights (low-frequency in the neuron index)."""
    t = np.linspace(0.0, 1.0, shape[0])
    W = np.zeros(shape)
    for c in range(shape[1]):
        for k in range(1, 8):
            W[:, c] += rng.normal() / k * np.sin(2 * np.pi * k * t + rng.uniform(0, 6))
    return scale * W


def pair(encoding="float16", robot=1, receivers=(1,), **kw):
    s = WeightSender(robot, SHAPE, encoding, catalog=CAT, **kw)
    r = WeightReceiver(receivers, SHAPE, catalog=CAT)
    return s, r


@pytest.mark.parametrize("encoding, rel", [("float32", 2.0**-24), ("float16", 2.0**-11), ("delta", 2.0**-11)])
def test_round_trip_every_encoding(encoding, rel):
    rng = np.random.default_rng(0)
    s, r = pair(encoding)
    W = smooth(rng)
    msgs = s.encode(W)
    assert r.feed_many(msgs) == len(msgs)
    (d,) = r.poll()
    assert (d.sender, d.seq) == (1, 0)
    assert d.array.dtype == np.float64 and d.array.shape == SHAPE
    assert np.array_equal(d.array, s.mirror)  # bit-identical to what the sender says receivers hold
    assert np.all(np.abs(d.array - W) <= rel * np.abs(W) + 1e-300)
    assert r.rejects.total == 0 and r.poll() == []
    expect = {"float32": 294, "float16": 147, "delta": 147}[encoding]
    assert s.last.frames == len(msgs) == expect and s.last.bits == expect * 712


def test_frames_identical_to_cantools_encoding():
    s, _ = pair("float16")
    msgs = s.encode(smooth(np.random.default_rng(1)))
    m = CAT.message("weight", 1)
    for i, msg in enumerate(msgs):
        assert msg.arbitration_id == 0x401 and msg.is_fd and not msg.is_extended_id and len(msg.data) == 64
        sig = m.decode(bytes(msg.data))
        assert (sig["seq"], sig["index"], sig["count"]) == (0, i, len(msgs))
        assert bytes(m.encode(sig, strict=True)) == bytes(msg.data)


def test_analytic_frame_counts_match_the_sender():
    n = SHAPE[0] * SHAPE[1]
    assert full_frames(n, "float32") == 294 and full_frames(n, "float16") == 147
    assert worst_case_frames(n, "float16") == (147.0, 147)
    assert worst_case_frames(n, "delta", keyframe_every=10, max_frames=16) == ((147 + 9 * 16) / 10, 147)
    s, _ = pair("delta", threshold=1e-3, max_frames=0)
    W = smooth(np.random.default_rng(2))
    s.encode(W)
    # independently of bus/weights.py: payload bytes per WSEG frame from the DBC (64 B minus the
    # seq/index/count header signals), a 12-byte descriptor, and the body of the shorter sparse form:
    # pairs (u16 index + f16 value per entry) or bitmap (one bit per value + f16 per entry); a full
    # float16 array (2 B per value) when that is not longer
    wseg = cantools.database.load_file(str(DBC_PATH)).get_message_by_name("WSEG_01")
    header_bits = sum(sig.length for sig in wseg.signals if sig.name in ("seq", "index", "count"))
    assert header_bits % 8 == 0
    per_frame = wseg.length - header_bits // 8
    assert per_frame == 59
    for m in (1, 10, 300, 2000, 4000, 4100):
        W2 = W.copy()
        W2.ravel()[np.random.default_rng(m).choice(n, m, replace=False)] += 0.5
        s.encode(W2)
        body = min(4 * m, math.ceil(n / 8) + 2 * m)
        fmt = "delta-pairs" if 4 * m <= math.ceil(n / 8) + 2 * m else "delta-bitmap"
        if 2 * n <= body:
            body, fmt = 2 * n, "float16"
        assert s.last.fmt == fmt, (m, s.last)
        if fmt != "float16":
            assert s.last.entries == m
        assert s.last.frames == math.ceil((12 + body) / per_frame), (m, s.last)
        W = W2
    # 10 changed entries: pairs, 12 + 40 bytes -> 1 frame; 300: bitmap 540 + 600 + 12 -> 20 frames
    assert delta_frames(n, 10) == 1 and delta_frames(n, 300) == 20


def test_loss_duplication_reordering_and_bit_flips_deliver_only_verified_arrays():
    rng = random.Random(5)
    nrng = np.random.default_rng(5)
    for encoding in ENCODINGS:
        s, r = pair(encoding, keyframe_every=4, max_frames=20)
        sent = {}
        delivered = []
        W = smooth(nrng)
        faults = {"loss": 0, "flip": 0}
        for ex in range(60):
            W = W + 0.02 * smooth(nrng, scale=1.0) * (nrng.random(SHAPE) < 0.05)
            msgs = s.encode(W)
            sent[s.last.seq] = s.mirror
            out = []
            for m in msgs:
                p = rng.random()
                if p < 0.002:
                    faults["loss"] += 1
                    continue  # lost
                if p < 0.012:
                    out.append(m)  # duplicated
                if p > 0.997:  # one bit flipped anywhere in the frame
                    data = bytearray(m.data)
                    bit = rng.randrange(len(data) * 8)
                    data[bit // 8] ^= 1 << (bit % 8)
                    m = can.Message(arbitration_id=m.arbitration_id, data=data, is_fd=True, is_extended_id=False)
                    faults["flip"] += 1
                out.append(m)
            if rng.random() < 0.5:
                rng.shuffle(out)  # reordering within the exchange
            else:  # local swaps
                for i in range(0, len(out) - 1, 7):
                    out[i], out[i + 1] = out[i + 1], out[i]
            r.feed_many(out)
            delivered += r.poll()
        assert faults["loss"] > 0 and faults["flip"] > 0
        assert delivered, encoding
        seqs = [d.seq for d in delivered]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        for d in delivered:
            assert np.array_equal(d.array, sent[d.seq]), (encoding, d.seq)
            assert np.isfinite(d.array).all()
        assert r.rejects["duplicate"] > 0
        assert set(r.rejects.as_dict()) <= set(WEIGHT_REJECT_REASONS)
        lost = len(sent) - len(delivered)
        assert lost > 0 and r.rejects["incomplete"] + r.rejects["checksum"] + r.rejects["no_base"] \
            + r.rejects["malformed"] + r.rejects["shape"] + r.rejects["inconsistent"] > 0


def test_every_single_bit_flip_in_the_payload_is_rejected():
    rng = random.Random(9)
    s, r = pair("float16")
    W = smooth(np.random.default_rng(9))
    for trial in range(120):
        msgs = s.encode(W + trial)
        i = rng.randrange(len(msgs))
        data = bytearray(msgs[i].data)
        bit = rng.randrange(5 * 8, 64 * 8)  # anywhere in the 59 stream bytes
        data[bit // 8] ^= 1 << (bit % 8)
        msgs[i] = can.Message(arbitration_id=0x401, data=data, is_fd=True, is_extended_id=False)
        r.feed_many(msgs)
        assert r.poll() == [], (trial, i, bit)
    rej = r.rejects.as_dict()
    assert sum(rej.get(k, 0) for k in ("checksum", "malformed", "shape", "nonfinite")) == 120, rej


def test_unexpected_sender_and_wrong_length_are_counted():
    s, r = pair("float16", robot=2, receivers=(1, 3))
    msgs = s.encode(smooth(np.random.default_rng(3)))
    assert r.feed_many(msgs) == 0
    assert r.poll() == [] and r.rejects["unexpected_sender"] == len(msgs)
    short = can.Message(arbitration_id=0x401, data=bytes(32), is_fd=True, is_extended_id=False)
    assert not r.feed(short) and r.rejects["wrong_length"] == 1
    # frames that are not weight frames are ignored, not counted
    assert not r.feed(CAT.encode_sync(3)) and r.rejects.total == len(msgs) + 1


def test_stale_and_replayed_arrays_are_rejected():
    s, r = pair("float16")
    rng = np.random.default_rng(4)
    old = s.encode(smooth(rng))
    new = s.encode(smooth(rng))
    r.feed_many(new)
    assert [d.seq for d in r.poll()] == [1]
    r.feed_many(old)  # older array arrives late
    assert r.poll() == [] and r.rejects["stale"] == len(old)
    r.feed_many(new)  # replay of the delivered one
    assert r.poll() == [] and r.rejects["duplicate"] == len(new)
    # an array interrupted by a newer one is abandoned and counted
    a, b = s.encode(smooth(rng)), s.encode(smooth(rng))
    r.feed_many(a[:10])
    r.feed_many(b)
    assert [d.seq for d in r.poll()] == [3]
    assert r.rejects["incomplete"] == 1
    r.feed_many(a[10:])
    assert r.poll() == [] and r.rejects["stale"] == len(old) + len(a) - 10


def test_only_newest_per_sender_is_polled_and_callback_sees_all():
    seen = []
    s1 = WeightSender(0, SHAPE, "float16", catalog=CAT)
    s2 = WeightSender(2, SHAPE, "float32", catalog=CAT)
    r = WeightReceiver((0, 2), SHAPE, catalog=CAT, on_array=lambda snd, seq, a: seen.append((snd, seq)))
    rng = np.random.default_rng(6)
    for _ in range(3):
        r.feed_many(s1.encode(smooth(rng)))
    r.feed_many(s2.encode(smooth(rng)))
    got = r.poll()
    assert [(d.sender, d.seq) for d in got] == [(0, 2), (2, 0)]
    assert seen == [(0, 0), (0, 1), (0, 2), (2, 0)]
    assert r.latest(0).seq == 2 and r.latest(1) is None


def test_delta_sends_little_for_a_small_update_and_tracks_exactly():
    rng = np.random.default_rng(7)
    s, r = pair("delta", threshold=1e-3, keyframe_every=10, max_frames=0)
    W = smooth(rng)
    r.feed_many(s.encode(W))
    assert s.last.fmt == "float16" and s.last.frames == 147
    W2 = W.copy()
    W2[1000:1030] += 0.01  # a local update: 60 entries
    r.feed_many(s.encode(W2))
    assert s.last.fmt == "delta-pairs" and s.last.entries == 60 and s.last.frames == 5  # 12 + 240 B
    (d,) = r.poll()
    assert d.seq == 1 and np.array_equal(d.array, s.mirror)
    # not sent: |error| <= threshold + float16 rounding; sent: float16 of the difference
    assert np.all(np.abs(d.array - W2) <= 1e-3 + 2.0**-11 * np.abs(W2))


def test_lost_delta_never_silently_corrupts_and_keyframe_recovers():
    rng = np.random.default_rng(8)
    s, r = pair("delta", keyframe_every=5, max_frames=0)
    W = smooth(rng)
    delivered = {}
    for ex in range(12):
        W = W + 0.01 * (rng.random(SHAPE) < 0.02)
        msgs = s.encode(W)
        mirror = s.mirror
        if ex == 2:
            msgs = msgs[1:]  # lose part of delta 2
        r.feed_many(msgs)
        for d in r.poll():
            assert np.array_equal(d.array, mirror)
            delivered[d.seq] = d
    # 0, 1 delivered; 2 lost; 3, 4 have no base; 5 is a key-frame; 6.. deltas again
    assert sorted(delivered) == [0, 1, 5, 6, 7, 8, 9, 10, 11]
    assert r.rejects["incomplete"] == 1 and r.rejects["no_base"] == 2


def test_late_joiner_waits_for_a_keyframe():
    rng = np.random.default_rng(10)
    s = WeightSender(3, SHAPE, "delta", keyframe_every=4, catalog=CAT)
    W = smooth(rng)
    for _ in range(2):
        W = W + 0.01
        s.encode(W)
    r = WeightReceiver((3,), SHAPE, catalog=CAT)
    got = []
    for _ in range(4):  # exchanges 2, 3 are deltas, 4 is a key-frame, 5 a delta
        W = W + 0.01 * (rng.random(SHAPE) < 0.1)
        r.feed_many(s.encode(W))
        got += [(d.seq, np.array_equal(d.array, s.mirror)) for d in r.poll()]
    assert got == [(4, True), (5, True)]
    assert r.rejects["no_base"] == 2


def test_delta_on_the_wrong_base_is_caught_by_the_checksum():
    """A restarted sender's delta has the expected base seq but another base array."""
    rng = np.random.default_rng(11)
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    a = WeightSender(1, SHAPE, "delta", keyframe_every=100, catalog=CAT)
    Wa = smooth(rng)
    for _ in range(6):  # seq 0..5 delivered
        Wa = Wa + 0.01
        r.feed_many(a.encode(Wa))
    assert r.poll()[-1].seq == 5
    b = WeightSender(1, SHAPE, "delta", keyframe_every=100, catalog=CAT)  # restart, other weights
    Wb = smooth(rng)
    for _ in range(6):
        Wb = Wb + 0.01
        b.encode(Wb)  # seq 0..5: never reach the receiver
    Wb[:50] += 0.1
    r.feed_many(b.encode(Wb))  # seq 6, a small delta with base_seq 5
    assert b.last.fmt.startswith("delta")
    assert r.poll() == [] and r.rejects["checksum"] == 1


def test_capped_delta_bounds_frames_and_catches_up_by_error_feedback():
    rng = np.random.default_rng(12)
    s, r = pair("delta", threshold=1e-3, keyframe_every=1000, max_frames=8)
    W = smooth(rng)
    r.feed_many(s.encode(W))
    W2 = W + 0.05 * smooth(rng, scale=1.0)  # everything changes
    errs = []
    for _ in range(80):
        r.feed_many(s.encode(W2))
        assert s.last.frames <= 8
        (d,) = r.poll()
        assert np.array_equal(d.array, s.mirror)
        errs.append(np.abs(d.array - W2).max())
    assert s.last.truncated is False
    bound = 1e-3 + 2.0**-11 * np.abs(W2)
    assert errs[0] > 1e-2 and np.all(np.abs(d.array - W2) <= bound)
    assert all(b <= a + 1e-12 for a, b in zip(errs, errs[1:]))  # largest errors go first


def test_sender_refuses_non_finite_and_float16_overflow_and_delta_clips():
    s = WeightSender(0, SHAPE, "float16", catalog=CAT)
    W = np.zeros(SHAPE)
    W[5, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        s.encode(W)
    W[5, 1] = 1e5
    with pytest.raises(ValueError, match="float16"):
        s.encode(W)
    with pytest.raises(ValueError, match="shape"):
        s.encode(np.zeros((10, 2)))
    d, r = pair("delta", robot=0, receivers=(0,), keyframe_every=100)
    W = np.full(SHAPE, -60000.0)
    r.feed_many(d.encode(W))
    W[:] = 60000.0  # difference 120000 > float16 range: sent in two steps
    r.feed_many(d.encode(W))
    r.feed_many(d.encode(W))
    got = r.poll()
    assert got[-1].seq == 2 and np.abs(got[-1].array - W).max() <= 60000 * 2.0**-10
    assert np.isfinite(got[-1].array).all()


def _stream_frames(robot, seq, stream):
    count = -(-len(stream) // 59)
    stream = stream.ljust(count * 59, b"\0")
    return [CAT.encode_segment(robot, seq, i, count, stream[i * 59:(i + 1) * 59]) for i in range(count)]


def test_crafted_arrays_non_finite_shape_and_malformed_are_rejected():
    n = SHAPE[0] * SHAPE[1]
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    nan = np.full(n, np.nan, dtype="<f2")
    crc = zlib.crc32(nan.astype("<f8").tobytes())
    r.feed_many(_stream_frames(1, 0, struct.pack("<BBHHHI", 2, 2, 2160, 0, 0, crc) + nan.tobytes()))
    assert r.rejects["nonfinite"] == 1
    good = np.ones(10, dtype="<f2")
    r.feed_many(_stream_frames(1, 1, struct.pack("<BBHHHI", 2, 2, 5, 0, 0, 0) + good.tobytes()))
    assert r.rejects["shape"] == 1
    body = np.zeros(n, dtype="<f2").tobytes()
    r.feed_many(_stream_frames(1, 2, struct.pack("<BBHHHI", 9, 2, 2160, 0, 0, 0) + body))  # unknown format
    r.feed_many(_stream_frames(1, 3, struct.pack("<BBHHHI", 2, 2, 2160, 0, 0, 0) + body[:-200]))  # too short
    assert r.rejects["malformed"] == 2
    assert r.poll() == [] and DESCRIPTOR_BYTES == 12


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from conftest import examples  # noqa: E402


@settings(max_examples=examples(300), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames=st.lists(st.tuples(st.integers(0x3F0, 0x42F), st.binary(max_size=64), st.booleans()), max_size=30))
def test_receiver_fuzz_never_raises_never_delivers_garbage(frames):
    r = WeightReceiver((0, 1, 2), SHAPE, catalog=Catalog())  # fresh counters per example (not the module's CAT)
    unexpected = wrong_length = full = 0
    for fid, data, fd in frames:
        r.feed(can.Message(arbitration_id=fid, data=data, is_fd=fd, is_extended_id=False))
        if not 0x400 <= fid <= 0x41F:
            continue  # not a weight frame: ignored
        if fid - 0x400 not in (0, 1, 2):
            unexpected += 1
        elif len(data) != 64:
            wrong_length += 1
        else:
            full += 1
    assert r.poll() == []
    assert r.rejects["unexpected_sender"] == unexpected and r.rejects["wrong_length"] == wrong_length
    assert r.rejects["bad_header"] + r.frames_in == full  # the rest: bad header or taken into an assembly
