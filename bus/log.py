"""CAN log files of a run: candump ``.log`` (default), Vector ``.asc`` and ``.blf``.

``open_logger(path)`` returns python-can's writer for the suffix (a ``can.Listener``:
call it with each message, or ``.on_message_received(msg)``; ``.stop()`` closes the
file). These three formats keep CAN FD frames (FD and BRS flags, 64 bytes) intact;
python-can's ``.csv``, ``.db`` and ``.trc`` writers drop the FD flag or FD frames, so
they are refused. ``open_reader(path)`` reads a log back (``.asc`` with absolute
timestamps, as written). Decode a candump log with the catalog::

    python -m cantools decode bus/wmr.dbc < run/bus.log
"""
from __future__ import annotations

from pathlib import Path

import can

SUFFIXES = (".log", ".asc", ".blf")
DEFAULT_CHANNEL = "vcan0"  # the candump interface name of buses that have none of their own


def check_log_name(name: str) -> str:
    """The lower-case suffix of a log file name, or ValueError naming the accepted ones."""
    suffix = Path(name).suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(
            f"{Path(name).name}: unsupported CAN log suffix {suffix or '(none)'!r}; use one of {', '.join(SUFFIXES)}"
        )
    return suffix


def log_channel(bus_url: str | None) -> str:
    """The interface name written into candump lines for a bus URL.

    ``socketcan://can0`` logs as ``can0`` (what candump itself would print); virtual and
    python-can-remote buses have no interface name and log as ``vcan0``.
    """
    if bus_url and bus_url.startswith("socketcan://"):
        name = bus_url[len("socketcan://"):].strip("/")
        if name:
            return name
    return DEFAULT_CHANNEL


def open_logger(path: str | Path, channel: str = DEFAULT_CHANNEL, *, append: bool = False) -> can.Listener:
    """A python-can log writer chosen by suffix (.log candump, .asc, .blf).

    ``channel`` is the interface name written into candump lines (``cantools decode``
    needs one there; the virtual bus leaves ``msg.channel`` empty; see
    :func:`log_channel`). ``append`` continues an existing candump log (resuming a
    checkpointed run); the other formats cannot be appended to.
    """
    suffix = check_log_name(str(path))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".log":
        return can.CanutilsLogWriter(str(path), channel=channel, append=append)
    if append:
        raise ValueError(f"{Path(path).name}: only a candump .log can be appended to")
    return can.Logger(str(path))


def open_reader(path: str | Path):
    """Iterate the messages of a log written by :func:`open_logger`."""
    suffix = check_log_name(str(path))
    if suffix == ".asc":
        return can.ASCReader(str(path), relative_timestamp=False)
    return can.LogReader(str(path))
