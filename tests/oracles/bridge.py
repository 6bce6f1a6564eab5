"""The plant bridge: which command frames drive the plant FMUs, and the watchdog.

One class for both clocks. The engine tells it the current step (`begin(k)`), hands it
every frame the plant side receives (`accept(msg)`), and at the step's deadline
(`settle(k)`) counts, per robot, whether a command for step k was applied.

Acceptance (in this order; the first rule that refuses a frame counts it):

* only the command ID of a robot of this scenario (another robot's command ID:
  `foreign_commands`; an unknown ID: the catalog's "unknown_id" reject; weights and
  heartbeats are not for the plant side); the frame must decode (the catalog counts
  why not);
* not while that robot's plant side is off the bus (`offline_commands`, injected faults);
* with authentication (`secoc`, `bus.secoc`): a valid truncated MAC over the frame's ID,
  step (the freshness value) and voltages (`bad_mac`);
* |u_R|, |u_L| at most `u_max`, to the frame's resolution (`implausible`: refused, an event);
* only for the step it answers: a genuine node sends CMD(k) in reply to SYNC(k) of the
  current step k, so an older step is `stale` (it came too late; with authentication a
  step that already had a command is a `replay`) and a newer one is `future` (a
  controller never answers a SYNC that has not been sent: a forged or corrupted step);
* the first command for step k is applied; the same frame again is a `duplicate`; a
  second, *different* command for step k is a `conflict` (an event): two senders claim
  one ID, and neither can be trusted. The reaction (`conflict`) is "hold" (the robot
  keeps the voltages it had before step k's first command) or "zero" (0 V); either way
  step k counts as a deadline miss and the watchdog runs.

An accepted command sets the robot's voltages until the next one (zero-order hold). A
robot without a command for step k at its deadline is a deadline miss: it keeps the held
command, unless no valid command has come for `command_timeout_steps` steps (step k -
last applied step >= that many), when the watchdog applies 0 V from step k on (a safe
stop, an event) until the next valid command (an event too).

Refusals that an attack repeats every step (future steps, conflicts, implausible
voltages, bad MACs, replays) are events once per episode (when they start after a step
without them).
Events are kept up to `max_events` (later ones are counted in `events_dropped`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["PlantBridge", "MAX_EVENTS", "CONFLICT_REACTIONS", "U_MAX_DEFAULT"]

MAX_EVENTS = 10_000
CONFLICT_REACTIONS = ("hold", "zero")
U_MAX_DEFAULT = 65.5  # V: the largest |u| a controller node sends (cosim.node.U_LIMIT)

# scalar counters, then per-robot counters (numpy int64 arrays of length R)
_SCALARS = ("commands_applied", "foreign_commands", "offline_commands", "safe_stops", "zero_voltage_steps")
_PER_ROBOT = ("misses", "stale", "duplicate", "future", "conflict", "conflict_steps", "implausible", "bad_mac",
              "replay")
# refusals reported as events once per episode
_EPISODES = ("conflict", "implausible", "bad_mac", "replay", "future")


class PlantBridge:
    def __init__(self, names: list[str], catalog, dt: float, command_timeout_steps: int, *,
                 max_events: int = MAX_EVENTS, conflict: str = "hold", u_max: float = U_MAX_DEFAULT,
                 secoc=None):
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
        lsb = catalog.message("command", 0).get_signal_by_name("u_R").scale if self.R else 0.0
        self._u_lim = self.u_max + 0.5 * lsb
        self.secoc = secoc  # bus.secoc.SecOC (authenticated commands) or None
        self.cmd_ids = {catalog.frame_id("command", r): r for r in range(R)}
        self.u = np.zeros((R, 2))  # the voltages applied in the current step
        self.last_cmd_step = np.full(R, -1, dtype=np.int64)
        self.safe = [False] * R  # watchdog: robot at 0 V for want of a valid command
        self.offline = [False] * R  # the robot's plant side is off the bus (injected silence)
        self.k = 0
        # the first command seen for the current step, and what it replaced (for a conflict)
        self.cand_step = np.full(R, -1, dtype=np.int64)
        self.cand_data: list[bytes] = [b""] * R
        self.conflicted = [False] * R  # two different commands for cand_step
        self.prev_u = np.zeros((R, 2))
        self.prev_last = np.full(R, -1, dtype=np.int64)
        self.prev_safe = [False] * R
        self.episode = {name: np.full(R, -2, dtype=np.int64) for name in _EPISODES}  # last step seen
        self.events: list[tuple[float, str, str]] = []  # (t [s], text, level)
        self.events_dropped = 0
        self.on_miss = None  # on_miss(r, k, safe stop): every deadline miss (the trace's deadline events)
        for name in _SCALARS:
            setattr(self, name, 0)
        for name in _PER_ROBOT:
            setattr(self, name, np.zeros(R, dtype=np.int64))

    # -- totals ---------------------------------------------------------------------------
    @property
    def deadline_misses(self) -> int:
        return int(self.misses.sum())

    @property
    def stale_commands(self) -> int:
        return int(self.stale.sum())

    @property
    def duplicate_commands(self) -> int:
        return int(self.duplicate.sum())

    @property
    def future_commands(self) -> int:
        return int(self.future.sum())

    @property
    def conflicting_commands(self) -> int:
        return int(self.conflict.sum())

    @property
    def implausible_commands(self) -> int:
        return int(self.implausible.sum())

    def event(self, t: float, text: str, level: str = "WARN") -> None:
        if len(self.events) < self.max_events:
            self.events.append((t, text, level))
        else:
            self.events_dropped += 1

    def _episode(self, name: str, r: int, text: str, level: str = "WARN") -> None:
        """An event when `name` starts for robot r (not seen in this step or the one before)."""
        last = self.episode[name]
        k = self.k
        if last[r] < k - 1:
            self.event(k * self.dt, f"{self.names[r]}: {text}", level)
        last[r] = k

    def reset_counts(self) -> None:
        """Forget the refusals counted so far (frames seen before the first step)."""
        for name in _PER_ROBOT:
            getattr(self, name)[:] = 0
        self.foreign_commands = 0

    # -- the step -----------------------------------------------------------------------------
    def begin(self, k: int) -> None:
        self.k = k

    def accept(self, msg) -> int:
        """Take one received frame; returns the robot whose command was applied, else -1."""
        r = self.cmd_ids.get(msg.arbitration_id)
        if r is None:
            kind = self.cat.kind_of(msg.arbitration_id)
            if kind is None:
                self.cat.rejects.add("unknown_id")
            elif kind[0] == "command":
                self.foreign_commands += 1
            return -1  # weights, heartbeats: not for the plant side
        fr = self.cat.decode(msg)
        if fr is None:
            return -1
        if self.offline[r]:
            self.offline_commands += 1
            return -1
        f = fr.fields
        step = int(f["step"])
        k = self.k
        sec = self.secoc
        if sec is not None and not sec.verify_command(msg.arbitration_id, msg.data):
            self.bad_mac[r] += 1
            self._episode("bad_mac", r, f"command frame with a bad MAC (step {step}): refused")
            return -1
        uR, uL = f["u_R"], f["u_L"]
        lim = self._u_lim
        if uR > lim or uR < -lim or uL > lim or uL < -lim:
            self.implausible[r] += 1
            self._episode("implausible", r, f"implausible command ({uR:.3f} V, {uL:.3f} V, limit {self.u_max:g} V) "
                                            f"for step {step}: refused")
            return -1
        if step != k:
            if step > k:
                self.future[r] += 1
                self._episode("future", r, f"command for step {step} during step {k}: refused (future)")
            elif sec is not None and step <= self.cand_step[r]:
                self.replay[r] += 1  # authentic, and its step already had a command
                self._episode("replay", r, f"replayed command for step {step}: refused")
            else:
                self.stale[r] += 1
            return -1
        if self.cand_step[r] == k:
            if bytes(msg.data) == self.cand_data[r]:
                self.duplicate[r] += 1
                return -1
            self.conflict[r] += 1
            if not self.conflicted[r]:
                self.conflicted[r] = True
                how = "holding the last good command" if self.conflict_reaction == "hold" else "0 V"
                self._episode("conflict", r, f"two different commands for step {k}: {how} (conflict)")
                self.u[r] = self.prev_u[r] if self.conflict_reaction == "hold" else 0.0
                self.last_cmd_step[r] = self.prev_last[r]
                self.safe[r] = self.prev_safe[r]
            return -1
        self.cand_step[r] = k
        self.cand_data[r] = bytes(msg.data)
        self.conflicted[r] = False
        self.prev_u[r] = self.u[r]
        self.prev_last[r] = self.last_cmd_step[r]
        self.prev_safe[r] = self.safe[r]
        self.u[r, 0] = uR
        self.u[r, 1] = uL
        self.last_cmd_step[r] = step
        if self.safe[r]:
            self.safe[r] = False
            self.event(k * self.dt, f"{self.names[r]}: valid command again: leaving the safe stop", "INFO")
        return r

    def settle(self, k: int) -> None:
        """Step k's deadline: count applied commands and misses; the watchdog acts on misses."""
        last = self.last_cmd_step
        for r in range(self.R):
            if last[r] >= k:
                self.commands_applied += 1
            else:
                if self.conflicted[r] and self.cand_step[r] == k:
                    self.conflict_steps[r] += 1
                self.misses[r] += 1
                self._watchdog(r, k)
                if self.on_miss is not None:
                    self.on_miss(r, k, self.safe[r])

    def _watchdog(self, r: int, k: int) -> None:
        """No command for step k: hold the last one, or 0 V once none came for the timeout."""
        n = self.timeout_steps
        if n <= 0:
            return
        if not self.safe[r] and k - self.last_cmd_step[r] >= n:
            self.safe[r] = True
            self.safe_stops += 1
            self.event(k * self.dt, f"{self.names[r]}: no valid command for {n * self.dt * 1e3:.0f} ms: "
                                    "0 V (safe stop)", "WARN")
        if self.safe[r]:
            self.u[r] = 0.0
            self.zero_voltage_steps += 1

    # -- reports and checkpoints ----------------------------------------------------------------
    def report(self) -> dict:
        """The plant side's reactions (metrics.json faults.plant)."""
        out = {"deadline_misses": self.deadline_misses, "safe_stops": self.safe_stops,
               "zero_voltage_steps": self.zero_voltage_steps, "stale_commands": self.stale_commands,
               "duplicate_commands": self.duplicate_commands, "future_commands": self.future_commands,
               "foreign_commands": self.foreign_commands, "offline_commands": self.offline_commands,
               "command_timeout_s": self.timeout_steps * self.dt}
        # command authority: only when something happened, so that clean runs report as before
        if self.conflict.any() or self.implausible.any():
            out["conflicting_commands"] = self.conflicting_commands
            out["conflict_steps"] = int(self.conflict_steps.sum())
            out["conflict_reaction"] = self.conflict_reaction
            out["implausible_commands"] = self.implausible_commands
            out["command_u_max_V"] = self.u_max
        if self.secoc is not None:
            out["auth"] = {"mac_bytes": self.secoc.mac_bytes, "bad_mac": int(self.bad_mac.sum()),
                           "replay": int(self.replay.sum()), "stale_freshness": self.stale_commands}
        return out

    def by_robot(self) -> dict:
        """Per-robot refusal counters (the authority part), robot name -> {counter: n}."""
        keys = ("conflict", "conflict_steps", "implausible", "bad_mac", "replay", "stale", "future", "duplicate")
        return {name: {key: int(getattr(self, key)[r]) for key in keys} for r, name in enumerate(self.names)}

    def state(self) -> dict:
        st = {"k": self.k, "u": self.u.copy(), "last_cmd_step": self.last_cmd_step.copy(),
              "safe": list(self.safe), "offline": list(self.offline),
              "events": [list(e) for e in self.events], "events_dropped": self.events_dropped,
              "rejects": dict(self.cat.rejects.counts),
              "cand_step": self.cand_step.copy(), "cand_data": list(self.cand_data),
              "conflicted": list(self.conflicted), "prev_u": self.prev_u.copy(),
              "prev_last": self.prev_last.copy(), "prev_safe": list(self.prev_safe),
              "episode": {name: a.copy() for name, a in self.episode.items()}}
        for name in _SCALARS:
            st[name] = int(getattr(self, name))
        for name in _PER_ROBOT:
            st[name] = getattr(self, name).copy()
        return st

    def load_state(self, st: dict) -> None:
        self.k = int(st["k"])
        self.u[:] = st["u"]
        self.last_cmd_step[:] = st["last_cmd_step"]
        self.safe = [bool(v) for v in st["safe"]]
        self.offline = [bool(v) for v in st["offline"]]
        # in place: the fault manipulator shares this list
        self.events[:] = [(float(t), str(text), str(lv)) for t, text, lv in st["events"]]
        self.events_dropped = int(st["events_dropped"])
        self.cat.rejects.counts = {k: int(v) for k, v in st["rejects"].items()}
        self.cand_step[:] = st["cand_step"]
        self.cand_data = [bytes(b) for b in st["cand_data"]]
        self.conflicted = [bool(v) for v in st["conflicted"]]
        self.prev_u[:] = st["prev_u"]
        self.prev_last[:] = st["prev_last"]
        self.prev_safe = [bool(v) for v in st["prev_safe"]]
        for name in _EPISODES:
            self.episode[name][:] = st["episode"][name]
        for name in _SCALARS:
            setattr(self, name, int(st[name]))
        for name in _PER_ROBOT:
            getattr(self, name)[:] = st[name]
