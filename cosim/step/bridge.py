"""The plant bridge, compiled: which command frames drive the plant FMUs, and the watchdog.

One implementation for both clocks: the lockstep chunk calls `bridge_accept` / `bridge_settle`
on the frames of its bus model; the real-time plant side calls them through `PlantBridge`,
the Python view below, on the frames python-can delivers.

Acceptance (in this order; the first rule that refuses a frame counts it):

* only the command ID of a robot of this scenario (another robot's command ID:
  `foreign_commands`; an unknown ID: the catalog's "unknown_id" reject; weights and
  heartbeats are not for the plant side); the frame must decode (the reject reason is
  counted);
* not while that robot's plant side is off the bus (`offline_commands`, injected faults);
* with authentication (`[security] auth`): a valid truncated MAC over the frame's ID, step
  (the freshness value) and voltages (`bad_mac`);
* |u_R|, |u_L| at most `u_max`, to the frame's resolution (`implausible`: refused, an event);
* only for the step it answers: a genuine node sends CMD(k) in reply to SYNC(k) of the
  current step k, so an older step is `stale` (it came too late; with authentication a
  step that already had a command is a `replay`) and a newer one is `future` (a
  controller never answers a SYNC that has not been sent: a forged or corrupted step);
* the first command for step k is applied; the same frame again is a `duplicate`; a
  second, *different* command for step k is a `conflict` (an event): two senders claim
  one ID, and neither can be trusted. The reaction is "hold" (the robot keeps the
  voltages it had before step k's first command) or "zero" (0 V); either way step k
  counts as a deadline miss and the watchdog runs.

An accepted command sets the robot's voltages until the next one (zero-order hold). A
robot without a command for step k at its deadline is a deadline miss: it keeps the held
command, unless no valid command has come for `command_timeout_steps` steps (step k -
last applied step >= that many), when the watchdog applies 0 V from step k on (a safe
stop, an event) until the next valid command (an event too).

Refusals that an attack repeats every step (future steps, conflicts, implausible
voltages, bad MACs, replays) are events once per episode (when they start after a step
without them). Events are kept up to `max_events` (later ones are counted as dropped).

Deadline misses also feed the deadline episodes of the trace (`records.sampler`'s
deadline log, `DL_*` below): misses of one robot at most `merge` steps apart form one
episode, an episode spans at most `span` steps, at most `rows` episodes are kept.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from wmr_cosim.bus.catalog import REJECT_REASONS
from wmr_cosim.bus.compiled.codec import CMD_UL, CMD_UR, K_COMMAND, M_KIND, M_STEP, Layouts, compile_layouts, decode
from wmr_cosim.bus.compiled.frames import flags_of
from wmr_cosim.bus.compiled.secoc import MAC_FIELD, PDU_COMMAND, frame_mac_ok, frame_sign
from wmr_cosim.bus.compiled.sha256 import Sha256, make_hmac_key

from .events import Events, ev_add, events_state, format_events, load_events_state, make_events, TIME_STEP

__all__ = ["PlantBridge", "BridgeState", "make_bridge_state", "bridge_accept", "bridge_begin", "bridge_settle",
           "bridge_sign", "bridge_frame_ok",
           "MAX_EVENTS", "CONFLICT_REACTIONS", "U_MAX_DEFAULT", "BRIDGE_EVENTS"]

MAX_EVENTS = 10_000
CONFLICT_REACTIONS = ("hold", "zero")
U_MAX_DEFAULT = 65.5  # V: the largest |u| a controller node sends (the node's U_LIMIT)

# int64 scalars (BridgeState.iv)
(I_K, I_APPLIED, I_FOREIGN, I_OFFLINE, I_SAFE_STOPS, I_ZERO_STEPS, I_TIMEOUT, I_REACTION, I_AUTH, I_MAC_BYTES,
 I_R) = range(11)
# float64 scalars (BridgeState.fv)
F_ULIM, F_UMAX = range(2)
# per-robot int64 counters (BridgeState.cnt rows), the old attribute names
COUNTERS = ("misses", "stale", "duplicate", "future", "conflict", "conflict_steps", "implausible", "bad_mac",
            "replay")
C_MISSES, C_STALE, C_DUP, C_FUTURE, C_CONFLICT, C_CONFLICT_STEPS, C_IMPLAUSIBLE, C_BAD_MAC, C_REPLAY = range(9)
# refusals reported once per episode (BridgeState.episode rows)
EPISODES = ("conflict", "implausible", "bad_mac", "replay", "future")
EP_CONFLICT, EP_IMPLAUSIBLE, EP_BAD_MAC, EP_REPLAY, EP_FUTURE = range(5)
# event codes (the texts: BRIDGE_EVENTS)
EV_BAD_MAC, EV_IMPLAUSIBLE, EV_FUTURE, EV_REPLAY, EV_CONFLICT, EV_SAFE_LEAVE, EV_SAFE_STOP = range(1, 8)
# return codes of bridge_accept below 0
ACC_REFUSED = -1  # refused by a bridge rule (counted in the bridge), or not for the plant side
ACC_REJECT = -100  # ACC_REJECT - reason code: the catalog refused the frame (REJECT_REASONS[code - 1])
# deadline episodes (records: the trace's deadline log)
DL_R, DL_K0, DL_K1, DL_N, DL_KS = range(5)


class BridgeState(NamedTuple):
    iv: np.ndarray  # int64 scalars (I_*)
    fv: np.ndarray  # float64 scalars (F_*)
    cmd_robot: np.ndarray  # int16[2048]: robot of a command ID of this scenario, else -1
    u: np.ndarray  # float64[R, 2]: the voltages applied in the current step
    prev_u: np.ndarray  # float64[R, 2]
    last_cmd_step: np.ndarray  # int64[R]
    prev_last: np.ndarray  # int64[R]
    cand_step: np.ndarray  # int64[R]: step of the first command seen for it
    cand_data: np.ndarray  # uint8[R, 64]
    cand_len: np.ndarray  # int64[R]
    flags: np.ndarray  # uint8[R, 5]: safe, offline, conflicted, prev_safe, (spare)
    cnt: np.ndarray  # int64[9, R]: COUNTERS
    episode: np.ndarray  # int64[5, R]: last step each refusal was seen (EPISODES)
    rejects: np.ndarray  # int64[len(REJECT_REASONS)]: the catalog's rejects of the plant side
    key: Sha256  # the HMAC context of the command key (auth; an unused empty key otherwise)
    scratch: np.ndarray  # uint8[128]: MAC input and output
    raw: np.ndarray  # int64[16]: decoded raw values
    val: np.ndarray  # float64[16]: decoded physical values
    dl_open: np.ndarray  # int64[R, 5]: each robot's open deadline episode (DL_N = 0: none)
    dl_rows: np.ndarray  # int64[cap, 5]: closed episodes
    dl_iv: np.ndarray  # int64[6]: rows kept, merge steps, span steps, dropped episodes, dropped misses, last dropped step


FL_SAFE, FL_OFFLINE, FL_CONFLICTED, FL_PREV_SAFE = range(4)


def make_bridge_state(n_robots: int, cmd_ids: dict[int, int], command_timeout_steps: int, *, conflict: str,
                      u_lim: float, u_max: float, command_key: bytes | None = None, mac_bytes: int = 8, dl_merge: int = 1,
                      dl_span: int = 1, dl_rows: int = 10_000) -> BridgeState:
    R = int(n_robots)
    iv = np.zeros(11, np.int64)
    iv[I_TIMEOUT] = int(command_timeout_steps)
    iv[I_REACTION] = CONFLICT_REACTIONS.index(conflict)
    iv[I_R] = R
    fv = np.array([u_lim, u_max], np.float64)
    cmd_robot = np.full(2048, -1, np.int16)
    for fid, r in cmd_ids.items():
        cmd_robot[fid] = r
    if command_key is not None:
        iv[I_AUTH] = 1
        iv[I_MAC_BYTES] = int(mac_bytes)
    key = make_hmac_key(command_key if command_key is not None else b"")
    dl_iv = np.zeros(6, np.int64)
    dl_iv[1], dl_iv[2] = max(1, int(dl_merge)), max(1, int(dl_span))
    return BridgeState(iv, fv, cmd_robot, np.zeros((R, 2)), np.zeros((R, 2)), np.full(R, -1, np.int64),
                       np.full(R, -1, np.int64), np.full(R, -1, np.int64), np.zeros((R, 64), np.uint8),
                       np.zeros(R, np.int64), np.zeros((R, 5), np.uint8), np.zeros((len(COUNTERS), R), np.int64),
                       np.full((len(EPISODES), R), -2, np.int64), np.zeros(len(REJECT_REASONS), np.int64),
                       key, np.zeros(128, np.uint8), np.zeros(16, np.int64), np.zeros(16),
                       np.zeros((R, 5), np.int64), np.zeros((max(0, int(dl_rows)), 5), np.int64), dl_iv)


@njit(cache=True, nogil=True, _nrt=False, inline='always')
def _episode(B, E, which, r, code, a, b, x, y):
    """An event when refusal `which` starts for robot r (not seen in this step or the one before)."""
    k = B.iv[I_K]
    if B.episode[which, r] < k - 1:
        ev_add(E, k, code, r, a, b, 0, x, y, 0.0)
    B.episode[which, r] = k


@njit(cache=True, nogil=True, _nrt=False, inline='always')
def _mac_ok(B, fid, dlen, data):
    """The secured command frame's MAC field equals HMAC(K_cmd, ID (2 bytes LE) + PDU (8 bytes))
    truncated to mac_bytes and zero-padded to the field (bus.secoc, bus.compiled.secoc)."""
    if dlen != PDU_COMMAND + MAC_FIELD:
        return False
    return frame_mac_ok(B.key, fid, data, PDU_COMMAND, dlen, B.iv[I_MAC_BYTES], B.scratch)


@njit(cache=True, nogil=True, _nrt=False)
def bridge_sign(B, fid, buf, pdu, dlen):
    """The plant side's MAC on its own secured frame buf[:dlen] (SYNC, sensor frames) when
    authentication is on; returns dlen (or -1: no room for the MAC field)."""
    if B.iv[I_AUTH] == 0:
        return dlen
    return frame_sign(B.key, fid, buf, pdu, dlen, B.iv[I_MAC_BYTES], B.scratch)


@njit(cache=True, nogil=True, _nrt=False)
def bridge_frame_ok(B, fid, data, pdu, dlen):
    """A received secured frame (a heartbeat) carries a valid MAC; True without authentication."""
    if B.iv[I_AUTH] == 0:
        return True
    return frame_mac_ok(B.key, fid, data, pdu, dlen, B.iv[I_MAC_BYTES], B.scratch)


@njit(cache=True, nogil=True, _nrt=False)
def bridge_begin(B, k):
    B.iv[I_K] = k


@njit(cache=True, nogil=True, _nrt=False, inline='always')
def bridge_accept(B, L, E, fid, flags, dlen, data):
    """Take one received frame; returns the robot whose command was applied, `ACC_REFUSED`, or
    `ACC_REJECT - reason` when the catalog refused it (the reason is counted in B.rejects)."""
    r = -1
    if 0 <= fid < 2048:
        r = B.cmd_robot[fid]
    if r < 0:
        m = L.id_msg[fid] if 0 <= fid < 2048 else -1
        if m < 0:
            B.rejects[0] += 1  # "unknown_id"
            return ACC_REJECT - 1
        if L.msg[m, M_KIND] == K_COMMAND:  # another robot's command ID
            B.iv[I_FOREIGN] += 1
        return ACC_REFUSED  # weights, heartbeats: not for the plant side
    code = decode(L, fid, flags, dlen, data, B.raw, B.val)
    if code != 0:
        B.rejects[code - 1] += 1
        return ACC_REJECT - code
    if B.flags[r, FL_OFFLINE]:
        B.iv[I_OFFLINE] += 1
        return ACC_REFUSED
    step = B.raw[L.msg[L.id_msg[fid], M_STEP]]
    k = B.iv[I_K]
    auth = B.iv[I_AUTH] != 0
    if auth and not _mac_ok(B, fid, dlen, data):
        B.cnt[C_BAD_MAC, r] += 1
        _episode(B, E, EP_BAD_MAC, r, EV_BAD_MAC, step, 0, 0.0, 0.0)
        return ACC_REFUSED
    uR = B.val[CMD_UR]
    uL = B.val[CMD_UL]
    lim = B.fv[F_ULIM]
    if uR > lim or uR < -lim or uL > lim or uL < -lim:
        B.cnt[C_IMPLAUSIBLE, r] += 1
        _episode(B, E, EP_IMPLAUSIBLE, r, EV_IMPLAUSIBLE, step, 0, uR, uL)
        return ACC_REFUSED
    if step != k:
        if step > k:
            B.cnt[C_FUTURE, r] += 1
            _episode(B, E, EP_FUTURE, r, EV_FUTURE, step, k, 0.0, 0.0)
        elif auth and step <= B.cand_step[r]:
            B.cnt[C_REPLAY, r] += 1  # authentic, and its step already had a command
            _episode(B, E, EP_REPLAY, r, EV_REPLAY, step, 0, 0.0, 0.0)
        else:
            B.cnt[C_STALE, r] += 1
        return ACC_REFUSED
    if B.cand_step[r] == k:
        same = B.cand_len[r] == dlen
        if same:
            for j in range(dlen):
                if B.cand_data[r, j] != data[j]:
                    same = False
                    break
        if same:
            B.cnt[C_DUP, r] += 1
            return ACC_REFUSED
        B.cnt[C_CONFLICT, r] += 1
        if not B.flags[r, FL_CONFLICTED]:
            B.flags[r, FL_CONFLICTED] = 1
            _episode(B, E, EP_CONFLICT, r, EV_CONFLICT, k, B.iv[I_REACTION], 0.0, 0.0)
            if B.iv[I_REACTION] == 0:
                B.u[r, 0] = B.prev_u[r, 0]
                B.u[r, 1] = B.prev_u[r, 1]
            else:
                B.u[r, 0] = 0.0
                B.u[r, 1] = 0.0
            B.last_cmd_step[r] = B.prev_last[r]
            B.flags[r, FL_SAFE] = B.flags[r, FL_PREV_SAFE]
        return ACC_REFUSED
    B.cand_step[r] = k
    B.cand_len[r] = dlen
    for j in range(dlen):
        B.cand_data[r, j] = data[j]
    B.flags[r, FL_CONFLICTED] = 0
    B.prev_u[r, 0] = B.u[r, 0]
    B.prev_u[r, 1] = B.u[r, 1]
    B.prev_last[r] = B.last_cmd_step[r]
    B.flags[r, FL_PREV_SAFE] = B.flags[r, FL_SAFE]
    B.u[r, 0] = uR
    B.u[r, 1] = uL
    B.last_cmd_step[r] = step
    if B.flags[r, FL_SAFE]:
        B.flags[r, FL_SAFE] = 0
        ev_add(E, k, EV_SAFE_LEAVE, r, 0, 0, 0, 0.0, 0.0, 0.0)
    return r


@njit(cache=True, nogil=True, _nrt=False, inline='always')
def _deadline(B, r, k, safe):
    """One deadline miss of robot r at step k into the episodes (the trace's deadline log)."""
    ep = B.dl_open[r]
    if ep[DL_N] > 0 and (k - ep[DL_K1] > B.dl_iv[1] or k - ep[DL_K0] >= B.dl_iv[2]):
        _dl_close(B, r)
    if ep[DL_N] == 0:
        ep[DL_R] = r
        ep[DL_K0] = k
        ep[DL_K1] = k
        ep[DL_N] = 1
        ep[DL_KS] = k if safe else -1
        return
    ep[DL_K1] = k
    ep[DL_N] += 1
    if safe and ep[DL_KS] < 0:
        ep[DL_KS] = k


@njit(cache=True, nogil=True, _nrt=False, inline='always')
def _dl_close(B, r):
    ep = B.dl_open[r]
    n = B.dl_iv[0]
    if n < B.dl_rows.shape[0]:
        for j in range(5):
            B.dl_rows[n, j] = ep[j]
        B.dl_iv[0] = n + 1
    else:
        B.dl_iv[3] += 1
        B.dl_iv[4] += ep[DL_N]
        if ep[DL_K1] > B.dl_iv[5]:
            B.dl_iv[5] = ep[DL_K1]
    ep[DL_N] = 0


@njit(cache=True, nogil=True, _nrt=False)
def bridge_settle(B, E, k):
    """Step k's deadline: count applied commands and misses; the watchdog acts on misses."""
    R = B.iv[I_R]
    n = B.iv[I_TIMEOUT]
    for r in range(R):
        if B.last_cmd_step[r] >= k:
            B.iv[I_APPLIED] += 1
            continue
        if B.flags[r, FL_CONFLICTED] and B.cand_step[r] == k:
            B.cnt[C_CONFLICT_STEPS, r] += 1
        B.cnt[C_MISSES, r] += 1
        if n > 0:
            if not B.flags[r, FL_SAFE] and k - B.last_cmd_step[r] >= n:
                B.flags[r, FL_SAFE] = 1
                B.iv[I_SAFE_STOPS] += 1
                ev_add(E, k, EV_SAFE_STOP, r, n, 0, 0, 0.0, 0.0, 0.0)
            if B.flags[r, FL_SAFE]:
                B.u[r, 0] = 0.0
                B.u[r, 1] = 0.0
                B.iv[I_ZERO_STEPS] += 1
        _deadline(B, r, k, B.flags[r, FL_SAFE] != 0)


def bridge_events(names: list[str], dt: float, timeout_steps: int, u_max: float) -> dict:
    """The texts of the bridge's event codes (`format_events`)."""
    def nm(row):
        return names[int(row[2])]

    def how(row):
        return "holding the last good command" if int(row[4]) == 0 else "0 V"

    return {
        EV_BAD_MAC: (TIME_STEP, lambda row, v: (f"{nm(row)}: command frame with a bad MAC (step {int(row[3])}): refused",
                                                "WARN")),
        EV_IMPLAUSIBLE: (TIME_STEP, lambda row, v: (f"{nm(row)}: implausible command ({v[0]:.3f} V, {v[1]:.3f} V, "
                                                    f"limit {u_max:g} V) for step {int(row[3])}: refused", "WARN")),
        EV_FUTURE: (TIME_STEP, lambda row, v: (f"{nm(row)}: command for step {int(row[3])} during step {int(row[4])}: "
                                               "refused (future)", "WARN")),
        EV_REPLAY: (TIME_STEP, lambda row, v: (f"{nm(row)}: replayed command for step {int(row[3])}: refused", "WARN")),
        EV_CONFLICT: (TIME_STEP, lambda row, v: (f"{nm(row)}: two different commands for step {int(row[3])}: "
                                                 f"{how(row)} (conflict)", "WARN")),
        EV_SAFE_LEAVE: (TIME_STEP, lambda row, v: (f"{nm(row)}: valid command again: leaving the safe stop", "INFO")),
        EV_SAFE_STOP: (TIME_STEP, lambda row, v: (f"{nm(row)}: no valid command for {int(row[3]) * dt * 1e3:.0f} ms: "
                                                  "0 V (safe stop)", "WARN")),
    }


BRIDGE_EVENTS = bridge_events


class PlantBridge:
    """The compiled bridge as an object: the real-time plant side's per-frame entry (`accept`),
    the counters and events for reports, checkpoints. Its arrays are those the lockstep chunk
    works on (`state_arrays`)."""

    def __init__(self, names: list[str], catalog, dt: float, command_timeout_steps: int, *,
                 max_events: int = MAX_EVENTS, conflict: str = "hold", u_max: float = U_MAX_DEFAULT,
                 secoc=None, deadline_merge: int = 1, deadline_span: int = 1, events: Events | None = None):
        if conflict not in CONFLICT_REACTIONS:
            raise ValueError(f"conflict must be one of {CONFLICT_REACTIONS}, got {conflict!r}")
        self.names = list(names)
        self.R = R = len(self.names)
        self.cat = catalog
        self.dt = dt
        self.timeout_steps = int(command_timeout_steps)
        self.max_events = int(max_events)
        self.conflict_reaction = conflict
        self.u_max = float(u_max)
        # compared with the decoded voltages: half a resolution step of the frame's u_R signal above
        # u_max still rounds from a command of at most u_max
        lsb = catalog.message("command", 0).get_signal_by_name("u_R").scale if R else 0.0
        self.secoc = secoc
        self.L: Layouts = compile_layouts(catalog)
        self.S = make_bridge_state(R, {catalog.frame_id("command", r): r for r in range(R)}, self.timeout_steps,
                                   conflict=conflict, u_lim=self.u_max + 0.5 * lsb, u_max=self.u_max,
                                   command_key=secoc.command_key if secoc is not None else None,
                                   mac_bytes=secoc.mac_bytes if secoc is not None else 8, dl_merge=deadline_merge,
                                   dl_span=deadline_span)
        self.E = events if events is not None else make_events(self.max_events)
        self.extra_events: list[tuple[float, str, str]] = []  # events of Python parts (real time)
        self.fault_events: dict = {}  # the fault manipulator's event texts (it writes into the same buffer)
        self._table = bridge_events(self.names, dt, self.timeout_steps, self.u_max)
        self._reasons = REJECT_REASONS

    # -- the per-frame entry (real time, tests) -------------------------------------------
    def begin(self, k: int) -> None:
        self.S.iv[I_K] = k

    @property
    def k(self) -> int:
        return int(self.S.iv[I_K])

    def accept(self, msg) -> int:
        """Take one received frame (a `can.Message`); returns the robot whose command was applied, else -1."""
        data = np.frombuffer(bytes(msg.data[:64]), np.uint8) if len(msg.data) <= 64 else None
        if data is None:
            self.cat.rejects.add("wrong_length")
            return -1
        r = bridge_accept(self.S, self.L, self.E, int(msg.arbitration_id), flags_of(msg), len(data), data)
        if r <= ACC_REJECT:
            self.cat.rejects.add(self._reasons[ACC_REJECT - r - 1])
            return -1
        return max(r, -1)

    def settle(self, k: int) -> None:
        bridge_settle(self.S, self.E, k)

    def sign(self, msg, pdu: int):
        """The plant side's MAC on its own secured frame (SYNC, sensor; bus.secoc) in place; returns msg."""
        if self.secoc is None:
            return msg
        data = np.zeros(64, np.uint8)
        n = len(msg.data)
        data[:n] = np.frombuffer(bytes(msg.data), np.uint8)
        if bridge_sign(self.S, int(msg.arbitration_id), data, pdu, n) == n:
            msg.data = bytearray(data[:n].tobytes())
        return msg

    def frame_ok(self, msg, pdu: int) -> bool:
        """A received secured frame (a heartbeat) carries a valid MAC (True without authentication)."""
        if self.secoc is None:
            return True
        n = len(msg.data)
        if n > 64:
            return False
        data = np.zeros(64, np.uint8)
        data[:n] = np.frombuffer(bytes(msg.data), np.uint8)
        return bool(bridge_frame_ok(self.S, int(msg.arbitration_id), data, pdu, n))

    # -- attributes of the former Python bridge ----------------------------------------------
    @property
    def u(self) -> np.ndarray:
        return self.S.u

    @property
    def last_cmd_step(self) -> np.ndarray:
        return self.S.last_cmd_step

    @property
    def offline(self) -> np.ndarray:
        return self.S.flags[:, FL_OFFLINE]

    @property
    def safe(self) -> np.ndarray:
        return self.S.flags[:, FL_SAFE]

    @property
    def conflicted(self) -> np.ndarray:
        """Per robot: two different commands came for `cand_step` (the conflict reaction holds)."""
        return self.S.flags[:, FL_CONFLICTED]

    @property
    def cand_step(self) -> np.ndarray:
        """Per robot: the step of the first command seen for it (-1: none yet)."""
        return self.S.cand_step

    def __getattr__(self, name: str):
        if name in COUNTERS:
            return self.S.cnt[COUNTERS.index(name)]
        raise AttributeError(name)

    commands_applied = property(lambda self: int(self.S.iv[I_APPLIED]))
    foreign_commands = property(lambda self: int(self.S.iv[I_FOREIGN]))
    offline_commands = property(lambda self: int(self.S.iv[I_OFFLINE]))
    safe_stops = property(lambda self: int(self.S.iv[I_SAFE_STOPS]))
    zero_voltage_steps = property(lambda self: int(self.S.iv[I_ZERO_STEPS]))
    deadline_misses = property(lambda self: int(self.S.cnt[C_MISSES].sum()))
    stale_commands = property(lambda self: int(self.S.cnt[C_STALE].sum()))
    duplicate_commands = property(lambda self: int(self.S.cnt[C_DUP].sum()))
    future_commands = property(lambda self: int(self.S.cnt[C_FUTURE].sum()))
    conflicting_commands = property(lambda self: int(self.S.cnt[C_CONFLICT].sum()))
    implausible_commands = property(lambda self: int(self.S.cnt[C_IMPLAUSIBLE].sum()))

    @property
    def events(self) -> list[tuple[float, str, str]]:
        return format_events(self.E, {**self._table, **self.fault_events}, self.dt) + self.extra_events

    @property
    def events_dropped(self) -> int:
        return int(self.E.dropped[0])

    def event(self, t: float, text: str, level: str = "WARN") -> None:
        """An event of a Python part of the plant side (real time), kept with the bridge's."""
        if int(self.E.n[0]) + len(self.extra_events) < self.max_events:
            self.extra_events.append((t, text, level))
        else:
            self.E.dropped[0] += 1

    def reset_counts(self) -> None:
        """Forget the refusals counted so far (frames seen before the first step)."""
        self.S.cnt[:] = 0
        self.S.iv[I_FOREIGN] = 0

    def rejects(self) -> dict[str, int]:
        return {self._reasons[i]: int(n) for i, n in enumerate(self.S.rejects) if n}

    def deadline_episodes(self) -> list[list[int]]:
        """Every deadline episode so far (the open ones included), by first step."""
        S = self.S
        rows = [list(map(int, r)) for r in S.dl_rows[:int(S.dl_iv[0])]]
        rows += [list(map(int, ep)) for ep in S.dl_open if ep[DL_N] > 0]
        return sorted(rows, key=lambda e: (e[1], e[0]))

    def deadline_dropped(self) -> list[int]:
        return [int(v) for v in self.S.dl_iv[3:6]]

    # -- reports and checkpoints ----------------------------------------------------------------
    def report(self) -> dict:
        """The plant side's reactions (metrics.json faults.plant)."""
        out = {"deadline_misses": self.deadline_misses, "safe_stops": self.safe_stops,
               "zero_voltage_steps": self.zero_voltage_steps, "stale_commands": self.stale_commands,
               "duplicate_commands": self.duplicate_commands, "future_commands": self.future_commands,
               "foreign_commands": self.foreign_commands, "offline_commands": self.offline_commands,
               "command_timeout_s": self.timeout_steps * self.dt}
        cnt = self.S.cnt
        if cnt[C_CONFLICT].any() or cnt[C_IMPLAUSIBLE].any():
            out["conflicting_commands"] = self.conflicting_commands
            out["conflict_steps"] = int(cnt[C_CONFLICT_STEPS].sum())
            out["conflict_reaction"] = self.conflict_reaction
            out["implausible_commands"] = self.implausible_commands
            out["command_u_max_V"] = self.u_max
        if self.secoc is not None:
            out["auth"] = {"mac_bytes": self.secoc.mac_bytes, "bad_mac": int(cnt[C_BAD_MAC].sum()),
                           "replay": int(cnt[C_REPLAY].sum()), "stale_freshness": self.stale_commands}
        return out

    def by_robot(self) -> dict:
        """Per-robot refusal counters (the authority part), robot name -> {counter: n}."""
        keys = ("conflict", "conflict_steps", "implausible", "bad_mac", "replay", "stale", "future", "duplicate")
        return {name: {key: int(self.S.cnt[COUNTERS.index(key), r]) for key in keys}
                for r, name in enumerate(self.names)}

    def state(self) -> dict:
        st = {name: getattr(self.S, name).copy() for name in BridgeState._fields if name != "key"}
        st["events"] = events_state(self.E)
        st["extra_events"] = [list(e) for e in self.extra_events]
        return st

    def load_state(self, st: dict) -> None:
        for name in BridgeState._fields:
            if name != "key":
                getattr(self.S, name)[...] = st[name]
        load_events_state(self.E, st["events"])
        self.extra_events = [(float(t), str(x), str(lv)) for t, x, lv in st["extra_events"]]
