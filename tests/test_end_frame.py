"""The real-time END frame (cosim/hil/endframe.py) and the controller's HELLO before its warm-up.

Expectations from outside the code under test: cantools encoding and decoding END from the DBC,
the MAC recomputed here with hmac/hashlib from the key schedule of docs/security.md, the frames
a controller puts on a bus this test listens to (python-can's virtual bus, in this process),
and the wall clock (a controller with a 30 s idle timeout that exits within seconds of an END).
"""
from __future__ import annotations

import hashlib
import hmac
import json
import os
import threading
import time
import uuid
from pathlib import Path

import can
import cantools
import pytest

from wmr_cosim.bus.catalog import DBC_PATH, SECURED_DBC_PATH, Catalog
from wmr_cosim.bus.secoc import SecOC
from wmr_cosim.bus.url import open_bus
from wmr_cosim.cosim.hil.endframe import EndCodec, EndTap

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-cooperative.toml"
KEY = bytes(range(32))
NONCE = bytes.fromhex("0102030405060708")
DIGEST = 0x1234_5678_9ABC_DEF0


def _load(duration: float = 1.0, **overrides):
    from wmr_cosim.cosim.commands import _load as cli_load

    sc = cli_load(str(SCENARIO), duration, True)
    return sc.with_overrides(overrides) if overrides else sc


def _mac(key: bytes, nonce: bytes, fid: int, pdu: bytes, n: int = 8) -> bytes:
    """docs/security.md: K_s = HMAC(K, "wmr-cosim/secoc/session" || N), K_frame = HMAC(K_s, ".../command"),
    MAC = HMAC(K_frame, ID (2 B LE) || PDU)[:mac_bytes], zero-filled to the 8-byte field."""
    ks = hmac.new(key, b"wmr-cosim/secoc/session" + nonce, hashlib.sha256).digest()
    kf = hmac.new(ks, b"wmr-cosim/secoc/command", hashlib.sha256).digest()
    return hmac.new(kf, fid.to_bytes(2, "little") + pdu, hashlib.sha256).digest()[:n] + bytes(8 - n)


# ------------------------------------------------------------------------------------------
# the frame


@pytest.mark.parametrize("reason,code", [("complete", 0), ("error", 1), ("interrupted", 2)])
def test_end_frame_is_the_dbcs_and_signed_like_sync(reason, code):
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    m = db.get_message_by_name("END")
    got = EndCodec(Catalog(), DIGEST).encode(1234, reason)
    assert (got.arbitration_id, got.is_fd, got.is_extended_id, got.bitrate_switch) == (0x011, True, False, True)
    assert bytes(got.data) == bytes(m.encode({"steps": 1234, "reason": code, "digest": DIGEST & 0xFFFFFF}))
    assert m.decode(bytes(got.data), decode_choices=True)["reason"] == reason  # the DBC's value table
    sec = SecOC(KEY, 6, NONCE)
    signed = EndCodec(Catalog(secured=True), DIGEST, sec).encode(1234, reason)
    sm = cantools.database.load_file(str(SECURED_DBC_PATH), strict=True).get_message_by_name("END")
    assert sm.length == len(signed.data) == 16
    assert bytes(signed.data) == bytes(got.data) + _mac(KEY, NONCE, 0x011, bytes(got.data), 6)
    assert sm.decode(bytes(signed.data), decode_choices=False) == m.decode(bytes(got.data), decode_choices=False)


def test_an_end_is_obeyed_only_when_valid_and_every_refusal_is_counted():
    sec = SecOC(KEY, 8, NONCE)
    cat = Catalog(secured=True)
    good = EndCodec(cat, DIGEST, sec)
    tap = EndTap(EndCodec(cat, DIGEST, sec))
    forged = EndCodec(cat, DIGEST, SecOC(bytes(32), 8, NONCE)).encode(10, "complete")  # another key
    replayed = EndCodec(cat, DIGEST, SecOC(KEY, 8, bytes(8))).encode(10, "complete")  # another session
    unsigned = EndCodec(Catalog(), DIGEST).encode(10, "complete")  # the plain 8-byte frame
    bad_reason = can.Message(arbitration_id=0x011, is_fd=True, is_extended_id=False,
                             data=bytes(good.encode(10, "complete").data[:4]) + bytes([3]) + bytes(11))
    bad_reason = sec.sign_frame(bad_reason, 8)  # authentic, but reason 3 is outside the DBC's 0..2
    other = EndCodec(cat, DIGEST ^ 0x100, sec).encode(10, "complete")  # another scenario's plant side
    stale = good.encode(4, "complete")  # steps below the last step seen (5)
    assert not tap.offer(good.encode(10, "complete"), False, 5)  # before the handshake
    for msg in (forged, replayed, unsigned, bad_reason, other, stale):
        assert not tap.offer(msg, True, 5)
    assert tap.ended is None
    assert tap.refused == {"before_handshake": 1, "bad_mac": 2, "wrong_length": 1, "out_of_range": 1,
                           "other_scenario": 1, "stale": 1}
    assert tap.offer(good.encode(5, "error"), True, 5)  # a run that failed in step 5
    assert tap.ended == {"steps": 5, "reason": "error"} and tap.refused_total == 7
    # without authentication the plain frame is obeyed, a 16-byte one is not (its length)
    plain = EndTap(EndCodec(Catalog(), DIGEST))
    assert not plain.offer(forged, True, 0) and plain.refused == {"wrong_length": 1}
    assert plain.offer(unsigned, True, 0) and plain.ended == {"steps": 10, "reason": "complete"}
    # an authenticated controller without a session never takes an unsigned END
    assert EndCodec(cat, DIGEST, None, auth=True).check(good.encode(10, "complete"), 0) == (None, "bad_mac")


