"""The DBCs' tool attributes (issue "CAN tooling"): senders, receivers, cycle times, send types.

Both catalogs (bus/wmr.dbc, bus/wmr_secoc.dbc) load strictly in cantools and are exactly what
bus/gen_dbc.py writes; every message names its sender and receivers as the design has them
(written here: who decodes which frame in bus/ and cosim/); GenMsgCycleTime is the period of
the cyclic frames, computed here from the scenario defaults (RunConfig.dt for SYNC, CMD, SENS;
BusConfig.heartbeat_period for HB); WSEG, HELLO and END are Spontaneous without a cycle time; and
`python -m cantools dump` shows them; canmatrix (asammdf's DBC reader) reads the same. That the layouts did not change with the attributes is
the design table of test_bus_catalog.py and the codecs' tests (cantools = Catalog = compiled).
"""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from wmr_cosim.bus import gen_dbc
from wmr_cosim.bus.catalog import DBC_PATH, SECURED_DBC_PATH
from wmr_cosim.bus.config import BusConfig
from wmr_cosim.cosim.scenario import RunConfig

ROOT = Path(__file__).resolve().parents[1]
PATHS = {False: DBC_PATH, True: SECURED_DBC_PATH}
ROBOTS = [f"R{k:02d}" for k in range(32)]
DT_MS = round(RunConfig().dt * 1000)  # 2
HB_MS = round(BusConfig().heartbeat_period * 1000)  # 100


def _design(name: str):
    """(senders, receivers, cycle time in ms or None, send type) of a message, from the design."""
    kind, _, num = name.partition("_")
    k = int(num) if num else None
    me = None if k is None else f"R{k:02d}"
    return {
        "SYNC": (["MASTER"], set(ROBOTS), DT_MS, "Cyclic"),
        "CMD": ([me], {"MASTER"}, DT_MS, "Cyclic"),
        "SENS": (["MASTER"], {me}, DT_MS, "Cyclic"),
        "WSEG": ([me], {"MASTER"} | set(ROBOTS) - {me}, None, "Spontaneous"),
        "HB": ([me], {"MASTER"}, HB_MS, "Cyclic"),
        "HELLO": ((["MASTER"], set(ROBOTS)) if k is None else ([me], {"MASTER"})) + (None, "Spontaneous"),
        "END": (["MASTER"], set(ROBOTS), None, "Spontaneous"),
    }[kind]


@pytest.mark.parametrize("secured", [False, True], ids=["wmr", "secoc"])
def test_committed_dbc_is_the_generators_output(secured):
    assert PATHS[secured].read_text() == gen_dbc.dbc_text(secured=secured)


@pytest.mark.parametrize("secured", [False, True], ids=["wmr", "secoc"])
def test_senders_receivers_cycle_times_and_send_types(secured):
    db = cantools.database.load_file(str(PATHS[secured]), strict=True)
    assert (DT_MS, HB_MS) == (2, 100)
    assert [n.name for n in db.nodes] == ["MASTER"] + ROBOTS and all(n.comment for n in db.nodes)
    assert len(db.messages) == 163
    for m in db.messages:
        senders, receivers, cycle, send_type = _design(m.name)
        assert m.senders == senders, m.name
        assert m.receivers == receivers and all(set(s.receivers) == receivers for s in m.signals), m.name
        assert m.cycle_time == cycle and m.send_type == send_type, (m.name, m.cycle_time, m.send_type)
        assert ("Not cyclic (GenMsgSendType Spontaneous)" in m.comment) == (cycle is None), m.name  # says why
    defs = db.dbc.attribute_definitions
    assert (defs["GenMsgCycleTime"].type_name, defs["GenMsgCycleTime"].minimum, defs["GenMsgCycleTime"].maximum,
            defs["GenMsgCycleTime"].default_value) == ("INT", 0, 65535, 0)
    assert defs["GenMsgSendType"].choices == ["Cyclic", "Spontaneous"]
    (comment,) = [line for line in PATHS[secured].read_text().splitlines() if line.startswith('CM_ "')]
    assert "written for the default dt = 2 ms (a scenario's run.dt governs)" in comment  # the database comment


@pytest.mark.parametrize("secured", [False, True], ids=["wmr", "secoc"])
def test_cantools_dump_shows_cycle_times_and_senders(secured):
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(PATHS[secured])],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    blocks = re.findall(r"Name:\s+(\S+)\n(.*?)(?=\n  Name:|\Z)", out, flags=re.S)
    assert len(blocks) == 163
    for name, body in blocks:
        senders, _, cycle, _ = _design(name)
        got = re.search(r"Cycle time:\s+(\d+) ms", body)
        assert (int(got.group(1)) if got else None) == cycle, name
        assert re.search(r"Senders:\s+(\S+)", body).group(1) == senders[0], name


@pytest.mark.parametrize("secured", [False, True], ids=["wmr", "secoc"])
def test_canmatrix_reads_the_same_tool_attributes(secured):
    """A second DBC reader (canmatrix, the one asammdf decodes bus logs with) sees the same senders,
    receivers, cycle times (0 = not cyclic) and send types as cantools and the design."""
    formats = pytest.importorskip("canmatrix.formats")
    db = formats.loadp(str(PATHS[secured]))[""]
    assert len(db.frames) == 163
    for f in db.frames:
        senders, receivers, cycle, send_type = _design(f.name)
        assert f.transmitters == senders and set(f.receivers) == receivers, f.name
        assert f.cycle_time == (cycle or 0) and f.attribute("GenMsgSendType", db) == send_type, \
            (f.name, f.cycle_time, f.attribute("GenMsgSendType", db))
