"""Command authority and authenticated frames (issue 9, item 10), end to end in lockstep.

The attack of the issue: on every SYNC(k) a foreign node sends a frame on robot 1's command
ID for step k + 1 with +-65.5 V. Expectations are independent of the bridge's code: a
*decoy* run in which the attacker sends the same frames at the same times on the command
ID of a robot the scenario does not have (robot 4, 0x023: the same length and almost the
same priority, so the same bus timing; the bridge ignores it as a foreign command) must
give a bit-identical trace, and the un-attacked run a trace within the measured effect of
the extra bus time on the weight exchange (at most 1 mm; measured 0.2-0.4 mm in 0.5 s);
counts computed from the attack itself (one forged frame per step); and, with
authentication, frames forged without the key, replays of recorded genuine frames and
spoofed neighbour weight arrays, each refused and counted under its reason while the
genuine traffic tracks as well as without authentication.

Everything runs the compiled production code: the attacker is a foreign node on the compiled
step's modelled bus (`Cosimulation.inject` before each step, `Cosimulation.tap` to record the
genuine frames it replays), the bridge and the nodes are the compiled ones (`cosim.step`), and
the weight transport of the replay test is the compiled sender and receiver
(`bus.compiled.weights`), each call checked against the former Python one (`weights_twins`).
Three of the attacks also run on the former Python engine (tests/oracles, the attacker a subclassed
lockstep clock as before): bit-identical runs, so what was shown there carries over.
"""
from __future__ import annotations

from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from wmr_cosim.bus import gen_dbc
from wmr_cosim.bus.catalog import DBC_PATH, SECURED_DBC_PATH, Catalog
from wmr_cosim.bus.load import load_table
from wmr_cosim.bus.secoc import KeyFileError, SecOC, load_key
from wmr_cosim.bus.compiled.weights import outcome_rows, rejects_dict
from wmr_cosim.cosim import cli
from wmr_cosim.cosim.step.bridge import PlantBridge
from wmr_cosim.cosim.step.lockstep import Cosimulation
from wmr_cosim.cosim.faults import ORIGIN_INJECT
from wmr_cosim.cosim.run import fit_window
from wmr_cosim.cosim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
COOP = ROOT / "scenarios" / "paper-cooperative.toml"
KEY_HEX = "00112233445566778899aabbccddeeff0123456789abcdeffedcba9876543210"
DT = 0.002


@pytest.fixture(scope="module")
def key_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("key") / "wmr.key"
    p.write_text(KEY_HEX + "\n")
    p.chmod(0o600)
    return p


def scenario(duration: float, **over):
    sc = fit_window(load_scenario(COOP).replace_run(duration=duration, record_period=DT))
    return sc.with_overrides(over) if over else sc


class Attacker:
    """A foreign node on the compiled step's bus: before step k its `forge(k, captured)` frames are
    injected (they enter the bus at t_k, queued ahead of SYNC(k) and the step's sensor frames; the
    genuine command answers SYNC(k) later in the step); robot 1's genuine command frames, as
    delivered, are recorded by step (`captured`) from a tap on the bus."""

    def __init__(self, sim: Cosimulation, forge, decoy: bool = False):
        self.sim = sim
        self.forge = forge
        self.decoy_id = sim.cat.frame_id("command", 3) if decoy else None  # robot 4: not in the scenario
        self.captured: dict[int, can.Message] = {}  # step -> robot 1's genuine command frame
        self.cmd_id = sim.cat.frame_id("command", 0)
        self.injected = 0
        sim.tap(self._tap)

    def _tap(self, origin: int, msg: can.Message) -> None:
        if origin == 0 and msg.arbitration_id == self.cmd_id:
            self.captured[int(self.sim.cat.decode(msg).fields["step"])] = msg

    def run(self, until_step: int | None = None) -> None:
        sim = self.sim
        n = sim.n_steps if until_step is None else until_step
        while sim.k < n:
            k = sim.k
            msgs = list(self.forge(k, self.captured))
            if self.decoy_id is not None:
                msgs = [can.Message(arbitration_id=self.decoy_id, is_extended_id=False, is_fd=True,
                                    bitrate_switch=m.bitrate_switch, data=bytes(m.data)) for m in msgs]
            if msgs:
                self.injected += sim.inject(msgs, origin=ORIGIN_INJECT)
            sim.run(until_step=k + 1)  # one step: the tap has its frames before the next forge


