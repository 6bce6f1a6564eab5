"""The compiled lockstep co-simulation (`cosim.step.lockstep.Cosimulation`) against the Python
one it replaced (`oracles.engine.Cosimulation`, kept under tests/oracles as the readable twin).

Same scenario, same seed: the two give, bit for bit, the same bus log (text and gzip bytes,
every bus's for `bus.topology = "local"`), trace arrays, weights, FMU outputs, node counters, weight-exchange
logs, rejects, bridge report, events, fault report and bus statistics. The runs are short
(0.3-0.6 s) but cover what takes a different path through the step: the paper's cooperative
and decentralized learning, beta frozen, reused knowledge (static learning), the 32-robot ring
on local buses, every weight encoding, erasure parity, SecOC authentication, and every kind of
injected fault in one run. The bus log of a compiled run decodes, with python-can and cantools,
to exactly the frames the modelled bus delivered (`Cosimulation.tap`).
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cantools.logreader import Parser

from oracles.engine import Cosimulation as Oracle
from wmr_cosim.bus.catalog import DBC_PATH
from wmr_cosim.bus.log import WRITE_FRAMES, CandumpWriter, open_reader
from wmr_cosim.bus.logtime import LOG_EPOCH
from wmr_cosim.bus.topology import log_names
from wmr_cosim.controller import save_knowledge
from wmr_cosim.cosim.run import fit_window, knowledge_of
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.step.lockstep import Cosimulation

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "scenarios"
COOP = SCEN / "paper-cooperative.toml"
KEY_HEX = "00112233445566778899aabbccddeeff0123456789abcdeffedcba9876543210"
EPOCH_US = LOG_EPOCH * 10**6  # the logs' stamps are epoch + t (bus.logtime); python-can reads them to the microsecond

# every kind of injected fault, inside a 0.6 s run (cosim.faults.FaultConfig; robots 1-based)
EVERY_FAULT = {
    "faults.loss.sensor": 0.05, "faults.loss.command": 0.05, "faults.loss.weight": 0.1, "faults.loss.heartbeat": 0.1,
    "faults.loss.sync": 0.01, "faults.delay_steps.heartbeat": 1, "faults.delay_random_steps.weight": 2,
    "faults.delay_random_steps.command": 1, "faults.duplicate.weight": 0.05, "faults.duplicate.command": 0.05,
    "faults.reorder.weight": 0.05, "faults.reorder.sensor": 0.02, "faults.bitflip.weight": 0.01,
    "faults.bitflip.command": 0.01, "faults.bitflip.sensor": 0.01, "faults.weight_parity": 0.5,
    "faults.silent": [{"node": "controller:2", "start": 0.2, "stop": 0.35},
                      {"node": "plant:3", "start": 0.3, "stop": 0.4}],
    "faults.babble": [{"id": 0x100, "rate_hz": 3000, "start": 0.4, "stop": 0.45},
                      {"id": 0x050, "rate_hz": 700, "start": 0.1, "stop": 0.5, "payload": "ones", "dlc": 8},
                      {"id": 0x060, "rate_hz": 300, "start": 0.15, "stop": 0.3, "payload": "zeros", "dlc": 12}],
    "faults.foreign_weights": [{"robot": 1, "kind": "valid", "period": 0.13},
                               {"robot": 1, "kind": "stale", "period": 0.17, "start": 0.25},
                               {"robot": 2, "kind": "incomplete", "period": 0.19},
                               {"robot": 3, "kind": "corrupted", "period": 0.11},
                               {"robot": 3, "kind": "nonfinite", "period": 0.23}],
}


def _scenario(path: Path, duration: float, over: dict | None = None):
    sc = fit_window(load_scenario(path).replace_run(duration=duration))
    return sc.with_overrides(over) if over else sc


def _logs(sc, log: Path) -> list[Path]:
    if sc.bus.topology == "shared":
        return [log]
    return [log.parent / name for name in log_names(log.name, sc.n_robots, sc.bus.topology)]


def _results(sim, sc, log: Path) -> dict:
    """Everything the comparison covers, of a finished run (then closed: the logs are complete)."""
    s = sim.system
    sampler = s.sampler
    out = {
        "trace": {k: v.copy() for k, v in sim.trace.arrays().items()},
        "W": np.stack([n.ctrl.W.copy() for n in sim.nodes]), "beta": np.stack([n.ctrl.beta.copy() for n in sim.nodes]),
        "y": sim.y.copy(), "counts": [n.counts for n in sim.nodes], "z_max": [np.array(n.z_max) for n in sim.nodes],
        "weight_sent": [n.weight_sent for n in sim.nodes], "weight_recv": [n.weight_recv for n in sim.nodes],
        "rejects": [n.rejects() for n in sim.nodes], "bridge": sim.bridge.report(), "events": sim.all_events(),
        "fault_report": sim.fault_report(), "stats": {k: tuple(v) for k, v in sim.sched.stats().items()},
        "peaks": np.stack([sampler.u_peak, sampler.u_applied_peak, sampler.i_peak]),
        "rebuilt": [(n.fec.rebuilt_frames, n.fec.rebuilt_arrays) if n.fec is not None else None for n in sim.nodes],
    }
    sim.close()
    out["logs_gz"] = [p.read_bytes() for p in _logs(sc, log)]
    out["logs"] = [gzip.decompress(raw) for raw in out["logs_gz"]]
    return out


def _oracle_results(sc, log: Path, knowledge=None) -> dict:
    sim = Oracle(sc, log_path=log, knowledge=knowledge)
    sim.run()
    res = _results(sim, sc, log)
    # (the Python node port counted them; the compiled step's fault report carries the count)
    res["fault_report"]["weight_frames_not_neighbour"] = sim.node_port.filtered["weight_not_neighbour"]
    return res


def _compiled(sc, log: Path, knowledge=None, tap=None) -> dict:
    sim = Cosimulation(sc, log_path=log, knowledge=knowledge)
    if tap is not None:
        sim.tap(lambda origin, msg: tap.append((origin, msg)))
    sim.run()
    return _results(sim, sc, log)


def assert_identical(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    assert a["trace"].keys() == b["trace"].keys()
    for k in a["trace"]:
        x, y = a["trace"][k], b["trace"][k]
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=True), ("trace", k)
    for k in ("W", "beta", "y", "peaks"):
        assert np.array_equal(a[k], b[k]), k
    assert all(np.array_equal(x, y) for x, y in zip(a["z_max"], b["z_max"], strict=True)), "z_max"
    for k in ("counts", "weight_sent", "weight_recv", "rejects", "rebuilt", "bridge", "events", "stats"):
        assert a[k] == b[k], k
    assert json.dumps(a["fault_report"], sort_keys=True) == json.dumps(b["fault_report"], sort_keys=True)
    assert len(a["logs"]) == len(b["logs"])
    for i, (x, y) in enumerate(zip(a["logs"], b["logs"])):
        if x != y:
            xl, yl = x.splitlines(), y.splitlines()
            j = next((j for j, (p, q) in enumerate(zip(xl, yl)) if p != q), min(len(xl), len(yl)))
            pytest.fail(f"log {i}: {len(xl)} vs {len(yl)} lines, first difference at line {j}")
    assert a["logs_gz"] == b["logs_gz"]  # the same gzip members too (4096 frames each, the same compression)


def _compare(tmp_path, sc, knowledge=None, tap=None) -> tuple[dict, dict]:
    ref = _oracle_results(sc, tmp_path / "oracle" / "bus.log.gz", knowledge)
    got = _compiled(sc, tmp_path / "compiled" / "bus.log.gz", knowledge, tap)
    assert_identical(ref, got)
    assert sum(len(x) for x in got["logs"]) > 0 and np.abs(got["W"]).max() > 0  # (not trivially equal)
    return ref, got


@pytest.fixture
def dirs(tmp_path):
    for d in ("oracle", "compiled"):
        (tmp_path / d).mkdir()
    return tmp_path


@pytest.fixture(scope="module")
def key_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("key") / "wmr.key"
    p.write_text(KEY_HEX + "\n")
    p.chmod(0o600)
    return p


@pytest.mark.parametrize("path, duration, over, formats", [
    (COOP, 0.6, {}, {"float16", "delta-pairs"}),  # delta under the 16-frame cap: key frame, then truncated pairs
    (SCEN / "paper-decentralized.toml", 0.5, {}, set()),
    (SCEN / "paper-cooperative-frozen-beta.toml", 0.4, {}, {"float16", "delta-pairs"}),
    (SCEN / "paper-decentralized-frozen-beta.toml", 0.3, {}, set()),
    (SCEN / "ring-32-local.toml", 0.3, {}, {"float16"}),
    # (a whole float32 array every 0.1 s is more than the bus carries in the worst case: spill-over)
    (COOP, 0.4, {"bus.weight_encoding": "float32", "bus.allow_overload": True}, {"float32"}),
    (COOP, 0.4, {"bus.weight_encoding": "float16", "bus.allow_overload": True}, {"float16"}),
    (COOP, 0.4, {"bus.weight_encoding": "delta", "bus.weight_max_frames": 0, "bus.allow_overload": True},
     {"float16", "delta-bitmap"}),
    (COOP, 0.4, {"faults.weight_parity": 1.0, "faults.loss.weight": 0.2, "bus.allow_overload": True}, None),
], ids=["paper-cooperative", "paper-decentralized", "cooperative-frozen-beta", "decentralized-frozen-beta",
        "ring-32-local", "float32", "float16", "delta-bitmap", "parity"])
def test_compiled_run_is_bit_identical_to_the_oracle(dirs, path, duration, over, formats):
    sc = _scenario(path, duration, over)
    ref, got = _compare(dirs, sc)
    if formats is not None:  # the encodings the case is about were really sent
        assert {row[2] for rows in got["weight_sent"] for row in rows} == formats
    if sc.faults.weight_parity:  # lost weight frames were rebuilt from parity
        assert sum(r[0] for r in ref["rebuilt"] if r is not None) > 0
    if sc.bus.topology != "shared":
        assert len(ref["logs"]) == sc.n_robots + 1 and all(ref["logs"])


def test_static_learning_with_reused_knowledge_is_bit_identical(dirs):
    learn = _scenario(COOP, 0.3)
    with Cosimulation(learn) as sim:
        sim.run()
        kn = knowledge_of(sim)
    assert kn is not None and kn.samples > 0
    save_knowledge(dirs / "w.npz", kn)
    sc = _scenario(COOP, 0.3, {"run.learning": "static", "run.knowledge": str(dirs / "w.npz")})
    ref, got = _compare(dirs, sc, knowledge=kn)
    assert np.array_equal(got["W"], kn.W_bar)  # (static: the reused weights, unchanged)


def test_secoc_run_is_bit_identical(dirs, key_file):
    sc = _scenario(COOP, 0.4, {"security.auth": True, "security.key_file": str(key_file), "security.mac_bytes": 6,
                               "bus.allow_overload": True,
                               "faults.weight_parity": 0.5, "faults.bitflip.command": 0.02,
                               "faults.bitflip.weight": 0.01})
    ref, _ = _compare(dirs, sc)
    auth = ref["bridge"]["auth"]
    assert auth["mac_bytes"] == 6 and auth["bad_mac"] > 0  # flipped command bits fail the MAC


def test_every_fault_kind_in_one_run_is_bit_identical(dirs):
    sc = _scenario(COOP, 0.6, EVERY_FAULT)
    delivered: list = []
    ref, got = _compare(dirs, sc, tap=delivered)
    inj = ref["fault_report"]["injected"]
    for kind in ("lost", "corrupted", "delayed", "duplicated", "reordered"):
        assert inj.get(kind), kind
    texts = {text for _, text, _ in ref["events"]}
    r2, r3 = sc.names[1], sc.names[2]
    assert {f"controller:{r2} goes silent", f"controller:{r2} is back on the bus", f"plant:{r3} goes silent",
            f"plant:{r3} is back on the bus"} <= texts, texts
    assert all(inj["babble_frames"][i] > 0 for i in ("0x100", "0x050", "0x060"))
    assert set(inj["foreign_weight_arrays"]) == {"valid", "stale", "incomplete", "corrupted", "nonfinite"}
    # the log holds exactly the delivered frames (lost ones are not delivered), as python-can reads it
    log = dirs / "compiled" / "bus.log.gz"
    rows = [(m.arbitration_id, bytes(m.data), round(m.timestamp * 1e6) - EPOCH_US) for m in open_reader(log)]
    assert rows == [(m.arbitration_id, bytes(m.data), round(m.timestamp * 1e6)) for _, m in delivered]
    on_bus = got["stats"]["total"][0]  # frames that took bus time, lost ones included
    assert len(rows) == on_bus - sum(inj["lost"].values())
    assert {o for o, _ in delivered} >= {-1, 0, 1, 2, -2}  # plant side, nodes, injected arrays


def test_fault_window_and_the_reactions_are_bit_identical(dirs):
    """Faults only inside [faults.start, faults.stop), re-entry by waiting, short sensor hold,
    command timeout and neighbour timeout: the watchdog's safe stop, a controller restart after
    its silence, a neighbour dropped and rejoining."""
    sc = _scenario(COOP, 0.6, {"faults.reentry": "wait", "faults.start": 0.1, "faults.stop": 0.4,
                               "faults.loss.sensor": 0.3, "faults.sensor_hold_steps": 2,
                               "faults.command_timeout": 0.006, "faults.neighbour_timeout": 0.25,
                               "faults.sensor_wait": 0.0015,
                               "faults.silent": [{"node": "controller:1", "start": 0.1, "stop": 0.3}]})
    ref, _ = _compare(dirs, sc)
    assert ref["bridge"]["safe_stops"] > 0 and ref["bridge"]["deadline_misses"] > 0
    texts = " | ".join(text for _, text, _ in ref["events"])
    for what in ("controller restarts after", "neighbour robot 1 dropped", "neighbour robot 1 rejoins",
                 "no sensor frame for 3 steps"):
        assert what in texts, what
    lost = [t for t, text, _ in ref["events"] if "goes silent" in text]
    assert lost == [0.1]


def test_log_decodes_to_the_delivered_frames_with_python_can_and_cantools(dirs):
    """The default bus.log.gz of a fault-free compiled run: python-can reads back exactly the
    frames the bus model delivered (ID, data, time), and cantools parses every line and decodes
    every catalog frame."""
    sc = _scenario(COOP, 0.4)
    delivered: list = []
    log = dirs / "compiled" / "bus.log.gz"
    _compiled(sc, log, tap=delivered)
    got = [(m.arbitration_id, bytes(m.data), round(m.timestamp * 1e6) - EPOCH_US) for m in open_reader(log)]
    want = [(m.arbitration_id, bytes(m.data), round(m.timestamp * 1e6)) for _, m in delivered]
    assert got == want and len(got) > 9 * sc.run.n_steps * 0.9
    db = cantools.database.load_file(str(DBC_PATH))
    ids = {m.frame_id for m in db.messages}
    n_decoded = 0
    for line in gzip.decompress(log.read_bytes()).decode().splitlines():
        fr = Parser().parse(line)
        assert fr is not None, line
        if fr.frame_id in ids:
            db.decode_message(fr.frame_id, fr.data)
            n_decoded += 1
    assert n_decoded == len(got)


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
