"""The co-simulation as an FMI-LS-BUS importer with an integrated bus simulation ([[network_fmus]]).

Network FMUs (the example WMRCanNode, built by lsbus_fmus/build.py) join the robots' modelled
bus in lockstep: their FMI 3 calls go through the compiled step by address (cosim/step/netfmu.py).

Independent expectations:
* `lsbus_fmus.master.LsBusSystem` with the WMRCanBus Bus Simulation FMU (another implementation
  of the same LS-BUS behaviour, also following bus/timing.py): the same Network FMUs give the same
  deliveries (times, order, sender) and the nodes receive the same operations at the same times
  (their own "rx" log lines) on our bus model driven by the compiled importer;
* cantools (every logged frame of a DBC message decodes), bus/timing.frame_time_ns (a foreign
  frame starts at its queue time or at the end of the frame before it), the nodes' own counters
  (RxFrames, Confirms, Sent as the FMU counts them) against the frames in bus.log;
* two runs: byte-identical bus logs and traces (and not trivially: the foreign frames are there).
"""
from __future__ import annotations

import io
import zipfile
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from wmr_cosim.bus.catalog import DBC_PATH
from wmr_cosim.bus.compiled import sched as cs
from wmr_cosim.bus.timing import frame_time_ns
from wmr_cosim.cosim.scenario import ScenarioError, parse_scenario
from wmr_cosim.lsbus_fmus.build import DEFAULT_BUILD_DIR, NodeFrame, build_bus, build_node
from wmr_cosim.lsbus_fmus.master import LsBusSystem, records

NOM, DAT = 1_000_000, 5_000_000
STEP = 1_000_000  # the harness's step [ns]
# node a: countdown Tx clock (frames at exactly their times); node b: triggered, answers 0x123 with 0x124
SCHED_A = [NodeFrame(150_000, 0x123, bytes(range(8))), NodeFrame(1_250_000, 0x07A, bytes(range(12))),
           NodeFrame(2_000_000, 0x060, b"\xAA" * 4), NodeFrame(2_400_000, 0x1ABCDE, b"\x05", ext=True),
           NodeFrame(3_100_000, 0x555, b"\x01\x02\x03", fd=False)]
SCHED_B = [NodeFrame(2_000_000, 0x050, b"\x01\x02"), NodeFrame(3_000_000, 0x124, bytes(16))]
SCHED_D = [NodeFrame(150_000, 0x200, b"\x0D"), NodeFrame(1_300_000, 0x201, b"\x0E")]  # DISCARD_AND_NOTIFY
FOREIGN = {0x123, 0x124, 0x07A, 0x060, 0x1ABCDE, 0x555, 0x050}


@pytest.fixture(scope="module")
def fmus():
    d = DEFAULT_BUILD_DIR  # rebuilt only when a source changes
    a = build_node(d, "imp_a", SCHED_A, [(1, NOM), (2, DAT)], countdown=True)
    b = build_node(d, "imp_b", SCHED_B, [(1, NOM)], reply=(0x123, 0x124))
    slow = build_node(d, "imp_slow", [NodeFrame(500_000, 0x321, b"\x01")], [(1, 500_000)])
    return {"a": a, "b": b, "slow": slow, "bus": build_bus(d, 2, "countdown"), "dir": d,
            "bus3": build_bus(d, 3, "countdown", fmu_name="WMRCanBus3"),
            "d": build_node(d, "imp_d", SCHED_D, [(1, NOM), (4, 2)], countdown=True)}


def _scenario(nets, duration=0.1, **extra):
    data = {"run": {"name": "lsbus", "duration": duration, "learning": "decentralized"},  # no weight frames: a quiet bus
            "robots": [{"name": f"robot{i}"} for i in (1, 2, 3)],
            "network_fmus": nets, **extra}
    return parse_scenario(data)


# -- the scenario section ----------------------------------------------------------------------

def _without_terminals(src: Path, dst: Path) -> Path:
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(dst, "w") as zo:
        for n in zi.namelist():
            if not n.startswith("terminalsAndIcons/"):
                zo.writestr(n, zi.read(n))
    return dst


