"""bus/compiled/codec.py: the DBC's layout tables and the nopython codecs over them.

Held to cantools and to bus.catalog.Catalog (the Python codecs it must match bit for bit): on
every message of both DBCs (bus/wmr.dbc, bus/wmr_secoc.dbc) random in-range values give the
bytes of cantools and of the Catalog, and decode to the Catalog's and cantools' values bit for
bit; garbage frames (any ID, length, flags and bytes, the most negative raw values) give the
Catalog's reject reason; rounding ties follow Python's half-to-even rule; the 64-bit HELLO hash
survives above 2**63. Layouts wmr.dbc does not use (shift/mask packing, offsets, float32/64,
integer scales, no range, field overflow) come from small DBCs written here and in
test_mut_bus_catalog_layouts.py.
"""
from __future__ import annotations

import math
import random
import struct

import can
import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from conftest import examples
from test_mut_bus_catalog_layouts import HEAD, LAYOUTS, VALTYPES

from wmr_cosim.bus.catalog import KINDS, REALTIME_ONLY, REJECT_REASONS, SENSOR_FIELDS, Catalog, EncodeRangeError, _raw_bounds
from wmr_cosim.bus.compiled import codec as C
from wmr_cosim.bus.compiled import codec_gen, codegen
from wmr_cosim.bus.compiled.frames import FL_BRS, FL_ERR, FL_ESI, FL_EXT, FL_FD, FL_RTR

CATS = {False: Catalog(), True: Catalog(secured=True)}
LAYS = {sec: C.compile_layouts(cat) for sec, cat in CATS.items()}
MSGS = [(sec, m.name) for sec in (False, True) for m in CATS[sec].db.messages
        if m.name not in REALTIME_ONLY]  # (END: no kind of the catalog, so none of the compiled codec)
_HYP = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _u64(x: int) -> int:
    return x & (2**64 - 1)


def _i64(x: int) -> int:
    x = _u64(x)
    return x - 2**64 if x >= 2**63 else x


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _msg(cat: Catalog, L, name: str):
    m = cat.db.get_message_by_name(name)
    return m, int(L.id_msg[m.frame_id])


def _encode(L, m: int, names, values: dict):
    """The compiled encoder on {name: value}: (code, bytes)."""
    raw, val = C.make_signal_buffers(L)
    for s, n in enumerate(names):
        v = values[n]
        if L.sig[m, s, C.G_CONV] == C.CV_INT:
            raw[s] = _i64(v)
        else:
            val[s] = v
    out = np.full(64, 0xA5, np.uint8)
    code = C.encode(L, m, val, raw, out)
    return code, bytes(out[: L.msg[m, C.M_LENGTH]])


def _decode(L, fid: int, flags: int, data: bytes):
    raw, val = C.make_signal_buffers(L)
    buf = np.zeros(64, np.uint8)
    buf[: len(data)] = np.frombuffer(data, np.uint8)
    code = C.decode(L, fid, flags, len(data), buf, raw, val)
    return code, raw, val


def _names(cat: Catalog, fid: int):
    lay = cat._by_id[fid]
    return C.WSEG_HEADER if lay.codec is None else lay.codec.args


def _catalog_reason(cat: Catalog, msg: can.Message):
    before = dict(cat.rejects.counts)
    fr = cat.decode(msg)
    if fr is not None:
        return 0, fr
    (reason,) = [r for r, n in cat.rejects.counts.items() if n != before.get(r, 0)]
    return REJECT_REASONS.index(reason) + 1, None


def _assert_same_fields(L, m: int, names, fields: dict, raw, val):
    """Compiled raw/val against Catalog (or cantools) fields, bit for bit, type-insensitively."""
    for s, n in enumerate(names):
        assert _bits(val[s]) == _bits(float(fields[n])), (n, val[s], fields[n])
        if L.sig[m, s, C.G_CONV] == C.CV_INT:
            assert (_u64(int(raw[s])) if not L.sig[m, s, C.G_SIGNED] else int(raw[s])) == fields[n], n


# ---------------------------------------------------------------------- tables


