"""END: the real-time plant side announces on the bus that its run is over.

The plant side sends one END frame (bus/wmr.dbc, ID 0x011, 8 bytes: `steps` done, `reason`
0 complete / 1 error / 2 interrupted, the low 24 bits of the handshake's scenario digest) when
its run ends: after the last step, and on its error and interrupt paths once the handshake has
begun (a controller that is still warming up finds it queued on its bus). Every controller
that takes a valid END exits at once, with exit code 0 (its run is over whatever the plant
side's reason; the plant side's own exit code says how the run went), instead of running on
until its idle timeout.

A controller takes an END only
  * after the start-up handshake (the plant side's matching HELLO: `_HelloTap.ok`),
  * with the DBC's length (8 bytes; 16 with authentication), CAN FD, a standard ID, its
    `reason` in the DBC's range (decoded by cantools from the DBC),
  * with its scenario's digest (low 24 bits), so the END of another run's plant side, or junk
    that happens to carry the ID, is not obeyed even without authentication,
  * for a step count at least the last step it has seen (`steps` >= that step: the genuine
    END of a run that failed in step k carries k, of one that completed k + 1),
  * with authentication (`[security] auth`, bus/wmr_secoc.dbc: 16 bytes), with the MAC of
    its PDU under the session's single-frame key (`bus.secoc.SecOC.verify_frame`, the rule
    of SYNC; the ID makes a MAC valid on this ID only). A forged END, or one recorded in
    another session, is refused and counted (`end_refused`), never obeyed.

Everything else is counted by reason (`EndTap.refused`), never raised. The lockstep bus never
carries END (bus.catalog leaves it out of its kinds, so the compiled step is unchanged).
"""
from __future__ import annotations

import can

from wmr_cosim.bus.frames import fd_message

__all__ = ["END_NAME", "END_PDU", "REASONS", "EndCodec", "EndTap"]

END_NAME = "END"
END_PDU = 8  # the authentic PDU; the MAC field follows it in the secured frame
REASONS = {"complete": 0, "error": 1, "interrupted": 2}
_REASON_NAMES = {v: k for k, v in REASONS.items()}
DIGEST_MASK = (1 << 24) - 1


class EndCodec:
    """The END frame of one catalog (plain or secured DBC) and one scenario digest."""

    def __init__(self, catalog, digest: int, secoc=None, *, auth: bool | None = None):
        self.auth = secoc is not None if auth is None else bool(auth)  # authenticated: a MAC is required
        self.message = catalog.db.get_message_by_name(END_NAME)
        self.frame_id = int(self.message.frame_id)
        self.length = int(self.message.length)
        self.brs = catalog.brs
        self.digest = int(digest) & DIGEST_MASK
        self.secoc = secoc  # bus.secoc.SecOC in this run's session, or None

    def encode(self, steps: int, reason: str) -> can.Message:
        """The END frame for `steps` steps done (signed with authentication)."""
        pdu = bytes(self.message.encode({"steps": int(steps) & 0xFFFFFFFF, "reason": REASONS[reason],
                                         "digest": self.digest}, strict=True))[:END_PDU]
        msg = fd_message(self.frame_id, pdu + bytes(self.length - len(pdu)), self.brs, 0.0)
        return self.secoc.sign_frame(msg, END_PDU) if self.secoc is not None else msg

    def check(self, msg: can.Message, min_steps: int) -> tuple[dict | None, str | None]:
        """(fields, None) for an END to obey, (None, why) for one refused."""
        try:
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or not msg.is_fd:
                return None, "malformed"
            data = bytes(msg.data)
            if len(data) != self.length:
                return None, "wrong_length"
            if self.auth and (self.secoc is None
                              or not self.secoc.verify_frame(self.frame_id, data, END_PDU, self.length)):
                return None, "bad_mac"
            f = self.message.decode(data, decode_choices=False, scaling=False)
        except Exception:  # noqa: BLE001 - cantools raises several types; a receive path never raises
            return None, "out_of_range"
        if int(f["reason"]) not in _REASON_NAMES:
            return None, "out_of_range"
        if int(f["digest"]) != self.digest:
            return None, "other_scenario"
        if int(f["steps"]) < min_steps:
            return None, "stale"
        return {"steps": int(f["steps"]), "reason": _REASON_NAMES[int(f["reason"])]}, None


class EndTap:
    """A controller's END receiver: `offer(msg, handshake_done, last_step)` on every frame with the
    END ID; `ended` holds the fields of the END obeyed, `refused` the count per reason."""

    def __init__(self, codec: EndCodec):
        self.codec = codec
        self.frame_id = codec.frame_id
        self.ended: dict | None = None
        self.refused: dict[str, int] = {}

    def set_secoc(self, secoc) -> None:
        self.codec.secoc = secoc  # the run's session, once the plant side's HELLO came

    def offer(self, msg: can.Message, handshake_done: bool, last_step: int) -> bool:
        """True if this END ends the run (first valid one)."""
        if self.ended is not None:
            return True
        if not handshake_done:
            fields, why = None, "before_handshake"
        else:
            fields, why = self.codec.check(msg, max(0, int(last_step)))
        if fields is None:
            self.refused[why] = self.refused.get(why, 0) + 1
            return False
        self.ended = fields
        return True

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())
