"""SocketCAN for real: python-can on vcan0/vcan1, the whole real-time stack over vcan0, candump,
a flood of malformed frames, and a foreign controller node in C built from the DBC.

Every test here is marked `socketcan`: it runs where the kernel has AF_CAN and vcan0/vcan1 exist,
and in CI inside the guest of `tools/vcan-guest` (`.ci/run`); elsewhere it skips with that reason.
The guest is an emulated CPU (QEMU TCG, 10-30x slower than this machine, not real time), so the
tests assert function, not latency: frames, flags, lengths, decoding (by cantools' own CLI, the
DBC's independent reader), counters, clean exits, and the C-driven robot's steady state against
the one derived below from the plant equations.

Expectations from outside the code under test: the CAN FD DLC table of ISO 11898-1, the frames
this test puts on the wire itself, candump's record of the wire, `cantools decode`, and the
analytic steady state of the DC-motor + friction model for constant voltages.
"""
from __future__ import annotations

import gzip
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import can
import numpy as np
import pytest

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.url import open_bus

pytestmark = pytest.mark.socketcan

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "bus" / "wmr.dbc"
BIN = Path(sys.executable).parent
WMR = [str(BIN / "wmr-cosim")] if (BIN / "wmr-cosim").exists() else [sys.executable, "-m", "wmr_cosim.cosim.cli"]
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)  # ISO 11898-1 CAN FD DLC -> length
CAT = Catalog()


def _fd(fid, data, brs=True, esi=False, ext=False):
    return can.Message(arbitration_id=fid, data=bytes(data), is_fd=True, bitrate_switch=brs,
                       error_state_indicator=esi, is_extended_id=ext)


def _recv_all(bus, timeout=0.5):
    out = []
    msg = bus.recv(timeout)
    while msg is not None:
        out.append(msg)
        msg = bus.recv(0.05)
    return out


@pytest.fixture
def pair():
    a, b = open_bus("socketcan://vcan0"), open_bus("socketcan://vcan0")
    yield a, b
    a.shutdown()
    b.shutdown()


# ------------------------------------------------------------------------------------------
# open_bus on vcan: CAN FD data, DLC rounding, BRS/ESI, filters, own messages, error frames


def test_fd_frames_of_every_length_arrive_intact_and_rounded_to_a_valid_dlc(pair):
    a, b = pair
    rng = np.random.default_rng(10)
    for n in range(65):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        a.send(_fd(0x123, data))
        got = b.recv(2.0)
        want = min(L for L in FD_LENGTHS if L >= n)  # the next length a CAN FD DLC can express
        assert got is not None and got.is_fd and not got.is_extended_id and got.arbitration_id == 0x123
        assert len(got.data) == want and got.dlc == want, n
        assert bytes(got.data) == data + bytes(want - n), n  # padded with zeros
    assert b.recv(0.1) is None


def test_brs_and_esi_flags_and_extended_ids_survive(pair):
    a, b = pair
    for brs in (False, True):
        for esi in (False, True):
            for ext, fid in ((False, 0x7FF), (True, 0x1ABCDE01)):
                a.send(_fd(fid, bytes(range(48)), brs=brs, esi=esi, ext=ext))
                got = b.recv(2.0)
                assert got is not None and got.is_fd
                assert (got.bitrate_switch, got.error_state_indicator, got.is_extended_id) == (brs, esi, ext)
                assert got.arbitration_id == fid and bytes(got.data) == bytes(range(48))
    # a classic frame stays classic on an FD bus
    a.send(can.Message(arbitration_id=0x10, data=b"\x01\x02", is_fd=False, is_extended_id=False))
    got = b.recv(2.0)
    assert got is not None and not got.is_fd and bytes(got.data) == b"\x01\x02"


def test_kernel_filters_pass_exactly_the_listed_ids():
    ids = [CAT.frame_id("sync", 0), CAT.frame_id("sensor", 1), CAT.frame_id("weight", 0)]
    filt = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    tx = open_bus("socketcan://vcan0")
    rx = open_bus("socketcan://vcan0", can_filters=filt)
    try:
        sent = list(range(0x000, 0x800, 7)) + ids
        for fid in sent:
            tx.send(_fd(fid, bytes(8)))
        tx.send(_fd(ids[0], bytes(8), ext=True))  # same number as an extended ID: not passed
        got = [m.arbitration_id for m in _recv_all(rx)]
        assert sorted(got) == sorted(f for f in sent if f in ids)
    finally:
        tx.shutdown()
        rx.shutdown()


