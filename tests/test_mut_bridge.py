"""PlantBridge: what the reference-rule test of test_bridge.py does not pin (from mutation testing).

Every expectation is stated from docs/design.md ("The acceptance window and the watchdog") and
the bridge's docstring, and computed by hand here: which counter a refused frame lands in, the
reset before the first step, the plant-side report (metrics.json faults.plant), the event texts
and times, the default event cap, and a checkpoint round trip of every counter.

The bridge is the compiled one (`cosim.step.bridge`) through its Python view `PlantBridge` (what
the real-time plant side calls; the lockstep chunk calls the same compiled functions). Its
`safe` / `offline` are uint8 columns of the compiled state (`_flags` below reads them as
booleans), its catalog rejects are counted in the state (`rejects()`, what metrics.json reads)
as well as in the catalog it was given, and its events live in a compiled buffer (`E`) that the
fault manipulator writes into too.
"""
from __future__ import annotations

import can
import numpy as np
import pytest
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.cosim.step.bridge import PlantBridge

DT = 0.002
NAMES = ["robot1", "robot2", "robot3"]


def _flags(a) -> list[bool]:
    return [bool(v) for v in a]


def _bridge(timeout: int = 10, **kw) -> tuple[PlantBridge, Catalog]:
    cat = Catalog()
    return PlantBridge(NAMES, cat, DT, timeout, **kw), cat


def test_each_refusal_lands_in_its_own_counter():
    b, cat = _bridge()
    b.begin(4)
    # a robot of the scenario, in the window: applied, the voltages as sent (the DBC's resolution)
    assert b.accept(cat.encode_command(1, 4, 3.5, -2.25)) == 1
    np.testing.assert_allclose(b.u[1], [3.5, -2.25], atol=2e-3)
    assert list(b.last_cmd_step) == [-1, 4, -1]
    # robot 4 (index 3) is not in this 3-robot scenario: a foreign command, nothing else counted
    assert b.accept(cat.encode_command(3, 4, 1.0, 1.0)) == -1
    assert b.accept(cat.encode_command(5, 4, 1.0, 1.0)) == -1
    assert b.foreign_commands == 2
    assert cat.rejects["unknown_id"] == 0
    # an ID the catalog does not know: the catalog's unknown_id, not a foreign command
    assert b.accept(can.Message(arbitration_id=0x7FF, is_extended_id=False, is_fd=True, data=bytes(8))) == -1
    assert cat.rejects["unknown_id"] == 1 and b.foreign_commands == 2
    # weights, heartbeats, sync, sensors: not for the plant side, not counted anywhere
    for kind in ("weight", "heartbeat", "sensor"):
        fid = cat.frame_id(kind, 0)
        assert b.accept(can.Message(arbitration_id=fid, is_extended_id=False, is_fd=True,
                                    data=bytes(cat.length(kind)))) == -1
    assert b.accept(cat.encode_sync(4)) == -1
    assert b.foreign_commands == 2 and cat.rejects["unknown_id"] == 1
    # the same frame again: a duplicate (robot2); an older step: stale; two ahead: future
    assert b.accept(cat.encode_command(1, 4, 3.5, -2.25)) == -1
    assert b.accept(cat.encode_command(0, 3, 9.0, 9.0)) == -1
    assert b.accept(cat.encode_command(2, 6, 9.0, 9.0)) == -1
    assert list(b.duplicate) == [0, 1, 0] and list(b.stale) == [1, 0, 0] and list(b.future) == [0, 0, 1]
    assert (b.duplicate_commands, b.stale_commands, b.future_commands) == (1, 1, 1)
    np.testing.assert_allclose(b.u[1], [3.5, -2.25], atol=2e-3)  # refused frames change nothing
    np.testing.assert_array_equal(b.u[[0, 2]], 0.0)
    b.settle(4)
    assert b.commands_applied == 1 and list(b.misses) == [1, 0, 1] and b.deadline_misses == 2


def test_a_stale_command_is_stale_even_if_it_is_also_a_duplicate():
    """Rule order: 'not the current step' is checked before 'the same frame again'."""
    b, cat = _bridge()
    b.begin(2)
    assert b.accept(cat.encode_command(0, 2, 1.0, 1.0)) == 0
    b.settle(2)
    b.begin(3)
    assert b.accept(cat.encode_command(0, 2, 1.0, 1.0)) == -1  # step 2 < 3, and the frame applied at 2
    assert (b.stale_commands, b.duplicate_commands) == (1, 0)
    # a step ahead is future; the current step after it is still applied (the future one changed nothing)
    assert b.accept(cat.encode_command(1, 4, 1.0, 1.0)) == -1
    assert b.accept(cat.encode_command(1, 3, 1.0, 1.0)) == 1
    assert (b.stale_commands, b.duplicate_commands, b.future_commands) == (1, 0, 1)


