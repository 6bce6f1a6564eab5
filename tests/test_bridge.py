"""The plant bridge: acceptance window and watchdog pinned to the exact step.

The expectation is a second, independent statement of the rules (`_Reference`), written
from docs/design.md, not from cosim/bridge.py: a command for robot r and step s is
applied in step k iff r is a robot of the scenario, the frame decodes, r's plant side is
on the bus, s == k (the step it answers: SYNC(k)) and no other command for step k came
before it; a second, different command for step k is a conflict and the robot gets the
voltages it had before step k's first command ("hold") or 0 V ("zero"); the watchdog
switches robot r to 0 V in the first step k with no command for k and
k - last_applied >= command_timeout_steps, and keeps it there until a valid command.
The bridge under test is the compiled one (`cosim.step.bridge`) through its Python view
`PlantBridge`, which the real-time plant side calls frame by frame; the lockstep chunk calls the
same compiled `bridge_accept` / `bridge_settle`. test_faults.py and test_realtime.py pin the same
timing end to end in each clock. (The view's `safe` and `offline` are the state's uint8 columns.)
"""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from conftest import examples
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.cosim.step.bridge import PlantBridge

DT = 0.002
NAMES = ["robot1", "robot2", "robot3"]


class _Reference:
    def __init__(self, R: int, timeout: int, reaction: str = "hold", u_max: float = 65.5):
        self.R, self.timeout, self.reaction, self.u_max = R, timeout, reaction, u_max
        self.u = np.zeros((R, 2))
        self.last = [-1] * R
        self.safe = [False] * R
        self.zero_steps = 0
        self.safe_stops = 0
        self.first: dict[int, tuple] = {}  # r -> (k, (uR, uL), state before it) of step k's first command
        self.conflicts: set[tuple[int, int]] = set()

    def offer(self, k: int, r: int, s: int, uR: float, uL: float, ok: bool) -> None:
        if not (0 <= r < self.R) or not ok or s != k or max(abs(uR), abs(uL)) > self.u_max:
            return
        if r in self.first and self.first[r][0] == k:
            if self.first[r][1] != (uR, uL) and (r, k) not in self.conflicts:
                self.conflicts.add((r, k))
                u, last, safe = self.first[r][2]
                self.u[r] = u if self.reaction == "hold" else 0.0
                self.last[r], self.safe[r] = last, safe
            return
        self.first[r] = (k, (uR, uL), (self.u[r].copy(), self.last[r], self.safe[r]))
        self.u[r] = (uR, uL)
        self.last[r] = s
        self.safe[r] = False

    def deadline(self, k: int) -> None:
        for r in range(self.R):
            if self.last[r] >= k or self.timeout <= 0:
                continue
            if not self.safe[r] and k - self.last[r] >= self.timeout:
                self.safe[r] = True
                self.safe_stops += 1
            if self.safe[r]:
                self.u[r] = 0.0
                self.zero_steps += 1


# voltages on the frame's 2 mV grid (so that equal values are equal frames), some beyond the limit of 20 V
_cmd = st.tuples(st.integers(0, 4), st.integers(-3, 3), st.sampled_from([0, 1, -1, 2500, -9999, 10001, 16000]).map(
    lambda i: i * 0.002), st.booleans())


@settings(max_examples=examples(100), deadline=None)
@given(steps=st.lists(st.lists(_cmd, max_size=5), min_size=1, max_size=60), timeout=st.integers(0, 6),
       reaction=st.sampled_from(["hold", "zero"]))
def test_bridge_matches_the_reference_rules_step_by_step(steps, timeout, reaction):
    cat = Catalog()
    b = PlantBridge(NAMES, cat, DT, timeout, conflict=reaction, u_max=20.0)
    ref = _Reference(len(NAMES), timeout, reaction, 20.0)
    for k, offers in enumerate(steps):
        b.begin(k)
        for r, ds, v, corrupt in offers:
            s = max(0, k + ds)
            msg = cat.encode_command(r, s, v, -v)  # r = 3, 4: robots this scenario does not have
            if corrupt:
                msg.data = msg.data[:-1]  # wrong length: undecodable
            b.accept(msg)
            ref.offer(k, r, s, v, -v, not corrupt)
        b.settle(k)
        ref.deadline(k)
        np.testing.assert_allclose(b.u, ref.u, atol=1e-3)  # the DBC carries 1 mV... 2 mV steps
        assert list(b.last_cmd_step) == ref.last
        assert [bool(v) for v in b.safe] == ref.safe
    assert b.zero_voltage_steps == ref.zero_steps and b.safe_stops == ref.safe_stops
    assert b.conflict_steps.sum() == len(ref.conflicts)


def test_watchdog_switches_to_zero_exactly_at_the_timeout_step():
    """Last command applied at step L, timeout n steps: 0 V from step L + n on, not one step later."""
    cat = Catalog()
    for n in (1, 2, 10, 25):
        for L in (0, 3, 7):
            b = PlantBridge(NAMES, cat, DT, n)
            zero_from = None
            for k in range(L + n + 5):
                b.begin(k)
                if k <= L:
                    for r in range(3):
                        b.accept(cat.encode_command(r, k, 5.0, 5.0))
                b.settle(k)
                if zero_from is None and np.all(b.u == 0.0):
                    zero_from = k
            assert zero_from == L + n, (n, L, zero_from)
            assert b.safe_stops == 3 and b.zero_voltage_steps == 3 * 5
            assert [e[0] for e in b.events] == [(L + n) * DT] * 3


