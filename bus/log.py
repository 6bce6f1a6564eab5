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


def _suffix(path: str | Path) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(
            f"{Path(path).name}: unsupported CAN log suffix {suffix or '(none)'!r}; use one of {', '.join(SUFFIXES)}"
        )
    return suffix


def open_logger(path: str | Path, channel: str = "can0") -> can.Listener:
    """A python-can log writer chosen by suffix (.log candump, .asc, .blf).

    ``channel`` is the interface name written into candump lines (``cantools decode``
    needs one there; the virtual bus leaves ``msg.channel`` empty).
    """
    suffix = _suffix(path)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".log":
        return can.CanutilsLogWriter(str(path), channel=channel)
    return can.Logger(str(path))


def open_reader(path: str | Path):
    """Iterate the messages of a log written by :func:`open_logger`."""
    suffix = _suffix(path)
    if suffix == ".asc":
        return can.ASCReader(str(path), relative_timestamp=False)
    return can.LogReader(str(path))
