"""`can.Message` <-> plain values, for checkpoints and anything else that stores frames.

A frame becomes a list of ints, bytes and one float (no pickle), field by field, and
back; every flag python-can carries for CAN FD survives the round trip.
"""
from __future__ import annotations

import can

__all__ = ["message_to_values", "message_from_values", "fd_message"]

_new = object.__new__


def fd_message(arbitration_id: int, data, bitrate_switch: bool, timestamp: float = 0.0) -> can.Message:
    """``can.Message(timestamp=timestamp, arbitration_id=arbitration_id, is_extended_id=False,
    is_fd=True, bitrate_switch=bitrate_switch, data=data)``, attribute for attribute, without
    the keyword parsing of ``Message.__init__`` (a quarter of its cost: catalog frames are
    built several times per step)."""
    m = _new(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = arbitration_id
    m.is_extended_id = False
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = None
    m.is_fd = True
    m.is_rx = True
    m.bitrate_switch = bitrate_switch
    m.error_state_indicator = False
    m.data = d = bytearray(data)
    m.dlc = len(d)
    return m


def message_to_values(m: can.Message) -> list:
    """[id, data, extended, fd, brs, remote, error, esi, timestamp]."""
    return [m.arbitration_id, bytes(m.data), int(m.is_extended_id), int(m.is_fd), int(m.bitrate_switch),
            int(m.is_remote_frame), int(m.is_error_frame), int(m.error_state_indicator), float(m.timestamp)]


def message_from_values(v) -> can.Message:
    """The inverse of :func:`message_to_values`."""
    fid, data, ext, fd, brs, rtr, err, esi, ts = v
    return can.Message(timestamp=float(ts), arbitration_id=int(fid), is_extended_id=bool(ext), is_fd=bool(fd),
                       bitrate_switch=bool(brs), is_remote_frame=bool(rtr), is_error_frame=bool(err),
                       error_state_indicator=bool(esi), dlc=len(data), data=bytearray(bytes(data)))