# ------------------------------------------------------------------------------------------
# a controller process (in a thread) against this test as its plant side


class _Controller:
    """`run_controller_process` in a thread on a virtual bus; this side listens on the same bus."""

    def __init__(self, sc, r: int = 0, monkeypatch=None, order=None, stats_path=None):
        from wmr_cosim.cosim.hil import controller as ctl

        self.url = f"virtual://end-{uuid.uuid4().hex[:8]}"
        self.bus = open_bus(self.url)
        self.sc, self.r = sc, r
        self.result: dict = {}
        if monkeypatch is not None:
            real = ctl.warm_up

            def warm_up(*a, **k):
                order.append(("warm-up begins", threading.get_ident()))
                out = real(*a, **k)
                order.append(("warm-up ends", threading.get_ident()))
                return out

            monkeypatch.setattr(ctl, "warm_up", warm_up)
            # every frame put on a virtual bus, in the order it was sent, with the sending thread: the
            # order of events as they happened (the times a receiver takes them at are not)
            from wmr_cosim.bus.virtual import FastVirtualBus

            real_send, cat = FastVirtualBus.send, Catalog()

            def send(bus, msg, timeout=None):
                order.append((("sent",) + (_kind(cat, msg) or ("?", None)), threading.get_ident()))
                return real_send(bus, msg, timeout)

            monkeypatch.setattr(FastVirtualBus, "send", send)

        def run():
            try:
                self.result["stats"] = ctl.run_controller_process(sc, r, self.url, idle_timeout=30.0,
                                                                  stats_path=stats_path)
            except BaseException as exc:  # noqa: BLE001 - reported by the test
                self.result["error"] = exc
            self.result["t_end"] = time.monotonic()

        self.thread = threading.Thread(target=run, daemon=True)
        self.thread.start()

    def frames(self, until, timeout: float = 60.0) -> list[tuple[float, can.Message]]:
        """Frames from the controller until `until(msg)` is true (or the timeout)."""
        out = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            out.append((time.monotonic(), msg))
            if until(msg):
                break
        return out

    def close(self):
        self.thread.join(10)
        self.bus.shutdown()


def _kind(cat, msg):
    fr = cat.decode(msg)
    return None if fr is None else (fr.kind, fr.fields.get("state"))


def test_a_controller_announces_itself_before_its_warm_up_and_exits_at_once_on_end(monkeypatch):
    from wmr_cosim.cosim.hil.handshake import handshake_digest

    sc = _load()
    order: list = []
    c = _Controller(sc, 0, monkeypatch, order)
    cat = Catalog()
    try:
        first = c.frames(lambda m: _kind(cat, m) == ("hello", None))
        assert first and _kind(cat, first[-1][1]) == ("hello", None)
        hello = cat.decode(first[-1][1]).fields
        assert (hello["hash"], hello["n_robots"]) == (handshake_digest(sc), 3)
        # the plant side's HELLO; the controller answers with "ready" heartbeats once warmed up
        c.bus.send(cat.encode_hello(None, 3, sc.run.dt, handshake_digest(sc)))
        rest = c.frames(lambda m: _kind(cat, m) == ("heartbeat", 1))
        assert rest
        me = threading.get_ident()
        ev = [e for e, tid in list(order) if tid != me]  # the controller's side, in the order it happened
        i_hello, i_begin, i_end = ev.index(("sent", "hello", None)), ev.index("warm-up begins"), ev.index("warm-up ends")
        i_ready = ev.index(("sent", "heartbeat", 1))
        assert i_hello < i_begin < i_end < i_ready, ev[:20]
        # one step, then an END of another scenario (ignored), then the END (obeyed at once)
        c.bus.send(cat.encode_sync(0))
        c.bus.send(cat.encode_sensor(0, 0, list(sc.robots[0].initial_pose()) + [0.0] * 4))
        assert c.frames(lambda m: _kind(cat, m) == ("command", None), 30.0)
        c.bus.send(EndCodec(cat, handshake_digest(sc) ^ 1).encode(1, "complete"))
        time.sleep(0.5)
        assert c.thread.is_alive()  # not obeyed
        t_sent = time.monotonic()
        c.bus.send(EndCodec(cat, handshake_digest(sc)).encode(1, "complete"))
        c.thread.join(10)
        assert not c.thread.is_alive() and "error" not in c.result, c.result
        assert c.result["t_end"] - t_sent < 15.0  # at once, not after its 30 s idle timeout (slack for a loaded CI machine)
        st = c.result["stats"]
        assert st["outcome"] == "end of run" and st["end_refused"] == 1
    finally:
        c.close()


