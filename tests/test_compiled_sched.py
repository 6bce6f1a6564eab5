"""The compiled bus model (bus/compiled/sched.py) against the Python models it replaces.

Independent expectation: `bus.timing.BusScheduler` (one wire) and `bus.network.BusNetwork` (several
wires, or one wire in network mode) driven by the same scripts: frames queued before each step
(ready, future, several per ID, past and later steps), timers (equal times and steps, to be
merged by the scheduler), and a deterministic reaction rule applied identically inside the Python
callbacks and between `sched_next` calls (commands answering sensor frames at the delivery time,
sensor deadlines added when SYNC arrives, frames sent by timers, long answers to weight frames).
Every delivery (order, wire, ID, origin, data, t_enqueue/t_start/t_done), every timer (time,
mask, step, position between deliveries), the observer rows, pending counts, backlog, busy time
and the statistics must be equal, step by step; and a state()/load_state() round trip mid-run
must continue identically.
"""
from __future__ import annotations

import io
import math
import random

import numpy as np
import pytest
from conftest import examples
from hypothesis import given, settings, strategies as st

from wmr_cosim.bus.compiled import sched as cs
from wmr_cosim.bus.compiled import sched_host
from wmr_cosim.bus.compiled.sched_stats import per_bus_dict, stats_dict
from oracles.network import BusNetwork
from wmr_cosim.bus.timing import frame_time_ns
from oracles.timing import BusScheduler

SYNC = 0x010
KINDS = {SYNC: "sync", **{0x020 + r: "command" for r in range(4)}, **{0x080 + r: "sensor" for r in range(4)},
         **{0x400 + r: "weight" for r in range(4)}, 0x030: "timeout", 0x032: "timeout"}
KIND_OF, KIND_NAMES = cs.kind_table(KINDS)
RATES = [  # (nominal, data, brs, fd)
    (1_000_000, 5_000_000, True, True), (500_000, 2_000_000, True, True), (1_000_000, 8_000_000, True, True),
    (500_000, 500_000, False, False), (1_000_000, 1_000_000, False, True)]
STEPS = [2_000_000, 200_000, 100_000]
DEADLINES = (150_000, 150_000, 40_000, 150_000)  # nodes 0, 1 merge; node 3 does not (node 2's entry came between)
RANDOM_IDS = [0x020, 0x021, 0x080, 0x081, 0x100, 0x100, 0x101, 0x400, 0x400, 0x401, 0x555, 0x7FF, 0x1ABCDE]
BUF = np.zeros(64, np.uint8)


def _route_fn(n_wires: int):
    if n_wires == 1:
        return lambda fid: None if fid == SYNC else 0
    table = {SYNC: None}
    for r in range(4):
        table[0x020 + r] = table[0x080 + r] = 1 + r % (n_wires - 1)
    table[0x100] = n_wires - 1
    return lambda fid: table.get(fid, 0)


def _data8(data: bytes) -> int:
    return int.from_bytes(bytes(data[:8]).ljust(8, b"\0"), "little", signed=True)


def _bits(mask: int):
    r = 0
    while mask:
        if mask & 1:
            yield r
        mask >>= 1
        r += 1


def react(ev, k: int, fd: bool):
    """The reaction rule both models get: actions ("F", fid, data, origin, t) / ("TM", t, node, step)."""
    if ev[0] == "T":
        _, t, mask, step = ev
        return [("F", 0x030 + r, bytes([r, step & 0xFF]), r, t) for r in _bits(mask) if r % 2 == 0]
    _, wire, fid, origin, t_enq, t_start, t_done, data = ev
    if fid == SYNC:
        return [("TM", t_done + off, node, k) for node, off in enumerate(DEADLINES)]
    if 0x080 <= fid < 0x084 and origin == -1:
        r = fid - 0x080
        return [("F", 0x020 + r, bytes(data[:8]).ljust(8, b"\x5a"), r, t_done)]
    if 0x400 <= fid < 0x404 and origin == -2 and data and data[0] & 1:
        return [("F", 0x600 + (fid & 3), bytes(range(64 if fd else 8)), 7, t_done)]
    return []


