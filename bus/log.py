"""CAN log files of a run: candump ``.log`` (default) and ``.log.gz``, Vector ``.asc`` and
``.blf``, ASAM MDF4 ``.mf4``.

``open_logger(path)`` returns python-can's writer for the suffix (a ``can.Listener``:
call it with each message, or ``.on_message_received(msg)``; ``.stop()`` closes the
file). These formats keep CAN FD frames (FD and BRS flags, 64 bytes) intact;
python-can's ``.csv``, ``.db`` and ``.trc`` writers drop the FD flag or FD frames, so
they are refused. ``.mf4`` is python-can's ``MF4Writer`` (asammdf), with the project's DBC
attached and the frames' own time stamps (simulated seconds in lockstep) as its time axis;
asammdf decodes it with ``MDF(path).extract_bus_logging({"CAN": [(dbc, 0)]})``. ``.log.gz``
is the candump text, gzip-compressed. ``open_reader(path)`` reads any of them back (``.asc``
with absolute timestamps, as written); ``convert_log(src, dst)`` converts between them.
Decode a candump log with the catalog::

    python -m cantools decode bus/wmr.dbc < run/bus.log
    zcat run/bus.log.gz | python -m cantools decode bus/wmr.dbc
    zcat run/bus.log.gz | log2asc vcan0 > bus.asc      # can-utils

Time base (`bus.logtime`): writers take an ``epoch`` (whole seconds of Unix time) and stamp
``epoch + msg.timestamp``; a lockstep run logs with `LOG_EPOCH` (2000-01-01 UTC) and records it
in its manifest, real-time runs stamp Unix time with epoch 0.
"""
from __future__ import annotations

import gzip
import importlib
import math
import sys
import tomllib
from pathlib import Path

import can
from can.io.canutils import CAN_ERR_BUSERROR, CAN_ERR_FLAG, CANFD_BRS, CANFD_ESI
from wmr_cosim.errors import UserError

from .logtime import LOG_EPOCH, check_epoch, stamp_text

SUFFIXES = (".log", ".log.gz", ".asc", ".blf", ".mf4")
APPENDABLE = (".log", ".log.gz")  # formats a resumed checkpoint truncates and appends to (CandumpWriter)
DEFAULT_CHANNEL = "vcan0"  # the candump interface name of buses that have none of their own


def log_suffix(name: str) -> str:
    """The lower-case format suffix of a file name (``.log.gz`` counts as one)."""
    p = Path(name)
    suffix = p.suffix.lower()
    if suffix == ".gz" and Path(p.stem).suffix:
        suffix = Path(p.stem).suffix.lower() + suffix
    return suffix


def check_log_name(name: str) -> str:
    """The lower-case suffix of a log file name, or ValueError naming the accepted ones."""
    suffix = log_suffix(name)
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


def open_logger(path: str | Path, channel: str = DEFAULT_CHANNEL, *, append: bool = False,
                python_can: bool = False, write_frames: int = 0, epoch: int = 0) -> can.Listener:
    """A python-can log writer chosen by suffix (.log candump, .log.gz, .asc, .blf, .mf4).

    ``channel`` is the interface name written into candump lines (``cantools decode``
    needs one there; the virtual bus leaves ``msg.channel`` empty; see
    :func:`log_channel`). ``append`` continues an existing candump log, plain or gzip
    (resuming a checkpointed run); the other formats cannot be appended to. ``python_can``:
    candump logs through python-can's ``CanutilsLogWriter`` (one write per frame; the reference
    the tests hold `CandumpWriter` to). ``write_frames``: frames per write of a candump log
    (default `WRITE_FRAMES`; the real-time plant side writes smaller blocks, so that no single
    write, compression included, takes a step's slack). ``epoch`` (`bus.logtime`): the messages
    are stamped in seconds after this Unix time (a lockstep run: `LOG_EPOCH`); the log holds
    ``epoch + timestamp`` (candump: added in decimal; ASC/BLF: as python-can writes the sum; MF4:
    the epoch is the start time and the time axis is the messages' own stamps).
    """
    suffix = check_log_name(str(path))
    epoch = check_epoch(epoch)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if python_can and suffix in APPENDABLE:  # python-can's own writer: the reference of CandumpWriter
        if suffix == ".log":
            w = can.CanutilsLogWriter(str(path), channel=channel, append=append)
        else:
            w = can.CanutilsLogWriter(gzip.open(path, "at" if append else "wt"), channel=channel)
        return _Shifted(w, epoch) if epoch else w
    if suffix == ".log":
        return CandumpWriter(path, channel, append=append, write_frames=write_frames or WRITE_FRAMES, epoch=epoch)
    if suffix == ".log.gz":
        return CandumpWriter(path, channel, append=append, compresslevel=GZIP_LEVEL,
                             write_frames=write_frames or WRITE_FRAMES, epoch=epoch)
    if append:
        raise ValueError(f"{Path(path).name}: only a candump .log or .log.gz can be appended to")
    if suffix == ".mf4":
        return _mf4_writer(path, channel_number(channel), epoch=epoch)
    w = _OnChannel(can.Logger(str(path)), channel_number(channel))
    return _Shifted(w, epoch) if epoch else w


