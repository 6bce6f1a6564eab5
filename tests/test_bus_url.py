"""Bus URLs: virtual, remote (second OS process over 127.0.0.1), socketcan, malformed URLs."""
from __future__ import annotations

import socket
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import can
import pytest

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.url import (
    BusUnavailableError, BusURLError, open_bus, parse_bus_url, socketcan_available, start_remote_server,
)

ROOT = Path(__file__).resolve().parents[1]
CAT = Catalog()


def _fd(fid, data):
    return can.Message(arbitration_id=fid, data=data, is_fd=True, bitrate_switch=True, is_extended_id=False)


@pytest.mark.parametrize("url, fragment", [
    ("", "malformed bus URL"),
    ("vcan0", "malformed bus URL"),
    ("udp_multicast://239.0.0.1", "unknown bus URL scheme 'udp_multicast'"),
    ("virtual://", "NAME must be"),
    ("virtual://a b", "NAME must be"),
    ("remote://127.0.0.1", "expected remote://HOST:PORT"),
    ("remote://127.0.0.1:0", "port must be 1..65535"),
    ("remote://127.0.0.1:70000", "port must be 1..65535"),
    ("remote://:5000", "expected remote://HOST:PORT"),
    ("remote://[zz::1]:5000", "expected remote://HOST:PORT"),
    ("socketcan://", "IFNAME must be"),
    ("socketcan://averyveryverylongname", "IFNAME must be"),
])
def test_malformed_urls_are_one_line_errors(url, fragment):
    with pytest.raises(BusURLError) as ei:
        open_bus(url)
    msg = str(ei.value)
    assert fragment in msg and "\n" not in msg
    assert isinstance(ei.value, ValueError)


def test_parse_accepts_the_documented_forms():
    assert parse_bus_url("virtual://wmr") == ("virtual", "wmr", None, None)
    assert parse_bus_url("remote://127.0.0.1:54701") == ("remote", "ws://127.0.0.1:54701/", "127.0.0.1", 54701)
    assert parse_bus_url("remote://robot-hil.lan:54701/").channel == "ws://robot-hil.lan:54701/"
    assert parse_bus_url("remote://[::1]:9").channel == "ws://[::1]:9/"
    assert parse_bus_url("socketcan://vcan0") == ("socketcan", "vcan0", None, None)


def test_virtual_bus_carries_fd_frames_between_two_handles():
    url = f"virtual://t{uuid.uuid4().hex[:8]}"
    a, b = open_bus(url), open_bus(url)
    try:
        a.send(CAT.encode_segment(3, 9, 0, 1, bytes(range(59))))
        got = b.recv(1.0)
        assert got is not None and got.is_fd and got.bitrate_switch and len(got.data) == 64
        assert CAT.decode(got).fields["seq"] == 9
        assert a.recv(0) is None  # no echo of own frames by default
    finally:
        a.shutdown()
        b.shutdown()


def test_socketcan_is_unavailable_here_with_a_clear_message():
    ok, why = socketcan_available()
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.close()
        probe = True
    except (OSError, AttributeError):
        probe = False
    assert ok == probe
    if ok:
        pytest.skip("SocketCAN exists on this machine; the unavailable path cannot be checked here")
    with pytest.raises(BusUnavailableError) as ei:
        open_bus("socketcan://vcan0")
    assert "SocketCAN is unavailable on this machine" in str(ei.value) and "\n" not in str(ei.value)


@pytest.mark.socketcan
def test_socketcan_vcan0_fd_round_trip():  # pragma: no cover - needs a vcan0 with mtu 72
    a, b = open_bus("socketcan://vcan0"), open_bus("socketcan://vcan0")
    try:
        a.send(_fd(0x401, bytes(64)))
        got = b.recv(1.0)
        assert got is not None and got.is_fd and len(got.data) == 64
    finally:
        a.shutdown()
        b.shutdown()


def test_remote_without_server_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nobody listens once closed
    with pytest.raises(BusUnavailableError, match=f"127.0.0.1:{port}") as ei:
        open_bus(f"remote://127.0.0.1:{port}")
    assert "\n" not in str(ei.value)


def test_a_port_that_accepts_and_never_answers_is_a_clear_error_not_a_hang():
    """A TCP listener on 127.0.0.1 that is not a relay (or a hung one): python-can-remote's
    client would wait for its HTTP answer for ever; open_bus gives up after timeout + 5 s."""
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    port = srv.getsockname()[1]
    held = []
    th = threading.Thread(target=lambda: held.append(srv.accept()[0]), daemon=True)
    th.start()
    try:
        t0 = time.monotonic()
        with pytest.raises(BusUnavailableError, match=f"no answer from 127.0.0.1:{port} within 5.5 s") as ei:
            open_bus(f"remote://127.0.0.1:{port}", timeout=0.5)
        assert 5.5 <= time.monotonic() - t0 < 30.0 and "\n" not in str(ei.value)
    finally:
        for c in held:
            c.close()
        srv.close()


def test_server_refuses_non_loopback_addresses():
    with pytest.raises(BusURLError, match="only loopback"):
        start_remote_server(0, host="0.0.0.0")
    with pytest.raises(BusURLError, match="only loopback"):
        start_remote_server(0, host="192.168.1.10")


