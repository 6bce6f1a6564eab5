"""The wall clock of the real-time plant side (`cosim.hil.engine.Engine`), and what real-time loops share.

A clock does the part of a step that depends on time and transport:

    begin_step(k)   before the step's frames go out
    exchange(k)     SYNC(k) + sensor frames out; frames carried until the step's commands
                    are in (every frame for the plant side into the compiled bridge, `PlantBridge.accept`)
    end_step(k)     after the plants' doStep
    start(engine) / finish(engine)   around a run; status() for the progress line;

(The lockstep clock is compiled into the step itself: `cosim.step.chunk`.)

**WallClock** (real time, HIL). Steps start on the grid t0 + k dt (`time.perf_counter`;
nothing drifts). The plant side sends SYNC(k) and the sensor frames on a real python-can
bus and collects commands until t_k + dt - margin (`deadline_margin`). A step that
starts more than dt/2 late (the host stalled the process: on 2-core VMs a spinning
process alone loses 1-10 ms several times a second) re-anchors the grid at its actual
start instead of running a burst of back-to-back steps whose deadlines have passed: the
simulated plant pauses with the host, the control loop sees no gap. Such slips are
counted and their time reported; the jitter of the late step is still measured against
the grid it missed. Waits serve received frames until 0.3 ms before the step start,
then busy-wait. Garbage collection is off in the loop (setup objects frozen; a young
collection in slack time at most every 0.5 s). Frames seen are also fed to the
compiled bus model (`cosim.step.busmodel.ModelledBus`) for the modelled load and latency.
"""
from __future__ import annotations

import time
from typing import Callable

import can
import numpy as np
from wmr_cosim.bus.catalog import HB_STATES
from wmr_cosim.bus.secoc import PDU_BYTES

from wmr_cosim.timebase import period_steps

from ..assembly import System, make_scheduler
from .handshake import VERSION as HELLO_VERSION, ScenarioMismatch, handshake_digest, mismatch_text
from .rtloop import (AutoGC, BusLost, ControllersMissing, QuietGC, _one_line, _s, deadline_margin,  # noqa: F401
                     loop_gc, percentiles, selectable, tcp_nodelay)

__all__ = ["WallClock", "QuietGC", "AutoGC", "loop_gc", "deadline_margin", "percentiles", "selectable", "tcp_nodelay",
           "ControllersMissing", "BusLost", "SPIN_S", "SLIP_AFTER", "HELLO_EVERY_S"]

SPIN_S = 3e-4  # the last 0.3 ms before a step start is busy-waited (sleep/select wake-up is coarser)
SLIP_AFTER = 0.5  # a step starting later than this fraction of dt re-anchors the schedule
POLL_S = 5e-5  # sleep between polls of a bus that cannot be waited on (see `selectable`)
JITTER_EDGES_US = (0, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000)  # metrics.json jitter_histogram
HELLO_EVERY_S = 0.25  # the plant side's HELLO while it waits for the controllers (and at once after each new one)
_HB_STATE_NAMES = {v: k for k, v in HB_STATES.items()}
_AUTHORITY_KEYS = ("conflicting_commands", "conflict_steps", "conflict_reaction", "implausible_commands",
                   "command_u_max_V", "auth")  # PlantBridge.report(): command authority, authenticated frames