@pytest.mark.parametrize("sec", [False, True], ids=["wmr", "secoc"])
def test_tables_are_the_catalog(sec):
    cat, L = CATS[sec], LAYS[sec]
    assert C.compile_layouts(cat) is L and C.compile_layouts(Catalog(secured=sec)) is L  # cached per DBC
    assert L.id_msg.shape == (2048,) and not L.id_msg.flags.writeable
    for fid in range(2048):
        ko = cat.kind_of(fid)
        m = int(L.id_msg[fid])
        if ko is None:
            assert m == -1
            continue
        kind, robot = ko
        row = L.msg[m]
        assert (row[C.M_FID], KINDS[row[C.M_KIND]], row[C.M_ROBOT]) == (fid, kind, -1 if robot is None else robot)
        assert C.msg_index(L, KINDS.index(kind), -1 if robot is None else robot) == m
        msg = cat.db.get_message_by_frame_id(fid)
        assert row[C.M_LENGTH] == msg.length and row[C.M_WRAP] == 0  # wmr.dbc: all struct code
        names = _names(cat, fid)
        assert row[C.M_NSIG] == len(names) and row[C.M_STEP] == (names.index("step") if "step" in names else -1)
        sigs = {s.name: s for s in msg.signals}
        for s, n in enumerate(names):
            sig, g, f = sigs[n], L.sig[m, s], L.sigf[m, s]
            assert (g[C.G_START], g[C.G_BITS], g[C.G_SIGNED], g[C.G_FLOAT]) == (
                sig.start, sig.length, sig.is_signed, sig.is_float)
            lo, hi = _raw_bounds(sig)
            assert (g[C.G_RAW_LO], g[C.G_RAW_HI]) == (_i64(lo), _i64(hi))
            assert g[C.G_CONV] == (C.CV_INT if n in C.RAW_SIGNALS else C.CV_LINEAR)
            if g[C.G_CONV] == C.CV_LINEAR:
                assert (f[C.F_PHYS_LO], f[C.F_PHYS_HI], f[C.F_SCALE], f[C.F_OFFSET]) == (
                    sig.minimum, sig.maximum, sig.scale, sig.offset)
        assert list(L.sig[m, : len(names), C.G_ORDER]) == sorted(range(len(names)), key=lambda i: sigs[names[i]].start)
    assert C.msg_index(L, C.K_COMMAND, 32) == -1 and C.msg_index(L, C.K_SYNC, 0) == -1
    assert C.msg_index(L, C.K_HELLO, -1) == L.id_msg[0x740] and C.msg_index(L, 9, 0) == -1
    wl = cat.weight_layout
    assert tuple(L.scal[: C.TX_FLAGS]) == (*wl.seq, *wl.index, *wl.count, wl.header_bytes, wl.payload_bytes,
                                            wl.length, wl.max_count)
    assert L.scal[C.TX_FLAGS] == FL_FD | FL_BRS
    assert C.compile_layouts(Catalog(brs=False, secured=sec)).scal[C.TX_FLAGS] == FL_FD
    # the index constants name the signals of every message of their kind
    consts = {"sensor": {"x": C.SENS_X, "theta": C.SENS_THETA, "i_L": C.SENS_I_L, "step": C.SENS_STEP},
              "heartbeat": {"state": C.HB_STATE, "rejects": C.HB_REJECTS, "step": C.HB_STEP},
              "hello": {"version": C.HELLO_VERSION, "n_robots": C.HELLO_N_ROBOTS, "dt": C.HELLO_DT, "hash": C.HELLO_HASH},
              "sync": {"step": C.SYNC_STEP}, "weight": {"seq": C.WSEG_SEQ, "index": C.WSEG_INDEX, "count": C.WSEG_COUNT},
              "command": ({"u_R": C.CMD_UR, "u_L": C.CMD_UL, "mac": C.CMD_MAC, "step": C.CMD_STEP_SECURED} if sec
                          else {"u_R": C.CMD_UR, "u_L": C.CMD_UL, "step": C.CMD_STEP})}
    for fid, kind in cat.kind_map().items():
        names = _names(cat, fid)
        assert {n: names.index(n) for n in consts[kind]} == consts[kind]


def test_reject_codes_and_kinds_are_the_catalogs():
    for code, reason in enumerate(REJECT_REASONS, 1):
        assert getattr(C, "R_" + reason.upper()) == code
    for i, k in enumerate(KINDS):
        assert getattr(C, "K_" + k.upper()) == i


# ---------------------------------------------------------------------- random in-range values


@st.composite
def _values(draw, sig, L, m, s):
    if L.sig[m, s, C.G_CONV] == C.CV_INT:
        lo, hi = _raw_bounds(sig)
        return draw(st.integers(lo, hi))
    return draw(st.floats(sig.minimum, sig.maximum, allow_nan=False))


@settings(max_examples=examples(400), **_HYP)
@given(data=st.data(), which=st.sampled_from(MSGS))
def test_in_range_values_encode_and_decode_as_cantools_and_the_catalog(data, which):
    sec, name = which
    cat, L = CATS[sec], LAYS[sec]
    msg, m = _msg(cat, L, name)
    kind, robot = cat.kind_of(msg.frame_id)
    names = _names(cat, msg.frame_id)
    sigs = {s.name: s for s in msg.signals}
    values = {n: data.draw(_values(sigs[n], L, m, s), label=n) for s, n in enumerate(names)}
    if kind == "weight":  # the header fields; the payload is the caller's
        values["count"] = max(values["count"], values["index"] + 1)
        n = C.encode_segment_header(L, values["seq"], values["index"], values["count"], out := np.zeros(64, np.uint8))
        payload = data.draw(st.binary(min_size=59, max_size=59))
        ref = cat.segment_bytes(values["seq"], values["index"], values["count"], payload)
        assert n == 5 and bytes(out[:5]) == ref[:5]
        code, raw, val = _decode(L, msg.frame_id, FL_FD | FL_BRS, ref)
        assert code == 0 and tuple(raw[:3]) == (values["seq"], values["index"], values["count"])
        return
    code, got = _encode(L, m, names, values)
    assert code == 0
    ref = cat.encode(kind, robot, values)
    assert got == bytes(ref.data) == bytes(msg.encode(values, strict=True))
    rcode, raw, val = _decode(L, msg.frame_id, FL_FD | FL_BRS, got)
    assert rcode == 0
    fields = cat.decode(ref).fields
    _assert_same_fields(L, m, names, fields, raw, val)
    _assert_same_fields(L, m, names, msg.decode(got, decode_choices=False), raw, val)
    raws = msg.decode(got, decode_choices=False, scaling=False)
    assert [_u64(int(raw[s])) for s in range(len(names))] == [_u64(raws[n]) for n in names]


# ---------------------------------------------------------------------- garbage frames


@st.composite
def _frames(draw, sec):
    cat = CATS[sec]
    known = sorted(cat._by_id)
    fid = draw(st.one_of(st.sampled_from(known), st.integers(0, 0x7FF), st.integers(0x800, 2**29 - 1)))
    flags = draw(st.one_of(st.just(FL_FD | FL_BRS), st.just(FL_FD), st.integers(0, 63)))
    lay = cat._by_id.get(fid)
    if lay is None or draw(st.integers(0, 4)) == 0:
        return fid, flags, draw(st.binary(max_size=64))
    data = bytearray(draw(st.binary(min_size=lay.length, max_size=lay.length)))
    for sig in lay.message.signals:  # plant the ends of each raw range, and the invalid most negative raw
        pick = draw(st.integers(0, 5))
        if pick >= 3:
            n = sig.length
            raw = {3: -(2 ** (n - 1)) if sig.is_signed else 0, 4: (2 ** (n - 1) - 1) if sig.is_signed else 2**n - 1,
                   5: _raw_bounds(sig)[0]}[pick]
            v = int.from_bytes(data, "little") & ~(((1 << n) - 1) << sig.start)
            v |= (raw & ((1 << n) - 1)) << sig.start
            data = bytearray(v.to_bytes(lay.length, "little"))
    return fid, flags, bytes(data)


