"""Authenticated frames in the manner of AUTOSAR SecOC: a truncated MAC plus a freshness value.

CAN guarantees integrity against noise (CRC), not against another node: any node may send
any ID. With ``[security] auth = true`` the frames that act on something carry a
message authentication code:

* **command frames** (CMD_kk): the authentic PDU is the 8 bytes u_R, u_L, step; the step
  counter is the freshness value (sent in full, so no freshness synchronisation is
  needed). The secured frame is 16 bytes (``bus/wmr_secoc.dbc``: signal ``mac`` in bytes
  8..15): the first ``mac_bytes`` bytes of the field hold the MAC, the rest are zero.
* **NN-weight arrays** (the WSEG stream of one exchange, ``bus.weights``): the stream
  starts with a 4-byte freshness value (a per-sender counter, one per exchange) and the
  ``mac_bytes`` MAC, over the sender's WSEG ID, the exchange's seq and segment count, the
  freshness value and the rest of the (zero-padded) stream. A frame of the array that was
  forged, spliced in or replayed breaks the array's MAC; a whole replayed array carries
  a freshness value the receiver has accepted already.

MAC = HMAC-SHA256(K_kind, data)[:mac_bytes], with K_kind = HMAC-SHA256(key, label) per
frame kind (commands, weights) and the data prefixed with the CAN ID (SecOC's data ID),
so a MAC is valid only on the ID it was made for. The key is symmetric and shared by the
plant side and every controller: the threat is a node *without* the key (a foreign
node forging, replaying or spoofing a neighbour), not a compromised key holder.

Key file (``[security] key_file`` or ``--key-file``): text with one hexadecimal key of
16..64 bytes (``openssl rand -hex 32 > wmr.key; chmod 600 wmr.key``); readable by its
owner only (a file that group or others may read is refused). The key never appears in
an error message, a log, metrics.json or a copy of the scenario (only the path does).
"""
from __future__ import annotations

import hmac
import os
import stat
import string
from dataclasses import dataclass
from pathlib import Path

from wmr_cosim.errors import UserError

__all__ = ["SecurityConfig", "SecOC", "KeyFileError", "load_key", "MAC_FIELD", "FRESHNESS_BYTES",
           "KEY_MIN", "KEY_MAX", "MAC_MIN", "MAC_MAX", "SECURED_DBC_PATH"]

SECURED_DBC_PATH = Path(__file__).with_name("wmr_secoc.dbc")
MAC_FIELD = 8  # bytes of the command frame's MAC field (the DBC's `mac` signal)
FRESHNESS_BYTES = 4  # weight arrays: per-sender freshness counter
KEY_MIN, KEY_MAX = 16, 64  # key length [bytes]
MAC_MIN, MAC_MAX = 4, 8  # truncated MAC length [bytes]
_LABEL_CMD = b"wmr-cosim/secoc/command"
_LABEL_W = b"wmr-cosim/secoc/weights"


@dataclass(frozen=True)
class SecurityConfig:
    """The scenario's ``[security]`` section (scenarios/README.md)."""
    conflict: str = "hold"  # a second, different command for the same step: "hold" the last good one | "zero"
    command_u_max: float = 65.5  # V: commands with |u| above this are refused as implausible
    auth: bool = False  # authenticated command frames and weight arrays (this module)
    key_file: str = ""  # path of the key file (absolute once resolved; "" = none)
    mac_bytes: int = 8  # truncated MAC length, 4..8

    def is_default(self) -> bool:
        return self == SecurityConfig()


class KeyFileError(UserError, ValueError):
    """A missing or unusable key file (one line, naming the path, never the key)."""