def test_receive_own_messages_is_off_by_default_and_on_when_asked():
    quiet = open_bus("socketcan://vcan0")
    echo = open_bus("socketcan://vcan0", receive_own_messages=True)
    try:
        quiet.send(_fd(0x301, b"q" * 12))
        echo.send(_fd(0x302, b"e" * 12))
        assert [m.arbitration_id for m in _recv_all(quiet)] == [0x302]  # the other's frame only
        assert sorted(m.arbitration_id for m in _recv_all(echo)) == [0x301, 0x302]  # its own too
    finally:
        quiet.shutdown()
        echo.shutdown()


def test_error_frames_arrive_flagged_and_the_catalog_rejects_them(pair):
    a, b = pair
    # CAN_ERR_BUSOFF (0x40) with a controller-status byte, as a driver would report it
    a.send(can.Message(arbitration_id=0x40, is_error_frame=True, is_extended_id=False, data=bytes([0, 0, 4, 0, 0, 0, 0, 0])))
    got = b.recv(2.0)
    assert got is not None and got.is_error_frame and got.arbitration_id == 0x40
    cat = Catalog()
    assert cat.decode(got) is None and cat.rejects.as_dict().get("error_frame") == 1


def test_vcan1_is_a_separate_bus():
    a0, a1 = open_bus("socketcan://vcan0"), open_bus("socketcan://vcan1")
    b1 = open_bus("socketcan://vcan1")
    try:
        a0.send(_fd(0x111, bytes(4)))
        a1.send(_fd(0x222, bytes(64)))
        assert [m.arbitration_id for m in _recv_all(b1)] == [0x222]
    finally:
        for x in (a0, a1, b1):
            x.shutdown()


def test_a_burst_the_reader_is_late_for_is_kept_by_the_large_receive_buffer():
    """3000 frames sent while the receiver reads nothing (a process held up): every one arrives.
    The default buffer of a raw CAN socket (rmem_default, ~208 kB of ~0.8 kB per buffered frame)
    holds a few hundred; open_bus asks for 8 MiB. Without it the plant side lost weight segments
    in the emulated guest (fewer frames counted than candump saw on the wire)."""
    import socket as so

    from wmr_cosim.bus.url import SOCKETCAN_RCVBUF

    tx, rx = open_bus("socketcan://vcan0"), open_bus("socketcan://vcan0")
    try:
        got_buf = rx.socket.getsockopt(so.SOL_SOCKET, so.SO_RCVBUF)
        if os.geteuid() != 0 and got_buf < SOCKETCAN_RCVBUF:
            pytest.skip(f"not root: the receive buffer is capped at {got_buf} bytes (net.core.rmem_max)")
        assert got_buf >= SOCKETCAN_RCVBUF  # root (CI's guest): SO_RCVBUFFORCE
        n = 3000
        for i in range(n):
            tx.send(_fd(0x123, i.to_bytes(4, "little")))
        got = _recv_all(rx)
        assert [int.from_bytes(m.data[:4], "little") for m in got] == list(range(n))
    finally:
        tx.shutdown()
        rx.shutdown()


def test_an_interface_that_does_not_exist_is_a_one_line_error():
    from wmr_cosim.bus.url import BusUnavailableError

    with pytest.raises(BusUnavailableError, match="vcan7") as ei:
        open_bus("socketcan://vcan7")
    assert "\n" not in str(ei.value)


def _readme_socketcan_block() -> list[str]:
    text = (ROOT / "README.md").read_text()
    sec = text.split("SocketCAN, on a Linux host", 1)[1].split("```")[1]  # the code block after it
    return [ln.strip() for ln in sec.splitlines() if ln.strip().startswith("sudo ")]


def test_the_readme_vcan_commands_create_a_working_can_fd_interface():
    """The README's commands, run as written (root: without `sudo`), for a fresh interface name;
    `modprobe` from the guest's own module tree (this root filesystem has no /lib/modules for it)."""
    cmds = _readme_socketcan_block()
    assert cmds[0] == "sudo modprobe vcan" and len(cmds) == 4, cmds
    name = "vcan5"
    moddir = os.environ.get("WMR_VCAN_MODULES")
    modprobe = shutil.which("modprobe") or "/usr/sbin/modprobe"
    for c in cmds:
        argv = c.split("#")[0].split()[1:]
        if argv[0] == "modprobe":
            if moddir and Path(modprobe).exists():
                argv = [modprobe, "-d", moddir] + argv[1:]
            else:
                continue  # the host tool created vcan0 with the same module
        argv = [a.replace("vcan0", name) for a in argv]
        p = subprocess.run(argv, capture_output=True, text=True)
        assert p.returncode == 0, (argv, p.stderr)
    try:
        assert Path(f"/sys/class/net/{name}/mtu").read_text().strip() == "72"
        a, b = open_bus(f"socketcan://{name}"), open_bus(f"socketcan://{name}")
        try:
            a.send(_fd(0x401, bytes(range(64))))
            got = b.recv(2.0)
            assert got is not None and got.is_fd and bytes(got.data) == bytes(range(64))
        finally:
            a.shutdown()
            b.shutdown()
    finally:
        subprocess.run(["ip", "link", "del", name], capture_output=True)