@settings(max_examples=examples(600), **_HYP)
@given(sec=st.booleans(), data=st.data())
def test_garbage_frames_get_the_catalogs_reject_reason(sec, data):
    cat, L = CATS[sec], LAYS[sec]
    fid, flags, payload = data.draw(_frames(sec))
    msg = can.Message(arbitration_id=fid, data=payload, is_extended_id=bool(flags & FL_EXT),
                      is_remote_frame=bool(flags & FL_RTR), is_error_frame=bool(flags & FL_ERR),
                      is_fd=bool(flags & FL_FD), bitrate_switch=bool(flags & FL_BRS),
                      error_state_indicator=bool(flags & FL_ESI), dlc=len(payload))
    want, fr = _catalog_reason(cat, msg)
    code, raw, val = _decode(L, fid, flags, payload)
    assert code == want, (REJECT_REASONS[want - 1] if want else "ok", REJECT_REASONS[code - 1] if code else "ok")
    if fr is not None:
        m = int(L.id_msg[fid])
        names = _names(cat, fid)
        if fr.kind == "weight":
            assert tuple(raw[:3]) == (fr.fields["seq"], fr.fields["index"], fr.fields["count"])
        else:
            _assert_same_fields(L, m, names, fr.fields, raw, val)


def test_every_reject_reason_is_reached():
    """The table of test_bus_catalog.py's reject cases, through the compiled decoder."""
    L = LAYS[False]
    raw, val = C.make_signal_buffers(L)
    cases = [(0x7FF, FL_FD, bytes(8), "unknown_id"), (0x022, FL_FD | FL_EXT, bytes(8), "extended_id"),
             (0x022, FL_FD, bytes(12), "wrong_length"), (0x022, FL_FD, b"\x00\x80" + bytes(6), "out_of_range"),
             (0x702, FL_FD, b"\x07" + bytes(7), "out_of_range"), (0x402, FL_FD, bytes(64), "out_of_range"),
             (0x022, 0, bytes(8), "not_fd"), (0x022, FL_RTR, bytes(8), "remote_frame"),
             (0x022, FL_ERR | FL_FD, bytes(8), "error_frame"), (0x1022, FL_FD, bytes(8), "unknown_id"),
             (-1, FL_FD, bytes(8), "unknown_id")]
    for fid, flags, data, reason in cases:
        assert _decode(L, fid, flags, data)[0] == REJECT_REASONS.index(reason) + 1, reason
    short = np.zeros(2, np.int64)
    assert C.decode(L, 0x083, FL_FD, 32, np.zeros(64, np.uint8), short, np.zeros(2)) == C.R_MALFORMED


# ---------------------------------------------------------------------- rounding


def _ties(scale: float, lo: float, hi: float, rng: random.Random, n: int):
    """Values v in [lo, hi] with v / scale exactly k + 1/2 (a tie for round())."""
    out = []
    while len(out) < n:
        k = rng.randrange(int(lo / scale), int(hi / scale))
        x = k + 0.5
        v = x * scale
        for _ in range(8):
            q = v / scale
            if q == x:
                break
            v = math.nextafter(v, math.inf if q < x else -math.inf)
        if v / scale == x and lo <= v <= hi:
            out.append((v, k))
    return out


def test_half_lsb_ties_round_half_to_even_as_python():
    rng = random.Random(5)
    cat, L = CATS[False], LAYS[False]
    out = np.zeros(64, np.uint8)
    found = 0
    for name, sname in (("SENS_04", "x"), ("SENS_04", "theta"), ("SENS_04", "omega_R"), ("CMD_03", "u_L"),
                        ("HELLO_02", "dt")):
        msg, m = _msg(cat, L, name)
        names = _names(cat, msg.frame_id)
        sig = msg.get_signal_by_name(sname)
        kind, robot = cat.kind_of(msg.frame_id)
        for v, k in _ties(sig.scale, max(sig.minimum, -1000.0), min(sig.maximum, 1000.0), rng, 40):
            found += 1
            values = {n: (v if n == sname else 0) for n in names}
            code, got = _encode(L, m, names, values)
            assert code == 0 and got == bytes(cat.encode(kind, robot, values).data)
            raw = int.from_bytes(got, "little") >> sig.start & ((1 << sig.length) - 1)
            if sig.is_signed and raw >> (sig.length - 1):
                raw -= 1 << sig.length
            assert raw == (k if k % 2 == 0 else k + 1), (v, k)  # half to even, written out
    assert found == 200
    # plain halves through a scale of 1e-6 are no ties in binary, but -2.5 m in y is -250000 exactly
    y = np.array([0.0, -2.5, 0, 0, 0, 0, 0, 0, 0])
    n = C.encode_sensor(L, 0, 1, y, out)
    assert int.from_bytes(bytes(out[4:8]), "little", signed=True) == -250000
    assert bytes(out[:n]) == bytes(cat.encode_sensor(0, 1, y).data)


# ---------------------------------------------------------------------- typed helpers


