"""The DBC catalog and its codecs: loads, round-trips, identity with cantools, rejects."""
from __future__ import annotations

import math
import random
import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from conftest import examples

from wmr_cosim.bus import gen_dbc
from wmr_cosim.bus.catalog import DBC_PATH, KINDS, REALTIME_ONLY, REJECT_REASONS, SENSOR_FIELDS, Catalog, EncodeRangeError

ROOT = Path(__file__).resolve().parents[1]
CAT = Catalog()
DB = cantools.database.load_file(str(DBC_PATH))


def _all_layouts():
    for m in DB.messages:
        yield m


def test_dbc_loads_with_every_message_fd_and_11_bit():
    names = {m.name for m in DB.messages}
    # ... the start-up HELLO of the master and of each robot, and the real-time END of the master
    assert len(DB.messages) == 1 + 4 * 32 + 1 + 32 + 1
    assert {"SYNC", "HELLO", "END"} <= names
    for k in range(32):
        assert {f"CMD_{k:02d}", f"SENS_{k:02d}", f"WSEG_{k:02d}", f"HB_{k:02d}", f"HELLO_{k:02d}"} <= names
    for m in DB.messages:
        assert m.is_fd, m.name
        assert not m.is_extended_frame
        assert m.frame_id < 0x800
        assert m.length in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def test_priorities_follow_ids():
    """SYNC < every command < every sensor frame < every weight segment < every heartbeat."""
    ids = {kind: [CAT.frame_id(kind, k) for k in range(32)] for kind in ("command", "sensor", "weight", "heartbeat")}
    assert CAT.frame_id("sync") < min(ids["command"])
    assert max(ids["command"]) < min(ids["sensor"])
    assert max(ids["sensor"]) < min(ids["weight"])
    assert max(ids["weight"]) < min(ids["heartbeat"])
    # the start-up HELLO (real-time handshake, never during the steps) comes after every heartbeat
    hello = [CAT.frame_id("hello", None)] + [CAT.frame_id("hello", k) for k in range(32)]
    assert max(ids["heartbeat"]) < min(hello)
    # END (real time, once at the end of a run) right after SYNC: ahead of every robot's frame, and
    # no pair of the other IDs changes its order
    end = DB.get_message_by_name("END").frame_id
    assert CAT.frame_id("sync") < end < min(ids["command"])
    all_ids = [CAT.frame_id("sync"), end] + sum(ids.values(), []) + hello
    assert len(set(all_ids)) == len(all_ids) == len(DB.messages) == 163


# The catalog as designed (docs/design.md, "One communication step" and "The budget"), written here and not
# taken from bus/gen_dbc.py: kind -> (ID of robot 0, bytes, sender, signals). A signal is (name, start
# bit, length, signed, scale, unit); every signal is little-endian with offset 0 and the range its raw
# bits allow (symmetric for signed ones). Resolutions: positions 10 um, angles and velocities 1e-6,
# wheel speeds 5 mrad/s, voltages 2 mV, currents 2 mA; a weight segment is a 40-bit header (seq, segment
# index, segment count) and 59 raw payload bytes (7 x 64 + 24 bits).
_DESIGN = {
    "SYNC": (0x010, 4, "MASTER", [("step", 0, 32, False, 1, None)]),
    "CMD": (0x020, 8, "R", [("u_R", 0, 16, True, 0.002, "V"), ("u_L", 16, 16, True, 0.002, "V"),
                            ("step", 32, 32, False, 1, None)]),
    "SENS": (0x080, 32, "MASTER", [
        ("x", 0, 32, True, 1e-5, "m"), ("y", 32, 32, True, 1e-5, "m"), ("theta", 64, 32, True, 1e-6, "rad"),
        ("v", 96, 32, True, 1e-6, "m/s"), ("omega", 128, 32, True, 1e-6, "rad/s"),
        ("omega_R", 160, 16, True, 0.005, "rad/s"), ("omega_L", 176, 16, True, 0.005, "rad/s"),
        ("i_R", 192, 16, True, 0.002, "A"), ("i_L", 208, 16, True, 0.002, "A"), ("step", 224, 32, False, 1, None)]),
    "WSEG": (0x400, 64, "R", [("seq", 0, 16, False, 1, None), ("index", 16, 12, False, 1, None),
                              ("count", 28, 12, False, 1, None)]
             + [(f"D{i}", 40 + 64 * i, 64, False, 1, None) for i in range(7)] + [("D7", 488, 24, False, 1, None)]),
    "HB": (0x700, 8, "R", [("state", 0, 8, False, 1, None), ("rejects", 16, 16, False, 1, None),
                           ("step", 32, 32, False, 1, None)]),
    # the master's HELLO at 0x740, robot k's at 0x741 + k: version, robot count, dt (1 us), 64-bit scenario digest
    "HELLO": (0x740, 16, "MASTER+R", [("version", 0, 8, False, 1, None), ("n_robots", 8, 8, False, 1, None),
                                      ("dt", 32, 32, False, 1e-6, "s"), ("hash", 64, 64, False, 1, None)]),
    # the master's END at 0x011 (real time): steps done, reason 0..2, low 24 bits of the scenario digest
    "END": (0x011, 8, "MASTER", [("steps", 0, 32, False, 1, None), ("reason", 32, 8, False, 1, None),
                                 ("digest", 40, 24, False, 1, None)]),
}
N_ROBOTS = 32