# ------------------------------------------------------------------------------------------
# the whole stack over vcan0: `wmr-cosim plant`, two `wmr-cosim controller`, the C node for
# robot 3, candump recording, a flood of malformed frames during the run

DT = 0.1  # s: the guest (emulated CPU) follows 100 ms steps; at 10-50 ms the Python controllers miss 40-70 %
DURATION = 2.0
U_R, U_L = 8.0, 4.0  # V, the C node's constant command for robot 3
START_S = 240.0  # start-up allowance: Python, numpy, numba and python-can import slowly in the guest

SCENARIO = f"""
[run]
name = "vcan-stack"
duration = {DURATION}
dt = {DT}
record_period = {DT}

[bus]
url = "socketcan://vcan0"
weight_period = 0.1

[faults]
command_timeout = 0.0   # hold the last command: the guest misses deadlines, and robot 3 must see constant volts

[[robots]]
name = "robot1"

[[robots]]
name = "robot2"

[[robots]]
name = "robot3"
plant = {{ d_v = 0.0, d_w = 0.0 }}   # no disturbance: a constant input has a constant steady state
"""


def _flood_frames(seed: int = 10) -> list[can.Message]:
    """Frames that no node may use, by construction from the catalog: unknown IDs, catalog IDs
    with a length other than the DBC's, classic frames for these CAN FD messages, extended IDs,
    remote frames. Deterministic (seeded)."""
    rng = np.random.default_rng(seed)
    known = sorted({CAT.frame_id(kind, r) for kind in ("sync", "command", "sensor", "weight", "heartbeat")
                    for r in range(1 if kind == "sync" else 4)})
    import cantools

    db = cantools.database.load_file(str(DBC))
    length = {m.frame_id: m.length for m in db.messages}
    unknown = [i for i in range(0x800) if i not in length]
    out = []
    for k in range(160):
        kind = k % 5
        if kind == 0:  # unknown ID, valid FD length
            fid, n, fd, ext, rtr = int(rng.choice(unknown)), int(rng.choice(FD_LENGTHS)), True, False, False
        elif kind == 1:  # catalog ID, wrong length
            fid = int(rng.choice(known))
            n = int(rng.choice([L for L in FD_LENGTHS if L != length[fid]]))
            fd, ext, rtr = True, False, False
        elif kind == 2:  # catalog ID as a classic CAN frame
            fid, n, fd, ext, rtr = int(rng.choice(known)), int(rng.integers(0, 9)), False, False, False
        elif kind == 3:  # extended ID carrying a catalog number
            fid = int(rng.choice(known))
            n, fd, ext, rtr = length[fid], True, True, False
        else:  # remote frame for a catalog ID
            fid, n, fd, ext, rtr = int(rng.choice(known)), int(rng.integers(0, 9)), False, False, True
        data = b"" if rtr else rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        out.append(can.Message(arbitration_id=fid, data=data, dlc=n if rtr else None, is_fd=fd,
                               is_extended_id=ext, is_remote_frame=rtr, bitrate_switch=fd))
    return out


def _candump_line(m: can.Message) -> str:
    fid = f"{m.arbitration_id:08X}" if m.is_extended_id else f"{m.arbitration_id:03X}"
    if m.is_remote_frame:
        return f"{fid}#R{m.dlc}" if m.dlc else f"{fid}#R"
    if m.is_fd:
        return f"{fid}##{int(m.bitrate_switch) | (2 if m.error_state_indicator else 0):X}{bytes(m.data).hex().upper()}"
    return f"{fid}#{bytes(m.data).hex().upper()}"


def _parse_dump(path: Path) -> list[tuple[float, str]]:
    """(timestamp, frame text) of every line of a `candump -L` file."""
    out = []
    text = gzip.decompress(path.read_bytes()).decode() if path.suffix == ".gz" else path.read_text()
    for line in text.splitlines():
        m = re.match(r"\((\d+\.\d+)\)\s+\S+\s+(\S+)", line)
        if m:
            out.append((float(m.group(1)), m.group(2)))
    return out


