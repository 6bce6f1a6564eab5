"""Real-time (HIL) mode: the communication step paced to the wall clock.

The same step as lockstep mode (docs/design.md, "One communication step"), with the bus a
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

The plant side is the one step loop (`cosim.engine.Engine`) under the wall clock
(`cosim.clocks.WallClock`: pacing, slips, the deadline, GC in slack time); its system is
assembled like lockstep's without the in-process nodes (`cosim.assembly.assemble`), and
its bridge is the same `cosim.bridge.PlantBridge`.

Measured per run (metrics.json "realtime"): step start jitter (actual - scheduled)
p50/p90/p99/max in us, deadline misses per robot, stale commands (for an older step: late),
duplicates, commands more than a step ahead, IDs outside the scenario, safe stops,
overruns (a step's work ended after the next step's start), slips, the command latency
SYNC sent -> own command received per robot, the real-time factor, frames seen by kind,
and the modelled CAN FD load/latency of those frames (``bus.timing.BusScheduler`` used
for statistics only: the frames seen in a step are enqueued and the step advanced).

Keeping the loops on time in Python (the levers of `cosim.hil.rtsetup`, `--rt KEY=VALUE`):
  * the bus between the processes of `run --realtime` is shared memory (`bus.shm`, a futex
    wake-up) rather than the python-can-remote relay's two websocket hops;
  * every process runs SCHED_FIFO (plant above controllers) with its memory locked, where the
    OS permits (one line where it does not);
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
    scenario.resolved.toml into ``out_dir`` (if given; the controllers' records stay with
    them: `wmr-cosim controller --records FILE`).
``run_controller_process(sc, robot, bus_url)``
    ``wmr-cosim controller``: one ControllerNode on a NodePort; heartbeats until the first
    SYNC, then runs until SIGTERM or ``idle_timeout`` s without a SYNC.
``run_realtime(sc, out_dir)``
    ``wmr-cosim run --realtime``: for ``virtual://`` scenarios a ``shm://`` bus hosted by this
    process (or, with ``--rt transport=relay``, a python-can-remote relay on 127.0.0.1 in a
    thread of this process, the plant on the relay's virtual channel), one controller OS
    process per robot (``python -m wmr_cosim.cosim.cli controller``) on it, the plant loop
    here. For ``remote://``, ``socketcan://`` and ``shm://`` URLs the same processes on that bus.

Injected faults (`[faults]` loss, delay, ...): the same manipulator as lockstep's, in front of
each process's bus, on that process's own transmissions (`cosim.faults.RealtimeFaults`: the
controllers' `controller_faults`, the plant side's `FaultWallClock`); only a babbler faster
than the wire is refused (`check_realtime_scenario`). The reactions (watchdog, sensor
wait/hold, neighbour timeout, parity, re-entry) are the same as in lockstep. The node is
built as every node is built (`cosim.assembly.make_node`).

Records: each controller process records its own telemetry (`records.controller_record`,
`--records FILE`); `run_realtime` merges the records into the plant side's trace and writes
one recording, knowledge.npz/.json, final_state.npz and consensus_spread
(`merge_controller_records`, `learned_records`, `final_state`). A controller process that
dies during the steps is an ERROR event and a failure of the run (exit 1); before them,
`ControllerDied` (exit 3).

The controller side never looks at the interface type: it gets its bus from
``bus.open_bus(url, can_filters=...)`` and nothing else differs between a virtual bus,
python-can-remote and SocketCAN hardware.
"""
from __future__ import annotations

import dataclasses
import heapq
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import warnings
from collections import deque
from pathlib import Path
from typing import Callable

import can
import numpy as np
from can.interfaces.virtual import VirtualBus
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.timing import frame_time
from wmr_cosim.bus.url import open_bus, parse_bus_url, start_remote_server
from wmr_cosim.controller import Knowledge, load_knowledge

from wmr_cosim.errors import UserError
from wmr_cosim.timebase import period_steps

from ..assembly import assemble, faults_of, make_catalog, make_node
from . import rtsetup
from ..clocks import BusLost, ControllersMissing, WallClock, loop_gc, selectable, tcp_nodelay
from ..engine import Engine
from ..faults import ORIGIN_MASTER, RealtimeFaults, merge_reports, node_fault_counts, process_faults
from .handshake import VERSION as HELLO_VERSION, ScenarioMismatch, handshake_digest, mismatch_text
from ..node import ControllerNode, NodePort
from ..records.sampler import FAULT_SERIES
from ..records.controller_record import ControllerRecord, RecordError, load_record, merge_records
from ..records.metrics import bus_metrics, clean_json, consensus_spread, robot_metrics, run_metrics
from ..records.rundir import (
    commit,
    run_files,
    run_lock,
    stage_dir,
    write_json_atomic,
    write_run_files,
)
from .rtsetup import RtOptions
from ..scenario import Scenario

__all__ = ["BusLost", "ControllerDied", "ControllersMissing", "NoPlant", "PacedTx", "PlantLoop", "ScenarioMismatch", "acceptance_filters",
           "close_bus", "run_controller_process", "run_plant_process", "run_realtime", "warm_up"]

TX_IDLE_S = 3e-4  # a node lets its queued weight segments out after this long without a frame
AFTER_RUN_S = 1.0  # a controller whose bus closes this long after the last SYNC ends quietly (exit 0), else BusLost
COLLECT_S = 30.0  # s the controllers get after the run to write their counters and records (then SIGKILL)
STEP_JUMP = 50  # a controller process follows a step at most this far ahead of the last one at once (StepPort)
SWITCH_INTERVAL_S = 5e-4  # GIL hand-over while the relay's threads share the plant's process (default 5 ms)


class NoPlant(UserError):
    """A controller process saw no SYNC frame within its idle timeout."""


class ControllerDied(UserError):
    """`run --realtime`: a controller process ended (killed, crashed) before the steps began. Not a
    mistake in the input but the loss of part of the run's environment, like `BusLost`: one line,
    exit 3, nothing written. (During the steps a death is an event and a failure of the run, exit 1.)"""

    exit_code = 3


