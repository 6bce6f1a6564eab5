"""Scenario -> the numbers every part of a co-simulation takes: the catalog (`Catalog.for_bus`:
every `[bus]` field honoured, BRS included), the frame authentication (`make_secoc`), the node
timing in steps (`node_timing`), the scenario's `[faults]`, `[security]` and `[plant]` with their
defaults, the robots' plant FMUs of the scenario's FMI version (`open_plants`), and the lockstep
bus URL check. Imports nothing that runs at import (the compiled step, the real-time processes
and the assembly all take from here; `open_plants` loads fmpy when called)."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.secoc import SecOC, SecurityConfig
from wmr_cosim.bus.url import BusURLError
from wmr_cosim.timebase import period_steps, steps, to_ns

from .faults import FaultConfig
from .scenario import PlantConfig, Scenario

__all__ = ["check_lockstep_url", "make_catalog", "make_secoc", "node_timing", "NodeTiming", "faults_of",
           "security_of", "plant_of", "plant_fmu_path", "open_plants", "fit_window"]


def check_lockstep_url(url: str) -> None:
    """Lockstep delivers every frame through the bus model inside this process, so it needs a
    bus that hands a sent frame to the other in-process endpoint at once: python-can's virtual
    bus. A relay or a kernel bus delivers later, on its own schedule, and the results would
    depend on it (issue 9, item 11): refused, with the modes that do support those URLs."""
    if not url.startswith("virtual://"):
        scheme = url.split("://", 1)[0] if "://" in url else url
        raise BusURLError(f"bus.url: {scheme}:// is not supported by lockstep runs (they model the bus "
                          f"over virtual://); use run --realtime, or wmr-cosim plant + wmr-cosim controller")


def security_of(sc: Scenario) -> SecurityConfig:
    return getattr(sc, "security", None) or SecurityConfig()


def make_catalog(sc: Scenario) -> Catalog:
    return Catalog.for_bus(sc.bus, secured=security_of(sc).auth)


def make_secoc(sc: Scenario) -> SecOC | None:
    """The scenario's frame authentication (reads the key file), or None."""
    return SecOC.from_config(security_of(sc))


def faults_of(sc: Scenario) -> FaultConfig:
    return getattr(sc, "faults", None) or FaultConfig()


def plant_of(sc: Scenario) -> PlantConfig:
    return getattr(sc, "plant", None) or PlantConfig()


def plant_fmu_path(sc: Scenario, fmu_path: str | Path | None = None) -> Path:
    """`fmu_path` (an FMU of the scenario's plant.fmi), or the cached build of that version."""
    if fmu_path is not None:
        return Path(fmu_path)
    from wmr_cosim.plant_fmus.build import default_fmu, default_fmu3

    return default_fmu3() if plant_of(sc).fmi == 3 else default_fmu()


def open_plants(sc: Scenario, fmu_path: str | Path | None = None, **kw) -> list:
    """One instance per robot, at its parameters and initial pose, of the scenario's plant FMU:
    `PlantFMU` (plant.fmi = 2) or `PlantFMU3` (3), both with the same methods; `kw` goes to the
    constructor (``compiled_log=True`` for stepping them from compiled code). On an error the
    instances opened so far are closed."""
    if plant_of(sc).fmi == 3:
        from wmr_cosim.plant_fmus.fmu3 import PlantFMU3 as cls
    else:
        from wmr_cosim.plant_fmus.fmu import PlantFMU as cls
    path = plant_fmu_path(sc, fmu_path)
    plants = []
    try:
        for rb in sc.robots:
            x, y, th, v, w = rb.initial_pose()
            plants.append(cls(path, params=asdict(rb.plant), x0=x, y0=y, theta0=th, v0=v, omega0=w, name=rb.name,
                              **kw))
    except BaseException:
        for p in plants:
            p.close()
        raise
    return plants


@dataclass(frozen=True)
class NodeTiming:
    """A scenario's node timing in steps / ns (the `wmr_cosim.timebase` rule)."""
    weight_period_steps: int
    heartbeat_period_steps: int  # 0: no heartbeats
    sensor_wait_ns: int
    neighbour_timeout_steps: int
    command_timeout_steps: int


def node_timing(sc: Scenario) -> NodeTiming:
    run, b, fc = sc.run, sc.bus, faults_of(sc)
    period = period_steps(b.weight_period, run.dt)
    if fc.neighbour_timeout > 0:
        nbr = steps(fc.neighbour_timeout, run.dt)
    else:  # three exchanges lost, plus the wait for the next key-frame after a broken delta chain
        key = b.weight_keyframe_every if b.weight_encoding == "delta" else 0
        nbr = (3 + key) * period
    return NodeTiming(
        weight_period_steps=period,
        heartbeat_period_steps=steps(b.heartbeat_period, run.dt),
        sensor_wait_ns=to_ns(fc.sensor_wait) if fc.sensor_wait > 0 else to_ns(run.dt) // 2,
        neighbour_timeout_steps=nbr,
        command_timeout_steps=steps(fc.command_timeout, run.dt),
    )


def fit_window(sc: Scenario) -> Scenario:
    """If the knowledge window does not fit the duration, use the last 10 % of the run."""
    t1, t2 = sc.run.knowledge_window
    if t2 > sc.run.duration + 1e-9:
        d = sc.run.duration
        return sc.with_overrides({"run.knowledge_window": [0.9 * d, d]})
    return sc
