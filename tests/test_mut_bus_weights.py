"""bus/weights.py: the cases mutation testing found untested (docs/mutation.md).

Expectations are computed here from the documented stream layout (12-byte descriptor,
59 stream bytes per 64-byte frame, float16 = 2 B, pairs = 4 B per entry, bitmap =
ceil(n/8) B + 2 B per entry) and from the CAN FD frame length, not from the sender.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.weights import ExchangeStats, body_bytes, worst_case_frames
from oracles.weights import WeightReceiver, WeightSender

SHAPE = (2160, 2)
N = SHAPE[0] * SHAPE[1]
CAT = Catalog()
PER = 59


def frames(stream_bytes):
    return math.ceil(stream_bytes / PER)


def _changed(W, m, seed, amount=0.5):
    W2 = W.copy()
    W2.ravel()[np.random.default_rng(seed).choice(W.size, m, replace=False)] += amount
    return W2


def test_exchange_bus_time_is_frames_times_frame_duration():
    # without a bit-rate switch every one of the 712 worst-case bits of a 64-byte FD frame
    # runs at the nominal rate (frame length: timing module docstring / facts table)
    st = ExchangeStats(0, "float16", 147, 0, N, 147 * 712, False)
    assert st.bus_time(1e6, 5e6, brs=False) == pytest.approx(147 * 712e-6, rel=1e-12)
    assert st.bus_time(1e6, 5e6) == pytest.approx(147 * 169.6e-6, rel=1e-12)
    one = ExchangeStats(0, "float16", 1, 0, N, 712, False)
    assert one.bus_time(500e3, 2e6) == pytest.approx(407e-6, rel=1e-12)


def test_sender_argument_checks():
    WeightSender(0, (1, 255), catalog=CAT)  # the descriptor's cols field is one byte
    with pytest.raises(ValueError):
        WeightSender(0, (1, 256), catalog=CAT)
    with pytest.raises(ValueError):
        WeightSender(0, (0, 2), catalog=CAT)
    with pytest.raises(ValueError):
        WeightSender(0, (5, 0), catalog=CAT)
    for bad in (math.inf, math.nan, -1e-9):
        with pytest.raises(ValueError):
            WeightSender(0, SHAPE, "delta", threshold=bad, catalog=CAT)
    with pytest.raises(ValueError):
        WeightSender(0, SHAPE, "delta", keyframe_every=0, catalog=CAT)
    with pytest.raises(ValueError):
        WeightSender(0, SHAPE, "delta", max_frames=-1, catalog=CAT)
    with pytest.raises(ValueError):
        WeightSender(0, SHAPE, "float64", catalog=CAT)
    s = WeightSender(0, SHAPE, "delta", keyframe_every=1, max_frames=0, threshold=0.0, catalog=CAT)
    assert s.keyframe_every == 1


def test_sender_uses_the_given_catalog():
    """A catalog without bit-rate switch gives frames without BRS (not the default catalog's)."""
    s = WeightSender(2, SHAPE, "float16", catalog=Catalog(brs=False))
    msgs = s.encode(np.zeros(SHAPE))
    assert msgs and not any(m.bitrate_switch for m in msgs)
    assert all(m.bitrate_switch for m in WeightSender(2, SHAPE, "float16", catalog=CAT).encode(np.zeros(SHAPE)))


def test_force_keyframe_makes_exactly_the_next_exchange_a_keyframe():
    s = WeightSender(1, SHAPE, "delta", keyframe_every=100, catalog=CAT)
    W = np.zeros(SHAPE)
    fmts = []
    for k in range(6):
        if k == 3:
            s.force_keyframe()
        W = _changed(W, 5, k)
        s.encode(W)
        fmts.append(s.last.fmt)
    assert fmts == ["float16", "delta-pairs", "delta-pairs", "float16", "delta-pairs", "delta-pairs"]


def test_keyframe_every_k_exchanges():
    s = WeightSender(1, SHAPE, "delta", keyframe_every=3, catalog=CAT)
    W = np.zeros(SHAPE)
    fmts = []
    for k in range(7):
        W = _changed(W, 5, k)
        s.encode(W)
        fmts.append(s.last.fmt == "float16")
    assert fmts == [True, False, False, True, False, False, True]


@pytest.mark.parametrize("m", [10, 200, 270, 271, 300, 1000, 3000, 4049, 4050, 4320])
def test_delta_format_and_length_follow_the_byte_counts(m):
    """pairs 4m B, bitmap 540 + 2m B, key-frame 8640 B: the shortest is sent (a tie: the key-frame)."""
    s = WeightSender(1, SHAPE, "delta", threshold=1e-3, keyframe_every=1000, catalog=CAT)
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    W = np.zeros(SHAPE)
    r.feed_many(s.encode(W))
    W2 = _changed(W, m, m)
    r.feed_many(s.encode(W2))
    pairs, bitmap, key = 4 * m, 540 + 2 * m, 2 * N
    best = min(pairs, bitmap, key)
    if key == best:
        fmt, entries = "float16", N
    elif pairs <= bitmap:
        fmt, entries = "delta-pairs", m
    else:
        fmt, entries = "delta-bitmap", m
    assert (s.last.fmt, s.last.entries) == (fmt, entries)
    assert s.last.frames == frames(12 + best) and s.last.stream_bytes == 12 + best
    assert body_bytes({"float16": 2, "delta-pairs": 3, "delta-bitmap": 4}[fmt], N, m) == best
    (d,) = r.poll()
    assert np.abs(d.array - W2).max() <= 0.5 * 2.0**-11 + 1e-3


@pytest.mark.parametrize("max_frames", [1, 5, 20, 60])
def test_capped_delta_carries_the_most_entries_that_fit(max_frames):
    """Everything changed, at most max_frames frames: m = max(cap // 4, (cap - 540) // 2), cap = 59 f - 12."""
    s = WeightSender(1, SHAPE, "delta", threshold=1e-3, keyframe_every=1000, max_frames=max_frames, catalog=CAT)
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    W = np.zeros(SHAPE)
    r.feed_many(s.encode(W))
    W2 = W + np.linspace(0.1, 1.0, N).reshape(SHAPE)  # all different sizes
    r.feed_many(s.encode(W2))
    cap = PER * max_frames - 12
    m = max(cap // 4, (cap - 540) // 2)
    assert s.last.truncated and s.last.entries == m and s.last.frames <= max_frames
    assert s.last.fmt == ("delta-pairs" if cap // 4 >= (cap - 540) // 2 else "delta-bitmap")
    (d,) = r.poll()
    sent = np.flatnonzero(d.array.ravel() != 0)
    # the largest differences went first: exactly the m largest entries of W2 - 0
    assert set(sent) == set(np.argsort(W2.ravel())[N - m:])


def test_frames_in_counts_frames_taken_into_assemblies():
    s = WeightSender(1, SHAPE, "float16", catalog=CAT)
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    msgs = s.encode(np.ones(SHAPE))
    r.feed_many(msgs[:100])
    assert r.frames_in == 100 and r.arrays_in == 0
    r.feed_many(msgs[100:])
    assert r.frames_in == 147 and r.arrays_in == 1


def test_receiver_state_round_trip_mid_assembly_and_delta_base():
    """A receiver restored from state() finishes a half-received array and applies the next delta."""
    s = WeightSender(1, SHAPE, "delta", keyframe_every=100, catalog=CAT)
    r = WeightReceiver((1, 2), SHAPE, catalog=CAT)
    W0 = np.full(SHAPE, 0.25)
    r.feed_many(s.encode(W0))
    W1 = _changed(W0, 400, 1)
    part = s.encode(W1)
    r.feed_many(part[:3])
    r2 = WeightReceiver((1, 2), SHAPE, catalog=CAT)
    r2.load_state(r.state())
    assert r2.latest(1).seq == 0 and np.array_equal(r2.latest(1).array, W0)
    assert r2.frames_in == r.frames_in and r2.arrays_in == 1
    r2.feed_many(part[3:])
    (d,) = r2.poll()
    assert d.seq == 1 and np.array_equal(d.array, s.mirror)
    W2 = _changed(W1, 20, 2)
    r2.feed_many(s.encode(W2))
    (d,) = r2.poll()
    assert d.seq == 2 and np.array_equal(d.array, s.mirror)


def test_worst_case_frames_by_hand():
    # float32: 12 + 4 n B; float16: 12 + 2 n B
    assert worst_case_frames(N, "float32") == (float(frames(12 + 4 * N)), frames(12 + 4 * N))
    key = frames(12 + 2 * N)
    assert worst_case_frames(N, "delta", keyframe_every=1) == (float(key), key)
    assert worst_case_frames(N, "delta", keyframe_every=4, max_frames=0) == (float(key), key)
    assert worst_case_frames(N, "delta", keyframe_every=4, max_frames=200) == (float(key), key)
    assert worst_case_frames(N, "delta", keyframe_every=4, max_frames=7) == ((key + 3 * 7) / 4, key)
    with pytest.raises(ValueError):
        worst_case_frames(N, "float64")


def test_capped_delta_of_a_large_array_refuses_a_cap_it_cannot_meet():
    """Regression: above 65536 values there is no pairs format, so every delta carries the
    ceil(n/8)-byte bitmap; a max_frames below that was accepted and then exceeded (170 frames
    with 0 entries for max_frames = 10). Now refused at construction; a sufficient cap holds."""
    shape = (40000, 2)
    n = 80000
    least = frames(12 + (n + 7) // 8 + 2)  # descriptor + bitmap + one float16 entry
    with pytest.raises(ValueError, match="max_frames"):
        WeightSender(1, shape, "delta", max_frames=least - 1, catalog=CAT)
    s = WeightSender(1, shape, "delta", max_frames=least + 3, keyframe_every=100, catalog=CAT)
    W = np.zeros(shape)
    s.encode(W)
    s.encode(W + np.linspace(0.1, 1.0, n).reshape(shape))
    cap = PER * (least + 3) - 12
    assert s.last.fmt == "delta-bitmap" and s.last.truncated
    assert s.last.entries == (cap - (n + 7) // 8) // 2 and s.last.frames <= least + 3
    # float16/float32 and uncapped deltas of such arrays are unaffected
    WeightSender(1, shape, "delta", max_frames=0, catalog=CAT)
    WeightSender(1, shape, "float16", max_frames=1, catalog=CAT)


def test_feed_never_raises_on_a_non_message():
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    assert r.feed(object()) is False and r.feed(None) is False
    assert r.rejects["malformed"] == 2


@pytest.mark.parametrize("window", [16, 3])
def test_stale_window_boundary_during_an_assembly(window):
    """While seq s is being assembled, a frame of seq s - window is stale, s - window - 1 is newer
    (16-bit serial arithmetic) and starts a new assembly (the abandoned one counts as incomplete)."""
    s = WeightSender(1, SHAPE, "float16", catalog=CAT)
    ex = [s.encode(np.full(SHAPE, float(k))) for k in range(window + 2)]
    top = window + 1
    r = WeightReceiver((1,), SHAPE, catalog=CAT, stale_window=window)
    r.feed_many(ex[top][:10])
    assert not r.feed(ex[1][0])  # age = window: stale
    assert r.rejects["stale"] == 1 and r.rejects["incomplete"] == 0
    assert r.feed(ex[0][0])  # age = window + 1: taken as newer
    assert r.rejects["incomplete"] == 1 and r.rejects["stale"] == 1
    r.feed_many(ex[0][1:])
    (d,) = r.poll()
    assert d.seq == 0 and np.all(d.array == 0.0)


def test_descriptor_of_a_full_array_on_the_wire():
    """<fmt:u8 cols:u8 rows:u16 base_seq:u16 n_entries:u16 crc32:u32>, n_entries = 0 for full arrays,
    crc32 = zlib over the first 8 bytes then the reconstructed array as little-endian float64."""
    import struct
    import zlib
    s = WeightSender(1, SHAPE, "float16", catalog=CAT)
    W = np.linspace(-2, 2, N).reshape(SHAPE)
    msgs = s.encode(W)
    desc = bytes(msgs[0].data[5:17])
    fmt, cols, rows, base, n_entries, crc = struct.unpack("<BBHHHI", desc)
    assert (fmt, cols, rows, base, n_entries) == (2, 2, 2160, 0, 0)
    recon = W.astype("<f2").astype("<f8")
    assert crc == zlib.crc32(recon.tobytes(), zlib.crc32(desc[:8]))
    assert bytes(msgs[0].data[17:64]) == W.astype("<f2").tobytes()[:47]


def test_bitmap_length_rounds_up():
    assert body_bytes(4, 8, 0) == 1 and body_bytes(4, 9, 0) == 2 and body_bytes(4, 9, 3) == 2 + 6
    assert body_bytes(4, 4321, 5) == 541 + 10 and body_bytes(3, 4321, 5) == 20


def test_keyframe_that_exactly_fills_the_cap_is_sent():
    """53 x 1 values: a key-frame is 12 + 106 = 118 B = exactly 2 frames; with max_frames = 2 it fits."""
    s = WeightSender(1, (53, 1), "delta", keyframe_every=100, max_frames=2, catalog=CAT)
    r = WeightReceiver((1,), (53, 1), catalog=CAT)
    r.feed_many(s.encode(np.zeros((53, 1))))
    W = np.linspace(1, 2, 53).reshape(53, 1)  # everything changes: a key-frame is the shortest
    r.feed_many(s.encode(W))
    assert (s.last.fmt, s.last.frames, s.last.truncated) == ("float16", 2, False)
    assert np.array_equal(r.poll()[-1].array, W.astype(np.float16).astype(np.float64))


def test_above_65536_values_deltas_use_the_bitmap():
    """16-bit indices cannot address value 65536: such arrays never send index pairs."""
    shape = (32769, 2)  # 65538 values
    s = WeightSender(1, shape, "delta", keyframe_every=100, catalog=CAT)
    r = WeightReceiver((1,), shape, catalog=CAT)
    W = np.zeros(shape)
    r.feed_many(s.encode(W))
    W.ravel()[[5, 40000, 65537]] = 0.5
    r.feed_many(s.encode(W))
    assert s.last.fmt == "delta-bitmap" and s.last.entries == 3
    (d,) = r.poll()[-1:]
    assert d.seq == 1 and np.array_equal(d.array, W)


def _frames_of(robot, seq, stream):
    count = -(-len(stream) // PER)
    stream = stream.ljust(count * PER, b"\0")
    return [CAT.encode_segment(robot, seq, i, count, stream[i * PER:(i + 1) * PER]) for i in range(count)]


def test_nonzero_padding_is_malformed():
    """The CRC covers descriptor and array, not the zero padding: the padding is checked on its own."""
    s = WeightSender(1, SHAPE, "float16", catalog=CAT)
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    msgs = s.encode(np.ones(SHAPE))
    assert (12 + 2 * N) % PER != 0  # the last frame has padding
    last = bytearray(msgs[-1].data)
    last[-1] = 0x01
    msgs[-1] = CAT.encode_segment(1, 0, len(msgs) - 1, len(msgs), bytes(last[5:]))
    r.feed_many(msgs)
    assert r.poll() == [] and r.rejects.as_dict() == {"malformed": 1}


def test_pairs_index_beyond_the_array_is_malformed_and_the_frame_counted_as_taken():
    import struct
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    s = WeightSender(1, SHAPE, "float16", catalog=CAT)
    r.feed_many(s.encode(np.zeros(SHAPE)))  # base: seq 0
    idx = np.array([5, N], dtype="<u2")  # the second index is one past the end
    vals = np.array([0.5, 0.5], dtype="<f2")
    stream = struct.pack("<BBHHHI", 3, 2, 2160, 0, 2, 0) + idx.tobytes() + vals.tobytes()
    (frame,) = _frames_of(1, 1, stream)
    assert r.feed(frame) is True  # a weight frame taken into (and completing) an assembly
    assert r.poll()[-1].seq == 0 and r.rejects.as_dict() == {"malformed": 1}


def test_feed_returns_false_for_every_refused_frame():
    s = WeightSender(1, SHAPE, "float16", catalog=CAT)
    r = WeightReceiver((1,), SHAPE, catalog=CAT, stale_window=4)
    a, b = s.encode(np.zeros(SHAPE)), s.encode(np.ones(SHAPE))
    assert all(r.feed(m) for m in b)  # seq 1 delivered
    assert r.feed(b[0]) is False and r.rejects["duplicate"] == 1  # replay of the completed array
    assert r.feed(a[0]) is False and r.rejects["stale"] == 1  # older than the completed array
    c = s.encode(np.full(SHAPE, 2.0))
    assert r.feed(c[0]) is True and r.feed(c[0]) is False and r.rejects["duplicate"] == 2
    bad = CAT.encode_segment(1, 2, 1, 5, bytes(59))  # same seq, other segment count
    assert r.feed(bad) is False and r.rejects["inconsistent"] == 1
    hdr0 = bytearray(c[0].data)
    hdr0[3] = hdr0[4] = 0  # count = 0
    assert r.feed(can_msg(0x401, bytes(hdr0))) is False and r.rejects["bad_header"] == 1


def can_msg(fid, data):
    import can
    return can.Message(arbitration_id=fid, data=data, is_fd=True, is_extended_id=False)


def test_sender_state_round_trip_continues_identically():
    a = WeightSender(1, SHAPE, "delta", keyframe_every=4, max_frames=6, catalog=CAT)
    W = np.zeros(SHAPE)
    for k in range(3):
        W = _changed(W, 400, k)
        a.encode(W)
    b = WeightSender(1, SHAPE, "delta", keyframe_every=4, max_frames=6, catalog=CAT)
    b.load_state(a.state())
    assert np.array_equal(b.mirror, a.mirror) and b.last == a.last
    for k in range(3, 7):
        W = _changed(W, 400, k)
        ma, mb = a.encode(W), b.encode(W)
        assert [bytes(m.data) for m in ma] == [bytes(m.data) for m in mb]
    fresh = WeightSender(1, SHAPE, "delta", catalog=CAT)
    st = fresh.state()
    assert st["mirror"] is None and st["last"] is None and st["seq"] == 0
    fresh.load_state(st)
    assert fresh.mirror is None


def test_frames_carry_the_given_timestamp():
    s = WeightSender(1, SHAPE, "float16", catalog=CAT)
    assert {m.timestamp for m in s.encode(np.zeros(SHAPE))} == {0.0}
    assert {m.timestamp for m in s.encode(np.zeros(SHAPE), timestamp=3.5)} == {3.5}


def _pairs_stream(idx, vals, base_array, seq_base=0):
    """A crafted pairs delta on base_array with a CRC computed here over the result."""
    import struct
    import zlib
    idx = np.asarray(idx, dtype="<u2")
    vals = np.asarray(vals, dtype="<f2")
    result = base_array.ravel().copy()
    ok = idx < result.size
    np.add.at(result, idx[ok].astype(np.intp), vals[ok].astype(np.float64))
    head = struct.pack("<BBHHH", 3, SHAPE[1], SHAPE[0], seq_base, len(idx))
    crc = zlib.crc32(result.astype("<f8").tobytes(), zlib.crc32(head))
    return head + struct.pack("<I", crc) + idx.tobytes() + vals.tobytes()


@pytest.mark.parametrize("idx, ok", [([5], True), ([5, 9, 700], True), ([9, 5], False), ([5, 5], False),
                                     ([5, 7, N], False), ([5, N], False)])
def test_crafted_pairs_deltas(idx, ok):
    """Indices must be strictly increasing and inside the array, even when the CRC matches."""
    r = WeightReceiver((1,), SHAPE, catalog=CAT)
    base = np.zeros(SHAPE)
    r.feed_many(WeightSender(1, SHAPE, "float16", catalog=CAT).encode(base))
    r.poll()
    (frame,) = _frames_of(1, 1, _pairs_stream(idx, [0.5] * len(idx), base))
    assert r.feed(frame) is True
    got = r.poll()
    if ok:
        expect = np.zeros(N)
        expect[idx] = 0.5
        assert len(got) == 1 and np.array_equal(got[0].array.ravel(), expect) and r.rejects.total == 0
    else:
        assert got == [] and r.rejects.as_dict() == {"malformed": 1}


def test_receiver_uses_the_given_catalog(tmp_path):
    """A catalog whose WSEG_01 has another ID: sender and receiver built on it talk to each other."""
    from wmr_cosim.bus.catalog import DBC_PATH
    p = tmp_path / "moved.dbc"
    p.write_text(DBC_PATH.read_text().replace("BO_ 1025 WSEG_01:", "BO_ 1280 WSEG_01:"))
    cat = Catalog(p)
    assert cat.frame_id("weight", 1) == 0x500
    s = WeightSender(1, SHAPE, "float16", catalog=cat)
    r = WeightReceiver((1,), SHAPE, catalog=cat)
    msgs = s.encode(np.ones(SHAPE))
    assert {m.arbitration_id for m in msgs} == {0x500}
    r.feed_many(msgs)
    assert [d.seq for d in r.poll()] == [0]


def test_worst_case_with_a_keyframe_every_exchange():
    key = frames(12 + 2 * N)
    assert worst_case_frames(N, "delta", keyframe_every=1, max_frames=7) == (float(key), key)
    assert worst_case_frames(N, "delta", keyframe_every=0, max_frames=7) == (float(key), key)  # treated as 1


def test_delta_that_exactly_fills_the_cap_is_not_truncated():
    """56 changed entries as pairs: 12 + 224 B = 236 B = exactly 4 frames = the cap."""
    s = WeightSender(1, SHAPE, "delta", keyframe_every=100, max_frames=4, catalog=CAT)
    W = np.zeros(SHAPE)
    s.encode(W)
    s.encode(_changed(W, 56, 3))
    assert (s.last.fmt, s.last.entries, s.last.frames, s.last.truncated) == ("delta-pairs", 56, 4, False)
    s.encode(_changed(s.mirror, 57, 4))  # one more: truncated to 56
    assert (s.last.entries, s.last.frames, s.last.truncated) == (56, 4, True)


def test_worst_case_defaults():
    key = frames(12 + 2 * N)
    # defaults: key-frame every 10 exchanges, no cap (a delta can be as long as a key-frame)
    assert worst_case_frames(N, "delta") == (float(key), key)
    assert worst_case_frames(N, "float16") == (float(key), key)
