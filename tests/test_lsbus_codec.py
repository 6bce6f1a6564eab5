"""The FMI-LS-BUS CAN codec: `bus.lsbus` (Python) and `bus.compiled.lsbus` (numba).

Independent expectations: the byte table below, written by hand from the operation tables of
the FMI-LS-BUS 1.0.0 standard (section "CAN, CAN FD, CAN XL": op codes, field order and sizes,
little-endian, length = the whole operation); round trips and concatenations (hypothesis);
random and mutated bytes never raise and both decoders agree on every operation and problem;
python-can messages for the frame conversion.
"""
from __future__ import annotations

import random

import numpy as np
import pytest
from numba import njit
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from conftest import examples

from wmr_cosim.bus import lsbus as L
from wmr_cosim.bus.compiled import lsbus as C
from wmr_cosim.bus.compiled.frames import FL_BRS, FL_EXT, FL_FD, FL_RTR, make_frames, to_messages

# (operation, its bytes as the standard lays them out), written from the standard's tables
SPEC = [
    (L.CanTransmit(0x123, False, False, bytes.fromhex("DEADBEEF")),
     "10000000 14000000 23010000 00 00 0400 DEADBEEF"),
    (L.CanTransmit(0x18FF00AA, True, True, b""),
     "10000000 10000000 AA00FF18 01 01 0000"),
    (L.CanFdTransmit(0x1ABCDEF0, True, True, False, bytes(range(12))),
     "11000000 1D000000 F0DEBC1A 01 01 00 0C00 000102030405060708090A0B"),
    (L.CanFdTransmit(0x7FF, False, False, True, b""),
     "11000000 11000000 FF070000 00 00 01 0000"),
    (L.CanXlTransmit(0x7FF, False, True, 0x03, 0x2A, 0x11223344, bytes.fromhex("AABBCC")),
     "12000000 19000000 FF070000 00 01 03 2A 44332211 0300 AABBCC"),
    (L.Confirm(0x20), "20000000 0C000000 20000000"),
    (L.ArbitrationLost(0x1FFFFFFF), "30000000 0C000000 FFFFFF1F"),
    (L.BusError(0x80, L.ERR_CRC, L.SECONDARY_ERROR_FLAG, True), "31000000 0F000000 80000000 04 02 01"),
    (L.Configuration(L.CFG_CAN_BAUDRATE, 500_000), "40000000 0D000000 01 20A10700"),
    (L.Configuration(L.CFG_CANFD_BAUDRATE, 2_000_000), "40000000 0D000000 02 80841E00"),
    (L.Configuration(L.CFG_CANXL_BAUDRATE, 10_000_000), "40000000 0D000000 03 80969800"),
    (L.Configuration(L.CFG_ARBITRATION_LOST_BEHAVIOR, L.DISCARD_AND_NOTIFY), "40000000 0A000000 04 02"),
    (L.Status(L.STATUS_ERROR_PASSIVE), "41000000 09000000 02"),
    (L.Wakeup(), "42000000 08000000"),
    (L.FormatError(bytes.fromhex("4200000008000000")), "01000000 12000000 0800 4200000008000000"),
]


