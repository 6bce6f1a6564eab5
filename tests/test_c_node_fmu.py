"""The foreign C node as an FMI-LS-BUS Network FMU (examples/c_node: build.py --fmu, cnode_fmu.c).

The FMU (robot 3) runs with the Python importer `lsbus_fmus.master.LsBusSystem` on the
WMRCanBus Bus Simulation FMU beside a WMRCanNode that plays the plant side: SYNC(k) and SENS(k)
frames encoded by the project's Catalog, plus frames the DBC does not allow. Independent
expectations: the Catalog's and cantools' encodings of the heartbeat, HELLO and CMD(k) with the
node's parameters, the bytes of the SocketCAN program's own frame builders (codec_check, the same
wmr_frames.h), Catalog.decode for the last v and omega, the DBC's rules for rejection (classic
CAN, another length, a raw value outside its range), the 100 ms handshake period, and the bus's
delivery times (each CMD(k) is queued at the delivery of the later of SYNC(k) and SENS(k)).
fmpy's validation and fmu-manipulation-toolbox's checker judge the FMU; the sources inside it are
the core the SocketCAN program links.
"""
from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.lsbus_fmus.build import DEFAULT_BUILD_DIR, NodeFrame, build_bus, build_node
from wmr_cosim.lsbus_fmus.c_node import C_NODE_VR, CNodeBuildError, build_c_node_fmu
from wmr_cosim.lsbus_fmus.master import LsBusSystem, records

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("c_node_build", ROOT / "examples" / "c_node" / "build.py")
cb = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cb)

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
ROBOT = 3
K = ROBOT - 1
CAT = Catalog()
U_R, U_L, N_ROBOTS, DT, DIGEST = 8.0, -4.25, 3, 0.002, 0xF00DFACE12345678  # a digest >= 2**63: UInt64
PARAMS = {"u_R": U_R, "u_L": U_L, "n_robots": N_ROBOTS, "dt": DT, "scenario_digest": DIGEST}
T0 = 250_000_000  # the first SYNC: after the heartbeats at 0, 100 and 200 ms
SYNC, SENS, CMD, HB, HELLO = (CAT.frame_id("sync"), CAT.frame_id("sensor", K), CAT.frame_id("command", K),
                              CAT.frame_id("heartbeat", K), CAT.frame_id("hello", K))


@pytest.fixture(scope="module")
def fmus():
    d = DEFAULT_BUILD_DIR / "c_node"  # rebuilt only when an input changes
    return {"node": build_c_node_fmu(d, ROBOT), "bus": build_bus(d, 2, "triggered"), "dir": d}


def _sensor(k: int) -> list[float]:
    return [0.5 + k, -2.5, 0.3, 0.2 + 0.01 * k, -0.1 * k, 1.5, 1.25, 0.75, -0.5]


def _plant_schedule() -> list[NodeFrame]:
    sched = []
    for k in range(5):
        t = T0 + k * 2_000_000
        sync = bytes(CAT.encode_sync(k).data)
        sens = bytes(CAT.encode_sensor(K, k, _sensor(k)).data)
        if k == 1:  # frames the DBC does not allow: rejected
            sched.append(NodeFrame(t, SYNC, sync + bytes(4), fd=False))  # classic CAN (8 bytes)
            sched.append(NodeFrame(t, SENS, sens[:24]))  # 24 bytes where the DBC says 32
            bad = bytearray(sens)
            bad[0:4] = (-2**31 & 0xFFFFFFFF).to_bytes(4, "little")  # x: raw -2^31 marks an invalid frame
            sched.append(NodeFrame(t, SENS, bytes(bad)))
        if k == 2:  # frames the node's filter ignores (not counted): another robot's, extended, remote
            sched.append(NodeFrame(t, CAT.frame_id("sensor", 0), bytes(CAT.encode_sensor(0, k, _sensor(k)).data)))
            sched.append(NodeFrame(t, SYNC, sync, ext=True))
            sched.append(NodeFrame(t, SYNC, b"", fd=False, rtr=True))
        if k == 3:  # the sensor frame first, SYNC 100 us later
            sched.append(NodeFrame(t, SENS, sens))
            sched.append(NodeFrame(t + 100_000, SYNC, sync))
        else:
            sched.append(NodeFrame(t, SYNC, sync))
            sched.append(NodeFrame(t, SENS, sens))
    return sched


