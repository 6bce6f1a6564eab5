"""CAN logs: FD frames round-trip through .log/.asc/.blf; cantools decodes our candump log."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wmr_cosim.bus.catalog import DBC_PATH, Catalog
from wmr_cosim.bus.log import SUFFIXES, open_logger, open_reader
from oracles.weights import WeightSender

ROOT = Path(__file__).resolve().parents[1]
CAT = Catalog()
T0 = 1_800_000_000.0  # real epoch timestamps (what a run writes)


def _frames():
    msgs = [CAT.encode_sync(41, T0)]
    msgs.append(CAT.encode_sensor(0, 41, [0.8, -0.25, 1.5707963, 0.9, -0.4, 17.0, 19.0, 2.5, -1.5], T0 + 1e-4))
    msgs.append(CAT.encode_command(0, 41, 10.5, -3.25, T0 + 2e-4))
    msgs.append(CAT.encode_heartbeat(2, 41, "running", 3, T0 + 3e-4))
    w = WeightSender(1, (2160, 2), "float16", catalog=CAT).encode(np.linspace(-2, 2, 4320).reshape(2160, 2), T0 + 4e-4)
    msgs += w[:3]
    return msgs


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_fd_frames_round_trip(tmp_path, suffix):
    path = tmp_path / f"run{suffix}"
    msgs = _frames()
    log = open_logger(path)
    for m in msgs:
        log(m)
    log.stop()
    back = list(open_reader(path))
    assert len(back) == len(msgs)
    for a, b in zip(msgs, back):
        assert (b.arbitration_id, b.is_fd, b.bitrate_switch, b.is_extended_id) == (a.arbitration_id, True, True, False)
        assert bytes(b.data) == bytes(a.data)
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-6)
        assert CAT.decode(b) == CAT.decode(a)


@pytest.mark.parametrize("name", ["run.csv", "run.trc", "run.db", "run"])
def test_formats_that_lose_fd_are_refused(tmp_path, name):
    with pytest.raises(ValueError, match="unsupported CAN log suffix"):
        open_logger(tmp_path / name)


def test_cantools_decodes_our_candump_log(tmp_path):
    path = tmp_path / "bus.log"
    log = open_logger(path)
    for m in _frames():
        log(m)
    log.stop()
    with path.open() as f:
        out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                             stdin=f, capture_output=True, text=True, check=True, cwd=ROOT).stdout
    lines = out.splitlines()
    assert len(lines) == 7 and all(" :: " in ln for ln in lines), out
    assert "SYNC(step: 41)" in lines[0]
    m = re.search(r"SENS_00\(x: ([-\d.]+) m, y: ([-\d.]+) m, theta: ([-\d.]+) rad", lines[1])
    assert m and float(m.group(1)) == pytest.approx(0.8) and float(m.group(2)) == pytest.approx(-0.25)
    assert float(m.group(3)) == pytest.approx(1.5707963, abs=1e-6)
    assert "CMD_00(u_R: 10.5 V, u_L: -3.25 V, step: 41)" in lines[2]
    assert "HB_02(state: running, rejects: 3, step: 41)" in lines[3]
    assert "WSEG_01(seq: 0, index: 0, count: 147," in lines[4]
    assert "WSEG_01(seq: 0, index: 2, count: 147," in lines[6]


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_every_frame_is_on_the_logs_channel_whatever_handle_it_came_through(tmp_path, suffix):
    """A real-time plant logs frames received through its bus handle, whose msg.channel names the
    handle (``shm://NAME``): an shm name ending in 24934661 overflowed MF4's 8-bit channel field and
    lost the run. Every format puts every frame on the log's own channel (`channel_number`), as the
    candump log does: read back, the frames are the ones written, on that channel."""
    from wmr_cosim.bus.log import channel_number

    path = tmp_path / f"run{suffix}"
    msgs = _frames()
    for m, ch in zip(msgs, ["shm://paper-cooperative-24934661", "shm://x-7", "can0", None, "remote", "wmr", "vcan9"]):
        m.channel = ch
    log = open_logger(path, "vcan0-local-3")
    for m in msgs:
        log(m)
    log.stop()
    back = list(open_reader(path))
    assert [(b.arbitration_id, bytes(b.data)) for b in back] == [(m.arbitration_id, bytes(m.data)) for m in msgs]
    want = "vcan0-local-3" if suffix in (".log", ".log.gz") else channel_number("vcan0-local-3")
    assert channel_number("vcan0-local-3") == 3 and {b.channel for b in back} == {want}


@pytest.mark.parametrize("name, n", [("vcan0", 0), ("can1", 1), ("vcan0-local-32", 32), ("vcan0-shared", 0),
                                     (None, 0), ("x-24934661", 0), ("can255", 255), ("can256", 0)])
def test_channel_numbers_follow_python_can_within_the_formats_range(name, n):
    from wmr_cosim.bus.log import channel_number

    assert channel_number(name) == n