def run(sc, forge=None, decoy: bool = False):
    with Cosimulation(sc) as sim:
        if forge is not None:
            Attacker(sim, forge, decoy).run()
        else:
            sim.run()
        assert sim.k == sc.run.n_steps
        return {"trace": sim.trace.truncated(), "bridge": sim.bridge, "events": sim.all_events(),
                "nodes": sim.nodes, "report": sim.fault_report()}


def same_motion(a, b) -> None:
    ta, tb = a["trace"], b["trace"]
    assert ta.n == tb.n > 0
    for name in ("x", "y", "theta", "u", "i"):
        np.testing.assert_array_equal(getattr(ta, name), getattr(tb, name), err_msg=name)


def close_motion(a, b, tol: float = 1e-3) -> None:
    """Within `tol` m: the attacker's bus time shifts weight arrivals (measured in 0.5 s: 2.2e-4 m for one
    forged frame per step, 4.3e-4 m for two 16-byte ones); a forged command that got through moved
    robot 1 by 1.6 m (issue 9)."""
    ta, tb = a["trace"], b["trace"]
    assert ta.n == tb.n > 0
    assert max(np.abs(ta.x - tb.x).max(), np.abs(ta.y - tb.y).max()) < tol


def forged_next_step(cat, volts=65.5):
    """The issue's attack: robot 1's command ID, step k + 1, +-65.5 V (alternating)."""
    def forge(k, _):
        v = volts if k % 2 else -volts
        return [cat.encode_command(0, k + 1, v, -v)]
    forge.__name__ = "forged_next_step"
    return forge


@pytest.fixture(scope="module")
def clean():
    return run(scenario(0.5))


# -- command authority without authentication ---------------------------------------------------

def test_forged_next_step_commands_no_longer_move_the_robot(clean):
    sc = scenario(0.5)
    att = run(sc, forged_next_step(Catalog()))
    same_motion(att, run(sc, forged_next_step(Catalog()), decoy=True))  # the robot never saw the forgery
    close_motion(att, clean)
    n = sc.run.n_steps
    b = att["bridge"]
    assert list(b.future) == [n, 0, 0] and b.deadline_misses == 0 and b.conflicting_commands == 0
    ev = [e for e in att["events"] if "refused (future)" in e[1]]
    assert ev == [(0.0, "robot1: command for step 1 during step 0: refused (future)", "WARN")]  # one episode
    assert np.abs(clean["trace"].u).max() < 30  # the genuine commands are far from the forged 65.5 V


@pytest.mark.parametrize("reaction", ["hold", "zero"])
def test_a_second_different_command_for_the_same_step_is_a_conflict(clean, reaction):
    """Steps 100..104: a forged frame for the current step k (before the genuine one). The robot gets
    what it had at step 99 ("hold") or 0 V ("zero") for those 5 steps (< the 10-step timeout)."""
    a, b_ = 100, 105
    cat = Catalog()

    def forge(k, _):
        return [cat.encode_command(0, k, 40.0, -40.0)] if a <= k < b_ else []

    sc = scenario(0.5, **{"security.conflict": reaction})
    att, dec = run(sc, forge), run(sc, forge, decoy=True)
    u, u0 = att["trace"].u, dec["trace"].u  # (robot, sample, wheel), one sample per step (record_period = dt)
    np.testing.assert_array_equal(u[:, :a], u0[:, :a])
    want = np.repeat(u0[0, a - 1:a], b_ - a, axis=0) if reaction == "hold" else np.zeros((b_ - a, 2))
    np.testing.assert_array_equal(u[0, a:b_], want)
    assert np.abs(u0[0, a:b_] - want).max() > 0.01  # the reaction did change what robot 1 got
    np.testing.assert_array_equal(u[1:, :b_], u0[1:, :b_])  # the other robots are untouched meanwhile
    br = att["bridge"]
    assert list(br.conflict) == [b_ - a, 0, 0] and list(br.conflict_steps) == [b_ - a, 0, 0]
    assert list(br.misses) == [b_ - a, 0, 0] and br.safe_stops == 0
    how = "holding the last good command" if reaction == "hold" else "0 V"
    assert [e for e in att["events"] if "conflict" in e[1]] == [
        (pytest.approx(a * DT), f"robot1: two different commands for step {a}: {how} (conflict)", "WARN")]
    rep = att["report"]["plant"]
    assert rep["conflicting_commands"] == b_ - a and rep["conflict_reaction"] == reaction


