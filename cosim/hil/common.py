"""Real time: what the plant process, the controller processes and the all-in-one run share:
the errors that end a run, closing a bus, exit texts, the scenario check."""

from __future__ import annotations

import signal

import can
from wmr_cosim.bus.url import parse_bus_url
from wmr_cosim.bus.timing import frame_time

from wmr_cosim.errors import UserError

from ..scenario import Scenario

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

def _exit_text(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"

def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__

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


def plant_claim(bus_url: str):
    """On shm://NAME, this process's claim to be the bus's one plant side (`bus.shm.claim_plant`),
    taken before anything runs: a second `run --realtime` or `wmr-cosim plant` on a bus that has a
    plant side is one line (UserError), exit 2. None for the other transports."""
    if not bus_url.startswith("shm://"):
        return None
    from wmr_cosim.bus.shm import claim_plant

    name = parse_bus_url(bus_url).channel
    try:
        return claim_plant(name)
    except can.CanError as exc:
        text = str(exc)
        raise UserError((text if bus_url in text else f"{bus_url}: {text}") + "; nothing written") from None


HELD_FAIL_FRACTION = 0.5  # a robot whose steps ran mostly on held commands: the run failed (exit 1)

# The python-can-remote relay (remote://, `--rt transport=relay`), measured in two-terminal mode
# (relay, plant and 3 controllers as processes, one controller SIGKILLed half-way, 20 s runs at
# load average 2-5 on 2 cores: benchmarks/bench_realtime.py --relay-two-terminal; docs/benchmarks.md,
# "Real time over the relay"): at 10 ms the living robots held 0.4-1.8 % of their steps and tracked
# within 1.2x of lockstep (4 of 4 runs); at 5 ms 1-83 % held (3-6 % without the kill), command
# round trip p50 1.4-3.4 ms, and the living robots lost tracking (0.6-2.2 m against 6-26 mm in
# lockstep) in 4 of 8 runs with the kill.
RELAY_MIN_DT = 0.01  # s: the smallest step the relay carries here
RELAY_HELD_LIMIT = 0.05  # a fault-free run over the relay with a robot above this fraction held: failed
RELAY_MEASURED = ("measured in two-terminal mode on 2 cores: at 5 ms 1-83 % of robot-steps on held commands, "
                  "command round trip p50 1.4-3.4 ms, robots losing tracking in 4 of 8 runs with a controller "
                  "killed half-way; at 10 ms 0.4-1.8 % held")


def on_relay(bus_url: str) -> bool:
    return bus_url.startswith("remote://")


def relay_warning(bus_url: str, dt: float) -> str | None:
    """One line when `bus_url` is the python-can-remote relay and dt is below what it carries."""
    if not on_relay(bus_url) or dt >= RELAY_MIN_DT - 1e-12:
        return None
    return (f"{bus_url}: the python-can-remote relay does not carry dt = {dt * 1e3:g} ms ({RELAY_MEASURED}); use "
            f"shm:// (one machine), socketcan://, or dt >= {RELAY_MIN_DT * 1e3:g} ms. A robot with more than "
            f"{100 * RELAY_HELD_LIMIT:g} % of its steps held fails the run")


def held_failures(metrics: dict, dead: set[str] = frozenset(), faults: bool = False) -> list[str]:
    """metrics.json "failures" lines for robots that ran more than `HELD_FAIL_FRACTION` of their
    steps on held commands (deadline misses: the bridge held the last command, or 0 V after the
    watchdog), i.e. the real-time loop did not carry the scenario; over the relay, without injected
    `faults` (which make held steps what was asked for), more than `RELAY_HELD_LIMIT` (module
    constants: what the relay carries). `dead`: robots whose controller process died (their own
    failure line says so); robots never commanded have theirs already."""
    rt = metrics.get("realtime") or {}
    steps = int(rt.get("steps") or 0)
    url = rt.get("bus_url") or ""
    dt_ms = 1e3 * float(rt.get("dt_s") or 0)
    limit = RELAY_HELD_LIMIT if on_relay(url) and not faults else HELD_FAIL_FRACTION
    failed = {line.split(":", 1)[0] for line in metrics.get("failures", [])}  # (never commanded: said already)
    out = []
    for name, frac in (rt.get("deadline_miss_fraction_by_robot") or {}).items():
        if not steps or name in dead or name in failed or frac <= limit:
            continue
        if limit == HELD_FAIL_FRACTION:
            out.append(f"{name}: {100 * frac:.1f} % of its {steps} steps ran on held commands (deadline misses): "
                       f"the real-time loop did not carry dt = {dt_ms:g} ms on {url or 'this bus'}")
        else:
            out.append(f"{name}: {100 * frac:.1f} % of its {steps} steps ran on held commands over the "
                       f"python-can-remote relay (more than {100 * limit:g} %): the relay did not carry dt = "
                       f"{dt_ms:g} ms ({RELAY_MEASURED})")
    return out
