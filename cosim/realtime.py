"""Real-time (HIL) mode: the communication step paced to the wall clock.

The same step as lockstep mode (DESIGN.md "One communication step"), with the bus a
real python-can bus instead of the modelled one and the controllers anywhere on it:

    plant process                                   controller process (one per robot)
    -------------                                   ----------------------------------
    wait until t_k = t0 + k dt (serving frames      NodePort.drain(): on SYNC(k) + own
      in bus.recv, then a 0.3 ms spin)              sensor frame the ControllerNode
    send SYNC(k), every robot's sensor frame   -->  computes and sends CMD(k); at its
    collect CMD(k) until t_k + dt - 0.2 ms     <--  period its weight segments (paced,
      (own ID only, step k or newer; otherwise      below); neighbours' segments are
      the last command is held: deadline miss)      folded in as they arrive
    doStep every FMU, record, write bus.log

Pacing. Steps start on the grid t0 + k dt (``time.perf_counter``; nothing drifts). A
step that starts more than dt/2 late (the host stalled the process: on the 2-core CI
VMs a spinning process alone loses 1-10 ms several times a second) re-anchors the grid
at its actual start instead of running a burst of back-to-back steps whose deadlines
have already passed: the simulated plant pauses with the host, the control loop sees no
gap. Such slips are counted and their time reported (the real-time factor drops by
exactly that); the jitter of the late step is still measured against the grid it missed.

Measured per run (metrics.json "realtime"): step start jitter (actual - scheduled)
p50/p90/p99/max in us, deadline misses per robot, late commands (for an older step),
stale ones (not newer than the last applied), commands from IDs outside the scenario,
overruns (a step's work ended after the next step's start), slips, the command latency
SYNC sent -> own command received per robot, the real-time factor, frames seen by kind,
and the modelled CAN FD load/latency of those frames (``bus.timing.BusScheduler`` used
for statistics only: the frames seen in a step are enqueued and the step advanced).

Keeping the loops on time in Python:
  * each controller process warms its node up (numba kernel, weight coder) before it
    announces itself with heartbeats;
  * automatic garbage collection is off inside the loops (setup objects frozen, a
    young-generation collection in slack time at most every 0.5 s);
  * the controller's bus has acceptance filters for the node's IDs: kernel filters on
    SocketCAN, relay-side on python-can-remote, so other robots' traffic costs nothing;
  * weight segments wait in a priority-aware transmit queue (`PacedTx`): never before a
    command, at most 4 per step, once the node is idle after its command.

Entry points (``cosim.cli``):

``run_plant_process(sc, bus_url, out_dir)``
    ``wmr-cosim plant``: FMUs + bus bridge only; waits for a frame (heartbeat) from every
    robot's controller first. Writes metrics.json, bus.log, trace.rrd, trace.npz and
    scenario.resolved.toml into ``out_dir`` (if given).
``run_controller_process(sc, robot, bus_url)``
    ``wmr-cosim controller``: one ControllerNode on a NodePort; heartbeats until the first
    SYNC, then runs until SIGTERM or ``idle_timeout`` s without a SYNC.
``run_realtime(sc, out_dir)``
    ``wmr-cosim run --realtime``: for ``virtual://`` scenarios a python-can-remote relay on
    127.0.0.1 (free port) in a thread of this process, one controller OS process per robot
    (``python -m cosim.cli controller``) on it, the plant loop here on the relay's virtual
    channel. For ``remote://`` and ``socketcan://`` URLs the same processes on that bus.

The controller side never looks at the interface type: it gets its bus from
``bus.open_bus(url, can_filters=...)`` and nothing else differs between a virtual bus,
python-can-remote and SocketCAN hardware.
"""
from __future__ import annotations

import gc
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import warnings
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import can
import numpy as np

from bus.catalog import HB_STATES, Catalog
from bus.timing import BusScheduler
from bus.url import open_bus, parse_bus_url

from .cli import UserError
from .metrics import robot_metrics, write_json_atomic
from .node import ControllerNode, NodePort
from .scenario import Scenario
from .trace import Trace

__all__ = ["ControllersMissing", "NoPlant", "PacedTx", "PlantLoop", "acceptance_filters", "deadline_margin",
           "make_controller_node", "run_controller_process", "run_plant_process", "run_realtime", "warm_up"]

_X, _Y, _TH, _V, _W, _WR, _WL, _IR, _IL = range(9)
SPIN_S = 3e-4  # the last 0.3 ms before a step start is busy-waited (sleep/select wake-up is coarser)
SLIP_AFTER = 0.5  # a step starting later than this fraction of dt re-anchors the schedule
TX_IDLE_S = 3e-4  # a node lets its queued weight segments out after this long without a frame
_HB_STATE_NAMES = {v: k for k, v in HB_STATES.items()}


class ControllersMissing(UserError):
    """The plant side saw no frame from some robots' controllers within the wait time."""


class NoPlant(UserError):
    """A controller process saw no SYNC frame within its idle timeout."""