def test_offline_plant_side_refuses_before_the_window_rules():
    b, cat = _bridge()
    b.begin(5)
    b.offline[2] = True
    for s in (3, 5, 6, 9):  # stale, current, next, future: all counted as offline only
        assert b.accept(cat.encode_command(2, s, 1.0, 1.0)) == -1
    assert b.offline_commands == 4
    assert (b.stale_commands, b.duplicate_commands, b.future_commands) == (0, 0, 0)
    assert b.last_cmd_step[2] == -1
    # an undecodable frame of an offline robot is the catalog's, not an offline command
    bad = cat.encode_command(2, 5, 1.0, 1.0)
    bad.data = bad.data[:-1]
    assert b.accept(bad) == -1 and b.offline_commands == 4 and cat.rejects["wrong_length"] == 1
    # other robots are unaffected; back online, accepted again
    assert b.accept(cat.encode_command(0, 5, 1.0, 1.0)) == 0
    b.offline[2] = False
    assert b.accept(cat.encode_command(2, 5, 1.0, 1.0)) == 2 and b.offline_commands == 4


def test_reset_counts_forgets_refusals_but_keeps_what_was_applied():
    b, cat = _bridge()
    b.begin(0)
    b.accept(cat.encode_command(0, 0, 1.0, 1.0))
    b.accept(cat.encode_command(0, 0, 1.0, 1.0))      # duplicate
    b.accept(cat.encode_command(1, 5, 1.0, 1.0))      # future
    b.accept(cat.encode_command(3, 0, 1.0, 1.0))      # foreign
    b.begin(1)
    b.accept(cat.encode_command(2, 0, 1.0, 1.0))      # stale
    b.offline[2] = True
    b.accept(cat.encode_command(2, 1, 1.0, 1.0))      # offline
    assert (b.duplicate_commands, b.future_commands, b.foreign_commands, b.stale_commands) == (1, 1, 1, 1)
    b.reset_counts()
    for name in ("duplicate", "future", "stale", "misses"):
        assert list(getattr(b, name)) == [0, 0, 0], name
    assert b.foreign_commands == 0
    # what was applied stays applied (a command seen before the first step is still held)
    assert b.last_cmd_step[0] == 0 and b.u[0, 0] == pytest.approx(1.0, abs=2e-3)


def test_report_is_the_plant_side_section_of_metrics():
    b, cat = _bridge(timeout=3)
    # robot1: commands for steps 0..1 then silence; robot2 always; robot3 never
    for k in range(6):
        b.begin(k)
        if k < 2:
            b.accept(cat.encode_command(0, k, 1.0, 1.0))
        b.accept(cat.encode_command(1, k, 1.0, 1.0))
        if k == 2:
            b.accept(cat.encode_command(1, k, 1.0, 1.0))  # a duplicate
            b.accept(cat.encode_command(1, k + 3, 1.0, 1.0))  # future
            b.accept(cat.encode_command(0, 0, 1.0, 1.0))  # stale
            b.accept(cat.encode_command(4, k, 1.0, 1.0))  # foreign
        b.settle(k)
    # misses: robot1 at 2,3,4,5 (4), robot3 at 0..5 (6); timeout 3 steps:
    # robot3 (last -1): k - (-1) >= 3 first at k = 2 -> 0 V at 2,3,4,5 (4 steps)
    # robot1 (last 1): k - 1 >= 3 first at k = 4 -> 0 V at 4,5 (2 steps)
    assert b.report() == {"deadline_misses": 10, "safe_stops": 2, "zero_voltage_steps": 6,
                          "stale_commands": 1, "duplicate_commands": 1, "future_commands": 1,
                          "foreign_commands": 1, "offline_commands": 0,
                          "command_timeout_s": pytest.approx(3 * DT)}
    assert b.commands_applied == 2 + 6
    # the future command (an event per episode), robot3's safe stop, robot1's
    assert [(round(t / DT), lv) for t, _, lv in b.events] == [(2, "WARN"), (2, "WARN"), (4, "WARN")]
    assert "robot2: command for step 5 during step 2: refused (future)" == b.events[0][1]


def test_event_texts_name_the_robot_the_timeout_and_the_return():
    b, cat = _bridge(timeout=10)
    for k in range(14):
        b.begin(k)
        if k in (0, 12):
            b.accept(cat.encode_command(2, k, 1.0, 1.0))
        b.settle(k)
    # robots 1, 2 (never a command): 0 V from step 9 (k - (-1) >= 10); robot 3: from step 10, back at 12
    assert b.events == [(pytest.approx(9 * DT), "robot1: no valid command for 20 ms: 0 V (safe stop)", "WARN"),
                        (pytest.approx(9 * DT), "robot2: no valid command for 20 ms: 0 V (safe stop)", "WARN"),
                        (pytest.approx(10 * DT), "robot3: no valid command for 20 ms: 0 V (safe stop)", "WARN"),
                        (pytest.approx(12 * DT), "robot3: valid command again: leaving the safe stop", "INFO")]
    assert _flags(b.safe) == [True, True, False]
    assert b.zero_voltage_steps == 5 + 5 + 2  # steps 9..13 twice, 10..11


