"""bus/timing.py against an independent reference: a continuous-time, non-preemptive,
lowest-ID-first bus written here, with frame durations from the docstring's bit formulas
in exact rational arithmetic. The per-step scheduler must start and finish every frame at
the same instants and deliver it in the step its end falls in (an end exactly on a step
boundary belongs to the earlier step).
"""
from __future__ import annotations

import heapq
import math
import random
from fractions import Fraction

import pytest

from wmr_cosim.bus.timing import fd_length, frame_bits, frame_bits_split, frame_time, frame_time_ns

from oracles.timing import BusScheduler

KINDS = {0x010: "sync", 0x020: "command", 0x021: "command", 0x080: "sensor", 0x400: "weight", 0x401: "weight"}
LENGTHS = {0x010: 4, 0x020: 8, 0x021: 8, 0x080: 32, 0x400: 64, 0x401: 64, 0x123: 12}  # 0x123: not in KINDS


def stuff(bits):
    return bits + (bits - 1) // 4


def ref_bits(n, fd=True, ext=False):
    if fd:
        n = next(k for k in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if k >= n)
        return stuff((41 if ext else 22) + 8 * n) + (28 if n <= 16 else 33) + 12
    return stuff((39 if ext else 19) + 8 * n + 16) + 12


def ref_ns(n, nom, dat, fd=True, brs=True, ext=False):
    bits = ref_bits(n, fd, ext)
    if fd and brs:
        arb = 57 if ext else 34
        t = Fraction(arb * 10**9, nom) + Fraction((bits - arb) * 10**9, dat)
    else:
        t = Fraction(bits * 10**9, nom)
    return math.ceil(t)


def reference_bus(frames, dur):
    """frames: list of (t_enq, fid, n_bytes, tag) -> {tag: (t_start, t_done)} (FIFO among equal IDs)."""
    pending = sorted((t, i, fid, nb, tag) for i, (t, fid, nb, tag) in enumerate(frames))
    ready, out, now, j = [], {}, 0, 0
    while j < len(pending) or ready:
        while j < len(pending) and pending[j][0] <= now:
            t, i, fid, nb, tag = pending[j]
            heapq.heappush(ready, (fid, i, t, nb, tag))
            j += 1
        if not ready:
            now = pending[j][0]
            continue
        fid, i, t, nb, tag = heapq.heappop(ready)
        out[tag] = (now, now + dur(nb))
        now += dur(nb)
    return out


@pytest.mark.parametrize("n", list(range(0, 65)))
def test_frame_lengths_and_durations_by_formula(n):
    assert frame_bits(n) == ref_bits(n)
    assert frame_bits(n, extended=True) == ref_bits(n, ext=True)
    assert fd_length(n) >= n and frame_bits(fd_length(n)) == frame_bits(n)
    for nom, dat in ((1_000_000, 5_000_000), (500_000, 2_000_000), (1_000_000, 8_000_000), (250_000, 1_000_000)):
        assert frame_time_ns(n, nom, dat) == ref_ns(n, nom, dat)
        assert frame_time_ns(n, nom, dat, extended=True) == ref_ns(n, nom, dat, ext=True)
        assert frame_time_ns(n, nom, dat, brs=False) == ref_ns(n, nom, dat, brs=False)
        assert frame_time(n, nom, dat, extended=True) == pytest.approx(ref_ns(n, nom, dat, ext=True) * 1e-9, abs=1e-9)
    nom, dat = frame_bits_split(n, extended=True)
    assert (nom, dat) == (57, ref_bits(n, ext=True) - 57)
    if n <= 8:
        assert frame_bits(n, fd=False) == ref_bits(n, fd=False)
        assert frame_bits(n, fd=False, extended=True) == ref_bits(n, fd=False, ext=True)
        assert frame_bits_split(n, fd=False) == (ref_bits(n, fd=False), 0)  # no BRS in classic CAN
        assert frame_time_ns(n, 500_000, 2_000_000, fd=False) == ref_ns(n, 500_000, 2_000_000, fd=False)


def test_frame_time_ns_rounds_up():
    # 1M/3M: 34 us + 678 / 3 us = 260 us + 0 ns exactly; 1M/7M: 678/7 us is not whole: round up
    assert frame_time_ns(64, 1_000_000, 3_000_000) == 34_000 + 226_000
    assert frame_time_ns(64, 1_000_000, 7_000_000) == 34_000 + math.ceil(678_000 / 7)
    assert frame_time_ns(64, 1_000_000, 7_000_000) - 34_000 - 678_000 / 7 < 1


