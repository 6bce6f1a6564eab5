"""The former Python co-simulation: its step loop under the Python lockstep clock (the oracle of
`cosim.step.lockstep`). The step loop, once, and the two clocks that drive it.

One communication step k, whatever the clock (docs/design.md, "One communication step"):

    clock.begin_step(k)       lockstep: the manipulator's step start; wall clock: wait for t0 + k dt
    clock.exchange(k)         SYNC(k) and every robot's sensor frame out, frames carried until the
                              commands of step k are in or the step's deadline has passed; every
                              frame for the plant side goes through `PlantBridge.accept`
    bridge.settle(k)          deadline misses, the watchdog
    sampler.sample(k, y, u)   the observers (trace, telemetry, weight snapshots, bus load)
    plants doStep(dt)         with the bridge's voltages; peaks tracked
    clock.end_step(k)         wall clock: log flush, overrun and slip accounting, slack-time GC

`LockstepClock` (cosim.clocks) carries the frames through the modelled CAN FD bus
(`bus.timing.BusScheduler`) with the controller nodes in this process: steps run as fast
as they compute and are bit-identical for the same scenario and seed. `WallClock`
(cosim.clocks) paces the same loop to `time.perf_counter` over a real python-can bus
with the controllers in other processes (libcosim's `real_time_timer`, plus the bus I/O
a HIL plant side needs).

`Engine.state()` / `load_state()` hold everything that evolves (no pickle), for
checkpoints (`cosim.checkpoint`); `Cosimulation` is the lockstep system and engine in
one object, the form most callers use.
"""
from __future__ import annotations

from pathlib import Path

from wmr_cosim.bus.frames import message_from_values, message_to_values
from wmr_cosim.cosim.hil.engine import Engine as _Engine, PlantOutOfRange, _out_of_range  # noqa: F401  (the one step loop)
from wmr_cosim.controller import Knowledge

from wmr_cosim.cosim.feasibility import check_feasible
from wmr_cosim.cosim.scenario import Scenario

from .assembly import System, assemble
from .clocks import LockstepClock
from .network import BusNetwork
from .network_clock import NetworkClock

__all__ = ["Engine", "Cosimulation"]


class Engine(_Engine):
    """The real-time plant side's step loop (`cosim.hil.engine.Engine`, the same one) with the
    checkpoints of the former lockstep engine."""

    # -- checkpoints ------------------------------------------------------------------------
    def state(self) -> dict:
        """Everything that evolves, as arrays, bytes and plain values (no pickle). Valid between steps."""
        s = self.system
        self.clock.quiesce()
        return {
            "k": self.k, "wall_s": self.wall_s,
            "clock": self.clock.state(),
            "y": s.y.copy(),
            "bridge": s.bridge.state(),
            "fmu": [p.get_state_bytes() for p in s.plants],
            "nodes": [n.state() for n in s.nodes],
            "port_filtered": dict(s.node_port.filtered.counts) if s.node_port is not None else {},
            "sched": s.sched.state(_encode_item),
            "faults": s.faults.state(message_to_values) if s.faults is not None else None,
            "sampler": s.sampler.state(),
        }

    def load_state(self, st: dict) -> None:
        s = self.system
        if len(st["fmu"]) != len(s.plants) or len(st["nodes"]) != len(s.nodes):
            raise ValueError("checkpoint is for a different number of robots")
        if (st["faults"] is None) != (s.faults is None):
            raise ValueError("checkpoint and scenario disagree about injected faults")
        self.k = int(st["k"])
        self.wall_s = float(st["wall_s"])
        self.clock.load_state(st["clock"])
        s.y[:] = st["y"]
        s.bridge.load_state(st["bridge"])
        for p, b in zip(s.plants, st["fmu"]):
            p.set_state_bytes(bytes(b))
        for n, ns in zip(s.nodes, st["nodes"]):
            n.load_state(ns)
        if s.node_port is not None:
            s.node_port.filtered.counts = {k: int(v) for k, v in st["port_filtered"].items()}
        s.sched.load_state(st["sched"], _decode_item)
        if s.faults is not None:
            s.faults.load_state(st["faults"], message_from_values)
        s.sampler.load_state(st["sampler"])


class Cosimulation(Engine):
    """A lockstep co-simulation of a scenario: its system (`assemble`) under the `LockstepClock`."""

    def __init__(self, scenario: Scenario, *, fmu_path: str | Path | None = None,
                 knowledge: Knowledge | None = None, log_path: str | Path | None = None,
                 progress: bool = False, backend: str = "numba", log_append: bool = False,
                 transport: str = "direct"):
        check_feasible(scenario)  # before anything is built: bus load, step cycle, memory
        system = assemble(scenario, nodes=True, fmu_path=fmu_path, knowledge=knowledge, log_path=log_path,
                          log_append=log_append, backend=backend, transport=transport)
        clock = LockstepClock(system) if system.sched.__class__ is not BusNetwork else NetworkClock(
            system, system.sched.loggers, system.sched.wire_robot)  # bus.topology: several buses
        super().__init__(system, clock, progress=progress)

    # the parts, for callers and tests
    @property
    def nodes(self):
        return self.system.nodes

    @property
    def plants(self):
        return self.system.plants

    @property
    def trace(self):
        return self.system.sampler.trace

    @property
    def y(self):
        return self.system.y

    @property
    def sched(self):
        return self.system.sched

    @property
    def bridge(self):
        return self.system.bridge

    @property
    def u(self):
        """The voltages applied in the current step (the bridge's)."""
        return self.system.bridge.u

    @property
    def cat(self):
        return self.system.cat

    @property
    def logger(self):
        return self.system.logger

    @property
    def node_port(self):
        return self.system.node_port

    @property
    def faults(self):
        return self.system.faults

    @property
    def R(self) -> int:
        return self.sc.n_robots

    def all_events(self):
        return self.system.all_events()

    def fault_report(self) -> dict:
        return self.system.fault_report()

    def close(self) -> None:
        self.system.close()

    def __enter__(self) -> "Cosimulation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _encode_item(item) -> list:
    origin, msg = item
    return [int(origin), message_to_values(msg)]


def _decode_item(v) -> tuple:
    return (int(v[0]), message_from_values(v[1]))
