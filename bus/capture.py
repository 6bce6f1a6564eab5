"""Reading a CAN capture of any origin: a run's log, candump on vcan0 or can0, a logger's ASC/BLF/MF4.

    from wmr_cosim.bus.capture import read_capture
    cap = read_capture("can0-2025-06-01.log.gz")   # CaptureError (one line) if it cannot be read
    cap = read_capture("run/bus.log.gz", epoch=946684800)  # stamps read as seconds after the epoch
    for msg in cap.frames():                        # python-can-like frames, in file order
        ...
    cap.bad_lines, cap.bad_examples                 # candump lines that are not frames (counted)

Formats by suffix (`bus.log.SUFFIXES`): ``.log`` and ``.log.gz`` candump ``-L`` text (what
``candump -L can0``, ``candump -l`` and the runs write; python-can's trailing `` R``/`` T`` too),
``.asc``, ``.blf`` and ``.mf4`` through python-can's readers (`bus.log.open_reader`). Unlike
python-can's candump reader, which stops at the first line it cannot parse, this one reads
candump text itself, so that a hardware capture with a damaged line (a candump killed mid-line,
noise in the file) is read whole: such lines are counted (`bad_lines`, the first `BAD_EXAMPLES`
kept) and the frames around them kept. A file with no frame at all is no capture.

Errors (`CaptureError`, a `UserError`: one line, exit 2): a suffix that is no CAN log, a missing
or unreadable file, a gzip file that is not gzip or ends early (a truncated copy), text in which
no line is a candump frame, an ASC/BLF/MF4 file its reader rejects. `frames()` raises them while
iterating (a truncated gzip is found at its end), so a caller writes its output only after the
last frame.

A candump frame is a `CaptureFrame` with the attributes of a `can.Message` that the catalog
and the weight receiver read (`Catalog.decode`, `WeightReceiver.feed`): time stamp, ID, the
extended / FD / BRS / ESI / remote / error flags and the data. Error frames (ID with
CAN_ERR_FLAG) keep their error class bits as ID; remote frames have no data.
"""
from __future__ import annotations

import gzip
import zlib
from pathlib import Path
from typing import Iterator, NamedTuple

from wmr_cosim.errors import UserError

from .log import check_log_name, open_reader
from .logtime import check_epoch, parse_stamp

__all__ = ["CaptureError", "CaptureFrame", "Capture", "read_capture", "parse_candump_line", "BAD_EXAMPLES"]

BAD_EXAMPLES = 5  # unreadable candump lines kept verbatim (the first ones)
CAN_ERR_FLAG = 0x20000000
_EFF_MASK = 0x1FFFFFFF


class CaptureError(UserError):
    """A capture that cannot be read (one line, exit 2)."""


class CaptureFrame(NamedTuple):
    """One frame of a candump line, with `can.Message`'s attribute names."""

    timestamp: float
    arbitration_id: int
    is_extended_id: bool
    is_fd: bool
    bitrate_switch: bool
    error_state_indicator: bool
    is_remote_frame: bool
    is_error_frame: bool
    data: bytes

    @property
    def dlc(self) -> int:
        return len(self.data)


def parse_candump_line(line: str, epoch: int = 0) -> CaptureFrame | None:
    """The frame of one ``candump -L`` line, None if the line is no frame (empty lines too).
    ``epoch``: its time stamp is read as seconds after it (`bus.logtime.parse_stamp`, exact).

    ``(1.234567) can0 123#DEADBEEF``, ``(..) can0 123##1<data>`` (FD; flag digit BRS 1 | ESI 2),
    ``(..) can0 123#R`` (remote, optional DLC digit), 8 hex digits: an extended ID (with
    CAN_ERR_FLAG: an error frame); a trailing `` R`` or `` T`` (python-can) is allowed."""
    parts = line.split()
    n = len(parts)
    if n == 4 and parts[3] in ("R", "T", "r", "t"):
        n = 3
    if n != 3:
        return None
    stamp, _, frame = parts[0], parts[1], parts[2]
    if len(stamp) < 3 or stamp[0] != "(" or stamp[-1] != ")":
        return None
    ident, sep, rest = frame.partition("#")
    if not sep or len(ident) not in (3, 8):
        return None
    try:
        ts = parse_stamp(stamp[1:-1], epoch)
        can_id = int(ident, 16)
        ext = len(ident) == 8
        fd = brs = esi = rtr = False
        if rest[:1] == "#":
            flags = int(rest[1:2], 16)
            fd, brs, esi = True, bool(flags & 1), bool(flags & 2)
            rest = rest[2:]
        elif rest[:1] in ("R", "r"):
            if len(rest) > 2 or (len(rest) == 2 and not rest[1].isdigit()):
                return None
            rtr, rest = True, ""
        elif "_" in rest:  # classic frame with a len8_dlc suffix: data_D
            rest = rest.partition("_")[0]
        data = bytes.fromhex(rest)
    except ValueError:
        return None
    if ts != ts or ts in (float("inf"), float("-inf")) or (not ext and can_id > 0x7FF) or len(data) > 64:
        return None
    err = ext and bool(can_id & CAN_ERR_FLAG)
    return CaptureFrame(ts, can_id & _EFF_MASK, ext, fd, brs, esi, rtr, err, data)