@pytest.mark.parametrize("seed, step_us, rates", [
    (1, 200, (1_000_000, 5_000_000)), (2, 500, (1_000_000, 5_000_000)), (3, 100, (1_000_000, 2_000_000)),
    (4, 1000, (500_000, 2_000_000)), (5, 50, (1_000_000, 8_000_000)),
])
def test_scheduler_equals_the_continuous_reference(seed, step_us, rates):
    rng = random.Random(seed)
    step = step_us * 1000
    nom, dat = rates
    sched = BusScheduler(step, nom, dat, kinds=KINDS)
    frames = []
    for i in range(120):
        fid = rng.choice(list(LENGTHS))
        t = rng.randrange(0, 40 * step)
        if rng.random() < 0.2:
            t = (t // step) * step  # exactly on a step boundary
        frames.append((t, fid, LENGTHS[fid], i))
    for t, fid, nb, tag in frames:
        sched.enqueue(fid, nb, t, item=tag)
    assert sched.pending() == len(frames)
    delivered = {}
    for k in range(400):
        for d in sched.advance():
            delivered[d.item] = (k, d)
        if sched.pending() == 0:
            break
    ref = reference_bus(frames, lambda nb: ref_ns(nb, nom, dat))
    assert set(delivered) == set(ref)
    lat_max, lat_steps, busy, bits = {}, {}, {}, {}
    for (t, fid, nb, tag) in frames:
        k, d = delivered[tag]
        start, done = ref[tag]
        assert (d.t_start, d.t_done, d.t_enqueue, d.latency, d.arbitration_id) == (start, done, t, done - t, fid)
        assert k == math.ceil(done / step) - 1  # the step the end falls in
        kind = KINDS.get(fid, "other")
        lat_max[kind] = max(lat_max.get(kind, 0), done - t)
        lat_steps[kind] = max(lat_steps.get(kind, 0), (math.ceil(done / step) - 1) - t // step)
        busy[kind] = busy.get(kind, 0) + ref_ns(nb, nom, dat)
        bits[kind] = bits.get(kind, 0) + ref_bits(nb)
    st = sched.stats()
    elapsed = sched.k * step
    for kind in busy:
        assert st[kind].frames == sum(1 for f in frames if KINDS.get(f[1], "other") == kind)
        assert st[kind].bits == bits[kind]
        assert st[kind].busy_s == pytest.approx(busy[kind] * 1e-9, rel=1e-12)
        assert st[kind].worst_latency_us == pytest.approx(lat_max[kind] / 1e3, rel=1e-12)
        assert st[kind].worst_latency_steps == lat_steps[kind]
        assert st[kind].load_pct == pytest.approx(100 * busy[kind] / elapsed, rel=1e-12)
        assert st[kind].frames_per_s == pytest.approx(st[kind].frames / (elapsed * 1e-9), rel=1e-12)
    assert st["total"].frames == len(frames) and st["total"].bits == sum(bits.values())
    assert st["total"].worst_latency_steps == max(lat_steps.values())
    assert st["total"].mean_latency_us == pytest.approx(
        sum(ref[f[3]][1] - f[0] for f in frames) / len(frames) / 1e3, rel=1e-12)
    assert sched.busy_ns == sum(busy.values())
    assert st["total"].busy_s == pytest.approx(sum(busy.values()) * 1e-9, rel=1e-12)
    assert st["total"].load_pct == pytest.approx(100 * sum(busy.values()) / elapsed, rel=1e-12)
    assert st["total"].worst_latency_us == pytest.approx(max(lat_max.values()) / 1e3, rel=1e-12)
    assert "other" in st  # 0x123 is counted as "other"


def test_frame_longer_than_several_steps_stays_on_the_wire():
    """Classic CAN at 125 kbit/s: an 8-byte frame takes 135 bits = 1080 us, over five 200-us steps."""
    s = BusScheduler(200_000, 125_000, 125_000, fd=False, kinds=KINDS)
    s.enqueue(0x020, 8, 0, item="a")
    s.enqueue(0x010, 4, 0, item="b")  # lower ID: goes first (4 B classic: stuff(67) + 12 = 95 bits = 760 us)
    got = []
    for k in range(12):
        got += [(k, d.item, d.t_start, d.t_done) for d in s.advance()]
        assert s.pending() == (2 if k < 3 else 1 if k < 9 else 0)
    assert got == [(3, "b", 0, 760_000), (9, "a", 760_000, 760_000 + 1_080_000)]
    st = s.stats()
    assert st["command"].worst_latency_steps == 9 and st["sync"].worst_latency_steps == 3


def test_frame_ending_exactly_on_the_boundary_belongs_to_the_earlier_step():
    s = BusScheduler(56_600, 1_000_000, 5_000_000, kinds=KINDS)
    s.enqueue(0x020, 8, 0, item="a")  # 56.6 us: ends exactly at the end of step 0
    s.enqueue(0x021, 8, 0, item="b")
    d0, d1 = s.advance(), s.advance()
    assert [d.item for d in d0] == ["a"] and [d.item for d in d1] == ["b"]
    assert s.stats()["command"].worst_latency_steps == 1


def test_backlog_and_future_frames():
    s = BusScheduler(100_000, 1_000_000, 5_000_000, kinds=KINDS)
    for i in range(5):
        s.enqueue(0x400, 64, 0, item=i)
    s.enqueue(0x010, 4, 150_000, item="later")  # a frame of step 1, enqueued in step 0
    assert s.now_ns == 0 and s.pending() == 6
    assert s.advance() == []  # 169.6-us frame still on the wire
    assert s.max_backlog == 6
    d = s.advance()
    assert [x.item for x in d] == [0]
    assert s.now_ns == 200_000
    s.enqueue(0x020, 8, item="now")  # default send time: start of the current step
    d = s.advance()
    # the SYNC (lowest ID) waited since 150 us, the command since 200 us: SYNC first, then command
    # (4-byte FD frame: 107 bits, 34 us + 73 / 5 us = 48.6 us)
    assert [(x.item, x.t_start, x.t_done) for x in d] == [("later", 169_600, 218_200), ("now", 218_200, 274_800)]


def test_stats_of_an_empty_scheduler_and_arguments():
    s = BusScheduler(1000, kinds=KINDS)
    st = s.stats()
    assert st["total"].frames == 0 and math.isnan(st["total"].frames_per_s) and math.isnan(st["total"].mean_latency_us)
    s.advance()
    st = s.stats()
    assert st["total"].load_pct == 0.0 and st["total"].frames_per_s == 0.0 and set(st) == {"total"}
    for bad in (0, -5):
        with pytest.raises(ValueError):
            BusScheduler(bad)
    d = BusScheduler(1000)  # default kinds: the catalog's ID map
    d.enqueue(0x400 + 3, 64, 0)
    d.enqueue(0x700, 8, 0)
    for _ in range(400):
        d.advance()
    assert set(d.stats()) == {"weight", "heartbeat", "total"}


def test_state_round_trip_continues_identically():
    rng = random.Random(7)
    frames = [(rng.randrange(0, 30 * 150_000), rng.choice(list(LENGTHS))) for _ in range(80)]

    def make():
        s = BusScheduler(150_000, 1_000_000, 2_000_000, kinds=KINDS)
        for i, (t, fid) in enumerate(frames):
            s.enqueue(fid, LENGTHS[fid], t, item=("f", i))
        return s

    a = make()
    seen_inflight = False
    for k in range(11):
        a.advance()
        seen_inflight |= a._inflight is not None
    st = a.state(encode_item=list)
    b = BusScheduler(150_000, 1_000_000, 2_000_000, kinds=KINDS)
    b.load_state(st, decode_item=tuple)
    assert b.k == a.k and b.pending() == a.pending() and b.max_backlog == a.max_backlog
    out_a, out_b = [], []
    for k in range(80):
        out_a += a.advance()
        out_b += b.advance()
    assert out_a == out_b and a.stats() == b.stats() and len(out_a) > 10
    assert seen_inflight
    with pytest.raises(ValueError):
        BusScheduler(150_000, kinds={0x010: "sync"}).load_state(st, decode_item=tuple)


def test_defaults_are_the_paper_bus():
    # 1 Mbit/s nominal, 5 Mbit/s data, FD with BRS, 11-bit IDs
    assert frame_time_ns(64) == ref_ns(64, 1_000_000, 5_000_000) == 169_600
    assert frame_time(64) == pytest.approx(169.6e-6, rel=1e-12)
    s = BusScheduler(2_000_000, kinds=KINDS)
    assert (s.nominal_bitrate, s.data_bitrate, s.brs, s.fd) == (1_000_000, 5_000_000, True, True)
    assert s.max_backlog == 0 and s.k == 0 and s.pending() == 0
    s.advance()
    assert s.max_backlog == 0 and s.k == 1 and s.busy_ns == 0
