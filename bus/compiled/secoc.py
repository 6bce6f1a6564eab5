"""The truncated MAC of a secured single frame (command, SYNC, sensor, heartbeat), compiled.

One rule (`bus.secoc.SecOC.sign_frame` / `verify_frame` is its readable twin): a secured
frame of `dlen` bytes is its authentic PDU (`pdu` bytes) followed by the MAC field; the
field's first `mac_bytes` bytes are HMAC-SHA256(K, ID (2 bytes LE) || PDU), every byte
after them up to `dlen` is zero. K is the session's single-frame key (`SecOC.command_key`
as an HMAC context, `bus.compiled.sha256.make_hmac_key`); the ID makes a MAC valid on its
own frame ID only, so one key serves every kind.

    n = frame_sign(K, fid, buf, pdu, dlen, mac_bytes, scratch)      # fills buf[pdu:dlen]
    ok = frame_mac_ok(K, fid, data, pdu, dlen, mac_bytes, scratch)

`scratch` is a uint8 buffer of at least 2 + pdu + 32 bytes (the MAC input, then the digest).
Nothing allocates or raises: a frame too short for its PDU and MAC field is not authentic.
"""
from __future__ import annotations

from numba import njit

__all__ = ["frame_sign", "frame_mac_ok", "PDU_SYNC", "PDU_COMMAND", "PDU_SENSOR", "PDU_HEARTBEAT", "MAC_FIELD"]

from ..secoc import MAC_FIELD, PDU_BYTES

PDU_SYNC = PDU_BYTES["sync"]
PDU_COMMAND = PDU_BYTES["command"]
PDU_SENSOR = PDU_BYTES["sensor"]
PDU_HEARTBEAT = PDU_BYTES["heartbeat"]

from .sha256 import hmac_sha256  # noqa: E402


@njit(cache=True, nogil=True, _nrt=False, inline="always")
def _mac(K, fid, src, pdu, scratch):
    """HMAC(K, ID || src[:pdu]) into scratch[2 + pdu : 34 + pdu]; returns that offset."""
    scratch[0] = fid & 0xFF
    scratch[1] = (fid >> 8) & 0xFF
    for j in range(pdu):
        scratch[2 + j] = src[j]
    o = 2 + pdu
    hmac_sha256(K, scratch, 0, o, scratch, o)
    return o


@njit(cache=True, nogil=True, _nrt=False)
def frame_sign(K, fid, buf, pdu, dlen, mac_bytes, scratch):
    """Fill the MAC field of the secured frame buf[:dlen] (module docstring); returns dlen, or -1
    if the frame has no room for its MAC field."""
    if dlen < pdu + MAC_FIELD or dlen > buf.shape[0] or scratch.shape[0] < 34 + pdu:
        return -1
    o = _mac(K, fid, buf, pdu, scratch)
    for j in range(dlen - pdu):
        buf[pdu + j] = scratch[o + j] if j < mac_bytes else 0
    return dlen


@njit(cache=True, nogil=True, _nrt=False)
def frame_mac_ok(K, fid, data, pdu, dlen, mac_bytes, scratch):
    """True if data[:dlen] carries the MAC of its PDU, zero-filled to dlen (module docstring)."""
    if dlen < pdu + MAC_FIELD or dlen > data.shape[0] or scratch.shape[0] < 34 + pdu:
        return False
    o = _mac(K, fid, data, pdu, scratch)
    diff = 0
    for j in range(dlen - pdu):
        want = scratch[o + j] if j < mac_bytes else 0
        diff |= data[pdu + j] ^ want
    return diff == 0