class _QuietGC:
    """Automatic garbage collection off inside a real-time loop; `maybe_collect` in slack time.

    A generation-2 collection of a process holding numpy/numba/cantools state costs
    10-25 ms: a dozen missed steps. Setup objects are frozen (never scanned again),
    the automatic collector is off, and the loop calls `maybe_collect()` where it has
    slack: a young-generation collection (~0.1 ms) at most every `every_s`.
    """

    def __init__(self, every_s: float = 0.5):
        self.every_s = every_s
        self.next = 0.0
        self.collections = 0
        self.max_s = 0.0
        self._was_enabled = gc.isenabled()

    def __enter__(self) -> "_QuietGC":
        gc.collect()
        gc.freeze()
        gc.disable()
        self.next = time.perf_counter() + self.every_s
        return self

    def maybe_collect(self, now: float) -> None:
        if now >= self.next:
            gc.collect(1)
            t = time.perf_counter()
            self.max_s = max(self.max_s, t - now)
            self.collections += 1
            self.next = t + self.every_s

    def __exit__(self, *exc) -> None:
        if self._was_enabled:
            gc.enable()
        gc.unfreeze()


SWITCH_INTERVAL_S = 5e-4  # GIL hand-over while the relay's threads share the plant's process (default 5 ms)


def deadline_margin(dt: float) -> float:
    """Time reserved at the end of a step for recording and doStep (~0.1 ms for 3 robots) [s]."""
    return min(2e-4, 0.1 * dt)


# ---------------------------------------------------------------------------------------
# controller side


def make_controller_node(sc: Scenario, r: int, send: Callable[[can.Message], None], *,
                         knowledge=None, backend: str = "numba") -> ControllerNode:
    """Robot r's ControllerNode built as `cosim.master.Cosimulation` builds its nodes (same gains,
    neighbours, weight sender, staggered weight offset, heartbeat period)."""
    from controller import AdaptiveController
    from bus.weights import WeightSender

    run, R, A = sc.run, sc.n_robots, sc.graph
    learning = run.learning
    cparams = replace(sc.controller, rho=sc.controller.rho if learning == "cooperative" else 0.0)
    period_steps = max(1, int(round(sc.bus.weight_period / run.dt)))
    hb_steps = int(round(sc.bus.heartbeat_period / run.dt)) if sc.bus.heartbeat_period > 0 else 0
    rb = sc.robots[r]
    neighbours = tuple(j for j in range(R) if A[r, j] != 0) if learning == "cooperative" else ()
    learn = learning != "static"
    W0 = knowledge.for_robot(r) if (knowledge is not None and learning == "static") else None
    ctrl = AdaptiveController(cparams, rb.make_trajectory(), run.dt, neighbours={j: A[r, j] for j in neighbours},
                              W0=W0, learn=learn, backend=backend)
    sender = WeightSender.from_config(r, ctrl.W.shape, sc.bus) if (learning == "cooperative" and R > 1) else None
    return ControllerNode(r, ctrl, Catalog(brs=sc.bus.brs), run.dt, neighbours=neighbours, weight_sender=sender,
                          weight_period_steps=period_steps, weight_offset=(r * period_steps) // R,
                          knowledge_window=run.knowledge_window if learn else None,
                          heartbeat_period_steps=hb_steps, send=send)


