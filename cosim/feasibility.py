"""Can this scenario run as specified? Checked before anything is simulated or written.

`check_feasible(sc)` refuses, with one line naming the field (`ScenarioError`, exit 2):

* **bus load**: the worst-case load of any bus (`bus_load_tables(sc)`: one per bus of the
  scenario's `bus.topology`, the tables `wmr-cosim bus-load` prints, built from the same
  resolved scenario the run uses) above its design limit; the error names the bus when
  there are several;
* **the step cycle**: a step whose own frames cannot reach their receivers in time,
  whatever the controllers do (`step_cycles(sc)`, per bus that carries SYNC): every robot's sensor frame must arrive
  within the controller's sensor wait after SYNC, and every robot's command before the end
  of the step, on a bus that is busy with nothing else than one frame already on the wire;
* **memory**: a trace (`records.sampler.Sampler.memory_bytes`) larger than what the machine
  can spare (`memory_limit()`: half its available memory).

The first two are worst cases of the modelled bus, not predictions: `bus.allow_overload =
true` runs such a scenario anyway (to study an overloaded bus); the memory limit has no
override (the run could not finish).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

from wmr_cosim.bus.load import LoadTable, load_table
from wmr_cosim.bus.timing import frame_time_ns
from wmr_cosim.bus.topology import segments

from .parts import make_catalog, node_timing

__all__ = ["scenario_load_table", "bus_load_tables", "StepCycle", "step_cycle", "step_cycles", "check_feasible", "memory_limit", "weights_on_bus"]


def weights_on_bus(sc) -> int:
    """NN weights each robot sends per exchange: only cooperative learning with a neighbour sends any."""
    if sc.run.learning != "cooperative" or sc.n_robots < 2:
        return 0
    return 2 * math.prod(sc.controller.rbf.n)


def bus_load_tables(sc) -> list[LoadTable]:
    """The worst-case load table of every bus of the resolved scenario `sc`, in the order of
    `bus.topology.segments` (`wmr-cosim bus-load`): one table for the shared topology; for
    "local", the shared weight bus, then each robot's local bus (one robot's frames)."""
    segs = segments(sc.n_robots, sc.bus.topology)
    common = dict(n_weights=weights_on_bus(sc), catalog=make_catalog(sc), parity=sc.faults.weight_parity,
                  mac_bytes=sc.security.mac_bytes if sc.security.auth else 0)  # authenticated frames
    return [load_table(len(s.robots), sc.run.dt, sc.bus, kinds=s.kinds, **common)._replace(
        bus=s.name if len(segs) > 1 else "") for s in segs]


def scenario_load_table(sc) -> LoadTable:
    """The worst-case load table of the scenario's busiest bus (its only one by default)."""
    return max(bus_load_tables(sc), key=lambda t: t.total_pct)


@dataclass(frozen=True)
class StepCycle:
    """Worst-case bus time of one step's own frames (ns; `step_cycle`)."""
    dt_ns: int
    sensor_wait_ns: int
    blocking_ns: int  # the longest frame the bus carries: it may be on the wire when SYNC is queued
    sync_ns: int
    sensor_ns: int  # one sensor frame
    command_ns: int  # one command frame
    n_robots: int
    bus: str = ""  # the bus's name in a topology of several; "" for the one shared bus

    @property
    def sensors_done_ns(self) -> int:
        """After SYNC has arrived: the last sensor frame, behind every other sensor frame and every
        command but one (commands may win arbitration over sensor frames)."""
        R = self.n_robots
        return R * self.sensor_ns + max(R - 1, 0) * self.command_ns

    @property
    def commands_done_ns(self) -> int:
        """After the step began: the last command frame."""
        R = self.n_robots
        return self.blocking_ns + self.sync_ns + R * (self.sensor_ns + self.command_ns)

    @property
    def fits(self) -> bool:
        return self.sensors_done_ns <= self.sensor_wait_ns and self.commands_done_ns <= self.dt_ns

    def format(self) -> str:
        ms = 1e-6
        return (f"{'bus ' + self.bus + ': ' if self.bus else ''}step cycle: SYNC + {self.n_robots} sensor frames + {self.n_robots} commands behind one "
                f"{self.blocking_ns * 1e-3:.1f} us frame: last command {self.commands_done_ns * ms:.3f} ms of the "
                f"{self.dt_ns * ms:g} ms step, last sensor frame {self.sensors_done_ns * ms:.3f} ms after SYNC "
                f"(the controllers wait {self.sensor_wait_ns * ms:g} ms)")


def step_cycles(sc) -> list[StepCycle]:
    """The step cycle of every bus that carries SYNC (all but a topology's shared weight bus)."""
    cat = make_catalog(sc)
    b = sc.bus
    segs = segments(sc.n_robots, b.topology)

    def t(kind: str) -> int:
        return frame_time_ns(cat.length(kind), b.nominal_bitrate, b.data_bitrate, True, b.brs)

    out = []
    for s in segs:
        if not s.carries_steps:
            continue
        kinds = ["sync", "sensor", "command"] + (["heartbeat"] if b.heartbeat_period > 0 and "heartbeat" in s.kinds
                                                 else [])
        longest = max(t(k) for k in kinds)
        if weights_on_bus(sc) and "weight" in s.kinds:
            longest = max(longest, frame_time_ns(cat.weight_layout.length, b.nominal_bitrate, b.data_bitrate, True,
                                                 b.brs))
        out.append(StepCycle(dt_ns=round(sc.run.dt * 1e9), sensor_wait_ns=node_timing(sc).sensor_wait_ns,
                             blocking_ns=longest, sync_ns=t("sync"), sensor_ns=t("sensor"), command_ns=t("command"),
                             n_robots=len(s.robots), bus=s.name if len(segs) > 1 else ""))
    return out


def step_cycle(sc) -> StepCycle:
    """The tightest step cycle of the scenario's buses (its only one by default)."""
    return max(step_cycles(sc), key=lambda c: (not c.fits, c.commands_done_ns / c.dt_ns))


def memory_limit() -> int:
    """Bytes a run may preallocate: half of the memory the kernel reports as available."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024 // 2
    except OSError:
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 4 << 30


def _gb(n: int) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e8 else f"{n / 1e6:.0f} MB"


def check_feasible(sc, *, limit_bytes: int | None = None) -> None:
    """Refuse (ScenarioError, one line) what cannot run as specified (module docstring)."""
    from .records.sampler import Sampler
    from .scenario import ScenarioError

    need = Sampler.memory_bytes(sc)
    limit = memory_limit() if limit_bytes is None else int(limit_bytes)
    if need > limit:
        raise ScenarioError("run.duration", f"the trace of {sc.run.n_steps // sc.run.record_every + 1} samples "
                                            f"needs {_gb(need)}, more than the {_gb(limit)} this machine can spare "
                                            f"(half its available memory); raise run.record_period or shorten "
                                            f"run.duration")
    if sc.bus.allow_overload:
        return
    cyc = step_cycle(sc)
    if not cyc.fits:
        raise ScenarioError("run.dt", f"{cyc.format()}: no controller can answer every step in time on this bus "
                                      f"(wmr-cosim bus-load shows the figures; bus.allow_overload = true runs it "
                                      f"anyway)")
    table = scenario_load_table(sc)
    if not table.fits:
        on = f"bus {table.bus}: " if table.bus else ""
        raise ScenarioError("bus", f"{on}worst-case load {table.total_pct:.1f} % exceeds the {table.limit_pct:g} % "
                                   f"design limit (wmr-cosim bus-load shows the table; bus.allow_overload = true runs "
                                   f"it anyway)")