class WallClock:
    """The plant side paced to the wall clock over a real python-can bus (module docstring).

    `check()` (optional) is called every `check_every_s` in the loop and while waiting for
    the controllers (the all-in-one run raises there when a controller process died)."""

    label = " realtime"

    def __init__(self, system: System, bus: can.BusABC, *, bus_url: str = "",
                 check: Callable[[], None] | None = None, check_every_s: float = 0.25,
                 spin_s: float = SPIN_S, quiet_gc: bool = True):
        s = self.s = system
        self.spin_s = float(spin_s)
        self.quiet_gc = quiet_gc
        self.bus = bus
        self.bus_url = bus_url
        self.check = check
        self.dt = dt = s.sc.run.dt
        R = s.sc.n_robots
        n = s.sc.run.n_steps
        self.margin = deadline_margin(dt)
        self.slip_after = SLIP_AFTER * dt
        self.check_steps = period_steps(check_every_s, dt)
        cat = s.cat
        self.own_ids = {}  # every frame ID a robot's controller sends -> robot
        for r in range(R):
            for kind in ("command", "weight", "heartbeat"):
                self.own_ids[cat.frame_id(kind, r)] = r
        self._kind_of = cat.kind_of
        # the start-up handshake (cosim/hil/handshake.py): robot -> HELLO ID, and this side's HELLO fields
        self._hello_ids = {cat.frame_id("hello", r): r for r in range(R)}
        self.hello = {"version": HELLO_VERSION, "n_robots": R, "dt": dt, "hash": handshake_digest(s.sc)}
        self.hello_ok = np.zeros(R, dtype=bool)  # the controller announced this scenario (its HELLO)
        self.hb_ready = np.zeros(R, dtype=bool)  # ... and is ready: a valid "ready" heartbeat (after its warm-up)
        self.t_hello = np.full(R, np.nan)  # s into `wait_for_controllers`: each controller's first HELLO,
        self.t_ready = np.full(R, np.nan)  # and its first "ready" heartbeat
        self._t_wait = None  # time.monotonic() when the wait began
        self.end_sent: str | None = None  # the END frame's reason, once sent (`send_end`)
        self._secoc = s.bridge.secoc  # authentication: this run's session (a random nonce; bus.secoc)
        self.hello_bad_mac = 0  # HELLOs without a valid MAC (ignored)
        self.hb_bad_mac = np.zeros(R, dtype=np.int64)  # heartbeats with a bad MAC (ignored)
        self._can_block = selectable(bus)
        self._pending_log: list[can.Message] = []
        # statistics
        self.jitter = np.zeros(n)  # s, actual - scheduled step start
        self.misses_at = np.zeros((R, n), dtype=np.int32)  # each robot's deadline misses after step k
        self.cmd_latency = np.full((R, n), np.nan)  # s, SYNC sent -> own command received
        self.overruns = 0
        self.max_lag_steps = 0
        self.slips = 0
        self.slipped_s = 0.0
        self.frames_seen: dict[str, int] = {}
        self.weight_frames = np.zeros(R, dtype=np.int64)
        self.weight_exchanges = np.zeros(R, dtype=np.int64)  # seq changes seen per sender
        self._weight_seq = [-1] * R
        self.hb_seen = np.zeros(R, dtype=np.int64)
        self.hb_faults = np.zeros(R, dtype=np.int64)
        self.hb_state: list[str | None] = [None] * R
        self.seen = np.zeros(R, dtype=bool)
        self.loop_wall_s = 0.0
        self.gc: QuietGC | AutoGC | None = None
        self.t0 = 0.0
        self._t_begin = 0.0
        self._t_k = 0.0
        self._t_step = 0.0
        self.steps_done = 0

    # -- receive path ------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> None:
        """Every frame the plant side receives (commands, weights, heartbeats, anything).

        Anything a bus can carry is counted before use; nothing raises. The log gets the time
        this side received the frame (its own clock, as a CAN interface stamps what it receives),
        never the sender's: a node may put any value there (inf, nan, 1e300)."""
        fid = msg.arbitration_id
        if len(msg.data) > 64:
            self.s.cat.rejects.add("oversize")  # longer than any CAN FD frame: counted, never used
            return
        msg.timestamp = time.time()
        self._pending_log.append(msg)
        kind = self._kind_of(fid)
        kname = kind[0] if kind is not None else "other"
        self.frames_seen[kname] = self.frames_seen.get(kname, 0) + 1
        self.s.sched.enqueue(fid, len(msg.data), None, None)
        r = self.own_ids.get(fid)
        if r is not None:
            self.seen[r] = True
        if kname in ("weight", "heartbeat") and r is None:
            self.s.cat.rejects.add("not_a_robot_of_the_scenario")
            return
        if kname == "hello":  # start-up only (`wait_for_controllers`); during the steps: counted, not used
            return
        if kname == "weight":
            self.weight_frames[r] += 1
            fr = self.s.cat.decode(msg)
            if fr is not None and fr.fields["seq"] != self._weight_seq[r]:
                self._weight_seq[r] = fr.fields["seq"]
                self.weight_exchanges[r] += 1
            return
        if kname == "heartbeat":
            fr = self.s.cat.decode(msg)
            if fr is not None and not self.s.bridge.frame_ok(msg, PDU_BYTES["heartbeat"]):
                self.hb_bad_mac[r] += 1  # forged: counted, not used
                return
            if fr is not None:
                self.hb_seen[r] += 1
                st = _HB_STATE_NAMES.get(int(fr.fields["state"]), "?")
                self.hb_state[r] = st
                if st == "fault":
                    self.hb_faults[r] += 1
                elif st in ("ready", "running") and not self.hb_ready[r]:
                    self.hb_ready[r] = True
                    if self._t_wait is not None:
                        self.t_ready[r] = time.monotonic() - self._t_wait
            return
        bridge = self.s.bridge
        r = bridge.accept(msg)
        if r >= 0 and bridge.last_cmd_step[r] == bridge.k:
            self.cmd_latency[r, bridge.k] = time.perf_counter() - self._t_step

    def _lost(self, exc: BaseException) -> BusLost:
        k = self.steps_done
        where = self.bus_url or "the bus"
        if not self._t_begin:
            return BusLost(f"lost the bus {where} before the run: {_one_line(exc)}")
        return BusLost(f"lost the bus {where} at t = {k * self.dt:.3f} s (step {k} of {self.s.sc.run.n_steps}): "
                       f"{_one_line(exc)}", steps=k)

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        try:
            self.bus.send(msg)
        except Exception as exc:  # noqa: BLE001 - the relay went away (WebsocketClosed, OSError, CanError)
            raise self._lost(exc) from None
        self._pending_log.append(msg)
        kind = self._kind_of(msg.arbitration_id)
        kname = kind[0] if kind is not None else "other"
        self.frames_seen[kname] = self.frames_seen.get(kname, 0) + 1
        self.s.sched.enqueue(msg.arbitration_id, len(msg.data), None, None)

    def _recv_until(self, t_until: float) -> can.Message | None:
        """The next frame, or None once the perf_counter passes t_until (see `selectable`)."""
        recv, pc = self.bus.recv, time.perf_counter
        try:
            if self._can_block:
                rem = t_until - pc()
                return recv(rem if rem > 0 else 0.0)
            msg = recv(0.0)
        except Exception as exc:  # noqa: BLE001 - the relay went away (WebsocketClosed, OSError, CanError)
            raise self._lost(exc) from None
        while True:
            if msg is not None:
                return msg
            rem = t_until - pc()
            if rem <= 0:
                return None
            time.sleep(POLL_S if rem > POLL_S else rem)
            try:
                msg = recv(0.0)
            except Exception as exc:  # noqa: BLE001
                raise self._lost(exc) from None

    def _drain_now(self) -> None:
        recv, on = self.bus.recv, self.on_frame
        try:
            msg = recv(0.0)
            while msg is not None:
                on(msg)
                msg = recv(0.0)
        except BusLost:
            raise
        except Exception as exc:  # noqa: BLE001 - the relay went away
            raise self._lost(exc) from None

    def _serve_until(self, t_until: float) -> None:
        get, on, pc = self._recv_until, self.on_frame, time.perf_counter
        while pc() < t_until:
            msg = get(t_until)
            if msg is not None:
                on(msg)

    def _wait_until(self, t_target: float) -> None:
        """Serve received frames until t_target - spin_s, then busy-wait to t_target."""
        self._serve_until(t_target - self.spin_s)
        pc = time.perf_counter
        while pc() < t_target:
            pass

    # -- start -------------------------------------------------------------------------------
    def send_hello(self) -> None:
        h = self.hello
        msg = self.s.cat.encode_hello(None, h["n_robots"], h["dt"], h["hash"], version=h["version"])
        self._send(self._secoc.sign_hello(msg) if self._secoc is not None else msg)  # with this run's nonce

    def send_end(self, reason: str) -> None:
        """The END frame (`cosim.hil.endframe`): the run is over, every controller exits. Sent once
        (later calls do nothing); logged like every frame this side sends."""
        if self.end_sent is not None:
            return
        from .endframe import EndCodec

        self.end_sent = reason
        self._send(EndCodec(self.s.cat, self.hello["hash"], self._secoc).encode(self.steps_done, reason))
        self._flush_log()

    def on_hello(self, msg: can.Message) -> None:
        """A controller's HELLO (start-up handshake, cosim/hil/handshake.py): the same scenario digest, or
        `ScenarioMismatch` after this side's HELLO has gone out once more (the controller stops too)."""
        r = self._hello_ids[msg.arbitration_id]
        msg.timestamp = time.time()  # (this side's clock: `on_frame`)
        self._pending_log.append(msg)
        self.seen[r] = True
        fr = self.s.cat.decode(msg)
        if fr is None:
            return  # counted as a reject; the controller's next HELLO may do
        if self._secoc is not None and self._secoc.verify_hello(msg.arbitration_id, msg.data) is None:
            self.hello_bad_mac += 1  # not from a key holder: counted, ignored (never a mismatch)
            if self.hello_bad_mac == 1:
                self.s.bridge.event(0.0, f"HELLO of {self.s.sc.robots[r].name}'s controller with a bad MAC: "
                                         "ignored", "WARN")
            return
        f = fr.fields
        if int(f["version"]) != self.hello["version"] or int(f["hash"]) != self.hello["hash"]:
            self.send_hello()
            self._flush_log()
            raise ScenarioMismatch(mismatch_text(f"{self.s.sc.robots[r].name}'s controller", f, "this plant side",
                                                 self.hello))
        if not self.hello_ok[r]:
            self.hello_ok[r] = True
            if self._t_wait is not None:
                self.t_hello[r] = time.monotonic() - self._t_wait
            self.send_hello()  # the controller that just announced itself sees this side's HELLO

    def wait_for_controllers(self, timeout: float) -> float:
        """Block until every robot's controller has sent its HELLO with this scenario's digest (the
        start-up handshake) and is ready (a valid "ready" heartbeat: a controller announces
        itself before its warm-up and sends heartbeats after it); returns the seconds waited.
        This side's HELLO goes out every `HELLO_EVERY_S` and at once after each controller's first.

        Raises `ControllersMissing` (one line naming the robots: absent, or announced but not
        ready) after `timeout` s, and `ScenarioMismatch` (one line) at a controller's HELLO with
        another digest."""
        t_start = self._t_wait = time.monotonic()
        get, on = self._recv_until, self.on_frame
        next_check = next_hello = t_start
        s = self.s
        hello_ids = self._hello_ids
        while not (self.hello_ok & self.hb_ready).all():
            now = time.monotonic()
            if now - t_start > timeout:
                missing = [s.sc.robots[r].name + (" (announced itself, not ready yet: still warming up?)"
                                                  if self.hello_ok[r] else
                                                  " (frames, but no HELLO)" if self.seen[r] else "")
                           for r in range(len(self.seen)) if not (self.hello_ok[r] and self.hb_ready[r])]
                where = self.bus_url or "the bus"
                raise ControllersMissing(
                    f"no controller for {', '.join(missing)} on {where} within {timeout:g} s "
                    f"(start each with: wmr-cosim controller --scenario S --robot K --bus {where})")
            if now >= next_hello:
                self.send_hello()
                next_hello = now + HELLO_EVERY_S
            if self.check is not None and now >= next_check:
                self.check()
                next_check = now + 0.2
            msg = get(time.perf_counter() + min(0.05, max(1e-3, timeout - (now - t_start))))
            if msg is not None:
                if msg.arbitration_id in hello_ids and len(msg.data) <= 64:
                    self.on_hello(msg)
                else:
                    on(msg)
        # frames seen while waiting belong to no step: start the statistics clean
        self._flush_log()
        s.sched = make_scheduler(s.sc, s.cat)
        s.sampler.sched = s.sched
        if s.sampler.bus is not None:
            s.sched.observer = s.sampler.bus.on_frame
        self.frames_seen.clear()
        s.bridge.reset_counts()
        self.hb_bad_mac[:] = 0  # "ready" heartbeats a controller signed before it had this run's session
        return time.monotonic() - t_start

    # -- the step -------------------------------------------------------------------------------
    def start(self, engine) -> None:
        self.gc = loop_gc(self.quiet_gc)
        self.t0 = time.perf_counter() + 0.01
        self._t_begin = self.t0  # t0 moves with slips; the wall time does not

    def begin_step(self, k: int) -> None:
        pc = time.perf_counter
        t_k = self.t0 + k * self.dt
        if pc() < t_k:
            self._wait_until(t_k)
        start = self._t_step = pc()
        lag = start - t_k
        self.jitter[k] = lag
        if lag > self.slip_after:
            # too late for this step's commands: slip the grid (the plant pauses with the host)
            # instead of a burst of back-to-back steps on held commands
            steps_behind = int(lag / self.dt)
            if steps_behind > self.max_lag_steps:
                self.max_lag_steps = steps_behind
            self.slips += 1
            self.slipped_s += lag
            self.t0 += lag
            t_k = start
        self._t_k = t_k

    def exchange(self, k: int) -> None:
        s = self.s
        cat, y, send = s.cat, s.y, self._send
        if self._secoc is None:
            send(cat.encode_sync(k))
            for r in range(len(s.plants)):
                send(cat.encode_sensor(r, k, y[r]))
        else:  # the plant side's MACs: the compiled bridge's rule (bus.compiled.secoc)
            sign = s.bridge.sign
            send(sign(cat.encode_sync(k), PDU_BYTES["sync"]))
            for r in range(len(s.plants)):
                send(sign(cat.encode_sensor(r, k, y[r]), PDU_BYTES["sensor"]))
        # collect the commands of step k until the deadline
        deadline = self._t_k + self.dt - self.margin
        last_cmd = s.bridge.last_cmd_step
        get, on, pc = self._recv_until, self.on_frame, time.perf_counter
        R = len(last_cmd)
        while True:
            done = True
            for r in range(R):
                if last_cmd[r] < k:
                    done = False
                    break
            if done:
                break
            if pc() >= deadline:
                self._drain_now()  # what came while this thread was held up was in time
                break
            msg = get(deadline)
            if msg is not None:
                on(msg)

    def end_step(self, k: int) -> None:
        pc = time.perf_counter
        t_next = self._t_k + self.dt
        if t_next - pc() > 2e-4:
            self._flush_log()  # else later: the frames wait in the list, in order
        self.s.sched.advance()
        self.misses_at[:, k] = self.s.bridge.misses
        now = pc()
        if now > t_next:
            self.overruns += 1
        elif t_next - now > 1e-3:
            self.gc.maybe_collect(now)
        self.steps_done = k + 1
        if self.check is not None and k % self.check_steps == 0:
            self.check()

    def finish(self, engine) -> None:
        pc = time.perf_counter
        try:
            if engine.k >= engine.n_steps:
                self.loop_wall_s = pc() - self._t_begin
                # commands answering the last step arrive after it: drain them (counted as stale, logged)
                self._serve_until(pc() + min(0.05, 5 * self.dt))
            self._flush_log()
        finally:
            if self.gc is not None:
                self.gc.__exit__()
            if self.loop_wall_s == 0.0:
                self.loop_wall_s = pc() - self._t_begin

    def status(self) -> str:
        k = self.steps_done
        if not k:
            return ""
        j = self.jitter[:k] * 1e6
        return (f"misses {self.s.bridge.deadline_misses}  jitter p99 {np.percentile(j, 99):6.0f} us  "
                f"overruns {self.overruns}")

    def _flush_log(self) -> None:
        pend = self._pending_log
        if pend:
            logger = self.s.logger
            if logger is not None:
                log = logger.on_message_received
                for m in pend:
                    log(m)
            pend.clear()

    def quiesce(self) -> None:
        raise NotImplementedError("real-time runs have no checkpoints")

    def state(self) -> dict:
        raise NotImplementedError("real-time runs have no checkpoints")

    def load_state(self, st: dict) -> None:
        raise NotImplementedError("real-time runs have no checkpoints")

    # -- the "realtime" section of metrics.json, the recording's /bus/realtime series ---------------
    def jitter_histogram(self) -> dict:
        """Step-start jitter counts per bin [us] (`JITTER_EDGES_US`; the last bin is open)."""
        j = self.jitter[:self.steps_done] * 1e6
        counts, _ = np.histogram(j, bins=np.asarray(JITTER_EDGES_US + (np.inf,)))
        return {"edges_us": list(JITTER_EDGES_US), "counts": counts.astype(int).tolist()}

    def transport(self) -> dict:
        """The bus handle's own counters where it has them (bus.shm: frames lost, refused, peers lost)."""
        return {key: int(getattr(self.bus, key)) for key in ("frames_lost", "refused", "peers_lost")
                if isinstance(getattr(self.bus, key, None), int)}

    def rrd_series(self) -> dict:
        """`write_rrd` extra_scalars: jitter per step [us] and each robot's deadline misses so far
        (/extra/realtime_jitter_us, /extra/realtime_deadline_misses: the "extra series" view)."""
        k = self.steps_done
        if not k:
            return {}
        t = np.arange(k) * self.dt
        names = [rb.name for rb in self.s.sc.robots]
        return {"realtime_jitter_us": (t, self.jitter[:k] * 1e6, "step start jitter [us]"),
                "realtime_deadline_misses": (t, self.misses_at[:, :k].T.astype(float), names)}

    def report(self, controllers: dict[int, dict]) -> dict:
        s = self.s
        sc, k, R = s.sc, self.steps_done, s.sc.n_robots
        b = s.bridge
        steps = max(1, k)
        lat = {}
        for r, rb in enumerate(sc.robots):
            a = self.cmd_latency[r, :k]
            lat[rb.name] = percentiles(a[np.isfinite(a)] * 1e6)
        names = [rb.name for rb in sc.robots]
        rt = {
            "bus_url": self.bus_url,
            "dt_s": self.dt,
            "steps": k,
            "loop_wall_s": self.loop_wall_s,
            "rtf": k * self.dt / self.loop_wall_s if self.loop_wall_s > 0 else None,
            "jitter_us": percentiles(self.jitter[:k] * 1e6),
            "jitter_histogram": self.jitter_histogram(),
            "deadline_margin_us": self.margin * 1e6,
            "spin_us": self.spin_s * 1e6,
            "gc": "quiet" if self.quiet_gc else "auto",
            "deadline_misses": b.deadline_misses,
            "deadline_miss_fraction": b.deadline_misses / (steps * R),
            "deadline_misses_by_robot": {n: int(b.misses[r]) for r, n in enumerate(names)},
            "deadline_miss_fraction_by_robot": {n: int(b.misses[r]) / steps for r, n in enumerate(names)},
            "transport": self.transport(),
            "stale_commands": b.stale_commands,
            "duplicate_commands": b.duplicate_commands,
            "future_commands": b.future_commands,
            "foreign_commands": int(b.foreign_commands),
            "command_timeout_s": b.timeout_steps * self.dt,
            "safe_stops": int(b.safe_stops),
            "zero_voltage_steps": int(b.zero_voltage_steps),
            "overruns": int(self.overruns),
            "slips": int(self.slips),
            "slipped_s": self.slipped_s,
            "slip_after_us": self.slip_after * 1e6,
            "max_lag_steps": int(self.max_lag_steps),
            "command_latency_us": lat,
            "weight_frames_seen_by_robot": {n: int(self.weight_frames[r]) for r, n in enumerate(names)},
            "weight_exchanges_seen_by_robot": {n: int(self.weight_exchanges[r]) for r, n in enumerate(names)},
            "heartbeats_by_robot": {n: int(self.hb_seen[r]) for r, n in enumerate(names)},
            "heartbeat_faults_by_robot": {n: int(self.hb_faults[r]) for r, n in enumerate(names)},
            **({"heartbeat_bad_mac_by_robot": {n: int(self.hb_bad_mac[r]) for r, n in enumerate(names)},
                "hello_bad_mac": int(self.hello_bad_mac)} if self._secoc is not None else {}),
            "heartbeat_last_state_by_robot": {n: self.hb_state[r] for r, n in enumerate(names)},
            # seconds into the wait for the controllers: each one's HELLO (before its warm-up) and "ready"
            "controller_start_s": {n: {"hello": _s(self.t_hello[r]), "ready": _s(self.t_ready[r])}
                                   for r, n in enumerate(names)},
            "end_frame": self.end_sent,
            "gc_collections": self.gc.collections if self.gc is not None else 0,
            "events": [{"t": round(t, 9), "level": lv, "text": text} for t, text, lv in b.events[:1000]],
        }
        rt.update((key, v) for key, v in b.report().items() if key in _AUTHORITY_KEYS)  # only when non-zero / auth
        if controllers:
            rt["controllers"] = {names[r]: cs for r, cs in sorted(controllers.items())}
        return rt