def _hex(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", ""))


def _cdecode(buf: bytes, frames: int = 256, rows: int = 256):
    arr = np.frombuffer(buf, np.uint8).copy()
    F, R = make_frames(frames), C.make_op_rows(rows)
    end = C.lsbus_decode(arr, 0, len(arr), F, R, 3, 1, 777)
    return end, F, R, C.decoded_of(arr, F, R)


def _cencode(op) -> bytes:
    """One operation through the compiled encoders."""
    out = np.zeros(4096, np.uint8)
    if isinstance(op, (L.CanTransmit, L.CanFdTransmit)):
        fl = FL_EXT if op.ide else 0
        if isinstance(op, L.CanFdTransmit):
            fl |= FL_FD | (FL_BRS if op.brs else 0) | (4 if op.esi else 0)
        elif op.rtr:
            fl |= FL_RTR
        d = np.frombuffer(op.data, np.uint8).copy() if op.data else np.zeros(1, np.uint8)
        end = C.lsbus_put_transmit(out, 0, op.id, fl, len(op.data), d)
    elif isinstance(op, L.CanXlTransmit):
        d = np.frombuffer(op.data, np.uint8).copy()
        end = C.lsbus_put_xl(out, 0, op.id, op.ide, op.sec, op.sdt, op.vcid, op.af, d, 0, len(d))
    elif isinstance(op, L.Confirm):
        end = C.lsbus_put_confirm(out, 0, op.id)
    elif isinstance(op, L.ArbitrationLost):
        end = C.lsbus_put_arbitration_lost(out, 0, op.id)
    elif isinstance(op, L.BusError):
        end = C.lsbus_put_bus_error(out, 0, op.id, op.error_code, op.error_flag, op.is_sender)
    elif isinstance(op, L.Configuration):
        end = C.lsbus_put_configuration(out, 0, op.kind, op.value)
    elif isinstance(op, L.Status):
        end = C.lsbus_put_status(out, 0, op.status)
    elif isinstance(op, L.Wakeup):
        end = C.lsbus_put_wakeup(out, 0)
    else:
        d = np.frombuffer(op.data, np.uint8).copy() if op.data else np.zeros(1, np.uint8)
        end = C.lsbus_put_format_error(out, 0, d, 0, len(op.data))
    assert end > 0
    return out[:end].tobytes()


@pytest.mark.parametrize("op,spec", SPEC, ids=[type(o).__name__ for o, _ in SPEC])
def test_each_operation_has_the_standards_bytes(op, spec):
    raw = _hex(spec)
    assert L.encode_op(op) == raw
    assert _cencode(op) == raw
    d = L.decode(raw)
    assert d.ops == [op] and d.problems == [] and d.offsets == [0]
    end, F, R, cd = _cdecode(raw)
    assert end == len(raw) and cd == d


def test_concatenated_operations_decode_in_order_with_their_offsets():
    raw = b"".join(_hex(s) for _, s in SPEC)
    d = L.decode(raw)
    assert d.ops == [op for op, _ in SPEC] and not d.problems
    assert d.offsets == list(np.cumsum([0] + [len(_hex(s)) for _, s in SPEC])[:-1])
    end, F, R, cd = _cdecode(raw)
    assert cd == d and end == len(raw)
    # the transmit operations became frames, in order, with origin, wire and time
    msgs = to_messages(F)
    tx = [op for op, _ in SPEC if isinstance(op, (L.CanTransmit, L.CanFdTransmit))]
    assert len(msgs) == len(tx) == int(F.n[0])
    for m, op in zip(msgs, tx):
        ref = L.message_of_op(op, m.timestamp)
        assert m.equals(ref, timestamp_delta=None), (m, ref)
    assert set(F.origin[:F.n[0]]) == {3} and set(F.wire[:F.n[0]]) == {1} and set(F.t[:F.n[0]]) == {777}
    # each frame re-encodes to exactly its operation's bytes
    for k in range(int(F.n[0])):
        out = np.zeros(128, np.uint8)
        end = C.lsbus_put_frame(out, 0, F, k)
        assert out[:end].tobytes() == L.encode_op(tx[k])


BAD = [  # (bytes, reason), each case written from the rules in bus/lsbus.py's docstring
    ("10000000 14000000", "bad_length"),                              # length past the end
    ("10000000 07000000 00", "bad_length"),                           # length under 8
    ("100000", "truncated"),                                          # no whole header
    ("99000000 08000000", "unknown_opcode"),
    ("10000000 15000000 23010000 00 00 0400 DEADBEEF 00", "length_mismatch"),   # 16 + DL != length
    ("10000000 14000000 23010000 02 00 0400 DEADBEEF", "bad_boolean"),         # ide = 2
    ("10000000 14000000 00080000 00 00 0400 DEADBEEF", "bad_id"),              # 0x800 with an 11-bit ID
    ("10000000 19000000 23010000 00 00 0900 000102030405060708", "bad_data_length"),  # classic DL 9
    ("11000000 1B000000 23010000 00 01 00 0A00 00010203040506070809", "bad_data_length"),  # FD DL 10
    ("11000000 11000000 00000020 01 01 00 0000", "bad_id"),                    # 0x20000000: 30 bits
    ("12000000 16000000 23010000 00 00 00 00 00000000 0000", "bad_data_length"),  # XL DL 0
    ("31000000 0F000000 80000000 07 01 00", "bad_error_code"),
    ("31000000 0F000000 80000000 04 03 00", "bad_error_flag"),
    ("31000000 0F000000 80000000 04 01 02", "bad_boolean"),
    ("40000000 0D000000 05 20A10700", "bad_config_kind"),
    ("40000000 0D000000 01 00000000", "bad_config_value"),
    ("40000000 0A000000 04 03", "bad_config_value"),
    ("40000000 0A000000 01 20", "length_mismatch"),
    ("41000000 09000000 04", "bad_status"),
    ("42000000 09000000 00", "length_mismatch"),
    ("20000000 0D000000 20000000 00", "length_mismatch"),
    ("01000000 12000000 0900 4200000008000000", "length_mismatch"),
]


@pytest.mark.parametrize("raw,reason", BAD, ids=[r for _, r in BAD])
def test_a_malformed_operation_is_one_problem_and_decoding_goes_on(raw, reason):
    bad = _hex(raw)
    good = L.encode_op(L.Confirm(5))
    framed = reason not in ("bad_length", "truncated")
    buf = good + bad + (good if framed else b"")
    d = L.decode(buf)
    assert [(p.offset, p.reason, p.data) for p in d.problems] == [(len(good), reason, bad)]
    assert d.ops == [L.Confirm(5)] * (2 if framed else 1)
    end, F, R, cd = _cdecode(buf)
    assert cd == d and end == len(buf)
    assert R.rows[1, C.OP_CODE] == -(L.PROBLEMS.index(reason) + 1)
    # the problem's bytes, sent back in a Format Error, decode as that Format Error
    fe = L.encode_op(L.FormatError(d.problems[0].data))
    assert L.decode(fe).ops == [L.FormatError(bad)]
    out = np.zeros(256, np.uint8)
    arr = np.frombuffer(buf, np.uint8).copy()
    e = C.lsbus_put_format_error(out, 0, arr, int(R.rows[1, C.OP_OFF]), int(R.rows[1, C.OP_LEN]))
    assert out[:e].tobytes() == fe


def test_full_buffers_stop_before_the_operation_and_resume_there():
    ops = [L.CanFdTransmit(i, False, True, False, bytes([i] * 8)) if i % 2 else L.Confirm(i) for i in range(20)]
    raw = L.encode(ops)
    arr = np.frombuffer(raw, np.uint8).copy()
    F, R = make_frames(2), C.make_op_rows(8)  # 2 frames a call: ops 0-4, 5-8, 9-12, 13-16, 17-19
    got, pos, calls = [], 0, 0
    while pos < len(arr):
        F.n[0] = 0
        R.n[0] = 0
        new = C.lsbus_decode(arr, pos, len(arr), F, R, 0, 0, 0)
        assert new > pos  # progress every call
        got += C.decoded_of(arr, F, R).ops
        pos, calls = new, calls + 1
    assert got == ops and calls == 5


def test_encoders_write_nothing_when_out_has_no_room():
    out = np.full(20, 0xAA, np.uint8)
    d = np.arange(8, dtype=np.uint8)
    assert C.lsbus_put_transmit(out, 4, 0x10, 0, 8, d) == -1   # needs 24 bytes from 4
    assert C.lsbus_put_confirm(out, 9, 1) == -1
    assert C.lsbus_put_configuration(out, 8, 1, 500_000) == -1  # 13 bytes from 8 > 20
    assert C.lsbus_put_wakeup(out, 12) == 20
    assert (out[:12] == 0xAA).all()


# --- properties -----------------------------------------------------------------------------

_id11 = st.integers(0, 0x7FF)
_id29 = st.integers(0, 0x1FFFFFFF)


_ide_id = st.one_of(st.tuples(st.just(False), _id11), st.tuples(st.just(True), _id29))


@st.composite
def _op(draw):
    kind = draw(st.integers(0, 9))
    ide, ident = draw(_ide_id)
    if kind == 0:
        return L.CanTransmit(ident, ide, draw(st.booleans()), draw(st.binary(max_size=8)))
    if kind == 1:
        n = draw(st.sampled_from(L.FD_LENGTHS))
        return L.CanFdTransmit(ident, ide, draw(st.booleans()), draw(st.booleans()), draw(st.binary(min_size=n, max_size=n)))
    if kind == 2:
        return L.CanXlTransmit(ident, ide, draw(st.booleans()), draw(st.integers(0, 255)), draw(st.integers(0, 255)),
                               draw(st.integers(0, 2**32 - 1)), draw(st.binary(min_size=1, max_size=80)))
    if kind == 3:
        return L.Confirm(draw(_id29))
    if kind == 4:
        return L.ArbitrationLost(draw(_id29))
    if kind == 5:
        return L.BusError(draw(_id29), draw(st.integers(1, 6)), draw(st.integers(1, 2)), draw(st.booleans()))
    if kind == 6:
        k = draw(st.integers(1, 4))
        v = draw(st.integers(1, 2)) if k == 4 else draw(st.integers(1, 2**32 - 1))
        return L.Configuration(k, v)
    if kind == 7:
        return L.Status(draw(st.integers(1, 3)))
    if kind == 8:
        return L.Wakeup()
    return L.FormatError(draw(st.binary(max_size=40)))


@settings(max_examples=examples(150), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_op(), max_size=12), st.lists(_op(), max_size=6))
def test_round_trip_and_concatenation(a, b):
    ra, rb = L.encode(a), L.encode(b)
    d = L.decode(ra + rb)
    assert d.ops == a + b and not d.problems
    assert d.offsets[len(a):] == [o + len(ra) for o in L.decode(rb).offsets]
    assert L.encode(d.ops) == ra + rb
    end, F, R, cd = _cdecode(ra + rb)
    assert cd == d and end == len(ra) + len(rb)
    # compiled encoders, operation by operation, give the same bytes
    assert b"".join(_cencode(op) for op in a + b) == ra + rb