def close_bus(bus) -> None:
    """Shut `bus` down whatever state its connection is in. python-can-remote's shutdown raises
    when the relay has gone away, and python-can would then retry it when the bus object is
    collected at exit, printing a traceback: the bus is marked shut down here either way."""
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - WebsocketClosed, OSError, ...
        sock = getattr(bus, "socket", None)
        try:
            if sock is not None:
                sock.close()
        except Exception:  # noqa: BLE001
            pass
        try:
            can.BusABC.shutdown(bus)
        except Exception:  # noqa: BLE001
            pass


def _bus_options(bus, rt: RtOptions) -> None:
    """The transport levers of `rt` on an open bus: TCP_NODELAY (python-can-remote clients) and
    the receive spin of a shm:// bus."""
    if rt.nodelay == "on":
        tcp_nodelay(bus)
    if hasattr(bus, "spin_s") and hasattr(bus, "timed_recv_ends"):
        bus.spin_s = rt.bus_spin_us * 1e-6


class _HelloTap:
    """A controller's bus until the start-up handshake is done (cosim/hil/handshake.py): it checks the
    plant side's HELLO (another scenario digest: this side's HELLO once more, then
    `ScenarioMismatch`) and refuses a SYNC that comes before it. `send` is the bus's own."""

    def __init__(self, bus, cat: Catalog, r: int, hello: dict, name: str, bus_url: str):
        self.bus = bus
        self.send = bus.send
        self.cat, self.r, self.hello, self.name, self.bus_url = cat, r, hello, name, bus_url
        self.master_id = cat.frame_id("hello", None)
        self.sync_id = cat.frame_id("sync")
        self.ok = False

    def my_hello(self) -> can.Message:
        h = self.hello
        return self.cat.encode_hello(self.r, h["n_robots"], h["dt"], h["hash"], version=h["version"])

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if msg is not None and not self.ok:
            fid = msg.arbitration_id
            if fid == self.master_id:
                fr = self.cat.decode(msg)
                if fr is not None:
                    f = fr.fields
                    if int(f["version"]) != self.hello["version"] or int(f["hash"]) != self.hello["hash"]:
                        self.bus.send(self.my_hello())  # the plant side stops too
                        raise ScenarioMismatch(f"{self.name}: " + mismatch_text(
                            f"the plant side on {self.bus_url}", f, "this controller", self.hello))
                    self.ok = True
            elif fid == self.sync_id:
                raise ScenarioMismatch(f"{self.name}: SYNC on {self.bus_url} before the plant side's HELLO "
                                       "(the plant side runs another version of wmr-cosim?)")
        return msg


# ---------------------------------------------------------------------------------------
# controller side


class _Timers:
    """The node's sensor-deadline timers on the wall clock (lockstep: the bus model's timers)."""

    def __init__(self):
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
    b = sc.bus
    cat = make_catalog(sc)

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
    tmp = make_node(sc, r, frames.append, knowledge=knowledge, timer=lambda delay_ns, step: None)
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


def acceptance_filters(ids) -> list[dict]:
    """python-can `can_filters` passing exactly these 11-bit IDs."""
    return [{"can_id": int(i), "can_mask": 0x7FF, "extended": False} for i in sorted(ids)]


