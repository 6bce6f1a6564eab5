"""shm://NAME (bus/shm.py): the shared-memory CAN FD bus between the processes of one machine.

Expectations are the frames sent (order, content, flags), python-can's own Message equality
of fields, counts that must add up (sent = received + lost), and the OS's view of the
processes (a killed host or participant)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid

import can
import pytest

from wmr_cosim.bus.shm import CHECK_S, ShmBus, ShmHost, shm_available, shm_path
from wmr_cosim.bus.url import BusUnavailableError, BusURLError, open_bus, parse_bus_url

pytestmark = pytest.mark.skipif(not shm_available()[0], reason=shm_available()[1])


def _name() -> str:
    return f"t-{uuid.uuid4().hex[:10]}"


def _fd(fid: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, is_fd=True, is_extended_id=False, **kw)


def _same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, bytes(a.data), a.is_fd, a.bitrate_switch, a.error_state_indicator, a.is_extended_id,
            a.is_remote_frame) == (b.arbitration_id, bytes(b.data), b.is_fd, b.bitrate_switch,
                                   b.error_state_indicator, b.is_extended_id, b.is_remote_frame)


def _drain(bus, n_max: int = 100_000) -> list[can.Message]:
    out = []
    while len(out) < n_max:
        m = bus.recv(0)
        if m is None:
            return out
        out.append(m)
    return out


def test_url_and_open_errors_are_one_line():
    assert parse_bus_url("shm://wmr") == ("shm", "wmr", None, None)
    with pytest.raises(BusURLError, match="NAME must be") as ei:
        open_bus("shm://a b")
    assert "\n" not in str(ei.value)
    name = _name()
    with pytest.raises(BusUnavailableError, match=rf"shm://{name}: no bus shm://{name} on this machine") as ei:
        open_bus(f"shm://{name}")
    assert "\n" not in str(ei.value)


def test_order_broadcast_and_fd_frames():
    """Every other handle gets every frame of a sender in the order sent, 64-byte FD frames and
    all flags intact; the sender gets none of its own; two senders interleave per sender in order."""
    with ShmHost(_name()) as host:
        a, b, c = (open_bus(host.url) for _ in range(3))
        try:
            sent = [_fd(0x100 + (i % 7), bytes((i + j) % 256 for j in range(64)), bitrate_switch=i % 2 == 0,
                        error_state_indicator=i % 3 == 0) for i in range(300)]
            sent.append(can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True))  # classic, 29-bit
            sent.append(_fd(0x7FF, b""))
            for m in sent:
                a.send(m)
            for rx in (b, c):
                got = _drain(rx)
                assert len(got) == len(sent)
                assert all(_same(g, s) for g, s in zip(got, sent))
                assert all(g.is_rx and g.channel == host.url for g in got)
            assert a.recv(0) is None
            # two senders: each one's frames in its order at every receiver
            for i in range(50):
                a.send(_fd(0x200, bytes([i])))
                b.send(_fd(0x300, bytes([i])))
            got = _drain(c)
            assert [m.data[0] for m in got if m.arbitration_id == 0x200] == list(range(50))
            assert [m.data[0] for m in got if m.arbitration_id == 0x300] == list(range(50))
            assert [m.data[0] for m in _drain(a)] == list(range(50))  # b's frames only
        finally:
            for bus in (a, b, c):
                bus.shutdown()


def test_oversize_frames_are_refused_and_counted():
    with ShmHost(_name()) as host:
        a, b = open_bus(host.url), open_bus(host.url)
        try:
            with pytest.raises(can.CanOperationError, match="65-byte frame 0x123 refused") as ei:
                a.send(_fd(0x123, bytes(65), check=False))
            assert "\n" not in str(ei.value)
            with pytest.raises(can.CanOperationError, match="classic CAN"):
                a.send(can.Message(arbitration_id=0x124, data=bytes(9), is_extended_id=False, check=False))
            assert a.refused == 2
            a.send(_fd(0x125, bytes(64)))  # the bus goes on
            got = _drain(b)
            assert [m.arbitration_id for m in got] == [0x125]
        finally:
            a.shutdown()
            b.shutdown()


def test_ring_overflow_is_counted_never_a_crash():
    """A receiver a whole ring behind a sender keeps the newest frames: received + lost = sent."""
    cap = 8
    with ShmHost(_name(), capacity=cap) as host:
        a, b = open_bus(host.url), open_bus(host.url)
        try:
            n = 50
            for i in range(n):
                a.send(_fd(0x10, i.to_bytes(2, "little")))
            got = [int.from_bytes(m.data, "little") for m in _drain(b)]
            assert len(got) + b.frames_lost == n
            assert got == list(range(n - len(got), n)) and 0 < len(got) < cap  # the newest, in order
            a.send(_fd(0x10, b"\xff\xff"))
            assert _drain(b)[0].data == b"\xff\xff" and b.frames_lost == n - len(got)  # caught up, nothing more lost
        finally:
            a.shutdown()
            b.shutdown()


def test_timed_receive_ends_at_its_timeout_and_wakes_on_a_frame():
    with ShmHost(_name()) as host:
        a, b = open_bus(host.url), open_bus(host.url)
        try:
            t = time.perf_counter()
            assert b.recv(0.05) is None
            waited = time.perf_counter() - t
            assert 0.05 <= waited < 1.0
            # a frame from another process ends a long wait early (the child's imports take seconds
            # on a loaded machine: the wait starts once it has opened the bus)
            child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
                import time, can
                from wmr_cosim.bus.url import open_bus
                bus = open_bus({host.url!r})
                print("ready", flush=True)
                time.sleep(0.3)
                bus.send(can.Message(arbitration_id=0x42, data=b"hi", is_fd=True, is_extended_id=False))
                bus.shutdown()
            """)], stdout=subprocess.PIPE, text=True)
            try:
                assert child.stdout.readline().strip() == "ready"
                t = time.perf_counter()
                m = b.recv(60.0)
                assert m is not None and m.arbitration_id == 0x42 and bytes(m.data) == b"hi"
                assert time.perf_counter() - t < 60.0
            finally:
                child.wait(30)
            assert child.returncode == 0
        finally:
            a.shutdown()
            b.shutdown()


