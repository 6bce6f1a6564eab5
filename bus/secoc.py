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

* **SYNC, sensor and heartbeat frames** (SYNC, SENS_kk, HB_kk): as commands, the PDU
  (4, 32 and 8 bytes, its step the freshness value) followed by an 8-byte MAC field; the
  secured frames are 12, 48 (bytes 40..47 zero) and 16 bytes. A node checks the MAC before
  it acts on the frame (`cosim.step.node`).
* **HELLO frames** (the real-time start-up handshake): the 16-byte PDU, the 8-byte session
  nonce N (the plant side's; a controller echoes the one it took, zeros before) and the MAC
  field, 32 bytes; the MAC is under the long-term key (a HELLO announces the session).

Session keys (freshness across runs): every run has an 8-byte nonce N and a session key
K_s = HMAC-SHA256(key, "wmr-cosim/secoc/session" || N). Lockstep: N =
SHA-256("wmr-cosim lockstep session" || scenario digest (8 bytes LE) || run.seed (8 bytes
LE))[:8] (`lockstep_nonce`): deterministic, so two lockstep runs of one scenario and seed
share a session by construction (that is what reproducibility means), and another seed or
scenario is another session. Real time: N = os.urandom(8), drawn by the plant side and
announced in its authenticated HELLO; the controllers switch to it (`SecOC.session`).

MAC = HMAC-SHA256(K_kind, data)[:mac_bytes], with K_kind = HMAC-SHA256(K_s, label) per
frame kind (single frames: commands, SYNC, sensor, heartbeat share one key, the ID tells
them apart; weight arrays) and K_hello = HMAC-SHA256(key, "wmr-cosim/secoc/hello"); the
data is prefixed with the CAN ID (SecOC's data ID), so a MAC is valid only on the ID it
was made for. The key is symmetric and shared by the
plant side and every controller: the threat is a node *without* the key (a foreign
node forging, replaying or spoofing a neighbour), not a compromised key holder.

Key file (``[security] key_file`` or ``--key-file``): text with one hexadecimal key of
16..64 bytes (``openssl rand -hex 32 > wmr.key; chmod 600 wmr.key``); readable by its
owner only (a file that group or others may read is refused). The key never appears in
an error message, a log, metrics.json or a copy of the scenario (only the path does).
"""
from __future__ import annotations

import hashlib
import hmac
import os
import stat
import string
from dataclasses import dataclass
from pathlib import Path

from wmr_cosim.errors import UserError

__all__ = ["SecurityConfig", "SecOC", "KeyFileError", "load_key", "MAC_FIELD", "FRESHNESS_BYTES",
           "KEY_MIN", "KEY_MAX", "MAC_MIN", "MAC_MAX", "SECURED_DBC_PATH", "PDU_BYTES", "NONCE_BYTES",
           "HELLO_PDU", "lockstep_nonce"]

SECURED_DBC_PATH = Path(__file__).with_name("wmr_secoc.dbc")
MAC_FIELD = 8  # bytes of the command frame's MAC field (the DBC's `mac` signal)
FRESHNESS_BYTES = 4  # weight arrays: per-sender freshness counter
KEY_MIN, KEY_MAX = 16, 64  # key length [bytes]
MAC_MIN, MAC_MAX = 4, 8  # truncated MAC length [bytes]
NONCE_BYTES = 8  # the session nonce N
# the authentic PDU of each single-frame kind; the MAC field follows it (bus/wmr_secoc.dbc)
PDU_BYTES = {"sync": 4, "command": 8, "sensor": 32, "heartbeat": 8}
HELLO_PDU = 16  # HELLO: PDU, then the nonce, then the MAC field (32 bytes)
_LABEL_CMD = b"wmr-cosim/secoc/command"  # the single-frame key (commands, SYNC, sensor, heartbeat)
_LABEL_W = b"wmr-cosim/secoc/weights"
_LABEL_SESSION = b"wmr-cosim/secoc/session"
_LABEL_HELLO = b"wmr-cosim/secoc/hello"
_LOCKSTEP = b"wmr-cosim lockstep session"


def lockstep_nonce(digest: int, seed: int) -> bytes:
    """The session nonce of a lockstep run: SHA-256(label || digest (8 B LE) || seed (8 B LE))[:8]."""
    return hashlib.sha256(_LOCKSTEP + (int(digest) & (2**64 - 1)).to_bytes(8, "little")
                          + (int(seed) & (2**64 - 1)).to_bytes(8, "little")).digest()[:NONCE_BYTES]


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
    """MACs and freshness of one node in one session (module docstring). Never shows its key."""

    __slots__ = ("mac_bytes", "nonce", "_k", "_kc", "_kw", "_kh", "_pad")

    def __init__(self, key: bytes, mac_bytes: int = 8, nonce: bytes = bytes(NONCE_BYTES)):
        if not MAC_MIN <= int(mac_bytes) <= MAC_MAX:
            raise ValueError(f"mac_bytes must be in {MAC_MIN}..{MAC_MAX}, got {mac_bytes}")
        if not KEY_MIN <= len(key) <= KEY_MAX:
            raise ValueError(f"key must be {KEY_MIN}..{KEY_MAX} bytes")
        if len(nonce) != NONCE_BYTES:
            raise ValueError(f"the session nonce must be {NONCE_BYTES} bytes")
        self.mac_bytes = int(mac_bytes)
        self.nonce = bytes(nonce)
        self._k = bytes(key)
        ks = hmac.digest(self._k, _LABEL_SESSION + self.nonce, "sha256")
        self._kc = hmac.digest(ks, _LABEL_CMD, "sha256")
        self._kw = hmac.digest(ks, _LABEL_W, "sha256")
        self._kh = hmac.digest(self._k, _LABEL_HELLO, "sha256")
        self._pad = bytes(MAC_FIELD - self.mac_bytes)

    def session(self, nonce: bytes) -> "SecOC":
        """The same key and MAC length in the session of `nonce`."""
        return SecOC(self._k, self.mac_bytes, nonce)

    @classmethod
    def from_config(cls, cfg: SecurityConfig, nonce: bytes = bytes(NONCE_BYTES)) -> "SecOC | None":
        """The scenario's SecOC in the session of `nonce` (reads the key file), or None without
        authentication."""
        if not cfg.auth:
            return None
        if not cfg.key_file:
            raise KeyFileError("security.key_file: required when security.auth = true (or give --key-file)")
        return cls(load_key(cfg.key_file), cfg.mac_bytes, nonce)

    def __repr__(self) -> str:
        return f"SecOC(mac_bytes={self.mac_bytes})"

    # the per-kind derived keys, for the compiled MACs (bus.compiled.sha256); never logged
    @property
    def command_key(self) -> bytes:
        return self._kc

    @property
    def weight_key(self) -> bytes:
        return self._kw

    # -- single frames (commands, SYNC, sensor, heartbeat) ------------------------------------
    def _cmd_mac(self, fid: int, pdu) -> bytes:
        return hmac.digest(self._kc, fid.to_bytes(2, "little") + bytes(pdu), "sha256")[:self.mac_bytes] + self._pad

    def sign_frame(self, msg, pdu: int):
        """Fill the MAC field (bytes pdu..pdu+7; the bytes after it zero) of a secured frame in
        place; returns msg."""
        data = bytearray(msg.data)
        data[pdu:] = self._cmd_mac(msg.arbitration_id, data[:pdu]) + bytes(len(data) - pdu - MAC_FIELD)
        msg.data = data
        return msg

    def verify_frame(self, fid: int, data, pdu: int, length: int) -> bool:
        """The secured frame of `length` bytes carries the MAC of its first `pdu` bytes."""
        if len(data) != length or length < pdu + MAC_FIELD:
            return False
        want = self._cmd_mac(fid, data[:pdu]) + bytes(length - pdu - MAC_FIELD)
        return hmac.compare_digest(bytes(data[pdu:]), want)

    def sign_command(self, msg):
        """Fill the MAC field (bytes 8..15) of a secured command frame in place; returns msg."""
        return self.sign_frame(msg, 8)

    def verify_command(self, fid: int, data) -> bool:
        return self.verify_frame(fid, data, 8, 8 + MAC_FIELD)

    # -- HELLO (under the long-term key: it announces the session) ----------------------------
    def _hello_mac(self, fid: int, body) -> bytes:
        return hmac.digest(self._kh, fid.to_bytes(2, "little") + bytes(body), "sha256")[:self.mac_bytes] + self._pad

    def sign_hello(self, msg, nonce: bytes | None = None):
        """A secured HELLO (32 bytes): bytes 16..23 the nonce (this session's unless given), 24..31 the MAC."""
        data = bytearray(msg.data)
        if len(data) != HELLO_PDU + NONCE_BYTES + MAC_FIELD:
            raise ValueError("a secured HELLO is 32 bytes")
        data[HELLO_PDU:HELLO_PDU + NONCE_BYTES] = self.nonce if nonce is None else bytes(nonce)
        data[HELLO_PDU + NONCE_BYTES:] = self._hello_mac(msg.arbitration_id, data[:HELLO_PDU + NONCE_BYTES])
        msg.data = data
        return msg

    def verify_hello(self, fid: int, data) -> bytes | None:
        """The nonce of an authentic secured HELLO, else None."""
        n = HELLO_PDU + NONCE_BYTES
        if len(data) != n + MAC_FIELD:
            return None
        if not hmac.compare_digest(bytes(data[n:]), self._hello_mac(fid, data[:n])):
            return None
        return bytes(data[HELLO_PDU:n])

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