def _run(fmus, reverse=False, params=PARAMS, stop=T0 + 12_000_000):
    plant = build_node(fmus["dir"], "plant", _plant_schedule())
    s = LsBusSystem([("bus", fmus["bus"]), ("c", fmus["node"]), ("plant", plant)],
                    [("c", "CanChannel", "bus", "Node1"), ("plant", "CanChannel", "bus", "Node2")], 100_000,
                    params={"c": params}, reverse=reverse)
    try:
        s.run(stop)
        frames = records(s.log, "bus", "frame")
        out = {n: s.get("c", n) for n in ("Syncs", "Sensors", "Commands", "Rejected", "Heartbeats", "LastStep", "v",
                                          "omega", "Confirms", "BusErrors", "FormatErrors", "Robot",
                                          "scenario_digest")}
        return frames, out, records(s.log, "c")
    finally:
        s.close()


@pytest.fixture(scope="module")
def run(fmus):
    return _run(fmus)


@pytest.fixture(scope="module")
def codec_check(tmp_path_factory):
    exe = cb.build(ROBOT, tmp_path_factory.mktemp("c_node"), program="codec_check")

    def go(lines: list[str]) -> list[str]:
        p = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True, check=True)
        return p.stdout.splitlines()
    return go


def test_the_fmu_validates(fmus):
    from fmpy import read_model_description

    assert cb.validate_fmu(fmus["node"]) == []
    md = read_model_description(str(fmus["node"]))
    assert md.coSimulation.modelIdentifier == "WMRCNode" and md.coSimulation.hasEventMode
    v = {x.name: x for x in md.modelVariables}
    assert {n: v[n].valueReference for n in cb.FMU_VR} == cb.FMU_VR == C_NODE_VR
    assert v["scenario_digest"].type == "UInt64" and v["CanChannel.Tx_Clock"].causality == "output"
    with zipfile.ZipFile(fmus["node"]) as z:
        names = set(z.namelist())
        assert 'isBusSimulationFMU="false"' in z.read("extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml").decode()
    assert "terminalsAndIcons/terminalsAndIcons.xml" in names
    if shutil.which("fmutool"):
        p = subprocess.run(["fmutool", "-input", str(fmus["node"]), "-check"], capture_output=True, text=True)
        text = p.stdout + p.stderr
        assert p.returncode == 0 and "No semantic error" in text and "ERROR" not in text, text


def test_heartbeat_and_hello_every_100_ms_until_the_first_sync(run, codec_check):
    frames, out, _ = run
    mine = [f for f in frames if f["from"] == "Node1"]
    early = [(f["queued_ns"], f["id"], f["data"].lower()) for f in mine if f["queued_ns"] < T0]
    hb = bytes(CAT.encode_heartbeat(K, 0, "ready", 0).data)
    hello = bytes(CAT.encode_hello(K, N_ROBOTS, DT, DIGEST).data)
    assert hb == bytes(CAT.message("heartbeat", K).encode({"state": 1, "rejects": 0, "step": 0}))
    assert early == [(t, i, d.hex()) for t in (0, 100_000_000, 200_000_000) for i, d in ((HB, hb), (HELLO, hello))]
    assert codec_check(["hb 1 0 0", f"hello 1 {N_ROBOTS} {DT!r} {DIGEST:016x}"]) == [hb.hex(), hello.hex()]
    assert out["Heartbeats"] == 3 and out["scenario_digest"] == DIGEST and out["Robot"] == ROBOT