@pytest.mark.parametrize("sec", [False, True], ids=["wmr", "secoc"])
def test_typed_helpers_are_the_catalogs_encoders(sec):
    cat, L = CATS[sec], LAYS[sec]
    rng = np.random.default_rng(17)
    out = np.zeros(64, np.uint8)
    for trial in range(200):
        robot, step = int(rng.integers(32)), int(rng.integers(2**32))
        y = rng.uniform(-150, 150, 9) * np.array([1, 1, 1, 1, 1, 1, 1, 0.4, 0.4])
        n = C.encode_sensor(L, robot, step, y, out)
        assert bytes(out[:n]) == bytes(cat.encode_sensor(robot, step, y).data)
        uR, uL = rng.uniform(-65.534, 65.534, 2)
        n = C.encode_command(L, robot, step, uR, uL, out)
        assert bytes(out[:n]) == bytes(cat.encode_command(robot, step, uR, uL).data)
        state, rejects = int(rng.integers(4)), int(rng.integers(2**17))
        n = C.encode_heartbeat(L, robot, step, state, rejects, out)
        assert bytes(out[:n]) == bytes(cat.encode_heartbeat(robot, step, state, rejects).data)
        n = C.encode_sync(L, step, out)
        assert bytes(out[:n]) == bytes(cat.encode_sync(step).data)
        who = robot if trial % 3 else None
        digest, dt, nr = int(rng.integers(2**63)) * 2 + trial % 2, float(rng.uniform(0, 4294.967295)), trial % 256
        n = C.encode_hello(L, -1 if who is None else who, 1 + trial % 255, nr, dt, _i64(digest), out)
        assert bytes(out[:n]) == bytes(cat.encode_hello(who, nr, dt, digest, version=1 + trial % 255).data)
    # errors: no such message, then -2 - s for the first bad signal, where the Catalog raises
    assert C.encode_command(L, 32, 0, 0.0, 0.0, out) == C.ERR_NO_MESSAGE == C.encode_sensor(L, -1, 0, y, out)
    bad = [(lambda: C.encode_command(L, 1, 0, 70.0, 0.0, out), lambda: cat.encode_command(1, 0, 70.0, 0.0), C.CMD_UR),
           (lambda: C.encode_command(L, 1, 0, 0.0, math.nan, out), lambda: cat.encode_command(1, 0, 0.0, math.nan),
            C.CMD_UL),
           (lambda: C.encode_command(L, 1, 2**32, 0.0, 0.0, out), lambda: cat.encode_command(1, 2**32, 0.0, 0.0),
            L.msg[C.msg_index(L, C.K_COMMAND, 1), C.M_STEP]),
           (lambda: C.encode_sync(L, -1, out), lambda: cat.encode_sync(-1), C.SYNC_STEP),
           (lambda: C.encode_sensor(L, 0, 0, np.r_[0, 0, 0, 0, 0, 0, 0, 0, math.inf], out),
            lambda: cat.encode_sensor(0, 0, [0] * 8 + [math.inf]), C.SENS_I_L),
           (lambda: C.encode_heartbeat(L, 0, 0, 4, 0, out), lambda: cat.encode_heartbeat(0, 0, 4, 0), C.HB_STATE),
           (lambda: C.encode_heartbeat(L, 0, 0, 1, -1, out), lambda: cat.encode_heartbeat(0, 0, 1, -1), C.HB_REJECTS),
           (lambda: C.encode_hello(L, -1, 1, 2, -1e-6, 0, out), lambda: cat.encode_hello(None, 2, -1e-6, 0), C.HELLO_DT),
           (lambda: C.encode_hello(L, 0, 256, 2, 0.002, 0, out), lambda: cat.encode_hello(0, 2, 0.002, 0, version=256),
            C.HELLO_VERSION)]
    for ours, theirs, s in bad:
        assert ours() == -2 - s
        with pytest.raises(EncodeRangeError):
            theirs()


@pytest.mark.parametrize("sec", [False, True], ids=["wmr", "secoc"])
def test_generic_encoder_refuses_what_the_catalog_refuses(sec):
    cat, L = CATS[sec], LAYS[sec]
    for name in ("SYNC", "CMD_07", "SENS_31", "HB_00", "HELLO", "HELLO_05"):
        msg, m = _msg(cat, L, name)
        kind, robot = cat.kind_of(msg.frame_id)
        names = _names(cat, msg.frame_id)
        sigs = {s.name: s for s in msg.signals}
        base = {n: (sigs[n].minimum if L.sig[m, s, C.G_CONV] != C.CV_INT else _raw_bounds(sigs[n])[0]) for s, n in enumerate(names)}
        assert _encode(L, m, names, base)[0] == 0
        for s, n in enumerate(names):
            lo, hi = _raw_bounds(sigs[n])
            if L.sig[m, s, C.G_CONV] == C.CV_INT:  # (a full uint64 field has no raw outside it)
                bads = [] if (sigs[n].length, sigs[n].is_signed) == (64, False) else [lo - 1, hi + 1]
            else:
                bads = [math.nextafter(sigs[n].maximum, math.inf), math.nextafter(sigs[n].minimum, -math.inf),
                        math.nan, math.inf, -math.inf]
            for b in bads:
                assert _encode(L, m, names, {**base, n: b})[0] == 1 + s, (name, n, b)
                with pytest.raises((EncodeRangeError, struct.error)):
                    cat.encode(kind, robot, {**base, n: b})
    assert C.encode(L, int(L.id_msg[0x400]), np.zeros(10), np.zeros(10, np.int64), np.zeros(64, np.uint8)) == -1
    assert C.encode(L, len(L.msg), np.zeros(10), np.zeros(10, np.int64), np.zeros(64, np.uint8)) == -1


def test_segment_header_encoder_refuses_what_the_catalog_refuses():
    cat, L = CATS[False], LAYS[False]
    out = np.zeros(64, np.uint8)
    wl = cat.weight_layout
    for seq, index, count in ((0, 0, 0), (0, 1, 1), (0, -1, 1), (-1, 0, 1), (65536, 0, 1), (0, 0, wl.max_count + 1)):
        assert C.encode_segment_header(L, seq, index, count, out) == -1
        with pytest.raises(EncodeRangeError):
            cat.segment_bytes(seq, index, count, bytes(59))
    for seq, index, count in ((0, 0, 1), (65535, wl.max_count - 1, wl.max_count)):
        assert C.encode_segment_header(L, seq, index, count, out) == 5
        assert bytes(out[:5]) == cat.segment_bytes(seq, index, count, bytes(59))[:5]


