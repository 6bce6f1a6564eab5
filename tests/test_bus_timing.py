"""Frame-length formulas (docs/design.md, "The bus") against hand counts and the usual frame-time table, and the
per-step arbitration / spill-over model."""
from __future__ import annotations

import pytest

from wmr_cosim.bus.timing import fd_length, frame_bits, frame_bits_split, frame_time, frame_time_ns

from oracles.timing import BusScheduler

US = 1e-6


def test_frame_bits_hand_computed():
    # classic, 11-bit, 8 B: stuff(19 + 64 + 16) = 99 + 24 = 123, + 12 = 135
    assert frame_bits(8, fd=False) == 135
    # classic, 29-bit, 8 B: stuff(39 + 64 + 16) = 119 + 29 = 148, + 12 = 160
    assert frame_bits(8, fd=False, extended=True) == 160
    # FD 64 B: stuff(22 + 512) = 534 + 133 = 667, + 33 + 12 = 712
    assert frame_bits(64) == 712
    # FD 8 B: stuff(86) = 86 + 21 = 107, + 28 + 12 = 147
    assert frame_bits(8) == 147
    # FD 16 B uses the 28-bit CRC field, 20 B the 33-bit one
    assert frame_bits(16) == (22 + 128) + (22 + 128 - 1) // 4 + 28 + 12
    assert frame_bits(20) == (22 + 160) + (22 + 160 - 1) // 4 + 33 + 12
    # 9..12 bytes go on the wire as 12
    assert fd_length(9) == 12 and frame_bits(9) == frame_bits(12)
    with pytest.raises(ValueError):
        frame_bits(65)
    with pytest.raises(ValueError):
        frame_bits(9, fd=False)


@pytest.mark.parametrize("n, fd, nom, dat, us", [
    (8, False, 500e3, None, 270.0),
    (8, False, 1e6, None, 135.0),
    (8, True, 500e3, 2e6, 124.5),
    (64, True, 500e3, 2e6, 407.0),
    (8, True, 1e6, 5e6, 56.6),
    (64, True, 1e6, 5e6, 169.6),
    (8, True, 1e6, 8e6, 48.1),
    (64, True, 1e6, 8e6, 118.8),
])
def test_frame_time_matches_facts_table(n, fd, nom, dat, us):
    t = frame_time(n, nom, dat or nom, fd=fd) / US
    assert t == pytest.approx(us, abs=0.051)  # the table rounds to 0.1 us


def test_brs_split_and_no_brs():
    assert frame_bits_split(64) == (34, 678)
    assert frame_bits_split(64, brs=False) == (712, 0)
    assert frame_time(64, 1e6, 5e6, brs=False) == pytest.approx(712e-6)
    assert frame_time_ns(64, 1_000_000, 5_000_000) == 169_600
    assert frame_time_ns(64, 1_000_000, 8_000_000) == 118_750


def _sched(step_us=200, **kw):
    kinds = {0x010: "sync", 0x020: "command", 0x021: "command", 0x080: "sensor", 0x400: "weight", 0x401: "weight"}
    return BusScheduler(step_us * 1000, 1_000_000, 5_000_000, kinds=kinds, **kw)


def test_arbitration_by_id_and_spill_into_next_step():
    """Step 200 us at 1M/5M: 64-B weight frames (169.6 us) must wait behind a command."""
    s = _sched()
    for i in range(3):
        s.enqueue(0x400, 64, 0, item=f"w{i}")
    s.enqueue(0x020, 8, 0, item="cmd")  # queued last, wins arbitration
    d0 = s.advance()
    assert [d.item for d in d0] == ["cmd"]
    assert d0[0].t_done == 56_600 and d0[0].latency == 56_600
    # w0 starts at 56.6 us, ends at 226.2 us: on the wire across the boundary, delivered in step 1
    d1 = s.advance()
    assert [d.item for d in d1] == ["w0", "w1"]
    assert d1[0].t_start == 56_600 and d1[0].t_done == 226_200
    assert d1[1].t_start == 226_200 and d1[1].t_done == 395_800
    d2 = s.advance()  # w2: 395.8 -> 565.4 us
    assert [(d.item, d.t_done) for d in d2] == [("w2", 565_400)]
    assert s.advance() == [] and s.pending() == 0
    st = s.stats()
    assert st["weight"].frames == 3 and st["command"].frames == 1
    assert st["weight"].worst_latency_us == pytest.approx(565.4)
    assert st["weight"].worst_latency_steps == 2
    assert st["command"].worst_latency_steps == 0
    assert st["weight"].load_pct == pytest.approx(100 * 3 * 169.6 / 800)
    assert st["total"].frames == 4


