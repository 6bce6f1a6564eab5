"""`can.Message` <-> plain values, for checkpoints and anything else that stores frames.

A frame becomes a list of ints, bytes and one float (no pickle), field by field, and
back; every flag python-can carries for CAN FD survives the round trip.
"""
from __future__ import annotations

import can

__all__ = ["message_to_values", "message_from_values"]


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