@pytest.mark.parametrize("digest", [2**63, 2**63 + 1, 2**64 - 1, 0xDEADBEEFCAFEF00D, 0x8000000000000400, 0, 1])
def test_hello_hash_survives_above_2_63(digest):
    cat, L = CATS[False], LAYS[False]
    out = np.zeros(64, np.uint8)
    n = C.encode_hello(L, 4, 1, 3, 0.002, _i64(digest), out)
    ref = cat.encode_hello(4, 3, 0.002, digest)
    assert bytes(out[:n]) == bytes(ref.data)
    code, raw, val = _decode(L, ref.arbitration_id, FL_FD | FL_BRS, bytes(ref.data))
    assert code == 0 and _u64(int(raw[C.HELLO_HASH])) == digest == cat.decode(ref).fields["hash"]
    assert _bits(val[C.HELLO_HASH]) == _bits(float(digest))
    assert _bits(val[C.HELLO_DT]) == _bits(cat.decode(ref).fields["dt"])
    # the secured MAC field (64-bit) the same way, through the generic encoder
    cs, Ls = CATS[True], LAYS[True]
    msg, m = _msg(cs, Ls, "CMD_02")
    values = {"u_R": 1.5, "u_L": -0.25, "mac": digest, "step": 9}
    code, got = _encode(Ls, m, C.SECURED_COMMAND_SIGNALS, values)
    assert code == 0 and got == bytes(cs.encode("command", 2, values).data) == bytes(msg.encode(values, strict=True))
    code, raw, val = _decode(Ls, msg.frame_id, FL_FD, got)
    assert code == 0 and _u64(int(raw[C.CMD_MAC])) == digest


# ---------------------------------------------------------------------- other layouts

_MINE = {
    # integer scale and offset (cantools LinearIntegerConversion), float64 identity
    "linint-f64": ("command", 2, '''BO_ 34 CMD_02: 16 R00
 SG_ u_R : 0|8@1+ (2,-5) [-5|505] "V" MASTER
 SG_ u_L : 8|64@1- (1,0) [-1000|1000] "V" MASTER
 SG_ step : 72|32@1+ (1,0) [0|4294967295] "" MASTER
''', "SIG_VALTYPE_ 34 u_L : 2;\n"),
    # float32 identity, float64 with scale and offset
    "f32-f64lin": ("command", 3, '''BO_ 35 CMD_03: 16 R00
 SG_ u_R : 0|32@1- (1,0) [-100|100] "V" MASTER
 SG_ u_L : 32|64@1- (0.5,1) [-1000|1000] "V" MASTER
 SG_ step : 96|32@1+ (1,0) [0|4294967295] "" MASTER
''', "SIG_VALTYPE_ 35 u_R : 1;\nSIG_VALTYPE_ 35 u_L : 2;\n"),
    # signals in another order than the codec's arguments (the checks run in start-bit order)
    "reordered": ("command", 4, '''BO_ 36 CMD_04: 12 R00
 SG_ step : 0|8@1+ (1,0) [0|200] "" MASTER
 SG_ u_R : 32|32@1- (1,0) [-100|100] "V" MASTER
 SG_ u_L : 64|16@1- (0.01,0) [-100|100] "V" MASTER
''', "SIG_VALTYPE_ 36 u_R : 1;\n"),
    # a signed 16-bit integer without a range ([0|0]), an 8-bit step
    "no-range": ("heartbeat", 1, '''BO_ 1793 HB_01: 4 R01
 SG_ state : 0|8@1+ (1,0) [0|3] "" MASTER
 SG_ rejects : 8|16@1- (1,0) [0|0] "" MASTER
 SG_ step : 24|8@1+ (1,0) [0|255] "" MASTER
''', ""),
}
_OTHER = {name: (kind, robot, text, VALTYPES.get(name, "")) for name, (kind, robot, text, _) in LAYOUTS.items()}
_OTHER.update(_MINE)


def _other(tmp_path, name):
    kind, robot, text, valtypes = _OTHER[name]
    p = tmp_path / f"{name}.dbc"
    p.write_text(HEAD + text + "\n" + valtypes)
    cat = Catalog(p)
    return cat, cat.message(kind, robot), kind, robot


@pytest.mark.parametrize("name", [n for n in _OTHER if n not in ("motorola", "float-unaligned")])
def test_other_layouts_against_cantools_and_the_catalog(tmp_path, name):
    cat, msg, kind, robot = _other(tmp_path, name)
    L = C.compile_layouts(cat)
    m = int(L.id_msg[msg.frame_id])
    names = _names(cat, msg.frame_id)
    assert L.msg[m, C.M_WRAP] == (cat.codec_kind(kind, robot) == "bits")
    rng = random.Random(name)
    sigs = {s.name: s for s in msg.signals}
    for trial in range(300):
        values = {}
        for n in names:
            s = sigs[n]
            lo = s.minimum if s.minimum is not None else -(2 ** (s.length - 1))
            hi = s.maximum if s.maximum is not None else 2 ** (s.length - 1) - 1
            v = (lo, hi)[trial % 2] if trial < 4 else rng.uniform(lo, hi)
            values[n] = round(v) if type(s.conversion).__name__ == "IdentityConversion" and not s.is_float else v
        code, got = _encode(L, m, names, values)
        ref = bytes(cat.encode(kind, robot, values).data)
        assert code == 0 and got == ref == bytes(msg.encode(values, strict=True)), values
        rc, raw, val = _decode(L, msg.frame_id, FL_FD, got)
        assert rc == 0
        _assert_same_fields(L, m, names, cat.decode(cat.encode(kind, robot, values)).fields, raw, val)
    reasons = set()
    for trial in range(600):  # random payloads, and NaN/inf/huge floats planted in them
        data = bytearray(rng.randbytes(msg.length))
        for s in msg.signals:
            if s.is_float and rng.random() < 0.3:
                data[s.start // 8: s.start // 8 + s.length // 8] = struct.pack(
                    "<f" if s.length == 32 else "<d", rng.choice([math.nan, math.inf, -math.inf, 1e30, 0.5]))
        data = bytes(data)
        want, fr = _catalog_reason(cat, can.Message(arbitration_id=msg.frame_id, data=data, is_fd=True,
                                                    is_extended_id=False))
        code, raw, val = _decode(L, msg.frame_id, FL_FD, data)
        assert code == want, data.hex()
        reasons.add(code)
        if fr is not None:
            _assert_same_fields(L, m, names, fr.fields, raw, val)
    assert 0 in reasons and C.R_OUT_OF_RANGE in reasons
    if name == "reordered":  # step (bits 0..7) is checked before u_R: 255 and NaN are out_of_range
        data = bytes([255, 0, 0, 0]) + struct.pack("<f", math.nan) + bytes(4)
        want, _ = _catalog_reason(cat, can.Message(arbitration_id=36, data=data, is_fd=True, is_extended_id=False))
        assert _decode(L, 36, FL_FD, data)[0] == want == C.R_OUT_OF_RANGE
    if any(s.is_float for s in msg.signals):
        assert C.R_NON_FINITE in reasons


