"""Issue 23 items 1-3: with `[security] auth = true` a process on the bus without the key can
no longer steer a controller, replay one run's frames into another, or stop a run with a HELLO.

Each test fails on the code before the fix (said in its docstring, and checked by running it
there), and compares with expectations the code under test did not produce: MACs recomputed
with `hmac`/`hashlib` from the key file and the documented derivation (docs/security.md),
frame layouts read with cantools from the secured DBC, a *decoy* run whose forged frames have
the same ID, length and time but a step the node discards anyway (so the same bus timing:
bit-identical traces), the clean run, and the Python weight receiver (tests/oracles) driven
with the same frames as the compiled one (`weights_twins`).
"""
from __future__ import annotations

import hashlib
import hmac
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from wmr_cosim.bus.catalog import SECURED_DBC_PATH, Catalog
from wmr_cosim.bus.compiled.weights import outcome_rows, rejects_dict
from wmr_cosim.bus.secoc import SecOC, load_key
from wmr_cosim.cosim.faults import ORIGIN_INJECT
from wmr_cosim.cosim.hil.controller import _HelloTap
from wmr_cosim.cosim.hil.handshake import ScenarioMismatch, handshake_digest
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import load_scenario
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.step.nodeview import make_node

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
KEY_HEX = "00112233445566778899aabbccddeeff0123456789abcdeffedcba9876543210"
DT = 0.002
ORIGIN_MASTER = -1


@pytest.fixture(scope="module")
def key_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("key") / "wmr.key"
    p.write_text(KEY_HEX + "\n")
    p.chmod(0o600)
    return p


def scenario(key_file, duration: float = 0.3, **over):
    sc = fit_window(load_scenario(COOP).replace_run(duration=duration, record_period=DT))
    return sc.with_overrides({"security.auth": True, "security.key_file": str(key_file), **over})


# -- the derivation of docs/security.md, written again with hmac/hashlib ---------------------------

def session_keys(key: bytes, nonce: bytes) -> tuple[bytes, bytes]:
    ks = hmac.digest(key, b"wmr-cosim/secoc/session" + nonce, "sha256")
    return hmac.digest(ks, b"wmr-cosim/secoc/command", "sha256"), hmac.digest(ks, b"wmr-cosim/secoc/weights", "sha256")


def lockstep_nonce(sc) -> bytes:
    return hashlib.sha256(b"wmr-cosim lockstep session" + handshake_digest(sc).to_bytes(8, "little")
                          + int(sc.run.seed).to_bytes(8, "little")).digest()[:8]


def frame_mac(kc: bytes, fid: int, pdu: bytes, mac_bytes: int = 8) -> bytes:
    return hmac.digest(kc, fid.to_bytes(2, "little") + pdu, "sha256")[:mac_bytes] + bytes(8 - mac_bytes)


def run(sc, forge=None, taps=()):
    """A lockstep run; `forge(k)` frames are injected before step k (queued ahead of SYNC(k) and the
    step's sensor frames); `taps` see every delivered frame."""
    with Cosimulation(sc) as sim:
        for t in taps:
            sim.tap(t)
        n_inj = 0
        while sim.k < sim.n_steps:
            k = sim.k
            msgs = list(forge(k)) if forge is not None else []
            if msgs:
                n_inj += sim.inject(msgs, origin=ORIGIN_INJECT)
            sim.run(until_step=k + 1)
        return {"trace": sim.trace.truncated(), "bridge": sim.bridge, "nodes": sim.nodes,
                "report": sim.fault_report(), "injected": n_inj}


def same_motion(a, b) -> None:
    ta, tb = a["trace"], b["trace"]
    assert ta.n == tb.n > 0
    for name in ("x", "y", "theta", "u", "i"):
        np.testing.assert_array_equal(getattr(ta, name), getattr(tb, name), err_msg=name)


# -- the secured frames, byte for byte ------------------------------------------------------------