def _frame_key(text: str) -> str:
    """candump frame text without the FD flags nibble's ESI/FDF bits (kernels differ on FDF) and
    without a remote frame's DLC (python-can's candump writer, bus.log, leaves it out)."""
    if "#R" in text:
        return text.split("#R")[0] + "#R"
    if "##" in text:
        fid, rest = text.split("##")
        return f"{fid}##{int(rest[0], 16) & 1}{rest[1:]}"
    return text


def _popen(argv, log: Path, **kw):
    f = open(log, "w")
    return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=log.parent, **kw)


def _stop(p: subprocess.Popen, sig=signal.SIGTERM, timeout=60.0) -> int:
    if p.poll() is None:
        p.send_signal(sig)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    return p.returncode


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """The SocketCAN demo script (examples/vcan/run.sh, as the README gives it) on this scenario:
    it starts candump, the plant side and the Python controllers of robots 1 and 2; this test adds
    the C node for robot 3 and, during the run, the flood. One run of the stack serves every test
    below: each Python process costs minutes of the guest's emulated CPU to start."""
    base = tmp_path_factory.mktemp("vcan-stack")
    sys.path.insert(0, str(ROOT / "examples" / "c_node"))
    try:
        from build import build as build_c_node
    finally:
        sys.path.pop(0)
    t0 = time.monotonic()
    (base / "scenario.toml").write_text(SCENARIO)
    flood = _flood_frames()
    # canplayer log: 4 ms apart, sent once the steps run
    (base / "flood.log").write_text("".join(f"({1000.0 + 0.004 * i:.6f}) vcan0 {_candump_line(m)}\n"
                                            for i, m in enumerate(flood)))
    demo = base / "demo"
    env = dict(os.environ, OUT=str(demo), WAIT=f"{START_S:g}", SCENARIO=str(base / "scenario.toml"),
               CONTROLLERS="1 2", WMR_PYTHON=sys.executable)
    if len(WMR) == 1:  # this interpreter's wmr-cosim (else the script's default, the checkout's .venv)
        env["WMR_COSIM"] = WMR[0]
    procs = {"script": _popen([str(ROOT / "examples" / "vcan" / "run.sh"), "vcan0"], base / "script.log", env=env)}
    flood_rc = {}
    try:
        # the C node is built while the Python processes start (the plant waits for its heartbeat)
        # (or prebuilt: $WMR_C_NODE, the binary `examples/c_node/build.py --robot 3` made from this
        # checkout, as .ci/run does on the host before the guest starts: gcc and the cantools code
        # generator take about 47 s of the emulated CPU that the Python processes need meanwhile)
        t = time.monotonic()
        prebuilt = os.environ.get("WMR_C_NODE")
        node = Path(prebuilt).resolve() if prebuilt else build_c_node(3, base / "c_node")
        assert node.is_file() and os.access(node, os.X_OK), node
        t_build = time.monotonic() - t
        # the node announces the scenario it was configured for (the start-up handshake), as
        # `wmr-cosim handshake scenario.toml` prints it: digest, robots, dt
        from wmr_cosim.cosim.hil.handshake import handshake_digest
        from wmr_cosim.cosim.scenario import load_scenario

        scn = load_scenario(base / "scenario.toml")
        hello = [f"{handshake_digest(scn):016x}", str(scn.n_robots), f"{scn.run.dt:g}"]
        deadline = time.monotonic() + 120
        while not (demo / "pids").exists():  # candump runs: the node's HELLOs are on its record
            assert procs["script"].poll() is None and time.monotonic() < deadline, (base / "script.log").read_text()
            time.sleep(0.1)
        # idle allowance from its own start: the plant's start-up (up to START_S, 200 s measured in a slow
        # CI run) and its wait for the Python controllers (up to START_S) come first
        procs["robot3"] = _popen([str(node), "vcan0", f"{U_R:g}", f"{U_L:g}", *hello, f"{2 * START_S:g}"],
                                 base / "c3.log")
        deadline = time.monotonic() + 2 * START_S + 120  # the plant's start-up, then its wait for the controllers
        while "present after" not in (demo / "plant.log").read_text() and time.monotonic() < deadline:
            assert procs["script"].poll() is None, (base / "script.log").read_text()[-3000:]
            time.sleep(0.1)
        t_start = time.monotonic() - t0
        # during the run: the seeded malformed frames (canplayer), an unknown-ID burst (cangen: 64 bytes,
        # the first one counting up),
        # and two frames by hand (cansend): a short sensor frame for robot 3, an FD SYNC of 3 bytes
        flood_rc["canplayer"] = subprocess.run(["canplayer", "-I", str(base / "flood.log")], timeout=60).returncode
        flood_rc["cangen"] = subprocess.run(["cangen", "vcan0", "-f", "-b", "-I", "7F0", "-L", "64", "-D", "i",
                                             "-g", "2", "-n", "50"], timeout=60).returncode
        flood_rc["cansend"] = [subprocess.run(["cansend", "vcan0", f], timeout=30).returncode
                               for f in ("082##1" + "00" * 8, "010##1" + "000102")]
        rc = {"script": procs["script"].wait(START_S + 300)}
        t_end = time.monotonic() - t0
        rc["robot3"] = _stop(procs["robot3"])  # the C node does not take END: stopped here
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    extra = [can.Message(arbitration_id=0x7F0, data=bytes([i & 0xFF]) + bytes(63), is_fd=True, bitrate_switch=True,
                         is_extended_id=False) for i in range(50)]
    extra += [_fd(0x082, bytes(8)), _fd(0x010, b"\x00\x01\x02")]
    print(f"vcan stack: C node built in {t_build:.1f} s, steps began after {t_start:.1f} s, script done after "
          f"{t_end:.1f} s", file=sys.stderr)
    return {"base": base, "dir": demo, "dump": demo / "candump.log", "rc": rc, "flood_rc": flood_rc, "flood": flood,
            "extra": extra, "out": demo / "run", "script": (base / "script.log").read_text(),
            "logs": {n: f.read_text() for n, f in
                     (("plant", demo / "plant.log"), ("robot1", demo / "controller1.log"),
                      ("robot2", demo / "controller2.log"), ("robot3", base / "c3.log"))}}


