"""Controller node: one robot's controller wrapped in bus I/O.

A node sees only what the bus carries. It acts on SYNC(k) plus its own sensor frame of
step k: it runs the controller, sends its command frame for step k and, every
`weight_period_steps` steps (staggered by robot), the segment frames of its NN weights.
Weight frames of its graph neighbours are reassembled and verified by a
`bus.weights.WeightReceiver`; every complete array is folded into the consensus term.

Frames go out through `send(msg)`: in lockstep mode the master's bus model queues them
(arbitration, bus time), in real-time mode they go straight to the python-can bus. The
node code is the same for a virtual bus, python-can-remote and SocketCAN hardware.

Surviving faults (all optional keywords; their defaults are the behaviour without them):

* **Lost sensor frame**: with a `timer` hook, SYNC(k) arms a deadline `sensor_wait_ns`
  later. If the sensor frame of step k has not come by then, the node runs the controller
  on its last measurement if that is at most `sensor_hold_steps` steps old, else it
  commands 0 V (no controller step, counted, reported as an event and in the heartbeat
  state "fault") until a measurement comes again. Without a timer the node acts only on
  frames, as before.
* **Implausible steps**: a sensor frame is used only if its step is newer than the last
  one and either equals the last SYNC's step or is at most `sensor_hold_steps + 2` past
  the last measurement (so a lost SYNC does not stop the node, and a corrupted or random
  step number cannot freeze it). A SYNC arms a deadline only for the next few steps.
* **A gap** (the controller was not stepped for more than max(1, `sensor_hold_steps`)
  steps: silence, sensor timeout): the velocity-difference filter restarts from the new
  measurement, and after an outage longer than the neighbour timeout the next weight
  exchange is a key-frame. The robot has
  usually stopped meanwhile (the bridge's safe stop) while its reference moved on, so
  its errors may lie beyond the barriers, where the BLF laws are undefined. With
  ``reentry="retime"`` the node then delays its reference by the whole number of steps
  (searched over the gap plus 2 s) that puts the stopped robot deepest inside the
  barriers (smallest max |z|/l_e, which must be below 0.9), as a robot at rest starts at
  t = 0, and tracks the delayed reference from there (``ref_delay_steps``, reported); the
  same search is retried every 0.1 s while the robot stands at 0 V after a barrier
  violation. With ``"wait"`` it keeps the schedule and commands 0 V until the errors are
  back inside by themselves (the behaviour without fault handling).
* **Neighbours**: arrays are accepted only from graph neighbours, complete, CRC-verified
  and finite (`WeightReceiver`); a neighbour without an accepted array for
  `neighbour_timeout_steps` is dropped from the consensus sum and rejoins with its next
  array. With `weight_parity > 0` exchanges carry erasure-code parity frames
  (`bus.fec`) so that lost frames are rebuilt.

**Authenticated frames** (`secoc`, `bus.secoc`, ``[security] auth``): the node's command
frames carry a truncated MAC (the step is their freshness value) and its weight arrays a
freshness value and a MAC; arrays from neighbours count only if authentic and fresh.

`NodePort` is one python-can bus interface shared by the nodes of one process (several
controllers behind one CAN adapter); it dispatches received frames by ID.
"""
from __future__ import annotations

import math
from typing import Callable

import can
import numpy as np

from wmr_cosim.bus.catalog import Catalog, RejectCounter
from .fec import ErasureDecoder, parity_frames
from .weights import WeightReceiver, WeightSender
from wmr_cosim.controller import AdaptiveController, BarrierViolation, KnowledgeAccumulator
from wmr_cosim.controller.telemetry import TEL_RATIO
from wmr_cosim.timebase import period_steps, steps

U_LIMIT = 65.5  # |u| the command frame can carry [V] (DBC range 65.534 V)
MAX_EVENTS = 10_000  # per node; later events are counted, not kept
MAX_WEIGHT_LOG = 100_000  # weight arrays sent / decided on kept per node (the trace's exchange events)