def _check_against_design(db) -> None:
    expected = {}
    for kind, (base, length, sender, sigs) in _DESIGN.items():
        if kind in ("SYNC", "END"):
            expected[kind] = (base, length, [sender], sigs)
            continue
        if kind == "HELLO":
            expected["HELLO"] = (base, length, ["MASTER"], sigs)
            for k in range(N_ROBOTS):
                expected[f"HELLO_{k:02d}"] = (base + 1 + k, length, [f"R{k:02d}"], sigs)
            continue
        for k in range(N_ROBOTS):
            expected[f"{kind}_{k:02d}"] = (base + k, length, [sender if sender == "MASTER" else f"R{k:02d}"], sigs)
    got = {m.name: m for m in db.messages}
    assert set(got) == set(expected)
    for name, (fid, length, senders, sigs) in expected.items():
        m = got[name]
        assert (m.frame_id, m.length, m.senders) == (fid, length, senders), name
        assert m.is_fd and not m.is_extended_frame, name
        assert [s.name for s in m.signals] == [x[0] for x in sigs], name
        for s, (sname, start, nbits, signed, scale, unit) in zip(m.signals, sigs):
            assert (s.start, s.length, s.is_signed, s.byte_order, s.offset) == (start, nbits, signed, "little_endian", 0)
            assert s.scale == pytest.approx(scale, rel=1e-12) and (s.unit or None) == unit, (name, sname)
            lo, hi = ((-(2 ** (nbits - 1) - 1), 2 ** (nbits - 1) - 1) if signed else (0, 2 ** nbits - 1))
            if sname == "count":  # a segment count of 0 is no segment; 4095 is the 12-bit maximum
                lo, hi = 1, 4095
            elif sname == "index":
                lo, hi = 0, 4094
            elif sname == "state":  # heartbeat states 0..3
                lo, hi = 0, 3
            elif sname == "reason":  # END: complete, error, interrupted
                lo, hi = 0, 2
            assert s.minimum == pytest.approx(lo * scale) and s.maximum == pytest.approx(hi * scale), (name, sname)
        bits = sorted((s.start, s.start + s.length) for s in m.signals)  # no overlap, inside the frame
        assert all(a[1] <= b[0] for a, b in zip(bits, bits[1:])) and bits[-1][1] <= 8 * m.length, name
        # cantools encodes the bounds of every signal and decodes them back
        for pick in (0, 1):
            vals = {s.name: (s.minimum, s.maximum)[pick] for s in m.signals}
            back = m.decode(m.encode(vals, strict=True), decode_choices=False, scaling=True)
            assert back == pytest.approx(vals), name


def test_committed_dbc_is_the_designed_catalog():
    _check_against_design(DB)
    # an FD bus: cantools reads every frame as FD (VFrameFormat = StandardCAN_FD) and the bus type
    assert DB.dbc.attributes["BusType"].value == "CAN FD"


def test_generator_writes_the_designed_catalog():
    """bus/gen_dbc.py's text, parsed by cantools, against the same design table (not against the file)."""
    _check_against_design(cantools.database.load_string(gen_dbc.dbc_text(), database_format="dbc"))


def test_cantools_dump_shows_every_message():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DBC_PATH)],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    for m in DB.messages:
        assert f"Name:           {m.name}\n" in out


