"""``shm://NAME``: a CAN FD bus between the processes of one machine in shared memory.

The python-can-remote relay carries each frame through a websocket, a relay thread and a
second websocket: 1.0-1.2 ms command round trip on these 2 cores, half a 2 ms step. Here a
frame costs a copy into shared memory and a ``futex`` wake-up.

Layout of ``/dev/shm/wmr-can-NAME`` (all words little-endian uint32; x86-64 only, whose
total store order the lock-free rings rely on):

    header   magic, version, slots, capacity, seq (the futex word), closed, host pid
    slots    per participant: head, pid, generation, base   (one sending ring each)
    rings    slots x capacity records of 80 bytes: id u32, flags u16, length u8, -, time f64, data[64]

Every bus handle owns one *single-producer* ring (a slot, claimed under ``flock``) and
reads every other ring with its own cursor: broadcast with no lock on the data path. A
sender writes the record, then advances its head, then changes ``seq`` and wakes the
futex; a receiver finding nothing new spins for ``spin_s`` and then sleeps in
``FUTEX_WAIT`` on the value of ``seq`` it read before it looked (the kernel compares:
no lost wake-up). Frames from one sender arrive in the order sent; frames of different
senders in the order the receiver finds them (as on a bus, no global order is promised).

Error handling, as for the other buses (`bus.url`):
  * a frame longer than 64 bytes (8 for classic CAN) is refused on send
    (``can.CanOperationError``, counted in ``refused``); nothing longer can be read;
  * a receiver that falls a whole ring behind a sender loses the oldest frames: counted in
    ``frames_lost``, never a crash; the sender never waits;
  * the host (``ShmHost``, the process that created the bus) stopping or dying, is seen by
    every handle within ``CHECK_S``: ``recv``/``send`` raise ``can.CanOperationError``, as a
    python-can-remote client does when its relay goes away; a participant that dies is
    counted in ``peers_lost`` (its slot is reused by the next handle that opens).

``ShmHost(name)`` creates the bus and removes it at ``stop()``; ``python -m
wmr_cosim.bus.shm NAME`` hosts one until SIGTERM / Ctrl-C (for plant and controllers
started by hand, as ``python -m can_remote`` is for ``remote://``).
"""
from __future__ import annotations

import ctypes
import fcntl
import mmap
import os
import platform
import signal
import struct
import sys
import time
from typing import Optional

import can

__all__ = ["ShmBus", "ShmHost", "shm_path", "shm_available", "CAPACITY", "SLOTS", "CHECK_S", "SPIN_S"]

MAGIC = 0x4D485357  # "WSHM"
VERSION = 1
SLOTS = 16  # participants per bus
CAPACITY = 1024  # frames per sender ring (a paper key-frame is 147 segments)
REC = struct.Struct("<IHBxd64s")  # 80 bytes
HDR_WORDS = 16  # 64-byte header
SLOT_WORDS = 16  # 64 bytes per slot header
W_MAGIC, W_VERSION, W_SLOTS, W_CAP, W_SEQ, W_CLOSED, W_HOST = range(7)
S_HEAD, S_PID, S_GEN, S_BASE = range(4)
CHECK_S = 0.1  # host/peer liveness check period
SPIN_S = 2e-5  # default spin before sleeping in FUTEX_WAIT
MAX_DATA = 64
_M32 = 0xFFFFFFFF
F_EXT, F_FD, F_BRS, F_ESI, F_RTR, F_ERR = 1, 2, 4, 8, 16, 32

_FUTEX_WAIT, _FUTEX_WAKE = 0, 1  # not FUTEX_PRIVATE: the word is shared between processes
_SYS_FUTEX = 202  # x86-64


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = None


def _syscall():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(None, use_errno=True)
        _libc.syscall.restype = ctypes.c_long
    return _libc.syscall


