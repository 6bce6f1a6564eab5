"""bus/catalog.py codecs on DBC layouts that bus/wmr.dbc does not use, against cantools.

wmr.dbc is byte-aligned little-endian throughout, so its tests only exercise the struct
fast path. The catalog compiles any DBC, though: unaligned little-endian signals go
through the shift/mask code, big-endian ones fall back to cantools, extended-ID messages
are skipped, float signals are range- and finiteness-checked. Each layout here is checked
on random values (encode bytes and decoded values identical to cantools) and on random
payloads (decoded exactly as cantools, or rejected iff a raw value lies outside the raw
values cantools gives the DBC minimum and maximum).
"""
from __future__ import annotations

import math
import random
import struct

import can
import cantools
import pytest

from wmr_cosim.bus.catalog import Catalog, EncodeRangeError

HEAD = '''VERSION ""

NS_ :
    SIG_VALTYPE_

BS_:

BU_: MASTER R00 R01

'''

LAYOUTS = {
    # unaligned little-endian, signed and unsigned, with offsets: shift/mask code
    "bits": ("command", 0, '''BO_ 32 CMD_00: 8 R00
 SG_ u_R : 0|12@1- (0.01,0) [-20|20] "V" MASTER
 SG_ u_L : 12|20@1+ (0.5,-100) [-100|400000] "V" MASTER
 SG_ step : 32|32@1+ (1,0) [0|4294967295] "" MASTER
''', "bits"),
    # a 3-bit and a 13-bit signal, a signed one spanning bytes, an unused gap
    "bits-gap": ("heartbeat", 1, '''BO_ 1793 HB_01: 8 R01
 SG_ state : 1|3@1+ (1,0) [0|5] "" MASTER
 SG_ rejects : 5|13@1- (1,0) [-4000|4000] "" MASTER
 SG_ step : 24|32@1+ (1,0) [0|4000000000] "" MASTER
''', "bits"),
    # big-endian (Motorola) signals: cantools codec
    "motorola": ("heartbeat", 0, '''BO_ 1792 HB_00: 8 R00
 SG_ state : 7|8@0+ (1,0) [0|3] "" MASTER
 SG_ rejects : 23|16@0- (1,0) [-30000|30000] "" MASTER
 SG_ step : 39|32@0+ (1,0) [0|4294967295] "" MASTER
''', "cantools"),
    # byte-aligned with offsets, unsigned 8/16 bit, a float64 with a range, gaps: struct
    "struct-offsets": ("command", 1, '''BO_ 33 CMD_01: 16 R01
 SG_ u_R : 8|16@1+ (0.01,-300) [-300|300] "V" MASTER
 SG_ u_L : 32|64@1- (1,0) [-1000|1000] "V" MASTER
 SG_ step : 104|8@1+ (1,0) [0|200] "" MASTER
''', "struct"),
    # float32 signals with a scale and offset (raw = (phys - offset) / scale, as a float)
    "float-scaled": ("command", 0, '''BO_ 32 CMD_00: 12 R00
 SG_ u_R : 0|32@1- (0.5,1) [-100|100] "V" MASTER
 SG_ u_L : 32|32@1- (2,-3) [-1000|1000] "V" MASTER
 SG_ step : 64|32@1+ (1,0) [0|4294967295] "" MASTER
''', "struct"),
    # a float32 that does not start on a byte: neither struct nor shift/mask code can pack it
    "float-unaligned": ("command", 0, '''BO_ 32 CMD_00: 8 R00
 SG_ u_R : 4|32@1- (1,0) [-1000|1000] "V" MASTER
 SG_ u_L : 36|16@1- (0.01,0) [-300|300] "V" MASTER
 SG_ step : 52|12@1+ (1,0) [0|4095] "" MASTER
''', "cantools"),
}
VALTYPES = {"struct-offsets": "SIG_VALTYPE_ 33 u_L : 2;\n",
            "float-scaled": "SIG_VALTYPE_ 32 u_R : 1;\nSIG_VALTYPE_ 32 u_L : 1;\n",
            "float-unaligned": "SIG_VALTYPE_ 32 u_R : 1;\n"}


def _catalog(tmp_path, name):
    kind, robot, text, fast = LAYOUTS[name]
    p = tmp_path / f"{name}.dbc"
    p.write_text(HEAD + text + "\n" + VALTYPES.get(name, ""))
    db = cantools.database.load_file(str(p), strict=True)
    return Catalog(p), db.messages[0], kind, robot, fast