def test_an_identical_repeat_is_a_duplicate_not_a_conflict(clean):
    def forge(k, captured):  # the genuine frame of the step before, sent again now: stale; of this step: later
        return [captured[k - 1]] if k - 1 in captured else []

    att = run(scenario(0.5), forge)
    same_motion(att, run(scenario(0.5), forge, decoy=True))
    b = att["bridge"]
    assert b.conflicting_commands == 0 and list(b.stale) == [scenario(0.5).run.n_steps - 1, 0, 0]


def test_implausible_voltages_are_refused_counted_and_an_event(clean):
    """command_u_max = 30 V: a forged 40 V frame for the current step is refused (the genuine command
    still applies), and the genuine controllers, below 30 V here, are never refused."""
    cat = Catalog()
    sc = scenario(0.5, **{"security.command_u_max": 30.0})
    forge = lambda k, _: [cat.encode_command(0, k, 40.0, 1.0)] if k % 50 == 7 else []  # noqa: E731
    att = run(sc, forge)
    same_motion(att, run(sc, forge, decoy=True))
    n_forged = len([k for k in range(250) if k % 50 == 7])
    b = att["bridge"]
    assert list(b.implausible) == [n_forged, 0, 0] and b.conflicting_commands == 0
    ev = [e for e in att["events"] if "implausible" in e[1]]
    assert len(ev) == n_forged  # separate episodes, 50 steps apart
    assert ev[0][1] == "robot1: implausible command (40.000 V, 1.000 V, limit 30 V) for step 7: refused"


def test_controllers_saturate_below_the_plausibility_limit():
    """A limit below what the controllers want: they saturate there (counted), nothing is refused."""
    sim_out = run(scenario(0.5, **{"security.command_u_max": 5.0}))
    b = sim_out["bridge"]
    assert b.implausible_commands == 0 and b.deadline_misses == 0
    u = sim_out["trace"].u
    assert np.abs(u).max() == pytest.approx(5.0)
    assert sum(n.counts["saturated_commands"] for n in sim_out["nodes"]) > 0


def test_the_bridge_refuses_just_above_the_limit_and_accepts_at_it():
    cat = Catalog()
    # a frame carries raw * 2 mV; it is plausible iff some command with |u| <= limit rounds to it,
    # i.e. |raw| * 2 mV - 1 mV <= limit (in integer micro-volts here, no float edge)
    for lim_uv in (5_000_000, 12_345_600, 65_500_000):
        lim = lim_uv * 1e-6
        b = PlantBridge(["r"], cat, DT, 10, u_max=lim)
        c = lim_uv // 2000
        for k, raw in enumerate(range(c - 2, c + 3)):
            b.begin(k)
            ok = raw * 2000 - 1000 <= lim_uv
            assert (b.accept(cat.encode_command(0, k, raw * 0.002, -raw * 0.002)) == 0) == ok, (lim, raw)
        assert 1 <= b.implausible_commands <= 3, lim


# -- authenticated frames ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def clean_auth(key_file):
    return run(scenario(0.5, **{"security.auth": True, "security.key_file": str(key_file)}))


@pytest.fixture(scope="module")
def clean_plain(clean):
    return clean