def test_scenario_errors_name_the_field(fmus, tmp_path):
    from wmr_cosim.plant_fmus.build import default_fmu, default_fmu3

    bare = _without_terminals(fmus["a"], tmp_path / "bare.fmu")
    cases = [
        ({"fmu": "nope.fmu"}, "network_fmus[0].fmu", "file not found"),
        ({"fmu": str(default_fmu())}, "network_fmus[0].fmu", "is an FMI 2.0 FMU"),
        ({"fmu": str(default_fmu3())}, "network_fmus[0].fmu", "no event mode"),
        ({"fmu": str(bare)}, "network_fmus[0].fmu", "no terminalsAndIcons"),
        ({"fmu": str(fmus["bus"])}, "network_fmus[0].terminal", "several CAN Bus Terminals (Node1, Node2)"),
        ({"fmu": str(fmus["bus"]), "terminal": "Node9"}, "network_fmus[0].terminal", "no CAN Bus Terminal 'Node9'"),
        ({"fmu": str(fmus["a"]), "replaces": 3}, "network_fmus[0].replaces", "out of range"),
        ({"fmu": str(fmus["a"]), "replaces": "robot9"}, "network_fmus[0].replaces", "no robot named"),
        ({"fmu": str(fmus["a"]), "colour": 1}, "network_fmus[0].colour", "unknown field"),
        ({"fmu": str(fmus["a"]), "parameters": {"u_R": 1.0}}, "network_fmus[0].parameters.u_R", "no parameter"),
    ]
    for table, field, text in cases:
        with pytest.raises(ScenarioError) as ei:
            _scenario([table])
        assert ei.value.field == field and text in str(ei.value) and "\n" not in str(ei.value), (table, str(ei.value))
    with pytest.raises(ScenarioError, match=r"^network_fmus\[1\]\.replaces: robots\[2\] is already replaced"):
        _scenario([{"fmu": str(fmus["a"]), "replaces": 2}, {"fmu": str(fmus["b"]), "replaces": "robot3"}])
    with pytest.raises(ScenarioError, match=r"^network_fmus: .*bus.topology must be \"shared\""):
        _scenario([{"fmu": str(fmus["a"])}], bus={"topology": "local"})
    sc = _scenario([{"fmu": str(fmus["bus"]), "terminal": "Node2", "replaces": "robot2"}])
    n, = sc.network_fmus
    assert (n.terminal, n.replaces, n.name) == ("Node2", 1, "WMRCanBus")
    assert sc.to_dict()["network_fmus"][0]["terminal"] == "Node2"
    assert "network_fmus" not in _scenario([]).to_dict()  # no section: the resolved form (and hash) as before


# -- the compiled importer against LsBusSystem + WMRCanBus ------------------------------------------

def _harness(paths, steps, step=STEP):
    """The compiled importer (netfmu) on the compiled bus model alone, as the lockstep step drives it."""
    from types import SimpleNamespace

    from wmr_cosim.cosim.netfmu_config import NetworkFmuConfig
    from wmr_cosim.cosim.step import netfmu as nf
    from wmr_cosim.cosim.step.netview import NetworkFmuSet

    cfgs = [NetworkFmuConfig(str(p), "CanChannel", -1, n) for n, p in paths]
    sc = SimpleNamespace(bus=SimpleNamespace(nominal_bitrate=NOM, data_bitrate=DAT), network_fmus=cfgs)
    fs = NetworkFmuSet(sc, logging_on=True)
    kind, names = cs.kind_table({})
    S = cs.make_sched(1, step, NOM, DAT, True, True, kind, len(names), None, [0], pool_capacity=256,
                      timer_capacity=64, obs_capacity=256, exact_formats=True)
    NF, ev, out = fs.NF, np.zeros(4, np.int64), []

    def enqueue():
        O = NF.OUT
        for i in range(O.n[0]):
            cs.sched_enqueue(S, np.int64(O.fid[i]), np.int64(O.flags[i]), np.int64(O.dlen[i]), O.data[i],
                             np.int64(O.origin[i]), np.int64(O.t[i]))
        O.n[0] = 0

    try:
        for k in range(steps):
            assert nf.nf_step_start(NF, S, np.int64(k * step)) < 0
            enqueue()
            cs.sched_begin_step(S)
            while (e := cs.sched_next(S, ev)) != cs.EV_END:
                if e == cs.EV_DELIVERY:
                    x = ev[0]
                    p = S.pool[x]
                    out.append((int(ev[3]), int(ev[2]), int(p[cs.P_FID]), paths[nf.ORIGIN_BASE - int(p[cs.P_ORIGIN])][0]))
                    c = nf.nf_deliver(NF, S, np.int64(1), np.int64(p[cs.P_ORIGIN]), np.int64(p[cs.P_FID]),
                                      np.int64(p[cs.P_FLAGS]), np.int64(p[cs.P_DLEN]), S.data[x], np.int64(ev[2]),
                                      np.int64(ev[3]))
                    cs.sched_release(S, x)
                else:
                    c = nf.nf_timer(NF, S, np.int64(ev[0]), np.int64(ev[2]))
                assert c < 0, fs.error(c, sc)
                enqueue()
            cs.sched_end_step(S)
            fs.drain()
        logs = [(name, st, cat, text) for (name, _), o in zip(paths, fs.fmus) for st, cat, text in o.log]
        return out, logs, fs.report()
    finally:
        fs.close()