def run_controller_process(sc: Scenario, robot_index0: int, bus_url: str, idle_timeout: float = 5.0, *,
                           stats_path: str | Path | None = None, knowledge=None,
                           stop: threading.Event | None = None, rt: RtOptions | None = None,
                           records_path: str | Path | None = None) -> dict:
    """One robot's controller node on the bus at `bus_url` until the plant stops sending SYNC.

    `rt` (default: from the environment variable WMR_RT, `cosim.hil.rtsetup`): scheduling class,
    affinity, locked memory and the collector policy of this process (`_controller_setup`).

    The bus is opened with the node's IDs (SYNC, its sensor frame, its neighbours' weight
    segments) as acceptance filters, so other robots' traffic costs the node nothing.
    Heartbeats (state "ready") go out every bus.heartbeat_period (at most 0.1 s apart)
    until the first SYNC so that the plant side sees the node. Ends on SIGTERM (when run
    in the main thread), on `stop` being set, or `idle_timeout` s after the last SYNC;
    raises `NoPlant` if no SYNC arrives within `idle_timeout` s of the start. Returns
    the node's counters; `stats_path` also gets them as JSON (with z_max_ratio, w_norm,
    rejects, the fault counters and the node's events) whatever the outcome, and
    `records_path` the node's telemetry (`records.controller_record`), both whole or absent.
    The scenario's injected faults of this controller's transmissions act in front of its
    bus (`controller_faults`).
    """
    r = int(robot_index0)
    if not 0 <= r < sc.n_robots:
        raise UserError(f"robot index {r} outside 0..{sc.n_robots - 1}")
    check_realtime_scenario(sc)
    parse_bus_url(bus_url)  # one-line BusURLError before any heavy work
    rt = rt if rt is not None else rtsetup.from_env()
    if sc.run.learning == "static" and knowledge is None:
        knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    name = sc.robots[r].name
    port: NodePort | None = None
    cat = make_catalog(sc)
    hello = {"version": HELLO_VERSION, "n_robots": sc.n_robots, "dt": sc.run.dt, "hash": handshake_digest(sc)}
    timers = _Timers()
    node = timers.node = make_node(sc, r, lambda m: None, knowledge=knowledge, timer=timers)
    faults = controller_faults(sc, node, lambda m: port.transmit(m, node), lambda off: port.set_offline(node, off))
    tx = PacedTx((lambda m: faults.send(r, m)) if faults is not None else (lambda m: port.transmit(m, node)), cat,
                 period_steps(sc.bus.weight_period, sc.run.dt), bus_share(sc))
    rec = ControllerRecord(sc, node, fault_totals=(lambda: _controller_totals(node, faults))
                           if faults is not None else None) if records_path is not None else None
    node.send = _recording(tx, rec, cat.frame_id("command", r)) if rec is not None else tx
    bus = open_bus(bus_url, can_filters=acceptance_filters(set(node.interested()) | {cat.frame_id("hello", None)}))
    _bus_options(bus, rt)
    tap = _HelloTap(bus, cat, r, hello, name, bus_url)
    stop = stop if stop is not None else threading.Event()
    old_handler = None
    if threading.current_thread() is threading.main_thread():
        old_handler = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    quiet = None
    setup: dict = {}
    outcome = "ended"
    syncs = 0
    t_first = t_last = None
    try:
        warm_up(sc, r, knowledge)
        port = StepPort(tap, [node], faults)  # the tap until the plant side's HELLO has matched
        can_block = selectable(bus)
        hb_period = min(0.1, sc.bus.heartbeat_period) if sc.bus.heartbeat_period > 0 else 0.1
        before = rtsetup.snapshot()
        setup = rtsetup.apply(rt, "controller", bus_url=bus_url)  # after the warm-up: its pages are locked too
        quiet = loop_gc(rt.quiet_gc)
        last_sync = port.step_seen
        t_hb = -math.inf
        t_start = time.monotonic()
        while not stop.is_set():
            try:
                wait = timers.wait(time.monotonic(), TX_IDLE_S if tx.pending else 0.05)
                if faults is not None:
                    wait = faults.wait(time.monotonic(), wait)
                if can_block:
                    got = port.drain(timeout=wait)
                else:
                    got = port.drain(0.0)
                    if not got:
                        time.sleep(min(wait, 2e-4))
                timers.fire(time.monotonic())
                if faults is not None and faults.pending:
                    faults.release()  # delayed frames that are due
                if not got and tx.pending:
                    tx.release()  # idle since the command: the bulk frames may go
            except ScenarioMismatch:
                outcome = "scenario mismatch"
                raise
            except Exception as exc:  # noqa: BLE001 - the bus went away (server stopped, interface down)
                # after the run: no SYNC for a while, none in this very drain (a process held up by the
                # host sees the SYNCs still queued before the close: the bus went away mid-run)
                if t_first is not None and port.step_seen == last_sync and time.monotonic() - t_last > AFTER_RUN_S:
                    outcome = "bus closed after the run"
                    break
                outcome = "bus lost"
                why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise BusLost(f"{name}: lost the bus {bus_url}: {why}") from None
            if tap.ok and port.bus is tap:
                port.bus = bus  # handshake done: frames straight from the bus
            now = time.monotonic()
            if port.step_seen != last_sync:
                last_sync = port.step_seen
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
                    try:
                        port.transmit(node.cat.encode_heartbeat(r, 0, "ready"), node)
                        port.transmit(tap.my_hello(), node)  # the start-up handshake, until the first SYNC
                    except Exception as exc:  # noqa: BLE001 - the bus went away before the run
                        outcome = "bus lost"
                        raise BusLost(f"{name}: lost the bus {bus_url}: {_first_line(exc)}") from None
            elif now - t_last > idle_timeout:
                outcome = "idle"
                break
        else:
            outcome = "stopped"
    finally:
        if quiet is not None:
            quiet.__exit__()
        if setup:
            rtsetup.restore(before, setup)  # a controller run in a thread of a process that goes on
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
        close_bus(bus)
        stats = _controller_stats(node, name, outcome, syncs, t_first, t_last)
        stats["weight_frames_unsent"] = len(tx.queue)  # still queued when the run ended
        stats["weight_queue_max"] = tx.max_queued
        stats["process_setup"] = setup
        stats["fault_counts"] = node_fault_counts(node, sc.run.dt)
        stats["faults_injected"] = faults.report() if faults is not None else {}
        stats["weight_frames_not_neighbour"] = port.filtered["weight_not_neighbour"] if port is not None else 0
        stats["events"] = [[int(k), text, level] for k, text, level in node.events]
        stats["fault_events"] = faults.events if faults is not None else []
        if rec is not None:
            rec.save(records_path)  # before the stats: a parent that finds the stats finds the records
        if stats_path is not None:
            write_json_atomic(stats_path, stats)
    return {k: v for k, v in stats.items() if not isinstance(v, (list, dict))}


class StepPort(NodePort):
    """The controller process's `NodePort`: also follows the plant side's step (SYNC, and the
    node's own sensor frame, which carries it too) before any node sees the frame, so that
    injected faults (`RealtimeFaults.step`) act from the step's start, and so that the loop
    sees the run going on while its node is silenced (`step_seen`)."""

    def __init__(self, bus, nodes, faults=None):
        super().__init__(bus, nodes)
        self.faults = faults
        self.step_seen = -1
        self._ahead = -(1 << 40)
        cat = self.catalog
        self._step_len = {cat.frame_id("sync"): cat.length("sync")}
        self._step_len.update((n.sensor_id, cat.length("sensor")) for n in nodes)
        probe = [cat.encode_sync(0x1234567), *(cat.encode_sensor(n.index, 0x1234567, [0.0] * 9) for n in nodes)]
        self._tail = all(int.from_bytes(bytes(m.data[-4:]), "little") == 0x1234567 for m in probe)

    def _step(self, msg: can.Message) -> int | None:
        """The step a SYNC or sensor frame carries (its last 4 bytes, checked against the catalog at
        start-up), None for a frame of another length."""
        if len(msg.data) != self._step_len[msg.arbitration_id]:
            return None
        if self._tail:
            return int.from_bytes(bytes(msg.data[-4:]), "little")
        fr = self.catalog.decode(msg)
        return int(fr.fields["step"]) if fr is not None else None

    def dispatch(self, msg: can.Message, origin=None) -> None:
        if origin is not None and len(self.nodes) == 1:
            return  # the local loopback has no other node to reach (its own weights are no foreign frames)
        if origin is None and msg.arbitration_id in self._step_len:
            k = self._step(msg)
            if k is not None and k > self.step_seen:
                # a step far ahead (a corrupted step number) counts once a second frame confirms it
                if self.step_seen < 0 or k - self.step_seen <= STEP_JUMP or 0 < k - self._ahead <= STEP_JUMP:
                    self.step_seen = k
                    if self.faults is not None:
                        self.faults.step(k)
                else:
                    self._ahead = k
        super().dispatch(msg, origin)


