"""The CAN log writer thread of the compiled step: frame buffers in, log files out.

    w = LogWriter(path, channel="vcan0", append=False, epoch=0)
    w.submit(F)            # after a chunk: frames [0, F.n[0]) are copied; returns at once
    w.flush()              # checkpoints: returns when everything submitted is written to the file
    w.stop()               # the rest, and the file closed

`submit` copies the frames into a buffer of the writer's pool (the step reuses its own buffer
at once and never waits for the disk; the pool grows while the disk lags) and queues it. The
thread formats candump ``.log`` / ``.log.gz`` with the compiled formatter
(`bus.compiled.candump.candump_lines`, nogil, so it overlaps the next chunk), compresses with
``gzip.compress(..., mtime=0)`` and writes: exactly the bytes, and for ``.log.gz`` exactly the
gzip members, of `bus.log.CandumpWriter` (the same ``epoch``: the lines are stamped
``epoch + t``, `bus.logtime`) fed the same frames as `can.Message`s (``to_messages``)
with ``flush()`` at the same points: one member per `WRITE_FRAMES` (4096) frames counted since the
last member, and one at every ``flush()``/``stop()`` that has frames pending. ``.asc``, ``.blf``
and ``.mf4`` go through `bus.log.open_logger`'s python-can/asammdf writers, fed with
``to_messages`` in the thread.

Errors: an ``OSError`` in the thread (disk full, EIO, a read-only file system) stops the
writing; the next ``submit``/``flush``/``stop`` in the caller's thread raises
`wmr_cosim.errors.StorageError` (one line naming the file). No call waits for a thread that has
died. For checkpoints the writer offers what `CandumpWriter` offers: ``file`` (``flush()``,
``fileno()``, ``name``), ``last_timestamp`` (the first time stamp, for the first-time-stamp
rule across a resume) and ``frames``.
"""
from __future__ import annotations

import gzip
import queue
import threading
from collections import deque
from pathlib import Path

import numpy as np
from wmr_cosim.errors import StorageError

from .compiled.candump import candump_lines, channel_bytes, line_max
from .compiled.frames import Frames, make_frames, to_messages
from .log import DEFAULT_CHANNEL, GZIP_LEVEL, WRITE_FRAMES, check_log_name, open_logger
from .logtime import check_epoch

__all__ = ["LogWriter"]

_FRAMES, _FLUSH, _STOP, _SET_FIRST = range(4)
POOL_FRAMES = 256  # the smallest pooled copy buffer (a larger submission gets the next power of two)


class _Candump:
    """candump text into a file, one write (a gzip member for .log.gz) per block of frames."""

    def __init__(self, path: Path, channel: str, append: bool, level: int | None, write_frames: int,
                 epoch: int = 0):
        self.raw = open(path, "ab" if append else "wb")  # noqa: SIM115 - closed by close()
        self.epoch = epoch
        self.level = level
        self.write_frames = max(1, int(write_frames))
        self.chan = channel_bytes(channel)
        self.first = np.full(1, np.nan)
        self.out = np.zeros(self.write_frames * line_max(self.chan), np.uint8)
        self.pos = 0
        self.pending = 0
        self.frames = 0

    def write(self, B: Frames, n: int) -> None:
        i = 0
        while i < n:
            k = min(n - i, self.write_frames - self.pending)
            self.pos, j = candump_lines(B, i, i + k, self.chan, self.first, self.out, self.pos,
                                        self.epoch)
            assert j == i + k  # (out holds write_frames longest lines)
            self.pending += k
            i += k
            if self.pending >= self.write_frames:
                self._emit()

    def _emit(self) -> None:
        if self.pending:
            data = memoryview(self.out)[: self.pos]
            if self.level is not None:
                data = gzip.compress(data, compresslevel=self.level, mtime=0)
            self.raw.write(data)
            self.frames += self.pending
            self.pos = self.pending = 0
        self.raw.flush()

    def flush(self) -> None:
        self._emit()

    def close(self, failed: bool) -> None:
        if failed:
            try:
                self.raw.close()
            except OSError:
                pass
            return
        try:
            self._emit()
        finally:
            self.raw.close()

    def fileno(self) -> int:
        return self.raw.fileno()


class _Listener:
    """A python-can / asammdf writer of `open_logger` (.asc, .blf, .mf4) fed with to_messages."""

    def __init__(self, path: Path, channel: str, epoch: int = 0):
        self.inner = open_logger(path, channel, epoch=epoch)
        self.frames = 0
        self.first = np.full(1, np.nan)

    def write(self, B: Frames, n: int) -> None:
        on = self.inner.on_message_received
        for m in to_messages(B, 0, n):
            on(m)
        self.frames += n

    def flush(self) -> None:
        f = getattr(getattr(self.inner, "inner", self.inner), "file", None)
        if f is not None and hasattr(f, "flush") and not getattr(f, "closed", False):
            f.flush()

    def close(self, failed: bool) -> None:
        self.inner.stop()

    def fileno(self) -> int:
        f = getattr(getattr(self.inner, "inner", self.inner), "file", None)
        return f.fileno()