def test_one_command_per_step_with_the_codecs_bytes_at_the_later_of_sync_and_sensor(run, codec_check):
    frames, out, _ = run
    cmds = [f for f in frames if f["from"] == "Node1" and f["queued_ns"] >= T0]
    assert [f["id"] for f in cmds] == [CMD] * 5 and all(f["kind"] == "FD-BRS" for f in cmds)
    want = [bytes(CAT.encode_command(K, k, U_R, U_L).data) for k in range(5)]
    msg = CAT.message("command", K)
    assert want == [bytes(msg.encode({"u_R": U_R, "u_L": U_L, "step": k}, strict=True)) for k in range(5)]
    assert [bytes.fromhex(f["data"]) for f in cmds] == want
    assert codec_check([f"cmd {U_R!r} {U_L!r} {k}" for k in range(5)]) == [w.hex() for w in want]
    plant = [f for f in frames if f["from"] == "Node2"]
    for k, f in enumerate(cmds):  # queued at the delivery of the later of SYNC(k) and its valid SENS(k)
        sync_k = [p["t_ns"] for p in plant if p["id"] == SYNC and p["kind"] == "FD-BRS" and p["ext"] == 0
                  and bytes.fromhex(p["data"]) == bytes(CAT.encode_sync(k).data)]
        sens_k = [p["t_ns"] for p in plant if p["id"] == SENS
                  and bytes.fromhex(p["data"]) == bytes(CAT.encode_sensor(K, k, _sensor(k)).data)]
        assert len(sync_k) == 1 and len(sens_k) == 1
        assert f["queued_ns"] == max(sync_k[0], sens_k[0])
    last = CAT.decode(CAT.encode_sensor(K, 4, _sensor(4)))
    assert (out["v"], out["omega"]) == (last.fields["v"], last.fields["omega"])
    assert out["Syncs"] == 5 and out["Sensors"] == 5 and out["Commands"] == 5 and out["LastStep"] == 4
    assert out["Confirms"] == 3 * 2 + 5 and out["BusErrors"] == 0 and out["FormatErrors"] == 0


def test_frames_the_dbc_does_not_allow_are_rejected_and_other_ids_ignored(run):
    _, out, log = run
    rx = [(r["id"], r["kind"], r["dl"], r["verdict"]) for r in log if r["what"] == "rx" and r.get("op") == "frame"]
    rejected = [x for x in rx if x[3] == "rejected"]
    assert sorted(rejected) == sorted([(SYNC, "CAN", 8, "rejected"), (SENS, "FD-BRS", 24, "rejected"),
                                       (SENS, "FD-BRS", 32, "rejected")])
    assert out["Rejected"] == 3  # classic SYNC, 24-byte SENS, SENS with x raw -2^31
    import can

    bad = [f for f in _plant_schedule() if f.t_ns == T0 + 2_000_000 and f.id in (SYNC, SENS)][:3]
    cat = Catalog()
    assert [cat.decode(can.Message(arbitration_id=f.id, data=f.data, is_fd=f.fd, bitrate_switch=f.brs,
                                   is_extended_id=False)) for f in bad] == [None] * 3
    assert cat.rejects.counts == {"not_fd": 1, "wrong_length": 1, "out_of_range": 1}  # the Python decoder's reasons
    assert {x[0] for x in rx} == {SYNC, SENS}  # robot 1's SENS, the extended and remote frames: ignored, unlogged
    assert len(rx) == 5 + 5 + 3


def test_two_runs_and_the_link_order_give_the_same_frames(fmus, run):
    frames, out, _ = _run(fmus, reverse=True)
    assert frames == run[0] and out == run[1]