def controller_faults(sc: Scenario, node: ControllerNode, transmit, set_offline) -> RealtimeFaults | None:
    """Robot `node.index`'s share of the scenario's injected faults (`faults.process_faults`), in
    front of `transmit`; None if the scenario injects none. Seeded from run.seed, stream r + 1."""
    fc = faults_of(sc)
    if not fc.injects:
        return None
    r, dt = node.index, sc.run.dt
    fault_events: list = []  # the manipulator's own events ("controller:NAME goes silent"), as lockstep's
    faults = RealtimeFaults(process_faults(fc, "controller", r, sc.names), seed=sc.run.seed, dt=dt, names=sc.names,
                          catalog=node.cat, weight_shape=node.ctrl.W.shape,
                          event=lambda t, text, level: fault_events.append([round(t, 9), text, level]),
                          set_offline=lambda side, rr, off: set_offline(off), transmit=transmit, stream=(r + 1,))
    faults.events = fault_events
    return faults


def _controller_totals(node: ControllerNode, faults: RealtimeFaults | None) -> dict[str, int]:
    """This controller process's cumulative counters of the recording's fault series."""
    tot = dict(faults.totals()) if faults is not None else {}
    for key in ("sensor_holds", "sensor_timeout_steps", "neighbour_drops"):
        tot[key] = node.counts[key]
    tot["weight_rejects"] = node.receiver.rejects.total if node.receiver is not None else 0
    return tot


def _recording(tx, rec: ControllerRecord, command_id: int):
    """The node's send: `tx`, then the record's sample once the step's command is out."""
    def send(msg: can.Message) -> None:
        tx(msg)
        if msg.arbitration_id == command_id:
            rec.on_command(rec.node.done_step)
    return send