class PacedTx:
    """A node's transmit path with CAN priorities: weight segments never delay a command.

    Commands and heartbeats go out at once. Weight segments (the lowest-priority bulk
    traffic) wait in a FIFO; each command opens a budget of `per_step` of them, which the
    controller loop lets out (`release`) once the node has been idle for a moment after
    its command, as a CAN controller's priority queue lets bulk frames out between the
    periodic ones. A key-frame (147 segments) then drains in 37 steps, inside the 50-step
    weight period, instead of landing on the bus (or python-can-remote relay) in one burst
    that holds up every node's next commands. The same for every interface: the node only
    sees `send`.
    """

    def __init__(self, transmit: Callable[[can.Message], None], catalog: Catalog, per_step: int = 4):
        from collections import deque

        self.transmit = transmit
        self.per_step = int(per_step)
        self.budget = 0
        self.queue: deque[can.Message] = deque()
        self.max_queued = 0
        kinds = catalog.kind_map()
        self._weight = {fid for fid, k in kinds.items() if k == "weight"}
        self._command = {fid for fid, k in kinds.items() if k == "command"}

    def __call__(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        if fid in self._weight:
            self.queue.append(msg)
            if len(self.queue) > self.max_queued:
                self.max_queued = len(self.queue)
            return
        self.transmit(msg)
        if fid in self._command:
            self.budget = self.per_step

    @property
    def pending(self) -> bool:
        """Frames waiting that this step's budget lets out."""
        return bool(self.budget and self.queue)

    def release(self) -> int:
        q = self.queue
        n = min(self.budget, len(q))
        for _ in range(n):
            self.transmit(q.popleft())
        self.budget -= n
        return n


def warm_up(sc: Scenario, r: int, knowledge=None) -> float:
    """Run every path of a throwaway copy of robot r's node once; returns the seconds it took.

    The first control step of a fresh process loads (or compiles) the numba kernel, and the
    first weight encoding allocates its buffers: together far more than one step period.
    Paid here, before the node announces itself, they cannot cost the real node its first
    deadlines (the robots start 0.2 m behind a moving reference: 100 ms without commands
    push the tracking error into its barrier).
    """
    t = time.perf_counter()
    frames: list[can.Message] = []
    tmp = make_controller_node(sc, r, frames.append, knowledge=knowledge)
    x, y, th, v, w = sc.robots[r].initial_pose()
    for k in range(3):
        tmp.on_message(tmp.cat.encode_sync(k))
        tmp.on_message(tmp.cat.encode_sensor(r, k, [x, y, th, v, w, 0.0, 0.0, 0.0, 0.0]))
        if tmp.sender is not None and tmp.period > 0:
            for m in tmp.sender.encode(tmp.ctrl.W):
                frames.append(m)
    if tmp.receiver is not None:
        j = tmp.neighbours[0]
        wid = tmp.cat.frame_id("weight", j)
        for m in frames:
            if m.arbitration_id == tmp.cat.frame_id("weight", r):
                tmp.on_message(can.Message(arbitration_id=wid, is_extended_id=False, is_fd=True,
                                           bitrate_switch=m.bitrate_switch, data=m.data))
    return time.perf_counter() - t


def _tcp_nodelay(bus) -> None:
    """python-can-remote clients write small frames back to back: switch Nagle off (no-op otherwise)."""
    import socket

    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass


def acceptance_filters(ids) -> list[dict]:
    """python-can `can_filters` passing exactly these 11-bit IDs."""
    return [{"can_id": int(i), "can_mask": 0x7FF, "extended": False} for i in sorted(ids)]


def run_controller_process(sc: Scenario, robot_index0: int, bus_url: str, idle_timeout: float = 5.0, *,
                           stats_path: str | Path | None = None, knowledge=None,
                           stop: threading.Event | None = None) -> dict:
    """One robot's controller node on the bus at `bus_url` until the plant stops sending SYNC.

    The bus is opened with the node's IDs (SYNC, its sensor frame, its neighbours' weight
    segments) as acceptance filters, so other robots' traffic costs the node nothing.
    Heartbeats (state "ready") go out every bus.heartbeat_period (at most 0.1 s apart)
    until the first SYNC so that the plant side sees the node. Ends on SIGTERM (when run
    in the main thread), on `stop` being set, or `idle_timeout` s after the last SYNC;
    raises `NoPlant` if no SYNC arrives within `idle_timeout` s of the start. Returns
    the node's counters; `stats_path` also gets them as JSON (with z_max_ratio, w_norm,
    rejects) whatever the outcome.
    """
    r = int(robot_index0)
    if not 0 <= r < sc.n_robots:
        raise UserError(f"robot index {r} outside 0..{sc.n_robots - 1}")
    parse_bus_url(bus_url)  # one-line BusURLError before any heavy work
    if sc.run.learning == "static" and knowledge is None:
        from controller import load_knowledge
        knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    name = sc.robots[r].name
    port: NodePort | None = None
    tx = PacedTx(lambda m: port.transmit(m, node), Catalog())
    node = make_controller_node(sc, r, tx, knowledge=knowledge)
    bus = open_bus(bus_url, can_filters=acceptance_filters(node.interested()))
    _tcp_nodelay(bus)
    stop = stop if stop is not None else threading.Event()
    old_handler = None
    if threading.current_thread() is threading.main_thread():
        old_handler = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    quiet = None
    outcome = "ended"
    syncs = 0
    t_first = t_last = None
    try:
        warm_up(sc, r, knowledge)
        port = NodePort(bus, [node])
        hb_period = min(0.1, sc.bus.heartbeat_period) if sc.bus.heartbeat_period > 0 else 0.1
        quiet = _QuietGC().__enter__()
        last_sync = node.sync_step
        t_hb = -math.inf
        t_start = time.monotonic()
        while not stop.is_set():
            try:
                got = port.drain(timeout=TX_IDLE_S if tx.pending else 0.05)
                if not got and tx.pending:
                    tx.release()  # idle since the command: the bulk frames may go
            except Exception as exc:  # noqa: BLE001 - the bus went away (server stopped, interface down)
                if t_first is not None and time.monotonic() - t_last > 0.2:
                    outcome = "bus closed after the run"
                    break
                why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise UserError(f"{name}: lost the bus {bus_url}: {why}") from None
            now = time.monotonic()
            if node.sync_step != last_sync:
                last_sync = node.sync_step
                syncs += 1
                t_last = now
                if t_first is None:
                    t_first = now
                quiet.maybe_collect(time.perf_counter())  # the command just went out: slack until the next SYNC
            if t_first is None:
                if now - t_start > idle_timeout:
                    outcome = "no plant"
                    raise NoPlant(f"{name}: no SYNC frame on {bus_url} within {idle_timeout:g} s "
                                  "(is the plant side running?)")
                if now - t_hb >= hb_period:
                    t_hb = now
                    port.transmit(node.cat.encode_heartbeat(r, 0, "ready"), node)
            elif now - t_last > idle_timeout:
                outcome = "idle"
                break
        else:
            outcome = "stopped"
    finally:
        if quiet is not None:
            quiet.__exit__()
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001
            pass
        stats = _controller_stats(node, name, outcome, syncs, t_first, t_last)
        stats["weight_frames_unsent"] = len(tx.queue)  # still queued when the run ended
        stats["weight_queue_max"] = tx.max_queued
        if stats_path is not None:
            write_json_atomic(stats_path, stats)
    return {k: v for k, v in stats.items() if not isinstance(v, (list, dict))}


def _controller_stats(node: ControllerNode, name: str, outcome: str, syncs: int, t_first, t_last) -> dict:
    out: dict = {"robot": name, "outcome": outcome}
    c = node.counts
    rej = node.rejects()
    out.update({
        "syncs": syncs, "last_step": int(node.done_step),
        "commands_sent": c["commands_sent"], "weight_exchanges": c["weight_exchanges"],
        "weight_frames_sent": c["weight_frames_sent"], "weight_arrays_accepted": c["weight_arrays_accepted"],
        "barrier_violations": c["barrier_violations"], "saturated_commands": c["saturated_commands"],
        "rejected_frames": int(sum(rej.values())),
        "run_wall_s": round(t_last - t_first, 3) if t_first is not None else 0.0,
        "z_max_ratio": node.z_max.tolist(),
        "w_norm": np.sqrt((node.ctrl.W ** 2).sum(axis=0)).tolist(),
        "rejects": rej,
    })
    return out


# ---------------------------------------------------------------------------------------
# plant side


def _pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max()), "mean": float(a.mean())}