def test_host_stopped_or_killed_is_seen_by_every_handle():
    # stop(): the handles see the closed flag at their next receive
    host = ShmHost(_name())
    a = open_bus(host.url)
    host.stop()
    assert not os.path.exists(host.path)
    with pytest.raises(can.CanOperationError, match="closed by its host"):
        a.recv(1.0)
    a.shutdown()
    # SIGKILL of a host process: within CHECK_S the handle raises, as a relay client does
    name = _name()
    proc = subprocess.Popen([sys.executable, "-m", "wmr_cosim.bus.shm", name], stderr=subprocess.PIPE, text=True)
    try:
        assert "hosting shm://" in proc.stderr.readline()
        b = open_bus(f"shm://{name}")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        t = time.perf_counter()
        with pytest.raises(can.CanOperationError, match=r"its host \(process \d+\) is gone"):
            b.recv(5.0)
        assert time.perf_counter() - t < 5.0
        b.shutdown()
        # the stale segment is replaced by the next host of that name
        with ShmHost(name) as again:
            open_bus(again.url).shutdown()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not os.path.exists(shm_path(name))


def test_a_participant_that_dies_is_counted_and_its_slot_reused():
    with ShmHost(_name(), slots=2) as host:
        a = open_bus(host.url)
        try:
            child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
                import os, signal, can
                from wmr_cosim.bus.url import open_bus
                bus = open_bus({host.url!r})
                bus.send(can.Message(arbitration_id=0x55, data=b"x", is_fd=True, is_extended_id=False))
                os.kill(os.getpid(), signal.SIGKILL)
            """)])
            child.wait(30)
            assert child.returncode == -signal.SIGKILL
            m = a.recv(10.0)
            assert m is not None and m.arbitration_id == 0x55
            time.sleep(CHECK_S * 1.5)
            assert a.recv(0.2) is None
            assert a.peers_lost == 1
            b = ShmBus(host.name)  # slots=2: only free because the dead one's slot is reused
            b.send(_fd(0x56, b"y"))
            assert a.recv(1.0).arbitration_id == 0x56
            b.shutdown()
        finally:
            a.shutdown()


def test_acceptance_filters_apply():
    with ShmHost(_name()) as host:
        a = open_bus(host.url)
        b = open_bus(host.url, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
        try:
            for fid in (0x99, 0x100, 0x101, 0x100):
                a.send(_fd(fid, b"\x00"))
            assert [m.arbitration_id for m in _drain(b)] == [0x100, 0x100]
        finally:
            a.shutdown()
            b.shutdown()