def _exit_text(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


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


class PlantLoop(Engine):
    """The real-time plant side: plants, bridge and sampler (`assemble(nodes=False)`) under the
    `WallClock` on `bus`; the controllers are elsewhere on that bus."""

    def __init__(self, sc: Scenario, bus: can.BusABC, *, fmu_path=None, log_path=None, progress: bool = False,
                 bus_url: str = "", check: Callable[[], None] | None = None, rt: RtOptions | None = None):
        check_realtime_scenario(sc)
        rt = rt or RtOptions()
        system = assemble(sc, nodes=False, fmu_path=fmu_path, log_path=log_path)
        self.clock: WallClock
        clock = FaultWallClock if faults_of(sc).injects else WallClock
        super().__init__(system, clock(system, bus, bus_url=bus_url, check=check, spin_s=rt.spin_s,
                                       quiet_gc=rt.quiet_gc), progress=progress)

    @property
    def trace(self):
        return self.system.sampler.trace

    @property
    def events(self):
        return self.system.bridge.events

    @property
    def cmd_timeout_steps(self) -> int:
        return self.system.bridge.timeout_steps

    def wait_for_controllers(self, timeout: float) -> float:
        return self.clock.wait_for_controllers(timeout)

    def metrics(self, controllers: dict[int, dict] | None = None, wall_s: float | None = None) -> dict:
        """metrics.json: lockstep's per-robot keys where the plant side can compute them, plus "realtime"."""
        s, clock = self.system, self.clock
        sc = s.sc
        controllers = controllers or {}
        k = clock.steps_done
        duration = k * self.dt
        robots = {}
        for r, rb in enumerate(sc.robots):
            cs = controllers.get(r, {})
            z_max = np.asarray(cs.get("z_max_ratio", [math.nan] * 4), dtype=float)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # z, f, f^ are NaN: telemetry is in the controllers
                m = robot_metrics(s.sampler.trace, r, z_max=z_max, violations=0, W=np.full((1, 2), np.nan),
                                  u_peak=s.sampler.u_peak[r], i_peak=s.sampler.i_peak[r], duration=duration,
                                  u_applied_peak=s.sampler.u_applied_peak[r],
                                  commands_applied=k - int(s.bridge.misses[r]))
            m["constraint_violations"] = cs.get("barrier_violations")
            m["w_norm"] = cs.get("w_norm")
            if not cs:
                m["z_max_ratio"] = None
            robots[rb.name] = m
        have_all = len(controllers) == sc.n_robots and all("commands_sent" in c for c in controllers.values())
        bus = bus_metrics(
            s.sched, s.bridge, s.cat.rejects.as_dict(),
            weight_exchanges=(sum(c["weight_exchanges"] for c in controllers.values()) if have_all
                              else int(clock.weight_exchanges.sum())),
            weight_arrays_accepted=(sum(c["weight_arrays_accepted"] for c in controllers.values())
                                    if have_all else None),
            frames=dict(sorted(clock.frames_seen.items())))
        bus["modelled"] = "load and latency of the frames seen, modelled by bus.timing.BusScheduler"
        return run_metrics(sc, steps=k, dt=self.dt, robots=robots, consensus=None, bus=bus,
                           wall_s=clock.loop_wall_s if wall_s is None else wall_s,
                           realtime=clock.report(controllers))

    def close(self) -> None:
        self.system.close()


class FaultWallClock(WallClock):
    """The plant side's `WallClock` with the scenario's plant-side faults in front of its bus
    (`faults.process_faults(..., "plant")`: SYNC and sensor frames, the plant sides' silences,
    babbling nodes and injected weight arrays; `RealtimeFaults`, seeded from run.seed, stream 0).
    Delayed and foreign frames due go out at the step's start, after its sensor frames and at
    its end. The cumulative fault counters feed the trace's fault series, as in lockstep."""

    def __init__(self, system, bus, **kw):
        super().__init__(system, bus, **kw)
        s = system
        sc = s.sc
        self._sensor_of = {s.cat.frame_id("sensor", r): r for r in range(sc.n_robots)}
        self.faults = RealtimeFaults(process_faults(faults_of(sc), "plant", None, sc.names), seed=sc.run.seed,
                                     dt=sc.run.dt, names=sc.names, catalog=s.cat,
                                     weight_shape=(math.prod(sc.controller.rbf.n), 2), event=s.bridge.event,
                                     set_offline=s.set_offline, transmit=super()._send, stream=(0,),
                                     clock=time.perf_counter)
        smp = s.sampler
        smp.fault_totals = self.fault_totals
        smp.fault_rec = np.zeros((smp.trace.capacity, len(FAULT_SERIES)))

    def fault_totals(self) -> list[int]:
        tot = self.faults.totals()
        tot["deadline_misses"] = self.s.bridge.deadline_misses
        tot["zero_voltage_steps"] = self.s.bridge.zero_voltage_steps
        return [tot.get(name, 0) for name in FAULT_SERIES]

    def _send(self, msg: can.Message) -> None:
        r = self._sensor_of.get(msg.arbitration_id)
        if r is not None and self.s.bridge.offline[r]:
            return  # that robot's plant side is off the bus (as lockstep: no frame, not counted)
        self.faults.send(ORIGIN_MASTER, msg)

    def on_frame(self, msg: can.Message) -> None:
        self.faults.inj.observe(msg)
        super().on_frame(msg)

    def begin_step(self, k: int) -> None:
        super().begin_step(k)
        self.faults.step(k)

    def exchange(self, k: int) -> None:
        super().exchange(k)
        self.faults.release()

    def end_step(self, k: int) -> None:
        self.faults.release()
        super().end_step(k)


def check_realtime_scenario(sc: Scenario) -> None:
    """The `[faults]` a real-time run can apply (`cosim.faults.RealtimeFaults`): all of them, each
    process its own transmissions, except what only the modelled bus defines (one line naming
    it): a babbling node faster than the wire carries its frames. In lockstep such a babbler
    "takes every idle moment" of the modelled arbitration; a real-time bus (python-can-remote,
    vcan) has no arbitration to take, so that fault cannot be reproduced there."""
    if sc.bus.topology != "shared":  # bus.topology: the buses of a topology are modelled in lockstep only
        raise UserError(f"bus.topology: {sc.bus.topology!r} runs in lockstep only; a real-time run uses one bus "
                        f"(bus.url)")
    fc = getattr(sc, "faults", None)
    if fc is None or not fc.injects:
        return
    b = sc.bus
    for i, bb in enumerate(fc.babble):
        cap = 1.0 / frame_time(bb.dlc, b.nominal_bitrate, b.data_bitrate, brs=b.brs)
        if bb.rate_hz > cap:
            raise UserError(f"[faults] babble[{i}].rate_hz: {bb.rate_hz:g} Hz is more {bb.dlc}-byte frames than the bus "
                            f"carries ({cap:.0f}/s); such a babbler is defined by lockstep's modelled arbitration "
                            "(it takes every idle moment), which a real-time bus does not have")


def _run_plant(sc: Scenario, bus_url: str, stage: Path | None, *, progress: bool, start_timeout: float,
               check: Callable[[], None] | None = None, collect: Callable[[], dict] | None = None,
               plant_bus: Callable[[], can.BusABC] | None = None,
               started: Callable[[PlantLoop], None] | None = None, rt: RtOptions | None = None,
               setup: dict | None = None, records: Callable[[], dict] | None = None) -> dict:
    """The plant loop on `plant_bus()` (default `open_bus(bus_url)`: the URL the controllers use);
    `started(loop)` is called once every controller is present, before the first step. `rt`: the
    real-time options (`cosim.hil.rtsetup`); `setup`: what `rtsetup.apply` obtained for this process
    (applied here when None); `records()` (after `collect()`) gives the controllers' records to
    merge (`_Controllers.records`)."""
    check_realtime_scenario(sc)
    rt = rt or rtsetup.from_env()
    before = None
    if setup is None:
        before = rtsetup.snapshot()
        setup = rtsetup.apply(rt, "plant", bus_url=bus_url)
    try:
        return _plant_steps(sc, bus_url, stage, progress=progress, start_timeout=start_timeout, check=check,
                            collect=collect, plant_bus=plant_bus, started=started, rt=rt, setup=setup,
                            records=records)
    finally:
        if before is not None:
            rtsetup.restore(before, setup)  # applied here: undone here (the caller may go on)


def _plant_steps(sc: Scenario, bus_url: str, stage: Path | None, *, progress: bool, start_timeout: float,
                 check, collect, plant_bus, started, rt: RtOptions, setup: dict, records) -> dict:
    """`_run_plant` once the process is set up."""
    t_wall = time.perf_counter()
    bus = plant_bus() if plant_bus is not None else open_bus(bus_url)
    _bus_options(bus, rt)
    loop = None
    try:
        log = stage / sc.bus.log if (stage is not None and sc.bus.log) else None
        loop = PlantLoop(sc, bus, log_path=log, progress=progress, bus_url=bus_url, check=check, rt=rt)
        waited = loop.wait_for_controllers(start_timeout)
        if started is not None:
            started(loop)
        if progress:
            print(f"  [{sc.run.name} realtime] controllers of {', '.join(sc.names)} present after {waited:.1f} s; "
                  f"running {sc.run.duration:g} s at dt = {sc.run.dt * 1e3:g} ms", file=sys.stderr)
        lost: BusLost | None = None
        try:
            loop.run()
        except BusLost as exc:  # the relay went away during the steps: keep what was recorded
            lost = exc
            b = loop.system.bridge
            b.event(loop.clock.steps_done * loop.dt, str(exc), "ERROR")
        controllers = collect() if collect is not None else {}
        got = records() if records is not None else None
        extras = merge_controller_records(loop, got["records"]) if got is not None else _plant_fault_series(loop)
        lists = ("events", "fault_events")  # (the events go to the run's events, not into "realtime.controllers")
        metrics = loop.metrics({r: {k: v for k, v in cs.items() if k not in lists} for r, cs in controllers.items()},
                               wall_s=time.perf_counter() - t_wall)
        metrics["complete"] = lost is None
        metrics["realtime"]["options"] = dataclasses.asdict(rt)
        metrics["realtime"]["process_setup"] = {"plant": setup}
        if lost is not None:
            metrics["incomplete_reason"] = str(lost)
        knowledge = None
        if got is not None:
            knowledge = learned_records(sc, got, metrics)
        events = loop.system.all_events() + controller_events(sc, controllers)
        events.sort(key=lambda e: e[0])
        metrics["faults"] = realtime_fault_report(loop, controllers, events)
        final = final_state(loop, got["records"]) if got is not None else None
        # the NN inputs and true f of the last 10 % (lockstep's orbits.npz), with the controllers' records
        orbits = loop.system.sampler.orbits(loop.clock.steps_done * loop.dt) if got and got["records"] else None
        trace = loop.trace
        loop.close()
        if stage is not None:
            write_run_files(stage, sc=sc, trace=trace, metrics=metrics,
                            recording_id=f"{sc.run.name}-realtime-{sc.sha256()[:12]}", events=events,
                            extra_scalars={**(extras or {}), **(loop.clock.rrd_series() or {})} or None,
                            knowledge=knowledge, final=final, orbits=orbits)
        if lost is not None:
            lost.written = stage is not None
            lost.metrics = json.loads(json.dumps(clean_json(metrics)))
            raise lost
        return json.loads(json.dumps(clean_json(metrics)))
    finally:
        if loop is not None:
            loop.close()
        close_bus(bus)


# ---------------------------------------------------------------------------------------
# the controllers' records in the plant side's run directory


def _plant_fault_series(loop: PlantLoop) -> dict[str, tuple]:
    """The plant side's own fault series (FaultWallClock), none without injected faults."""
    smp = loop.system.sampler
    if smp.fault_rec is None:
        return {}
    return {k: v for k, v in smp.fault_series().items() if k in FAULT_SERIES}


def merge_controller_records(loop: PlantLoop, recs: dict[int, dict]) -> dict[str, tuple]:
    """The controllers' series into the plant side's trace (`merge_records`); returns the fault
    series of the recording: the plant side's plus every controller's, per sample."""
    s = loop.system
    plant = _plant_fault_series(loop)
    if not recs:
        return plant
    merged, ctl = merge_records(s.sampler.trace, s.sc, recs, X=s.sampler.X)
    s.sampler.trace = merged
    if plant:
        for name, v in ctl.items():
            t, a = plant[name]
            plant[name] = (t, a + v)
    return plant


def learned_records(sc: Scenario, got: dict, metrics: dict) -> Knowledge | None:
    """From the controllers' records: `consensus_spread` (lockstep's definition, the final W^ of
    every robot), the final weight norms, and W-bar over the knowledge window (the knowledge file
    of learning runs); both only with every robot's record, else metrics.json says which are missing."""
    recs = got["records"]
    metrics["records"] = {"controllers": [sc.robots[r].name for r in sorted(recs)], "missing": got["missing"]}
    if len(recs) != sc.n_robots:
        return None
    metrics["consensus_spread"] = consensus_spread([recs[r]["W"] for r in range(sc.n_robots)])
    if sc.run.learning == "static" or any(int(recs[r]["acc_count"]) == 0 for r in recs):
        return None
    from ..run import knowledge_from  # (the plant side only: the controller processes start lean)

    W_bar = np.stack([recs[r]["acc_sum"] / int(recs[r]["acc_count"]) for r in range(sc.n_robots)])
    return knowledge_from(sc, W_bar, int(recs[0]["acc_count"]))


def final_state(loop: PlantLoop, recs: dict[int, dict]) -> dict | None:
    """final_state.npz as lockstep writes it (FMU outputs and states, every robot's W^ and beta^, the
    step count), with every robot's record; None otherwise."""
    s = loop.system
    R = s.sc.n_robots
    if len(recs) != R:
        return None
    final = {"k": np.array(loop.clock.steps_done), "y": s.y.copy(), "W": np.stack([recs[r]["W"] for r in range(R)]),
             "beta": np.stack([recs[r]["beta"] for r in range(R)])}
    for r, p in enumerate(s.plants):
        final[f"fmu_state_{r}"] = np.frombuffer(p.get_state_bytes(), dtype=np.uint8)
    return final


def controller_events(sc: Scenario, controllers: dict[int, dict]) -> list[tuple[float, str, str]]:
    """The controllers' node events as lockstep lists them: (t, "controller:NAME: text", level)."""
    dt = sc.run.dt
    out = [(round(int(k) * dt, 9), f"controller:{sc.robots[r].name}: {text}", level)
           for r, cs in sorted(controllers.items()) for k, text, level in cs.get("events", [])]
    out += [(float(t), text, level) for cs in controllers.values() for t, text, level in cs.get("fault_events", [])]
    return out


def realtime_fault_report(loop: PlantLoop, controllers: dict[int, dict], events: list) -> dict:
    """metrics.json "faults" with lockstep's keys (`System.fault_report`): what every process
    injected (added up), the plant bridge's reactions, each controller's, the events."""
    s = loop.system
    sc = s.sc
    injected: dict = {}
    if faults_of(sc).injects:
        reps = [loop.clock.faults.report()] if isinstance(loop.clock, FaultWallClock) else []
        injected = merge_reports(reps + [cs.get("faults_injected", {}) for cs in controllers.values()])
    return {
        "injected": injected,
        "plant": s.bridge.report(),
        "controllers": {sc.robots[r].name: cs["fault_counts"] for r, cs in sorted(controllers.items())
                        if "fault_counts" in cs},
        "weight_frames_not_neighbour": sum(int(cs.get("weight_frames_not_neighbour", 0)) for cs in controllers.values()),
        "neighbour_timeout_s": s.timing.neighbour_timeout_steps * sc.run.dt,
        "events": [{"t": t, "level": lv, "text": text} for t, text, lv in events[:1000]],
        "events_total": len(events) + s.bridge.events_dropped,
    }


def run_plant_process(sc: Scenario, bus_url: str, out_dir: str | Path | None = None, *, progress: bool = False,
                      start_timeout: float = 10.0) -> dict:
    """`wmr-cosim plant`: the plant FMUs and their bus bridge on `bus_url`, controllers elsewhere."""
    if out_dir is None:
        return _run_plant(sc, bus_url, None, progress=progress, start_timeout=start_timeout)
    out_dir = Path(out_dir)
    parse_bus_url(bus_url)
    with run_lock(out_dir):
        stage = stage_dir(out_dir)
        try:
            m = _run_plant(sc, bus_url, stage, progress=progress, start_timeout=start_timeout)
            commit(stage, out_dir, run_files(sc))
        except BusLost as exc:
            if not exc.written:
                shutil.rmtree(stage, ignore_errors=True)
                raise
            commit(stage, out_dir, run_files(sc))  # what was recorded, marked incomplete
            raise _incomplete(exc, out_dir) from None
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return m


def _incomplete(exc: BusLost, out_dir: Path) -> BusLost:
    """The same one line, saying where the incomplete run directory is."""
    new = BusLost(f"{exc}; {out_dir} holds the {exc.steps} steps done, marked incomplete", steps=exc.steps)
    new.written = True
    new.metrics = getattr(exc, "metrics", None)
    return new


# ---------------------------------------------------------------------------------------
# all in one: `wmr-cosim run --realtime`


class _Controllers:
    """One `wmr-cosim controller` OS process per robot; never outlives its owner."""

    def __init__(self, sc: Scenario, scenario_file: Path, bus_url: str, workdir: Path, idle_timeout: float,
                 rt: RtOptions | None = None):
        self.sc = sc
        self.rt = rt or RtOptions()
        self.workdir = workdir
        self.procs: list[subprocess.Popen] = []
        self.stats_files = [workdir / f"controller{r + 1}.json" for r in range(sc.n_robots)]
        self.record_files = [workdir / f"controller{r + 1}.npz" for r in range(sc.n_robots)]
        self.err_files = [workdir / f"controller{r + 1}.stderr" for r in range(sc.n_robots)]
        self.loop: PlantLoop | None = None  # set once the run has started (`tolerate`)
        self.died: dict[int, str] = {}  # robot -> why, for processes that died during the run
        self.died_t: dict[int, float] = {}  # robot -> simulated time the death was noticed [s]
        self.cmds = [[sys.executable, "-m", "wmr_cosim.cosim.cli", "controller", "--scenario", str(scenario_file),
                      "--robot", str(r + 1), "--bus", bus_url, "--idle-timeout", f"{idle_timeout:g}",
                      "--stats", str(self.stats_files[r]), "--records", str(self.record_files[r])]
                     for r in range(sc.n_robots)]

    def start(self) -> None:
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[rtsetup.ENV] = self.rt.env()  # the same levers in every controller process
        for r, (cmd, errf) in enumerate(zip(self.cmds, self.err_files)):
            with open(errf, "wb") as err:
                try:
                    self.procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                                       stderr=err, env=env))
                except OSError as exc:  # (the interpreter not executable for this user, no processes left, ...)
                    raise ControllerDied(f"controller process of {self.sc.robots[r].name} cannot start: "
                                         f"{cmd[0]}: {exc.strerror or exc}; nothing written") from None

    def _last_error(self, r: int) -> str:
        try:
            lines = [ln for ln in self.err_files[r].read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1].strip() if lines else ""

    def tolerate(self, loop: PlantLoop) -> None:
        """From now on (every controller was present) a dying controller is an event, not an abort:
        the plant bridge's watchdog stops its robot and the other robots go on."""
        self.loop = loop

    def check(self) -> None:
        """Before the run: raise if a controller process has died. During it: record the death
        (an ERROR event at the current step, once per robot)."""
        for r, p in enumerate(self.procs):
            rc = p.poll()
            if rc is None or rc == 0 or r in self.died:
                continue
            why = self._last_error(r).removeprefix("wmr-cosim: error: ") or _exit_text(rc)
            name = self.sc.robots[r].name
            if self.loop is None:
                err = UserError if rc == 2 else ControllerDied  # 2: the child reported a user error
                raise err(f"controller process of {name} failed before the run: {why}; nothing written")
            self.died[r] = why
            b = self.loop.system.bridge
            self.died_t[r] = b.k * b.dt
            b.event(b.k * b.dt, f"{name}: controller process died ({why}); the watchdog stops the robot", "ERROR")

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

    def failures(self) -> list[str]:
        """One line per controller process that died during the run (metrics.json "failures")."""
        return [f"{self.sc.robots[r].name}: controller process died at t = {self.died_t[r]:.3f} s ({why}); "
                "the watchdog stopped the robot, the others ran on" for r, why in sorted(self.died.items())]

    def records(self) -> dict:
        """The controllers' records (`records.controller_record`), after `collect`: {"records": {r: arrays},
        "missing": {name: why}}; a dead controller's record is missing (it writes it on its way out)."""
        recs, missing = {}, {}
        for r, f in enumerate(self.record_files):
            name = self.sc.robots[r].name
            try:
                recs[r] = load_record(f, self.sc, r)
            except RecordError as exc:
                missing[name] = f"controller process died ({self.died[r]})" if r in self.died else str(exc)
        return {"records": recs, "missing": missing}

    def collect(self) -> dict[int, dict]:
        self.stop(timeout=COLLECT_S)
        out = {}
        for r, f in enumerate(self.stats_files):
            try:
                out[r] = json.loads(f.read_text())
            except (OSError, ValueError):
                continue
        return out


