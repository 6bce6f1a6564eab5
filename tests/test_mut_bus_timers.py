"""BusScheduler timers (merged from main; found by a mutation sample of the merged bus/timing.py):
coalescing by instant and step, firing on an idle wire at exactly their time, and between frames."""
from __future__ import annotations

from oracles.timing import BusScheduler

KINDS = {0x010: "sync", 0x020: "command", 0x400: "weight"}


def _sched(step_ns=200_000):
    s = BusScheduler(step_ns, 1_000_000, 5_000_000, kinds=KINDS)
    fired = []
    s.on_timer = lambda t, mask, step: fired.append((t, mask, step))
    return s, fired


def test_timers_of_the_same_instant_and_step_share_one_callback():
    s, fired = _sched()
    s.add_timer(50_000, 0, 3)
    s.add_timer(50_000, 2, 3)  # same instant and step: one entry, mask 0b101
    s.add_timer(50_000, 1, 4)  # another step: its own entry
    s.add_timer(60_000, 1, 4)  # another instant: its own entry
    s.advance()
    assert fired == [(50_000, 0b101, 3), (50_000, 0b10, 4), (60_000, 0b10, 4)]
    s.add_timer(250_000, 0, 5)
    s.advance()
    s.add_timer(250_000, 3, 5)  # the first already fired: a new entry, fired on its own
    s.advance()
    assert fired[3:] == [(250_000, 0b1, 5), (250_000, 0b1000, 5)]


def test_idle_wire_waits_for_a_timer_and_its_frame_starts_then():
    s, fired = _sched()

    def react(t, mask, step):
        fired.append((t, mask, step))
        s.enqueue(0x020, 8, t, item="cmd")

    s.on_timer = react
    s.add_timer(100_000, 1, 0)
    d = s.advance()
    assert fired == [(100_000, 0b10, 0)]
    assert [(x.item, x.t_start, x.t_done) for x in d] == [("cmd", 100_000, 100_000 + 56_600)]


def test_a_timer_due_during_a_frame_fires_when_the_wire_is_free_before_arbitration():
    s, fired = _sched(step_ns=1_000_000)
    events = []
    s.enqueue(0x400, 64, 0, item="w")
    s.enqueue(0x400, 64, 0, item="w2")

    def react(t, mask, step):
        events.append(("timer", t))
        s.enqueue(0x010, 4, t, item="sync")  # lower ID than w2: wins the next arbitration

    s.on_timer = react
    s.add_timer(100_000, 0, 0)
    d = s.advance(on_delivery=lambda x: events.append(("frame", x.item)))
    assert events[:2] == [("frame", "w"), ("timer", 100_000)]
    assert [x.item for x in d] == ["w", "sync", "w2"]
    assert d[1].t_start == 169_600


def test_a_later_timer_does_not_delay_an_earlier_queued_frame():
    s, fired = _sched()
    s.enqueue(0x020, 8, 50_000, item="cmd")  # sent at 50 us on an idle wire
    s.add_timer(120_000, 0, 0)
    d = s.advance()
    assert [(x.item, x.t_start) for x in d] == [("cmd", 50_000)] and fired == [(120_000, 1, 0)]
