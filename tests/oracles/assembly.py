"""Scenario -> system of the former Python co-simulation (the oracle of the compiled one, `cosim.step.system`).

libcosim's `inject_system_structure` habit: a resolved `Scenario` goes in, a `System`
comes out, and nothing else in the project constructs these parts:

* the catalog (`Catalog.for_bus`: every `[bus]` field honoured, BRS included, for every
  frame kind and every node);
* the plants (`PlantFMU` instances of the WMRPlant FMU, parameters and initial poses
  from the scenario);
* the plant bridge (`cosim.bridge.PlantBridge`: acceptance window, watchdog, events);
* the bus model / frame statistics (`bus.timing.BusScheduler`);
* the controller nodes (`make_node`: gains, neighbours, weight sender, staggered weight
  offset, heartbeat period, [faults] reactions; the real-time controller process builds
  its one node with it too);
* the fault manipulator (`cosim.faults.FaultInjector`, only if the scenario injects);
* the sampler and trace (`records.sampler.Sampler`);
* the CAN logger (`bus.log.open_logger`, one channel-name rule for every clock; lockstep logs
  stamped `bus.logtime.LOG_EPOCH` + t, as the compiled step's).

`assemble(sc, nodes=True)` is the lockstep system: the nodes run in this process and
send into the modelled bus at the bus time of the event they react to (`System.now`); the
bus model hands every delivered frame to its receivers directly (no python-can bus in the
loop; `transport="python-can"` keeps the old path through two virtual buses as a reference).
`assemble(sc, nodes=False)` is the plant side of a real-time run: plants, bridge,
sampler and logger; the controllers are elsewhere on the bus. Buses come from
`bus_factory(url)` (default `bus.open_bus`).
"""
from __future__ import annotations

import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import can
import numpy as np
from wmr_cosim.bus import open_bus
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.log import log_channel, open_logger
from wmr_cosim.bus.logtime import LOG_EPOCH
from wmr_cosim.bus.topology import log_names, segment_index, segments
from wmr_cosim.controller import AdaptiveController, Knowledge
from wmr_cosim.plant_fmus.build import default_fmu
from wmr_cosim.plant_fmus.fmu import PlantFMU

from wmr_cosim.timebase import to_ns

from wmr_cosim.cosim.parts import (check_lockstep_url, faults_of, make_catalog, make_secoc, node_timing,
                                      security_of, NodeTiming)
from wmr_cosim.cosim.faults import node_fault_counts
from wmr_cosim.cosim.records.sampler import FAULT_SERIES, Sampler
from wmr_cosim.cosim.scenario import Scenario, ScenarioError

from .bridge import PlantBridge
from .faults import FaultInjector
from .network import BusNetwork
from .node import ControllerNode, NodePort
from .timing import BusScheduler
from .weights import WeightSender

TRANSPORTS = ("direct", "python-can")  # lockstep frame paths (`assemble`)
REALTIME_WRITE_FRAMES = 256  # the real-time plant side's log writes: ~20 kB of text, well under 1 ms to compress

__all__ = ["System", "assemble", "TRANSPORTS", "check_lockstep_url", "make_node", "make_catalog", "make_scheduler",
           "make_network", "node_timing", "NodeTiming"]






def make_bridge(sc: Scenario, cat: Catalog) -> PlantBridge:
    sec = security_of(sc)
    return PlantBridge(sc.names, cat, sc.run.dt, node_timing(sc).command_timeout_steps, conflict=sec.conflict,
                       u_max=sec.command_u_max, secoc=make_secoc(sc))


def make_scheduler(sc: Scenario, cat: Catalog) -> BusScheduler:
    b = sc.bus
    return BusScheduler(to_ns(sc.run.dt), b.nominal_bitrate, b.data_bitrate, brs=b.brs, kinds=cat.kind_map())


