"""FMI-LS-BUS CAN operations (the "low cut" network abstraction): the readable Python codec.

A Network FMU's ``Tx_Data`` / ``Rx_Data`` (an FMI 3 Binary) holds zero or more operations,
concatenated, packed, little-endian. Every operation starts with ``u32 opCode, u32 length``
(length = the whole operation, header included). The CAN operations of FMI-LS-BUS 1.0.0
(docs/lsbus.md has the same table)::

    op     name                length      after the header
    0x01   Format Error        10 + n      u16 DL, DL bytes (the offending operation)
    0x10   CAN Transmit        16 + DL     u32 id, u8 ide, u8 rtr, u16 DL, data
    0x11   CAN FD Transmit     17 + DL     u32 id, u8 ide, u8 brs, u8 esi, u16 DL, data
    0x12   CAN XL Transmit     22 + DL     u32 id, u8 ide, u8 sec, u8 sdt, u8 vcid, u32 af, u16 DL, data
    0x20   Confirm             12          u32 id
    0x30   Arbitration Lost    12          u32 id
    0x31   Bus Error           15          u32 id, u8 errorCode (1..6), u8 errorFlag (1, 2), u8 isSender
    0x40   Configuration       9 + k       u8 kind: 1 CAN, 2 CAN FD, 3 CAN XL baud rate (u32 bit/s, k = 4),
                                           4 arbitration-lost behaviour (u8: 1 buffer, 2 discard, k = 1)
    0x41   Status              9           u8 status (1 error active, 2 error passive, 3 bus off)
    0x42   Wakeup              8           -

DL is a byte count, not a DLC. Booleans are 0x00 / 0x01.

`decode` never raises: whatever the bytes, it returns the operations it could read and one
`Problem` per piece it could not, with a reason from `PROBLEMS` and the offending bytes (what a
receiver puts in its Format Error). The rules:

* fewer than 8 bytes left, or a length field under 8 or past the end: nothing after it can be
  framed, so one problem (``truncated`` / ``bad_length``) takes the rest of the buffer;
* otherwise the length field frames the operation, and an operation that is wrong inside
  (unknown op code, a length that disagrees with its own DL or kind, a boolean other than
  0/1, an ID past 11/29 bits, a classic DL over 8, a CAN FD DL that is not one of
  0..8, 12, 16, 20, 24, 32, 48, 64, a CAN XL DL outside 1..2048, a code outside its table) is
  one problem and decoding goes on after it.

`encode` writes operations; `encode(decode(b).ops) == b` for every buffer without problems.
The compiled twin (numba, over uint8 buffers and `Frames` records) is
`bus.compiled.lsbus`; it gives the same operations and problems for the same bytes.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterable, NamedTuple, Union

import can

__all__ = [
    "OP_FORMAT_ERROR", "OP_CAN_TRANSMIT", "OP_CANFD_TRANSMIT", "OP_CANXL_TRANSMIT", "OP_CONFIRM",
    "OP_ARBITRATION_LOST", "OP_BUS_ERROR", "OP_CONFIGURATION", "OP_STATUS", "OP_WAKEUP", "OP_NAMES",
    "CFG_CAN_BAUDRATE", "CFG_CANFD_BAUDRATE", "CFG_CANXL_BAUDRATE", "CFG_ARBITRATION_LOST_BEHAVIOR",
    "BUFFER_AND_RETRANSMIT", "DISCARD_AND_NOTIFY", "STATUS_ERROR_ACTIVE", "STATUS_ERROR_PASSIVE",
    "STATUS_BUS_OFF", "ERR_BIT", "ERR_BIT_STUFFING", "ERR_FORM", "ERR_CRC", "ERR_ACK", "ERR_BROKEN_ERROR_FRAME",
    "PRIMARY_ERROR_FLAG", "SECONDARY_ERROR_FLAG", "FD_LENGTHS", "PROBLEMS", "MIME_TYPE",
    "FormatError", "CanTransmit", "CanFdTransmit", "CanXlTransmit", "Confirm", "ArbitrationLost",
    "BusError", "Configuration", "Status", "Wakeup", "Operation", "Problem", "Decoded",
    "encode", "encode_op", "decode", "op_of_message", "message_of_op",
]

MIME_TYPE = 'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0"'

OP_FORMAT_ERROR = 0x01
OP_CAN_TRANSMIT = 0x10
OP_CANFD_TRANSMIT = 0x11
OP_CANXL_TRANSMIT = 0x12
OP_CONFIRM = 0x20
OP_ARBITRATION_LOST = 0x30
OP_BUS_ERROR = 0x31
OP_CONFIGURATION = 0x40
OP_STATUS = 0x41
OP_WAKEUP = 0x42
OP_NAMES = {OP_FORMAT_ERROR: "Format Error", OP_CAN_TRANSMIT: "CAN Transmit", OP_CANFD_TRANSMIT: "CAN FD Transmit",
            OP_CANXL_TRANSMIT: "CAN XL Transmit", OP_CONFIRM: "Confirm", OP_ARBITRATION_LOST: "Arbitration Lost",
            OP_BUS_ERROR: "Bus Error", OP_CONFIGURATION: "Configuration", OP_STATUS: "Status", OP_WAKEUP: "Wakeup"}

CFG_CAN_BAUDRATE, CFG_CANFD_BAUDRATE, CFG_CANXL_BAUDRATE, CFG_ARBITRATION_LOST_BEHAVIOR = 1, 2, 3, 4
BUFFER_AND_RETRANSMIT, DISCARD_AND_NOTIFY = 1, 2
STATUS_ERROR_ACTIVE, STATUS_ERROR_PASSIVE, STATUS_BUS_OFF = 1, 2, 3
ERR_BIT, ERR_BIT_STUFFING, ERR_FORM, ERR_CRC, ERR_ACK, ERR_BROKEN_ERROR_FRAME = 1, 2, 3, 4, 5, 6
PRIMARY_ERROR_FLAG, SECONDARY_ERROR_FLAG = 1, 2
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
XL_MAX_DATA = 2048

# problem reasons; code = index + 1 in the compiled decoder (0 = a good operation)
PROBLEMS = ("truncated", "bad_length", "unknown_opcode", "length_mismatch", "bad_boolean", "bad_id",
            "bad_data_length", "bad_error_code", "bad_error_flag", "bad_status", "bad_config_kind",
            "bad_config_value")

_HDR = struct.Struct("<II")


@dataclass(frozen=True)
class FormatError:
    data: bytes  # the complete operation that could not be read


@dataclass(frozen=True)
class CanTransmit:
    id: int
    ide: bool = False
    rtr: bool = False
    data: bytes = b""


@dataclass(frozen=True)
class CanFdTransmit:
    id: int
    ide: bool = False
    brs: bool = True
    esi: bool = False
    data: bytes = b""


@dataclass(frozen=True)
class CanXlTransmit:
    id: int
    ide: bool = False
    sec: bool = False
    sdt: int = 0
    vcid: int = 0
    af: int = 0
    data: bytes = b"\x00"


@dataclass(frozen=True)
class Confirm:
    id: int


@dataclass(frozen=True)
class ArbitrationLost:
    id: int


@dataclass(frozen=True)
class BusError:
    id: int
    error_code: int = ERR_CRC
    error_flag: int = PRIMARY_ERROR_FLAG
    is_sender: bool = False


@dataclass(frozen=True)
class Configuration:
    kind: int  # CFG_*
    value: int  # bit/s for kinds 1..3, BUFFER_AND_RETRANSMIT / DISCARD_AND_NOTIFY for kind 4


@dataclass(frozen=True)
class Status:
    status: int


@dataclass(frozen=True)
class Wakeup:
    pass


Operation = Union[FormatError, CanTransmit, CanFdTransmit, CanXlTransmit, Confirm, ArbitrationLost, BusError,
                  Configuration, Status, Wakeup]


class Problem(NamedTuple):
    offset: int  # where the offending bytes start in the buffer
    reason: str  # one of PROBLEMS
    data: bytes  # the offending bytes (an operation as its length field frames it, or the unframed rest)

    @property
    def code(self) -> int:
        return PROBLEMS.index(self.reason) + 1


class Decoded(NamedTuple):
    ops: list  # Operation, in buffer order
    problems: list  # Problem, in buffer order
    offsets: list  # offset of each operation in ops


def _b(v: bool) -> int:
    return 1 if v else 0


def encode_op(op: Operation) -> bytes:
    """One operation's bytes (fields are written as given; `decode` is what checks them)."""
    if isinstance(op, CanTransmit):
        body = struct.pack("<IBBH", op.id, _b(op.ide), _b(op.rtr), len(op.data)) + bytes(op.data)
        code = OP_CAN_TRANSMIT
    elif isinstance(op, CanFdTransmit):
        body = struct.pack("<IBBBH", op.id, _b(op.ide), _b(op.brs), _b(op.esi), len(op.data)) + bytes(op.data)
        code = OP_CANFD_TRANSMIT
    elif isinstance(op, CanXlTransmit):
        body = struct.pack("<IBBBBIH", op.id, _b(op.ide), _b(op.sec), op.sdt, op.vcid, op.af,
                           len(op.data)) + bytes(op.data)
        code = OP_CANXL_TRANSMIT
    elif isinstance(op, Confirm):
        body, code = struct.pack("<I", op.id), OP_CONFIRM
    elif isinstance(op, ArbitrationLost):
        body, code = struct.pack("<I", op.id), OP_ARBITRATION_LOST
    elif isinstance(op, BusError):
        body = struct.pack("<IBBB", op.id, op.error_code, op.error_flag, _b(op.is_sender))
        code = OP_BUS_ERROR
    elif isinstance(op, Configuration):
        fmt = "<BB" if op.kind == CFG_ARBITRATION_LOST_BEHAVIOR else "<BI"
        body, code = struct.pack(fmt, op.kind, op.value), OP_CONFIGURATION
    elif isinstance(op, Status):
        body, code = struct.pack("<B", op.status), OP_STATUS
    elif isinstance(op, Wakeup):
        body, code = b"", OP_WAKEUP
    elif isinstance(op, FormatError):
        body, code = struct.pack("<H", len(op.data)) + bytes(op.data), OP_FORMAT_ERROR
    else:
        raise TypeError(f"not an LS-BUS CAN operation: {op!r}")
    return _HDR.pack(code, 8 + len(body)) + body