def test_only_the_step_it_answers_is_accepted():
    """A genuine CMD(k) answers SYNC(k) of the current step: k + 1 (the forgery of issue 9 item 10), k + 2
    and k - 1 are all refused and counted."""
    cat = Catalog()
    b = PlantBridge(NAMES, cat, DT, 10)
    b.begin(5)
    assert b.accept(cat.encode_command(0, 6, 65.5, -65.5)) == -1  # k + 1: no SYNC(6) has been sent
    assert b.accept(cat.encode_command(1, 7, 1.0, 1.0)) == -1  # k + 2: a corrupted step number
    assert b.accept(cat.encode_command(2, 4, 1.0, 1.0)) == -1  # k - 1: too late
    assert (b.future_commands, b.stale_commands) == (2, 1)
    assert b.accept(cat.encode_command(0, 5, 1.0, 2.0)) == 0  # the genuine one still gets in
    b.settle(5)
    assert list(b.misses) == [0, 1, 1]
    np.testing.assert_allclose(b.u[0], [1.0, 2.0])


def test_events_are_capped_and_counted():
    cat = Catalog()
    b = PlantBridge(NAMES, cat, DT, 1, max_events=4)
    for k in range(20):
        b.begin(k)
        if k % 2:  # every robot back on every other step: a safe stop and a return each time
            for r in range(3):
                b.accept(cat.encode_command(r, k, 1.0, 1.0))
        b.settle(k)
    assert len(b.events) == 4 and b.events_dropped > 0
    assert len(b.events) + b.events_dropped == 2 * b.safe_stops  # each stop, and each return (k odd)


_signed = st.tuples(st.integers(0, 4), st.integers(-3, 3), st.sampled_from([0, 1, -1, 2500, -9999, 10001]).map(
    lambda i: i * 0.002), st.sampled_from(["genuine", "forged", "short"]))


@settings(max_examples=examples(60), deadline=None)
@given(steps=st.lists(st.tuples(st.lists(_signed, max_size=5), st.integers(-1, 2)), min_size=1, max_size=40),
       timeout=st.integers(0, 4), reaction=st.sampled_from(["hold", "zero"]), auth=st.booleans(),
       replay=st.integers(0, 3), max_events=st.sampled_from([3, 10_000]), reset=st.booleans())
def test_the_compiled_bridge_equals_the_oracle_frame_by_frame(steps, timeout, reaction, auth, replay, max_events,
                                                               reset):
    """The compiled bridge and the former Python one (tests/oracles/bridge.py) given the same frames,
    with and without authentication (signed, forged and truncated frames, replays of signed frames
    `replay` steps old), a robot's plant side going off / on the bus (`toggle`), a small event cap,
    the refusals of step 0 forgotten (`reset_counts`, as before the first step): the same return
    value for every frame, voltages, watchdog, conflict state, every counter, the report and the
    event texts."""
    from oracles.bridge import PlantBridge as OracleBridge
    from wmr_cosim.bus.secoc import SecOC

    sec = SecOC(bytes(range(32)), 6) if auth else None
    cat = Catalog(secured=auth)
    kw = dict(conflict=reaction, u_max=20.0, secoc=sec, max_events=max_events)
    b = PlantBridge(NAMES, Catalog(secured=auth), DT, timeout, **kw)
    o = OracleBridge(NAMES, Catalog(secured=auth), DT, timeout, **kw)
    sent: dict[int, list] = {}
    for k, (offers, toggle) in enumerate(steps):
        frames = list(sent.get(k - replay, [])) if (auth and replay) else []
        for r, ds, v, how in offers:
            msg = cat.encode_command(r, max(0, k + ds), v, -v)
            if sec is not None and how == "genuine":
                msg = sec.sign_command(msg)
                sent.setdefault(k, []).append(msg)
            elif how == "short":
                msg.data = msg.data[:-1]
            frames.append(msg)
        if toggle >= 0:
            b.offline[toggle] = not b.offline[toggle]
            o.offline[toggle] = not o.offline[toggle]
        for x in (b, o):
            x.begin(k)
        for m in frames:
            assert b.accept(m) == o.accept(m), (k, m)
        for x in (b, o):
            x.settle(k)
            if reset and k == 0:
                x.reset_counts()
        np.testing.assert_array_equal(b.u, o.u)
        assert list(b.last_cmd_step) == list(o.last_cmd_step) and [bool(v) for v in b.safe] == o.safe
        assert [bool(v) for v in b.offline] == o.offline
        assert [bool(v) for v in b.conflicted] == o.conflicted and list(b.cand_step) == list(o.cand_step)
    assert b.report() == o.report() and b.by_robot() == o.by_robot()
    assert b.commands_applied == o.commands_applied and b.foreign_commands == o.foreign_commands
    assert b.offline_commands == o.offline_commands
    assert b.events == o.events and b.events_dropped == o.events_dropped
    assert b.rejects() == b.cat.rejects.as_dict() == o.cat.rejects.as_dict()