def _ctl(stack, k: int) -> dict:
    """Controller k's counters (`wmr-cosim controller --stats`, written by the demo script)."""
    return json.loads((stack["dir"] / f"controller{k}.json").read_text())


def _metrics(stack) -> dict:
    return json.loads((stack["out"] / "metrics.json").read_text())


def _c_stats(stack) -> dict:
    lines = [ln for ln in stack["logs"]["robot3"].splitlines() if ln.startswith("{")]
    assert lines, stack["logs"]["robot3"]
    return json.loads(lines[-1])


def test_the_stack_over_vcan0_ends_cleanly_with_a_complete_run_directory(stack):
    # the plant side exits 1 when a robot ran mostly (> 50 %) on held commands (issue 23 item 5): the
    # Python controllers under the emulated CPU of a loaded machine (up to 65 % measured)
    m = _metrics(stack)
    fr = m["realtime"]["deadline_miss_fraction_by_robot"]
    plant_rc = 1 if any(f > 0.5 for f in fr.values()) else 0
    assert m["failures"] == [f for f in m["failures"] if "ran on held commands" in f] and bool(m["failures"]) == bool(plant_rc)
    assert stack["flood_rc"] == {"canplayer": 0, "cangen": 0, "cansend": [0, 0]}
    script = stack["script"]
    assert "plant side ended after" in script and f"(exit {plant_rc})" in script, script[-3000:]
    for k in (1, 2):
        assert re.search(rf"^vcan-demo: controller {k} ended after [0-9.]+ s \(exit 0\)$", script, re.M), script[-3000:]
    assert stack["rc"]["robot3"] == 0, stack["logs"]["robot3"][-2000:]
    # the script's exit: 1, since its summary finds the flood's frames that the DBC does not decode
    # (and the plant side's 1 if it failed); every process it started has ended
    assert stack["rc"]["script"] == 1 and "vcan-demo: every process ended; a part failed" in script, script[-3000:]
    for pid in (stack["dir"] / "pids").read_text().split():  # candump, the plant side, 2 controllers
        cmdline = Path(f"/proc/{pid}/cmdline")
        assert not cmdline.exists() or str(stack["dir"]) not in cmdline.read_bytes().decode(errors="replace"), pid
    assert len((stack["dir"] / "pids").read_text().split()) == 4
    for name in ("metrics.json", "bus.log.gz", "trace.rrd", "trace.npz", "scenario.resolved.toml"):
        assert (stack["out"] / name).is_file() and (stack["out"] / name).stat().st_size > 0, name
    assert not list(stack["dir"].glob(".run.partial-*"))
    assert m["mode"] == "realtime" and m["steps"] == round(DURATION / DT) and m["complete"]
    assert m["realtime"]["bus_url"] == "socketcan://vcan0"
    for k in (1, 2):
        st = _ctl(stack, k)
        # the plant side's END frame ended them (cosim/hil/endframe.py), before the script's end wait
        assert st["outcome"] == "end of run" and st["end"] == {"steps": m["steps"], "reason": "complete"}, st