def make_network(sc: Scenario, cat: Catalog) -> BusNetwork:
    """The buses of a multi-bus `bus.topology` (bus/topology.py), one BusScheduler each. A frame's
    bus follows from its kind and robot; everything else (weights, heartbeats, HELLO, frames of
    robots the scenario does not have, IDs outside the catalog from a babbling node) goes on
    the first bus, the shared one."""
    segs = segments(sc.n_robots, sc.bus.topology)
    table: dict[int, int | None] = {}
    for fid in cat.kind_map():
        kind, robot = cat.kind_of(fid)
        if kind == "sync":
            table[fid] = None
        elif kind in segs[1].kinds and robot is not None and robot < sc.n_robots:
            table[fid] = segment_index(segs, kind, robot)  # a robot's own frames: its local bus
    get = table.get
    return BusNetwork([make_scheduler(sc, cat) for _ in segs], [s.name for s in segs], lambda fid: get(fid, 0),
                      [i for i, s in enumerate(segs) if s.carries_steps],
                      copy_item=lambda item: (item[0], _copy_frame(item[1])),
                      wire_robot=[s.robots[0] if s.carries_steps else None for s in segs])


def _copy_frame(msg: can.Message) -> can.Message:
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, data=bytes(msg.data),
                       is_extended_id=msg.is_extended_id, is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                       channel=msg.channel)


class LogGroup:
    """The logs of a network's buses as one listener for `System.close` (each bus writes its own)."""

    def __init__(self, loggers: list):
        self.loggers = loggers

    def on_message_received(self, msg: can.Message) -> None:  # pragma: no cover - the clock writes per bus
        raise TypeError("a multi-bus log is written per bus")

    def stop(self) -> None:
        for lg in self.loggers:
            lg.stop()





def make_node(sc: Scenario, r: int, send: Callable[[can.Message], None], *,
              timer: Callable[[int, int], None] | None = None, knowledge: Knowledge | None = None,
              backend: str = "numba") -> ControllerNode:
    """Robot r's controller node: the one construction for every clock and process.

    `send(msg)` takes the node's frames; `timer(delay_ns, step)` schedules
    `node.on_sensor_deadline(step)`; `knowledge` is W-bar for static runs."""
    run, R, A = sc.run, sc.n_robots, sc.graph
    fc = faults_of(sc)
    tm = node_timing(sc)
    learning = run.learning
    cparams = replace(sc.controller, rho=sc.controller.rho if learning == "cooperative" else 0.0)
    neighbours = tuple(j for j in range(R) if A[r, j] != 0) if learning == "cooperative" else ()
    learn = learning != "static"
    W0 = knowledge.for_robot(r) if (knowledge is not None and learning == "static") else None
    ctrl = AdaptiveController(cparams, sc.robots[r].make_trajectory(), run.dt,
                              neighbours={j: A[r, j] for j in neighbours}, W0=W0, learn=learn, backend=backend)
    secoc = make_secoc(sc)
    cat = make_catalog(sc)
    sender = (WeightSender.from_config(r, ctrl.W.shape, sc.bus, catalog=cat, secoc=secoc)
              if (learning == "cooperative" and R > 1) else None)
    period = tm.weight_period_steps
    return ControllerNode(r, ctrl, cat, run.dt, neighbours=neighbours, weight_sender=sender,
                          weight_period_steps=period, weight_offset=(r * period) // R,
                          knowledge_window=run.knowledge_window if learn else None,
                          heartbeat_period_steps=tm.heartbeat_period_steps, send=send, timer=timer,
                          sensor_wait_ns=tm.sensor_wait_ns, sensor_hold_steps=fc.sensor_hold_steps,
                          neighbour_timeout_steps=tm.neighbour_timeout_steps, weight_parity=fc.weight_parity,
                          reentry=fc.reentry, secoc=secoc, u_limit=security_of(sc).command_u_max)