def test_no_preemption_and_lowest_id_among_waiting():
    s = _sched(step_us=1000)
    s.enqueue(0x400, 64, 0, item="w")
    s.enqueue(0x080, 32, 10_000, item="sens")  # arrives while w is on the wire
    s.enqueue(0x020, 8, 20_000, item="cmd")  # arrives later but has the lower ID
    d = s.advance()
    assert [x.item for x in d] == ["w", "cmd", "sens"]
    assert d[1].t_start == 169_600  # waited for w: no pre-emption
    assert d[1].latency == 169_600 + 56_600 - 20_000
    assert d[2].t_start == 169_600 + 56_600
    assert d[2].t_done == 169_600 + 56_600 + 105_600


def test_equal_ids_fifo_and_idle_gap():
    s = _sched(step_us=1000)
    s.enqueue(0x401, 64, 0, item="a")
    s.enqueue(0x401, 64, 0, item="b")
    s.enqueue(0x021, 8, 600_000, item="late")  # bus idle until it is sent
    d = s.advance()
    assert [x.item for x in d] == ["a", "b", "late"]
    assert d[2].t_start == 600_000 and d[2].latency == 56_600


def test_overloaded_bus_delays_low_priority_frames_every_step():
    """Demand above capacity: commands keep their latency, the weight backlog grows."""
    s = _sched(step_us=200)
    for k in range(50):
        t = s.now_ns
        s.enqueue(0x020, 8, t, item=("c", k))
        s.enqueue(0x400, 64, t, item=("w", k))  # 56.6 + 169.6 > 200 us per step
        s.advance()
    st = s.stats()
    assert st["command"].worst_latency_us < 56.6 + 169.6 + 1e-9  # at most one frame of blocking
    assert st["weight"].worst_latency_steps > 5
    assert s.pending() > 5
    assert st["total"].load_pct > 99.0


def test_on_delivery_reaction_competes_in_the_same_step():
    s = _sched(step_us=1000)
    s.enqueue(0x010, 4, 0, item="sync")
    s.enqueue(0x400, 64, 0, item="w")
    seen = []

    def react(d):
        seen.append(d.item)
        if d.item == "sync":  # a node answers SYNC with a command at the delivery instant
            s.enqueue(0x020, 8, d.t_done, item="cmd")

    d = s.advance(on_delivery=react)
    assert seen == [x.item for x in d] == ["sync", "cmd", "w"]
    assert d[1].t_start == d[0].t_done  # cmd won arbitration against the waiting weight frame


def test_scheduler_sustained_load_delivers_every_frame_in_its_step():
    """5000 steps of 2 ms with SYNC, two commands, a sensor frame and two weight frames each:
    48.6 + 2 x 56.6 + 105.6 + 2 x 169.6 = 606.6 us of frames, so each step delivers exactly its own
    six frames, by ascending ID, back to back from the step start. The cost per step (10-60 us
    measured on a loaded 2-core machine) is printed by benchmarks/bench_bus.py; the bound here is
    only that modelling 2 ms of bus takes less than 2 ms (30x above the loaded figure)."""
    import time

    step_ns = 2_000_000
    s = _sched(step_us=step_ns // 1000)
    mix = ((0x401, 64), (0x080, 32), (0x010, 4), (0x400, 64), (0x021, 8), (0x020, 8))  # enqueued out of order
    n = 5000
    t0 = time.perf_counter()
    for k in range(n):
        t = s.now_ns
        assert t == k * step_ns
        for fid, nb in mix:
            s.enqueue(fid, nb, t, item=(k, fid))
        d = s.advance()
        assert [x.item for x in d] == [(k, fid) for fid in (0x010, 0x020, 0x021, 0x080, 0x400, 0x401)]
        assert d[0].t_start == t and all(b.t_start == a.t_done for a, b in zip(d, d[1:]))
        assert d[-1].t_done - t == pytest.approx(606.6e3, abs=300)  # ns; the table rounds to 0.1 us
    per_step = (time.perf_counter() - t0) / n
    assert per_step < step_ns * 1e-9, per_step
    st = s.stats()
    assert st["total"].frames == 6 * n
    assert st["weight"].frames == st["command"].frames == 2 * n and st["sensor"].frames == st["sync"].frames == n