class PlantLoop:
    """The plant FMUs and their bus bridge, paced to the wall clock (module docstring)."""

    def __init__(self, sc: Scenario, bus: can.BusABC, *, fmu_path=None, log_path=None, progress: bool = False,
                 bus_url: str = ""):
        from plant_fmus.fmu import PlantFMU

        self.sc = sc
        self.bus = bus
        self.bus_url = bus_url
        self.R = R = sc.n_robots
        self.dt = sc.run.dt
        self.dt_ns = int(round(self.dt * 1e9))
        self.n_steps = sc.run.n_steps
        self.progress = progress
        self.margin = deadline_margin(self.dt)
        if fmu_path is None:
            from plant_fmus.build import default_fmu
            fmu_path = default_fmu()
        self.plants = []
        for rb in sc.robots:
            x, y, th, v, w = rb.initial_pose()
            self.plants.append(PlantFMU(fmu_path, params=asdict(rb.plant), x0=x, y0=y, theta0=th, v0=v, omega0=w,
                                        name=rb.name))
        self.y = np.array([p.outputs() for p in self.plants])
        self.u = np.zeros((R, 2))
        self.last_cmd_step = np.full(R, -1, dtype=np.int64)
        self.cat = Catalog(brs=sc.bus.brs)
        self.cmd_ids = {self.cat.frame_id("command", r): r for r in range(R)}
        self.own_ids = {}  # every frame ID a robot's controller sends -> robot
        for r in range(R):
            for kind in ("command", "weight", "heartbeat"):
                self.own_ids[self.cat.frame_id(kind, r)] = r
        self.wseg_ids = {self.cat.frame_id("weight", r): r for r in range(R)}
        self.hb_ids = {self.cat.frame_id("heartbeat", r): r for r in range(R)}
        self.sched = BusScheduler(self.dt_ns, sc.bus.nominal_bitrate, sc.bus.data_bitrate, brs=sc.bus.brs,
                                  kinds=self.cat.kind_map())
        self.logger = None
        if log_path is not None:
            from bus.log import open_logger
            self.logger = open_logger(log_path)
        self._pending_log: list[can.Message] = []
        self.trajs = [rb.make_trajectory() for rb in sc.robots]
        self.record_every = sc.run.record_every
        n_rec = self.n_steps // self.record_every + 1
        self.trace = Trace.allocate(sc.names, n_rec, 0, 0, l_e=sc.controller.l_e,
                                    meta={"scenario": sc.run.name, "sha256": sc.sha256(), "mode": "realtime"})
        self.i_peak = np.zeros(R)
        self.u_peak = np.zeros(R)
        self._busy_prev = 0
        # real-time statistics
        self.k = 0
        self.jitter = np.zeros(self.n_steps)  # s, actual - scheduled step start
        self.cmd_latency = np.full((R, self.n_steps), np.nan)  # s, SYNC sent -> own command received
        self.misses = np.zeros(R, dtype=np.int64)
        self.late = np.zeros(R, dtype=np.int64)
        self.stale = np.zeros(R, dtype=np.int64)
        self.foreign_commands = 0
        self.overruns = 0
        self.max_lag_steps = 0
        self.slips = 0  # steps that started more than slip_after late: the grid was re-anchored
        self.slipped_s = 0.0
        self.slip_after = SLIP_AFTER * self.dt
        self.frames_seen: dict[str, int] = {}
        self.weight_frames = np.zeros(R, dtype=np.int64)
        self.weight_exchanges = np.zeros(R, dtype=np.int64)  # seq changes seen per sender
        self._weight_seq = [-1] * R
        self.hb_seen = np.zeros(R, dtype=np.int64)
        self.hb_faults = np.zeros(R, dtype=np.int64)
        self.hb_state: list[str | None] = [None] * R
        self.seen = np.zeros(R, dtype=bool)
        self.loop_wall_s = 0.0
        self.t0 = 0.0
        self._t_step = 0.0
        self._kind_of = self.cat.kind_of
        self.gc: _QuietGC | None = None

    # -- receive path ------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        """Every frame the plant side receives (commands, weights, heartbeats, anything)."""
        fid = msg.arbitration_id
        self._pending_log.append(msg)
        kind = self._kind_of(fid)
        kname = kind[0] if kind is not None else "other"
        self.frames_seen[kname] = self.frames_seen.get(kname, 0) + 1
        self.sched.enqueue(fid, len(msg.data), None, None)
        r = self.own_ids.get(fid)
        if r is not None:
            self.seen[r] = True
        r = self.cmd_ids.get(fid)
        if r is None:
            if kind is None:
                self.cat.rejects.add("unknown_id")
            elif kname == "command":
                self.foreign_commands += 1
            elif kname == "weight":
                r = self.wseg_ids[fid]
                self.weight_frames[r] += 1
                fr = self.cat.decode(msg)
                if fr is not None and fr.fields["seq"] != self._weight_seq[r]:
                    self._weight_seq[r] = fr.fields["seq"]
                    self.weight_exchanges[r] += 1
            elif kname == "heartbeat":
                r = self.hb_ids[fid]
                fr = self.cat.decode(msg)
                if fr is not None:
                    self.hb_seen[r] += 1
                    st = _HB_STATE_NAMES.get(int(fr.fields["state"]), "?")
                    self.hb_state[r] = st
                    if st == "fault":
                        self.hb_faults[r] += 1
            return
        fr = self.cat.decode(msg)
        if fr is None:
            return
        step = int(fr.fields["step"])
        if step <= self.last_cmd_step[r]:
            self.stale[r] += 1
            return
        if step < self.k:
            self.late[r] += 1  # missed its step's deadline: the held command stays
            return
        self.u[r, 0] = fr.fields["u_R"]
        self.u[r, 1] = fr.fields["u_L"]
        self.last_cmd_step[r] = step
        if step == self.k:
            self.cmd_latency[r, self.k] = time.perf_counter() - self._t_step

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        self.bus.send(msg)
        self._pending_log.append(msg)
        kind = self._kind_of(msg.arbitration_id)
        kname = kind[0] if kind is not None else "other"
        self.frames_seen[kname] = self.frames_seen.get(kname, 0) + 1
        self.sched.enqueue(msg.arbitration_id, len(msg.data), None, None)

    def _wait_until(self, t_target: float) -> None:
        """Serve received frames until t_target - SPIN_S, then busy-wait to t_target."""
        recv, on = self.bus.recv, self._on_frame
        pc = time.perf_counter
        while True:
            rem = t_target - pc() - SPIN_S
            if rem <= 0:
                break
            msg = recv(rem)
            if msg is not None:
                on(msg)
        while pc() < t_target:
            pass

    # -- start -------------------------------------------------------------------------------
    def wait_for_controllers(self, timeout: float, check: Callable[[], None] | None = None) -> float:
        """Block until every robot's controller has sent a frame; returns the seconds waited."""
        t_start = time.monotonic()
        recv, on = self.bus.recv, self._on_frame
        next_check = t_start
        while not self.seen.all():
            now = time.monotonic()
            if now - t_start > timeout:
                missing = [self.sc.robots[r].name for r in range(self.R) if not self.seen[r]]
                where = self.bus_url or "the bus"
                raise ControllersMissing(
                    f"no controller for {', '.join(missing)} on {where} within {timeout:g} s "
                    f"(start each with: wmr-cosim controller --scenario S --robot K --bus {where})")
            if check is not None and now >= next_check:
                check()
                next_check = now + 0.2
            msg = recv(min(0.05, max(1e-3, timeout - (now - t_start))))
            if msg is not None:
                on(msg)
        # frames seen while waiting belong to no step: start the statistics clean
        self._flush_log()
        self.sched = BusScheduler(self.dt_ns, self.sc.bus.nominal_bitrate, self.sc.bus.data_bitrate,
                                  brs=self.sc.bus.brs, kinds=self.cat.kind_map())
        self.frames_seen.clear()
        self.stale[:] = 0
        self.late[:] = 0
        self.foreign_commands = 0
        return time.monotonic() - t_start

    # -- main loop -----------------------------------------------------------------------------
    def run(self, check: Callable[[], None] | None = None, check_every_s: float = 0.25) -> None:
        n, dt, R = self.n_steps, self.dt, self.R
        cat, y, u, plants = self.cat, self.y, self.u, self.plants
        recv, on, send = self.bus.recv, self._on_frame, self._send
        pc = time.perf_counter
        last_cmd = self.last_cmd_step
        check_steps = max(1, int(round(check_every_s / dt)))
        show_steps = max(1, int(round(1.0 / dt)))
        margin = self.margin
        slip_after = self.slip_after
        quiet = self.gc = _QuietGC().__enter__()
        t0 = self.t0 = pc() + 0.01
        t_begin = t0  # t0 moves with slips; the wall time does not
        try:
            for k in range(n):
                self.k = k
                t_k = t0 + k * dt
                if pc() < t_k:
                    self._wait_until(t_k)
                start = self._t_step = pc()
                lag = start - t_k
                self.jitter[k] = lag
                if lag > slip_after:
                    # too late for this step's commands: slip the grid (the plant pauses with the
                    # host) instead of a burst of back-to-back steps on held commands
                    steps_behind = int(lag / dt)
                    if steps_behind > self.max_lag_steps:
                        self.max_lag_steps = steps_behind
                    self.slips += 1
                    self.slipped_s += lag
                    t0 += lag
                    t_k = start
                send(cat.encode_sync(k))
                for r in range(R):
                    send(cat.encode_sensor(r, k, y[r]))
                # collect the commands of step k until the deadline
                deadline = t_k + dt - margin
                while True:
                    done = True
                    for r in range(R):
                        if last_cmd[r] < k:
                            done = False
                            break
                    if done:
                        break
                    rem = deadline - pc()
                    if rem <= 0:
                        break
                    msg = recv(rem)
                    if msg is not None:
                        on(msg)
                for r in range(R):
                    if last_cmd[r] < k:
                        self.misses[r] += 1
                if k % self.record_every == 0:
                    self._record(k)
                np.maximum(self.u_peak, np.abs(u).max(axis=1), out=self.u_peak)
                for r, p in enumerate(plants):
                    y[r] = p.step(u[r, 0], u[r, 1], dt)
                np.maximum(self.i_peak, np.abs(y[:, _IR:_IL + 1]).max(axis=1), out=self.i_peak)
                if t_k + dt - pc() > 2e-4:
                    self._flush_log()  # else later: the frames wait in the list, in order
                self.sched.advance()
                now = pc()
                if now > t_k + dt:
                    self.overruns += 1
                elif t_k + dt - now > 1e-3:
                    quiet.maybe_collect(now)
                if check is not None and k % check_steps == 0:
                    check()
                if self.progress and (k + 1) % show_steps == 0:
                    self._show(k + 1)
            self.k = n
            self.loop_wall_s = pc() - t_begin
            # commands answering the last step arrive after it: drain them (counted as late, logged)
            t_end = pc() + min(0.05, 5 * dt)
            while pc() < t_end:
                msg = recv(max(0.0, t_end - pc()))
                if msg is not None:
                    on(msg)
            self._flush_log()
        finally:
            quiet.__exit__()
            if self.loop_wall_s == 0.0:
                self.loop_wall_s = pc() - t_begin
            if self.progress:
                print(file=sys.stderr)

    def _show(self, k: int) -> None:
        j = self.jitter[:k] * 1e6
        print(f"\r  [{self.sc.run.name} realtime] {100 * k / self.n_steps:5.1f} %  t = {k * self.dt:7.1f} s  "
              f"misses {int(self.misses.sum())}  jitter p99 {np.percentile(j, 99):6.0f} us  "
              f"overruns {self.overruns}", end="", file=sys.stderr, flush=True)

    def _flush_log(self) -> None:
        pend = self._pending_log
        if pend:
            if self.logger is not None:
                log = self.logger.on_message_received
                for m in pend:
                    log(m)
            pend.clear()

    def _record(self, k: int) -> None:
        tr = self.trace
        j = tr.n
        if j >= tr.capacity:
            return
        t = k * self.dt
        y = self.y
        tr.t[j] = t
        tr.x[:, j] = y[:, _X]
        tr.y[:, j] = y[:, _Y]
        tr.theta[:, j] = y[:, _TH]
        for r, traj in enumerate(self.trajs):
            tr.xd[r, j], tr.yd[r, j] = traj.position(t)
        tr.u[:, j] = self.u
        tr.i[:, j] = y[:, _IR:_IL + 1]
        busy = self.sched.busy_ns
        window = self.record_every * self.dt if j else self.dt
        tr.bus_load[j] = 100.0 * (busy - self._busy_prev) * 1e-9 / window
        self._busy_prev = busy
        tr.n = j + 1

    # -- results ---------------------------------------------------------------------------------
    def metrics(self, controllers: dict[int, dict] | None = None, wall_s: float | None = None) -> dict:
        """metrics.json: lockstep's per-robot keys where the plant side can compute them, plus "realtime"."""
        sc, k = self.sc, self.k
        controllers = controllers or {}
        duration = k * self.dt
        robots = {}
        for r, rb in enumerate(sc.robots):
            cs = controllers.get(r, {})
            z_max = np.asarray(cs.get("z_max_ratio", [math.nan] * 4), dtype=float)
            w_norm = cs.get("w_norm")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # z, f, f^ are NaN: telemetry is in the controllers
                m = robot_metrics(self.trace, r, z_max=z_max, violations=0, W=np.full((1, 2), np.nan),
                                  u_peak=self.u_peak[r], i_peak=self.i_peak[r], duration=duration)
            m["constraint_violations"] = cs.get("barrier_violations")
            m["w_norm"] = w_norm
            if not cs:
                m["z_max_ratio"] = None
            robots[rb.name] = m
        steps = max(1, k)
        jit = self.jitter[:k] * 1e6
        lat = {}
        for r, rb in enumerate(sc.robots):
            a = self.cmd_latency[r, :k]
            lat[rb.name] = _pct(a[np.isfinite(a)] * 1e6)
        stats = self.sched.stats()
        total = stats.get("total")
        frames = dict(sorted(self.frames_seen.items()))
        misses = int(self.misses.sum())
        rt = {
            "bus_url": self.bus_url,
            "dt_s": self.dt,
            "steps": k,
            "loop_wall_s": self.loop_wall_s,
            "rtf": duration / self.loop_wall_s if self.loop_wall_s > 0 else None,
            "jitter_us": _pct(jit),
            "deadline_margin_us": self.margin * 1e6,
            "spin_us": SPIN_S * 1e6,
            "deadline_misses": misses,
            "deadline_miss_fraction": misses / (steps * self.R),
            "deadline_misses_by_robot": {rb.name: int(self.misses[r]) for r, rb in enumerate(sc.robots)},
            "late_commands": int(self.late.sum()),
            "stale_commands": int(self.stale.sum()),
            "foreign_commands": int(self.foreign_commands),
            "overruns": int(self.overruns),
            "slips": int(self.slips),
            "slipped_s": self.slipped_s,
            "slip_after_us": self.slip_after * 1e6,
            "max_lag_steps": int(self.max_lag_steps),
            "command_latency_us": lat,
            "weight_frames_seen_by_robot": {rb.name: int(self.weight_frames[r]) for r, rb in enumerate(sc.robots)},
            "weight_exchanges_seen_by_robot": {rb.name: int(self.weight_exchanges[r]) for r, rb in enumerate(sc.robots)},
            "heartbeats_by_robot": {rb.name: int(self.hb_seen[r]) for r, rb in enumerate(sc.robots)},
            "heartbeat_faults_by_robot": {rb.name: int(self.hb_faults[r]) for r, rb in enumerate(sc.robots)},
            "heartbeat_last_state_by_robot": {rb.name: self.hb_state[r] for r, rb in enumerate(sc.robots)},
            "gc_collections": self.gc.collections if self.gc is not None else 0,
        }
        if controllers:
            rt["controllers"] = {sc.robots[r].name: cs for r, cs in sorted(controllers.items())}
        have_all = len(controllers) == self.R and all("commands_sent" in c for c in controllers.values())
        bus = {
            "load_pct": total.load_pct if total is not None else 0.0,
            "frames": frames,
            "load_pct_by_kind": {kk: s.load_pct for kk, s in stats.items()},
            "worst_latency_us": {kk: s.worst_latency_us for kk, s in stats.items()},
            "worst_latency_steps": {kk: s.worst_latency_steps for kk, s in stats.items()},
            "weight_exchanges": (sum(c["weight_exchanges"] for c in controllers.values()) if have_all
                                 else int(self.weight_exchanges.sum())),
            "weight_arrays_accepted": (sum(c["weight_arrays_accepted"] for c in controllers.values())
                                       if have_all else None),
            "rejected_frames": self.cat.rejects.as_dict(),
            "rejected_total": int(self.cat.rejects.total),
            "max_backlog_frames": int(self.sched.max_backlog),
            "deadline_misses": misses,
            "stale_commands": int(self.stale.sum() + self.late.sum()),
            "modelled": "load and latency of the frames seen, modelled by bus.timing.BusScheduler",
        }
        out = {
            "scenario": sc.run.name,
            "scenario_sha256": sc.sha256(),
            "learning": sc.run.learning,
            "freeze_beta": bool(sc.controller.freeze_beta),
            "mode": "realtime",
            "duration_s": duration,
            "dt_s": self.dt,
            "steps": k,
            "robots": robots,
            "consensus_spread": None,  # the weights live in the controller processes
            "bus": bus,
            "realtime": rt,
            "wall_s": self.loop_wall_s if wall_s is None else wall_s,
            "rtf": rt["rtf"],
        }
        return out

    def close(self) -> None:
        for p in self.plants:
            try:
                p.close()
            except Exception:  # noqa: BLE001
                pass
        self.plants = []
        if self.logger is not None:
            self._flush_log()
            self.logger.stop()
            self.logger = None