class PyModel:
    """BusScheduler or BusNetwork, driven by the script and `react`."""

    def __init__(self, rate, step_ns, n_wires, sync_wires, network):
        nom, dat, brs, fd = rate
        self.fd = fd
        self.obs: list = []
        mk = lambda: BusScheduler(step_ns, nom, dat, brs=brs, fd=fd, kinds=KINDS)  # noqa: E731
        if network:
            self.m = BusNetwork([mk() for _ in range(n_wires)], [f"w{i}" for i in range(n_wires)],
                                _route_fn(n_wires), list(sync_wires))
        else:
            self.m = mk()
        self.network = network
        self.m.on_timer = self._timer
        self.m.observer = self.obs.append
        self.events: list = []
        self.k = 0

    def apply(self, acts):
        for a in acts:
            if a[0] == "F":
                _, fid, data, origin, t = a
                self.m.enqueue(fid, len(data), t, (origin, data))
            else:
                self.m.add_timer(a[1], a[2], a[3])

    def _timer(self, t, mask, step):
        ev = ("T", t, mask, step)
        self.events.append(ev)
        self.apply(react(ev, self.k, self.fd))

    def _delivery(self, d, wire=0):
        origin, data = d.item
        ev = ("D", wire, d.arbitration_id, origin, d.t_enqueue, d.t_start, d.t_done, data)
        self.events.append(ev)
        self.apply(react(ev, self.k, self.fd))

    def step(self, k):
        self.k = k
        self.events = []
        self.m.advance(self._delivery)
        return self.events

    def summary(self):
        m = self.m
        wires = m.wires if self.network else [m]
        return (m.pending(), m.max_backlog, m.busy_ns, [w.max_backlog for w in wires], [w.busy_ns for w in wires])

    def obs_rows(self):
        rows = [(i, fid, t, s, d, item[0], _data8(item[1])) for i, fid, t, s, d, item in self.obs]
        self.obs.clear()
        return rows


class CModel:
    """The compiled model, driven by the same script and `react`."""

    def __init__(self, rate, step_ns, n_wires, sync_wires, network, obs_capacity=4096):
        nom, dat, brs, fd = rate
        self.fd = fd
        self.S = cs.make_sched(n_wires, step_ns, nom, dat, brs, fd, KIND_OF, len(KIND_NAMES),
                               cs.route_table(_route_fn(n_wires)), sync_wires, 2048, 1024, obs_capacity,
                               network=network)
        self.out = np.zeros(4, np.int64)
        self.n_wires = n_wires
        self.bound = cs.max_deliveries_per_step(step_ns, nom, dat, brs, fd, n_wires)
        self.log: list = []

    def apply(self, acts):
        S = self.S
        for a in acts:
            if a[0] == "F":
                _, fid, data, origin, t = a
                BUF[:len(data)] = np.frombuffer(data, np.uint8)
                assert cs.sched_enqueue(S, fid, 0, len(data), BUF, origin, t) >= 0
            else:
                assert cs.sched_add_timer(S, a[1], a[2], a[3]) == 0

    def step(self, k):
        S, out = self.S, self.out
        events = []
        cs.sched_begin_step(S)
        while True:
            ev = cs.sched_next(S, out)
            if ev == cs.EV_END:
                break
            if ev == cs.EV_TIMER:
                e = ("T", int(out[2]), int(out[0]), int(out[1]))
            else:
                x = int(out[0])
                p = S.pool[x]
                e = ("D", int(out[1]), int(p[cs.P_FID]), int(p[cs.P_ORIGIN]), int(p[cs.P_T_ENQ]), int(out[2]),
                     int(out[3]), bytes(S.data[x, :p[cs.P_DLEN]]))
            events.append(e)
            self.apply(react(e, k, self.fd))
            if ev == cs.EV_DELIVERY:
                assert cs.sched_release(S, int(out[0])) == 0
        cs.sched_end_step(S)
        self.log += events
        assert sum(e[0] == "D" for e in events) <= self.bound
        return events

    def summary(self):
        S = self.S
        return (cs.pending(S), int(S.ctr[cs.C_MAX_BACKLOG]), cs.busy_ns(S), S.wires[:, cs.W_MAX_BACKLOG].tolist(),
                [cs.busy_ns(S, w) for w in range(self.n_wires)])

    def obs_rows(self):
        o = sched_host.obs_rows(self.S)
        assert o["lost"] == 0
        return list(zip(*(o[n].tolist() for n in ("kind", "fid", "t_enq", "t_start", "t_done", "origin", "data8"))))


