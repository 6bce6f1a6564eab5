"""Anything a bus can carry reaches the real-time plant side without harm.

A python-can bus (the relay, SocketCAN) can deliver frames of any ID, length (python-can
does not check FD lengths: 65+ bytes pass through the relay), flags and content. Each
must be counted, never raise, never move a robot: the plant side's receive path is
`WallClock.on_frame`, fed here directly with every kind of frame (hypothesis) and with the
cases seen to crash earlier versions (a 65-byte frame; weight and heartbeat frames of a
robot the scenario does not have).
"""
from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.cosim.hil.realtime import PlantLoop
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
CAT = Catalog()


class _NullBus:
    def send(self, msg, timeout=None):
        pass

    def recv(self, timeout=None):
        return None

    def fileno(self):
        raise NotImplementedError

    def shutdown(self):
        pass


@pytest.fixture
def clock():
    sc = fit_window(load_scenario(ROOT / "scenarios" / "paper-cooperative.toml").replace_run(duration=0.1))
    loop = PlantLoop(sc.with_overrides({"run.realtime": True}), _NullBus())
    yield loop.clock
    loop.close()


def _frame(fid, data, *, fd=True, ext=False, rtr=False, err=False):
    return can.Message(arbitration_id=fid, data=bytes(data), is_fd=fd, is_extended_id=ext, is_remote_frame=rtr,
                       is_error_frame=err, dlc=len(data), check=False)


def test_the_frames_that_used_to_crash_the_plant_are_counted(clock):
    b = clock.s.bridge
    before = clock.s.cat.rejects.total
    clock.on_frame(_frame(CAT.frame_id("command", 0), b"\x01" * 65))  # longer than any CAN FD frame
    clock.on_frame(_frame(CAT.frame_id("weight", 9), b"\x00" * 64))  # robot 10: not in this scenario
    clock.on_frame(_frame(CAT.frame_id("heartbeat", 9), b"\x00" * 8))
    assert clock.s.cat.rejects.total - before == 3
    assert np.all(b.u == 0.0) and np.all(b.last_cmd_step == -1)


@settings(deadline=None)
@given(frames=st.lists(st.tuples(st.integers(0, 0x1FFFFFFF), st.binary(min_size=0, max_size=96), st.booleans(),
                                 st.booleans(), st.booleans()), min_size=1, max_size=30))
def test_random_frames_never_raise_and_never_move_a_robot_unless_valid(frames):
    sc = fit_window(load_scenario(ROOT / "scenarios" / "paper-cooperative.toml").replace_run(duration=0.1))
    loop = PlantLoop(sc.with_overrides({"run.realtime": True}), _NullBus())
    try:
        clock = loop.clock
        b = clock.s.bridge
        b.begin(0)
        for fid, data, fd, ext, rtr in frames:
            fid = fid if ext else fid & 0x7FF
            m = _frame(fid, data, fd=fd, ext=ext, rtr=rtr)
            fr = Catalog().decode(m)  # an independent decoder says whether this is a valid command
            valid = (fr is not None and fr.kind == "command" and fr.robot < 3 and len(data) <= 64
                     and 0 <= int(fr.fields["step"]) <= 1)
            last = b.last_cmd_step.copy()
            clock.on_frame(m)
            moved = not np.array_equal(last, b.last_cmd_step)
            assert not moved or valid
    finally:
        loop.close()
