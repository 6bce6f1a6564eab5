"""FastVirtualBus behaves as python-can's virtual bus (interoperable, independent copies)."""
import can

from wmr_cosim.bus import open_bus
from wmr_cosim.bus.virtual import FastVirtualBus

FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "is_fd",
          "bitrate_switch", "error_state_indicator")


def _msg(i=0x123, n=64):
    return can.Message(arbitration_id=i, is_extended_id=False, is_fd=True, bitrate_switch=True,
                       data=bytes((i + k) % 256 for k in range(n)), timestamp=12.5)


def test_interoperates_with_plain_virtual_bus_both_ways():
    fast = open_bus("virtual://interop-test")
    plain = can.Bus(interface="virtual", channel="interop-test", fd=True)
    try:
        assert isinstance(fast, FastVirtualBus)
        m = _msg()
        fast.send(m)
        got = plain.recv(1.0)
        # what a plain virtual sender would have delivered
        for f in FIELDS:
            assert getattr(got, f) == getattr(m, f)
        assert bytes(got.data) == bytes(m.data) and got.channel == "interop-test" and got.is_rx
        assert got.timestamp == 12.5  # simulated time preserved
        plain.send(_msg(0x42, 8))
        back = fast.recv(1.0)
        assert back.arbitration_id == 0x42 and bytes(back.data) == bytes(_msg(0x42, 8).data)
        assert fast.recv(0) is None and plain.recv(0) is None
    finally:
        fast.shutdown()
        plain.shutdown()


def test_receivers_get_independent_copies_and_own_messages_only_if_asked():
    tx = open_bus("virtual://copy-test")
    rx1 = open_bus("virtual://copy-test")
    rx2 = open_bus("virtual://copy-test", receive_own_messages=True)
    try:
        m = _msg()
        tx.send(m)
        a, b = rx1.recv(0), rx2.recv(0)
        a.data[0] ^= 0xFF
        assert b.data[0] == m.data[0] and bytes(b.data) == bytes(m.data)
        assert tx.recv(0) is None  # no echo by default
        rx2.send(_msg(0x7))
        echo = rx2.recv(0)
        assert echo.arbitration_id == 0x7 and not echo.is_rx
        assert rx1.recv(0).arbitration_id == 0x7
    finally:
        for b in (tx, rx1, rx2):
            b.shutdown()


def test_timed_receive_returns_after_its_timeout():
    import time
    b = open_bus("virtual://timed-recv")
    try:
        for timeout in (1e-6, 1e-4, 0.02):
            t0 = time.perf_counter()
            assert b.recv(timeout) is None
            assert time.perf_counter() - t0 < timeout + 0.5
    finally:
        b.shutdown()