def _rx(log, fmu):
    return [(r["t_ns"], r["op"], r["id"]) for r in records(log, fmu, "rx")]


def test_the_compiled_importer_delivers_as_wmrcanbus_does(fmus):
    steps = 4
    ours, our_log, rep = _harness([("a", fmus["a"]), ("b", fmus["b"])], steps)
    s = LsBusSystem([("bus", fmus["bus"]), ("a", fmus["a"]), ("b", fmus["b"])],
                    [("a", "CanChannel", "bus", "Node1"), ("b", "CanChannel", "bus", "Node2")], STEP)
    try:
        s.run(steps * STEP)
        theirs = [(r["t_ns"], r["start_ns"], r["id"], {"Node1": "a", "Node2": "b"}[r["from"]])
                  for r in records(s.log, "bus", "frame")]
        their_log = s.log
    finally:
        s.close()
    assert len(ours) == len(SCHED_A) + len(SCHED_B) + 1  # and the reply to 0x123
    assert ours == theirs
    for n in ("a", "b"):
        assert _rx(our_log, n) == _rx(their_log, n) and _rx(our_log, n)
    # Confirm to the sender at the end of its frame, the frame to the other node
    assert [(t, i) for t, op, i in _rx(our_log, "a") if op == "confirm"] == [(t, i) for t, _, i, w in ours if w == "a"]
    assert [(t, i) for t, op, i in _rx(our_log, "b") if op == "frame"] == [(t, i) for t, _, i, w in ours if w == "a"]
    a, b = rep
    assert (a["frames_sent"], a["confirms"], a["frames_received"]) == (len(SCHED_A), len(SCHED_A), len(SCHED_B) + 1)
    assert b["format_errors_sent"] == 0 and b["ignored_operations"] == 0


# -- in lockstep --------------------------------------------------------------------------------

NODE_COUNTERS = ("RxFrames", "Confirms", "Sent", "BusErrors", "FormatErrors")  # WMRCanNode's outputs


def _run_lockstep(sc, log_path, taps=None, names=NODE_COUNTERS):
    from wmr_cosim.cosim.step.lockstep import Cosimulation

    with Cosimulation(sc, log_path=log_path) as sim:
        if taps is not None:
            sim.tap(lambda o, m: taps.append((o, m)))
        sim.run()
        fs = sim.system.netfmus
        counters = [{n: fs.get(j, n) for n in names} for j in range(len(fs))]
        return {"trace": {k: np.copy(v) for k, v in sim.trace.arrays().items()}, "counters": counters,
                "report": fs.report(), "u": sim.u.copy()}


@pytest.fixture(scope="module")
def lockstep(fmus, tmp_path_factory):
    d = tmp_path_factory.mktemp("lockstep")
    sc = _scenario([{"fmu": str(fmus["a"])}, {"fmu": str(fmus["b"]), "name": "node_b"}])
    taps = []
    r1 = _run_lockstep(sc, d / "one.log", taps)
    r2 = _run_lockstep(sc, d / "two.log")
    return sc, d, taps, r1, r2