_ECHO = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[2])
    from wmr_cosim.bus.catalog import Catalog
    from wmr_cosim.bus.url import open_bus
    cat = Catalog()
    bus = open_bus(sys.argv[1])
    print("ready", flush=True)
    n = 0
    while n < 3:
        msg = bus.recv(10.0)
        if msg is None:
            sys.exit("timeout")
        fr = cat.decode(msg)
        if fr is None or fr.kind != "sensor":
            continue
        # controller-like reply: command carrying the sensor frame's step and x as u_R
        bus.send(cat.encode_command(fr.robot, fr.fields["step"], fr.fields["x"], -fr.fields["y"]))
        big = bytes(msg.data) + bytes(32)  # a 64-byte FD frame back
        bus.send(cat.encode_segment(fr.robot, fr.fields["step"], 0, 1, big[:59]))
        n += 1
    bus.shutdown()
""")


def test_remote_bus_with_a_second_os_process_exchanges_fd_frames():
    with start_remote_server(0, channel=f"t{uuid.uuid4().hex[:6]}") as srv:
        assert srv.url.startswith("remote://127.0.0.1:")
        child = subprocess.Popen([sys.executable, "-c", _ECHO, srv.url, str(ROOT)], stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        try:
            assert child.stdout.readline().strip() == "ready"
            bus = open_bus(srv.url)
            try:
                replies = []
                for k in range(3):
                    sent = CAT.encode_sensor(2, 100 + k, [0.5 + k, 1.25, 0, 0, 0, 0, 0, 0, 0])
                    bus.send(sent)
                    deadline = time.monotonic() + 10
                    got = []
                    while len(got) < 2 and time.monotonic() < deadline:
                        m = bus.recv(1.0)
                        if m is not None:
                            got.append(m)
                    assert len(got) == 2
                    replies.append((got, sent))
                for (cmd, seg), sent in replies:
                    fc = CAT.decode(cmd)
                    assert fc.kind == "command" and fc.robot == 2 and cmd.is_fd
                    step = CAT.decode(sent).fields["step"]
                    assert fc.fields["step"] == step
                    assert fc.fields["u_R"] == pytest.approx(CAT.decode(sent).fields["x"], abs=1e-3)
                    assert fc.fields["u_L"] == pytest.approx(-1.25, abs=1e-3)
                    assert seg.is_fd and seg.bitrate_switch and len(seg.data) == 64
                    fs = CAT.decode(seg)
                    assert fs.fields["payload"][:32] == bytes(sent.data)
            finally:
                bus.shutdown()
            assert child.wait(20) == 0, child.stderr.read()
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()


def test_remote_server_in_a_child_process_binds_loopback():
    srv = start_remote_server(0, channel="tproc", mode="process")
    try:
        a, b = open_bus(srv.url), open_bus(srv.url)
        try:
            a.send(_fd(0x010, bytes(4)))
            got = b.recv(5.0)
            assert got is not None and got.arbitration_id == 0x010 and got.is_fd
        finally:
            a.shutdown()
            b.shutdown()
        # the kernel's socket table: every listening socket on the server's port is bound to 127.0.0.1
        listening = _listening_addresses(srv.port)
        assert listening and set(listening) == {"127.0.0.1"}, listening
    finally:
        srv.stop()
    with pytest.raises(BusUnavailableError):
        open_bus(srv.url)


def _listening_addresses(port: int) -> list[str]:
    """Local addresses of the TCP sockets in LISTEN state on `port`, from /proc/net/tcp and tcp6
    (hex address and port; state 0A = LISTEN), for IPv4 and IPv6 alike."""
    import ipaddress

    found = []
    for name, size in (("tcp", 4), ("tcp6", 16)):
        table = Path("/proc/net") / name
        if not table.exists():
            continue
        for line in table.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr_hex, port_hex = local.split(":")
            if state != "0A" or int(port_hex, 16) != port:
                continue
            raw = bytes.fromhex(addr_hex)
            # the kernel prints each 32-bit word in host (little-endian) order
            raw = b"".join(raw[i:i + 4][::-1] for i in range(0, size, 4))
            ip = ipaddress.ip_address(raw)
            if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped:
                ip = ip.ipv4_mapped
            found.append(str(ip))
    return found


def test_listening_addresses_reads_the_kernel_table():
    """The /proc parser itself, against sockets of known addresses."""
    with socket.socket() as a:
        a.bind(("127.0.0.1", 0))
        port = a.getsockname()[1]
        assert _listening_addresses(port) == []  # bound, not listening
        a.listen()
        assert _listening_addresses(port) == ["127.0.0.1"]
    assert _listening_addresses(port) == []
    if socket.has_ipv6:
        try:
            b = socket.socket(socket.AF_INET6)
            b.bind(("::1", 0))
        except OSError:
            return
        with b:
            b.listen()
            assert _listening_addresses(b.getsockname()[1]) == ["::1"]


def test_the_readme_can0_bit_rates_are_the_bus_defaults():
    """The README's `ip link set can0 type can ...` line (not runnable here: no CAN controller) sets
    the [bus] defaults, in the kernel's documented form, with CAN FD on."""
    import re

    from wmr_cosim.bus.config import BusConfig

    text = (ROOT / "README.md").read_text()
    lines = [ln.strip() for ln in text.splitlines() if "ip link set can0 type can" in ln]
    assert len(lines) == 1, lines
    m = re.fullmatch(r"sudo ip link set can0 type can bitrate (\d+) dbitrate (\d+) fd on", lines[0])
    assert m, lines[0]
    cfg = BusConfig()
    assert (int(m.group(1)), int(m.group(2))) == (cfg.nominal_bitrate, cfg.data_bitrate)
    assert "sudo ip link set up can0" in text