def _write_run_dir(stage: Path, loop: PlantLoop, metrics: dict) -> None:
    from .recorder import write_rrd

    sc = loop.sc
    trace = loop.trace.truncated()
    if trace.n:
        write_rrd(trace, stage / "trace.rrd", bounds=sc.controller.l_e,
                  recording_id=f"{sc.run.name}-realtime-{sc.sha256()[:12]}")
        trace.save_npz(stage / "trace.npz")
    if not (stage / "scenario.resolved.toml").exists():
        sc.dump_resolved(stage / "scenario.resolved.toml")
    write_json_atomic(stage / "metrics.json", metrics)


def _run_plant(sc: Scenario, bus_url: str, stage: Path | None, *, progress: bool, start_timeout: float,
               check: Callable[[], None] | None = None, collect: Callable[[], dict] | None = None,
               plant_url: str | None = None) -> dict:
    """The plant loop on `plant_url` (default `bus_url`: the URL the controllers use)."""
    t_wall = time.perf_counter()
    bus = open_bus(plant_url or bus_url)
    _tcp_nodelay(bus)
    loop = None
    try:
        log = stage / sc.bus.log if (stage is not None and sc.bus.log) else None
        loop = PlantLoop(sc, bus, log_path=log, progress=progress, bus_url=bus_url)
        waited = loop.wait_for_controllers(start_timeout, check)
        if progress:
            print(f"  [{sc.run.name} realtime] controllers of {', '.join(sc.names)} present after {waited:.1f} s; "
                  f"running {sc.run.duration:g} s at dt = {sc.run.dt * 1e3:g} ms", file=sys.stderr)
        loop.run(check)
        loop.close()
        controllers = collect() if collect is not None else {}
        metrics = loop.metrics(controllers, wall_s=time.perf_counter() - t_wall)
        if stage is not None:
            _write_run_dir(stage, loop, metrics)
        return json.loads(json.dumps(_json_safe(metrics)))
    finally:
        if loop is not None:
            loop.close()
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001
            pass