def _script(seed: int, n_steps: int, step_ns: int, fd: bool, load: int):
    """Per step: the actions queued before it (SYNC and sensor frames at the step start, random frames
    at random times, random timers with repeated instants)."""
    rnd = random.Random(seed)
    out = []
    for k in range(n_steps):
        t0 = k * step_ns
        acts = [("F", SYNC, (k & 0xFFFFFFFF).to_bytes(4, "little"), -1, t0)]
        acts += [("F", 0x080 + r, rnd.randbytes(32 if fd else 8), -1, t0) for r in range(rnd.randrange(4))]
        for _ in range(rnd.randrange(load + 1)):
            n = rnd.choice([0, 1, 4, 8, 9, 12, 16, 20, 33, 48, 64, rnd.randrange(65)]) if fd else rnd.randrange(9)
            t = rnd.choice([t0, t0 - rnd.randrange(step_ns), t0 + rnd.randrange(2 * step_ns), t0 + step_ns])
            acts.append(("F", rnd.choice(RANDOM_IDS), rnd.randbytes(n), rnd.choice([-1, -2, -2, 0, 1, -3]), t))
        for _ in range(rnd.randrange(3)):
            t = t0 + rnd.randrange(-step_ns // 4, 2 * step_ns)
            step = k + rnd.randrange(2)
            for node in rnd.sample(range(4), rnd.randrange(1, 4)):
                acts.append(("TM", t, node, step))
        rnd.shuffle(acts)
        out.append(acts)
    return out


def _stats_key(d):
    return {k: tuple(None if isinstance(v, float) and math.isnan(v) else v for v in s) for k, s in d.items()}


def _check_stats(py: PyModel, c: CModel):
    if py.network:
        assert _stats_key(stats_dict(c.S, KIND_NAMES)) == _stats_key(py.m.stats())
        for w, wire in enumerate(py.m.wires):
            assert _stats_key(stats_dict(c.S, KIND_NAMES, wire=w)) == _stats_key(wire.stats())
        names = [f"w{i}" for i in range(c.n_wires)]
        a, b = per_bus_dict(c.S, names, KIND_NAMES), py.m.per_bus()
        assert {n: {**v, "load_pct": repr(v["load_pct"])} for n, v in a.items()} == \
            {n: {**v, "load_pct": repr(v["load_pct"])} for n, v in b.items()}
    else:
        assert _stats_key(stats_dict(c.S, KIND_NAMES)) == _stats_key(py.m.stats())


def _run(py, c, script, k0=0):
    seen = {"D": 0, "T": 0, "merged": 0, "long": 0, "whole": 0}
    step = int(c.S.cfg[cs.CF_STEP])
    for k, acts in enumerate(script, start=k0):
        py.apply(acts)
        c.apply(acts)
        ref = py.step(k)
        got = c.step(k)
        assert got == ref, f"step {k}"
        assert c.summary() == py.summary(), f"step {k}"
        assert c.obs_rows() == py.obs_rows()
        if k % 7 == 0:
            _check_stats(py, c)
        for e in ref:
            seen[e[0]] += 1
            seen["merged"] += e[0] == "T" and bin(e[2]).count("1") > 1
            crossed = e[0] == "D" and int(e[6] // step - e[5] // step - (e[6] % step == 0))
            seen["long"] += crossed >= 1  # delivered in a later step than it started
            seen["whole"] += crossed >= 2  # on the wire for a whole step
    _check_stats(py, c)
    return seen


def _pair(rate, step_ns, n_wires=1, sync_wires=(0,), network=False):
    return PyModel(rate, step_ns, n_wires, sync_wires, network), CModel(rate, step_ns, n_wires, sync_wires, network)


@settings(max_examples=examples(40))
@given(st.integers(0, 2**32), st.sampled_from(RATES), st.sampled_from(STEPS), st.integers(0, 6))
def test_one_wire_matches_the_bus_scheduler(seed, rate, step_ns, load):
    py, c = _pair(rate, step_ns)
    _run(py, c, _script(seed, 30, step_ns, rate[3], load))


@settings(max_examples=examples(40))
@given(st.integers(0, 2**32), st.sampled_from(RATES), st.sampled_from(STEPS), st.integers(0, 6),
       st.sampled_from([(1, (0,)), (3, (1, 2)), (4, (1, 2, 3)), (4, (0, 2))]))
def test_network_matches_bus_network(seed, rate, step_ns, load, wires):
    n_wires, sync_wires = wires
    py, c = _pair(rate, step_ns, n_wires, sync_wires, network=True)
    _run(py, c, _script(seed, 30, step_ns, rate[3], load))


def test_paper_like_load_over_many_steps():
    """SYNC + 3 sensor frames per 2 ms step, commands answering them, 16 weight frames per robot every 0.1 s."""
    rate, step_ns = RATES[0], 2_000_000
    script = []
    for k in range(400):
        t0 = k * step_ns
        acts = [("F", SYNC, k.to_bytes(4, "little"), -1, t0)]
        acts += [("F", 0x080 + r, bytes([r, k & 0xFF] * 16), -1, t0) for r in range(3)]
        if k % 50 == 0:
            acts += [("F", 0x400 + r, bytes([i, r] * 32), -2, t0 + 300_000 + 1000 * r) for r in range(3) for i in range(16)]
        script.append(acts)
    for n_wires, sync_wires, network in ((1, (0,), False), (4, (1, 2, 3), True)):
        py, c = _pair(rate, step_ns, n_wires, sync_wires, network)
        seen = _run(py, c, script)
        assert seen["D"] > 400 * 7 and seen["T"] > 0  # the commands and deadlines happened
        if not network:
            assert seen["merged"] > 0  # nodes 0 and 1 shared their deadline entry


@pytest.mark.parametrize("network", [False, True])
def test_frames_longer_than_a_step_and_timers_during_them(network):
    rate, step_ns = RATES[1], 100_000  # 500k/2M: a 64-B frame takes 407 us, four steps
    assert frame_time_ns(64, 500_000, 2_000_000) == 407_000
    py, c = _pair(rate, step_ns, 2 if network else 1, (0, 1) if network else (0,), network)
    script = _script(7, 60, step_ns, True, 4)
    seen = _run(py, c, script)
    assert seen["whole"] > 0 and seen["T"] > 0


@pytest.mark.parametrize("network", [False, True])
def test_state_round_trip_mid_run_continues_identically(network):
    rate, step_ns = RATES[0], 200_000
    n_wires, sync_wires = (3, (1, 2)) if network else (1, (0,))
    script = _script(11, 40, step_ns, True, 5)
    py, c = _pair(rate, step_ns, n_wires, sync_wires, network)
    _run(py, c, script[:17])
    assert cs.pending(c.S) > 0  # something is queued across the checkpoint
    buf = io.BytesIO()
    np.savez(buf, **sched_host.state(c.S))
    buf.seek(0)
    loaded = dict(np.load(buf, allow_pickle=False))
    c2 = CModel(rate, step_ns, n_wires, sync_wires, network)
    sched_host.load_state(c2.S, loaded)
    _run(py, c2, script[17:], k0=17)
    with pytest.raises(ValueError):
        sched_host.load_state(CModel(RATES[1], step_ns, n_wires, sync_wires, network).S, loaded)


def test_timer_merge_rule_and_codes():
    """The merge rule of tests/test_mut_bus_timers.py: one entry per (instant, step) while it is pending."""
    py, c = _pair(RATES[0], 200_000)
    acts = [("TM", 50_000, 0, 3), ("TM", 50_000, 2, 3), ("TM", 50_000, 1, 4), ("TM", 60_000, 1, 4)]
    _run(py, c, [acts, [("TM", 250_000, 0, 5)], [("TM", 250_000, 3, 5)]])
    assert [e for e in c.log if e[0] == "T"] == [("T", 50_000, 0b101, 3), ("T", 50_000, 0b10, 4),
                                                 ("T", 60_000, 0b10, 4), ("T", 250_000, 0b1, 5),
                                                 ("T", 250_000, 0b1000, 5)]
    S = c.S
    assert cs.sched_add_timer(S, 0, 63, 0) == -2
    assert cs.sched_enqueue(S, 0x100, 0, 65, BUF, 0, 0) == -2
    classic = CModel(RATES[3], 200_000, 1, (0,), False).S
    assert cs.sched_enqueue(classic, 0x100, 0, 9, BUF, 0, 0) == -2
    assert cs.sched_enqueue(classic, 0x100, 0, 8, BUF, 0, 0) >= 0


def test_pool_and_timer_table_full_and_observation_overflow():
    S = cs.make_sched(3, 2_000_000, 1_000_000, 5_000_000, True, True, KIND_OF, len(KIND_NAMES),
                      cs.route_table(_route_fn(3)), (1, 2), 3, 2, 2, network=True)
    assert cs.sched_enqueue(S, 0x100, 0, 8, BUF, 0, 0) >= 0
    assert cs.sched_enqueue(S, SYNC, 0, 4, BUF, -1, 0) >= 0  # two copies: the pool is full
    assert cs.sched_enqueue(S, SYNC, 0, 4, BUF, -1, 0) == -1
    assert cs.sched_enqueue(S, 0x100, 0, 8, BUF, 0, 0) == -1
    assert cs.sched_add_timer(S, 5, 0, 0) == 0 and cs.sched_add_timer(S, 5, 1, 0) == 0  # the network does not merge
    assert cs.sched_add_timer(S, 5, 2, 0) == -1
    out = np.zeros(4, np.int64)
    cs.sched_begin_step(S)
    evs = []
    while (ev := cs.sched_next(S, out)) != cs.EV_END:
        evs.append(ev)
        if ev == cs.EV_DELIVERY:
            assert cs.sched_release(S, int(out[0])) == 0
            assert cs.sched_release(S, int(out[0])) == -1  # only once
    cs.sched_end_step(S)
    assert evs == [cs.EV_TIMER, cs.EV_TIMER] + [cs.EV_DELIVERY] * 3
    o = sched_host.obs_rows(S)
    assert len(o["fid"]) == 2 and o["lost"] == 1  # two rows kept, the third counted
    assert stats_dict(S, KIND_NAMES)["total"].frames == 3
    assert cs.sched_enqueue(S, 0x100, 0, 8, BUF, 0, 0) >= 0  # released slots are reused
    off = CModel(RATES[0], 200_000, 1, (0,), False, obs_capacity=0)  # observation off: nothing is lost
    off.apply([("F", 0x100, b"x", 0, 0)])
    assert [e[0] for e in off.step(0)] == ["D"] and sched_host.obs_rows(off.S)["lost"] == 0


def test_bound_of_deliveries_per_step():
    # 2 ms at 1M/5M: the shortest frame (0 B) takes 21 nominal + 13 ... bits; the bound is analytic
    shortest = min(frame_time_ns(n, 1_000_000, 5_000_000) for n in range(65))
    assert shortest == frame_time_ns(0, 1_000_000, 5_000_000)
    assert cs.max_deliveries_per_step(2_000_000, 1_000_000, 5_000_000) == 1 + 2_000_000 // shortest
    assert cs.max_deliveries_per_step(2_000_000, 1_000_000, 5_000_000, n_wires=3) == 3 * (1 + 2_000_000 // shortest)
    # saturated with 0-byte frames, a step delivers at most the bound
    c = CModel(RATES[0], 200_000, 1, (0,), False)
    c.apply([("F", 0x100, b"", 0, 0)] * 40)
    for k in range(9):  # 40 x 40.6 us of frames: eight full steps and a bit
        c.step(k)  # asserts the bound
    assert cs.pending(c.S) == 0 and cs.busy_ns(c.S) == 40 * shortest