def test_sync_sensor_heartbeat_and_command_frames_carry_the_session_mac(key_file):
    """Every SYNC (12 B), sensor (48 B), heartbeat (16 B) and command (16 B) frame of a lockstep run
    carries HMAC(K_c, ID || PDU)[:8] after its PDU, K_c from the lockstep session of the scenario and
    seed; the PDU decodes with cantools from the secured DBC. Before the fix SYNC was 4 B, sensor
    frames 32 B and heartbeats 8 B, without a MAC."""
    sc = scenario(key_file, 0.2)
    kc, _ = session_keys(load_key(key_file), lockstep_nonce(sc))
    db = cantools.database.load_file(str(SECURED_DBC_PATH))
    pdu = {"SYNC": 4, "SENS": 32, "HB": 8, "CMD": 8}
    seen: dict[str, int] = {}

    def tap(origin, msg):
        m = db.get_message_by_frame_id(msg.arbitration_id)
        kind = m.name.split("_")[0]
        if kind not in pdu:
            return
        data = bytes(msg.data)
        p = pdu[kind]
        assert len(data) == m.length == {"SYNC": 12, "SENS": 48, "HB": 16, "CMD": 16}[kind]
        assert data[p:p + 8] == frame_mac(kc, msg.arbitration_id, data[:p]), kind
        assert data[p + 8:] == bytes(len(data) - p - 8)
        step = db.decode_message(msg.arbitration_id, data)["step"]
        if kind in ("SYNC", "SENS"):
            assert origin == ORIGIN_MASTER
        assert 0 <= step < sc.run.n_steps
        seen[kind] = seen.get(kind, 0) + 1

    run(sc, taps=[tap])
    n, R = sc.run.n_steps, sc.n_robots
    assert seen["SYNC"] == n and seen["SENS"] == R * n and seen["CMD"] == R * n and seen["HB"] >= R


# -- item 1: a forged sensor frame ahead of the genuine one ---------------------------------------

def test_a_forged_sensor_frame_ahead_of_the_genuine_is_a_bad_mac_and_changes_nothing(key_file):
    """The issue's attack: before every step k a keyless process sends robot 1's sensor frame for
    step k (the last genuine one, pose shifted 0.3 m, step k), queued ahead of the plant's. Before
    the fix the node took it (robot 1 crossed its barrier hundreds of times; the genuine frame was
    then "stale"). Now: a bad MAC per forged frame, no barrier crossing, no stale genuine frame, and
    the trace bit-identical to a decoy run with the same frames at step k - 1 (the same bus timing;
    a step the node discards in any case)."""
    sc = scenario(key_file)
    cat = Catalog(secured=True)
    sens_id = cat.frame_id("sensor", 0)
    last: dict[str, dict] = {}

    def tap(origin, msg):
        if origin == ORIGIN_MASTER and msg.arbitration_id == sens_id:
            last["f"] = cat.decode(msg).fields

    def forger(shift_step: int):
        def forge(k):
            if "f" not in last:
                return []
            f = dict(last["f"])
            f["x"] += 0.3
            msg = cat.encode_sensor(0, max(0, k - shift_step), [f[n] for n in
                                    ("x", "y", "theta", "v", "omega", "omega_R", "omega_L", "i_R", "i_L")])
            data = bytearray(msg.data)
            if len(data) >= 40:  # (the secured layout; before the fix the frame had no MAC field)
                data[32:40] = (k * 2654435761 % 2**64).to_bytes(8, "little")  # a made-up MAC
            msg.data = data
            return [msg]
        return forge

    clean = run(sc)
    last.clear()
    att = run(sc, forger(0), taps=[tap])
    last.clear()
    dec = run(sc, forger(1), taps=[tap])
    same_motion(att, dec)
    n = att["injected"]
    assert n == sc.run.n_steps - 1  # every step but the first (nothing to copy yet)
    node = att["nodes"][0]
    assert node.rejects() == {"bad_mac": n}
    assert node.counts["barrier_violations"] == clean["nodes"][0].counts["barrier_violations"] == 0
    assert node.counts["stale_sensor_frames"] == 0 and node.counts["sensor_holds"] == 0
    assert node.counts["commands_sent"] == sc.run.n_steps
    assert att["bridge"].deadline_misses == 0
    ta, tc = att["trace"], clean["trace"]
    assert max(np.abs(ta.x - tc.x).max(), np.abs(ta.y - tc.y).max()) < 1e-3  # the extra bus time only
    for other in att["nodes"][1:]:
        assert "bad_mac" not in other.rejects()


