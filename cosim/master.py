"""Co-simulation master: steps the plant FMUs and bridges their I/O to the CAN bus.

One communication step k (lockstep mode, DESIGN.md "One communication step"):

1. The plant bridge reads each FMU's outputs and queues SYNC(k) and every robot's
   sensor frame at t_k = k dt.
2. The bus model (`bus.timing.BusScheduler`) plays the step's bus time: whenever the
   wire is idle the lowest queued ID wins; each frame is handed to the python-can bus
   when its transmission ends. Nodes react to what they receive during the step: on
   SYNC(k) + their sensor frame they compute and queue their command (and, at their
   exchange period, their weight segments) at that instant. Frames that do not fit in
   the step wait for the next one (bulk weights lose arbitration to SYNC/commands).
   Nodes may also set timers (the sensor-frame deadline): the bus model fires them at
   their bus time within the step, between frames.
3. The bridge takes, per robot, the command frame of step k if it arrived in time
   (only from the robot's own controller ID, only for the current step or the next);
   otherwise it holds the last command (counted as a deadline miss). Without a valid
   command for `[faults] command_timeout` (default 20 ms) it applies 0 V (safe stop,
   an event) until the next valid command.
4. Every FMU does one doStep of dt; observers record.

Fault injection (`cosim.faults.FaultInjector`, the scenario's `[faults]`) is the one
manipulator: it sits where frames enter the bus model (delay, duplication, reordering,
silence, babbling and injected nodes) and where they leave it (loss, bit flips on a
copy). Without injected faults it is not there at all.

Time is an integer count of nanoseconds (no float drift); t = k dt_ns * 1e-9.
Same scenario and seed give bit-identical results, also across a checkpoint and resume
(`state()` / `load_state()`, see `cosim.checkpoint`).
"""
from __future__ import annotations

import heapq
import math
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import can
import numpy as np

from wmr_cosim.bus import open_bus
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.timing import BusScheduler
from wmr_cosim.bus.weights import WeightSender
from wmr_cosim.controller import AdaptiveController, Knowledge
from wmr_cosim.controller.oracle import true_f_scalar
from wmr_cosim.plant_fmus import OUTPUT_NAMES
from wmr_cosim.plant_fmus.fmu import PlantFMU

from .faults import ORIGIN_MASTER, FaultConfig, FaultInjector
from .node import ControllerNode, NodePort
from .scenario import Scenario
from .trace import Trace

# indices into the FMU output vector
_X, _Y, _TH, _V, _W, _WR, _WL, _IR, _IL = range(9)
assert OUTPUT_NAMES == ("x", "y", "theta", "v", "omega", "omega_R", "omega_L", "i_R", "i_L")

MAX_EVENTS = 10_000  # bridge and manipulator events kept (later ones are counted)
FAULT_SERIES = ("lost", "corrupted", "delayed", "duplicated", "reordered", "silenced", "babble", "injected",
                "deadline_misses", "zero_voltage_steps", "sensor_holds", "sensor_timeout_steps",
                "weight_rejects", "neighbour_drops")


@dataclass
class BridgeCounters:
    deadline_misses: int = 0  # steps a robot had no command for the current step in time
    stale_commands: int = 0  # command frames for an older step
    foreign_commands: int = 0  # command frames whose ID is not a robot of this scenario
    commands_applied: int = 0
    rejected_frames: dict = field(default_factory=dict)
    duplicate_commands: int = 0  # a second command for a step already applied
    future_commands: int = 0  # command frames for a step beyond the next (a corrupted step number)
    offline_commands: int = 0  # commands for a robot whose plant side is off the bus
    safe_stops: int = 0  # times the watchdog switched a robot to 0 V
    zero_voltage_steps: int = 0  # robot-steps at 0 V by the watchdog