class Capture:
    """A capture file, checked for its format; `frames()` reads it (module docstring)."""

    def __init__(self, path: str | Path, epoch: int = 0) -> None:
        self.path = Path(path)
        self.epoch = check_epoch(epoch)
        try:
            self.suffix = check_log_name(str(self.path))
        except ValueError as exc:
            raise CaptureError(f"{self.path}: not a CAN capture: {str(exc).split(': ', 1)[-1]}") from None
        if not self.path.is_file():
            raise CaptureError(f"{self.path}: no such file" if not self.path.exists() else f"{self.path}: not a file")
        self.bad_lines = 0
        self.bad_examples: list[tuple[int, str]] = []  # (line number, text)
        self.frames_read = 0

    def frames(self) -> Iterator:
        """Every frame, in file order (CaptureFrame for candump text, can.Message otherwise)."""
        self.bad_lines, self.bad_examples, self.frames_read = 0, [], 0
        if self.suffix in (".log", ".log.gz"):
            yield from self._candump()
        else:
            yield from self._python_can()
        if self.frames_read == 0:
            if self.bad_lines:
                raise CaptureError(f"{self.path}: not a CAN capture ({self.bad_lines} line(s), none of them a "
                                   "candump -L frame; record with candump -L or -l)")
            if self.suffix in (".log", ".log.gz"):
                raise CaptureError(f"{self.path}: the capture is empty (no frame)")
            raise CaptureError(f"{self.path}: no frame in it (an empty {self.suffix[1:].upper()} file, or not one)")

    def _open_text(self):
        if self.suffix == ".log.gz":
            return gzip.open(self.path, "rt", encoding="utf-8", errors="replace", newline="\n")
        return open(self.path, encoding="utf-8", errors="replace", newline="\n")  # noqa: SIM115

    def _candump(self) -> Iterator[CaptureFrame]:
        parse, epoch = parse_candump_line, self.epoch
        try:
            with self._open_text() as fh:
                for no, line in enumerate(fh, 1):
                    f = parse(line, epoch)
                    if f is not None:
                        self.frames_read += 1
                        yield f
                    elif line.strip():
                        self.bad_lines += 1
                        if len(self.bad_examples) < BAD_EXAMPLES:
                            self.bad_examples.append((no, line.strip()[:120]))
        except gzip.BadGzipFile as exc:
            raise CaptureError(f"{self.path}: not a gzip file ({exc})") from None
        except (EOFError, zlib.error) as exc:
            raise CaptureError(f"{self.path}: the gzip data is truncated or damaged ({exc}); "
                               f"{self.frames_read} frames could be read before it") from None
        except OSError as exc:
            raise CaptureError(f"{self.path}: cannot be read ({exc.strerror or exc})") from None

    def _python_can(self) -> Iterator:
        kind = self.suffix[1:].upper()
        try:
            reader = open_reader(self.path)
        except Exception as exc:  # noqa: BLE001 - each reader raises its own types for a bad file
            raise CaptureError(f"{self.path}: not a readable {kind} file ({_first_line(exc)})") from None
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001
                raise CaptureError(f"{self.path}: not a readable {kind} file after {self.frames_read} frames "
                                   f"({_first_line(exc)})") from None
            self.frames_read += 1
            if self.epoch and msg.timestamp is not None:
                msg.timestamp -= self.epoch
            yield msg
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def read_capture(path: str | Path, epoch: int = 0) -> Capture:
    """The capture at `path`, its format checked (CaptureError otherwise); read it with `frames()`.
    ``epoch`` (`bus.logtime`): the frames' time stamps are seconds after it (a run's log: its
    recorded ``log_epoch``; 0, the default: as written)."""
    return Capture(path, epoch)