def test_codecs_use_fast_paths():
    assert CAT.codec_kind("sync") == "struct"
    for kind in ("command", "sensor", "heartbeat"):
        assert CAT.codec_kind(kind, 5) == "struct"
    assert CAT.codec_kind("weight", 5) == "segment"


def _random_value(sig, rng: random.Random):
    """A physical value inside the DBC range, sometimes exactly on a bound."""
    lo, hi = sig.minimum, sig.maximum
    r = rng.random()
    if r < 0.05:
        v = lo
    elif r < 0.1:
        v = hi
    else:
        v = rng.uniform(lo, hi)
    if sig.conversion.scale == 1 and not sig.is_float:
        v = int(round(v))
    return v


def _field_order(kind):
    return {"sync": (), "command": ("u_R", "u_L"), "sensor": SENSOR_FIELDS, "heartbeat": ("state", "rejects")}[kind]


_SEEDS = {"sync": 11, "command": 12, "sensor": 13, "heartbeat": 14}


@pytest.mark.parametrize("kind", ["sync", "command", "sensor", "heartbeat"])
def test_fast_path_identical_to_cantools_on_random_values(kind):
    rng = random.Random(_SEEDS[kind])  # fixed: str hashes change per process (PYTHONHASHSEED)
    for trial in range(300):
        robot = None if kind == "sync" else rng.randrange(32)
        msg_def = CAT.message(kind, robot)
        values = {s.name: _random_value(s, rng) for s in msg_def.signals}
        ref = bytes(msg_def.encode(values, strict=True))
        if kind == "sync":
            msg = CAT.encode_sync(values["step"])
        elif kind == "command":
            msg = CAT.encode_command(robot, values["step"], values["u_R"], values["u_L"])
        elif kind == "sensor":
            msg = CAT.encode_sensor(robot, values["step"], [values[n] for n in SENSOR_FIELDS])
        else:
            msg = CAT.encode_heartbeat(robot, values["step"], values["state"], values["rejects"])
        assert bytes(msg.data) == ref, (kind, values)
        assert msg.arbitration_id == msg_def.frame_id and msg.is_fd and not msg.is_extended_id
        fr = CAT.decode(msg)
        assert fr is not None and fr.kind == kind and fr.robot == robot
        assert fr.fields == msg_def.decode(ref, decode_choices=False)
        # quantisation: at most half a resolution step (+ float rounding)
        for s in msg_def.signals:
            assert abs(fr.fields[s.name] - values[s.name]) <= 0.5 * s.conversion.scale * (1 + 1e-9) + 1e-12
    assert CAT.rejects.total == 0


def test_generic_encode_matches_named_encoders():
    a = CAT.encode("command", 4, {"u_R": 1.5, "u_L": -2.25, "step": 77})
    b = CAT.encode_command(4, 77, 1.5, -2.25)
    assert bytes(a.data) == bytes(b.data)
    m = CAT.encode_sensor(1, 3, dict(zip(SENSOR_FIELDS, range(9))))
    assert CAT.decode(m).fields == {**dict(zip(SENSOR_FIELDS, map(float, range(9)))), "step": 3}
    import numpy as np

    row = np.array([0.81234567, -0.4, 1.2, 0.9, -0.3, 16.2, 19.1, 2.5, -1.75])
    assert bytes(CAT.encode_sensor(1, 3, row).data) == bytes(CAT.encode_sensor(1, 3, row.tolist()).data)
    with pytest.raises(ValueError, match="needs 9 values"):
        CAT.encode_sensor(1, 3, row[:8])


def test_round_trip_every_message_in_the_catalog():
    """Every one of the catalog's 162 messages encodes and decodes back to its own kind and robot; the
    real-time END (not a kind of the catalog: tests/test_end_frame.py) is counted as an unknown ID."""
    for m in DB.messages:
        if m.name in REALTIME_ONLY:
            assert CAT.kind_of(m.frame_id) is None
            cat = Catalog()
            assert cat.decode(can.Message(arbitration_id=m.frame_id, data=bytes(m.length), is_fd=True,
                                          is_extended_id=False)) is None
            assert cat.rejects.as_dict() == {"unknown_id": 1}
            continue
        kind, robot = CAT.kind_of(m.frame_id)
        if kind == "weight":
            msg = CAT.encode_segment(robot, 65535, 7, 9, bytes(range(59)))
            fr = CAT.decode(msg)
            assert fr.fields == {"seq": 65535, "index": 7, "count": 9, "payload": bytes(range(59))}
            raw = m.decode(bytes(msg.data))
            assert (raw["seq"], raw["index"], raw["count"]) == (65535, 7, 9)
            continue
        for pick in (min, max, lambda a, b: 0.3 * a + 0.7 * b):
            fields = {s.name: pick(s.minimum, s.maximum) for s in m.signals}
            fr = CAT.decode(CAT.encode(kind, robot, fields))
            assert (fr.kind, fr.robot) == (kind, robot)
            for s in m.signals:  # back within half a resolution step
                assert abs(fr.fields[s.name] - fields[s.name]) <= 0.5 * s.conversion.scale * (1 + 1e-6), s.name
    assert CAT.rejects.total == 0


