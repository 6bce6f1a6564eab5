"""The real-time start-up handshake (cosim/hil/handshake.py, issue 9 item 12), without processes.

Expectations: the digest as docs/design.md defines it, recomputed here from the resolved TOML
file (tomllib, not `Scenario.to_dict`); scenario files rewritten in a random key order; a
table of hashed and excluded fields; cantools decoding the HELLO bytes from bus/wmr.dbc; and
the frames a scripted bus sees the plant side and a controller send. The processes
(`wmr-cosim plant` / `controller` over the python-can-remote relay) are in
tests/test_realtime_faults.py.
"""
from __future__ import annotations

import hashlib
import json
import random
import tomllib
from pathlib import Path

import cantools
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import examples
from wmr_cosim.bus.catalog import DBC_PATH, Catalog
from wmr_cosim.cosim.hil.handshake import EXCLUDED, ScenarioMismatch, handshake_digest
from wmr_cosim.cosim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-cooperative.toml"
CAT = Catalog()
DB = cantools.database.load_file(str(DBC_PATH))


def _base(tmp_path: Path, **run) -> tuple[dict, Path]:
    sc = load_scenario(SCENARIO).replace_run(duration=2.0, **run)
    path = sc.dump_resolved(tmp_path / "resolved.toml")
    return tomllib.loads(path.read_text()), path


def _shuffled(obj, rng: random.Random):
    """The same TOML data with the keys of every table in another order."""
    if isinstance(obj, dict):
        items = list(obj.items())
        rng.shuffle(items)
        return {k: _shuffled(v, rng) for k, v in items}
    if isinstance(obj, list):
        return [_shuffled(v, rng) for v in obj]
    return obj


def _write(tmp_path: Path, name: str, data: dict) -> Path:
    p = tmp_path / name
    p.write_text(tomli_w.dumps(data))
    return p


def test_digest_is_the_documented_sha256_of_the_canonical_json(tmp_path):
    data, path = _base(tmp_path)
    for dotted in EXCLUDED:
        section, key = dotted.split(".")
        data.get(section, {}).pop(key, None)
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    expect = int.from_bytes(hashlib.sha256(b"wmr-cosim handshake 1\n" + blob.encode()).digest()[:8], "little")
    assert handshake_digest(load_scenario(path)) == expect