@st.composite
def _mutated(draw):
    ops = draw(st.lists(_op(), min_size=1, max_size=6))
    raw = bytearray(L.encode(ops))
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.integers(0, 2))
        i = draw(st.integers(0, len(raw) - 1))
        if how == 0:
            raw[i] = draw(st.integers(0, 255))
        elif how == 1:
            del raw[i]
            if not raw:
                break
        else:
            raw.insert(i, draw(st.integers(0, 255)))
    return bytes(raw)


@settings(max_examples=examples(300), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=120), _mutated()))
@example(b"\x10\x00\x00\x00\x00\x00\x00\x00")  # length 0: the official READ_NEXT macro would loop here
@example(b"\x01\x00\x00\x00\xff\xff\xff\xff" + b"\x00" * 8)
def test_any_bytes_decode_without_raising_and_both_decoders_agree(raw):
    d = L.decode(raw)
    # every byte is accounted for: operations and problems tile the buffer
    spans = sorted([(o, len(L.encode_op(op))) for o, op in zip(d.offsets, d.ops)] +
                   [(p.offset, len(p.data)) for p in d.problems])
    pos = 0
    for off, n in spans:
        assert off == pos and n > 0
        pos += n
    assert pos == len(raw)
    end, F, R, cd = _cdecode(raw)
    assert cd == d and end == len(raw)


