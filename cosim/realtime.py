"""Real-time (HIL) mode: the communication step paced to the wall clock.

The same step as lockstep mode (DESIGN.md "One communication step"), with the bus a
real python-can bus instead of the modelled one and the controllers anywhere on it:

    plant process                                   controller process (one per robot)
    -------------                                   ----------------------------------
    wait until t_k = t0 + k dt (serving frames      NodePort.drain(): on SYNC(k) + own
      in bus.recv, then a 0.3 ms spin)              sensor frame the ControllerNode
    send SYNC(k), every robot's sensor frame   -->  computes and sends CMD(k); at its
    collect CMD(k) until t_k + dt - 0.2 ms     <--  period its weight segments (paced,
      (own ID only, step k or k+1; otherwise the    below); neighbours' segments are
      last command is held: deadline miss; 0 V      folded in as they arrive; sensor
      after [faults] command_timeout)               deadline and hold as in lockstep
    doStep every FMU, record, write bus.log

Pacing. Steps start on the grid t0 + k dt (``time.perf_counter``; nothing drifts). A
step that starts more than dt/2 late (the host stalled the process: on the 2-core CI
VMs a spinning process alone loses 1-10 ms several times a second) re-anchors the grid
at its actual start instead of running a burst of back-to-back steps whose deadlines
have already passed: the simulated plant pauses with the host, the control loop sees no
gap. Such slips are counted and their time reported (the real-time factor drops by
exactly that); the jitter of the late step is still measured against the grid it missed.

Measured per run (metrics.json "realtime"): step start jitter (actual - scheduled)
p50/p90/p99/max in us, deadline misses per robot, stale commands (for an older step: late),
duplicates, commands more than a step ahead, IDs outside the scenario, safe stops,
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
    command, once the node is idle after it, about as fast as the scenario's CAN FD bus
    would carry them and every exchange within one weight period;
  * waits end at their timeout: python-can-remote and SocketCAN buses wait in select();
    the plant's in-process bus is python-can's own VirtualBus; buses that cannot (the
    project's FastVirtualBus: CPython 3.11 SimpleQueue.get(timeout)) are polled.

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

Injected faults (`[faults]` loss, delay, ...) act on lockstep's modelled bus and are
refused here; the reactions (watchdog, sensor wait/hold, neighbour timeout, parity,
re-entry) are the same as in lockstep. The node is built as the master builds it
(`make_controller_node`).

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

from wmr_cosim.bus.catalog import HB_STATES, Catalog
from wmr_cosim.bus.timing import BusScheduler
from wmr_cosim.bus.url import open_bus, parse_bus_url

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
POLL_S = 5e-5  # sleep between polls of a bus that cannot be waited on (see `_selectable`)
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
                         knowledge=None, backend: str = "numba",
                         timer: Callable[[int, int], None] | None = None) -> ControllerNode:
    """Robot r's ControllerNode built as `cosim.master.Cosimulation` builds its nodes: same gains,
    neighbours, weight sender, staggered weight offset, heartbeat period and [faults] reactions
    (sensor wait and hold, neighbour timeout, weight parity, re-entry). `timer(delay_ns, step)`
    schedules `node.on_sensor_deadline(step)` (real time: `_Timers`)."""
    from wmr_cosim.bus.weights import WeightSender
    from wmr_cosim.controller import AdaptiveController

    from .faults import FaultConfig
    from .master import _steps

    run, R, A = sc.run, sc.n_robots, sc.graph
    fc = getattr(sc, "faults", None) or FaultConfig()
    learning = run.learning
    cparams = replace(sc.controller, rho=sc.controller.rho if learning == "cooperative" else 0.0)
    period_steps = max(1, int(round(sc.bus.weight_period / run.dt)))
    hb_steps = int(round(sc.bus.heartbeat_period / run.dt)) if sc.bus.heartbeat_period > 0 else 0
    dt_ns = int(round(run.dt * 1e9))
    wait_ns = int(round(fc.sensor_wait * 1e9)) if fc.sensor_wait > 0 else dt_ns // 2
    if fc.neighbour_timeout > 0:
        nbr_timeout = _steps(fc.neighbour_timeout, run.dt)
    else:  # as the master: three exchanges lost, plus the wait for the next key-frame after a broken delta chain
        key = sc.bus.weight_keyframe_every if sc.bus.weight_encoding == "delta" else 0
        nbr_timeout = (3 + key) * period_steps
    rb = sc.robots[r]
    neighbours = tuple(j for j in range(R) if A[r, j] != 0) if learning == "cooperative" else ()
    learn = learning != "static"
    W0 = knowledge.for_robot(r) if (knowledge is not None and learning == "static") else None
    ctrl = AdaptiveController(cparams, rb.make_trajectory(), run.dt, neighbours={j: A[r, j] for j in neighbours},
                              W0=W0, learn=learn, backend=backend)
    sender = WeightSender.from_config(r, ctrl.W.shape, sc.bus) if (learning == "cooperative" and R > 1) else None
    return ControllerNode(r, ctrl, Catalog(), run.dt, neighbours=neighbours, weight_sender=sender,
                          weight_period_steps=period_steps, weight_offset=(r * period_steps) // R,
                          knowledge_window=run.knowledge_window if learn else None,
                          heartbeat_period_steps=hb_steps, send=send, timer=timer, sensor_wait_ns=wait_ns,
                          sensor_hold_steps=fc.sensor_hold_steps, neighbour_timeout_steps=nbr_timeout,
                          weight_parity=fc.weight_parity, reentry=fc.reentry)


class _Timers:
    """The node's sensor-deadline timers on the wall clock (lockstep: the bus model's timers)."""

    def __init__(self):
        import heapq

        self._heap: list[tuple[float, int]] = []
        self._push, self._pop = heapq.heappush, heapq.heappop
        self.node: ControllerNode | None = None

    def __call__(self, delay_ns: int, step: int) -> None:
        self._push(self._heap, (time.monotonic() + delay_ns * 1e-9, step))

    def wait(self, now: float, longest: float) -> float:
        """How long the loop may block before the next timer is due."""
        return min(longest, max(0.0, self._heap[0][0] - now)) if self._heap else longest

    def fire(self, now: float) -> None:
        h, node = self._heap, self.node
        while h and h[0][0] <= now:
            _, step = self._pop(h)
            if node.done_step < step:  # (the usual case: answered already)
                node.on_sensor_deadline(step)


class PacedTx:
    """A node's transmit path with CAN priorities: weight segments never delay a command.

    Commands and heartbeats go out at once. Weight segments (the lowest-priority bulk
    traffic) wait in a FIFO, let out at a rate of max(`per_step`, ceil(queued / period)) per
    step, fixed when an exchange is queued and kept until the queue is empty; `per_step` is
    the node's share of the frames the scenario's CAN FD bus has free wire time for in a step
    (`bus_share`: 2 at 2 ms, 8 at 5 ms for the paper scenario), so weights come about as soon
    as on lockstep's modelled bus. Each command opens that budget,
    which the controller loop lets out (`release`) once the node has been idle for a moment
    after its command, as a CAN controller's priority queue lets bulk frames out between
    the periodic ones. Every exchange is thus out within one weight period, before the next
    one, at any step size: the paper scenario at 2 ms lets a 147-segment key-frame out at 3
    per step, its 16-segment deltas at 2. Why pace at all: through python-can-remote each
    segment costs ~0.1 ms of the relay's time, and 3 nodes letting whole key-frames out at
    once (or 4 per step) made most commands of the first 70 steps miss their deadline
    (measured). Why not slower: the learning is sensitive to how old the neighbours' weights
    are (a fixed 1 per step fell behind at 5 ms steps; draining over 2 periods put the
    tracking 17 mm off lockstep's, draining over one with deltas at 1 per step 12 mm). The
    same for every interface: the node only sees `send`.
    """

    def __init__(self, transmit: Callable[[can.Message], None], catalog: Catalog, period_steps: int,
                 per_step: int = 1):
        from collections import deque

        self.transmit = transmit
        self.window = max(1, int(period_steps))
        self.per_step = max(1, int(per_step))
        self.rate = 0  # segments per step while the queue drains
        self.budget = 0
        self.queue: deque[can.Message] = deque()
        self.max_queued = 0
        kinds = catalog.kind_map()
        self._weight = {fid for fid, k in kinds.items() if k == "weight"}
        self._command = {fid for fid, k in kinds.items() if k == "command"}

    def __call__(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        if fid in self._weight:
            q = self.queue
            q.append(msg)
            n = len(q)
            if n > self.max_queued:
                self.max_queued = n
            rate = max(self.per_step, -(-n // self.window))
            if rate > self.rate:
                self.rate = rate
            return
        self.transmit(msg)
        if fid in self._command:
            self.budget = self.rate if self.queue else 0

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
        if not q:
            self.rate = 0
        return n


def bus_share(sc: Scenario) -> int:
    """64-byte frames per step one node may send: the step's wire time left by SYNC, the sensor
    frames and the commands (worst-case lengths, `bus.timing`), shared among the robots."""
    from wmr_cosim.bus.timing import frame_time

    b = sc.bus
    cat = Catalog()

    def ft(kind: str) -> float:
        return frame_time(cat.length(kind), b.nominal_bitrate, b.data_bitrate, brs=b.brs)

    R = sc.n_robots
    free = sc.run.dt - ft("sync") - R * (ft("sensor") + ft("command"))
    return max(1, int(free / ft("weight")) // R)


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
    tmp = make_controller_node(sc, r, frames.append, knowledge=knowledge, timer=lambda delay_ns, step: None)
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


def _selectable(bus) -> bool:
    """True if `bus.recv(timeout)` is a wait that ends at its timeout: select() on a file
    descriptor (python-can-remote, SocketCAN) or python-can's own virtual bus (`queue.Queue`).

    Other buses are polled (`recv(0)` and short sleeps). `bus.virtual.FastVirtualBus`
    receives into a `queue.SimpleQueue`, whose `get(timeout)` in CPython 3.11 waits with a
    negative timeout, i.e. until the next frame, when its remaining time has run out by the
    time it re-checks (a sub-millisecond timeout, or the thread preempted at that instant):
    a loop waiting for a frame nobody sends before it sends its own next one hangs there.
    """
    import queue

    from can.interfaces.virtual import VirtualBus

    if isinstance(bus, VirtualBus):
        return type(bus.queue) is queue.Queue
    try:
        return bus.fileno() >= 0
    except Exception:  # noqa: BLE001 - NotImplementedError for buses without a descriptor
        return False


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
    check_realtime_scenario(sc)
    parse_bus_url(bus_url)  # one-line BusURLError before any heavy work
    if sc.run.learning == "static" and knowledge is None:
        from wmr_cosim.controller import load_knowledge
        knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    name = sc.robots[r].name
    port: NodePort | None = None
    period_steps = max(1, int(round(sc.bus.weight_period / sc.run.dt)))
    tx = PacedTx(lambda m: port.transmit(m, node), Catalog(), period_steps, bus_share(sc))
    timers = _Timers()
    node = timers.node = make_controller_node(sc, r, tx, knowledge=knowledge, timer=timers)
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
        can_block = _selectable(bus)
        hb_period = min(0.1, sc.bus.heartbeat_period) if sc.bus.heartbeat_period > 0 else 0.1
        quiet = _QuietGC().__enter__()
        last_sync = node.sync_step
        t_hb = -math.inf
        t_start = time.monotonic()
        while not stop.is_set():
            try:
                wait = timers.wait(time.monotonic(), TX_IDLE_S if tx.pending else 0.05)
                if can_block:
                    got = port.drain(timeout=wait)
                else:
                    got = port.drain(0.0)
                    if not got:
                        time.sleep(min(wait, 2e-4))
                timers.fire(time.monotonic())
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
        "sensor_holds": c["sensor_holds"], "sensor_timeout_steps": c["sensor_timeout_steps"],
        "neighbour_drops": c["neighbour_drops"],
        "run_wall_s": round(t_last - t_first, 3) if t_first is not None else 0.0,
        "counts": {k: int(v) for k, v in c.items()},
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
        from wmr_cosim.plant_fmus.fmu import PlantFMU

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
            from wmr_cosim.plant_fmus.build import default_fmu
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
            from wmr_cosim.bus.log import open_logger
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
        self.stale = np.zeros(R, dtype=np.int64)  # for an older step: came after its deadline
        self.duplicate = np.zeros(R, dtype=np.int64)  # not newer than the last applied one
        self.future = np.zeros(R, dtype=np.int64)  # more than one step ahead (as the lockstep bridge)
        self.foreign_commands = 0
        # watchdog (as the lockstep bridge): 0 V once no valid command came for [faults] command_timeout
        from .faults import FaultConfig
        from .master import _steps

        fc = getattr(sc, "faults", None) or FaultConfig()
        self.cmd_timeout_steps = _steps(fc.command_timeout, self.dt)
        self.safe = [False] * R
        self.safe_stops = 0
        self.zero_voltage_steps = 0
        self.events: list[tuple[float, str, str]] = []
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
        self._can_block = _selectable(bus)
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
        k = self.k
        if step < k:
            self.stale[r] += 1  # missed its step's deadline: the held command stays
            return
        if step <= self.last_cmd_step[r]:
            self.duplicate[r] += 1
            return
        if step > k + 1:
            self.future[r] += 1
            return
        self.u[r, 0] = fr.fields["u_R"]
        self.u[r, 1] = fr.fields["u_L"]
        self.last_cmd_step[r] = step
        if step == k:
            self.cmd_latency[r, k] = time.perf_counter() - self._t_step
        if self.safe[r]:
            self.safe[r] = False
            self.events.append((k * self.dt, f"{self.sc.robots[r].name}: valid command again: leaving the "
                                             "safe stop", "INFO"))

    def _send(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        self.bus.send(msg)
        self._pending_log.append(msg)
        kind = self._kind_of(msg.arbitration_id)
        kname = kind[0] if kind is not None else "other"
        self.frames_seen[kname] = self.frames_seen.get(kname, 0) + 1
        self.sched.enqueue(msg.arbitration_id, len(msg.data), None, None)

    def _recv_until(self, t_until: float) -> can.Message | None:
        """The next frame, or None once the perf_counter passes t_until (see `_selectable`)."""
        recv, pc = self.bus.recv, time.perf_counter
        if self._can_block:
            rem = t_until - pc()
            return recv(rem if rem > 0 else 0.0)
        while True:
            msg = recv(0.0)
            if msg is not None:
                return msg
            rem = t_until - pc()
            if rem <= 0:
                return None
            time.sleep(POLL_S if rem > POLL_S else rem)

    def _drain_now(self) -> None:
        """Handle every frame already received (no waiting)."""
        recv, on = self.bus.recv, self._on_frame
        msg = recv(0.0)
        while msg is not None:
            on(msg)
            msg = recv(0.0)

    def _serve_until(self, t_until: float) -> None:
        """Handle the frames that come until t_until."""
        get, on, pc = self._recv_until, self._on_frame, time.perf_counter
        while pc() < t_until:
            msg = get(t_until)
            if msg is not None:
                on(msg)

    def _wait_until(self, t_target: float) -> None:
        """Serve received frames until t_target - SPIN_S, then busy-wait to t_target."""
        self._serve_until(t_target - SPIN_S)
        pc = time.perf_counter
        while pc() < t_target:
            pass

    # -- start -------------------------------------------------------------------------------
    def wait_for_controllers(self, timeout: float, check: Callable[[], None] | None = None) -> float:
        """Block until every robot's controller has sent a frame; returns the seconds waited."""
        t_start = time.monotonic()
        get, on = self._recv_until, self._on_frame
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
            msg = get(time.perf_counter() + min(0.05, max(1e-3, timeout - (now - t_start))))
            if msg is not None:
                on(msg)
        # frames seen while waiting belong to no step: start the statistics clean
        self._flush_log()
        self.sched = BusScheduler(self.dt_ns, self.sc.bus.nominal_bitrate, self.sc.bus.data_bitrate,
                                  brs=self.sc.bus.brs, kinds=self.cat.kind_map())
        self.frames_seen.clear()
        for a in (self.stale, self.duplicate, self.future):
            a[:] = 0
        self.foreign_commands = 0
        return time.monotonic() - t_start

    # -- main loop -----------------------------------------------------------------------------
    def run(self, check: Callable[[], None] | None = None, check_every_s: float = 0.25) -> None:
        n, dt, R = self.n_steps, self.dt, self.R
        cat, y, u, plants = self.cat, self.y, self.u, self.plants
        get, on, send = self._recv_until, self._on_frame, self._send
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
                    if pc() >= deadline:
                        self._drain_now()  # what came while this thread was held up was in time
                        break
                    msg = get(deadline)
                    if msg is not None:
                        on(msg)
                for r in range(R):
                    if last_cmd[r] < k:
                        self.misses[r] += 1
                        self._watchdog(r, k)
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
            # commands answering the last step arrive after it: drain them (counted as stale, logged)
            self._serve_until(pc() + min(0.05, 5 * dt))
            self._flush_log()
        finally:
            quiet.__exit__()
            if self.loop_wall_s == 0.0:
                self.loop_wall_s = pc() - t_begin
            if self.progress:
                print(file=sys.stderr)

    def _watchdog(self, r: int, k: int) -> None:
        """No command for step k: hold the last one, or 0 V once none came for command_timeout."""
        n = self.cmd_timeout_steps
        if n <= 0:
            return
        if not self.safe[r] and k - self.last_cmd_step[r] >= n:
            self.safe[r] = True
            self.safe_stops += 1
            self.events.append((k * self.dt, f"{self.sc.robots[r].name}: no valid command for "
                                             f"{n * self.dt * 1e3:.0f} ms: 0 V (safe stop)", "WARN"))
        if self.safe[r]:
            self.u[r] = 0.0
            self.zero_voltage_steps += 1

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
            "stale_commands": int(self.stale.sum()),
            "duplicate_commands": int(self.duplicate.sum()),
            "future_commands": int(self.future.sum()),
            "foreign_commands": int(self.foreign_commands),
            "command_timeout_s": self.cmd_timeout_steps * self.dt,
            "safe_stops": int(self.safe_stops),
            "zero_voltage_steps": int(self.zero_voltage_steps),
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
            "stale_commands": int(self.stale.sum()),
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
                  recording_id=f"{sc.run.name}-realtime-{sc.sha256()[:12]}", events=loop.events or None)
        trace.save_npz(stage / "trace.npz")
    if not (stage / "scenario.resolved.toml").exists():
        sc.dump_resolved(stage / "scenario.resolved.toml")
    write_json_atomic(stage / "metrics.json", metrics)