@settings(max_examples=examples(10), deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_the_same_scenario_in_another_key_order_has_the_same_digest(tmp_path_factory, seed):
    tmp = tmp_path_factory.mktemp("order")
    data, path = _base(tmp)
    ref = handshake_digest(load_scenario(path))
    rng = random.Random(seed)
    other = _write(tmp, "shuffled.toml", _shuffled(data, rng))
    assert other.read_text() != tomli_w.dumps(data)  # another file (tens of tables and keys reordered)
    assert handshake_digest(load_scenario(other)) == ref


# fields that may differ between the processes of one run: the digest stays
_EXCLUDED_CHANGES = [("run", "name", "rt-plant-side"), ("run", "duration", 7.5), ("run", "record_period", 0.05),
                     ("run", "realtime", True), ("run", "knowledge_window", [1.0, 2.0]),
                     ("bus", "url", "remote://127.0.0.1:54701"), ("bus", "log", "frames.asc")]
# fields that change what the co-simulation does: the digest changes
_HASHED_CHANGES = [("run", "dt", 0.005), ("run", "dt", 0.0025), ("run", "seed", 1), ("controller", "freeze_beta", True),
                   ("bus", "weight_period", 0.05), ("bus", "data_bitrate", 2_000_000), ("bus", "heartbeat_period", 0.2),
                   ("controller", "k1", None), ("robots", "m", 9.5), ("robots", "phase", 0.1)]


@pytest.mark.parametrize("section,key,value", _EXCLUDED_CHANGES)
def test_fields_that_differ_per_process_are_not_hashed(tmp_path, section, key, value):
    assert f"{section}.{key}" in EXCLUDED
    data, path = _base(tmp_path)
    data[section][key] = value
    assert handshake_digest(load_scenario(_write(tmp_path, "other.toml", data))) == \
        handshake_digest(load_scenario(path))


@pytest.mark.parametrize("section,key,value", _HASHED_CHANGES)
def test_every_other_field_is_hashed(tmp_path, section, key, value):
    data, path = _base(tmp_path)
    if section == "robots":  # robot 2's plant mass, robot 2's reference phase
        r = data["robots"][1]
        (r["plant"] if key == "m" else r["trajectory"])[key] = value  # mass; phase of the ellipse
    elif value is None:  # a controller gain, 10 % up
        data[section][key] = data[section][key] * 1.1
    else:
        data[section][key] = value
    assert handshake_digest(load_scenario(_write(tmp_path, "other.toml", data))) != \
        handshake_digest(load_scenario(path))


@settings(max_examples=examples(30), deadline=None)
@given(robot=st.one_of(st.none(), st.integers(0, 31)), n=st.integers(1, 32), dt_us=st.integers(1, 10**6),
       digest=st.integers(0, 2**64 - 1))
def test_hello_frames_decode_with_cantools(robot, n, dt_us, digest):
    msg = CAT.encode_hello(robot, n, dt_us * 1e-6, digest)
    dbm = DB.get_message_by_frame_id(msg.arbitration_id)
    assert dbm.name == ("HELLO" if robot is None else f"HELLO_{robot:02d}") and msg.is_fd and len(msg.data) == 16
    got = dbm.decode(bytes(msg.data))
    assert got["version"] == 1 and got["n_robots"] == n and got["hash"] == digest
    assert got["dt"] == pytest.approx(dt_us * 1e-6, abs=5e-7)
    fr = CAT.decode(msg)
    assert (fr.kind, fr.robot, fr.fields["hash"]) == ("hello", robot, digest)


# ------------------------------------------------------------------------------------------
# both sides' reactions, on a scripted bus


class _Bus:
    def __init__(self, inbox=()):
        self.inbox = list(inbox)
        self.sent = []

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def recv(self, timeout=None):
        return self.inbox.pop(0) if self.inbox else None

    def fileno(self):
        raise NotImplementedError

    def shutdown(self):
        pass


def _plant(sc, bus):
    from wmr_cosim.cosim.hil.realtime import PlantLoop

    return PlantLoop(sc, bus)


def _rt(sc):
    from wmr_cosim.cosim.run import fit_window

    return fit_window(sc).with_overrides({"run.realtime": True})


def test_plant_side_starts_only_on_matching_hellos_and_answers_each():
    sc = _rt(load_scenario(SCENARIO).replace_run(duration=0.1))
    d = handshake_digest(sc)
    hb = [CAT.encode_heartbeat(r, 0, "ready") for r in range(3)]  # heartbeats alone do not start a run
    bus = _Bus(hb + [CAT.encode_hello(r, 3, sc.run.dt, d) for r in range(3)])
    loop = _plant(sc, bus)
    try:
        loop.wait_for_controllers(5.0)
    finally:
        loop.close()
    hellos = [CAT.decode(m) for m in bus.sent]
    assert all(fr.kind == "hello" and fr.robot is None and fr.fields["hash"] == d for fr in hellos)
    assert len(hellos) >= 1 + 3  # at once, then once after each robot's first HELLO


def test_plant_side_refuses_a_controller_on_another_scenario():
    sc = _rt(load_scenario(SCENARIO).replace_run(duration=0.1))
    other = sc.with_overrides({"run.dt": 0.005})
    bus = _Bus([CAT.encode_hello(0, 3, sc.run.dt, handshake_digest(sc)),
                CAT.encode_hello(1, 3, 0.005, handshake_digest(other))])
    loop = _plant(sc, bus)
    try:
        with pytest.raises(ScenarioMismatch) as ei:
            loop.wait_for_controllers(5.0)
    finally:
        loop.close()
    text = str(ei.value)
    assert "\n" not in text and "robot2's controller" in text
    assert f"{handshake_digest(other):016x} (dt 5 ms" in text and f"{handshake_digest(sc):016x} (dt 2 ms" in text
    last = CAT.decode(bus.sent[-1])  # the plant's HELLO went out after the mismatch: the controller stops too
    assert last.kind == "hello" and last.robot is None and last.fields["hash"] == handshake_digest(sc)


def test_controller_refuses_a_plant_on_another_scenario_and_a_sync_before_hello():
    from wmr_cosim.cosim.hil.controller import _HelloTap

    sc = _rt(load_scenario(SCENARIO).replace_run(duration=0.1))
    mine = {"version": 1, "n_robots": 3, "dt": sc.run.dt, "hash": handshake_digest(sc)}
    # another scenario's HELLO: this side's HELLO once more, then one line
    bus = _Bus([CAT.encode_hello(None, 3, 0.005, mine["hash"] ^ 1)])
    tap = _HelloTap(bus, CAT, 2, mine, "robot3", "remote://127.0.0.1:1")
    with pytest.raises(ScenarioMismatch, match=r"^robot3: scenario mismatch: the plant side on remote://127\.0\.0\.1:1"):
        tap.recv(0)
    fr = CAT.decode(bus.sent[-1])
    assert (fr.kind, fr.robot, fr.fields["hash"]) == ("hello", 2, mine["hash"])
    # a SYNC before any HELLO
    tap = _HelloTap(_Bus([CAT.encode_sync(0)]), CAT, 2, mine, "robot3", "x")
    with pytest.raises(ScenarioMismatch, match="SYNC on x before the plant side's HELLO"):
        tap.recv(0)
    # the matching HELLO, then SYNCs pass
    tap = _HelloTap(_Bus([CAT.encode_hello(None, 3, sc.run.dt, mine["hash"]), CAT.encode_sync(0)]), CAT, 2, mine,
                    "robot3", "x")
    assert tap.recv(0) is not None and tap.ok and tap.recv(0).arbitration_id == CAT.frame_id("sync")


# -- issue 23 item 4: no path of this machine in the digest ---------------------------------------

def _keyed(tmp_path: Path, where: str, key: str = "00112233445566778899aabbccddeeff") -> Path:
    d = tmp_path / where
    d.mkdir(parents=True)
    p = d / "wmr.key"
    p.write_text(key + "\n")
    p.chmod(0o600)
    return p


def test_the_same_key_at_two_paths_gives_one_digest_and_no_path_is_hashed(tmp_path):
    """Plant and controller on two machines have the key file at different paths: the same digest.
    The digest's input holds no path at all (every string of it checked), whatever the scenario
    names (a knowledge file, a key file)."""
    from wmr_cosim.cosim.hil.handshake import handshake_dict

    data, _ = _base(tmp_path)
    a, b = _keyed(tmp_path, "machine-a/keys"), _keyed(tmp_path, "machine-b/etc/wmr")
    sa = load_scenario(_write(tmp_path, "a.toml", {**data, "security": {"auth": True, "key_file": str(a)}}))
    sb = load_scenario(_write(tmp_path, "b.toml", {**data, "security": {"auth": True, "key_file": str(b)}}))
    assert sa.security.key_file != sb.security.key_file  # two paths, resolved
    assert handshake_digest(sa) == handshake_digest(sb)
    plain = load_scenario(_write(tmp_path, "plain.toml", data))
    assert handshake_digest(plain) != handshake_digest(sa)  # authentication itself is part of the scenario
    mac4 = load_scenario(_write(tmp_path, "mac4.toml", {**data, "security": {"auth": True, "key_file": str(a),
                                                                              "mac_bytes": 4}}))
    assert handshake_digest(mac4) != handshake_digest(sa)

    def strings(obj):
        if isinstance(obj, dict):
            for v in obj.values():
                yield from strings(v)
        elif isinstance(obj, list):
            for v in obj:
                yield from strings(v)
        elif isinstance(obj, str):
            yield obj

    for sc in (sa, sb, plain):
        leaked = [s for s in strings(handshake_dict(sc)) if str(tmp_path) in s or s.startswith("/")]
        assert leaked == [], leaked


def test_the_handshake_command_prints_labelled_values_json_and_bare_arguments(tmp_path, capsys):
    """`wmr-cosim handshake S`: labelled for people, `--json` for programs, `--args` for a foreign
    node's command line (examples/c_node); the digest each time the documented one, recomputed here
    from the resolved TOML (as in the first test); bad combinations and files: one line, exit 2."""
    from wmr_cosim.cosim.cli import main

    data, path = _base(tmp_path)
    for dotted in EXCLUDED:
        section, key = dotted.split(".")
        data.get(section, {}).pop(key, None)
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    digest = hashlib.sha256(b"wmr-cosim handshake 1\n" + blob.encode()).digest()[:8][::-1].hex()  # little endian
    n, dt = len(data["robots"]), data["run"]["dt"]
    assert (n, dt) == (3, 0.002)

    assert main(["handshake", str(path)]) == 0
    assert capsys.readouterr().out == f"scenario digest {digest}  robots 3  dt 0.002 s\n"
    assert main(["handshake", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"scenario": str(path), "digest": digest, "robots": 3,
                                                    "dt_s": 0.002, "version": 1}
    assert main(["handshake", "--args", str(path)]) == 0
    assert capsys.readouterr().out.split() == [digest, "3", "0.002"]  # what wmr_node takes after U_R U_L

    with pytest.raises(SystemExit) as exc:
        main(["handshake", str(path), "--json", "--args"])
    assert exc.value.code == 2
    assert main(["handshake", str(tmp_path / "missing.toml"), "--json"]) == 2
    err = capsys.readouterr()
    assert err.out == "" and err.err.count("\n") == 2 and "missing.toml" in err.err.splitlines()[-1]