def test_timeout_zero_never_stops_and_keeps_the_held_command():
    b, cat = _bridge(timeout=0)
    b.begin(0)
    b.accept(cat.encode_command(0, 0, 4.0, -4.0))
    b.settle(0)
    for k in range(1, 50):
        b.begin(k)
        b.settle(k)
    assert b.safe_stops == 0 and b.zero_voltage_steps == 0 and b.events == []
    np.testing.assert_allclose(b.u[0], [4.0, -4.0], atol=2e-3)
    assert b.deadline_misses == 49 + 50 + 50


def test_the_default_event_cap_is_ten_thousand():
    """The default cap (MAX_EVENTS, the same as a node's) keeps the first 10 000 events."""
    b, _ = _bridge()
    for i in range(10_002):
        b.event(i * DT, f"e{i}")
    assert len(b.events) == 10_000 and b.events_dropped == 2
    assert b.events[-1][1] == "e9999" and b.events[0] == (0.0, "e0", "WARN")


def test_state_round_trip_restores_every_counter_and_the_watchdog():
    b, cat = _bridge(timeout=2)
    for k in range(7):
        b.begin(k)
        if k in (0, 1, 5):
            b.accept(cat.encode_command(0, k, 2.0, -1.0))
        b.accept(cat.encode_command(1, k + 2, 1.0, 1.0))   # future
        b.accept(cat.encode_command(2, max(k - 1, 0), 1.0, 1.0))  # stale from k = 1
        b.accept(cat.encode_command(3, k, 1.0, 1.0))   # foreign
        b.accept(can.Message(arbitration_id=0x7FF, is_extended_id=False, is_fd=True, data=bytes(8)))
        if k == 3:
            b.offline[1] = True
            b.accept(cat.encode_command(1, k, 1.0, 1.0))
        b.settle(k)
    st = b.state()
    c = PlantBridge(NAMES, Catalog(), DT, 2)
    c.load_state(st)
    assert c.k == 6
    np.testing.assert_array_equal(c.u, b.u)
    assert list(c.last_cmd_step) == list(b.last_cmd_step) == [5, -1, 0]
    assert _flags(c.safe) == _flags(b.safe) and _flags(c.offline) == [False, True, False]
    assert c.events == b.events and len(c.events) > 0 and c.events_dropped == b.events_dropped
    at_checkpoint = c.events
    for name in ("commands_applied", "foreign_commands", "offline_commands", "safe_stops", "zero_voltage_steps"):
        assert getattr(c, name) == getattr(b, name) > 0, name
    for name in ("misses", "stale", "future"):
        assert list(getattr(c, name)) == list(getattr(b, name)) and getattr(c, name).sum() > 0, name
    assert b.cat.rejects.counts == {"unknown_id": 7} == b.rejects()  # the catalog's counter and the state's
    assert c.rejects() == {"unknown_id": 7}  # restored from the state (metrics.json's plant rejects)
    assert c.report() == b.report()
    # the restored bridge goes on like the original: both get the same frames
    for x in (b, c):
        x.begin(7)
        x.accept(x.cat.encode_command(1, 7, 1.0, 1.0))
        x.settle(7)
    assert c.report() == b.report() and _flags(c.safe) == _flags(b.safe)
    # load_state restores the event buffer in place (the fault manipulator writes into the same one)
    E = c.E
    c.load_state(st)
    assert c.E is E and c.events == at_checkpoint and int(E.n[0]) == st["events"]["n"] == len(at_checkpoint)


def test_a_new_bridge_is_at_step_zero():
    """Before the first begin(k) the current step is 0: only commands for step 0 are accepted."""
    b, cat = _bridge()
    c = PlantBridge(NAMES, Catalog(), DT, 10)
    c.begin(9)
    c.load_state(b.state())  # the step is part of the state
    assert b.k == 0 and c.k == 0
    assert b.accept(cat.encode_command(0, 1, 1.0, 1.0)) == -1 and b.future_commands == 1  # k + 1
    assert b.accept(cat.encode_command(1, 0, 1.0, 1.0)) == 1  # k
    assert b.accept(cat.encode_command(2, 2, 1.0, 1.0)) == -1 and b.future_commands == 2  # k + 2


def test_the_safe_stop_event_gives_the_timeout_in_whole_milliseconds():
    for steps, dt, text in [(1000, 0.002, "2000 ms"), (3, 0.0005, "2 ms"), (7, 0.001, "7 ms")]:
        cat = Catalog()
        b = PlantBridge(["r"], cat, dt, steps)
        for k in range(steps):
            b.begin(k)
            b.settle(k)
        assert b.events == [(pytest.approx((steps - 1) * dt), f"r: no valid command for {text}: 0 V (safe stop)",
                             "WARN")], steps


def test_max_events_is_keyword_only():
    with pytest.raises(TypeError):
        PlantBridge(NAMES, Catalog(), DT, 10, 4)
    assert PlantBridge(NAMES, Catalog(), DT, 10, max_events=4).max_events == 4