def test_the_demo_summary_counts_the_capture_as_cantools_decodes_it(stack):
    """The script's summary (examples/vcan/summary.py) against this test's own reading of candump's
    capture through the DBC with cantools: the frames per kind, the flood's frames that do not
    decode, and the one END."""
    import cantools

    db = cantools.database.load_file(str(DBC))
    kinds, bad = Counter(), Counter()
    for _, text in _parse_dump(stack["dump"]):
        if "#R" in text:
            continue
        fid, sep, rest = text.partition("##")
        if not sep:  # a classic frame: ID#data
            fid, _, rest = text.partition("#")
        data = bytes.fromhex(rest[1:] if sep else rest)
        try:
            msg = db.get_message_by_frame_id(int(fid, 16))
        except KeyError:
            msg = None
        if msg is None or msg.is_extended_frame != (len(fid) == 8):
            bad["unknown ID"] += 1
            continue
        try:
            msg.decode(data)
        except Exception:  # noqa: BLE001
            bad[f"{msg.name}: does not decode"] += 1
            continue
        kinds[msg.name.split("_")[0]] += 1
    script = stack["script"]
    for kind, n in kinds.items():
        assert re.search(rf"^  {kind}\s+{n}\b", script, re.M), (kind, n, script[-3000:])
    assert bad["unknown ID"] >= 50  # cangen's burst at least
    for why, n in bad.items():
        assert f"  not decoded: {why}: {n}\n" in script, (why, n, script[-3000:])
    steps = _metrics(stack)["steps"]
    assert kinds["END"] == 1 and f"END: the plant side ended the run after {steps} steps (complete)" in script


def test_every_robot_gets_valid_commands_for_most_steps(stack):
    """Function, not latency: every controller answered (about) every SYNC with a valid command for
    that step, on the wire; the plant applied commands of every robot in time for some steps. How
    many (deadline misses) depends on how busy the machine under the emulated CPU is: 0-30 % for the
    Python controllers on a quiet machine, up to 65 % at load average 10 (measured); printed, not
    asserted. The C node answers within the step (0-1 misses measured)."""
    import cantools

    db = cantools.database.load_file(str(DBC))
    m = _metrics(stack)
    rt, steps = m["realtime"], m["steps"]
    for k in (1, 2):
        st = _ctl(stack, k)
        assert st["commands_sent"] >= steps - 1
    c = _c_stats(stack)
    assert c["syncs"] >= steps - 1 and c["commands"] == c["syncs"]
    flood = Counter(_frame_key(_candump_line(f)) for f in stack["flood"] + stack["extra"])
    for r in range(3):
        cmd = db.get_message_by_name(f"CMD_{r:02d}")
        got = set()
        for _, text in _parse_dump(stack["dump"]):
            fid, _, rest = text.partition("##")
            if fid == f"{cmd.frame_id:03X}" and len(rest) == 1 + 2 * cmd.length and flood[_frame_key(text)] == 0:
                d = cmd.decode(bytes.fromhex(rest[1:]))  # cantools: in range, finite by construction
                assert abs(d["u_R"]) <= 65.534 and abs(d["u_L"]) <= 65.534
                got.add(int(d["step"]))
        assert len(got & set(range(steps))) >= 0.9 * steps, (r, sorted(got))
        assert rt["deadline_misses_by_robot"][f"robot{r + 1}"] < steps, rt["deadline_misses_by_robot"]
    assert rt["deadline_misses_by_robot"]["robot3"] <= 0.25 * steps, rt["deadline_misses_by_robot"]
    print(f"deadline misses at dt = {DT:g} s in the guest: {rt['deadline_misses_by_robot']} of {steps} steps",
          file=sys.stderr)


def test_weights_are_exchanged_and_accepted_over_vcan0(stack):
    m = _metrics(stack)
    st = {k: _ctl(stack, k) for k in (1, 2)}
    expected = round(DURATION / 0.1)
    for k in (1, 2):
        assert abs(st[k]["weight_exchanges"] - expected) <= 2, st[k]
        assert st[k]["weight_frames_sent"] > 0
        assert m["realtime"]["weight_frames_seen_by_robot"][f"robot{k}"] > 0
    # robots 1 and 2 are neighbours (path graph 1 - 2 - 3): each takes in the other's arrays
    assert st[1]["weight_arrays_accepted"] >= expected // 2 and st[2]["weight_arrays_accepted"] >= expected // 2