def test_authentication_passes_genuine_traffic_and_tracks_as_without(clean_auth, clean_plain):
    a, p = clean_auth, clean_plain
    rep = a["report"]
    assert rep["plant"]["auth"] == {"mac_bytes": 8, "bad_mac": 0, "replay": 0, "stale_freshness": 0}
    assert a["bridge"].deadline_misses == 0
    for name, c in rep["controllers"].items():
        assert c["weight_rejects"] == {}, name
        assert c["weight_arrays_accepted"] == p["report"]["controllers"][name]["weight_arrays_accepted"] > 0
    # the same tracking: the MAC bytes shift bus timing and the delta cap, not the control
    ta, tp = a["trace"], p["trace"]
    err = lambda t: np.hypot(t.x - t.xd, t.y - t.yd)  # noqa: E731
    # measured 2.65e-4 m with MACs on SYNC, sensor and heartbeat frames too (48-byte sensor frames
    # delay the weight segments more); 0.94e-4 m with MACs on commands only
    np.testing.assert_allclose(err(ta), err(tp), atol=4e-4)
    assert np.abs(err(tp)).max() > 0.1  # (the errors are not trivially equal: robots start 0.2 m off)


def test_with_authentication_forged_commands_are_bad_macs(clean_auth, key_file):
    """A forger without the key: 16-byte frames for the current step with a made-up MAC, and the
    issue's +-65.5 V frames for k + 1; neither moves the robot."""
    sc = scenario(0.5, **{"security.auth": True, "security.key_file": str(key_file)})
    cat = Catalog(secured=True)

    def forge(k, _):
        m = cat.encode_command(0, k, 50.0, -50.0)
        m.data[8:16] = (k * 2654435761 % 2**64).to_bytes(8, "little")
        return [m, cat.encode_command(0, k + 1, 65.5, -65.5)]

    att = run(sc, forge)
    same_motion(att, run(sc, forge, decoy=True))
    close_motion(att, clean_auth)
    n = sc.run.n_steps
    assert list(att["bridge"].bad_mac) == [2 * n, 0, 0]
    assert att["report"]["plant"]["auth"]["bad_mac"] == 2 * n
    assert [e[1] for e in att["events"] if "bad MAC" in e[1]] == ["robot1: command frame with a bad MAC (step 0): refused"]


def test_with_authentication_replayed_commands_are_refused(clean_auth, key_file):
    """Recorded genuine frames of robot 1 (authentic MACs), sent again 3 steps later."""
    sc = scenario(0.5, **{"security.auth": True, "security.key_file": str(key_file)})
    forge = lambda k, cap: [cap[k - 3]] if k - 3 in cap else []  # noqa: E731
    att = run(sc, forge)
    same_motion(att, run(sc, forge, decoy=True))
    b = att["bridge"]
    assert list(b.replay) == [sc.run.n_steps - 3, 0, 0] and b.bad_mac.sum() == 0
    assert att["report"]["plant"]["auth"]["replay"] == sc.run.n_steps - 3


def test_spoofed_neighbour_weights_are_accepted_without_and_rejected_with_authentication(key_file, clean_plain,
                                                                                       clean_auth):
    """Valid-looking weight arrays on robot 1's WSEG ID (robot 2 listens to robot 1) every 0.1 s."""
    spoof = {"faults.foreign_weights": [{"robot": 1, "kind": "valid", "period": 0.1, "start": 0.05}]}
    acc = lambda r, name: r["report"]["controllers"][name]["weight_arrays_accepted"]  # noqa: E731

    def taken(r):  # the (sender, seq) of every array robot 2's receiver verified (its weight-exchange log)
        return [(j, q) for _, j, q, _, out in r["nodes"][1].weight_recv if out in ("accepted", "refused")]

    plain = run(scenario(0.5, **spoof))
    seqs_plain = taken(plain)
    n_inj = plain["report"]["injected"]["foreign_weight_arrays"]["valid"]
    assert n_inj == 5
    spoofed = [q for j, q in seqs_plain if j == 0 and q >= 0x8000]  # the injector numbers its arrays from 0x8000
    assert spoofed  # without authentication the spoof gets in (and breaks robot 1's delta chain)
    auth = run(scenario(0.5, **spoof, **{"security.auth": True, "security.key_file": str(key_file)}))
    seqs_auth = taken(auth)
    assert not [q for j, q in seqs_auth if q >= 0x8000]
    assert len(seqs_auth) == acc(auth, "robot2")  # (the log holds every verified array)
    assert auth["report"]["controllers"]["robot2"]["weight_rejects"] == {"bad_mac": n_inj}
    assert acc(auth, "robot2") == acc(clean_auth, "robot2")  # every genuine array still accepted
    for name in ("robot1", "robot3"):
        assert auth["report"]["controllers"][name]["weight_rejects"] == {}