def encode(ops: Iterable[Operation]) -> bytes:
    """The concatenated operations, as one Binary value."""
    return b"".join(encode_op(op) for op in ops)


def _check_id(ident: int, ide: int) -> bool:
    return ident <= (0x1FFFFFFF if ide else 0x7FF)


def _decode_one(code: int, op: bytes):
    """(Operation, None) or (None, reason) for one framed operation (header included)."""
    n = len(op)
    if code == OP_CAN_TRANSMIT:
        if n < 16:
            return None, "length_mismatch"
        ident, ide, rtr, dl = struct.unpack_from("<IBBH", op, 8)
        if n != 16 + dl:
            return None, "length_mismatch"
        if ide > 1 or rtr > 1:
            return None, "bad_boolean"
        if not _check_id(ident, ide):
            return None, "bad_id"
        if dl > 8:
            return None, "bad_data_length"
        return CanTransmit(ident, bool(ide), bool(rtr), op[16:]), None
    if code == OP_CANFD_TRANSMIT:
        if n < 17:
            return None, "length_mismatch"
        ident, ide, brs, esi, dl = struct.unpack_from("<IBBBH", op, 8)
        if n != 17 + dl:
            return None, "length_mismatch"
        if ide > 1 or brs > 1 or esi > 1:
            return None, "bad_boolean"
        if not _check_id(ident, ide):
            return None, "bad_id"
        if dl not in FD_LENGTHS:
            return None, "bad_data_length"
        return CanFdTransmit(ident, bool(ide), bool(brs), bool(esi), op[17:]), None
    if code == OP_CANXL_TRANSMIT:
        if n < 22:
            return None, "length_mismatch"
        ident, ide, sec, sdt, vcid, af, dl = struct.unpack_from("<IBBBBIH", op, 8)
        if n != 22 + dl:
            return None, "length_mismatch"
        if ide > 1 or sec > 1:
            return None, "bad_boolean"
        if not _check_id(ident, ide):
            return None, "bad_id"
        if not 1 <= dl <= XL_MAX_DATA:
            return None, "bad_data_length"
        return CanXlTransmit(ident, bool(ide), bool(sec), sdt, vcid, af, op[22:]), None
    if code in (OP_CONFIRM, OP_ARBITRATION_LOST):
        if n != 12:
            return None, "length_mismatch"
        (ident,) = struct.unpack_from("<I", op, 8)
        if ident > 0x1FFFFFFF:
            return None, "bad_id"
        return (Confirm if code == OP_CONFIRM else ArbitrationLost)(ident), None
    if code == OP_BUS_ERROR:
        if n != 15:
            return None, "length_mismatch"
        ident, ec, ef, snd = struct.unpack_from("<IBBB", op, 8)
        if ident > 0x1FFFFFFF:
            return None, "bad_id"
        if not 1 <= ec <= 6:
            return None, "bad_error_code"
        if ef not in (PRIMARY_ERROR_FLAG, SECONDARY_ERROR_FLAG):
            return None, "bad_error_flag"
        if snd > 1:
            return None, "bad_boolean"
        return BusError(ident, ec, ef, bool(snd)), None
    if code == OP_CONFIGURATION:
        if n < 9:
            return None, "length_mismatch"
        kind = op[8]
        if kind in (CFG_CAN_BAUDRATE, CFG_CANFD_BAUDRATE, CFG_CANXL_BAUDRATE):
            if n != 13:
                return None, "length_mismatch"
            (value,) = struct.unpack_from("<I", op, 9)
            if value == 0:
                return None, "bad_config_value"
            return Configuration(kind, value), None
        if kind == CFG_ARBITRATION_LOST_BEHAVIOR:
            if n != 10:
                return None, "length_mismatch"
            if op[9] not in (BUFFER_AND_RETRANSMIT, DISCARD_AND_NOTIFY):
                return None, "bad_config_value"
            return Configuration(kind, op[9]), None
        return None, "bad_config_kind"
    if code == OP_STATUS:
        if n != 9:
            return None, "length_mismatch"
        if not 1 <= op[8] <= 3:
            return None, "bad_status"
        return Status(op[8]), None
    if code == OP_WAKEUP:
        return (Wakeup(), None) if n == 8 else (None, "length_mismatch")
    if code == OP_FORMAT_ERROR:
        if n < 10:
            return None, "length_mismatch"
        (dl,) = struct.unpack_from("<H", op, 8)
        if n != 10 + dl:
            return None, "length_mismatch"
        return FormatError(op[10:]), None
    return None, "unknown_opcode"