def test_candump_of_the_run_decodes_with_cantools_and_matches_the_plant_counts(stack):
    dump = _parse_dump(stack["dump"])
    ours = Counter(_frame_key(_candump_line(m)) for m in stack["flood"] + stack["extra"])
    seen = Counter(_frame_key(t) for _, t in dump)
    assert not ours - seen, "some injected frames are missing from the dump"
    # the run's own frames: everything else on the wire
    left = Counter(ours)
    run_lines = []
    for ts, text in dump:
        key = _frame_key(text)
        if left[key] > 0:
            left[key] -= 1
            continue
        run_lines.append((ts, text))
    # cantools decodes every frame with the DBC (its library, in this process: a second Python
    # importing cantools costs a minute of the emulated CPU, and `cantools decode` on a candump
    # log is tested on the host, test_bus_log.py)
    import cantools

    db = cantools.database.load_file(str(DBC), strict=True)
    pat = re.compile(r"(SYNC|CMD_\d\d|SENS_\d\d|WSEG_\d\d|HB_\d\d|HELLO|HELLO_\d\d|END)")
    out, bad = [], []
    for _, text in run_lines:
        fid, sep, rest = text.partition("##")
        data = bytes.fromhex(rest[1:]) if sep else bytes.fromhex(text.partition("#")[2])
        try:
            msg = db.get_message_by_frame_id(int(fid, 16))
            msg.decode(data)  # every signal in range for its length
        except (KeyError, ValueError, cantools.database.DecodeError) as e:
            bad.append((text, e))
            continue
        out.append(msg.name)
    # every frame is one of the catalog's, the start-up HELLOs of the handshake included
    assert not bad, bad[:5]
    assert len(out) == len(run_lines) and all(pat.fullmatch(n) for n in out), [n for n in out if not pat.fullmatch(n)][:5]
    names = Counter(n.split("_")[0] for n in out)
    m = _metrics(stack)
    steps = m["steps"]
    assert names["SYNC"] == steps and names["SENS"] == 3 * steps  # sent by the plant, every one on the wire
    assert names["HELLO"] >= 1 + 3  # the plant's and every controller's (Python and C) handshake
    assert names["END"] == 1  # the plant side's end of the run, once
    # per kind, the plant saw at least what candump saw between its first and last SYNC and at most
    # what candump saw in all (flood frames included): its counters start just before the first SYNC
    # and end after the last step, whose end is not on the wire
    frames = m["bus"]["frames"]
    t_sync = [ts for ts, t in run_lines if t.startswith("010##")]
    t_lo, t_hi = t_sync[0], t_sync[-1]
    def kind(text):  # as the plant side counts: by the ID's number (python-can's arbitration_id)
        k = CAT.kind_of(int(text.split("#")[0], 16))
        return k[0] if k is not None else "other"

    window = Counter(kind(t) for ts, t in dump if t_lo <= ts <= t_hi)
    everything = Counter(kind(t) for ts, t in dump)
    for k in ("sync", "sensor", "command", "weight", "other"):
        assert window[k] <= frames.get(k, 0) <= everything[k], (k, frames, window, everything)
    assert frames["command"] >= 3 * (steps - 1) and frames["weight"] > 0
    # and every frame of the plant's own candump log (bus.log.gz) is one candump saw on vcan0
    plant_log = Counter(_frame_key(t) for _, t in _parse_dump(stack["out"] / "bus.log.gz"))
    assert not plant_log - seen


def test_malformed_frames_are_counted_and_rejected_and_nothing_crashes(stack):
    m = _metrics(stack)
    flood = stack["flood"] + stack["extra"]
    # the C node's kernel filter passes standard data frames with the SYNC or SENS_02 ID; each
    # injected one is malformed (wrong length or classic CAN), so each is counted, none used
    to_c = [f for f in flood if not f.is_extended_id and not f.is_remote_frame
            and f.arbitration_id in (CAT.frame_id("sync", 0), CAT.frame_id("sensor", 2))]
    assert len(to_c) >= 3
    assert _c_stats(stack)["rejected"] == len(to_c)
    # the plant side takes every frame (no filter) and counts as rejected each one with an unknown ID,
    # a weight or heartbeat ID (malformed, or of a robot the scenario does not have) and a malformed
    # command of a scenario robot; SYNC and sensor IDs are its own, commands of other robots "foreign"
    def counted(f):
        k = CAT.kind_of(f.arbitration_id)
        return k is None or k[0] in ("weight", "heartbeat") or (k[0] == "command" and k[1] < 3)

    assert m["bus"]["rejected_total"] == sum(map(counted, flood)), m["bus"]["rejected_frames"]
    for k in (1, 2):
        st = _ctl(stack, k)
        assert st["rejected_frames"] > 0  # SYNC / own sensor / neighbour weight IDs in the flood