def test_parameters_outside_the_dbc_are_one_line_errors(fmus):
    for params, words in (({**PARAMS, "u_R": 70.0}, "u_R = 70, u_L = -4.25: outside the DBC range of CMD u_R, u_L"),
                          ({**PARAMS, "n_robots": 300}, "n_robots = 300, dt = 0.002: outside the DBC range of HELLO")):
        idle = build_node(fmus["dir"], "idle", [])  # its own name: "plant" stays built with its schedule
        s = LsBusSystem([("c", fmus["node"]), ("plant", idle)], [("c", "CanChannel", "plant", "CanChannel")],
                        100_000, params={"c": params})
        try:
            with pytest.raises(Exception):
                s.run(1_000_000)
            errors = [m for n, st, _, m in s.log if n == "c" and st >= 3]
            assert len(errors) == 1 and errors[0].startswith(words), errors
        finally:
            s.close()


def test_the_program_and_the_fmu_share_one_core(fmus, tmp_path):
    here = ROOT / "examples" / "c_node"
    gen = cb.generate(ROBOT)
    with zipfile.ZipFile(fmus["node"]) as z:
        for n in ("wmr_core.c", "wmr_core.h", "wmr_frames.h"):
            assert z.read(f"sources/{n}") == (here / n).read_bytes(), n
        for n in ("wmr.c", "wmr.h", "wmr_robot.h"):
            assert z.read(f"sources/{n}").decode() == gen[n], n
        assert b"rint(" in z.read("sources/wmr.c") and b"round(" not in z.read("sources/wmr.c")
        z.extractall(tmp_path / "u")
    src = tmp_path / "u" / "sources"
    from wmr_cosim.plant_fmus.build import _fmi_headers_dir

    p = subprocess.run(["gcc", "-fsyntax-only", "-std=c99", "-Wall", "-Wextra", "-Werror", "-I", str(src), "-I",
                        str(_fmi_headers_dir()), str(src / "cnode_fmu.c"), str(src / "wmr_core.c"),
                        str(src / "fmi3_layer.c")], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    if sys.platform.startswith("linux") and Path("/usr/include/linux/can/raw.h").is_file():
        exe = cb.build(ROBOT, tmp_path / "prog")  # the SocketCAN program: -Wall -Werror, with wmr_core.c
        assert (tmp_path / "prog" / "wmr.c").read_text() == gen["wmr.c"]
        if shutil.which("nm"):
            syms = subprocess.run(["nm", str(exe)], capture_output=True, text=True, check=True).stdout
            assert all(f" T {s}\n" in syms for s in ("wmr_core_receive", "wmr_core_tick", "wmr_core_init"))


def test_the_cli_builds_it_and_rebuilds_only_when_a_source_changes(fmus, tmp_path, monkeypatch, capsys):
    first = fmus["node"].stat().st_mtime_ns
    assert cb.main(["--fmu", "--robot", str(ROBOT), "--out", str(fmus["dir"])]) == 0  # validated, else exit 1
    assert capsys.readouterr().out.strip() == str(fmus["node"])
    assert fmus["node"].stat().st_mtime_ns == first  # nothing changed: not rebuilt
    copy, d = tmp_path / "c_node", tmp_path / "out"
    shutil.copytree(ROOT / "examples" / "c_node", copy)
    d.mkdir()
    stamp = fmus["node"].with_name(fmus["node"].name + ".json")
    for p in (fmus["node"], stamp):
        shutil.copy2(p, d / p.name)
    monkeypatch.setattr(cb, "HERE", copy)
    a = cb.build_fmu(d, ROBOT)
    assert a.stat().st_mtime_ns == first and (d / stamp.name).read_text() == stamp.read_text()  # the same inputs
    (copy / "wmr_core.c").write_text((copy / "wmr_core.c").read_text() + "/* changed */\n")
    assert cb.build_fmu(d, ROBOT) == a and (d / stamp.name).read_text() != stamp.read_text()  # a source changed
    with pytest.raises(CNodeBuildError, match="has no message .*HELLO_40.* for robot 41"):
        build_c_node_fmu(d, 41)


@pytest.mark.skipif(shutil.which("cmake") is None, reason="cmake not installed")
def test_it_is_a_source_code_fmu_fmpys_builder_compiles(fmus, tmp_path):
    from fmpy import extract
    from fmpy.build import build_platform_binary

    u = tmp_path / "u"
    extract(str(fmus["node"]), str(u))
    shutil.rmtree(u / "binaries")
    build_platform_binary(str(u.resolve()))  # from sources/buildDescription.xml alone
    assert [p.name for p in (u / "binaries").rglob("*.so")] == ["WMRCNode.so"]


def test_the_parameters_of_a_scenario_are_what_the_handshake_command_prints(capsys):
    import json

    from wmr_cosim.cosim.cli import main
    from wmr_cosim.cosim.scenario import load_scenario
    from wmr_cosim.cosim.hil.handshake import c_node_parameters

    path = ROOT / "scenarios" / "ring-32-local.toml"
    assert main(["handshake", "--json", str(path)]) == 0
    hs = json.loads(capsys.readouterr().out)
    assert c_node_parameters(load_scenario(path), 8.0, 4.0) == {
        "u_R": 8.0, "u_L": 4.0, "n_robots": hs["robots"], "dt": hs["dt_s"], "scenario_digest": int(hs["digest"], 16)}


def test_a_seeded_flood_is_rejected_exactly_where_the_socketcan_filter_passes_it(fmus):
    """The rule of tests/test_socketcan.py for the program: of frames no node may use, those that
    are standard data frames with the SYNC or SENS_02 ID are counted as rejected, the rest never
    reach it. The flood goes out between two valid steps, so the commands must still come."""
    import random

    import cantools

    rng = random.Random(25)
    db = cantools.database.load_file(str(cb.DBC))
    length = {m.frame_id: m.length for m in db.messages}
    known = sorted({SYNC, SENS, CAT.frame_id("sensor", 0), CAT.frame_id("command", K), HB})
    fd_lengths = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64]
    flood = []
    for i in range(60):
        kind, t = i % 5, T0 + 1_000_000 + 10_000 * i
        fid = rng.choice(known)
        if kind == 0:  # unknown ID
            fid = rng.choice([x for x in range(0x800) if x not in length])
            flood.append(NodeFrame(t, fid, bytes(rng.randrange(256) for _ in range(rng.choice(fd_lengths)))))
        elif kind == 1:  # catalog ID, another length
            n = rng.choice([x for x in fd_lengths if x != length[fid]])
            flood.append(NodeFrame(t, fid, bytes(n)))
        elif kind == 2:  # classic CAN
            flood.append(NodeFrame(t, fid, bytes(rng.randrange(9)), fd=False))
        elif kind == 3:  # extended ID with a catalog number
            flood.append(NodeFrame(t, fid, bytes(length[fid]), ext=True))
        else:  # remote
            flood.append(NodeFrame(t, fid, b"", fd=False, rtr=True))
    to_c = [f for f in flood if not f.ext and not f.rtr and f.id in (SYNC, SENS)]
    assert len(to_c) >= 5
    cat = Catalog()
    assert all(cat.decode(__import__("can").Message(arbitration_id=f.id, data=f.data, is_fd=f.fd)) is None
               for f in to_c)
    steps = [NodeFrame(T0 + k * 2_000_000, i, d) for k in (0, 1) for i, d in
             ((SYNC, bytes(CAT.encode_sync(k).data)), (SENS, bytes(CAT.encode_sensor(K, k, _sensor(k)).data)))]
    plant = build_node(fmus["dir"], "flood", steps + flood)
    s = LsBusSystem([("bus", fmus["bus"]), ("c", fmus["node"]), ("plant", plant)],
                    [("c", "CanChannel", "bus", "Node1"), ("plant", "CanChannel", "bus", "Node2")], 100_000,
                    params={"c": PARAMS}, logging_on=False)
    try:
        s.run(T0 + 25_000_000)  # the flood keeps the wire busy for a few ms: the second step waits for it
        assert [s.get("c", n) for n in ("Rejected", "Syncs", "Sensors", "Commands")] == [len(to_c), 2, 2, 2]
    finally:
        s.close()