def test_segment_header_identical_to_cantools():
    rng = random.Random(3)
    for _ in range(200):
        seq, count = rng.randrange(65536), rng.randrange(1, 4096)
        index = rng.randrange(count)
        payload = bytes(rng.randrange(256) for _ in range(59))
        robot = rng.randrange(32)
        ours = CAT.encode_segment(robot, seq, index, count, payload)
        m = CAT.message("weight", robot)
        ref = m.decode(bytes(ours.data))
        assert (ref["seq"], ref["index"], ref["count"]) == (seq, index, count)
        assert bytes(m.encode(ref, strict=True)) == bytes(ours.data)


def test_encode_refuses_out_of_range_and_non_finite():
    with pytest.raises(EncodeRangeError, match="u_R"):
        CAT.encode_command(0, 1, 70.0, 0.0)
    with pytest.raises(EncodeRangeError, match="u_L"):
        CAT.encode_command(0, 1, 0.0, math.nan)
    with pytest.raises(EncodeRangeError, match="x"):
        CAT.encode_sensor(0, 1, [math.inf] + [0.0] * 8)
    with pytest.raises(EncodeRangeError, match="step"):
        CAT.encode_sync(-1)
    with pytest.raises(EncodeRangeError, match="step"):
        CAT.encode_sync(2**32)
    with pytest.raises(ValueError, match="robot"):
        CAT.encode_command(32, 1, 0.0, 0.0)
    # the range bounds themselves encode, byte for byte as cantools does
    msg = CAT.encode_command(0, 1, 65.534, -65.534)
    ref = DB.get_message_by_name("CMD_00").encode({"u_R": 65.534, "u_L": -65.534, "step": 1}, strict=True)
    assert bytes(msg.data) == bytes(ref)


def _fd(fid, data, **kw):
    return can.Message(arbitration_id=fid, data=data, is_extended_id=kw.pop("ext", False), is_fd=kw.pop("fd", True), **kw)


def test_rejects_are_counted_by_reason_and_never_raise():
    cat = Catalog()
    good = cat.encode_command(2, 5, 1.0, 2.0)
    cases = [
        (_fd(0x7FF, bytes(8)), "unknown_id"),
        (_fd(0x022, bytes(8), ext=True), "extended_id"),
        (_fd(0x022, bytes(12)), "wrong_length"),
        (_fd(0x022, bytes(4)), "wrong_length"),
        (_fd(0x022, b"\x00\x80" + bytes(6)), "out_of_range"),  # raw -32768: outside +-32767
        (_fd(0x702, b"\x07" + bytes(7)), "out_of_range"),  # heartbeat state 7 (0..3)
        (_fd(0x402, bytes(64)), "out_of_range"),  # weight segment count 0
        (_fd(0x022, bytes(good.data), fd=False), "not_fd"),
        (can.Message(arbitration_id=0x022, is_extended_id=False, is_remote_frame=True, dlc=8), "remote_frame"),
        (can.Message(arbitration_id=0x022, is_extended_id=False, is_error_frame=True), "error_frame"),
        (object(), "malformed"),
    ]
    for msg, reason in cases:
        before = cat.rejects[reason]
        assert cat.decode(msg) is None
        assert cat.rejects[reason] == before + 1, reason
    assert cat.rejects.total == len(cases)
    assert set(cat.rejects.as_dict()) <= set(REJECT_REASONS)
    assert cat.decode(good).fields == {"u_R": 1.0, "u_L": 2.0, "step": 5}