def _steady_state(p: dict, u_r: float, u_l: float) -> tuple[float, float]:
    """v, omega at rest of the derivatives for constant voltages, derived from the plant equations
    (L_a = 0: i = (u - k_b n_g omega_wheel) / r_a; tau = n_g k_tau i; omega_R,L = (v +- R omega) / r):
        m v'     = (tau_R + tau_L) / r - b_v v - f_v sign v            = 0
        J omega' = R (tau_R - tau_L) / r - b_w omega - f_w sign omega  = 0
    With K = n_g k_tau / (r r_a) and g = k_b n_g, both are linear in v and omega:
        K (u_R + u_L) - 2 K g v / r = b_v v + f_v
        R K (u_R - u_L) - 2 K g R^2 omega / r = b_w omega + f_w   (v, omega > 0 here)."""
    K = p["n_g"] * p["k_tau"] / (p["r"] * p["r_a"])
    g = p["k_b"] * p["n_g"]
    v = (K * (u_r + u_l) - p["f_v"]) / (p["b_v"] + 2 * K * g / p["r"])
    w = (p["R"] * K * (u_r - u_l) - p["f_w"]) / (p["b_w"] + 2 * K * g * p["R"] ** 2 / p["r"])
    assert v > 0 and w > 0
    return v, w


def test_the_c_node_drives_robot3_to_the_analytic_steady_state(stack):
    """A controller that is not ours, compiled from the DBC, drives the simulated plant: robot 3's
    measured v and omega at the end match the steady state of the plant equations for the
    voltages on the wire (decoded by cantools from candump's record), within 1 %."""
    import cantools
    import tomllib

    db = cantools.database.load_file(str(DBC))
    cmd = db.get_message_by_name("CMD_02")
    volts = set()
    for _, text in _parse_dump(stack["dump"]):
        fid, _, rest = text.partition("##")
        if fid == f"{cmd.frame_id:03X}" and len(rest) == 1 + 2 * cmd.length:
            d = cmd.decode(bytes.fromhex(rest[1:]))
            volts.add((d["u_R"], d["u_L"]))
    assert len(volts) == 1, volts  # one constant command, every step
    (u_r, u_l), = volts
    assert u_r == pytest.approx(U_R, abs=0.002) and u_l == pytest.approx(U_L, abs=0.002)
    resolved = tomllib.loads((stack["out"] / "scenario.resolved.toml").read_text())
    p = resolved["robots"][2]["plant"]
    assert p["d_v"] == 0 and p["d_w"] == 0 and p["L_a"] == 0 and p["u_max"] == 0
    v_ss, w_ss = _steady_state(p, u_r, u_l)
    # the measured state: robot 3's sensor frames on the wire (candump), decoded by cantools
    sens = db.get_message_by_name("SENS_02")
    steps = _metrics(stack)["steps"]
    meas = {}
    for _, text in _parse_dump(stack["dump"]):
        fid, _, rest = text.partition("##")
        if fid == f"{sens.frame_id:03X}" and len(rest) == 1 + 2 * sens.length:
            d = sens.decode(bytes.fromhex(rest[1:]))
            meas[int(d["step"])] = (d["v"], d["omega"])
    assert sorted(meas) == list(range(steps))
    from wmr_cosim.cosim.records.trace import Trace

    tr = Trace.load_npz(stack["out"] / "trace.npz")
    u = tr.u[2]  # (samples, 2): the voltages the plant applied
    on = np.flatnonzero(np.abs(u[:, 0] - u_r) < 1e-9)
    assert on.size and np.all(np.abs(u[on[0]:] - [u_r, u_l]) < 1e-9)  # once applied, held to the end
    # steady: the last 0.5 s, after at least 1 s (12 time constants of omega, 33 of v) of that command
    t_on = tr.t[on[0]]
    last = [k for k in range(steps) if k * DT >= DURATION - 0.5]
    assert last and last[0] * DT - t_on >= 1.0, t_on
    v = np.array([meas[k][0] for k in last])
    w = np.array([meas[k][1] for k in last])
    assert np.all(np.abs(v / v_ss - 1) < 0.01), (v, v_ss)
    assert np.all(np.abs(w / w_ss - 1) < 0.01), (w, w_ss)
    # the pose in the trace agrees: theta advances by omega dt per step
    sel = tr.t >= DURATION - 0.5 - 1e-9
    dtheta = np.diff(tr.theta[2][sel]) / np.diff(tr.t[sel])
    assert np.all(np.abs(dtheta / w_ss - 1) < 0.01), dtheta
    # and the node itself read the same state from its sensor frames (the DBC's layout, in C)
    c = _c_stats(stack)
    assert c["v"] == pytest.approx(v_ss, rel=0.01) and c["omega"] == pytest.approx(w_ss, rel=0.01)
