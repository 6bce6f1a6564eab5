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

import re
import time
from pathlib import Path

from wmr_cosim.bus.catalog import EncodeRangeError
from wmr_cosim.bus.frames import message_from_values, message_to_values
from wmr_cosim.errors import UserError
from wmr_cosim.controller import Knowledge

from wmr_cosim.cosim.feasibility import check_feasible
from wmr_cosim.cosim.scenario import Scenario

from .assembly import System, assemble
from .clocks import LockstepClock
from .network import BusNetwork
from .network_clock import NetworkClock

__all__ = ["Engine", "Cosimulation"]


class PlantOutOfRange(UserError):
    """A robot's plant state left what its sensor frame can carry (parameters that validate, such
    as an enormous friction or disturbance amplitude, that drive the plant beyond any sensor):
    the run ends with one line naming the robot, exit 2, nothing written."""


def _out_of_range(sc: Scenario, k: int, exc: EncodeRangeError) -> UserError:
    m = re.match(r"SENS_(\d+)\.", str(exc))
    if m is None or int(m.group(1)) >= sc.n_robots:
        return exc  # not a sensor frame: a bug, the traceback stays
    r = int(m.group(1))
    return PlantOutOfRange(f"{sc.robots[r].name}: its plant state left what its sensor frame carries at t = "
                           f"{k * sc.run.dt:.3f} s ({exc}); the parameters of robots[{r}].plant (friction, "
                           f"disturbance, ...) drive it out of any sensor's range")


class Engine:
    """Runs a `System` step by step under a clock (module docstring)."""

    def __init__(self, system: System, clock, *, progress: bool = False):
        self.system = system
        self.clock = clock
        self.progress = progress
        self.sc = system.sc
        self.dt = system.sc.run.dt
        self.n_steps = system.sc.run.n_steps
        self.k = 0
        self.wall_s = 0.0  # wall time inside run() (checkpoint writes excluded)

    def step(self) -> None:
        k = self.k
        s = self.system
        clock = self.clock
        s.bridge.begin(k)
        clock.begin_step(k)
        clock.exchange(k)
        bridge = s.bridge
        bridge.settle(k)
        u, y, dt = bridge.u, s.y, self.dt
        sampler = s.sampler
        sampler.sample(k, y, u)
        sampler.track_voltages(u)
        for r, p in enumerate(s.plants):
            y[r] = p.step(u[r, 0], u[r, 1], dt)
        sampler.track_currents(y)
        clock.end_step(k)
        self.k = k + 1

    def run(self, until_step: int | None = None, *, checkpoint=None) -> None:
        """Step to `until_step` (default: the end). `checkpoint(engine)` is called after every
        step whose index is a multiple of `checkpoint.every_steps` (if given). With `progress`:
        `cosim.progress.Progress` on stderr (a bar on a terminal, a few plain lines otherwise)."""
        from wmr_cosim.cosim.progress import Progress

        n = self.n_steps if until_step is None else min(until_step, self.n_steps)
        every = checkpoint.every_steps if checkpoint is not None else 0
        start_k = self.k
        prog = Progress(f"{self.sc.run.name}{self.clock.label}", n, start=start_k, quiet=not self.progress)
        report_every = max(1, min(256, (n - start_k) // 200))  # Progress throttles its own output
        t0 = time.perf_counter()
        self.clock.start(self)
        try:
            while self.k < n:
                try:
                    self.step()
                except EncodeRangeError as exc:
                    raise _out_of_range(self.sc, self.k, exc) from None
                k = self.k
                if every and k % every == 0 and k < n:
                    self.wall_s += time.perf_counter() - t0
                    checkpoint(self)
                    t0 = time.perf_counter()
                if (k - start_k) % report_every == 0:
                    self._show(prog, k)
        finally:
            self.clock.finish(self)
            self.wall_s += time.perf_counter() - t0
            self._show(prog, self.k)
            prog.close()

    def _show(self, prog, k: int) -> None:
        if prog.quiet:
            return

        def extra() -> str:  # called only when it is shown (the wall clock's status sorts its jitter)
            status = self.clock.status()
            return f"t = {k * self.dt:.1f} s" + (f", {status}" if status else "")

        prog.update(k, extra=extra)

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