# a DBC range wider than its field: in a shift/mask message (CMD_00) and a struct one (CMD_01)
_WIDE = '''BO_ 32 CMD_00: 8 R00
 SG_ u_R : 0|12@1- (0.01,0) [-30|30] "V" MASTER
 SG_ u_L : 12|20@1+ (0.5,0) [0|1000] "V" MASTER
 SG_ step : 32|32@1+ (1,0) [0|4294967295] "" MASTER

BO_ 33 CMD_01: 8 R01
 SG_ u_R : 0|16@1- (0.002,0) [-100|100] "V" MASTER
 SG_ u_L : 16|16@1- (0.002,0) [-65.534|65.534] "V" MASTER
 SG_ step : 32|32@1+ (1,0) [0|4294967295] "" MASTER
'''


def test_field_overflow_masks_in_shift_mask_messages_and_fails_in_struct_ones(tmp_path):
    """A DBC range wider than its field: the Catalog's shift/mask code masks the raw value, its
    struct code raises struct.error; the compiled encoder does the same (mask / error code)."""
    p = tmp_path / "wide.dbc"
    p.write_text(HEAD + _WIDE)
    cat = Catalog(p)
    L = C.compile_layouts(cat)
    for v in (25.0, -25.0, 20.48, -20.49, 7.0):
        values = {"u_R": v, "u_L": 3.0, "step": 4}
        code, got = _encode(L, int(L.id_msg[32]), C.COMMAND_SIGNALS, values)
        assert code == 0 and got == bytes(cat.encode("command", 0, values).data)
    for v, ok in ((70.0, False), (-65.538, False), (65.534, True), (65.536, False), (-65.536, True)):
        values = {"u_R": v, "u_L": 3.0, "step": 4}
        code, got = _encode(L, int(L.id_msg[33]), C.COMMAND_SIGNALS, values)
        if ok:
            assert code == 0 and got == bytes(cat.encode("command", 1, values).data)
        else:
            assert code == 1 + C.CMD_UR
            with pytest.raises(struct.error):
                cat.encode("command", 1, values)
    # a float32 whose DBC range exceeds float32: struct.pack('<f') raises OverflowError past the
    # value that rounds to FLT_MAX (FLT_MAX + half an ulp rounds to even: to inf)
    p = tmp_path / "f32.dbc"
    p.write_text(HEAD + '''BO_ 34 CMD_02: 12 R00
 SG_ u_R : 0|32@1- (1,0) [-1e300|1e300] "V" MASTER
 SG_ u_L : 32|32@1- (1,0) [-100|100] "V" MASTER
 SG_ step : 64|32@1+ (1,0) [0|4294967295] "" MASTER

SIG_VALTYPE_ 34 u_R : 1;
SIG_VALTYPE_ 34 u_L : 1;
''')
    cat = Catalog(p)
    L = C.compile_layouts(cat)
    fmax = float(np.finfo(np.float32).max)
    half_ulp = math.ldexp(1.0, 127 - 24)
    for v in (fmax, -fmax, fmax + half_ulp * 0.999, fmax + half_ulp, -fmax - half_ulp, 1e39, 1e300):
        values = {"u_R": v, "u_L": 0.5, "step": 4}
        code, got = _encode(L, int(L.id_msg[34]), C.COMMAND_SIGNALS, values)
        try:
            ref = bytes(cat.encode("command", 2, values).data)
        except OverflowError:
            assert code == 1 + C.CMD_UR and abs(v) >= fmax + half_ulp, v
        else:
            assert code == 0 and got == ref and abs(v) < fmax + half_ulp, v


def test_layouts_the_catalog_hands_to_cantools_are_refused(tmp_path):
    for name in ("motorola", "float-unaligned"):
        cat, *_ = _other(tmp_path, name)
        with pytest.raises(NotImplementedError):
            C.compile_layouts(cat)
    # a byte-aligned float in a shift/mask message: the Catalog would pack its integer bits
    p = tmp_path / "fbits.dbc"
    p.write_text(HEAD + '''BO_ 32 CMD_00: 8 R00
 SG_ u_R : 0|32@1- (1,0) [-100|100] "V" MASTER
 SG_ u_L : 32|12@1- (0.1,0) [-100|100] "V" MASTER
 SG_ step : 44|20@1+ (1,0) [0|1000000] "" MASTER

SIG_VALTYPE_ 32 u_R : 1;
''')
    cat = Catalog(p)
    assert cat.codec_kind("command", 0) == "bits"
    with pytest.raises(NotImplementedError, match="float"):
        C.compile_layouts(cat)
    # signals that are not the kind's (the index constants would not name them), a scaled step
    for name, text in (("tick", ''' SG_ tick : 0|32@1+ (1,0) [0|4294967295] "" MASTER'''),
                       ("step", ''' SG_ step : 0|32@1+ (0.5,0) [0|1000] "" MASTER''')):
        p = tmp_path / f"{name}.dbc"
        p.write_text(HEAD + "BO_ 16 SYNC: 4 MASTER\n" + text + "\n")
        with pytest.raises(ValueError, match=name):
            C.compile_layouts(Catalog(p))