def test_replayed_weight_arrays_are_refused_only_with_authentication(key_file):
    """A recorded genuine exchange sent again after more exchanges than the seq window (16) remembers:
    without authentication it is taken as a new array; with it, its freshness value is old. The
    compiled sender and receiver (what the nodes run), each call compared with the Python ones."""
    from weights_twins import RxTwin, SenderTwin

    rng = np.random.default_rng(5)
    shape = (30, 2)
    arrays = [rng.normal(size=shape) for _ in range(20)]
    for secoc in (None, SecOC(load_key(key_file), 6)):
        tx = SenderTwin(0, "float16", shape, sec=secoc)
        rx = RxTwin([0], shape, sec=secoc)
        accepted = lambda: [row for row in outcome_rows(rx.O) if row[3] == "accepted"]  # noqa: E731
        frames = [tx.encode(W) for W in arrays]
        for fr in frames:
            rx.feed_all(fr)
        assert len(accepted()) == 20 and [row[1] for row in accepted()] == list(range(20))
        rx.feed_all(frames[0])  # the replay: seq 0 after seq 19
        latest = rx.R.latest[0].reshape(shape)
        if secoc is None:
            assert len(accepted()) == 21 and accepted()[-1][1] == 0
            assert np.array_equal(latest, arrays[0].astype(np.float16).astype(float))
        else:
            assert len(accepted()) == 20 and rejects_dict(rx.R) == {"replay": 1}
            assert np.array_equal(latest, arrays[19].astype(np.float16).astype(float))  # still the newest
            # and a frame of a genuine array altered in transit breaks the array's MAC
            fr = tx.encode(arrays[1])
            bad = bytearray(fr[1].data)
            bad[30] ^= 0x10
            fr[1].data = bad
            rx.feed_all(fr)
            assert len(accepted()) == 20 and rejects_dict(rx.R) == {"replay": 1, "bad_mac": 1}


