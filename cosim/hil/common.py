"""Real time: what the plant process, the controller processes and the all-in-one run share:
the errors that end a run, closing a bus, exit texts, the scenario check."""

from __future__ import annotations

import signal

import can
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
