"""WMRCanBus with example Network FMUs inside an fmu-manipulation-toolbox FMI 3 container, run by fmpy.

Issue 25's acceptance check: the Bus Simulation FMU, in a container run by fmpy, delivers a fixed
set of frames at the times bus/timing.py computes. Independent expectation: `BusScheduler` for the
same frames at the same send times; the container's own outputs say that every delivery instant
was an event of the container (LateEvents 0) at which it read the bus's Tx_Data (Undelivered 0).

fmu-manipulation-toolbox 2.0 (the version the package index serves) passes a clocked Binary only
from an FMU later in its FMU list to an earlier one: measured with two WMRCanNodes connected
directly, b -> a arrives and a -> b never does, in parallel, sequential and multi-threaded mode; its
own demo's reference log shows the same (the nodes never get an Rx buffer). With the bus first in
the list the nodes' frames reach the bus, but the bus's frames never reach the nodes' Rx_Data:
that half is the strict xfail below, which turns into XPASS the day the container is fixed.
The 2.0 container has no event mode of its own (hasEventMode="false"), so fmpy runs it with
``use_event_mode=False`` (with True, fmpy's fmi3EnterStepMode is refused).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from oracles.timing import BusScheduler
from wmr_cosim.lsbus_fmus.build import DEFAULT_BUILD_DIR, NodeFrame, build_bus, build_node, container_json

pytest.importorskip("fmu_manipulation_toolbox")

NOM, DAT = 1_000_000, 5_000_000
STEP = 100_000  # container step [ns]; triggered nodes send at its multiples
SCHEDULE = {  # node -> frames (CAN FD, BRS, 11-bit: BusScheduler's frames)
    "n1": [NodeFrame(200_000, 0x100, bytes(8)), NodeFrame(200_000, 0x120, bytes(range(64))),
           NodeFrame(900_000, 0x101, b"\x11" * 16)],
    "n2": [NodeFrame(200_000, 0x080, b"\x22" * 12), NodeFrame(500_000, 0x300, b"\x33" * 32),
           NodeFrame(900_000, 0x050, b"\x44" * 48)],
    "n3": [NodeFrame(500_000, 0x2FF, b"\x55" * 8), NodeFrame(1_300_000, 0x010, b"")],
}


def _expected():
    s = BusScheduler(STEP, NOM, DAT, brs=True, fd=True, kinds={})
    seen = []
    s.observer = seen.append
    sent = sorted((f.t_ns, i, f.id, len(f.data), name) for i, name in enumerate(SCHEDULE) for f in SCHEDULE[name])
    for t, _, fid, n, name in sent:
        s.enqueue(fid, n, t, item=name)
    while s.pending():
        s.advance()
    return [(fid, start, done, name) for _, fid, _, start, done, name in seen]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("container")
    cfg = [(1, NOM), (2, DAT)]
    fmus = [build_bus(DEFAULT_BUILD_DIR, 3, "triggered")] + [build_node(DEFAULT_BUILD_DIR, n, f, cfg)
                                                                for n, f in SCHEDULE.items()]
    for p in fmus:
        shutil.copy2(p, d / p.name)
    (d / "sys.json").write_text(json.dumps(container_json(fmus[0].name, [f"{n}.fmu" for n in SCHEDULE],
                                                          name="sys.fmu", step_size=STEP * 1e-9)))
    tool = Path(sys.executable).with_name("fmucontainer")
    res = subprocess.run([str(tool), "-container", "sys.json", "-fmi", "3"], cwd=d, capture_output=True, text=True,
                         timeout=120)
    assert (d / "sys.fmu").is_file(), res.stdout + res.stderr

    from fmpy import simulate_fmu

    lines = []

    def log(*args):
        msg = args[-1]
        lines.append(msg.decode() if isinstance(msg, bytes) else msg)

    result = simulate_fmu(str(d / "sys.fmu"), step_size=STEP * 1e-9, stop_time=0.002, output_interval=1e-3,
                          use_event_mode=False, logger=log, debug_logging=True, validate=False)
    recs = []
    for line in lines:
        who, _, text = line.partition(": ")
        head, *pairs = text.split(" ")
        if head in ("frame", "rx", "tx") and pairs and "=" in pairs[0]:
            rec = {"fmu": who.removesuffix(".fmu"), "what": head}
            rec.update(p.split("=", 1) for p in pairs)
            recs.append(rec)
    return result, recs, lines


def test_the_bus_in_the_container_delivers_at_the_times_of_bus_timing(run):
    result, recs, lines = run
    got = [(int(r["id"], 16), int(r["start_ns"]), int(r["t_ns"]), r["from"]) for r in recs if r["what"] == "frame"]
    exp = _expected()
    names = {n: f"Node{i + 1}" for i, n in enumerate(SCHEDULE)}
    assert got == [(fid, start, done, names[n]) for fid, start, done, n in exp]
    assert len(got) == sum(len(f) for f in SCHEDULE.values())
    # the frames left the nodes at their scheduled times
    sent = sorted((int(r["t_ns"]), r["fmu"], int(r["id"], 16)) for r in recs if r["what"] == "tx")
    assert sent == sorted((f.t_ns, n, f.id) for n, fr in SCHEDULE.items() for f in fr)
    last = result[-1]
    assert last["FramesDelivered"] == len(got) and last["LateEvents"] == 0 and last["Undelivered"] == 0
    assert not [m for m in lines if "passed the bus event" in m or "were not read" in m]


@pytest.mark.xfail(strict=True, reason="fmu-manipulation-toolbox 2.0 passes clocked Binaries only from later to "
                   "earlier FMUs of its list: the bus's Tx_Data never reaches the nodes' Rx_Data")
def test_the_nodes_in_the_container_receive_every_frame_and_confirm(run):
    _, recs, _ = run
    rx = sorted((r["fmu"], int(r["t_ns"]), r["op"], int(r["id"], 16)) for r in recs if r["what"] == "rx")
    want = sorted((n, done, "confirm" if n == sender else "frame", fid)
                  for fid, _, done, sender in _expected() for n in SCHEDULE)
    assert rx == want