def run_realtime(sc: Scenario, out_dir: str | Path, *, progress: bool = False, start_timeout: float = 60.0,
                 rt: RtOptions | None = None) -> dict:
    """`wmr-cosim run --realtime`: controllers in their own OS processes, the plant loop here.

    virtual://NAME: shared-memory rings (`bus.shm`, hosted by this process; `rt.transport`
    "shm", the default) or a python-can-remote server on 127.0.0.1 (free port; "relay") carry
    the bus between the processes. remote://..., socketcan://... and shm://...: that bus (for
    real hardware start the controllers where they run with `wmr-cosim controller` and this
    machine's plant side with `wmr-cosim plant`). `rt`: the levers of `cosim.hil.rtsetup`.
    """
    out_dir = Path(out_dir)
    check_realtime_scenario(sc)
    parse_bus_url(sc.bus.url)
    with run_lock(out_dir):
        return _run_realtime(sc, out_dir, progress=progress, start_timeout=start_timeout, rt=rt or RtOptions())


def _quiet_relay_threads() -> None:
    """The relay thread that feeds a client whose connection broke (a controller process killed
    mid-run) ends with an OSError, which Python would print as a traceback into the run's stderr;
    the run reports that death itself (an ERROR event, one line). Other threads' exceptions print
    as before."""
    hook = threading.excepthook
    if getattr(hook, "wmr_quiet_relay", False):
        return

    def quiet(args):
        if (args.thread is not None and args.thread.name.endswith("(_send_to_client)")
                and issubclass(args.exc_type, OSError)):
            return
        hook(args)
    quiet.wmr_quiet_relay = True
    threading.excepthook = quiet


