"""The lockstep clock's direct transport and the buffered candump writer (issue 16, item 1).

The direct transport hands every frame the bus model delivers to its receivers in this process;
the reference transport ("python-can") sends it through python-can's virtual bus as before and
logs with python-can's own `CanutilsLogWriter`. Same scenario, same seed: the two give the same
trace arrays, metrics, final FMU outputs and log text, bit for bit, on the paper scenario and on
a run with every kind of injected fault. The log (the default, gzip) decodes with python-can
and cantools to exactly the frames the bus model delivered.
"""
from __future__ import annotations

import gzip
import json

import can
import cantools
import numpy as np
import pytest
from cantools.logreader import Parser

from wmr_cosim.bus.catalog import DBC_PATH
from wmr_cosim.bus.log import WRITE_FRAMES, CandumpWriter, open_reader
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.run import fit_window, lockstep_metrics
from wmr_cosim.cosim.scenario import load_scenario

from test_checkpoint import COOP, FAULTS


def _run(sc, transport, log, fmu_path):
    """(trace arrays, metrics without wall time, final outputs, delivered frames) of one run."""
    delivered = []
    with Cosimulation(sc, fmu_path=fmu_path, log_path=log, transport=transport) as sim:
        sim.sched.observer = delivered.append
        sim.run()
        metrics = lockstep_metrics(sim)
        for key in ("wall_s", "rtf"):
            metrics.pop(key, None)
        return sim.trace.arrays(), metrics, sim.y.copy(), delivered


def _same(a, b):
    ta, ma, ya, _ = a
    tb, mb, yb, _ = b
    assert ta.keys() == tb.keys()
    for k in ta:
        assert np.array_equal(ta[k], tb[k], equal_nan=True), k
    assert json.dumps(ma, sort_keys=True, default=str) == json.dumps(mb, sort_keys=True, default=str)
    assert np.array_equal(ya, yb)


@pytest.mark.parametrize("faults", [False, True], ids=["paper", "faulted"])
def test_direct_transport_is_bit_identical_to_python_can(tmp_path, fmu_path, faults):
    over = {**FAULTS, "faults.silent": [{"node": "controller:2", "start": 0.2, "stop": 0.35}],
            "faults.babble": {"id": 0x100, "rate_hz": 3000, "start": 0.4, "stop": 0.45}} if faults else {}
    sc = fit_window(load_scenario(COOP).replace_run(duration=0.6)).with_overrides(over)
    ref = _run(sc, "python-can", tmp_path / "ref.log", fmu_path)  # python-can's bus and candump writer
    fast = _run(sc, "direct", tmp_path / "bus.log.gz", fmu_path)  # the defaults
    _same(ref, fast)
    text = (tmp_path / "ref.log").read_bytes()
    assert gzip.decompress((tmp_path / "bus.log.gz").read_bytes()) == text
    if faults:  # the faults did act
        inj = ref[1]["faults"]["injected"]
        assert inj["lost"] and inj["duplicated"] and inj["corrupted"] and inj["babble_frames"]
    # the compressed log holds exactly the frames the bus model delivered (lost ones excepted),
    # as python-can reads it back and as cantools decodes it
    lost = sum(ref[1]["faults"]["injected"]["lost"].values()) if faults else 0
    got = [(m.arbitration_id, bytes(m.data), round(m.timestamp * 1e6)) for m in open_reader(tmp_path / "bus.log.gz")]
    assert len(got) == len(fast[3]) - lost and len(got) > 9 * sc.run.n_steps * 0.9
    if not faults:
        want = [(d[1], bytes(d[5][1].data), round(d[4] / 1e3)) for d in fast[3]]
        assert got == want
    db = cantools.database.load_file(str(DBC_PATH))
    ids = {m.frame_id for m in db.messages}
    n_decoded = 0
    for line in gzip.decompress((tmp_path / "bus.log.gz").read_bytes()).decode().splitlines():
        fr = Parser().parse(line)
        assert fr is not None, line
        if fr.frame_id in ids and not faults:
            db.decode_message(fr.frame_id, fr.data)
            n_decoded += 1
    assert faults or n_decoded == len(got)


MESSAGES = [
    can.Message(timestamp=1.5, arbitration_id=0x10, is_extended_id=False, is_fd=True, bitrate_switch=True,
                data=b"\x01\x02\x03\x04"),
    can.Message(timestamp=1.0, arbitration_id=0x123, is_extended_id=False, data=b"ab", is_rx=False),  # earlier: held
    can.Message(timestamp=None, arbitration_id=0x1234567, is_extended_id=True, data=b"", channel=1),
    can.Message(timestamp=2.0, arbitration_id=0x7, is_extended_id=False, is_remote_frame=True, dlc=3),
    can.Message(timestamp=2.0, arbitration_id=0x7, is_error_frame=True, data=b"\0" * 8, is_fd=True,
                error_state_indicator=True),
    can.Message(timestamp=3.0, arbitration_id=0x7, is_remote_frame=True, is_error_frame=True, is_rx=False),
    can.Message(timestamp=3.25, arbitration_id=0x400, is_extended_id=False, is_fd=True, data=bytes(range(64)),
                channel="can7"),
]


def test_candump_writer_writes_what_python_can_writes(tmp_path):
    """Every kind of frame python-can's writer distinguishes (FD flags, extended, remote, error,
    rx/tx, time stamps held at the first one), across buffer writes and gzip members. Frames with
    a channel of their own are on the log's channel here (CandumpWriter's one difference: a
    real-time plant's received frames name the handle they came through): python-can's writer is
    given them without it."""
    import copy
    msgs = MESSAGES * (WRITE_FRAMES // len(MESSAGES) + 2)  # more than one buffer
    ref = can.CanutilsLogWriter(str(tmp_path / "ref.log"), channel="vcan0")
    plain = CandumpWriter(tmp_path / "a.log", "vcan0")
    packed = CandumpWriter(tmp_path / "a.log.gz", "vcan0", compresslevel=6)
    for i, m in enumerate(msgs):
        bare = copy.copy(m)
        bare.channel = None
        ref.on_message_received(bare)
        for w in (plain, packed):
            w.on_message_received(m)
        if i == 5:
            packed.file.flush()  # a checkpoint: a complete gzip member ends here
    for w in (ref, plain, packed):
        w.stop()
    want = (tmp_path / "ref.log").read_bytes()
    assert (tmp_path / "a.log").read_bytes() == want
    assert any(m.channel is not None for m in MESSAGES)  # (the case is in the test)
    assert {ln.split()[1] for ln in want.decode().splitlines()} == {"vcan0"}
    raw = (tmp_path / "a.log.gz").read_bytes()
    assert gzip.decompress(raw) == want and raw.count(b"\x1f\x8b\x08\x00\x00\x00\x00\x00") >= 3  # several members
    a = [(m.arbitration_id, bytes(m.data), m.is_fd, m.is_remote_frame) for m in can.LogReader(str(tmp_path / "a.log.gz"))]
    b = [(m.arbitration_id, bytes(m.data), m.is_fd, m.is_remote_frame) for m in can.LogReader(str(tmp_path / "ref.log"))]
    assert a == b and len(a) == len(msgs)