def test_float_signals_reject_non_finite(tmp_path):
    """A DBC variant with a float32 signal (SIG_VALTYPE_): NaN/inf frames are rejected."""
    text = DBC_PATH.read_text()
    text = text.replace(' SG_ x : 0|32@1- (0.00001,0) [-21474.83647|21474.83647] "m" R00',
                        ' SG_ x : 0|32@1- (1,0) [-1000|1000] "m" R00')
    text += "SIG_VALTYPE_ 128 x : 1;\n"
    p = tmp_path / "float.dbc"
    p.write_text(text)
    cat = Catalog(p)
    assert cantools.database.load_file(str(p)).get_message_by_name("SENS_00").get_signal_by_name("x").is_float
    ok = cat.encode_sensor(0, 1, [12.5] + [0.0] * 8)
    ref = cat.message("sensor", 0).encode({**dict(zip(SENSOR_FIELDS, [12.5] + [0.0] * 8)), "step": 1})
    assert bytes(ok.data) == bytes(ref)
    assert cat.decode(ok).fields["x"] == 12.5
    for bad in (math.nan, math.inf, -math.inf):
        data = bytearray(ok.data)
        data[0:4] = __import__("struct").pack("<f", bad)
        assert cat.decode(_fd(0x080, bytes(data))) is None
    assert cat.rejects["non_finite"] == 3
    data = bytearray(ok.data)
    data[0:4] = __import__("struct").pack("<f", 5000.0)
    assert cat.decode(_fd(0x080, bytes(data))) is None
    assert cat.rejects["out_of_range"] == 1


@settings(max_examples=examples(400), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fid=st.integers(0, 0x7FF), data=st.binary(max_size=64), fd=st.booleans(), ext=st.booleans())
def test_decoder_fuzz_never_raises_and_counts(fid, data, fd, ext):
    cat = Catalog()
    msg = can.Message(arbitration_id=fid, data=data, is_fd=fd, is_extended_id=ext)
    fr = cat.decode(msg)
    if fr is None:
        assert cat.rejects.total == 1
    else:
        assert cat.rejects.total == 0
        assert fr.kind in KINDS and not ext and fd
        m = DB.get_message_by_frame_id(fid)
        assert len(data) == m.length
        if fr.kind != "weight":
            assert fr.fields == m.decode(data, decode_choices=False)
            raw = m.decode(data, decode_choices=False, scaling=False)
            assert all(_raw_in_range(s, raw[s.name]) for s in m.signals)


def _raw_in_range(sig, raw) -> bool:
    """In range = between the raw values cantools' own conversion gives the DBC min and max."""
    conv = sig.conversion.numeric_scaled_to_raw
    return conv(sig.minimum) <= raw <= conv(sig.maximum)


_KNOWN = sorted(m.frame_id for m in DB.messages if m.name not in REALTIME_ONLY)  # the catalog's


@settings(max_examples=examples(400), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fid=st.sampled_from(_KNOWN), seed=st.binary(min_size=64, max_size=64))
def test_decoder_fuzz_right_length_random_payloads(fid, seed):
    """Random bytes of the right length: either decode exactly as cantools, or out_of_range."""
    cat = Catalog()
    m = DB.get_message_by_frame_id(fid)
    data = seed[: m.length]
    fr = cat.decode(can.Message(arbitration_id=fid, data=data, is_fd=True, is_extended_id=False))
    raw = m.decode(data, decode_choices=False, scaling=False)
    in_range = all(_raw_in_range(s, raw[s.name]) for s in m.signals)
    if fr is None:
        assert not in_range and cat.rejects.as_dict() == {"out_of_range": 1}
    else:
        assert in_range and cat.rejects.total == 0
        if fr.kind == "weight":
            assert (fr.fields["seq"], fr.fields["index"], fr.fields["count"]) == (raw["seq"], raw["index"], raw["count"])
            assert fr.fields["payload"] == data[5:]
        else:
            assert fr.fields == m.decode(data, decode_choices=False)


def test_bus_imports_nothing_from_the_other_parts():
    code = ("import sys; import wmr_cosim.bus, wmr_cosim.bus.catalog, wmr_cosim.bus.weights, wmr_cosim.bus.url, wmr_cosim.bus.timing, wmr_cosim.bus.load, wmr_cosim.bus.log, wmr_cosim.bus.config; "
            "bad = [m for m in sys.modules if m.split('.')[:2] in (['wmr_cosim', 'controller'], ['wmr_cosim', 'cosim'], ['wmr_cosim', 'plant_fmus'])]; "
            "print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.strip() == "[]"
