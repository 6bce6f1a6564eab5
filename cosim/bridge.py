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
* only for the current step or newer (older: `stale_commands`, it came too late);
* only newer than the last applied command (`duplicate_commands`);
* at most one step ahead (`future_commands`: a corrupted or random step number).

An accepted command sets the robot's voltages until the next one (zero-order hold). A
robot without a command for step k at its deadline is a deadline miss: it keeps the held
command, unless no valid command has come for `command_timeout_steps` steps (step k -
last applied step >= that many), when the watchdog applies 0 V from step k on (a safe
stop, an event) until the next valid command (an event too).

Events are kept up to `max_events` (later ones are counted in `events_dropped`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["PlantBridge", "MAX_EVENTS"]

MAX_EVENTS = 10_000

# scalar counters, then per-robot counters (numpy int64 arrays of length R)
_SCALARS = ("commands_applied", "foreign_commands", "offline_commands", "safe_stops", "zero_voltage_steps")
_PER_ROBOT = ("misses", "stale", "duplicate", "future")


class PlantBridge:
    def __init__(self, names: list[str], catalog, dt: float, command_timeout_steps: int, *,
                 max_events: int = MAX_EVENTS):
        self.names = list(names)
        self.R = R = len(self.names)
        self.cat = catalog
        self.dt = dt
        self.timeout_steps = int(command_timeout_steps)
        self.max_events = int(max_events)
        self.cmd_ids = {catalog.frame_id("command", r): r for r in range(R)}
        self.u = np.zeros((R, 2))  # the voltages applied in the current step
        self.last_cmd_step = np.full(R, -1, dtype=np.int64)
        self.safe = [False] * R  # watchdog: robot at 0 V for want of a valid command
        self.offline = [False] * R  # the robot's plant side is off the bus (injected silence)
        self.k = 0
        self.events: list[tuple[float, str, str]] = []  # (t [s], text, level)
        self.events_dropped = 0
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

    def event(self, t: float, text: str, level: str = "WARN") -> None:
        if len(self.events) < self.max_events:
            self.events.append((t, text, level))
        else:
            self.events_dropped += 1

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
        step = int(fr.fields["step"])
        k = self.k
        if step < k:
            self.stale[r] += 1
            return -1
        if step <= self.last_cmd_step[r]:
            self.duplicate[r] += 1
            return -1
        if step > k + 1:
            self.future[r] += 1
            return -1
        self.u[r, 0] = fr.fields["u_R"]
        self.u[r, 1] = fr.fields["u_L"]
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
                self.misses[r] += 1
                self._watchdog(r, k)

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
        return {"deadline_misses": self.deadline_misses, "safe_stops": self.safe_stops,
                "zero_voltage_steps": self.zero_voltage_steps, "stale_commands": self.stale_commands,
                "duplicate_commands": self.duplicate_commands, "future_commands": self.future_commands,
                "foreign_commands": self.foreign_commands, "offline_commands": self.offline_commands,
                "command_timeout_s": self.timeout_steps * self.dt}

    def state(self) -> dict:
        st = {"k": self.k, "u": self.u.copy(), "last_cmd_step": self.last_cmd_step.copy(),
              "safe": list(self.safe), "offline": list(self.offline),
              "events": [list(e) for e in self.events], "events_dropped": self.events_dropped,
              "rejects": dict(self.cat.rejects.counts)}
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
        for name in _SCALARS:
            setattr(self, name, int(st[name]))
        for name in _PER_ROBOT:
            getattr(self, name)[:] = st[name]
