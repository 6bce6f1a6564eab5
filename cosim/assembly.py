"""Scenario -> the parts of a co-simulation: the helpers every clock shares, and the plant side of a
real-time run.

The compiled lockstep system is built in one place (`cosim.step.system.LockstepSystem`), the
real-time controller's node in another (`cosim.step.nodeview.make_node`); both, and this
module, take their numbers from `cosim.parts`. `assemble_plant(sc, ...)` builds the
plant side of a real-time run: the plant FMUs (`PlantFMU`, or `PlantFMU3` for ``[plant] fmi = 3``:
`cosim.step.plants.open_plants`), the plant bridge (the compiled one), the modelled bus for the load
statistics (`cosim.step.busmodel`), the sampler and the CAN logger.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np
from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.log import log_channel, open_logger
from wmr_cosim.bus.secoc import NONCE_BYTES
from wmr_cosim.plant_fmus.fmu import PlantFMU

from .parts import NodeTiming, make_catalog, make_secoc, node_timing, security_of
from .records.sampler import Sampler
from .step.plants import open_plants
from .scenario import Scenario, ScenarioError

REALTIME_WRITE_FRAMES = 256  # the real-time plant side's log writes: ~20 kB of text, well under 1 ms to compress

__all__ = ["System", "assemble_plant", "make_scheduler", "make_bridge"]


def make_bridge(sc: Scenario, cat: Catalog):
    """The plant bridge (the compiled one, `cosim.step.bridge`) of a real-time plant side."""
    from .step.bridge import PlantBridge

    sec = security_of(sc)
    # real time: a random session nonce per run, announced in the plant side's authenticated HELLO
    return PlantBridge(sc.names, cat, sc.run.dt, node_timing(sc).command_timeout_steps, conflict=sec.conflict,
                       u_max=sec.command_u_max, secoc=make_secoc(sc, nonce=os.urandom(NONCE_BYTES)))


def make_scheduler(sc: Scenario, cat: Catalog):
    """The modelled bus of a real-time plant side (`cosim.step.busmodel`: the compiled bus model)."""
    from .step.busmodel import ModelledBus

    return ModelledBus(sc, cat)


@dataclass(eq=False)
class System:
    """The plant side of a real-time run (`assemble_plant`)."""
    sc: Scenario
    cat: Catalog
    plants: list[PlantFMU]  # (PlantFMU3 instances for [plant] fmi = 3: the same methods)
    y: np.ndarray  # (R, 9) latest FMU outputs
    bridge: object  # cosim.step.bridge.PlantBridge
    sched: object  # cosim.step.busmodel.ModelledBus
    sampler: Sampler
    logger: can.Listener | None
    url: str
    timing: NodeTiming
    buses: list = field(default_factory=list)

    @property
    def trace(self):
        return self.sampler.trace

    def set_offline(self, side: str, r: int, offline: bool) -> None:
        """Take robot r's plant side off the bus (injected silence) and back; the controllers'
        silences are theirs (`cosim.hil.controller`)."""
        if side != "plant":
            raise ValueError(f"the plant side cannot silence a {side} node")
        self.bridge.offline[r] = offline

    def all_events(self) -> list[tuple[float, str, str]]:
        """The bridge's events, by time: (t [s], text, level)."""
        return sorted(((round(t, 9), text, level) for t, text, level in self.bridge.events), key=lambda e: e[0])

    def close(self) -> None:
        for p in self.plants:
            try:
                p.close()
            except Exception:  # noqa: BLE001 - closing must not mask the run's own outcome
                pass
        self.plants = []
        if self.logger is not None:
            self.logger.stop()
            self.logger = None


def assemble_plant(sc: Scenario, *, fmu_path: str | Path | None = None, log_path: str | Path | None = None) -> System:
    """The plant side of a real-time run of `sc` (module docstring)."""
    if sc.bus.topology != "shared":
        raise ScenarioError("bus.topology", f"{sc.bus.topology!r} runs in lockstep only (real-time runs use one bus)")
    cat = make_catalog(sc)
    tm = node_timing(sc)
    plants = []
    logger = None
    try:
        plants = open_plants(sc, fmu_path)
        ys = np.array([p.outputs() for p in plants])
        bridge = make_bridge(sc, cat)
        sched = make_scheduler(sc, cat)
        if log_path is not None:
            logger = open_logger(log_path, log_channel(sc.bus.url), write_frames=REALTIME_WRITE_FRAMES)
        sampler = Sampler(sc, trajectories=[rb.make_trajectory() for rb in sc.robots], sched=sched, mode="realtime")
        return System(sc, cat, plants, ys, bridge, sched, sampler, logger, sc.bus.url, tm)
    except BaseException:
        for p in plants:
            p.close()
        if logger is not None:
            logger.stop()
        raise