def test_foreign_frames_are_arbitrated_and_logged_beside_ours(lockstep):
    sc, d, taps, r1, _ = lockstep
    db = cantools.database.load_file(str(DBC_PATH))
    ids = {m.frame_id: m for m in db.messages}
    msgs = list(can.LogReader(str(d / "one.log")))
    assert len(msgs) == len(taps) > 100
    assert not FOREIGN & set(ids)
    foreign = [m for m in msgs if m.arbitration_id in FOREIGN]
    ours = [m for m in msgs if m.arbitration_id not in FOREIGN]
    for m in ours:  # every frame of a DBC message decodes
        db.decode_message(m.arbitration_id, m.data)
    assert sorted((m.arbitration_id, bytes(m.data)) for m in foreign) == sorted(
        [(f.id, f.data) for f in SCHED_A + SCHED_B] + [(0x124, bytes(range(8)))])
    ext, = [m for m in foreign if m.arbitration_id == 0x1ABCDE]
    assert ext.is_extended_id and not [m for m in msgs if m.is_extended_id and m is not ext]
    classic, = [m for m in foreign if m.arbitration_id == 0x555]
    assert not classic.is_fd
    # who sent it: the taps carry the Network FMU's origin
    origin = {(o, m.arbitration_id) for o, m in taps if o <= -1000}
    assert origin == {(-1000, f.id) for f in SCHED_A} | {(-1001, f.id) for f in SCHED_B} | {(-1001, 0x124)}
    # a countdown frame starts at its time, or when the frame before it ends (the wire was busy);
    # times in ns from the taps (the log has microseconds), which see the log's frames in its order
    assert [(m.arbitration_id, bytes(m.data)) for _, m in taps] == [(m.arbitration_id, bytes(m.data)) for m in msgs]
    ends = [round(m.timestamp * 1e9) for _, m in taps]
    for f in SCHED_A:
        i = next(i for i, (_, m) in enumerate(taps) if m.arbitration_id == f.id)
        m = taps[i][1]
        start = ends[i] - frame_time_ns(len(m.data), NOM, DAT, m.is_fd, m.bitrate_switch, m.is_extended_id)
        assert start == f.t_ns or (start > f.t_ns and start in ends[:i]), (hex(f.id), start)
    # the nodes' own counters: every delivered frame but their own, a Confirm for each of their own
    for j, (name, sent) in enumerate((("imp_a", len(SCHED_A)), ("node_b", len(SCHED_B) + 1))):
        c = r1["counters"][j]
        mine = sum(1 for o, _ in taps if o == -1000 - j)
        assert mine == sent and c["Sent"] == sent and c["Confirms"] == sent
        assert c["RxFrames"] == len(msgs) - mine and c["BusErrors"] == 0 and c["FormatErrors"] == 0
        assert r1["report"][j]["name"] == name


def test_two_lockstep_runs_are_bit_identical(lockstep):
    _, d, _, r1, r2 = lockstep
    assert (d / "one.log").read_bytes() == (d / "two.log").read_bytes()
    for k, v in r1["trace"].items():
        np.testing.assert_array_equal(v, r2["trace"][k], err_msg=k)
    assert r1["counters"] == r2["counters"] and r1["report"] == r2["report"]