def decode(buf: bytes | bytearray | memoryview) -> Decoded:
    """Every operation of one Binary value and every problem in it (never raises)."""
    buf = bytes(buf)
    ops, problems, offsets = [], [], []
    pos, end = 0, len(buf)
    while pos < end:
        if end - pos < 8:
            problems.append(Problem(pos, "truncated", buf[pos:]))
            break
        code, length = _HDR.unpack_from(buf, pos)
        if length < 8 or length > end - pos:
            problems.append(Problem(pos, "bad_length", buf[pos:]))
            break
        chunk = buf[pos:pos + length]
        op, why = _decode_one(code, chunk)
        if op is None:
            problems.append(Problem(pos, why, chunk))
        else:
            ops.append(op)
            offsets.append(pos)
        pos += length
    return Decoded(ops, problems, offsets)


def op_of_message(msg: can.Message) -> CanTransmit | CanFdTransmit:
    """The Transmit operation of a python-can frame (CAN FD frames as CAN FD Transmit)."""
    data = bytes(msg.data)
    if msg.is_fd:
        return CanFdTransmit(msg.arbitration_id, bool(msg.is_extended_id), bool(msg.bitrate_switch),
                             bool(msg.error_state_indicator), data)
    return CanTransmit(msg.arbitration_id, bool(msg.is_extended_id), bool(msg.is_remote_frame), data)


def message_of_op(op: CanTransmit | CanFdTransmit, timestamp: float = 0.0) -> can.Message:
    """The python-can frame of a CAN or CAN FD Transmit operation."""
    if isinstance(op, CanFdTransmit):
        return can.Message(timestamp=timestamp, arbitration_id=op.id, is_extended_id=op.ide, is_fd=True,
                           bitrate_switch=op.brs, error_state_indicator=op.esi, dlc=len(op.data), data=op.data)
    if isinstance(op, CanTransmit):
        return can.Message(timestamp=timestamp, arbitration_id=op.id, is_extended_id=op.ide,
                           is_remote_frame=op.rtr, dlc=len(op.data), data=None if op.rtr else op.data)
    raise TypeError(f"not a CAN or CAN FD Transmit: {op!r}")