def _json_safe(x):
    from .metrics import _clean
    return _clean(x)


def run_plant_process(sc: Scenario, bus_url: str, out_dir: str | Path | None = None, *, progress: bool = False,
                      start_timeout: float = 10.0) -> dict:
    """`wmr-cosim plant`: the plant FMUs and their bus bridge on `bus_url`, controllers elsewhere."""
    if out_dir is None:
        return _run_plant(sc, bus_url, None, progress=progress, start_timeout=start_timeout)
    from .run import _commit, _stage

    out_dir = Path(out_dir)
    parse_bus_url(bus_url)
    stage = _stage(out_dir)
    try:
        m = _run_plant(sc, bus_url, stage, progress=progress, start_timeout=start_timeout)
        _commit(stage, out_dir)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return m


# ---------------------------------------------------------------------------------------
# all in one: `wmr-cosim run --realtime`


class _Controllers:
    """One `wmr-cosim controller` OS process per robot; never outlives its owner."""

    def __init__(self, sc: Scenario, scenario_file: Path, bus_url: str, workdir: Path, idle_timeout: float):
        self.sc = sc
        self.workdir = workdir
        self.procs: list[subprocess.Popen] = []
        self.stats_files = [workdir / f"controller{r + 1}.json" for r in range(sc.n_robots)]
        self.err_files = [workdir / f"controller{r + 1}.stderr" for r in range(sc.n_robots)]
        self.cmds = [[sys.executable, "-m", "cosim.cli", "controller", "--scenario", str(scenario_file),
                      "--robot", str(r + 1), "--bus", bus_url, "--idle-timeout", f"{idle_timeout:g}",
                      "--stats", str(self.stats_files[r])] for r in range(sc.n_robots)]

    def start(self) -> None:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        for cmd, errf in zip(self.cmds, self.err_files):
            with open(errf, "wb") as err:
                self.procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                                   stderr=err, env=env))

    def _last_error(self, r: int) -> str:
        try:
            lines = [ln for ln in self.err_files[r].read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1].strip() if lines else ""

    def check(self) -> None:
        """Raise if a controller process has died."""
        for r, p in enumerate(self.procs):
            rc = p.poll()
            if rc is not None and rc != 0:
                why = self._last_error(r).removeprefix("wmr-cosim: error: ") or f"exit code {rc}"
                err = UserError if rc == 2 else RuntimeError  # 2: the child reported a user error
                raise err(f"controller process of {self.sc.robots[r].name} failed: {why}")

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM (the node ends its loop and writes its counters), then SIGKILL what is left."""
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + timeout
        for p in self.procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def collect(self) -> dict[int, dict]:
        self.stop()
        out = {}
        for r, f in enumerate(self.stats_files):
            try:
                out[r] = json.loads(f.read_text())
            except (OSError, ValueError):
                continue
        return out


def run_realtime(sc: Scenario, out_dir: str | Path, *, progress: bool = False, start_timeout: float = 60.0) -> dict:
    """`wmr-cosim run --realtime`: controllers in their own OS processes, the plant loop here.

    virtual://NAME: a python-can-remote server on 127.0.0.1 (free port) carries the bus
    between the processes. remote://... and socketcan://...: that bus (for real hardware
    start the controllers where they run with `wmr-cosim controller` and this machine's
    plant side with `wmr-cosim plant`).
    """
    from bus.url import start_remote_server

    from .run import _commit, _stage

    out_dir = Path(out_dir)
    url = sc.bus.url
    scheme = parse_bus_url(url).scheme
    stage = _stage(out_dir)
    work = Path(tempfile.mkdtemp(prefix="wmr-rt-"))
    server = None
    ctrls: _Controllers | None = None
    try:
        scenario_file = sc.dump_resolved(stage / "scenario.resolved.toml")
        plant_url = None
        if scheme == "virtual":
            # the relay runs in this process; the plant sits on its virtual channel (no websocket hop):
            # 25-30 % less command latency than a relay process with the plant as one more client
            channel = f"wmr-rt-{uuid.uuid4().hex[:8]}"
            server = start_remote_server(0, channel=channel, mode="thread")
            bus_url = server.url
            plant_url = f"virtual://{channel}"
        else:
            bus_url = url
        # children: idle timeout long enough for every one of them to start; they are stopped with SIGTERM
        ctrls = _Controllers(sc, scenario_file, bus_url, work, idle_timeout=max(10.0, start_timeout))
        ctrls.start()
        swi = sys.getswitchinterval()
        if server is not None and plant_url is not None:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        try:
            m = _run_plant(sc, bus_url, stage, progress=progress, start_timeout=start_timeout, check=ctrls.check,
                           collect=ctrls.collect, plant_url=plant_url)
        finally:
            sys.setswitchinterval(swi)
        m["realtime"]["relay"] = (f"python-can-remote on {server.url} (thread of the plant process)"
                                  if server is not None else None)
        write_json_atomic(stage / "metrics.json", m)
        _commit(stage, out_dir)
        return m
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    finally:
        if ctrls is not None:
            ctrls.stop(timeout=3.0)
        if server is not None:
            server.stop()
        shutil.rmtree(work, ignore_errors=True)