# ---------------------------------------------------------------------- the generated blocks
# bus/compiled/codegen.py writes bus/compiled/codec_gen.py from the shipped DBCs' tables; `decode`
# and `encode` run its straight-line block for every message whose layout it was written for.
# Held here to the table code (a Layouts copy with M_GEN = -1 runs it) on any bytes and values,
# and, for layouts no shipped DBC has, through a module generated from them in tmp_path.


def _table_only(L):
    msg = L.msg.copy()
    msg[:, C.M_GEN] = -1
    return L._replace(msg=msg)


def test_the_generated_module_is_what_the_shipped_dbcs_give(capsys):
    assert codegen.GENERATED.read_text() == codegen.generate(codegen.shipped_keys())
    assert codegen.main(["--check"]) == 0 and "up to date" in capsys.readouterr().out
    assert len(codec_gen.KEYS) == len(set(codec_gen.KEYS)) == len(codegen.shipped_keys())


@pytest.mark.parametrize("sec", [False, True], ids=["plain", "secoc"])
def test_every_shipped_message_runs_a_generated_block_and_weights_none(sec):
    L = LAYS[sec]
    for m in range(L.msg.shape[0]):
        g = int(L.msg[m, C.M_GEN])
        if L.msg[m, C.M_KIND] == C.K_WEIGHT:
            assert g == -1
        else:
            assert 0 <= g < len(codec_gen.KEYS) and codec_gen.KEYS[g] == codegen.layout_key(L, m)


def test_a_layout_edited_after_generation_runs_the_table_code(tmp_path):
    """A DBC whose sensor scale differs from bus/wmr.dbc's: no block has its key, so its sensor
    messages run the table code (and decode as the Catalog does); the others keep their blocks."""
    text = Catalog().path.read_text()
    edited = text.replace('SG_ x : 0|32@1- (0.00001,0)', 'SG_ x : 0|32@1- (0.00002,0)')
    assert edited != text
    p = tmp_path / "edited.dbc"
    p.write_text(edited)
    cat = Catalog(p)
    L = C.compile_layouts(cat)
    for m in range(L.msg.shape[0]):
        kind = KINDS[L.msg[m, C.M_KIND]]
        if kind == "sensor":
            assert L.msg[m, C.M_GEN] == -1
        elif kind != "weight":
            assert L.msg[m, C.M_GEN] >= 0
    fr = cat.encode("sensor", 2, dict(zip(SENSOR_FIELDS, (1.25, -0.5, 0.1, 0.2, 0.3, 1.0, 2.0, 0.5, -0.5))) | {"step": 7})
    code, raw, val = _decode(L, fr.arbitration_id, FL_FD, bytes(fr.data))
    names = _names(cat, fr.arbitration_id)
    assert code == 0
    _assert_same_fields(L, int(L.id_msg[fr.arbitration_id]), names, cat.decode(fr).fields, raw, val)


def _same_decode(dec_a, dec_b, L, data: bytes):
    """Two decoders on the same bytes: the same code, and the same raw and value bits written."""
    outs = []
    for dec in (dec_a, dec_b):
        raw, val = C.make_signal_buffers(L)
        raw[:] = -12345
        val[:] = -0.0
        buf = np.zeros(64, np.uint8)
        buf[: len(data)] = np.frombuffer(data, np.uint8)
        outs.append((dec(buf, raw, val), raw.tobytes(), val.tobytes()))
    assert outs[0] == outs[1], data.hex()
    return outs[0][0]


def _same_encode(enc_a, enc_b, length: int, vals, raws):
    outs = []
    for enc in (enc_a, enc_b):
        out = np.full(64, 0xA5, np.uint8)
        outs.append((enc(vals, raws, out), out.tobytes()))
    assert outs[0] == outs[1], (vals, raws)
    return outs[0][0]


def _inputs(rng: random.Random, L, m: int):
    """Frame bytes and signal values for message m: in range, at and past the bounds, garbage,
    NaN/inf, raw integers of any 64 bits."""
    n, length = int(L.msg[m, C.M_NSIG]), int(L.msg[m, C.M_LENGTH])
    data = bytearray(rng.randbytes(length))
    if rng.random() < 0.3:  # small raw values: mostly in range
        for j in range(length):
            data[j] = rng.choice((0, 1, 0xFF, data[j] & 0x0F))
    vals = np.zeros(n)
    raws = np.zeros(n, np.int64)
    tame = rng.random() < 0.4  # every signal in range (a frame that encodes)
    for s in range(n):
        lo, hi = L.sigf[m, s, C.F_PHYS_LO], L.sigf[m, s, C.F_PHYS_HI]
        rlo, rhi = int(L.sig[m, s, C.G_RAW_LO]), int(L.sig[m, s, C.G_RAW_HI])
        fin = [x for x in (lo, hi) if math.isfinite(x)] or [0.0]
        inside = rng.uniform(min(fin), max(fin))
        vals[s] = inside if tame else rng.choice([inside, lo, hi, min(fin) - 1e-9, max(fin) * 1.5, math.nan,
                                                  math.inf, -math.inf, 0.0, -0.0, 1e300, rng.uniform(-1e6, 1e6)])
        inside = rng.randint(min(rlo, rhi), max(rlo, rhi)) if rlo <= rhi or rhi >= 0 else rng.randint(0, 2**62)
        raws[s] = inside if tame else rng.choice([rlo, rhi, rlo - 1 if rlo > -2**63 else rlo, rhi + 1 if rhi < 2**63 - 1 else rhi,
                                                  0, -1, rng.randint(-2**63, 2**63 - 1), inside])
    return bytes(data), vals, raws