def check_realtime_scenario(sc: Scenario) -> None:
    """Injected faults act on the modelled bus of lockstep mode; a real-time run refuses them (one line)."""
    fc = getattr(sc, "faults", None)
    if fc is not None and fc.injects:
        raise UserError("[faults]: injected faults (loss, delay, duplicate, reorder, bitflip, silent, babble, "
                        "foreign_weights) need the modelled bus of lockstep mode; real-time runs keep only the "
                        "reactions (command_timeout, sensor_wait, sensor_hold_steps, neighbour_timeout, ...)")


def _run_plant(sc: Scenario, bus_url: str, stage: Path | None, *, progress: bool, start_timeout: float,
               check: Callable[[], None] | None = None, collect: Callable[[], dict] | None = None,
               plant_bus: Callable[[], can.BusABC] | None = None) -> dict:
    """The plant loop on `plant_bus()` (default `open_bus(bus_url)`: the URL the controllers use)."""
    check_realtime_scenario(sc)
    t_wall = time.perf_counter()
    bus = plant_bus() if plant_bus is not None else open_bus(bus_url)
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
        self.cmds = [[sys.executable, "-m", "wmr_cosim.cosim.cli", "controller", "--scenario", str(scenario_file),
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
    from wmr_cosim.bus.url import start_remote_server

    from .run import _commit, _stage

    out_dir = Path(out_dir)
    check_realtime_scenario(sc)
    url = sc.bus.url
    scheme = parse_bus_url(url).scheme
    stage = _stage(out_dir)
    work = Path(tempfile.mkdtemp(prefix="wmr-rt-"))
    server = None
    ctrls: _Controllers | None = None
    try:
        scenario_file = sc.dump_resolved(stage / "scenario.resolved.toml")
        plant_bus = None
        if scheme == "virtual":
            # the relay runs in this process; the plant sits on its virtual channel (no websocket hop):
            # 25-30 % less command latency than a relay process with the plant as one more client.
            # python-can's own VirtualBus (queue.Queue): its timed recv ends at its timeout (`_selectable`)
            channel = f"wmr-rt-{uuid.uuid4().hex[:8]}"
            server = start_remote_server(0, channel=channel, mode="thread")
            bus_url = server.url

            def plant_bus():
                from can.interfaces.virtual import VirtualBus
                return VirtualBus(channel=channel, fd=True, preserve_timestamps=True)
        else:
            bus_url = url
        # children: idle timeout long enough for every one of them to start; they are stopped with SIGTERM
        ctrls = _Controllers(sc, scenario_file, bus_url, work, idle_timeout=max(10.0, start_timeout))
        ctrls.start()
        swi = sys.getswitchinterval()
        if server is not None:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        try:
            m = _run_plant(sc, bus_url, stage, progress=progress, start_timeout=start_timeout, check=ctrls.check,
                           collect=ctrls.collect, plant_bus=plant_bus)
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