COUNT_KEYS = ("commands_sent", "weight_exchanges", "weight_frames_sent", "weight_arrays_accepted",
              "barrier_violations", "saturated_commands", "ignored_frames",
              # fault handling
              "sensor_holds", "sensor_timeout_steps", "stale_sensor_frames", "implausible_sensor_frames",
              "filter_restarts", "neighbour_drops", "neighbour_rejoins", "weight_arrays_refused",
              "weight_encode_errors", "parity_frames_sent", "events_dropped", "weight_log_dropped")


class ControllerNode:
    def __init__(self, index: int, ctrl: AdaptiveController, catalog: Catalog, dt: float, *,
                 neighbours: tuple[int, ...] = (), weight_sender: WeightSender | None = None,
                 weight_period_steps: int = 0, weight_offset: int = 0,
                 knowledge_window: tuple[float, float] | None = None, heartbeat_period_steps: int = 0,
                 send: Callable[[can.Message], None] | None = None,
                 timer: Callable[[int, int], None] | None = None, sensor_wait_ns: int = 0,
                 sensor_hold_steps: int = 0, neighbour_timeout_steps: int = 0, weight_parity: float = 0.0,
                 reentry: str = "wait", secoc=None, u_limit: float = U_LIMIT):
        self.index = index
        self.ctrl = ctrl
        self.cat = catalog
        self.dt = dt
        self.neighbours = tuple(neighbours)
        self.send = send
        self.secoc = secoc  # bus.secoc.SecOC: sign commands, verify neighbours' arrays; or None
        self.u_limit = min(float(u_limit), U_LIMIT)  # saturation: never above the bridge's plausibility limit
        self.sync_id = catalog.frame_id("sync")
        self.sensor_id = catalog.frame_id("sensor", index)
        self.weight_ids = {catalog.frame_id("weight", j): j for j in self.neighbours}
        self.sender = weight_sender
        self.period = int(weight_period_steps)
        self.offset = int(weight_offset)
        self.hb_period = int(heartbeat_period_steps)
        self.timer = timer  # timer(delay_ns, step): call on_sensor_deadline(step) delay_ns from now
        self.wait_ns = int(sensor_wait_ns)
        self.hold_steps = int(sensor_hold_steps)
        self.window = self.hold_steps + 2  # how far past the last measurement a sensor step may jump
        self.max_gap = max(1, self.hold_steps)  # missed controller steps tolerated without a restart
        self.nbr_timeout = int(neighbour_timeout_steps)
        self.parity = float(weight_parity)
        if reentry not in ("wait", "retime"):
            raise ValueError(f"reentry must be 'wait' or 'retime', got {reentry!r}")
        self.reentry = reentry
        self.ref_delay_steps = 0  # the reference runs this many steps behind the schedule (re-entry)
        self.viol_since = -1  # step the current barrier violation began
        self.receiver = None
        self.fec = None
        if self.neighbours and ctrl.learn:
            self.receiver = WeightReceiver(self.neighbours, ctrl.W.shape, catalog=catalog,
                                           on_array=self._on_array, secoc=secoc)
            self.receiver.on_outcome = self._on_outcome
            if self.parity > 0:
                self.fec = ErasureDecoder(catalog, self.neighbours, self.receiver.feed)
        self.acc = None
        if knowledge_window is not None and ctrl.learn:
            self.acc = KnowledgeAccumulator(knowledge_window[0], knowledge_window[1], ctrl.W.shape)
        self.sync_step = -1
        self.meas_step = -1
        self.done_step = -1
        self.pose = (0.0, 0.0, 0.0)
        self.vel = (0.0, 0.0)
        self.u = (0.0, 0.0)
        self.counts = {k: 0 for k in COUNT_KEYS}
        self.z_max = np.zeros(4)  # max |z|/l_e over every controller step, the ones that reached a barrier included
        self.violating = False
        # fault handling state
        self.ctrl_step = -1  # last step the controller itself was stepped
        self.sensor_timeout = False  # commanding 0 V for want of a measurement
        self.nbr_seen: dict[int, int] = {}  # neighbour -> step of its last accepted array
        self.nbr_dropped: set[int] = set()
        self.nbr_check = 2**62  # next step at which a neighbour can have timed out
        self.events: list[tuple[int, str, str]] = []  # (step, text, level)
        # weight-exchange events for the trace (records.sampler.ExchangeLog), up to MAX_WEIGHT_LOG each:
        self.weight_sent: list[tuple] = []  # (step, seq, format, frames incl. parity, parity frames, truncated)
        self.weight_recv: list[tuple] = []  # (step, sender, seq, frames, outcome: "accepted", "refused" or a reject reason)

    # -- receive --------------------------------------------------------------------
    def interested(self) -> set[int]:
        return {self.sync_id, self.sensor_id, *self.weight_ids}

    def on_message(self, msg: can.Message) -> None:
        """Handle one received frame (never raises for bad frames: they are counted)."""
        fid = msg.arbitration_id
        if fid == self.sync_id:
            fr = self.cat.decode(msg)
            if fr is None:
                return
            if self.secoc is not None and not self.secoc.verify_frame(fid, msg.data, 4, len(msg.data)):
                self.cat.rejects.add("bad_mac")  # a forged SYNC: dropped before it counts for anything
                return
            k = int(fr.fields["step"])
            self.sync_step = k
            if k > self.done_step:
                if self.meas_step == k:  # the sensor frame came first
                    self.compute(k)
                elif self.timer is not None and k - self.done_step <= self.window:
                    self.timer(self.wait_ns, k)
        elif fid == self.sensor_id:
            fr = self.cat.decode(msg)
            if fr is None:
                return
            if self.secoc is not None and not self.secoc.verify_frame(fid, msg.data, 32, len(msg.data)):
                self.cat.rejects.add("bad_mac")  # a forged sensor frame: the genuine one is still taken
                return
            f = fr.fields
            s = int(f["step"])
            if s <= self.meas_step:
                self.counts["stale_sensor_frames"] += 1
                return
            if s != self.sync_step and s - self.meas_step > self.window:
                self.counts["implausible_sensor_frames"] += 1
                return
            self.pose = (f["x"], f["y"], f["theta"])
            self.vel = (f["v"], f["omega"])
            self.meas_step = s
            if s > self.done_step:
                if s > self.sync_step:  # SYNC(s) lost or late: the sensor frame carries the step
                    self.sync_step = s
                self.compute(s)
        elif fid in self.weight_ids:
            if self.receiver is not None:
                if self.fec is not None:
                    self.fec.feed(self.weight_ids[fid], msg)
                else:
                    self.receiver.feed(msg)
        else:
            if self.cat.kind_of(fid) is None:
                self.cat.rejects.add("unknown_id")
            else:
                self.counts["ignored_frames"] += 1

    def on_sensor_deadline(self, k: int) -> None:
        """The sensor frame of step k has not come in time: hold the last measurement or stop."""
        if self.done_step >= k or self.sync_step != k:
            return  # answered already, or a newer SYNC superseded it
        age = k - self.meas_step
        if self.meas_step >= 0 and age <= self.hold_steps:
            self.counts["sensor_holds"] += 1
            self.compute(k)
        else:
            self.counts["sensor_timeout_steps"] += 1
            if not self.sensor_timeout:
                self.sensor_timeout = True
                self._event(k, f"no sensor frame for {age} steps: commanding 0 V", "WARN")
            self._act(k, 0.0, 0.0)

    def _on_outcome(self, sender: int, seq: int, frames: int, outcome: str) -> None:
        """The receiver decided on an array (before `_on_array` for a verified one): log it."""
        if len(self.weight_recv) < MAX_WEIGHT_LOG:
            self.weight_recv.append((max(self.sync_step, self.done_step), sender, seq, frames, outcome))
        else:
            self.counts["weight_log_dropped"] += 1

    def _on_array(self, sender: int, seq: int, W: np.ndarray) -> None:
        try:
            self.ctrl.set_neighbour(sender, W)  # refuses non-neighbours, wrong shapes, non-finite values
        except (KeyError, ValueError):
            self.counts["weight_arrays_refused"] += 1
            log = self.weight_recv
            if log and log[-1][1:3] == (sender, seq):
                log[-1] = (*log[-1][:4], "refused")
            return
        self.counts["weight_arrays_accepted"] += 1
        self.nbr_seen[sender] = self.done_step
        if self.nbr_timeout and self.done_step + self.nbr_timeout + 1 < self.nbr_check:
            self.nbr_check = self.done_step + self.nbr_timeout + 1
        if sender in self.nbr_dropped:
            self.nbr_dropped.discard(sender)
            self.counts["neighbour_rejoins"] += 1
            self._event(self.done_step, f"neighbour robot {sender + 1} rejoins the consensus", "INFO")

    # -- act ------------------------------------------------------------------------------
    def compute(self, k: int) -> None:
        c = self.ctrl
        if k - self.ctrl_step > self.max_gap + 1 or self.sensor_timeout:  # (rare: keeps the usual step lean)
            self._irregular(k)
        d = self.ref_delay_steps
        try:
            uR, uL = c.step((k - d) * self.dt if d else k * self.dt, self.pose, self.vel)
        except BarrierViolation as exc:
            uR, uL = self._violation(k, exc)
            # tel's ratios are this step's errors up to the one at its barrier (>= 1), NaN past it
            # (not computed): fmax keeps the others' maxima
            np.fmax(self.z_max, c.tel[TEL_RATIO], out=self.z_max)
        else:
            if self.violating:
                self.violating = False
                self._event(k, "errors back inside the barriers: control resumes", "INFO")
            np.maximum(self.z_max, c.tel[TEL_RATIO], out=self.z_max)
        self.ctrl_step = k
        if not (math.isfinite(uR) and math.isfinite(uL)):
            uR, uL = 0.0, 0.0
        lim = self.u_limit
        if abs(uR) > lim or abs(uL) > lim:
            self.counts["saturated_commands"] += 1
            uR = min(max(uR, -lim), lim)
            uL = min(max(uL, -lim), lim)
        self._act(k, uR, uL)

    def _irregular(self, k: int) -> None:
        if self.ctrl_step >= 0 and k - self.ctrl_step - 1 > self.max_gap:
            self._restart(k)
        if self.sensor_timeout and self.meas_step == k:
            self.sensor_timeout = False
            self._event(k, "sensor frames back: control resumes", "INFO")

    def _violation(self, k: int, exc: Exception) -> tuple[float, float]:
        """The BLF laws are undefined beyond a barrier: 0 V until the error is back inside (or re-entry)."""
        self.counts["barrier_violations"] += 1
        if not self.violating:
            self._event(k, f"barrier violation ({exc}): commanding 0 V", "ERROR")
            self.viol_since = k
        self.violating = True
        if self.reentry == "retime":
            stride = period_steps(0.1, self.dt)
            if (k - self.viol_since) % stride == stride - 1 and self._retime(k, k - self.viol_since):
                self._reset_filter()
        return 0.0, 0.0

    def _chained(self) -> tuple[tuple[float, float, float], tuple[float, float]]:
        """Chained state x = (theta, x c + y s, x s - y c) and velocity xi = (omega, v - x3 omega) measured."""
        x, y, th = self.pose
        v, w = self.vel
        c, s = math.cos(th), math.sin(th)
        x3 = x * s - y * c
        return (th, x * c + y * s, x3), (w, v - x3 * w)

    def _reset_filter(self) -> None:
        c = self.ctrl
        _, xi = self._chained()
        c.xi_prev[0], c.xi_prev[1] = xi  # the next backward difference starts from this measurement
        c.varrho[:] = 0.0

    def _restart(self, k: int) -> None:
        """The controller missed steps: restart the velocity difference, make the next exchange a key-frame."""
        self._reset_filter()
        self.counts["filter_restarts"] += 1
        gap = k - self.ctrl_step - 1
        if self.sender is not None and gap > max(self.nbr_timeout, self.period):
            self.sender.force_keyframe()  # a long outage: whatever the receivers hold, start afresh
        self._event(k, f"controller restarts after {gap} missed steps", "WARN")
        if self.reentry == "retime":
            self._retime(k, gap)

    def _retime(self, k: int, gap: int) -> bool:
        """Delay the reference so that the (stopped) robot starts as deep inside its barriers as it can."""
        from wmr_cosim.controller.kinematics import initial_error_ratios

        c = self.ctrl
        x0, xi0 = self._chained()

        def worst(delay: int) -> float:
            r = initial_error_ratios(c.p, c.traj, x0, xi0, (k - delay) * self.dt)
            return float(np.max(r)) if np.all(np.isfinite(r)) else math.inf

        now = self.ref_delay_steps
        w_now = worst(now)
        stride = period_steps(0.01, self.dt)
        # search at most the last 10 s of the gap (plus 2 s): a robot stopped for long would otherwise
        # make every retry scan its whole outage (O(outage) evaluations every 0.1 s)
        horizon = min(gap, steps(10.0, self.dt)) + steps(2.0, self.dt)
        best, best_d = w_now, now
        for d in range(now + stride, min(now + horizon, k) + 1, stride):
            w = worst(d)
            if w < best:
                best, best_d = w, d
        if best_d != now and best < 0.9 and best < w_now - 0.05:
            self.ref_delay_steps = best_d
            self._event(k, f"re-entry: reference delayed by {best_d * self.dt:.3f} s "
                           f"(max |z|/l_e {best:.2f} instead of {w_now:.2f})", "INFO")
            return True
        if w_now >= 1.0 and best >= 0.9:
            self._event(k, "re-entry: no reference delay puts the robot inside its barriers: waiting", "WARN")
        return False

    def _act(self, k: int, uR: float, uL: float) -> None:
        """Send the command of step k and do the step's periodic work (weights, heartbeat, timeouts)."""
        t = k * self.dt
        self.u = (uR, uL)
        self.done_step = k
        msg = self.cat.encode_command(self.index, k, uR, uL)
        if self.secoc is not None:
            self.secoc.sign_command(msg)
        self.send(msg)
        self.counts["commands_sent"] += 1
        if self.acc is not None:
            self.acc.update(t, self.ctrl.W)
        if k >= self.nbr_check:
            self._check_neighbours(k)
        if self.sender is not None and self.period > 0 and k % self.period == self.offset:
            try:
                frames = self.sender.encode(self.ctrl.W)
            except ValueError as exc:  # own weights not finite / beyond float16: nothing goes out
                self.counts["weight_encode_errors"] += 1
                if self.counts["weight_encode_errors"] == 1:
                    self._event(k, f"weights not sent: {exc}", "ERROR")
                frames = []
            if frames and self.parity > 0:
                par = parity_frames(frames, self.parity, self.cat.weight_layout)
                self.counts["parity_frames_sent"] += len(par)
                frames = frames + par
            for m in frames:
                self.send(m)
            if frames:
                self.counts["weight_exchanges"] += 1
                self.counts["weight_frames_sent"] += len(frames)
                st = self.sender.last
                if len(self.weight_sent) < MAX_WEIGHT_LOG:
                    self.weight_sent.append((k, st.seq, st.fmt, len(frames), len(frames) - st.frames, st.truncated))
                else:
                    self.counts["weight_log_dropped"] += 1
        if self.hb_period > 0 and k % self.hb_period == self.offset % self.hb_period:
            rej = sum(self.cat.rejects.as_dict().values())
            state = "fault" if (self.violating or self.sensor_timeout) else "running"
            msg = self.cat.encode_heartbeat(self.index, k, state, rejects=min(rej, 0xFFFF))
            self.send(self.secoc.sign_frame(msg, 8) if self.secoc is not None else msg)

    def _check_neighbours(self, k: int) -> None:
        T = self.nbr_timeout
        nxt = math.inf
        for j in list(self.ctrl.nbr):
            seen = self.nbr_seen.get(j, k)
            if k - seen > T:
                self.ctrl.drop_neighbour(j)
                self.nbr_dropped.add(j)
                self.counts["neighbour_drops"] += 1
                self._event(k, f"neighbour robot {j + 1} dropped from the consensus "
                               f"(no verified weights for {(k - seen) * self.dt:.2f} s)", "WARN")
            else:
                nxt = min(nxt, seen + T + 1)
        self.nbr_check = int(nxt) if nxt < math.inf else 2**62

    def _event(self, k: int, text: str, level: str) -> None:
        if len(self.events) < MAX_EVENTS:
            self.events.append((int(k), text, level))
        else:
            self.counts["events_dropped"] += 1

    def rejects(self) -> dict[str, int]:
        out = dict(self.cat.rejects.as_dict())
        if self.receiver is not None:
            for key, n in self.receiver.rejects.as_dict().items():
                out[f"weight_{key}"] = n
        return {k: v for k, v in out.items() if v}

    # -- checkpoints ------------------------------------------------------------------------
    def state(self) -> dict:
        """Everything of the node that evolves (numpy arrays, bytes and plain values; no pickle)."""
        c = self.ctrl
        st = {
            "ctrl": c.state_arrays(), "tel": c.tel.copy(),
            "nbr_order": list(c.nbr), "nbr": {str(j): W.copy() for j, W in c.nbr.items()},
            "steps": [self.sync_step, self.meas_step, self.done_step, self.ctrl_step, self.nbr_check,
                      self.ref_delay_steps],
            "pose": np.array(self.pose + self.vel + self.u, dtype=float),
            "counts": dict(self.counts), "z_max": self.z_max.copy(),
            "flags": [bool(self.violating), bool(self.sensor_timeout), int(self.viol_since)],
            "nbr_seen": {str(j): s for j, s in self.nbr_seen.items()}, "nbr_dropped": sorted(self.nbr_dropped),
            "events": [list(e) for e in self.events], "cat_rejects": dict(self.cat.rejects.counts),
            "weight_sent": [list(e) for e in self.weight_sent], "weight_recv": [list(e) for e in self.weight_recv],
        }
        if c._fast is not None:
            st["kernel"] = {"ref": c._fast.ref.copy(), "gbuf": c._fast.gbuf.copy()}
        if self.acc is not None:
            st["acc"] = {"sum": self.acc.sum.copy(), "count": self.acc.count}
        if self.sender is not None:
            st["sender"] = self.sender.state()
        if self.receiver is not None:
            st["receiver"] = self.receiver.state()
        if self.fec is not None:
            st["fec"] = self.fec.state()
        return st

    def load_state(self, st: dict) -> None:
        c = self.ctrl
        c.load_state_arrays(st["ctrl"])
        c.tel[:] = st["tel"]
        c.nbr.clear()
        for j in st["nbr_order"]:  # insertion order: the consensus sum adds in this order
            c.nbr[int(j)] = np.array(st["nbr"][str(j)], dtype=float)
        c._recompute_neighbour_sum()
        (self.sync_step, self.meas_step, self.done_step, self.ctrl_step, self.nbr_check,
         self.ref_delay_steps) = (int(v) for v in st["steps"])
        p = [float(v) for v in st["pose"]]
        self.pose, self.vel, self.u = tuple(p[0:3]), tuple(p[3:5]), tuple(p[5:7])
        self.counts.update({k: int(v) for k, v in st["counts"].items()})
        self.z_max[:] = st["z_max"]
        self.violating, self.sensor_timeout = bool(st["flags"][0]), bool(st["flags"][1])
        self.viol_since = int(st["flags"][2])
        self.nbr_seen = {int(j): int(s) for j, s in st["nbr_seen"].items()}
        self.nbr_dropped = {int(j) for j in st["nbr_dropped"]}
        self.events = [(int(k), str(t), str(lv)) for k, t, lv in st["events"]]
        self.weight_sent = [(int(k), int(q), str(f), int(n), int(p), bool(tr))
                            for k, q, f, n, p, tr in st.get("weight_sent", ())]
        self.weight_recv = [(int(k), int(j), int(q), int(n), str(o)) for k, j, q, n, o in st.get("weight_recv", ())]
        self.cat.rejects.counts = {k: int(v) for k, v in st["cat_rejects"].items()}
        if "kernel" in st and c._fast is not None:
            c._fast.ref[:] = st["kernel"]["ref"]
            c._fast.gbuf[:] = st["kernel"]["gbuf"]
        if self.acc is not None:
            self.acc.sum[:] = st["acc"]["sum"]
            self.acc.count = int(st["acc"]["count"])
        if self.sender is not None:
            self.sender.load_state(st["sender"])
        if self.receiver is not None:
            self.receiver.load_state(st["receiver"])
        if self.fec is not None:
            self.fec.load_state(st["fec"])


# The port of a process's nodes on one bus is the real-time one (`cosim.hil.controller.NodePort`):
# the same class, so the former engine dispatched frames exactly as the controller processes do.
from wmr_cosim.cosim.hil.controller import NodePort  # noqa: E402,F401