def test_python_can_conversion_round_trips():
    rng = random.Random(25)
    for _ in range(200):
        fd = rng.random() < 0.6
        ext = rng.random() < 0.5
        ident = rng.randrange(0x20000000 if ext else 0x800)
        n = rng.choice(L.FD_LENGTHS) if fd else rng.randrange(9)
        data = bytes(rng.randrange(256) for _ in range(n))
        if fd:
            op = L.CanFdTransmit(ident, ext, rng.random() < 0.5, rng.random() < 0.5, data)
        else:
            op = L.CanTransmit(ident, ext, False, data)
        assert L.op_of_message(L.message_of_op(op)) == op


@njit(cache=True, nogil=True)
def _confirm_and_forward(buf, n, F, R, out):
    """What a compiled step does per Network FMU: decode its Tx_Data into frames, answer every frame
    with a Confirm and re-encode the frame for the other nodes, without leaving nopython mode."""
    F.n[0] = 0
    R.n[0] = 0
    if C.lsbus_decode(buf, 0, n, F, R, 5, 0, 1234) != n:
        return -1
    pos = 0
    for i in range(F.n[0]):
        pos = C.lsbus_put_confirm(out, pos, F.fid[i])
        pos = C.lsbus_put_frame(out, pos, F, i)
    return pos


def test_the_compiled_codec_is_callable_from_nopython_code():
    ops = [L.CanFdTransmit(0x101, False, True, False, bytes(range(16))), L.Status(2),
           L.CanTransmit(0x7FF, False, False, b"\x01")]
    buf = np.frombuffer(L.encode(ops), np.uint8).copy()
    out = np.zeros(512, np.uint8)
    end = _confirm_and_forward(buf, len(buf), make_frames(8), C.make_op_rows(8), out)
    assert L.decode(out[:end].tobytes()).ops == [L.Confirm(0x101), ops[0], L.Confirm(0x7FF), ops[2]]