def load_key(path: str | os.PathLike, field: str = "security.key_file") -> bytes:
    """The key bytes of a key file (module docstring). Raises `KeyFileError`."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise KeyFileError(f"{field}: key file not found: {p}") from None
    except OSError as exc:
        raise KeyFileError(f"{field}: cannot read key file {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{field}: {p} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"{field}: key file {p} is accessible by group or others "
                           f"(mode {stat.S_IMODE(st.st_mode):04o}); chmod 600 it")
    if st.st_size > 4096:
        raise KeyFileError(f"{field}: key file {p} is larger than 4096 bytes (expected one hex key)")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{field}: cannot read key file {p}: {exc.strerror or exc}") from None
    try:
        text = "".join(raw.decode("ascii").split())
    except UnicodeDecodeError:
        raise KeyFileError(f"{field}: key file {p} is not hexadecimal text") from None
    if not text or any(c not in string.hexdigits for c in text) or len(text) % 2:
        raise KeyFileError(f"{field}: key file {p} is not one hexadecimal key (an even number of 0-9a-f digits)")
    key = bytes.fromhex(text)
    if not KEY_MIN <= len(key) <= KEY_MAX:
        raise KeyFileError(f"{field}: the key in {p} is {len(key)} bytes; {KEY_MIN}..{KEY_MAX} required")
    return key


class SecOC:
    """MACs and freshness of one node (module docstring). Never shows its key."""

    __slots__ = ("mac_bytes", "_kc", "_kw", "_pad")

    def __init__(self, key: bytes, mac_bytes: int = 8):
        if not MAC_MIN <= int(mac_bytes) <= MAC_MAX:
            raise ValueError(f"mac_bytes must be in {MAC_MIN}..{MAC_MAX}, got {mac_bytes}")
        if not KEY_MIN <= len(key) <= KEY_MAX:
            raise ValueError(f"key must be {KEY_MIN}..{KEY_MAX} bytes")
        self.mac_bytes = int(mac_bytes)
        self._kc = hmac.digest(bytes(key), _LABEL_CMD, "sha256")
        self._kw = hmac.digest(bytes(key), _LABEL_W, "sha256")
        self._pad = bytes(MAC_FIELD - self.mac_bytes)

    @classmethod
    def from_config(cls, cfg: SecurityConfig) -> "SecOC | None":
        """The scenario's SecOC (reads the key file), or None without authentication."""
        if not cfg.auth:
            return None
        if not cfg.key_file:
            raise KeyFileError("security.key_file: required when security.auth = true (or give --key-file)")
        return cls(load_key(cfg.key_file), cfg.mac_bytes)

    def __repr__(self) -> str:
        return f"SecOC(mac_bytes={self.mac_bytes})"

    # the per-kind derived keys, for the compiled MACs (bus.compiled.sha256); never logged
    @property
    def command_key(self) -> bytes:
        return self._kc

    @property
    def weight_key(self) -> bytes:
        return self._kw

    # -- command frames -----------------------------------------------------------------------
    def _cmd_mac(self, fid: int, pdu) -> bytes:
        return hmac.digest(self._kc, fid.to_bytes(2, "little") + bytes(pdu), "sha256")[:self.mac_bytes] + self._pad

    def sign_command(self, msg):
        """Fill the MAC field (bytes 8..15) of a secured command frame in place; returns msg."""
        data = bytearray(msg.data)
        data[8:8 + MAC_FIELD] = self._cmd_mac(msg.arbitration_id, data[:8])
        msg.data = data
        return msg

    def verify_command(self, fid: int, data) -> bool:
        if len(data) != 8 + MAC_FIELD:
            return False
        return hmac.compare_digest(bytes(data[8:8 + MAC_FIELD]), self._cmd_mac(fid, data[:8]))

    # -- weight arrays -------------------------------------------------------------------------
    @property
    def weight_prefix_bytes(self) -> int:
        """Bytes in front of a weight stream: freshness + MAC."""
        return FRESHNESS_BYTES + self.mac_bytes

    def _w_mac(self, fid: int, seq: int, count: int, fresh: bytes, rest) -> bytes:
        head = fid.to_bytes(2, "little") + seq.to_bytes(2, "little") + count.to_bytes(2, "little") + fresh
        return hmac.digest(self._kw, head + bytes(rest), "sha256")[:self.mac_bytes]

    def weight_prefix(self, fid: int, seq: int, count: int, fresh: int, rest: bytes) -> bytes:
        """The freshness + MAC prefix of a stream whose remainder (zero-padded) is `rest`."""
        fb = (fresh & 0xFFFFFFFF).to_bytes(FRESHNESS_BYTES, "little")
        return fb + self._w_mac(fid, seq, count, fb, rest)

    def verify_weights(self, fid: int, seq: int, count: int, stream: bytes) -> int | None:
        """The freshness value of an authentic padded stream, else None."""
        p = self.weight_prefix_bytes
        if len(stream) < p:
            return None
        fb = stream[:FRESHNESS_BYTES]
        if not hmac.compare_digest(stream[FRESHNESS_BYTES:p], self._w_mac(fid, seq, count, fb, stream[p:])):
            return None
        return int.from_bytes(fb, "little")