def test_a_forged_sync_is_a_bad_mac(key_file):
    """SYNC(k + 1) forged before every step k (a keyless process announcing a step early): before the
    fix every node took it as the current step (its sensor frame then counted as late); now each
    node counts a bad MAC per forged SYNC and the run is the decoy's (the same frame with step k - 1)."""
    sc = scenario(key_file, 0.2)
    cat = Catalog(secured=True)

    def forger(ahead):
        def forge(k):
            msg = cat.encode_sync(max(0, k + ahead))
            data = bytearray(msg.data)
            if len(data) >= 12:
                data[4:12] = bytes(range(1, 9))
            msg.data = data
            return [msg]
        return forge

    att, dec = run(sc, forger(1)), run(sc, forger(-1))
    same_motion(att, dec)
    for node in att["nodes"]:
        assert node.rejects() == {"bad_mac": sc.run.n_steps}
        assert node.counts["commands_sent"] == sc.run.n_steps


# -- item 2: replay across runs ------------------------------------------------------------------

def test_frames_recorded_in_one_run_are_refused_in_another(key_file):
    """Run A (seed 1) is recorded; in run B (seed 2, the same key) robot 1's command frames of A are
    sent again at their step, ahead of B's own, and two of robot 1's weight arrays of A (seq 3 and 4)
    between B's exchanges. Before the fix (one session for every run) A's commands were authentic in
    B and taken first (B's genuine ones then "conflicts"), and A's arrays were accepted, their seq
    then locking out B's next genuine arrays. Now every replayed frame is a bad MAC and B runs as
    without the replay."""
    scA = scenario(key_file, 0.5, **{"run.seed": 1})
    scB = scenario(key_file, 0.5, **{"run.seed": 2})
    assert lockstep_nonce(scA) != lockstep_nonce(scB)
    cat = Catalog(secured=True)
    cmd_id, w_id = cat.frame_id("command", 0), cat.frame_id("weight", 0)
    cmds: dict[int, can.Message] = {}
    arrays: dict[int, list[can.Message]] = {}

    def tap(origin, msg):
        if origin != 0:
            return
        if msg.arbitration_id == cmd_id:
            cmds[int(cat.decode(msg).fields["step"])] = msg
        elif msg.arbitration_id == w_id:
            arrays.setdefault(int(cat.decode(msg).fields["seq"]), []).append(msg)

    run(scA, taps=[tap])
    assert {3, 4} <= set(arrays)
    period = round(scB.bus.weight_period / DT)
    replay_at = {period // 2: arrays[3], period + period // 2: arrays[4]}  # between B's exchanges

    def forge(k):
        out = [cmds[k]] if k in cmds else []
        return out + list(replay_at.get(k, []))

    clean = run(scB)
    att = run(scB, forge)
    b = att["bridge"]
    n_cmd = scB.run.n_steps
    assert list(b.bad_mac) == [n_cmd, 0, 0] and b.conflicting_commands == 0 and b.replay.sum() == 0
    assert b.deadline_misses == 0
    rep, rep0 = att["report"]["controllers"], clean["report"]["controllers"]
    listeners = [r for r in range(1, scB.n_robots) if scB.graph[r, 0] != 0]  # robot 1's neighbours
    assert listeners
    for r, name in enumerate(scB.names):
        assert rep[name]["weight_rejects"] == ({"bad_mac": 2} if r in listeners else {}), name
        assert rep[name]["weight_arrays_accepted"] == rep0[name]["weight_arrays_accepted"] > 0, name
    ta, tc = att["trace"], clean["trace"]
    assert max(np.abs(ta.x - tc.x).max(), np.abs(ta.y - tc.y).max()) < 1e-3


def test_a_forged_array_with_a_higher_seq_locks_no_genuine_array_out(key_file):
    """A keyless sender (another key) sends an array on robot 1's WSEG ID with seq 5 ahead of the
    genuine seq 1: refused as a bad MAC, and the genuine arrays 1.. are still accepted. Before the
    fix the refused array's seq became the receiver's duplicate/stale mark and the genuine seqs
    1..5 were refused ("stale", "duplicate"). The compiled receiver and the Python one see the same
    frames (`weights_twins` compares them after every call)."""
    from weights_twins import RxTwin, SenderTwin

    rng = np.random.default_rng(23)
    shape = (30, 2)
    key = load_key(key_file)
    sec = SecOC(key, 8)
    forger = SenderTwin(0, "float16", shape, sec=SecOC(bytes(reversed(key)), 8))
    tx = SenderTwin(0, "float16", shape, sec=sec)
    rx = RxTwin([0], shape, sec=sec)
    accepted = lambda: [row[1] for row in outcome_rows(rx.O) if row[3] == "accepted"]  # noqa: E731
    rx.feed_all(tx.encode(rng.normal(size=shape)))  # seq 0
    for _ in range(5):
        forger.encode(rng.normal(size=shape))  # seq 0..4 of the forger, never sent; its 6th array is seq 5
    rx.feed_all(forger.encode(rng.normal(size=shape)))
    assert rejects_dict(rx.R) == {"bad_mac": 1} and accepted() == [0]
    for _ in range(6):
        W = rng.normal(size=shape)
        rx.feed_all(tx.encode(W))
    assert accepted() == [0, 1, 2, 3, 4, 5, 6] and rejects_dict(rx.R) == {"bad_mac": 1}
    np.testing.assert_array_equal(rx.R.latest[0].reshape(shape), W.astype(np.float16).astype(float))


# -- item 3: an unauthenticated HELLO ------------------------------------------------------------

class _Bus:
    def __init__(self, msgs):
        self.msgs = list(msgs)
        self.sent: list[can.Message] = []

    def recv(self, timeout=None):
        return self.msgs.pop(0) if self.msgs else None

    def send(self, msg):
        self.sent.append(msg)


def test_an_unauthenticated_hello_is_counted_and_ignored_by_a_controller(key_file):
    """A controller in the real-time handshake (`_HelloTap`): HELLOs of another scenario without a
    MAC, or with a MAC under another key, are counted and ignored (before the fix: ScenarioMismatch,
    "start every process from the same scenario"); the plant side's authentic HELLO then completes
    the handshake and moves the node to its session (the node's MAC keys recomputed here with hmac);
    an authentic HELLO of another scenario still stops with the one-line mismatch."""
    sc = scenario(key_file, 0.2)
    key = load_key(key_file)
    cat = Catalog(secured=True)
    digest = handshake_digest(sc)
    hello = {"version": 1, "n_robots": sc.n_robots, "dt": sc.run.dt, "hash": digest}
    node = make_node(sc, 0)
    nonce = bytes.fromhex("0123456789abcdef")
    plant = SecOC(key, 8, nonce)
    forged = cat.encode_hello(None, 3, 0.002, digest ^ 1)  # another scenario, no MAC
    wrong_key = SecOC(bytes(reversed(key)), 8, nonce).sign_hello(cat.encode_hello(None, 3, 0.002, digest ^ 1))
    genuine = plant.sign_hello(cat.encode_hello(None, sc.n_robots, sc.run.dt, digest))
    assert bytes(genuine.data[16:24]) == nonce
    hid = genuine.arbitration_id
    kh = hmac.digest(key, b"wmr-cosim/secoc/hello", "sha256")
    assert bytes(genuine.data[24:32]) == hmac.digest(kh, hid.to_bytes(2, "little") + bytes(genuine.data[:24]),
                                                     "sha256")[:8]
    bus = _Bus([forged, wrong_key, genuine])
    tap = _HelloTap(bus, cat, 0, hello, "robot1", "virtual://t", node)
    for _ in range(2):
        tap.recv()
        assert not tap.ok
    assert tap.bad_hello == 2 and bus.sent == []
    tap.recv()
    assert tap.ok and tap.nonce == nonce
    kc, kw = session_keys(key, nonce)
    assert node.ns.secoc.command_key == kc and node.ns.secoc.weight_key == kw
    # the node's compiled key now signs with the session: a heartbeat built in Python, signed by it
    hb = node.ns.sign(cat.encode_heartbeat(0, 7, "ready"), 8)
    assert bytes(hb.data[8:16]) == frame_mac(kc, hb.arbitration_id, bytes(hb.data[:8]))
    # its own HELLO echoes the nonce under the long-term key
    mine = tap.my_hello()
    assert plant.verify_hello(mine.arbitration_id, bytes(mine.data)) == nonce
    # an authentic HELLO of another scenario: still the clear one-line error
    other = plant.sign_hello(cat.encode_hello(None, 3, 0.002, digest ^ 1))
    tap2 = _HelloTap(_Bus([other]), cat, 0, hello, "robot1", "virtual://t", make_node(sc, 0))
    with pytest.raises(ScenarioMismatch) as ei:
        tap2.recv()
    assert "scenario mismatch" in str(ei.value) and "\n" not in str(ei.value)


class _PlantBus(_Bus):
    def fileno(self):
        raise NotImplementedError

    def shutdown(self):
        pass


def test_an_unauthenticated_hello_is_counted_and_ignored_by_the_plant_side(key_file):
    """The real-time plant side waiting for its controllers: a HELLO of another scenario without a
    MAC is counted (`hello_bad_mac`) and ignored (before the fix: ScenarioMismatch, exit 2, before the
    first step); the controllers' authentic HELLOs and "ready" heartbeats start the run. The plant
    side's own HELLOs carry
    this run's random nonce under the long-term key (checked with hmac), another one every run."""
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = scenario(key_file, 0.1).with_overrides({"run.realtime": True})
    key = load_key(key_file)
    kh = hmac.digest(key, b"wmr-cosim/secoc/hello", "sha256")
    cat = Catalog(secured=True)
    d = handshake_digest(sc)
    ctl = SecOC(key, 8)
    inbox = [cat.encode_hello(0, 3, 0.005, d ^ 1)] + [ctl.sign_hello(cat.encode_hello(r, 3, sc.run.dt, d))
                                                      for r in range(3)]
    nonces = []
    for _ in range(2):
        bus = _PlantBus(list(inbox))
        loop = PlantLoop(sc, bus)
        # then the controllers' "ready" heartbeats, signed in this run's session (the nonce of this
        # plant side's HELLO): they start the run
        sess = ctl.session(loop.clock._secoc.nonce)
        bus.msgs += [sess.sign_frame(cat.encode_heartbeat(r, 0, "ready"), 8) for r in range(3)]
        try:
            loop.wait_for_controllers(5.0)
            assert loop.clock.hello_bad_mac == 1 and loop.clock.hello_ok.all() and loop.clock.hb_ready.all()
        finally:
            loop.close()
        sent = [m for m in bus.sent if m.arbitration_id == cat.frame_id("hello", None)]
        assert len(sent) >= 1 + 3
        for m in sent:
            data = bytes(m.data)
            assert len(data) == 32 and data[24:] == hmac.digest(kh, m.arbitration_id.to_bytes(2, "little")
                                                                + data[:24], "sha256")[:8]
        nonces.append(bytes(sent[0].data[16:24]))
        assert {bytes(m.data[16:24]) for m in sent} == {nonces[-1]}
    assert nonces[0] != nonces[1] and bytes(8) not in nonces


def test_the_plant_bridge_signs_and_checks_single_frames_as_the_python_twin(key_file):
    """`PlantBridge.sign` / `frame_ok` (the compiled rule the real-time plant side runs on SYNC, sensor
    frames and heartbeats) against `SecOC.sign_frame` / `verify_frame` and hmac, every MAC length:
    the same bytes, and any flipped bit, another ID or another session refused."""
    from wmr_cosim.cosim.step.bridge import PlantBridge

    cat = Catalog(secured=True)
    key = load_key(key_file)
    nonce = bytes(range(8))
    kc, _ = session_keys(key, nonce)
    for mb in (4, 6, 8):
        sec = SecOC(key, mb, nonce)
        b = PlantBridge(["r1", "r2"], cat, DT, 10, secoc=sec)
        frames = [(cat.encode_sync(12345), 4), (cat.encode_sensor(1, 77, [0.1 * i for i in range(9)]), 32),
                  (cat.encode_heartbeat(0, 9, "running", 3), 8)]
        for msg, pdu in frames:
            ref = sec.sign_frame(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_fd=True), pdu)
            got = b.sign(msg, pdu)
            data = bytes(got.data)
            assert data == bytes(ref.data)
            assert data[pdu:pdu + 8] == frame_mac(kc, msg.arbitration_id, data[:pdu], mb)
            assert data[pdu + 8:] == bytes(len(data) - pdu - 8)
            assert b.frame_ok(got, pdu)
            for bit in range(0, 8 * len(data), 7):
                bad = bytearray(data)
                bad[bit // 8] ^= 1 << (bit % 8)
                assert not b.frame_ok(can.Message(arbitration_id=msg.arbitration_id, data=bad, is_fd=True), pdu)
            assert not b.frame_ok(can.Message(arbitration_id=msg.arbitration_id + 1, data=data, is_fd=True), pdu)
            other = PlantBridge(["r1", "r2"], cat, DT, 10, secoc=sec.session(bytes(8)))
            assert not other.frame_ok(got, pdu)


def test_a_single_forged_frame_with_a_higher_seq_locks_no_genuine_array_out(key_file):
    """One unauthenticated WSEG frame (seq = the next genuine seq + 1, index 0 of a 60-frame array) before
    each genuine array: before the fix the receiver kept assembling the forged seq and refused every
    genuine frame as "stale" (within 16 of it), so one frame per exchange locked the sender out. With
    SecOC the assembly's seq is not trusted: the genuine frames replace it (the forged one is
    "incomplete") and every genuine array is accepted. Compiled and Python receivers alike."""
    from weights_twins import RxTwin, SenderTwin

    rng = np.random.default_rng(7)
    shape = (30, 2)
    sec = SecOC(load_key(key_file), 8)
    tx = SenderTwin(0, "float16", shape, sec=sec)
    rx = RxTwin([0], shape, sec=sec)
    cat = Catalog(secured=True)
    accepted = lambda: [row[1] for row in outcome_rows(rx.O) if row[3] == "accepted"]  # noqa: E731
    for seq in range(6):
        rx.feed_all([cat.encode_segment(0, seq + 1, 0, 60, bytes(cat.weight_layout.payload_bytes))])
        W = rng.normal(size=shape)
        rx.feed_all(tx.encode(W))
    assert accepted() == list(range(6))
    assert rejects_dict(rx.R) == {"incomplete": 6}
    np.testing.assert_array_equal(rx.R.latest[0].reshape(shape), W.astype(np.float16).astype(float))