class _Shifted(can.Listener):
    """A writer fed messages stamped ``epoch`` seconds later (the float sum: python-can's writers)."""

    def __init__(self, inner: can.Listener, epoch: int) -> None:
        self.inner, self.epoch = inner, epoch

    def on_message_received(self, msg: can.Message) -> None:
        if msg.timestamp is not None:
            msg.timestamp = msg.timestamp + self.epoch  # (the frame has been handled: only the log reads it)
        self.inner.on_message_received(msg)

    def stop(self) -> None:
        self.inner.stop()

    def __getattr__(self, name):  # file, last_timestamp, ... of the writer inside
        return getattr(self.inner, name)


def channel_number(channel: str | None) -> int:
    """The channel index a binary or ASC log gives the frames of a log on interface `channel`
    (python-can's rule, `can.util.channel2int`: ``vcan0`` -> 0, ``can1`` -> 1, ``vcan0-local-3``
    -> 3); 0 where the name has no number or one beyond what the formats hold (MF4: 0-255).

    Every frame of one log is on the log's channel, as in the candump logs: a received frame's own
    ``msg.channel`` names the handle it came through (``shm://NAME``, a relay), whose trailing
    digits are no channel number (an shm name ending in ``24934661`` overflowed MF4's 8-bit field).
    """
    n = can.util.channel2int(channel) if channel else None
    return n if n is not None and 0 <= n <= 255 else 0


class _OnChannel(can.Listener):
    """python-can's ASC/BLF writer with every frame on one channel (`channel_number`)."""

    def __init__(self, inner: can.Listener, index: int) -> None:
        self.inner, self.index = inner, index

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = self.index  # (the frame has been handled: only the log reads its channel)
        self.inner.on_message_received(msg)

    def stop(self) -> None:
        self.inner.stop()


# .log.gz (see CandumpWriter): level 1 compresses a run's candump text 2.8:1 at 146 MB/s, level 6
# 3.1:1 at 41 MB/s; at 6 the writer thread needed more CPU a step than the whole compiled step
# (18.8 against 15 us: docs/benchmarks.md, "The log's compression level")
GZIP_LEVEL = 1
WRITE_FRAMES = 4096  # frames buffered between writes


class _LogFile:
    """What a checkpoint sees of a `CandumpWriter`'s file: ``flush()`` writes the buffered frames
    (for .log.gz as a complete gzip member), then the file ends where a resume may append."""

    def __init__(self, writer: "CandumpWriter") -> None:
        self._w = writer

    def flush(self) -> None:
        self._w.flush()

    def fileno(self) -> int:
        return self._w.raw.fileno()

    @property
    def name(self) -> str:
        return self._w.raw.name


