"""Scenario -> the numbers every part of a co-simulation takes: the catalog (`Catalog.for_bus`:
every `[bus]` field honoured, BRS included), the frame authentication (`make_secoc`), the node
timing in steps (`node_timing`), the scenario's `[faults]`, `[security]` and `[plant]` with their
defaults, and the lockstep
bus URL check. Imports nothing that runs (the compiled step, the real-time processes and the
assembly all take from here; the plant FMUs are opened by `cosim.step.plants`)."""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

from wmr_cosim.bus.catalog import Catalog
from wmr_cosim.bus.secoc import SecOC, SecurityConfig, lockstep_nonce
from wmr_cosim.bus.url import BusURLError
from wmr_cosim.timebase import period_steps, steps, to_ns

from .faults import FaultConfig
from .scenario import PlantConfig, Scenario

__all__ = ["check_lockstep_url", "make_catalog", "make_secoc", "node_timing", "NodeTiming", "faults_of",
           "security_of", "plant_of", "fit_window", "scenario_digest", "digest_dict", "DIGEST_EXCLUDED"]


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


# the scenario digest (the real-time handshake's, cosim/hil/handshake.py, and the lockstep session's)
DIGEST_EXCLUDED = ("run.name", "run.duration", "run.knowledge_window", "run.record_period", "run.realtime",
                   "run.knowledge", "bus.url", "bus.log", "security.key_file")
_DIGEST_PREFIX = b"wmr-cosim handshake 1\n"


def digest_dict(sc: Scenario) -> dict:
    """The resolved scenario without the `DIGEST_EXCLUDED` fields (what `scenario_digest` hashes)."""
    d = sc.to_dict()
    for path in DIGEST_EXCLUDED:
        section, key = path.split(".")
        d.get(section, {}).pop(key, None)
    return d


def scenario_digest(sc: Scenario) -> int:
    """64-bit digest of `digest_dict(sc)` as canonical JSON (cosim/hil/handshake.py's docstring)."""
    blob = json.dumps(digest_dict(sc), sort_keys=True, separators=(",", ":"), allow_nan=False,
                      ensure_ascii=False).encode("utf-8")
    return int.from_bytes(hashlib.sha256(_DIGEST_PREFIX + blob).digest()[:8], "little")


def make_secoc(sc: Scenario, nonce: bytes | None = None) -> SecOC | None:
    """The scenario's frame authentication (reads the key file), or None. The session is that of
    `nonce` (a real-time plant side's random one), by default the lockstep session of the
    scenario and seed (`bus.secoc.lockstep_nonce`)."""
    cfg = security_of(sc)
    if not cfg.auth:
        return None
    if nonce is None:
        nonce = lockstep_nonce(scenario_digest(sc), sc.run.seed)
    return SecOC.from_config(cfg, nonce)


def faults_of(sc: Scenario) -> FaultConfig:
    return getattr(sc, "faults", None) or FaultConfig()


def plant_of(sc: Scenario) -> PlantConfig:
    return getattr(sc, "plant", None) or PlantConfig()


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