def shm_available() -> tuple[bool, str]:
    if not sys.platform.startswith("linux"):
        return False, "shm:// needs Linux (futex)"
    if platform.machine() not in ("x86_64", "AMD64"):
        return False, f"shm:// needs x86-64 (its lock-free rings rely on its store order), not {platform.machine()}"
    if not os.path.isdir("/dev/shm"):
        return False, "no /dev/shm"
    return True, ""


def shm_path(name: str) -> str:
    return f"/dev/shm/wmr-can-{name}"


def _size(slots: int, capacity: int) -> int:
    return 4 * HDR_WORDS + 4 * SLOT_WORDS * slots + REC.size * slots * capacity


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _Segment:
    """The mapped file, its uint32 view and the futex address."""

    def __init__(self, fd: int, size: int):
        self.fd = fd
        self.mm = mmap.mmap(fd, size)
        self.words = memoryview(self.mm).cast("I")
        self._anchor = ctypes.c_uint32.from_buffer(self.mm, 4 * W_SEQ)
        self.seq_addr = ctypes.addressof(self._anchor)
        self._sys = _syscall()

    def wake(self) -> None:
        w = self.words
        w[W_SEQ] = (w[W_SEQ] + 1) & _M32
        self._sys(_SYS_FUTEX, ctypes.c_void_p(self.seq_addr), _FUTEX_WAKE, 0x7FFFFFFF, None, None, 0)

    def wait(self, seen: int, timeout: float) -> None:
        ts = _Timespec(int(timeout), int((timeout % 1.0) * 1e9))
        self._sys(_SYS_FUTEX, ctypes.c_void_p(self.seq_addr), _FUTEX_WAIT, ctypes.c_uint32(seen), ctypes.byref(ts),
                  None, 0)

    def close(self) -> None:
        self.words.release()
        del self._anchor
        self.mm.close()
        os.close(self.fd)