class _TimedScheduler(BusScheduler):
    """`BusScheduler` plus timers: (t_ns, nodes, step) fired at their bus time, between frames.

    `advance` is the parent's, step for step (a test checks identical deliveries), with one
    addition: whenever the wire is idle and about to arbitrate at time `now`, every timer
    due by `now` fires first (its callback may queue frames), and an idle wire waits for
    the next timer as for the next queued frame. Timers of several nodes for the same time
    and step share one entry (a bit mask of nodes): every node receives SYNC at the same
    instant, so their sensor deadlines coincide.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._timers: list = []  # heap of [t_ns, seqno, node mask, step, pending]
        self._tseq = 0
        self._tlast: list | None = None
        self.on_timer = None  # on_timer(t_ns, node mask, step)

    def add_timer(self, t_ns: int, node: int, step: int) -> None:
        last = self._tlast
        if last is not None and last[4] and last[0] == t_ns and last[3] == step:
            last[2] |= 1 << node
            return
        self._tseq += 1
        self._tlast = entry = [t_ns, self._tseq, 1 << node, step, True]
        heapq.heappush(self._timers, entry)

    def _fire(self, now: int) -> None:
        timers = self._timers
        while timers and timers[0][0] <= now:
            entry = heapq.heappop(timers)
            entry[4] = False
            self.on_timer(entry[0], entry[2], entry[3])

    def advance(self, on_delivery=None):
        step = self.step_ns
        t0 = self.k * step
        t_end = t0 + step
        out = []
        ready, future, timers = self._ready, self._future, self._timers
        backlog = len(ready) + len(future)
        if backlog > self.max_backlog:
            self.max_backlog = backlog
        if self._inflight is not None:
            t_done, args = self._inflight
            if t_done <= t_end:
                self._inflight = None
                d = self._record(*args)
                out.append(d)
                if on_delivery is not None:
                    on_delivery(d)
            else:  # a frame longer than a whole step: still on the wire
                self.k += 1
                return out
        now = max(self._bus_free, t0)
        pop, push = heapq.heappop, heapq.heappush
        while now < t_end:
            if timers and timers[0][0] <= now:
                self._fire(now)
            while future and future[0][0] <= now:
                t, sn, fid, nb, item = pop(future)
                push(ready, (fid, sn, t, nb, item))
            if not ready:
                nxt = future[0][0] if future else t_end
                if timers and timers[0][0] < nxt:
                    nxt = timers[0][0]
                if nxt < t_end:
                    now = nxt
                    continue
                break
            fid, sn, t, nb, item = pop(ready)
            dur, bits = self._frame(nb)
            done = now + dur
            args = (item, fid, t, now, done, bits, dur)
            self._bus_free = done
            if done <= t_end:
                d = self._record(*args)
                out.append(d)
                if on_delivery is not None:
                    on_delivery(d)
            else:
                self._inflight = (done, args)
                break
            now = done
        self.k += 1
        return out

    def state(self, encode_item):
        st = super().state(encode_item)
        st["timers"] = [[int(v) for v in t[:4]] for t in self._timers]  # heap order
        st["tseq"] = self._tseq
        st["tlast"] = next((i for i, t in enumerate(self._timers) if t is self._tlast), None)
        return st

    def load_state(self, st, decode_item) -> None:
        super().load_state(st, decode_item)
        self._timers = [[int(t), int(sn), int(mask), int(step), True] for t, sn, mask, step in st["timers"]]
        self._tseq = int(st["tseq"])
        i = st.get("tlast")
        self._tlast = self._timers[i] if i is not None else None


def _steps(seconds: float, dt: float) -> int:
    return int(math.ceil(seconds / dt - 1e-9)) if seconds > 0 else 0


class Cosimulation:
    """Lockstep co-simulation of a scenario: FMUs, in-process controller nodes, modelled bus."""

    def __init__(self, scenario: Scenario, *, fmu_path: str | Path | None = None,
                 knowledge: Knowledge | None = None, log_path: str | Path | None = None,
                 progress: bool = False, backend: str = "numba", log_append: bool = False):
        self.sc = sc = scenario
        run = sc.run
        fc: FaultConfig = getattr(sc, "faults", None) or FaultConfig()
        self.fault_cfg = fc
        self.R = R = sc.n_robots
        self.dt = run.dt
        self.dt_ns = int(round(run.dt * 1e9))
        self.n_steps = run.n_steps
        self.progress = progress
        if fmu_path is None:
            from wmr_cosim.plant_fmus.build import default_fmu
            fmu_path = default_fmu()
        self.fmu_path = Path(fmu_path)
        # --- plants -----------------------------------------------------------------------
        self.plants: list[PlantFMU] = []
        for r, rb in enumerate(sc.robots):
            x, y, th, v, w = rb.initial_pose()
            self.plants.append(PlantFMU(self.fmu_path, params=asdict(rb.plant), x0=x, y0=y, theta0=th,
                                        v0=v, omega0=w, name=rb.name))
        self.plant_params = [rb.plant for rb in sc.robots]
        self.y = np.array([p.outputs() for p in self.plants])  # (R, 9) latest outputs
        self.u = np.zeros((R, 2))  # applied voltages
        self.last_cmd_step = np.full(R, -1, dtype=np.int64)
        self.safe = [False] * R  # watchdog: robot at 0 V for want of a valid command
        self.plant_offline = [False] * R
        self.cmd_timeout_steps = _steps(fc.command_timeout, run.dt)
        self.events: list[tuple[float, str, str]] = []  # bridge and manipulator: (t, text, level)
        self.events_dropped = 0
        # --- bus ----------------------------------------------------------------------------
        url = sc.bus.url
        if url.startswith("virtual://"):
            url = f"{url}-{uuid.uuid4().hex[:8]}"  # private channel: runs in one process never mix
        self.url = url
        self.cat = Catalog()
        self.master_bus = open_bus(url)
        self.node_bus = open_bus(url)
        self.sched = _TimedScheduler(self.dt_ns, sc.bus.nominal_bitrate, sc.bus.data_bitrate, brs=sc.bus.brs,
                                     kinds=self.cat.kind_map())
        self.sched.on_timer = self._on_timer
        self.cmd_ids = {self.cat.frame_id("command", r): r for r in range(R)}
        self.counters = BridgeCounters()
        self.log_path = Path(log_path) if log_path else None
        self.logger = None
        if log_path:
            # append: resuming from a checkpoint (cosim.checkpoint truncated the log to the checkpoint)
            self.logger = can.Logger(str(log_path), append=True) if log_append else can.Logger(str(log_path))
        # --- controller nodes ----------------------------------------------------------
        learning = run.learning
        rho = sc.controller.rho if learning == "cooperative" else 0.0
        from dataclasses import replace
        cparams = replace(sc.controller, rho=rho)
        A = sc.graph
        period_steps = max(1, int(round(sc.bus.weight_period / run.dt)))
        hb_steps = int(round(sc.bus.heartbeat_period / run.dt)) if sc.bus.heartbeat_period > 0 else 0
        wait_ns = int(round(fc.sensor_wait * 1e9)) if fc.sensor_wait > 0 else self.dt_ns // 2
        if fc.neighbour_timeout > 0:
            nbr_timeout = _steps(fc.neighbour_timeout, run.dt)
        else:  # three exchanges lost, plus the wait for the next key-frame after a broken delta chain
            key = sc.bus.weight_keyframe_every if sc.bus.weight_encoding == "delta" else 0
            nbr_timeout = (3 + key) * period_steps
        self.neighbour_timeout_steps = nbr_timeout
        self.nodes: list[ControllerNode] = []
        self._node_now = 0
        for r, rb in enumerate(sc.robots):
            neighbours = tuple(j for j in range(R) if A[r, j] != 0) if learning == "cooperative" else ()
            learn = learning != "static"
            W0 = knowledge.for_robot(r) if (knowledge is not None and learning == "static") else None
            ctrl = AdaptiveController(cparams, rb.make_trajectory(), run.dt,
                                      neighbours={j: A[r, j] for j in neighbours}, W0=W0, learn=learn,
                                      backend=backend)
            sender = None
            if learning == "cooperative" and R > 1:
                sender = WeightSender.from_config(r, ctrl.W.shape, sc.bus)
            node = ControllerNode(r, ctrl, Catalog(), run.dt, neighbours=neighbours, weight_sender=sender,
                                  weight_period_steps=period_steps, weight_offset=(r * period_steps) // R,
                                  knowledge_window=run.knowledge_window if learn else None,
                                  heartbeat_period_steps=hb_steps, send=self._make_send(r),
                                  timer=self._make_timer(r), sensor_wait_ns=wait_ns,
                                  sensor_hold_steps=fc.sensor_hold_steps, neighbour_timeout_steps=nbr_timeout,
                                  weight_parity=fc.weight_parity, reentry=fc.reentry)
            self.nodes.append(node)
        self.node_port = NodePort(self.node_bus, self.nodes)
        # --- the manipulator ----------------------------------------------------------------
        self.faults: FaultInjector | None = None
        self._enqueue_master = self.sched.enqueue
        if fc.injects:
            self.faults = FaultInjector(fc, seed=run.seed, dt=run.dt, names=sc.names, catalog=self.cat,
                                        enqueue=self.sched.enqueue, weight_shape=self.nodes[0].ctrl.W.shape,
                                        events=self.events, set_offline=self._set_offline)
            fi = self.faults
            self._enqueue_master = lambda fid, nb, t, item: fi.send(ORIGIN_MASTER, item[1], t)
        # --- observers ----------------------------------------------------------------
        self.k = 0
        self.record_every = run.record_every
        n_rec = self.n_steps // self.record_every + 1
        snap_every_s = max(1.0, run.duration / 500.0)
        self.snap_every = max(1, int(round(snap_every_s / run.dt)))
        n_snap = self.n_steps // self.snap_every + 1
        self.trace = Trace.allocate(sc.names, n_rec, self.nodes[0].ctrl.W.shape[0], n_snap,
                                    l_e=sc.controller.l_e, meta={"scenario": run.name, "sha256": sc.sha256()})
        self.X_rec = np.full((R, n_rec, 6), np.nan)  # NN inputs at the trace samples (offline approximation)
        # cumulative fault counters at the trace samples (for the recording), only with injected faults
        self.fault_rec = np.zeros((n_rec, len(FAULT_SERIES))) if self.faults is not None else None
        self.i_peak = np.zeros(R)
        self.u_peak = np.zeros(R)
        self._busy_prev = 0.0
        self.wall_s = 0.0

    # -- bus glue ------------------------------------------------------------------------
    def _make_send(self, r: int):
        # a node's frame enters its controller's transmit queue when the node sends it
        if self.fault_cfg.injects:
            def send(msg: can.Message) -> None:
                self.faults.send(r, msg, self._node_now)
            return send
        enqueue = self.sched.enqueue

        def send(msg: can.Message) -> None:
            enqueue(msg.arbitration_id, len(msg.data), self._node_now, (r, msg))
        return send

    def _make_timer(self, r: int):
        add = self.sched.add_timer

        def timer(delay_ns: int, step: int) -> None:
            add(self._node_now + delay_ns, r, step)
        return timer

    def _on_timer(self, t_ns: int, mask: int, step: int) -> None:
        self._node_now = t_ns
        nodes = self.nodes
        r = 0
        while mask:
            if mask & 1 and nodes[r].done_step < step:  # (the usual case: answered already)
                nodes[r].on_sensor_deadline(step)
            mask >>= 1
            r += 1

    def _set_offline(self, side: str, r: int, offline: bool) -> None:
        if side == "controller":
            self.node_port.set_offline(self.nodes[r], offline)
        else:
            self.plant_offline[r] = offline

    def _event(self, t: float, text: str, level: str = "WARN") -> None:
        if len(self.events) < MAX_EVENTS:
            self.events.append((t, text, level))
        else:
            self.events_dropped += 1

    def _on_delivery_faults(self, d) -> None:
        """Delivery through the manipulator (loss, bit flips): the receivers get its frame, if any."""
        msg = self.faults.deliver(d.item[0], d.item[1], self.k, d.t_done)
        if msg is not None:
            self._deliver(d, d.item[0], msg)

    def _on_delivery(self, d) -> None:
        # the hot path of fault-free runs: _deliver inlined
        origin, msg = d.item
        msg.timestamp = d.t_done * 1e-9
        if self.logger is not None:
            self.logger.on_message_received(msg)
        self._node_now = d.t_done
        if origin >= 0:
            self.node_port.transmit(msg, self.nodes[origin])
            self._master_recv(self.master_bus.recv(0))
        elif origin == ORIGIN_MASTER:
            self.master_bus.send(msg)
            self.node_port.recv_one()
        else:
            self.node_port.dispatch(msg)
            self._master_recv(msg)

    def _deliver(self, d, origin: int, msg) -> None:
        msg.timestamp = d.t_done * 1e-9
        if self.logger is not None:
            self.logger.on_message_received(msg)
        self._node_now = d.t_done
        if origin >= 0:
            self.node_port.transmit(msg, self.nodes[origin])
            self._master_recv(self.master_bus.recv(0))
        elif origin == ORIGIN_MASTER:
            self.master_bus.send(msg)
            self.node_port.recv_one()
        else:  # a foreign node (babbling, injecting): every receiver gets it
            self.node_port.dispatch(msg)
            self._master_recv(msg)

    def _drain_master(self) -> None:
        recv = self.master_bus.recv
        msg = recv(0)
        while msg is not None:
            self._master_recv(msg)
            msg = recv(0)

    def _master_recv(self, msg) -> None:
        """The plant bridge's receive path: commands of this scenario's robots, nothing else."""
        if msg is None:
            return
        r = self.cmd_ids.get(msg.arbitration_id)
        if r is None:
            kind = self.cat.kind_of(msg.arbitration_id)
            if kind is None:
                self.cat.rejects.add("unknown_id")
            elif kind[0] == "command":
                self.counters.foreign_commands += 1
            return  # weights, heartbeats: not for the plant side
        fr = self.cat.decode(msg)
        if fr is None:
            return
        if self.plant_offline[r]:
            self.counters.offline_commands += 1
            return
        step = int(fr.fields["step"])
        if step < self.k:
            self.counters.stale_commands += 1
            return
        if step <= self.last_cmd_step[r]:
            self.counters.duplicate_commands += 1
            return
        if step > self.k + 1:
            self.counters.future_commands += 1
            return
        self.u[r, 0] = fr.fields["u_R"]
        self.u[r, 1] = fr.fields["u_L"]
        self.last_cmd_step[r] = step
        if self.safe[r]:
            self.safe[r] = False
            self._event(self.k * self.dt, f"{self.sc.robots[r].name}: valid command again: "
                                          f"leaving the safe stop", "INFO")

    # -- main loop -------------------------------------------------------------------------
    def step(self) -> None:
        k = self.k
        t_ns = k * self.dt_ns
        cat, sched, y = self.cat, self.sched, self.y
        enqueue = self._enqueue_master
        fi = self.faults
        if fi is not None:
            fi.begin_step(k)
        m = cat.encode_sync(k)
        enqueue(m.arbitration_id, len(m.data), t_ns, (ORIGIN_MASTER, m))
        offline = self.plant_offline
        for r in range(self.R):
            if offline[r]:
                continue
            m = cat.encode_sensor(r, k, y[r])
            enqueue(m.arbitration_id, len(m.data), t_ns, (ORIGIN_MASTER, m))
        sched.advance(on_delivery=self._on_delivery_faults if fi is not None else self._on_delivery)
        self._drain_master()  # anything else on the channel
        self.node_port.drain()
        if fi is not None:
            fi.end_step(k)
        last = self.last_cmd_step
        for r in range(self.R):
            if last[r] >= k:
                self.counters.commands_applied += 1
            else:
                self.counters.deadline_misses += 1
                self._watchdog(r, k)
        if k % self.record_every == 0:
            self._record(k)
        if k % self.snap_every == 0:
            self.trace.add_snapshot(k * self.dt, np.stack([n.ctrl.W for n in self.nodes]))
        np.maximum(self.u_peak, np.abs(self.u).max(axis=1), out=self.u_peak)
        for r, p in enumerate(self.plants):
            y[r] = p.step(self.u[r, 0], self.u[r, 1], self.dt)
        np.maximum(self.i_peak, np.abs(y[:, _IR:_IL + 1]).max(axis=1), out=self.i_peak)
        self.k = k + 1

    def _watchdog(self, r: int, k: int) -> None:
        """No command for step k: hold the last one, or 0 V once none came for command_timeout."""
        n = self.cmd_timeout_steps
        if n <= 0:
            return
        if not self.safe[r] and k - self.last_cmd_step[r] >= n:
            self.safe[r] = True
            self.u[r] = 0.0
            self.counters.safe_stops += 1
            self._event(k * self.dt, f"{self.sc.robots[r].name}: no valid command for "
                                     f"{n * self.dt * 1e3:.0f} ms: 0 V (safe stop)", "WARN")
        if self.safe[r]:
            self.u[r] = 0.0
            self.counters.zero_voltage_steps += 1

    def _record(self, k: int) -> None:
        tr = self.trace
        j = tr.n
        if j >= tr.capacity:
            return
        t = k * self.dt
        tr.t[j] = t
        y = self.y
        tr.x[:, j] = y[:, _X]
        tr.y[:, j] = y[:, _Y]
        tr.theta[:, j] = y[:, _TH]
        for r, node in enumerate(self.nodes):
            c = node.ctrl
            xd, yd = c.traj.position((k - node.ref_delay_steps) * self.dt if node.ref_delay_steps else t)
            tr.xd[r, j] = xd
            tr.yd[r, j] = yd
            if node.done_step == k and node.ctrl_step == k:
                tel = c.tel
                tr.z[r, j] = tel[0:4]
                tr.z_ratio[r, j] = tel[4:8]
                tr.fhat[r, j] = tel[8:10]
                self.X_rec[r, j] = tel[12:18]
                tr.beta[r, j] = tel[26:28]
                tr.f[r, j] = true_f_scalar(self.plant_params[r], tel[17], tel[16], tel[22], tel[23], tel[18],
                                           tel[19], tel[20], tel[21], y[r, _V], y[r, _W])
            W = c.W
            tr.w_norm[r, j] = np.sqrt(np.einsum("ij,ij->j", W, W))
        tr.u[:, j] = self.u
        tr.i[:, j] = y[:, _IR:_IL + 1]
        busy = self.sched.busy_ns * 1e-9
        window = self.record_every * self.dt if j else self.dt
        tr.bus_load[j] = 100.0 * (busy - self._busy_prev) / window
        self._busy_prev = busy
        if self.fault_rec is not None:
            self.fault_rec[j] = self._fault_totals()
        tr.n = j + 1

    def _fault_totals(self) -> list[int]:
        tot = self.faults.totals() if self.faults is not None else {}
        c = self.counters
        tot["deadline_misses"] = c.deadline_misses
        tot["zero_voltage_steps"] = c.zero_voltage_steps
        for key in ("sensor_holds", "sensor_timeout_steps", "neighbour_drops"):
            tot[key] = sum(n.counts[key] for n in self.nodes)
        tot["weight_rejects"] = sum(n.receiver.rejects.total for n in self.nodes if n.receiver is not None)
        return [tot.get(name, 0) for name in FAULT_SERIES]

    def run(self, until_step: int | None = None, *, checkpoint=None) -> None:
        """Step to `until_step` (default: the end). `checkpoint(sim)` is called after every step
        whose index is a multiple of `checkpoint.every_steps` (if given)."""
        n = self.n_steps if until_step is None else min(until_step, self.n_steps)
        t0 = time.perf_counter()
        report_every = max(1, n // 20)
        show = self.progress
        start_k = self.k
        every = checkpoint.every_steps if checkpoint is not None else 0
        while self.k < n:
            self.step()
            if every and self.k % every == 0 and self.k < n:
                self.wall_s += time.perf_counter() - t0
                checkpoint(self)
                t0 = time.perf_counter()
            if show and (self.k - start_k) % report_every == 0:
                el = time.perf_counter() - t0
                frac = (self.k - start_k) / max(1, n - start_k)
                eta = el / frac * (1 - frac) if frac > 0 else 0.0
                print(f"\r  [{self.sc.run.name}] {100 * frac:5.1f} %  t = {self.k * self.dt:7.1f} s  "
                      f"wall {el:6.1f} s  eta {eta:5.0f} s", end="", file=sys.stderr, flush=True)
        if show:
            print(file=sys.stderr)
        self.wall_s += time.perf_counter() - t0

    # -- reporting --------------------------------------------------------------------------
    def all_events(self) -> list[tuple[float, str, str]]:
        """Bridge, manipulator and node events, by time: (t [s], text, level)."""
        ev = [(round(t, 9), text, level) for t, text, level in self.events]
        for n, rb in zip(self.nodes, self.sc.robots):
            ev.extend((round(k * self.dt, 9), f"controller:{rb.name}: {text}", level) for k, text, level in n.events)
        ev.sort(key=lambda e: e[0])
        return ev

    def fault_series(self) -> dict[str, tuple]:
        """Cumulative fault counters at the trace samples, for the recording's /extra/<name> entities."""
        if self.fault_rec is None:
            return {}
        n = self.trace.n
        t = self.trace.t[:n]
        return {name: (t, self.fault_rec[:n, i]) for i, name in enumerate(FAULT_SERIES)}

    def fault_report(self) -> dict:
        """The `faults` section of metrics.json: what was injected, how the bridge and nodes reacted."""
        c = self.counters
        plant = {"deadline_misses": c.deadline_misses, "safe_stops": c.safe_stops,
                 "zero_voltage_steps": c.zero_voltage_steps, "stale_commands": c.stale_commands,
                 "duplicate_commands": c.duplicate_commands, "future_commands": c.future_commands,
                 "foreign_commands": c.foreign_commands, "offline_commands": c.offline_commands,
                 "command_timeout_s": self.cmd_timeout_steps * self.dt}
        keys = ("sensor_holds", "sensor_timeout_steps", "stale_sensor_frames", "implausible_sensor_frames",
                "barrier_violations", "filter_restarts", "neighbour_drops", "neighbour_rejoins",
                "weight_arrays_accepted", "weight_arrays_refused", "weight_encode_errors", "parity_frames_sent")
        ctrls = {}
        for n, rb in zip(self.nodes, self.sc.robots):
            d = {k: n.counts[k] for k in keys}
            d["weight_rejects"] = n.receiver.rejects.as_dict() if n.receiver is not None else {}
            d["reference_delay_s"] = n.ref_delay_steps * self.dt
            if n.fec is not None:
                d["parity_rebuilt_arrays"] = n.fec.rebuilt_arrays
                d["parity_rebuilt_frames"] = n.fec.rebuilt_frames
            ctrls[rb.name] = d
        out = {
            "injected": self.faults.report() if self.faults is not None else {},
            "plant": plant,
            "controllers": ctrls,
            "weight_frames_not_neighbour": self.node_port.filtered["weight_not_neighbour"],
            "neighbour_timeout_s": self.neighbour_timeout_steps * self.dt,
            "events": [{"t": t, "level": lv, "text": text} for t, text, lv in self.all_events()[:1000]],
            "events_total": len(self.all_events()) + self.events_dropped + sum(n.counts["events_dropped"]
                                                                               for n in self.nodes),
        }
        return out

    # -- checkpoints -----------------------------------------------------------------------------
    def state(self) -> dict:
        """Everything that evolves in the co-simulation, as arrays, bytes and plain values (no pickle).

        Valid between steps. Messages queued in the bus model are stored field by field.
        """
        self._drain_master()
        self.node_port.drain()
        tr = self.trace
        st = {
            "k": self.k, "node_now": self._node_now,
            "y": self.y.copy(), "u": self.u.copy(), "last_cmd_step": self.last_cmd_step.copy(),
            "safe": list(self.safe), "plant_offline": list(self.plant_offline),
            "counters": {f.name: getattr(self.counters, f.name) for f in fields(BridgeCounters)},
            "master_rejects": dict(self.cat.rejects.counts),
            "events": [list(e) for e in self.events], "events_dropped": self.events_dropped,
            "fmu": [p.get_state_bytes() for p in self.plants],
            "nodes": [n.state() for n in self.nodes],
            "port_filtered": dict(self.node_port.filtered.counts),
            "sched": self.sched.state(_encode_item),
            "faults": self.faults.state(_encode_msg) if self.faults is not None else None,
            "i_peak": self.i_peak.copy(), "u_peak": self.u_peak.copy(), "busy_prev": self._busy_prev,
            "wall_s": self.wall_s,
            "trace": _trace_state(tr),
            "X_rec": self.X_rec[:, :tr.n].copy(),
            "fault_rec": None if self.fault_rec is None else self.fault_rec[:tr.n].copy(),
        }
        return st

    def load_state(self, st: dict) -> None:
        if len(st["fmu"]) != len(self.plants) or len(st["nodes"]) != len(self.nodes):
            raise ValueError("checkpoint is for a different number of robots")
        self.k = int(st["k"])
        self._node_now = int(st["node_now"])
        self.y[:] = st["y"]
        self.u[:] = st["u"]
        self.last_cmd_step[:] = st["last_cmd_step"]
        self.safe = [bool(v) for v in st["safe"]]
        self.plant_offline = [bool(v) for v in st["plant_offline"]]
        for f in fields(BridgeCounters):
            v = st["counters"][f.name]
            setattr(self.counters, f.name, dict(v) if isinstance(v, dict) else int(v))
        self.cat.rejects.counts = {k: int(v) for k, v in st["master_rejects"].items()}
        self.events = [(float(t), str(text), str(lv)) for t, text, lv in st["events"]]
        self.events_dropped = int(st["events_dropped"])
        for p, b in zip(self.plants, st["fmu"]):
            p.set_state_bytes(bytes(b))
        for n, ns in zip(self.nodes, st["nodes"]):
            n.load_state(ns)
        self.node_port.filtered.counts = {k: int(v) for k, v in st["port_filtered"].items()}
        self.sched.load_state(st["sched"], _decode_item)
        if (st["faults"] is None) != (self.faults is None):
            raise ValueError("checkpoint and scenario disagree about injected faults")
        if self.faults is not None:
            self.faults.events = self.events
            self.faults.load_state(st["faults"], _decode_msg)
        self.i_peak[:] = st["i_peak"]
        self.u_peak[:] = st["u_peak"]
        self._busy_prev = float(st["busy_prev"])
        self.wall_s = float(st["wall_s"])
        _load_trace_state(self.trace, st["trace"])
        n = self.trace.n
        self.X_rec[:, :n] = st["X_rec"]
        if self.fault_rec is not None:
            self.fault_rec[:n] = st["fault_rec"]

    # -- life cycle --------------------------------------------------------------------------------
    def close(self) -> None:
        for p in self.plants:
            p.close()
        for b in (self.master_bus, self.node_bus):
            try:
                b.shutdown()
            except Exception:  # noqa: BLE001
                pass
        if self.logger is not None:
            self.logger.stop()
            self.logger = None

    def __enter__(self) -> "Cosimulation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _encode_msg(m: can.Message) -> list:
    return [m.arbitration_id, bytes(m.data), int(m.is_extended_id), int(m.is_fd), int(m.bitrate_switch),
            int(m.is_remote_frame), int(m.is_error_frame), int(m.error_state_indicator), float(m.timestamp)]


