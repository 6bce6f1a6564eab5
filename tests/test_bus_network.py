"""The multi-bus event loop (bus/network.py) against the single-bus scheduler it is made of.

Independent expectations: with one wire and no timers the network delivers exactly what
`BusScheduler` delivers, reactions included (the same arbitration rules); with several wires
and no cross-bus reactions, each wire delivers exactly what a scheduler given only that wire's
frames delivers (buses do not delay each other); deliveries reach the callback in time order.
"""
from __future__ import annotations

import random

from hypothesis import given, strategies as st

from oracles.network import BusNetwork
from oracles.timing import BusScheduler

STEP = 2_000_000


def _frames(seed: int, n: int, n_ids: int = 12):
    rnd = random.Random(seed)
    return [(rnd.randrange(n_ids) + 0x100, rnd.choice([4, 8, 32, 64]), rnd.randrange(3 * STEP)) for _ in range(n)]


def _play(sched, frames, steps, react, two_args):
    """Queue `frames` (id, bytes, t) at the start of the step that holds t; `react`: a frame with
    an even ID answers with ID + 0x200 at its delivery time (once)."""
    out = []
    for k in range(steps):
        for fid, nb, t in frames:
            if k * STEP <= t < (k + 1) * STEP:
                sched.enqueue(fid, nb, t, (fid, t))

        def on(d, wire=0):
            out.append((wire, d.arbitration_id, d.t_start, d.t_done, d.item))
            if react and d.arbitration_id % 2 == 0 and d.arbitration_id < 0x200:
                sched.enqueue(d.arbitration_id + 0x200, 8, d.t_done, ("answer", d.t_done))
        if two_args:
            sched.advance(on)
        else:
            sched.advance(on_delivery=lambda d: on(d))
    return out


@given(st.integers(0, 2**31), st.integers(1, 60), st.booleans())
def test_one_wire_delivers_what_the_bus_scheduler_delivers(seed, n, react):
    frames = _frames(seed, n)
    ref = _play(BusScheduler(STEP), frames, 5, react, False)
    net = BusNetwork([BusScheduler(STEP)], ["bus"], lambda fid: 0, [0])
    got = _play(net, frames, 5, react, True)
    assert got == ref
    assert net.stats()["total"].frames == sum(1 for _ in ref)


@given(st.integers(0, 2**31), st.integers(1, 80))
def test_wires_do_not_delay_each_other(seed, n):
    frames = _frames(seed, n)
    route = lambda fid: fid % 3  # noqa: E731
    net = BusNetwork([BusScheduler(STEP) for _ in range(3)], ["a", "b", "c"], route, [0, 1, 2])
    got = _play(net, frames, 6, False, True)
    times = [d[3] for d in got]
    assert times == sorted(times)  # one event loop, in bus time
    for w in range(3):
        alone = _play(BusScheduler(STEP), [f for f in frames if route(f[0]) == w], 6, False, False)
        assert [d[1:] for d in got if d[0] == w] == [d[1:] for d in alone]
    per = net.per_bus()
    assert sum(b["frames"]["total"] for b in per.values() if "total" in b["frames"]) == len(got)


def test_sync_goes_out_once_on_every_wire_that_carries_steps_as_its_own_copy():
    seen = []
    net = BusNetwork([BusScheduler(STEP) for _ in range(3)], ["shared", "l1", "l2"],
                     lambda fid: None if fid == 0x10 else 0, [1, 2], copy_item=lambda it: [*it])
    item = ["sync"]
    net.enqueue(0x10, 4, 0, item)
    net.advance(lambda d, w: seen.append((w, d.item, d.t_done)))
    assert [w for w, _, _ in seen] == [1, 2] and seen[0][2] == seen[1][2]  # idle buses: the same instant
    assert seen[0][1] is item and seen[1][1] == item and seen[1][1] is not item


def test_timers_fire_in_time_order_between_deliveries():
    log = []
    net = BusNetwork([BusScheduler(STEP) for _ in range(2)], ["a", "b"], lambda fid: fid & 1, [0, 1])
    net.on_timer = lambda t, mask, step: log.append(("timer", t))
    net.enqueue(0x100, 64, 0, "a0")  # 169.6 us on wire 0
    net.enqueue(0x101, 8, 0, "b0")  # 56.6 us on wire 1
    net.add_timer(100_000, 0, 0)  # between the two deliveries
    net.advance(lambda d, w: log.append((d.item, d.t_done)))
    assert log == [("b0", 56_600), ("timer", 100_000), ("a0", 169_600)]
