"""Real time: the controller process (`wmr-cosim controller`): one node on a python-can bus.

The overview of real-time mode is `cosim.hil.realtime`'s docstring."""

from __future__ import annotations

import heapq
import math
import signal
import threading
import time
from collections import deque
from pathlib import Path
from typing import Callable

import can
import numpy as np
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.secoc import NONCE_BYTES, PDU_BYTES
from wmr_cosim.bus.timing import frame_time
from wmr_cosim.bus.url import open_bus, parse_bus_url
from wmr_cosim.controller import load_knowledge

from wmr_cosim.errors import UserError
from wmr_cosim.timebase import period_steps

from wmr_cosim.bus.catalog import RejectCounter

from ..parts import faults_of, make_catalog, make_secoc, security_of
from . import rtsetup
from .wallclock import BusLost, loop_gc, selectable, tcp_nodelay
from ..faults import node_fault_counts, process_faults
from ..step.nodeview import ControllerNode, make_node
from .faults import RealtimeFaults
from .handshake import VERSION as HELLO_VERSION, ScenarioMismatch, _HelloTap, handshake_digest, hello_frame
from .endframe import EndCodec, EndTap
from ..records.controller_record import ControllerRecord
from ..records.rundir import (
    write_json_atomic,
)
from .rtsetup import RtOptions
from .common import NoPlant, check_realtime_scenario, close_bus, _first_line
from ..scenario import Scenario



AFTER_RUN_S = 1.0  # a controller whose bus closes this long after the last SYNC ends quietly (exit 0), else BusLost
STEP_JUMP = 50  # a controller process follows a step at most this far ahead of the last one at once (StepPort)
TX_IDLE_S = 3e-4  # a node lets its queued weight segments out after this long without a frame








def _bus_options(bus, rt: RtOptions) -> None:
    """The transport levers of `rt` on an open bus: TCP_NODELAY (python-can-remote clients) and
    the receive spin of a shm:// bus."""
    if rt.nodelay == "on":
        tcp_nodelay(bus)
    if hasattr(bus, "spin_s") and hasattr(bus, "timed_recv_ends"):
        bus.spin_s = rt.bus_spin_us * 1e-6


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

    The first control step of a fresh process loads (or compiles) the node's compiled code:
    far more than one step period. Paid here, before the node announces itself, it cannot
    cost the real node its first deadlines (the robots start 0.2 m behind a moving reference:
    100 ms without commands push the tracking error into its barrier). The copy answers a few
    steps, one of them with a weight exchange, and takes its own weight frames as a
    neighbour's."""
    t = time.perf_counter()
    frames: list[can.Message] = []
    tmp = make_node(sc, r, frames.append, knowledge=knowledge, timer=lambda delay_ns, step: None)
    cat = tmp.cat
    x, y, th, v, w = sc.robots[r].initial_pose()
    offset = int(tmp.ns.Nd.iv[0, 6])  # I_OFFSET: the step of the node's first weight exchange
    for k in sorted({0, 1, 2, offset}):
        tmp.on_message(cat.encode_sync(k))
        tmp.on_message(cat.encode_sensor(r, k, [x, y, th, v, w, 0.0, 0.0, 0.0, 0.0]))
    tmp.on_sensor_deadline(offset + 1)
    if tmp.receiver is not None:
        wid = cat.frame_id("weight", tmp.neighbours[0])
        for m in frames:
            if m.arbitration_id == cat.frame_id("weight", r):
                tmp.on_message(can.Message(arbitration_id=wid, is_extended_id=False, is_fd=True,
                                           bitrate_switch=m.bitrate_switch, data=m.data))
    return time.perf_counter() - t