def test_secoc_macs_bind_id_freshness_and_every_bit(key_file):
    cat = Catalog(secured=True)
    for n in range(4, 9):
        sec = SecOC(load_key(key_file), n)
        m = sec.sign_command(cat.encode_command(2, 123456, 12.5, -3.25))
        data = bytes(m.data)
        assert len(data) == 16 and data[8 + n:] == bytes(8 - n) and data[8:8 + n] != bytes(n)
        assert sec.verify_command(m.arbitration_id, data)
        assert not sec.verify_command(m.arbitration_id + 1, data)  # the MAC is for this ID only
        for bit in range(8 * 16):
            flipped = bytearray(data)
            flipped[bit // 8] ^= 1 << (bit % 8)
            assert not sec.verify_command(m.arbitration_id, bytes(flipped)), (n, bit)
        other = SecOC(bytes.fromhex(KEY_HEX[::-1]), n)
        assert not other.verify_command(m.arbitration_id, data)
        assert KEY_HEX not in repr(sec) and "mac_bytes" in repr(sec)


# -- the secured catalog, the bus load, the key file ------------------------------------------------

def test_the_secured_dbc_is_the_plain_one_with_16_byte_commands_and_a_mac_signal():
    """CMD_kk 16 B with a `mac` signal; SYNC 12, SENS_kk 48, HB_kk 16, END 16 and HELLO 32 B with the plain
    signals (the MAC, and HELLO's nonce, in bytes after them: bus.secoc); WSEG as in the plain DBC."""
    plain = cantools.database.load_file(str(DBC_PATH))
    sec = cantools.database.load_file(str(SECURED_DBC_PATH))
    assert SECURED_DBC_PATH.read_text() == gen_dbc.dbc_text(secured=True)
    longer = {"SYNC": 12, "SENS": 48, "HB": 16, "HELLO": 32, "END": 16}
    for m in plain.messages:
        s = sec.get_message_by_frame_id(m.frame_id)
        if m.name.startswith("CMD_"):
            assert s.length == 16 and [x.name for x in s.signals] == ["u_R", "u_L", "step", "mac"]
            mac = s.get_signal_by_name("mac")
            assert (mac.start, mac.length, mac.is_signed) == (64, 64, False)
        else:
            want = longer.get(m.name.split("_")[0], m.length)
            assert (s.length, [x.name for x in s.signals]) == (want, [x.name for x in m.signals])
            assert [(x.start, x.length) for x in s.signals] == [(x.start, x.length) for x in m.signals]
    # a signed frame decodes with cantools, voltages and step as sent
    msg = SecOC(bytes(range(32)), 8).sign_command(Catalog(secured=True).encode_command(4, 77, 1.25, -2.5))
    d = sec.decode_message(msg.arbitration_id, bytes(msg.data))
    assert (d["u_R"], d["u_L"], d["step"]) == (pytest.approx(1.25), pytest.approx(-2.5), 77)
    assert d["mac"] == int.from_bytes(bytes(msg.data[8:]), "little")


def test_bus_load_counts_the_mac_bytes():
    plain = load_table(3, DT)
    for n in (4, 8):
        t = load_table(3, DT, mac_bytes=n)
        rows, rp = {r.kind: r for r in t.rows}, {r.kind: r for r in plain.rows}
        assert rows["command"].bytes == 16 and rp["command"].bytes == 8
        assert rows["command"].us_per_frame > rp["command"].us_per_frame
        # a float16 key-frame of 4320 values: 12-byte descriptor + 8640 bytes, + 4 + n, in 59-byte segments
        assert f"key-frame {-(-(4 + n + 12 + 8640) // 59)} frames" in rows["weight"].note
        assert t.total_pct > plain.total_pct


@pytest.mark.parametrize("case", ["missing", "readable", "short", "not_hex", "directory"])
def test_bad_key_files_are_one_line_errors_and_nothing_is_written(tmp_path, case, capsys):
    k = tmp_path / "k.key"
    if case == "readable":
        k.write_text(KEY_HEX)
        k.chmod(0o644)
    elif case == "short":
        k.write_text("00112233445566778899aabbccddee")  # 15 bytes
        k.chmod(0o600)
    elif case == "not_hex":
        k.write_text("this is not a key, it is a sentence")
        k.chmod(0o600)
    elif case == "directory":
        k.mkdir()
    with pytest.raises(KeyFileError) as ei:
        load_key(k)
    msg = str(ei.value)
    assert "\n" not in msg and str(k) in msg
    want = {"missing": "not found", "readable": "chmod 600", "short": "15 bytes", "not_hex": "hexadecimal",
            "directory": "not a regular file"}[case]
    assert want in msg
    scn = tmp_path / "s.toml"
    scn.write_text('[run]\nduration = 0.01\n')
    out = tmp_path / "out"
    assert cli.main(["run", str(scn), "--out", str(out), "--key-file", str(k), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and want in err and err.startswith("wmr-cosim: error: security.key_file: ")
    assert not out.exists()
    # in the scenario instead of on the command line: the same, naming the field
    scn.write_text(f'[run]\nduration = 0.01\n[security]\nauth = true\nkey_file = "{k}"\n')
    with pytest.raises(ScenarioError) as ei:
        load_scenario(scn)
    assert "security.key_file" in str(ei.value) and want in str(ei.value)


def test_the_key_never_reaches_the_run_directory(tmp_path, key_file, capsys):
    scn = tmp_path / "s.toml"
    scn.write_text('[run]\nduration = 0.2\n')
    out = tmp_path / "run"
    assert cli.main(["run", str(scn), "--out", str(out), "--key-file", str(key_file), "--quiet"]) == 0
    printed = capsys.readouterr()
    key = bytes.fromhex(KEY_HEX)
    needles = [KEY_HEX.encode(), KEY_HEX.upper().encode(), key, KEY_HEX[:16].encode()]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert {p.name for p in files} >= {"metrics.json", "bus.log.gz", "scenario.resolved.toml"}
    for p in files:
        data = p.read_bytes()
        for s in needles:
            assert s not in data, (p.name, s[:4])
    resolved = (out / "scenario.resolved.toml").read_text()
    assert str(key_file) in resolved and "auth = true" in resolved  # the path only
    assert KEY_HEX not in printed.out + printed.err


def test_a_checkpoint_carries_the_conflict_state(clean):
    """Resume in the middle of a conflict episode: the same result as straight through."""
    cat = Catalog()

    def forge(k, _):
        return [cat.encode_command(0, k, 40.0, -40.0)] if 100 <= k < 104 else []

    sc = scenario(0.5)
    whole = run(sc, forge)
    with Cosimulation(sc) as a:
        Attacker(a, forge).run(until_step=102)
        st = a.state()
        assert a.bridge.conflicted[0] and a.bridge.cand_step[0] == 101
    with Cosimulation(sc) as b:
        b.load_state(st)
        Attacker(b, forge).run()
        tr = b.trace.truncated()
        for name in ("x", "y", "u"):
            np.testing.assert_array_equal(getattr(tr, name), getattr(whole["trace"], name))
        assert b.bridge.report() == whole["bridge"].report()
        assert list(b.bridge.conflict_steps) == [4, 0, 0]



def _oracle_attacker(system, forge):
    """The same foreign node on the former Python engine (tests/oracles): its lockstep clock with the
    forged frames enqueued at t_k before SYNC(k), robot 1's delivered commands recorded."""
    from oracles.clocks import LockstepClock

    class Attacked(LockstepClock):
        def __init__(self, system):
            super().__init__(system)
            self.captured: dict[int, can.Message] = {}
            self.cmd_id = system.cat.frame_id("command", 0)

        def exchange(self, k: int) -> None:
            for m in forge(k, self.captured):
                self.s.sched.enqueue(m.arbitration_id, len(m.data), k * self.s.sched.step_ns, (ORIGIN_INJECT, m))
            super().exchange(k)

        def _deliver(self, d, origin, msg) -> None:
            if origin == 0 and msg.arbitration_id == self.cmd_id:
                self.captured[int(self.s.cat.decode(msg).fields["step"])] = msg
            super()._deliver(d, origin, msg)

    return Attacked(system)


@pytest.mark.parametrize("attack", ["next_step", "conflict_zero", "replay_auth"])
def test_the_attacks_give_the_oracle_engines_run_bit_for_bit(attack, key_file):
    """What the tests above assert of the compiled step carries over from the former Python engine:
    the same attacks there (frames enqueued by a subclassed lockstep clock) give the same trace,
    plant-side report, per-robot refusals, events and fault report, bit for bit."""
    from oracles.engine import Cosimulation as OracleCosimulation

    cat = Catalog()
    auth = {"security.auth": True, "security.key_file": str(key_file)}
    sc, forge = {
        "next_step": (scenario(0.3), forged_next_step(cat)),
        "conflict_zero": (scenario(0.3, **{"security.conflict": "zero"}),
                          lambda k, _: [cat.encode_command(0, k, 40.0, -40.0)] if 100 <= k < 105 else []),
        "replay_auth": (scenario(0.3, **auth), lambda k, cap: [cap[k - 3]] if k - 3 in cap else []),
    }[attack]
    new = run(sc, forge)
    with OracleCosimulation(sc) as sim:
        sim.clock = _oracle_attacker(sim.system, forge)
        sim.run()
        old = {"trace": sim.trace.truncated(), "bridge": sim.bridge, "events": sim.all_events(),
               "report": sim.fault_report()}
    same_motion(new, old)
    assert new["bridge"].report() == old["bridge"].report() and new["bridge"].by_robot() == old["bridge"].by_robot()
    assert new["events"] == old["events"] and new["report"] == old["report"]
    b = new["bridge"]
    assert b.future.sum() + b.conflict.sum() + b.replay.sum() > 0  # (the attack was refused: not a quiet run)

class _SecuredScriptedBus:
    """The controllers' side of a real-time run, scripted: on every SYNC(k) robot 1's genuine signed
    command for k, a forgery without the key, and the genuine frame of step k - 2 again (a replay)."""

    def __init__(self, secoc):
        from collections import deque

        self.cat = Catalog(secured=True)
        self.secoc = secoc
        self.inbox = deque()
        self.sent: dict[int, can.Message] = {}
        self._sync = self.cat.frame_id("sync")

    def send(self, msg, timeout=None) -> None:
        if msg.arbitration_id == self.cat.frame_id("hello", None):  # the plant side's session (bus.secoc)
            nonce = self.secoc.verify_hello(msg.arbitration_id, bytes(msg.data))
            assert nonce is not None
            self.secoc = self.secoc.session(nonce)
            return
        if msg.arbitration_id != self._sync:
            return
        k = int(self.cat.decode(msg).fields["step"])
        genuine = self.secoc.sign_command(self.cat.encode_command(0, k, 2.0 + 0.01 * k, -1.0))
        forged = self.cat.encode_command(0, k, 60.0, 60.0)  # MAC field zero: no key
        self.inbox.extend([forged, genuine] + ([self.sent[k - 2]] if k >= 2 else []))
        self.sent[k] = genuine

    def recv(self, timeout=None):
        return self.inbox.popleft() if self.inbox else None

    def fileno(self) -> int:
        raise NotImplementedError

    def shutdown(self) -> None:
        pass


def test_the_real_time_plant_side_authenticates_commands(key_file):
    from wmr_cosim.cosim.commands import _load as cli_load
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    sc = cli_load(str(ROOT / "scenarios" / "paper-cooperative.toml"), 0.25, True, key_file=str(key_file))
    sc = sc.with_overrides({"run.dt": 0.005, "run.record_period": 0.005})
    bus = _SecuredScriptedBus(SecOC(load_key(key_file), 8))
    loop = PlantLoop(sc, bus)
    try:
        loop.clock.send_hello()  # the run's random session nonce, as in the start-up handshake
        assert bus.secoc.nonce != bytes(8)
        loop.run()
        m = loop.metrics()
        tr = loop.trace.truncated()
    finally:
        loop.close()
    n = sc.run.n_steps
    rt = m["realtime"]
    assert rt["auth"] == {"mac_bytes": 8, "bad_mac": n, "replay": n - 2, "stale_freshness": 0}
    assert rt["deadline_misses_by_robot"]["robot1"] == 0
    k = np.rint(tr.t / sc.run.dt).astype(int)
    np.testing.assert_allclose(tr.u[0, :, 0], 2.0 + 0.01 * k, atol=1e-3)  # the genuine command, every step


@pytest.mark.parametrize("table, field", [
    ({"conflict": "maybe"}, "security.conflict"),
    ({"mac_bytes": 3}, "security.mac_bytes"),
    ({"mac_bytes": 9}, "security.mac_bytes"),
    ({"command_u_max": 0.0}, "security.command_u_max"),
    ({"command_u_max": 70.0}, "security.command_u_max"),
    ({"auth": True}, "security.key_file"),
    ({"auth": "yes"}, "security.auth"),
    ({"key": "00"}, "security.key"),
])
def test_security_fields_are_checked_with_one_line_naming_the_field(table, field):
    from wmr_cosim.cosim.scenario import parse_scenario

    with pytest.raises(ScenarioError) as ei:
        parse_scenario({"security": table})
    assert str(ei.value).startswith(field + ":") and "\n" not in str(ei.value)


def test_security_section_resolves_and_hashes_as_before_when_default(tmp_path, key_file):
    from wmr_cosim.cosim.scenario import parse_scenario

    a, b = parse_scenario({}), parse_scenario({"security": {"conflict": "hold", "mac_bytes": 8}})
    assert "security" not in a.to_dict() and a.sha256() == b.sha256()
    c = parse_scenario({"security": {"auth": True, "key_file": str(key_file), "conflict": "zero"}})
    assert c.sha256() != a.sha256() and c.to_dict()["security"]["key_file"] == str(key_file)
    back = load_scenario(c.dump_resolved(tmp_path / "s.toml"))
    assert back == c and back.security.auth and back.security.conflict == "zero"