@pytest.mark.parametrize("sec", [False, True], ids=["plain", "secoc"])
def test_generated_blocks_decode_and_encode_as_the_table_code(sec):
    L = LAYS[sec]
    T = _table_only(L)
    rng = random.Random(20 + sec)
    seen = set()
    for m in range(L.msg.shape[0]):
        if L.msg[m, C.M_GEN] < 0:
            continue
        fid = int(L.msg[m, C.M_FID])
        length = int(L.msg[m, C.M_LENGTH])
        for _ in range(200):
            data, vals, raws = _inputs(rng, L, m)
            seen.add(("dec", _same_decode(lambda b, r, v: C.decode(L, fid, FL_FD, length, b, r, v),
                                          lambda b, r, v: C.decode(T, fid, FL_FD, length, b, r, v), L, data)))
            seen.add(("enc", _same_encode(lambda a, b, o: C.encode(L, m, a, b, o),
                                          lambda a, b, o: C.encode(T, m, a, b, o), length, vals, raws)))
    assert ("dec", 0) in seen and ("dec", C.R_OUT_OF_RANGE) in seen and ("enc", 0) in seen
    assert any(k == "enc" and c > 0 for k, c in seen)


def _generated_module(tmp_path, keys):
    """codegen's module for these layouts, imported from a file (numba caches by file)."""
    import importlib.util

    src = codegen.generate(keys).replace("from .half import", "from wmr_cosim.bus.compiled.half import")
    p = tmp_path / "codec_gen_test.py"
    p.write_text(src)
    spec = importlib.util.spec_from_file_location(f"codec_gen_test_{abs(hash(src))}", p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# layouts for the generator only: field overflow (shift/mask: masked; struct: an error), a float32
# range past float32, and fields that end inside a byte at every bit
_GEN_EXTRA = {
    "wide": (HEAD + _WIDE, (32, 33)),
    "f32-range": (HEAD + """BO_ 34 CMD_02: 12 R00
 SG_ u_R : 0|32@1- (1,0) [-1e300|1e300] "V" MASTER
 SG_ u_L : 32|32@1- (1,0) [-100|100] "V" MASTER
 SG_ step : 64|32@1+ (1,0) [0|4294967295] "" MASTER

SIG_VALTYPE_ 34 u_R : 1;
SIG_VALTYPE_ 34 u_L : 1;
""", (34,)),
    "odd-bits": (HEAD + """BO_ 1792 HB_00: 8 R00
 SG_ state : 1|6@1+ (1,0) [0|40] "" MASTER
 SG_ rejects : 9|14@1- (1,0) [-5000|5000] "" MASTER
 SG_ step : 26|37@1+ (1,0) [0|100000000000] "" MASTER

BO_ 1793 HB_01: 8 R01
 SG_ state : 0|7@1+ (1,0) [0|100] "" MASTER
 SG_ rejects : 7|9@1- (1,0) [-200|200] "" MASTER
 SG_ step : 16|48@1+ (1,0) [0|200000000000000] "" MASTER
""", (1792, 1793)),
}


def test_the_generator_on_layouts_no_shipped_dbc_has(tmp_path):
    """The shipped layouts and others: shift/mask packing with field overflow, offsets, integer
    scales, float32/float64 with scales and ranges, gaps, reordered signals, fields ending at every
    bit of a byte (the DBCs of the tests above and `_GEN_EXTRA`): the generated blocks against the
    table code that runs these layouts, on any bytes and values."""
    cases = []
    for sec, L in LAYS.items():  # the shipped layouts too: a change to the generator is held to them
        T = _table_only(L)
        for m in range(L.msg.shape[0]):
            k = codegen.layout_key(L, m)
            if L.msg[m, C.M_KIND] != C.K_WEIGHT and k not in [codegen.layout_key(*c[1:]) for c in cases]:
                cases.append((f"shipped {sec} {m}", T, m))
    for name in _OTHER:
        if name in ("motorola", "float-unaligned"):
            continue  # refused by compile_layouts (the Catalog hands them to cantools)
        cat, msg, kind, robot = _other(tmp_path, name)
        L = C.compile_layouts(cat)
        cases.append((name, L, int(L.id_msg[msg.frame_id])))
    for name, (text, fids) in _GEN_EXTRA.items():
        p = tmp_path / f"{name}.dbc"
        p.write_text(text)
        L = C.compile_layouts(Catalog(p))
        cases += [(f"{name} {fid:#x}", L, int(L.id_msg[fid])) for fid in fids]
    keys = [codegen.layout_key(L, m) for _, L, m in cases]
    mod = _generated_module(tmp_path, keys)
    rng = random.Random(7)
    codes = {}
    for g, (name, L, m) in enumerate(cases):
        assert L.msg[m, C.M_GEN] == -1  # (no shipped block: the table code is the reference here)
        fid, length = int(L.msg[m, C.M_FID]), int(L.msg[m, C.M_LENGTH])
        for _ in range(400):
            data, vals, raws = _inputs(rng, L, m)
            d = _same_decode(lambda b, r, v: mod.gen_decode(g, b, r, v),
                             lambda b, r, v: C.decode(L, fid, FL_FD, length, b, r, v), L, data)
            e = _same_encode(lambda a, b, o: mod.gen_encode(g, a, b, length, o),
                             lambda a, b, o: C.encode(L, m, a, b, o), length, vals, raws)
            codes.setdefault(name, set()).update({("dec", d), ("enc", e)})
    for name, seen in codes.items():
        assert ("dec", 0) in seen and ("enc", 0) in seen, (name, seen)
    assert ("enc", 1 + C.CMD_UR) in codes["wide 0x21"] and ("enc", 1 + C.CMD_UR) in codes["f32-range 0x22"]