def _value(sig, rng):
    r = rng.random()
    v = sig.minimum if r < 0.1 else sig.maximum if r < 0.2 else rng.uniform(sig.minimum, sig.maximum)
    if sig.conversion.scale == 1 and not sig.is_float:
        v = int(round(v))
    return v


def _raw_in_range(sig, raw):
    conv = sig.conversion.numeric_scaled_to_raw
    return conv(sig.minimum) <= raw <= conv(sig.maximum)


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_layout_codec_identical_to_cantools(tmp_path, name):
    cat, m, kind, robot, fast = _catalog(tmp_path, name)
    assert cat.codec_kind(kind, robot) == fast
    rng = random.Random(name)
    for _ in range(300):
        values = {s.name: _value(s, rng) for s in m.signals}
        msg = cat.encode(kind, robot, values)
        assert bytes(msg.data) == bytes(m.encode(values, strict=True)), values
        assert msg.arbitration_id == m.frame_id and len(msg.data) == m.length
        fr = cat.decode(msg)
        assert fr is not None and (fr.kind, fr.robot) == (kind, robot)
        ref = m.decode(bytes(msg.data), decode_choices=False)
        assert fr.fields.keys() == ref.keys()
        for k, v in ref.items():
            assert fr.fields[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k
    assert cat.rejects.total == 0
    # random payloads: decoded as cantools does, or rejected as out of range
    rejected = accepted = 0
    for _ in range(600):
        data = bytes(rng.randrange(256) for _ in range(m.length))
        fr = cat.decode(can.Message(arbitration_id=m.frame_id, data=data, is_fd=True, is_extended_id=False))
        raw = m.decode(data, decode_choices=False, scaling=False)
        ok = all(math.isfinite(raw[s.name]) if s.is_float else _raw_in_range(s, raw[s.name]) for s in m.signals)
        ok = ok and all(s.minimum <= m.decode(data, decode_choices=False)[s.name] <= s.maximum
                        for s in m.signals if s.is_float)
        if ok:
            accepted += 1
            assert fr is not None, data.hex()
            ref = m.decode(data, decode_choices=False)
            for k, v in ref.items():
                assert fr.fields[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k
        else:
            rejected += 1
            assert fr is None, data.hex()
    assert rejected and accepted
    assert cat.rejects.as_dict().keys() <= {"out_of_range", "non_finite"}
    assert sum(cat.rejects.as_dict().values()) == rejected


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_layout_encoder_refuses_out_of_range(tmp_path, name):
    cat, m, kind, robot, _ = _catalog(tmp_path, name)
    base = {s.name: s.minimum for s in m.signals}
    for s in m.signals:
        span = s.maximum - s.minimum
        for bad in (s.maximum + max(span * 1e-3, 1), s.minimum - max(span * 1e-3, 1)):
            with pytest.raises(EncodeRangeError):
                cat.encode(kind, robot, {**base, s.name: bad})
        cat.encode(kind, robot, {**base, s.name: s.maximum})  # the bounds themselves are valid


def test_float64_signal_non_finite_and_out_of_range_rejected(tmp_path):
    cat, m, kind, robot, _ = _catalog(tmp_path, "struct-offsets")
    good = cat.encode(kind, robot, {"u_R": 1.0, "u_L": 2.5, "step": 3})
    for bad, reason in ((math.nan, "non_finite"), (math.inf, "non_finite"), (1000.5, "out_of_range"),
                        (-1000.5, "out_of_range")):
        data = bytearray(good.data)
        data[4:12] = struct.pack("<d", bad)
        assert cat.decode(can.Message(arbitration_id=33, data=bytes(data), is_fd=True, is_extended_id=False)) is None
    assert cat.rejects.as_dict() == {"non_finite": 2, "out_of_range": 2}


def test_extended_id_and_foreign_messages_are_not_part_of_the_catalog(tmp_path):
    """Messages that are not the catalog's (unknown name prefix, 29-bit ID) are skipped, wherever
    they stand in the file; the ones after them still load."""
    text = '''BO_ 5 FOO_00: 8 R00
 SG_ a : 0|8@1+ (1,0) [0|255] "" MASTER

BO_ 2147483681 CMD_01: 8 R01
 SG_ u_R : 0|16@1- (0.002,0) [-65.534|65.534] "V" MASTER
 SG_ u_L : 16|16@1- (0.002,0) [-65.534|65.534] "V" MASTER
 SG_ step : 32|32@1+ (1,0) [0|4294967295] "" MASTER

''' + LAYOUTS["bits"][2] + '''
BO_ 2147483681 CMD_01: 8 R01
 SG_ u_R : 0|16@1- (0.002,0) [-65.534|65.534] "V" MASTER
 SG_ u_L : 16|16@1- (0.002,0) [-65.534|65.534] "V" MASTER
 SG_ step : 32|32@1+ (1,0) [0|4294967295] "" MASTER
'''
    p = tmp_path / "ext.dbc"
    p.write_text(HEAD + text)
    db = cantools.database.load_file(str(p), strict=True)
    assert db.get_message_by_name("CMD_01").is_extended_frame
    cat = Catalog(p)
    assert cat.kind_of(33) is None and cat.kind_of(32) == ("command", 0)
    with pytest.raises(ValueError):
        cat.encode_command(1, 0, 0.0, 0.0)
    assert cat.kind_map() == {32: "command"} and cat.kind_of(5) is None
    assert cat.n_robots == 1  # robot 0 only: the extended CMD_01 does not count
    p2 = tmp_path / "sync-only.dbc"
    p2.write_text(HEAD + '''BO_ 16 SYNC: 4 MASTER
 SG_ step : 0|32@1+ (1,0) [0|4294967295] "" Vector__XXX
''')
    only = Catalog(p2)
    assert only.n_robots == 0 and only.decode(only.encode_sync(7)).fields == {"step": 7}
    with pytest.raises(ValueError):
        only.encode_command(0, 0, 0.0, 0.0)


def test_segment_header_count_and_index_bounds():
    cat = Catalog()
    wl = cat.weight_layout
    payload = bytes(range(wl.payload_bytes))
    for seq, index, count in ((0, 0, 1), (65535, wl.max_count - 1, wl.max_count), (7, 3, 4)):
        msg = cat.encode_segment(2, seq, index, count, payload)
        fr = cat.decode(msg)
        assert fr is not None and fr.fields == {"seq": seq, "index": index, "count": count, "payload": payload}
        ref = cat.message("weight", 2).decode(bytes(msg.data))
        assert (ref["seq"], ref["index"], ref["count"]) == (seq, index, count)
    for seq, index, count in ((0, 0, 0), (0, 1, 1), (0, -1, 1), (-1, 0, 1), (65536, 0, 1), (0, 0, wl.max_count + 1)):
        with pytest.raises(EncodeRangeError):
            cat.segment_bytes(seq, index, count, payload)
    with pytest.raises(ValueError):
        cat.segment_bytes(0, 0, 1, payload[:-1])
    # count = 0 on the wire (header built by hand) is out of range
    data = (0).to_bytes(wl.header_bytes, "little") + payload
    assert cat.decode_segment_header(data) is None


@pytest.mark.parametrize("order", ["0", "1"], ids=["motorola-cantools", "intel-struct"])
def test_signal_without_range(tmp_path, order):
    """A signal with no DBC range ([0|0]) accepts any value its bits hold (both codecs)."""
    p = tmp_path / "norange.dbc"
    start = {"0": (7, 23, 39), "1": (0, 8, 24)}[order]
    p.write_text(HEAD + f'''BO_ 1792 HB_00: 8 R00
 SG_ state : {start[0]}|8@{order}+ (1,0) [0|3] "" MASTER
 SG_ rejects : {start[1]}|16@{order}- (1,0) [0|0] "" MASTER
 SG_ step : {start[2]}|32@{order}+ (1,0) [0|4294967295] "" MASTER
''')
    cat = Catalog(p)
    m = cantools.database.load_file(str(p)).messages[0]
    assert m.get_signal_by_name("rejects").minimum is None
    assert cat.codec_kind("heartbeat", 0) == ("cantools" if order == "0" else "struct")
    for v in (-32768, -5, 0, 32767):
        msg = cat.encode("heartbeat", 0, {"state": 1, "rejects": v, "step": 9})
        assert bytes(msg.data) == bytes(m.encode({"state": 1, "rejects": v, "step": 9}))
        assert cat.decode(msg).fields["rejects"] == v


def test_reject_counter():
    from wmr_cosim.bus.catalog import RejectCounter
    c = RejectCounter()
    assert c["x"] == 0 and c.total == 0 and c.as_dict() == {}
    c.add("b")
    c.add("a", 3)
    c.add("b")
    assert (c["a"], c["b"], c.total) == (3, 2, 5)
    assert list(c.as_dict().items()) == [("a", 3), ("b", 2)] and repr(c) == "RejectCounter({'a': 3, 'b': 2})"
    c.clear()
    assert c.total == 0


def test_named_encoders_defaults_and_messages():
    cat = Catalog()
    for msg in (cat.encode_sync(3), cat.encode_command(1, 3, 0.5, -0.5), cat.encode_heartbeat(2, 3, "ready"),
                cat.encode_sensor(0, 3, [0.0] * 9), cat.encode_segment(1, 0, 0, 1, bytes(59))):
        assert msg.timestamp == 0.0 and msg.is_fd and msg.bitrate_switch and not msg.is_extended_id
    assert cat.encode_sync(3, timestamp=1.25).timestamp == 1.25
    assert Catalog(brs=False).encode_sync(1).bitrate_switch is False
    hb = cat.decode(cat.encode_heartbeat(2, 3, "ready", timestamp=2.5))
    assert hb.fields == {"state": 1, "rejects": 0, "step": 3}
    assert cat.decode(cat.encode_heartbeat(2, 3, "fault", rejects=10**6)).fields["rejects"] == 65535
    assert cat.decode(cat.encode_heartbeat(2, 3, 2, rejects=7)).fields == {"state": 2, "rejects": 7, "step": 3}
    for name, value in {"boot": 0, "ready": 1, "running": 2, "fault": 3}.items():  # the heartbeat states
        assert cat.decode(cat.encode_heartbeat(0, 1, name)).fields["state"] == value
    with pytest.raises(ValueError, match=r"outside 0\.\.31"):
        cat.encode_command(32, 0, 0.0, 0.0)
    with pytest.raises(ValueError, match=r"outside 0\.\.31"):
        cat.frame_id("sensor", -1)
    with pytest.raises(ValueError):
        cat.encode_sensor(0, 0, [0.0] * 8)
    with pytest.raises(ValueError):
        cat.encode("weight", 0, {})
    assert cat.length("sensor") == 32 and cat.n_robots == 32
    with pytest.raises(KeyError):
        cat.length("nothing")


def test_weight_layout_from_another_dbc(tmp_path):
    """A WSEG layout with a 56-bit header (seq 16, index 16, count 24 bits) and index range
    [0|100], count [1|200]: header 7 bytes, payload 57, at most 101 segments (index + 1)."""
    payload = "".join(f' SG_ D{i} : {56 + 64 * i}|64@1+ (1,0) [0|18446744073709551615] "" Vector__XXX\n' for i in range(7))
    p = tmp_path / "wseg.dbc"
    p.write_text(HEAD + '''BO_ 1024 WSEG_00: 64 R00
 SG_ seq : 0|16@1+ (1,0) [0|65535] "" Vector__XXX
 SG_ index : 16|16@1+ (1,0) [0|100] "" Vector__XXX
 SG_ count : 32|24@1+ (1,0) [1|200] "" Vector__XXX
''' + payload + ''' SG_ D7 : 504|8@1+ (1,0) [0|255] "" Vector__XXX
''')
    cat = Catalog(p)
    wl = cat.weight_layout
    assert (wl.header_bytes, wl.payload_bytes, wl.length, wl.max_count) == (7, 57, 64, 101)
    assert wl.seq == (0, 0xFFFF) and wl.index == (16, 0xFFFF) and wl.count == (32, 0xFFFFFF)
    msg = cat.encode_segment(0, 9, 100, 101, bytes(range(57)))
    ref = cantools.database.load_file(str(p)).messages[0].decode(bytes(msg.data))
    assert (ref["seq"], ref["index"], ref["count"]) == (9, 100, 101)
    assert cat.decode(msg).fields["payload"] == bytes(range(57))
    with pytest.raises(EncodeRangeError):
        cat.encode_segment(0, 9, 0, 102, bytes(57))


def test_dbc_is_loaded_strictly(tmp_path):
    """Overlapping signals are an error in the DBC, not silently accepted."""
    p = tmp_path / "overlap.dbc"
    p.write_text(HEAD + LAYOUTS["bits"][2].replace("SG_ u_L : 12|20@1+", "SG_ u_L : 8|20@1+"))
    with pytest.raises(Exception):
        Catalog(p)
    cantools.database.load_file(str(p), strict=False)  # loadable when not strict: the check is the catalog's