def _shm_host(sc: Scenario, name: str | None = None):
    """A shm:// bus hosted by this process for the run's controllers and plant (`bus.shm`)."""
    from wmr_cosim.bus.shm import ShmHost, shm_available

    ok, why = shm_available()
    if not ok:
        raise UserError(f"--rt transport=shm: {why} (use --rt transport=relay)")
    if name is None:
        name = re.sub(r"[^A-Za-z0-9_.\-]", "_", sc.run.name[:40]) + f"-{uuid.uuid4().hex[:8]}"
    try:
        return ShmHost(name)
    except can.CanError as exc:
        raise UserError(f"bus.url shm://{name}: {exc}") from None


def _shm_hosted(name: str) -> bool:
    from wmr_cosim.bus.shm import shm_path

    return os.path.exists(shm_path(name))


def _run_realtime(sc: Scenario, out_dir: Path, *, progress: bool, start_timeout: float, rt: RtOptions) -> dict:
    url = sc.bus.url
    scheme = parse_bus_url(url).scheme
    stage = stage_dir(out_dir)
    work = Path(tempfile.mkdtemp(prefix="wmr-rt-"))
    server = None
    host = None
    ctrls: _Controllers | None = None
    setup = before = None
    try:
        # before the relay's threads and the controllers start: with SCHED_RESET_ON_FORK they start
        # SCHED_OTHER (the controllers set themselves up after their warm-up)
        before = rtsetup.snapshot()
        setup = rtsetup.apply(rt, "plant", bus_url=url, quiet=not progress)
        scenario_file = sc.dump_resolved(stage / "scenario.resolved.toml")
        plant_bus = None
        if scheme == "virtual" and rt.transport == "shm":
            host = _shm_host(sc)
            bus_url = host.url
        elif scheme == "shm" and not _shm_hosted(parse_bus_url(url).channel):
            host = _shm_host(sc, parse_bus_url(url).channel)  # nobody hosts shm://NAME: this run does
            bus_url = url
        elif scheme == "virtual":
            # the relay runs in this process; the plant sits on its virtual channel (no websocket hop):
            # 25-30 % less command latency than a relay process with the plant as one more client.
            # python-can's own VirtualBus (queue.Queue): its timed recv ends at its timeout (`selectable`)
            channel = f"wmr-rt-{uuid.uuid4().hex[:8]}"
            _quiet_relay_threads()
            server = start_remote_server(0, channel=channel, mode="thread")
            bus_url = server.url

            def plant_bus():
                return VirtualBus(channel=channel, fd=True, preserve_timestamps=True)
        else:
            bus_url = url
        # children: idle timeout long enough for every one of them to start; they are stopped with SIGTERM
        ctrls = _Controllers(sc, scenario_file, bus_url, work, idle_timeout=max(10.0, start_timeout), rt=rt)
        ctrls.start()
        swi = sys.getswitchinterval()
        if server is not None:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        lost: BusLost | None = None
        try:
            m = _run_plant(sc, bus_url, stage, progress=progress, start_timeout=start_timeout, check=ctrls.check,
                           collect=ctrls.collect, plant_bus=plant_bus, started=ctrls.tolerate, rt=rt, setup=setup,
                           records=ctrls.records)
        except BusLost as exc:  # a remote:// or socketcan:// bus that went away (the relay thread here cannot)
            if not exc.written:
                raise
            lost, m = exc, exc.metrics
        finally:
            sys.setswitchinterval(swi)
        m["realtime"]["controller_processes_died"] = {sc.robots[r].name: why for r, why in sorted(ctrls.died.items())}
        m["failures"] = list(m.get("failures", [])) + ctrls.failures()  # the run did not do what was asked: exit 1
        m["realtime"]["relay"] = (f"python-can-remote on {server.url} (thread of the plant process)"
                                  if server is not None else
                                  f"{host.url} (shared memory, hosted by the plant process)" if host is not None else None)
        _controller_setups(m, ctrls, progress)
        write_json_atomic(stage / "metrics.json", m)
        commit(stage, out_dir, run_files(sc))
        if lost is not None:
            raise _incomplete(lost, out_dir) from None
        return m
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    finally:
        if ctrls is not None:
            ctrls.stop(timeout=3.0)
        if setup is not None:
            rtsetup.restore(before, setup)  # this process goes on: no FIFO, no locked memory any more
        if server is not None:
            server.stop()
        if host is not None:
            host.stop()
        shutil.rmtree(work, ignore_errors=True)


def _controller_setups(m: dict, ctrls: _Controllers, progress: bool) -> None:
    """The controllers' `rtsetup.apply` results into realtime.process_setup; what the OS refused them, one line."""
    rt = m["realtime"]
    ps = rt.setdefault("process_setup", {})
    notes = set()
    for name, cs in (rt.get("controllers") or {}).items():
        if "process_setup" in cs:
            ps[name] = cs["process_setup"]
            notes.update(cs["process_setup"].get("notes") or ())
    if notes and progress:
        print("wmr-cosim: controllers' real-time set-up: " + "; ".join(sorted(notes)), file=sys.stderr)