class _File:
    """The writer as a checkpoint sees a log file (CandumpWriter's ``file``)."""

    def __init__(self, w: "LogWriter") -> None:
        self._w = w

    def flush(self) -> None:
        self._w.flush()

    def fileno(self) -> int:
        return self._w._sink.fileno()

    @property
    def name(self) -> str:
        return str(self._w.path)


class LogWriter:
    """A CAN log written by a thread from frame buffers (module docstring)."""

    def __init__(self, path: str | Path, channel: str = DEFAULT_CHANNEL, *, append: bool = False,
                 write_frames: int = WRITE_FRAMES, epoch: int = 0) -> None:
        self.path = Path(path)
        suffix = check_log_name(str(path))
        self.epoch = check_epoch(epoch)
        if append and suffix not in (".log", ".log.gz"):
            raise ValueError(f"{self.path.name}: only a candump .log or .log.gz can be appended to")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if suffix in (".log", ".log.gz"):
                level = GZIP_LEVEL if suffix == ".log.gz" else None
                self._sink = _Candump(self.path, channel, append, level, write_frames, self.epoch)
            else:
                self._sink = _Listener(self.path, channel, self.epoch)
        except OSError as exc:
            raise StorageError(self._message(exc)) from None
        self.channel = channel
        self.file = _File(self)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._free: deque[Frames] = deque()
        self._error: BaseException | None = None
        self._reported = False
        self._stopped = False
        self._submitted = 0
        self._thread = threading.Thread(target=self._run, name=f"can-log {self.path.name}", daemon=True)
        self._thread.start()

    # -- the caller's side -------------------------------------------------------------------
    def submit(self, F: Frames, start: int = 0, stop: int | None = None) -> None:
        """Queue a copy of frames [start, stop) of F (default: all F.n[0]); never waits for the disk."""
        self._check()
        stop = int(F.n[0]) if stop is None else int(stop)
        n = stop - int(start)
        if n <= 0:
            return
        B = self._buffer(n)
        s = slice(int(start), stop)
        B.fid[:n] = F.fid[s]
        B.flags[:n] = F.flags[s]
        B.dlen[:n] = F.dlen[s]
        B.t[:n] = F.t[s]
        B.data[:n] = F.data[s]
        B.n[0] = n
        self._submitted += n
        self._q.put((_FRAMES, B, n))

    def flush(self) -> None:
        """Return when every frame submitted so far is written (a member for .log.gz) and flushed."""
        self._check()
        self._wait(_FLUSH)
        self._check()

    def stop(self) -> None:
        """Write the rest, close the file, end the thread (idempotent). A storage error not yet
        raised is raised here."""
        if not self._stopped:
            self._stopped = True
            if self._thread.is_alive():
                self._wait(_STOP)
                self._thread.join()
        if self._error is not None and not self._reported:
            self._check()

    @property
    def frames(self) -> int:
        """Frames written to the file so far (all submitted ones after flush())."""
        return self._sink.frames

    @property
    def submitted(self) -> int:
        return self._submitted

    @property
    def last_timestamp(self) -> float | None:
        """The first frame's time stamp (CandumpWriter's name); None before any frame. Exact
        after flush()."""
        v = float(self._sink.first[0])
        return None if v != v else v

    @last_timestamp.setter
    def last_timestamp(self, value: float | None) -> None:
        """Set the first time stamp (a resumed log continues the rule of the frames before)."""
        self._check()
        self._wait(_SET_FIRST, np.nan if value is None else float(value))

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- helpers -------------------------------------------------------------------------------
    def _message(self, exc: BaseException) -> str:
        why = getattr(exc, "strerror", None) or (str(exc).splitlines() or [type(exc).__name__])[0]
        return f"{self.path}: could not write the CAN log ({why})"

    def _check(self) -> None:
        if self._error is not None:
            self._reported = True
            exc = self._error
            if isinstance(exc, OSError):
                raise StorageError(self._message(exc)) from None
            raise exc
        if self._stopped:
            raise ValueError(f"{self.path.name}: the log writer is stopped")

    def _buffer(self, n: int) -> Frames:
        free = self._free
        for _ in range(len(free)):
            try:
                B = free.popleft()
            except IndexError:
                break
            if B.fid.shape[0] >= n:
                return B
        return make_frames(max(POOL_FRAMES, 1 << (n - 1).bit_length()))

    def _wait(self, kind: int, arg=None) -> None:
        done = threading.Event()
        self._q.put((kind, done, arg))
        while not done.wait(0.25):
            if not self._thread.is_alive():
                break

    # -- the thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        sink = self._sink
        while True:
            kind, a, b = self._q.get()
            try:
                if kind == _FRAMES:
                    if self._error is None:
                        sink.write(a, b)
                    self._free.append(a)
                elif kind == _FLUSH:
                    if self._error is None:
                        sink.flush()
                elif kind == _SET_FIRST:
                    sink.first[0] = b
                elif kind == _STOP:
                    try:
                        sink.close(self._error is not None)
                    finally:
                        a.set()
                    return
            except Exception as exc:  # noqa: BLE001 - reported in the caller's thread
                if self._error is None:
                    self._error = exc
                if kind == _STOP:
                    return
            finally:
                if kind in (_FLUSH, _SET_FIRST):
                    a.set()