@dataclass(eq=False)
class System:
    """Everything one co-simulation is made of (see the module docstring)."""
    sc: Scenario
    cat: Catalog
    plants: list[PlantFMU]
    y: np.ndarray  # (R, 9) latest FMU outputs
    bridge: PlantBridge
    sched: BusScheduler
    sampler: Sampler
    logger: can.Listener | None
    url: str
    timing: NodeTiming
    buses: list = field(default_factory=list)  # opened here, shut down by close()
    nodes: list[ControllerNode] = field(default_factory=list)
    node_port: NodePort | None = None
    faults: FaultInjector | None = None
    master_bus: can.BusABC | None = None
    now: int = 0  # bus time [ns] of the event the in-process nodes are reacting to

    @property
    def trace(self):
        return self.sampler.trace

    def set_offline(self, side: str, r: int, offline: bool) -> None:
        """Take robot r's controller node or plant side off the bus (injected silence) and back."""
        if side == "controller":
            self.node_port.set_offline(self.nodes[r], offline)
        else:
            self.bridge.offline[r] = offline

    def fault_totals(self) -> list[int]:
        """Cumulative fault counters in `FAULT_SERIES` order (the recording's /extra series)."""
        tot = self.faults.totals() if self.faults is not None else {}
        tot["deadline_misses"] = self.bridge.deadline_misses
        tot["zero_voltage_steps"] = self.bridge.zero_voltage_steps
        for key in ("sensor_holds", "sensor_timeout_steps", "neighbour_drops"):
            tot[key] = sum(n.counts[key] for n in self.nodes)
        tot["weight_rejects"] = sum(n.receiver.rejects.total for n in self.nodes if n.receiver is not None)
        return [tot.get(name, 0) for name in FAULT_SERIES]

    def all_events(self) -> list[tuple[float, str, str]]:
        """Bridge, manipulator and node events, by time: (t [s], text, level)."""
        dt = self.sc.run.dt
        ev = [(round(t, 9), text, level) for t, text, level in self.bridge.events]
        for n, rb in zip(self.nodes, self.sc.robots):
            ev.extend((round(k * dt, 9), f"controller:{rb.name}: {text}", level) for k, text, level in n.events)
        ev.sort(key=lambda e: e[0])
        return ev

    def fault_report(self) -> dict:
        """The `faults` section of metrics.json: what was injected, how the bridge and nodes reacted."""
        dt = self.sc.run.dt
        ctrls = {rb.name: node_fault_counts(n, dt) for n, rb in zip(self.nodes, self.sc.robots)}
        events = self.all_events()
        return {
            "injected": self.faults.report() if self.faults is not None else {},
            "plant": self.bridge.report(),
            "controllers": ctrls,
            "weight_frames_not_neighbour": self.node_port.filtered["weight_not_neighbour"] if self.node_port else 0,
            "neighbour_timeout_s": self.timing.neighbour_timeout_steps * dt,
            "events": [{"t": t, "level": lv, "text": text} for t, text, lv in events[:1000]],
            "events_total": len(events) + self.bridge.events_dropped + sum(n.counts["events_dropped"]
                                                                           for n in self.nodes),
        }

    def close(self) -> None:
        for p in self.plants:
            try:
                p.close()
            except Exception:  # noqa: BLE001 - closing must not mask the run's own outcome
                pass
        self.plants = []
        for b in self.buses:
            try:
                b.shutdown()
            except Exception:  # noqa: BLE001
                pass
        self.buses = []
        if self.logger is not None:
            self.logger.stop()
            self.logger = None