class CandumpWriter(can.Listener):
    """candump -L text (``candump -L`` / python-can ``.log``), plain or gzip, buffered.

    The lines are byte for byte those of python-can's `can.CanutilsLogWriter` (the same
    time-stamp rule: a frame without a time stamp, or stamped before the first frame, gets the
    first frame's; the same flags and R/T suffix), but frames are collected and written
    every `WRITE_FRAMES` frames and at ``stop()``/``flush()`` instead of one ``write`` a frame.
    One difference: every line names the log's interface (`channel`, `log_channel`), where
    python-can's writer takes a frame's own ``msg.channel`` when it has one. That names the
    handle a real-time plant received it through (``shm://NAME``, the relay's channel), so
    python-can's rule gave one log two interface names, its sent frames on ``vcan0`` and its
    received ones on the handle's name.

    ``epoch`` (whole seconds, `bus.logtime`): the lines are stamped ``epoch + msg.timestamp``,
    added in decimal (`stamp_text`); the first-time-stamp rule and ``last_timestamp`` stay in the
    messages' own time base (a lockstep run's simulated seconds).

    ``compresslevel`` (``.log.gz``): every write is one complete gzip member (RFC 1952: mtime 0,
    no name, so equal frames give equal bytes). A gzip file may hold any number of members, and
    ``gzip``/``zcat``/python-can's reader read them as one stream; so the file always ends at a
    member boundary after a flush, and resuming a checkpoint truncates it there and appends new
    members, exactly as for the plain text. Level 6: within 1 % of level 9's size.
    """

    def __init__(self, path: str | Path, channel: str = DEFAULT_CHANNEL, *, append: bool = False,
                 compresslevel: int | None = None, write_frames: int = WRITE_FRAMES, epoch: int = 0) -> None:
        self.epoch = check_epoch(epoch)
        self.raw = open(path, "ab" if append else "wb")  # noqa: SIM115 - closed by stop()
        self.write_frames = max(1, int(write_frames))
        self.channel = channel
        self.level = compresslevel
        self.last_timestamp: float | None = None
        self.frames = 0
        self._lines: list[str] = []
        self._prefix: dict[tuple, str] = {}
        self.file = _LogFile(self)

    def on_message_received(self, msg: can.Message) -> None:
        ts = msg.timestamp
        first = self.last_timestamp
        if first is None:
            first = self.last_timestamp = ts or 0.0
        if ts is None or ts < first:
            ts = first
        key = (msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, msg.is_remote_frame, msg.is_fd,
               msg.bitrate_switch, msg.error_state_indicator, msg.is_rx)
        pre = self._prefix.get(key)
        if pre is None:
            pre = self._prefix[key] = self._line_parts(msg)
        lines = self._lines
        stamp = stamp_text(ts, self.epoch) if self.epoch else f"{ts:f}"
        if pre[1] is None:  # remote frame: no data
            lines.append(f"({stamp}){pre[0]}")
        else:
            lines.append(f"({stamp}){pre[0]}{msg.data.hex().upper()}{pre[1]}")
        if len(lines) >= self.write_frames:
            self.flush()

    def _line_parts(self, msg: can.Message) -> tuple[str, str | None]:
        """(the line after the time stamp up to the data, the end after the data or None for a
        remote frame's complete line): python-can's layout, computed once per kind of frame."""
        channel = self.channel  # the log's interface for every frame (python-can's writer prefers msg.channel)
        if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
            channel = f"can{channel}"
        s = f" {channel}"
        if msg.is_error_frame:
            s += f" {CAN_ERR_FLAG | CAN_ERR_BUSERROR:08X}#"
        elif msg.is_extended_id:
            s += f" {msg.arbitration_id:08X}#"
        else:
            s += f" {msg.arbitration_id:03X}#"
        eol = "\n" if msg.is_error_frame else (" R\n" if msg.is_rx else " T\n")
        if msg.is_remote_frame:
            return s + "R" + eol, None
        if msg.is_fd:
            flags = (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
            s += f"#{flags:X}"
        return s, eol

    def flush(self) -> None:
        """Write the buffered frames (one gzip member for .log.gz) and flush the file."""
        lines = self._lines
        if lines:
            data = "".join(lines).encode("utf-8")
            self.frames += len(lines)
            self._lines = []
            if self.level is not None:
                data = gzip.compress(data, compresslevel=self.level, mtime=0)
            self.raw.write(data)
        self.raw.flush()

    def stop(self) -> None:
        if not self.raw.closed:
            try:
                self.flush()
            finally:
                self.raw.close()


def _mf4_writer(path: str | Path, bus_channel: int = 0, epoch: int = 0) -> can.Listener:
    """python-can's MF4Writer with the DBC attached, on the messages' own time axis, batched.

    MF4Writer measures time from its creation on the wall clock; a lockstep run stamps frames
    in simulated seconds from 0, which would come out negative. Here, with an ``epoch`` (the
    messages are seconds after it: a lockstep run's log, an export of a run that recorded its
    epoch), the header's start time is the epoch and the time axis the stamps as given
    (simulated seconds; readers that add the start time, python-can's MF4Reader, get epoch + t);
    without one, the time axis is the time stamps as written (the header's start time is then
    1970-01-01 UTC, so that readers which add it get them back), or, for stamps from
    `LOG_EPOCH` on (wall-clock time of real-time runs, a lockstep log converted without its
    epoch), seconds since the first frame with the header's start time at that frame. MF4Writer appends every frame to the MDF on its own (about 130 us a frame, more than the
    co-simulation step itself); here data frames are collected and appended in blocks of
    `MF4_BLOCK` rows, the same records in the same channel group.
    """
    from datetime import datetime, timezone

    try:
        import numpy as np
        mf4 = mf4_module()
        STD_DTYPE, MF4Writer = mf4.STD_DTYPE, mf4.MF4Writer
        from can.util import len2dlc
    except (ImportError, AttributeError) as exc:  # pragma: no cover - asammdf is a dependency
        raise ValueError(f"{Path(path).name}: .mf4 logs need asammdf ({exc})") from None
    from .catalog import DBC_PATH

    class _Writer(MF4Writer):
        _first = True

        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self._rows: list[tuple] = []
            self._ts: list[float] = []

        def on_message_received(self, msg: can.Message) -> None:
            ts = msg.timestamp
            if self._first:
                self._first = False
                ts0 = ts or 0.0
                if epoch:
                    self._mdf.header.start_time = datetime.fromtimestamp(epoch, timezone.utc)
                    self._start_time = 0.0
                    self.last_timestamp = ts0
                elif ts0 >= LOG_EPOCH:
                    self._mdf.header.start_time = datetime.fromtimestamp(ts0, timezone.utc)
                    self._start_time = self.last_timestamp = ts0
                else:  # simulated seconds: the header starts at t = 0 (the epoch), so readers add 0
                    self._mdf.header.start_time = datetime.fromtimestamp(0, timezone.utc)
                    self._start_time = self.last_timestamp = 0.0
            if msg.is_remote_frame or msg.is_error_frame:
                msg.channel = bus_channel  # (python-can's writer takes msg.channel's number)
                super().on_message_received(msg)
                return
            if ts is None:
                ts = self.last_timestamp
            elif ts > self.last_timestamp:
                self.last_timestamp = ts
            self._ts.append(ts - self._start_time)
            self._rows.append((msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch,
                               msg.error_state_indicator, msg.dlc, bytes(msg.data), msg.is_rx))
            if len(self._rows) >= MF4_BLOCK:
                self._flush_rows()

        def _flush_rows(self) -> None:
            rows, ts = self._rows, self._ts
            if not rows:
                return
            n = len(rows)
            rec = np.zeros(n, dtype=STD_DTYPE)
            fid, ext, fd, brs, esi, dlc, data, rx = zip(*rows)
            rec["CAN_DataFrame.BusChannel"] = bus_channel  # the log's channel (channel_number), not msg.channel
            rec["CAN_DataFrame.ID"] = fid
            rec["CAN_DataFrame.IDE"] = ext
            rec["CAN_DataFrame.Dir"] = [0 if r else 1 for r in rx]
            size = np.fromiter((len(d) for d in data), dtype=np.uint8, count=n)
            rec["CAN_DataFrame.DataLength"] = size
            rec["CAN_DataFrame.DataBytes"] = np.frombuffer(b"".join(d.ljust(64, b"\0") for d in data),
                                                           dtype=np.uint8).reshape(n, 64)
            fd_a = np.asarray(fd, dtype=bool)
            rec["CAN_DataFrame.DLC"] = [len2dlc(d) if f else d for d, f in zip(dlc, fd)]
            rec["CAN_DataFrame.EDL"] = fd_a
            rec["CAN_DataFrame.BRS"] = np.asarray(brs, dtype=bool) & fd_a
            rec["CAN_DataFrame.ESI"] = np.asarray(esi, dtype=bool) & fd_a
            self._mdf.extend(0, [(np.asarray(ts, dtype="<f8"), None), (rec, None)])
            self._rows, self._ts = [], []

        def stop(self) -> None:
            self._flush_rows()
            super().stop()

    return _Writer(str(path), database=str(DBC_PATH))


MF4_BLOCK = 65536


def mf4_module():
    """python-can's ``can.io.mf4`` with asammdf loaded (the CLI imports python-can without it,
    `wmr_cosim.leanimport.import_can_lean`: then the module is executed again, now that asammdf imports)."""
    import can.io.mf4 as mf4

    if mf4.asammdf is None:
        try:
            import asammdf  # noqa: F401
        except ImportError:
            return mf4
        mf4 = importlib.reload(mf4)
    return mf4


def open_reader(path: str | Path):
    """Iterate the messages of a log written by :func:`open_logger`."""
    suffix = check_log_name(str(path))
    if suffix == ".asc":
        return can.ASCReader(str(path), relative_timestamp=False)
    if suffix == ".mf4":
        return mf4_module().MF4Reader(str(path))
    return can.LogReader(str(path))


MAX_TIMESTAMP = 1e10  # s: |time stamp| of a frame any format holds (year 2286; BLF's SYSTEMTIME, MF4, ASC text)


def convert_log(src: str | Path, dst: str | Path, channel: str = DEFAULT_CHANNEL, *, epoch: int = 0) -> int:
    """Write every frame of log `src` into a new log `dst` (formats by suffix); returns the count.

    ``epoch`` (`bus.logtime`): the log's time base, a run's recorded ``log_epoch``; the stamps
    stay the same absolute times (candump text: the same digits), and an MF4 `dst` starts at the
    epoch with simulated seconds on its time axis.

    A damaged `src` (whatever its reader raises: a cut or bit-flipped gzip member or BLF
    container, an MF4 block that is no block) and a frame no format can hold (a time stamp that
    is not finite or beyond `MAX_TIMESTAMP`, anything the writer refuses) are a `LogError` (one
    line naming the file and the frame); OSError writing `dst` stays an OSError (a full disk)."""
    check_log_name(str(src))
    suffix = check_log_name(str(dst))
    n = 0
    failed = True
    with _quiet_reader_finalizers():
        writer = open_logger(dst, channel, epoch=epoch)
        try:
            for msg in _frames_of(src, epoch):  # stamped in seconds after the epoch: the writer adds it back
                ts = msg.timestamp
                if ts is not None and not (math.isfinite(ts) and abs(ts + epoch) < MAX_TIMESTAMP):
                    raise LogError(f"{src}: frame {n + 1} has the time stamp {_short(ts + epoch)}, which no log format "
                                   f"holds (finite, |t| < {MAX_TIMESTAMP:g} s)")
                if not isinstance(msg.channel, str):
                    msg.channel = None  # MF4/BLF bus numbers: candump lines get `channel`
                try:
                    writer.on_message_received(msg)
                except OSError:
                    raise
                except Exception as exc:  # noqa: BLE001 - python-can's writers raise several types
                    raise LogError(f"{src}: frame {n + 1} cannot be written as {suffix} ({_why(exc)})") from None
                n += 1
            failed = False
        finally:
            try:
                writer.stop()
            except Exception:  # noqa: BLE001 - a writer left half-way by the error above
                if not failed:
                    raise
    return n


def _short(v) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _why(exc: BaseException) -> str:
    text = str(exc).splitlines()[0][:120] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _frames_of(src: str | Path, epoch: int = 0):
    """The frames of log `src`; anything its reader raises (other than FileNotFoundError) is a LogError.
    `epoch`: time stamps in seconds after it, as written: candump text to its microseconds (the
    float of the decimal difference, as `logtime.parse_stamp`), an MF4 that starts at the epoch
    on its own time axis (python-can's MF4Reader adds the start time, rounding to 0.24 us at
    2000-01-01), the others less the epoch."""
    suffix = log_suffix(str(src))
    try:
        reader = open_reader(src)
    except FileNotFoundError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged file: python-can, asammdf, gzip, zlib, isal, struct
        raise LogError(f"{src}: cannot be read as {suffix} ({_why(exc)})") from None
    shift = float(epoch)
    if epoch and getattr(reader, "_start_timestamp", None) == epoch:  # an MF4 of the epoch
        reader._start_timestamp = 0.0  # (python-can 4.x adds it to each row's time as it reads)
        shift = 0.0
    micro = bool(epoch) and suffix in APPENDABLE
    it = iter(reader)
    try:
        while True:
            try:
                msg = next(it)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001
                raise LogError(f"{src}: cannot be read as {suffix} ({_why(exc)})") from None
            if shift and msg.timestamp is not None:
                ts = msg.timestamp - shift
                msg.timestamp = round(ts * 1e6) / 1e6 if micro and math.isfinite(ts) else ts
            yield msg
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            try:
                stop()
            except Exception:  # noqa: BLE001 - closing a damaged file
                pass


class _quiet_reader_finalizers:
    """asammdf's MDF objects that failed half-way through opening a damaged file raise in their
    ``__del__`` (an AttributeError printed as "Exception ignored in ..."), and asammdf logs a
    damaged block with its traceback on the "asammdf" logger: those, and only those, are dropped
    while a log converts (the conversion reports the damage in its one line)."""

    def __enter__(self):
        import logging

        self.logger = logging.getLogger("asammdf")
        self.was_disabled = self.logger.disabled
        self.logger.disabled = True
        self.old = sys.unraisablehook

        def hook(u):
            mod = getattr(getattr(u, "object", None), "__module__", "") or ""
            if not mod.startswith("asammdf"):
                self.old(u)
        sys.unraisablehook = hook
        return self

    def __exit__(self, *exc) -> None:
        import gc

        gc.collect()  # the half-opened readers' finalizers run now, under the hook
        sys.unraisablehook = self.old
        self.logger.disabled = self.was_disabled


class LogError(UserError):
    """A run directory without a usable CAN log, or a bad export format or path."""


def run_logs(run_dir: str | Path) -> list[tuple[Path, str]]:
    """The CAN logs of a run directory, one per bus, with each log's interface name (`log_channel`):
    its scenario's `[bus] log` (with several buses `bus.topology.log_names`: bus-shared.log.gz,
    bus-local-1.log.gz, ...), else the one bus.* log there."""
    from .topology import log_names, segments

    d = Path(run_dir)
    if not d.is_dir():
        raise LogError(f"{d}: not a run directory")
    try:
        sc = tomllib.loads((d / "scenario.resolved.toml").read_text(encoding="utf-8"))
        bus, n = sc["bus"], len(sc["robots"])
        topology = bus.get("topology", "shared")
        channel = log_channel(bus.get("url"))
        segs = segments(n, topology)
        names = log_names(bus["log"], n, topology)
        logs = [(d / name, channel if len(segs) == 1 else f"{channel}-{seg.name}") for name, seg in zip(names, segs)]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        logs = []
    if logs and all(p.is_file() for p, _ in logs):
        return logs
    found = sorted(p for p in d.glob("bus.*") if p.is_file() and log_suffix(p.name) in SUFFIXES)
    if len(found) != 1:
        what = "no CAN log" if not found else f"several CAN logs ({', '.join(p.name for p in found)})"
        raise LogError(f"{d}: {what} and no [bus] log file in scenario.resolved.toml")
    return [(found[0], DEFAULT_CHANNEL)]