class ShmHost:
    """Creates ``shm://NAME`` and removes it at ``stop()``; every handle sees the stop."""

    def __init__(self, name: str, *, slots: int = SLOTS, capacity: int = CAPACITY):
        ok, why = shm_available()
        if not ok:
            raise can.CanInitializationError(why)
        self.name, self.path = name, shm_path(name)
        size = _size(slots, capacity)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            fd = os.open(self.path, os.O_RDWR)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                st = os.fstat(fd)
                if st.st_size >= 4 * HDR_WORDS:
                    with mmap.mmap(fd, 4 * HDR_WORDS) as mm:
                        magic, _, _, _, _, closed, host = struct.unpack_from("<7I", mm, 0)
                    if magic == MAGIC and not closed and _alive(host):
                        raise can.CanInitializationError(f"shm://{name} is already hosted by process {host}")
                os.unlink(self.path)  # a stale bus left by a process that died
            finally:
                os.close(fd)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        os.ftruncate(fd, size)
        self.seg = _Segment(fd, size)
        w = self.seg.words
        w[W_VERSION], w[W_SLOTS], w[W_CAP], w[W_CLOSED], w[W_HOST] = VERSION, slots, capacity, 0, os.getpid()
        w[W_MAGIC] = MAGIC  # last: a handle opening now sees a complete header or none
        self._stopped = False

    @property
    def url(self) -> str:
        return f"shm://{self.name}"

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self.seg.words[W_CLOSED] = 1
        self.seg.wake()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        self.seg.close()

    def __enter__(self) -> "ShmHost":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class ShmBus(can.BusABC):
    """A python-can bus on ``shm://NAME`` (module docstring). CAN FD, 11- and 29-bit IDs."""

    timed_recv_ends = True  # recv(timeout) returns at its timeout (cosim.clocks.selectable)

    def __init__(self, channel: str, receive_own_messages: bool = False, spin_s: float = SPIN_S,
                 can_filters=None, **kwargs):
        ok, why = shm_available()
        if not ok:
            raise can.CanInitializationError(why)
        self.channel_info = f"shm://{channel}"
        self.name = channel
        self.receive_own_messages = receive_own_messages
        self.spin_s = float(spin_s)
        self.refused = 0
        self.frames_lost = 0
        self.peers_lost = 0
        self._dead: set[tuple[int, int]] = set()
        try:
            fd = os.open(shm_path(channel), os.O_RDWR)
        except FileNotFoundError:
            raise can.CanInitializationError(f"no bus shm://{channel} on this machine (nothing hosts it)") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            if os.fstat(fd).st_size < 4 * HDR_WORDS:
                raise can.CanInitializationError(f"shm://{channel} is not a wmr-cosim bus")
            magic, version, slots, cap = struct.unpack_from("<4I", os.pread(fd, 16, 0))
            if magic != MAGIC or version != VERSION:
                raise can.CanInitializationError(f"shm://{channel} is not a wmr-cosim bus of version {VERSION}")
            self.seg = seg = _Segment(fd, _size(slots, cap))
            w = seg.words
            if w[W_CLOSED]:
                raise can.CanInitializationError(f"shm://{channel} has been closed")
            mine = None
            for s in range(slots):
                pid = w[HDR_WORDS + s * SLOT_WORDS + S_PID]
                if pid == 0 or not _alive(pid):
                    mine = s
                    break
            if mine is None:
                raise can.CanInitializationError(f"shm://{channel}: all {slots} slots in use")
            b = HDR_WORDS + mine * SLOT_WORDS
            w[b + S_GEN] = (w[b + S_GEN] + 1) & _M32
            w[b + S_BASE] = w[b + S_HEAD]
            w[b + S_PID] = os.getpid()
        except BaseException:
            if getattr(self, "seg", None) is not None:
                self.seg.close()
            else:
                os.close(fd)
            raise
        finally:
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            except OSError:
                pass
        self.slots, self.cap, self.slot = slots, cap, mine
        self._rings = 4 * HDR_WORDS + 4 * SLOT_WORDS * slots
        self._own = b
        # per other slot: [header word index, generation seen, cursor, pid seen, slot]
        self._peers = []
        for s in range(slots):
            if s == mine and not receive_own_messages:
                continue
            hb = HDR_WORDS + s * SLOT_WORDS
            self._peers.append([hb, w[hb + S_GEN], w[hb + S_HEAD], w[hb + S_PID], s])
        self._next_check = time.monotonic() + CHECK_S
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _open_or_raise(self) -> None:
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info}: this bus handle is shut down")

    # -- sending ---------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        self._open_or_raise()
        n = len(msg.data)
        if n > (MAX_DATA if msg.is_fd else 8):
            self.refused += 1
            raise can.CanOperationError(f"{self.channel_info}: {n}-byte frame 0x{msg.arbitration_id:X} refused "
                                        f"(a {'CAN FD' if msg.is_fd else 'classic CAN'} frame carries at most "
                                        f"{MAX_DATA if msg.is_fd else 8})")
        self._check_peers()
        w = self.seg.words
        head = w[self._own + S_HEAD]
        flags = ((F_EXT if msg.is_extended_id else 0) | (F_FD if msg.is_fd else 0)
                 | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0)
                 | (F_RTR if msg.is_remote_frame else 0) | (F_ERR if msg.is_error_frame else 0))
        REC.pack_into(self.seg.mm, self._rings + REC.size * (self.slot * self.cap + head % self.cap),
                      msg.arbitration_id, flags, n, time.time(), bytes(msg.data))
        w[self._own + S_HEAD] = (head + 1) & _M32  # after the record (x86-64: stores in program order)
        self.seg.wake()

    # -- receiving ---------------------------------------------------------------------------
    def _poll(self) -> can.Message | None:
        w = self.seg.words
        cap = self.cap
        for p in self._peers:
            hb = p[0]
            head = w[hb + S_HEAD]
            if head == p[2]:
                continue
            gen = w[hb + S_GEN]
            if gen != p[1]:  # a new owner of the slot: start at the head it found
                p[1], p[2], p[3] = gen, w[hb + S_BASE], w[hb + S_PID]
                if head == p[2]:
                    continue
            ahead = (head - p[2]) & _M32
            if ahead >= cap:  # fell a ring behind: the oldest frames were overwritten
                self.frames_lost += ahead - cap + 1
                p[2] = (head - cap + 1) & _M32
            cur = p[2]
            fid, flags, n, ts, data = REC.unpack_from(self.seg.mm, self._rings + REC.size * (p[4] * cap + cur % cap))
            if (w[hb + S_HEAD] - cur) & _M32 >= cap:  # overwritten while copied
                self.frames_lost += 1
                p[2] = (cur + 1) & _M32
                return self._poll()
            p[2] = (cur + 1) & _M32
            return can.Message(timestamp=ts, arbitration_id=fid, is_extended_id=bool(flags & F_EXT),
                               is_remote_frame=bool(flags & F_RTR), is_error_frame=bool(flags & F_ERR),
                               channel=self.channel_info, data=bytearray(data[:min(n, MAX_DATA)]),
                               is_fd=bool(flags & F_FD), is_rx=True, bitrate_switch=bool(flags & F_BRS),
                               error_state_indicator=bool(flags & F_ESI), check=False)
        return None

    def _check_peers(self) -> None:
        now = time.monotonic()
        if now < self._next_check:
            return
        self._next_check = now + CHECK_S
        w = self.seg.words
        if w[W_CLOSED]:
            raise can.CanOperationError(f"{self.channel_info} was closed by its host")
        host = w[W_HOST]
        if not _alive(host):
            raise can.CanOperationError(f"{self.channel_info}: its host (process {host}) is gone")
        for p in self._peers:
            pid = w[p[0] + S_PID]
            if pid and not _alive(pid):
                key = (p[4], w[p[0] + S_GEN])
                if key not in self._dead:  # counted once per owner of the slot
                    self._dead.add(key)
                    self.peers_lost += 1

    def _next(self) -> can.Message | None:
        """The next frame passing the acceptance filters (applied here: python-can's recv(0)
        would give up at the first frame they reject)."""
        poll, match = self._poll, self._matches_filters
        msg = poll()
        while msg is not None and self._filters and not match(msg):
            msg = poll()
        return msg

    def _recv_internal(self, timeout: Optional[float]):
        self._open_or_raise()
        msg = self._next()
        if msg is not None or (timeout is not None and timeout <= 0):
            if msg is None:
                self._check_peers()
            return msg, True
        pc = time.perf_counter
        t = pc()
        end = t + timeout if timeout is not None else float("inf")
        spin_end = min(end, t + self.spin_s)
        while pc() < spin_end:
            msg = self._next()
            if msg is not None:
                return msg, True
        seg = self.seg
        w = seg.words
        while True:
            seen = w[W_SEQ]
            msg = self._next()
            if msg is not None:
                return msg, True
            self._check_peers()
            rem = end - pc()
            if rem <= 0:
                return None, False
            seg.wait(seen, min(rem, CHECK_S))

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        seg = getattr(self, "seg", None)
        if seg is not None:
            try:
                fcntl.flock(seg.fd, fcntl.LOCK_EX)
                if seg.words[self._own + S_PID] == os.getpid():
                    seg.words[self._own + S_PID] = 0
            except (OSError, ValueError):
                pass
            seg.close()
            self.seg = None
        super().shutdown()

    def fileno(self) -> int:
        raise NotImplementedError("shm:// has no file descriptor (its recv(timeout) waits on a futex)")


def main(argv: list[str] | None = None) -> int:
    """``python -m wmr_cosim.bus.shm NAME``: host shm://NAME until SIGTERM or Ctrl-C."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m wmr_cosim.bus.shm NAME", file=sys.stderr)
        return 2
    try:
        host = ShmHost(argv[0])
    except can.CanInitializationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    print(f"hosting {host.url} ({host.path}); stop with Ctrl-C", file=sys.stderr)
    try:
        signal.pause()
    except KeyboardInterrupt:
        pass
    finally:
        host.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