def test_a_baud_rate_that_disagrees_with_the_bus_is_a_one_line_error(fmus, tmp_path):
    from wmr_cosim.cosim.step.netview import NetworkFmuError

    sc = _scenario([{"fmu": str(fmus["slow"])}], duration=0.02)
    with pytest.raises(NetworkFmuError) as ei:
        _run_lockstep(sc, None)
    assert str(ei.value) == ("network_fmus[0] (imp_slow): its Configuration sets the CAN (arbitration) baud rate "
                             "to 500000 bit/s, but bus.nominal_bitrate is 1000000 bit/s")
    # through the command line: one line on stderr, exit 2 as any run error
    import subprocess
    import sys

    scen = tmp_path / "s.toml"
    scen.write_text(f'[run]\nname = "slow"\nduration = 0.02\n[[robots]]\nname = "r1"\n'
                    f'[[network_fmus]]\nfmu = "{fmus["slow"]}"\n')
    p = subprocess.run([sys.executable, "-m", "wmr_cosim.cosim.cli", "run", str(scen), "--out", str(tmp_path / "o"),
                        "--quiet"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "network_fmus[0] (imp_slow): its Configuration" in p.stderr, p.stderr
    assert p.stderr.strip().splitlines() == ["wmr-cosim: error: " + str(ei.value)]
    assert not (tmp_path / "o").exists()  # nothing written


# -- the acceptance scenario: robot 3's controller is the C node as a Network FMU ---------------------

def _steady_state(p: dict, u_r: float, u_l: float) -> tuple[float, float]:
    """v, omega at rest of the derivatives for constant voltages, from the plant equations (as
    tests/test_socketcan.py derives them; L_a = 0: i = (u - k_b n_g omega_wheel) / r_a):
        K (u_R + u_L) - 2 K g v / r = b_v v + f_v,  R K (u_R - u_L) - 2 K g R^2 omega / r = b_w omega + f_w
    with K = n_g k_tau / (r r_a), g = k_b n_g (v, omega > 0)."""
    K = p["n_g"] * p["k_tau"] / (p["r"] * p["r_a"])
    g = p["k_b"] * p["n_g"]
    v = (K * (u_r + u_l) - p["f_v"]) / (p["b_v"] + 2 * K * g / p["r"])
    w = (p["R"] * K * (u_r - u_l) - p["f_w"]) / (p["b_w"] + 2 * K * g * p["R"] ** 2 / p["r"])
    assert v > 0 and w > 0
    return v, w


ACCEPTANCE = Path(__file__).resolve().parents[1] / "scenarios" / "lsbus-cnode-robot3.toml"
CNODE_COUNTERS = ("Confirms", "Commands", "Syncs", "Sensors", "Rejected", "BusErrors", "Heartbeats")


@pytest.fixture(scope="module")
def cnode_fmu():
    import importlib.util
    import shutil

    if shutil.which("gcc") is None:
        pytest.skip("needs gcc")
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("c_node_build", root / "examples" / "c_node" / "build.py")
    cb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cb)
    return str(cb.build_fmu(DEFAULT_BUILD_DIR / "c_node", 3))  # rebuilt only when an input changes


@pytest.fixture(scope="module")
def cnode_runs(cnode_fmu, tmp_path_factory):
    from wmr_cosim.cosim.scenario import load_scenario

    sc = load_scenario(ACCEPTANCE, {"network_fmus[0].fmu": cnode_fmu})
    d = tmp_path_factory.mktemp("cnode")
    r1 = _run_lockstep(sc, d / "one.log.gz", names=CNODE_COUNTERS)
    r2 = _run_lockstep(sc, d / "two.log.gz", names=CNODE_COUNTERS)
    return sc, d, r1, r2


def test_robot3_by_the_c_node_fmu_reaches_the_analytic_steady_state(cnode_runs):
    sc, d, r1, r2 = cnode_runs
    db = cantools.database.load_file(str(DBC_PATH))
    msgs = list(can.LogReader(str(d / "one.log.gz")))
    decoded = [(m, db.get_message_by_frame_id(m.arbitration_id).name, db.decode_message(m.arbitration_id, m.data))
               for m in msgs]  # every frame in bus.log.gz decodes (an unknown ID or a bad length raises)
    steps = sc.run.n_steps
    cmd = [(s["step"], s["u_R"], s["u_L"]) for _, n, s in decoded if n == "CMD_02"]
    assert [k for k, _, _ in cmd] == list(range(steps))  # CMD(k) for every step, from the FMU
    assert {(u_r, u_l) for _, u_r, u_l in cmd} == {(8.0, 4.0)}
    c = r1["counters"][0]
    count = {n: sum(1 for _, m, _ in decoded if m == n) for n in ("CMD_02", "HB_02", "HELLO_02", "WSEG_02", "WSEG_00")}
    # robot 3's own node is left out (no weight segments of robot 3, while robot 1's are there); the FMU's
    # heartbeat and HELLO only before the first SYNC (at t = 0), as many as it counts
    assert count["WSEG_02"] == 0 and count["WSEG_00"] > 0
    assert count["HB_02"] == count["HELLO_02"] == c["Heartbeats"] == 1
    assert c["Syncs"] == c["Sensors"] == c["Commands"] == steps and c["Rejected"] == 0 and c["BusErrors"] == 0
    assert c["Confirms"] == count["CMD_02"] + count["HB_02"] + count["HELLO_02"]
    p = dict(sc.to_dict()["robots"][2]["plant"])
    assert p["d_v"] == 0 and p["d_w"] == 0 and p["L_a"] == 0 and p["u_max"] == 0
    v_ss, w_ss = _steady_state(p, 8.0, 4.0)
    sens = {int(s["step"]): (s["v"], s["omega"]) for _, n, s in decoded if n == "SENS_02"}
    last = [k for k in range(steps) if k * sc.run.dt >= sc.run.duration - 0.5]
    v = np.array([sens[k][0] for k in last])
    w = np.array([sens[k][1] for k in last])
    assert np.all(np.abs(v / v_ss - 1) < 0.01), (v, v_ss)
    assert np.all(np.abs(w / w_ss - 1) < 0.01), (w, w_ss)
    # two runs, bit for bit
    assert (d / "one.log.gz").read_bytes() == (d / "two.log.gz").read_bytes()
    for k, a in r1["trace"].items():
        np.testing.assert_array_equal(a, r2["trace"][k], err_msg=k)


def test_frames_the_fault_manipulator_loses_are_bus_errors_for_the_network_fmu(cnode_fmu, tmp_path):
    """Lost command frames (faults.loss.command): every Network FMU gets a Bus Error for each lost
    frame, the sender gets no Confirm for its own (counted by the C node itself)."""
    from wmr_cosim.cosim.scenario import load_scenario
    from wmr_cosim.cosim.step.lockstep import Cosimulation

    sc = load_scenario(ACCEPTANCE, {"network_fmus[0].fmu": cnode_fmu, "faults.loss.command": 0.1,
                                    "run.duration": 0.2})
    with Cosimulation(sc, log_path=tmp_path / "f.log") as sim:
        sim.run()
        c = {n: sim.system.netfmus.get(0, n) for n in CNODE_COUNTERS}
        lost = sim.faults.report()["lost"]
    msgs = list(can.LogReader(str(tmp_path / "f.log")))
    cmd3 = sum(1 for m in msgs if m.arbitration_id == 0x22)  # CMD_02 delivered
    own = c["Commands"] + 2 * c["Heartbeats"]  # its frames: commands, heartbeat and HELLO
    assert c["Commands"] == sc.run.n_steps and c["BusErrors"] == sum(lost.values()) > 0
    assert own - c["Confirms"] == c["Commands"] - cmd3 > 0


def test_next_event_times_are_played_exactly_between_step_starts(cnode_fmu):
    """The C node before any SYNC: heartbeat and HELLO every 100 ms, announced as nextEventTime;
    with a 3 ms step (100 ms is no step start) they still leave at 0, 100 and 200 ms exactly."""
    from wmr_cosim.bus.catalog import Catalog

    cat = Catalog()
    out, _, rep = _harness([("c", cnode_fmu)], 70, step=3_000_000)
    starts = [(start, fid) for _, start, fid, _ in out]
    hb, hello = cat.frame_id("heartbeat", 2), cat.frame_id("hello", 2)
    assert [t for t, f in starts if f == hb] == [0, 100_000_000, 200_000_000]
    ends = {start: done for done, start, _, _ in out}
    assert [t for t, f in starts if f == hello] == [ends[t] for t in (0, 100_000_000, 200_000_000)]  # right after
    assert rep[0]["frames_sent"] == rep[0]["confirms"] == 6


def test_arbitration_lost_under_discard_and_notify_as_wmrcanbus(fmus):
    """Node d configures DISCARD_AND_NOTIFY: its frame that loses arbitration (0x200 against a's 0x123
    at 150 us) is dropped and d gets Arbitration Lost at the end of the winning frame, on our bus
    model as on WMRCanBus; 0x201, queued while a's 0x07A is on the wire, did not compete: it goes next."""
    steps = 3
    paths = [("a", fmus["a"]), ("b", fmus["b"]), ("d", fmus["d"])]
    ours, our_log, rep = _harness(paths, steps)
    s = LsBusSystem([("bus", fmus["bus3"]), *paths],
                    [(n, "CanChannel", "bus", f"Node{i + 1}") for i, (n, _) in enumerate(paths)], STEP)
    try:
        s.run(steps * STEP)
        theirs = [(r["t_ns"], r["start_ns"], r["id"], {"Node1": "a", "Node2": "b", "Node3": "d"}[r["from"]])
                  for r in records(s.log, "bus", "frame")]
        their_log = s.log
    finally:
        s.close()
    assert ours == theirs
    for n in ("a", "b", "d"):
        assert _rx(our_log, n) == _rx(their_log, n)
    lost = [(t, i) for t, op, i in _rx(our_log, "d") if op == "arbitration-lost"]
    assert [i for _, i in lost] == [0x200] and not [x for x in ours if x[3] == "d" and x[2] == 0x200]
    assert lost[0][0] == next(t for t, _, i, _ in ours if i == 0x123)
    assert rep[2]["arbitration_lost"] == 1