def _decode_msg(v) -> can.Message:
    fid, data, ext, fd, brs, rtr, err, esi, ts = v
    return can.Message(timestamp=float(ts), arbitration_id=int(fid), is_extended_id=bool(ext), is_fd=bool(fd),
                       bitrate_switch=bool(brs), is_remote_frame=bool(rtr), is_error_frame=bool(err),
                       error_state_indicator=bool(esi), dlc=len(data), data=bytearray(bytes(data)))


def _encode_item(item) -> list:
    origin, msg = item
    return [int(origin), _encode_msg(msg)]


def _decode_item(v) -> tuple:
    return (int(v[0]), _decode_msg(v[1]))


def _trace_state(tr: Trace) -> dict:
    from .trace import SERIES

    n, m = tr.n, tr.n_snap
    d = {"n": n, "n_snap": m, "t": tr.t[:n].copy(), "w_snap_t": tr.w_snap_t[:m].copy(),
         "w_snap": tr.w_snap[:, :m].copy()}
    for name, tail in SERIES.items():
        a = getattr(tr, name)
        d[name] = (a[:n] if tail is None else a[:, :n]).copy()
    return d


def _load_trace_state(tr: Trace, d: dict) -> None:
    from .trace import SERIES

    n, m = int(d["n"]), int(d["n_snap"])
    if n > tr.capacity or m > tr.snap_capacity:
        raise ValueError("checkpoint trace does not fit this scenario's trace")
    tr.t[:n] = d["t"]
    tr.w_snap_t[:m] = d["w_snap_t"]
    tr.w_snap[:, :m] = d["w_snap"]
    for name, tail in SERIES.items():
        dst = getattr(tr, name)
        if tail is None:
            dst[:n] = d[name]
        else:
            dst[:, :n] = d[name]
    tr.n, tr.n_snap = n, m