def assemble(sc: Scenario, *, nodes: bool = True, bus_factory: Callable[[str], can.BusABC] = open_bus,
             fmu_path: str | Path | None = None, knowledge: Knowledge | None = None,
             log_path: str | Path | None = None, log_append: bool = False, backend: str = "numba",
             transport: str = "direct") -> System:
    """Build the system of `sc` (module docstring). `nodes=False`: the real-time plant side.

    `transport` (lockstep only): "direct" hands each delivered frame object to its receivers
    (`NodePort` without a bus, the bridge) in this process; "python-can" sends it through a
    pair of python-can virtual buses first, as before (the reference: same frames, same order,
    same results, bit for bit; tests/test_fast_lockstep.py)."""
    run, R = sc.run, sc.n_robots
    if nodes:
        check_lockstep_url(sc.bus.url)
    cat = make_catalog(sc)
    tm = node_timing(sc)
    fmu = Path(fmu_path) if fmu_path is not None else default_fmu()
    plants = []
    for rb in sc.robots:
        x, y, th, v, w = rb.initial_pose()
        plants.append(PlantFMU(fmu, params=asdict(rb.plant), x0=x, y0=y, theta0=th, v0=v, omega0=w, name=rb.name))
    ys = np.array([p.outputs() for p in plants])
    bridge = make_bridge(sc, cat)
    multi = sc.bus.topology != "shared"
    if multi and not nodes:
        raise ScenarioError("bus.topology", f"{sc.bus.topology!r} runs in lockstep only (real-time runs use one bus)")
    sched = make_network(sc, cat) if multi else make_scheduler(sc, cat)
    url = sc.bus.url
    buses: list = []
    logger = None
    epoch = LOG_EPOCH if nodes else 0  # lockstep: simulated seconds after the epoch; real time: Unix time
    try:
        if log_path is not None and multi:
            names = log_names(Path(log_path).name, sc.n_robots, sc.bus.topology)
            sched.loggers = []
            logger = LogGroup(sched.loggers)
            for name, bus_name in zip(names, sched.names):
                sched.loggers.append(open_logger(Path(log_path).parent / name, f"{log_channel(url)}-{bus_name}",
                                                 append=log_append, python_can=transport == "python-can",
                                                 epoch=epoch))
        elif log_path is not None:
            logger = open_logger(log_path, log_channel(url), append=log_append, python_can=transport == "python-can",
                                 write_frames=0 if nodes else REALTIME_WRITE_FRAMES, epoch=epoch)
        if not nodes:
            sampler = Sampler(sc, trajectories=[rb.make_trajectory() for rb in sc.robots], sched=sched,
                              mode="realtime")
            return System(sc, cat, plants, ys, bridge, sched, sampler, logger, url, tm)
        if transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, not {transport!r}")
        master_bus = node_bus = None
        if transport == "python-can":  # the reference path: every frame through python-can's virtual bus
            url = f"{url}-{uuid.uuid4().hex[:8]}"  # private channel: runs in one process never mix
            master_bus = bus_factory(url)
            buses.append(master_bus)
            node_bus = bus_factory(url)
            buses.append(node_bus)
        system = System(sc, cat, plants, ys, bridge, sched, None, logger, url, tm, buses=buses,
                        master_bus=master_bus)
        fc = faults_of(sc)
        enqueue = sched.enqueue
        for r in range(R):
            system.nodes.append(make_node(sc, r, _modelled_send(system, r, fc.injects), timer=_modelled_timer(system, r),
                                          knowledge=knowledge, backend=backend))
        system.node_port = NodePort(node_bus, system.nodes)
        if fc.injects:
            system.faults = FaultInjector(fc, seed=run.seed, dt=run.dt, names=sc.names, catalog=cat, enqueue=enqueue,
                                          weight_shape=system.nodes[0].ctrl.W.shape, event=bridge.event,
                                          set_offline=system.set_offline)
        system.sampler = Sampler(sc, trajectories=[n.ctrl.traj for n in system.nodes], nodes=system.nodes,
                                 sched=sched, fault_totals=system.fault_totals if fc.injects else None,
                                 n_weights=system.nodes[0].ctrl.W.shape[0], bridge=bridge)
        return system
    except BaseException:
        for p in plants:
            p.close()
        for b in buses:
            b.shutdown()
        if logger is not None:
            logger.stop()
        raise


def _modelled_send(system: System, r: int, through_faults: bool):
    """Node r's frames enter its controller's transmit queue in the bus model at `system.now`."""
    if through_faults:
        def send(msg: can.Message) -> None:
            system.faults.send(r, msg, system.now)
        return send
    enqueue = system.sched.enqueue

    def send(msg: can.Message) -> None:
        enqueue(msg.arbitration_id, len(msg.data), system.now, (r, msg))
    return send


def _modelled_timer(system: System, r: int):
    add = system.sched.add_timer

    def timer(delay_ns: int, step: int) -> None:
        add(system.now + delay_ns, r, step)
    return timer