def _listen_ids(sc: Scenario, r: int, cat: Catalog) -> set[int]:
    """The IDs robot r's controller takes (its node's: SYNC, its sensor frame, its graph neighbours'
    weight segments; and the plant side's HELLO), known before the node is built."""
    nbrs = [j for j in range(sc.n_robots) if sc.graph[r, j] != 0] if sc.run.learning == "cooperative" else []
    return ({cat.frame_id("sync"), cat.frame_id("sensor", r), cat.frame_id("hello", None)}
            | {cat.frame_id("weight", j) for j in nbrs})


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
    segments, the plant side's HELLO and END) as acceptance filters, so other robots' traffic
    costs the node nothing. The node's HELLO goes out at once, before the node is built and
    warmed up (numba's code loaded or compiled: seconds, minutes in an emulated guest); then
    heartbeats (state "ready") and the HELLO every bus.heartbeat_period (at most 0.1 s apart)
    until the first SYNC: the plant side starts the steps once every controller is ready.
    Ends on the plant side's END frame (`cosim.hil.endframe`), on SIGTERM (when run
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
    end = EndTap(EndCodec(cat, hello["hash"], auth=security_of(sc).auth))
    # the HELLO first, before the node's slow warm-up (numba's code loaded or compiled): the plant side
    # sees this controller at once, and waits for its "ready" heartbeats (docs/realtime.md)
    bus = open_bus(bus_url, can_filters=acceptance_filters(_listen_ids(sc, r, cat) | {end.frame_id}))
    try:
        _bus_options(bus, rt)
        try:
            bus.send(hello_frame(cat, r, hello, make_secoc(sc), bytes(NONCE_BYTES)))  # (no session yet)
        except Exception as exc:  # noqa: BLE001 - the bus went away before the run
            raise BusLost(f"{name}: lost the bus {bus_url}: {_first_line(exc)}") from None
        timers = _Timers()
        node = timers.node = make_node(sc, r, lambda m: None, knowledge=knowledge, timer=timers)
        faults = controller_faults(sc, node, lambda m: port.transmit(m, node), lambda off: port.set_offline(node, off))
        tx = PacedTx((lambda m: faults.send(r, m)) if faults is not None else (lambda m: port.transmit(m, node)), cat,
                     period_steps(sc.bus.weight_period, sc.run.dt), bus_share(sc))
        rec = ControllerRecord(sc, node, fault_totals=(lambda: _controller_totals(node, faults))
                               if faults is not None else None) if records_path is not None else None
        node.send = _recording(tx, rec, cat.frame_id("command", r)) if rec is not None else tx
        want = set(node.interested()) | {cat.frame_id("hello", None), end.frame_id}
        if want != _listen_ids(sc, r, cat) | {end.frame_id}:
            bus.set_filters(acceptance_filters(want))
        end.set_secoc(node.ns.secoc)
    except BaseException:
        close_bus(bus)
        raise
    tap = _HelloTap(bus, cat, r, hello, name, bus_url, node)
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

        def on_end(msg: can.Message) -> None:  # checked in the node's session (the plant side's HELLO may
            end.set_secoc(node.ns.secoc)        # have come in this very drain, just before the END)
            end.offer(msg, tap.ok, port.step_seen)

        port.on_end = on_end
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
            if end.ended is not None:
                outcome = "end of run"  # the plant side's END: this run is over (exit 0)
                break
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
                        if tap.secoc is None or tap.ok:  # with authentication: once it has the run's session
                            port.transmit(node.ns.sign(node.cat.encode_heartbeat(r, 0, "ready"),
                                                       PDU_BYTES["heartbeat"]), node)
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
        close_bus(bus)
        stats = _controller_stats(node, name, outcome, syncs, t_first, t_last)
        stats["weight_frames_unsent"] = len(tx.queue)  # still queued when the run ended
        stats["weight_queue_max"] = tx.max_queued
        stats["process_setup"] = setup
        stats["fault_counts"] = node_fault_counts(node, sc.run.dt)
        stats["faults_injected"] = faults.report() if faults is not None else {}
        stats["weight_frames_not_neighbour"] = port.filtered["weight_not_neighbour"] if port is not None else 0
        stats["end"] = end.ended  # the plant side's END obeyed: {"steps", "reason"}, or None
        stats["end_refused"] = end.refused_total  # END frames not obeyed (forged, another run's, ...)
        stats["end_refused_by_reason"] = dict(end.refused)
        if tap.secoc is not None:
            stats["hello_bad_mac"] = tap.bad_hello  # HELLOs without a valid MAC, ignored (docs/security.md)
        stats["events"] = [[int(k), text, level] for k, text, level in node.events]
        stats["fault_events"] = faults.events if faults is not None else []
        if rec is not None:
            rec.save(records_path)  # before the stats: a parent that finds the stats finds the records
        if stats_path is not None:
            write_json_atomic(stats_path, stats)
        # only now: the plant side's SIGTERM after its END (`_Controllers.collect`) can come while this
        # node writes its records; with the handler still set it only sets `stop`, it cannot kill the writes
        if old_handler is not None:
            signal.signal(signal.SIGTERM, old_handler)
    return {k: v for k, v in stats.items() if not isinstance(v, (list, dict))}


class NodePort:
    """One python-can bus shared by the nodes of this process; dispatches frames by ID.

    A frame one local node sends is handed to the other local nodes directly (local
    loopback, as SocketCAN echoes a frame to the other sockets of the host) and goes out
    on the bus once; the bus itself does not echo it back.

    Weight frames of robots none of the local nodes listens to (not a graph neighbour of
    any of them) are counted in ``filtered`` ("weight_not_neighbour"). `set_offline`
    takes a local node off the bus (it receives nothing) and puts it back.

    ``bus=None`` is the port of the lockstep clock's direct transport: the bus model in this
    process delivers every frame itself (`dispatch`), so nothing goes out and nothing waits.
    """

    def __init__(self, bus: can.BusABC | None, nodes: list[ControllerNode]):
        self.bus = bus
        self.nodes = nodes
        self.offline: set[int] = set()
        self.filtered = RejectCounter()
        self.routes: dict[int, list[ControllerNode]] = {}
        self._known = {fid for n in nodes for fid in n.interested()}
        self._route()
        self.catalog = nodes[0].cat if nodes else Catalog()

    def _route(self) -> None:
        self.routes = {}
        for n in self.nodes:
            if id(n) in self.offline:
                continue
            for fid in n.interested():
                self.routes.setdefault(fid, []).append(n)

    def set_offline(self, node: ControllerNode, offline: bool) -> None:
        if offline:
            self.offline.add(id(node))
        else:
            self.offline.discard(id(node))
        self._route()

    def dispatch(self, msg: can.Message, origin: ControllerNode | None = None) -> None:
        targets = self.routes.get(msg.arbitration_id)
        if targets is None:
            kind = self.catalog.kind_of(msg.arbitration_id)
            if kind is None:
                self.catalog.rejects.add("unknown_id")
            elif kind[0] == "weight" and msg.arbitration_id not in self._known:
                self.filtered.add("weight_not_neighbour")
            return
        for node in targets:
            if node is not origin:
                node.on_message(msg)

    def recv_one(self) -> bool:
        """Handle one frame if one is waiting (non-blocking)."""
        if self.bus is None:
            return False
        msg = self.bus.recv(0)
        if msg is None:
            return False
        self.dispatch(msg)
        return True

    def drain(self, timeout: float = 0.0) -> int:
        """Handle every frame waiting on the bus (the first wait up to `timeout`); returns how many."""
        if self.bus is None:
            return 0
        recv = self.bus.recv
        n = 0
        msg = recv(timeout)
        while msg is not None:
            n += 1
            self.dispatch(msg)
            msg = recv(0)
        return n

    def transmit(self, msg: can.Message, origin: ControllerNode | None = None) -> None:
        """Send on the bus and loop back to the other local nodes."""
        if self.bus is not None:
            self.bus.send(msg)
        self.dispatch(msg, origin)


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
        self._end_id = cat.db.get_message_by_name("END").frame_id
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

    on_end: Callable[[can.Message], object] | None = None  # the END frame's receiver (`endframe.EndTap`)

    def dispatch(self, msg: can.Message, origin=None) -> None:
        if origin is not None and len(self.nodes) == 1:
            return  # the local loopback has no other node to reach (its own weights are no foreign frames)
        if origin is None and self.on_end is not None and msg.arbitration_id == self._end_id:
            self.on_end(msg)  # the plant side's END (checked there), never a node's frame
            return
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