def test_an_authenticated_controller_refuses_a_forged_end_and_obeys_the_sessions(tmp_path):
    from wmr_cosim.cosim.hil.handshake import handshake_digest, hello_frame

    key = tmp_path / "k.key"
    key.write_text(KEY.hex() + "\n")
    os.chmod(key, 0o600)
    sc = _load(**{"security.auth": True, "security.key_file": str(key)})
    c = _Controller(sc, 1, stats_path=tmp_path / "stats.json")
    cat = Catalog(secured=True)
    try:
        assert c.frames(lambda m: m.arbitration_id == cat.frame_id("hello", 1))
        d = handshake_digest(sc)
        sec = SecOC(KEY, sc.security.mac_bytes, NONCE)  # this run's session
        # all queued while it warms up, so they may come in one drain: the plant side's HELLO (the
        # session), two ENDs it must refuse, the session's END (a plant side that gave up at once)
        c.bus.send(hello_frame(cat, None, {"version": 1, "n_robots": 3, "dt": sc.run.dt, "hash": d}, sec))
        forged = can.Message(arbitration_id=0x011, is_fd=True, is_extended_id=False,
                             data=bytes(EndCodec(Catalog(), d).encode(0, "complete").data) + bytes(8))
        c.bus.send(forged)  # the right PDU with a zero MAC
        c.bus.send(EndCodec(cat, d, SecOC(KEY, sc.security.mac_bytes, bytes(8))).encode(0, "complete"))  # old session
        c.bus.send(EndCodec(cat, d, sec).encode(0, "interrupted"))
        c.thread.join(10)
        assert not c.thread.is_alive() and "error" not in c.result, c.result
        st = c.result["stats"]
        assert st["outcome"] == "end of run" and st["end_refused"] == 2
        full = json.loads((tmp_path / "stats.json").read_text())  # (the returned counters are the flat ones)
        assert full["end"] == {"steps": 0, "reason": "interrupted"} and full["end_refused_by_reason"] == {"bad_mac": 2}
    finally:
        c.close()


# ------------------------------------------------------------------------------------------
# the plant side: readiness, and END on its error path


def test_the_plant_side_waits_for_ready_and_sends_end_when_it_gives_up():
    """A controller that announced itself but never becomes ready: the plant side names it as not
    ready, and its END (reason error, 0 steps) is on the bus as it gives up."""
    from wmr_cosim.cosim.hil.handshake import handshake_digest
    from wmr_cosim.cosim.hil.plant import run_plant_process
    from wmr_cosim.cosim.hil.wallclock import ControllersMissing

    sc = _load(0.2)
    url = f"virtual://ready-{uuid.uuid4().hex[:8]}"
    cat = Catalog()
    d = handshake_digest(sc)
    probe = open_bus(url)
    stop = threading.Event()

    def controllers():  # robots 1 and 2 ready, robot 3 announced only
        while not stop.is_set():
            for r in range(3):
                probe.send(cat.encode_hello(r, 3, sc.run.dt, d))
                if r < 2:
                    probe.send(cat.encode_heartbeat(r, 0, "ready"))
            time.sleep(0.1)

    th = threading.Thread(target=controllers, daemon=True)
    th.start()
    try:
        with pytest.raises(ControllersMissing) as ei:
            run_plant_process(sc, url, start_timeout=1.5)
        stop.set()
        th.join(5)
        text = str(ei.value)
        assert "robot3 (announced itself, not ready yet" in text and "robot1" not in text and "robot2" not in text
        ends = []
        while (msg := probe.recv(0.2)) is not None:
            if msg.arbitration_id == 0x011:
                ends.append(msg)
        db = cantools.database.load_file(str(DBC_PATH))
        assert [db.decode_message(0x011, bytes(m.data), decode_choices=True) for m in ends] == [
            {"steps": 0, "reason": "error", "digest": d & 0xFFFFFF}]
    finally:
        stop.set()
        probe.shutdown()
