"""``shm://NAME``: a CAN FD bus between the processes of one machine in shared memory.

The python-can-remote relay carries each frame through a websocket, a relay thread and a
second websocket: 1.0-1.2 ms command round trip on these 2 cores, half a 2 ms step. Here a
frame costs a copy into shared memory and a ``futex`` wake-up.

The ring is a sealed ``memfd`` of the hosting process (``ShmHost``), named on the machine by the
symlink ``/dev/shm/wmr-can-NAME -> /proc/<host pid>/fd/<fd>``:

  * its pages are reserved when it is created (``posix_fallocate``: no room is one line then,
    never a SIGBUS later) and it is sealed against shrinking and growing (``F_SEAL_SHRINK``,
    ``F_SEAL_GROW``, ``F_SEAL_SEAL``): nobody can truncate it under a mapping (a truncated ring
    file killed every process on it with SIGBUS). A handle opens only a sealed ring;
  * it lives exactly as long as its host and the handles on it: a host killed with SIGKILL
    leaves no memory behind, only its dangling symlink, which the next host on the machine
    removes (``reclaim_stale``), whatever its name; a ring whose host has died never blocks
    its name;
  * liveness is by open-file-description locks on bytes of the ring (``F_OFD_SETLK``; the
    kernel drops them with the last descriptor, so a dead process never looks alive and a
    reused pid never does either): byte 0 the host, byte 1 the plant side (``claim_plant``:
    one plant per bus; a second ``run --realtime`` or ``wmr-cosim plant`` on a bus that has one
    is refused in one line before anything runs), byte 16 + s the owner of slot s.

Layout (all words little-endian uint32; x86-64 only, whose total store order the lock-free
rings rely on):

    header   magic, version, slots, capacity, seq (the futex word), closed, host pid, plant pid
    slots    per participant: head, pid, generation, base   (one sending ring each)
    rings    slots x capacity records of 80 bytes: id u32, flags u16, length u8, -, time f64, data[64]

A handle checks every header field before it maps anything (magic, version, slots 1..64,
capacity 1..65536, the size they give against the file's, the seals): anything else is "not a
wmr-cosim bus", one line (``can.CanInitializationError``; exit 2 from the command line).

Every bus handle owns one *single-producer* ring (a slot, claimed by its lock) and reads every
other ring with its own cursor: broadcast with no lock on the data path. A sender writes the
record, then advances its head, then changes ``seq`` and wakes the futex; a receiver finding
nothing new spins for ``spin_s`` and then sleeps in ``FUTEX_WAIT`` on the value of ``seq`` it
read before it looked (the kernel compares: no lost wake-up). Frames from one sender arrive in
the order sent; frames of different senders in the order the receiver finds them (as on a bus,
no global order is promised). A received frame carries the receiver's clock as its time stamp
(as a CAN interface stamps what it receives), never the sender's; its ID is masked to 11 or 29
bits and its length to 64.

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
import errno
import fcntl
import mmap
import os
import signal
import struct
import sys
import time
from typing import Optional

import can

from .shm_ring import (CAPACITY, HDR_WORDS, LOCK_HOST, LOCK_SLOT0, MAGIC, MAX_CAPACITY, MAX_DATA,
                       MAX_SLOTS, PREFIX, REC, S_BASE, S_GEN, S_HEAD, S_PID, SEALS, SHM_DIR, SLOT_WORDS, SLOTS,
                       VERSION, W_CAP, W_CLOSED, W_HOST, W_MAGIC, W_SEQ, W_SLOTS, W_VERSION, _M32, F_BRS,
                       F_ERR, F_ESI, F_EXT, F_FD, F_RTR, CHECK_S, SPIN_S, PlantClaim, ShmNoRoom, _DirLock,
                       _check_ring, _held, _inspect, _lock, _open_ring, _size, claim_plant, hosted, reclaim_stale,
                       shm_available, shm_path)

__all__ = ["ShmBus", "ShmHost", "ShmNoRoom", "PlantClaim", "claim_plant", "hosted", "reclaim_stale", "shm_path",
           "shm_available", "CAPACITY", "SLOTS", "CHECK_S", "SPIN_S", "SHM_DIR", "PREFIX"]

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


class _Segment:
    """The mapped ring, its uint32 view and the futex address."""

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
    """Creates ``shm://NAME`` (a sealed memfd named by a link in /dev/shm) and removes it at ``stop()``;
    every handle sees the stop. ShmNoRoom if the machine has no room for it; CanInitializationError
    if NAME is hosted by a live process or taken by a file that is not a ring."""

    def __init__(self, name: str, *, slots: int = SLOTS, capacity: int = CAPACITY):
        ok, why = shm_available()
        if not ok:
            raise can.CanInitializationError(why)
        if not (1 <= slots <= MAX_SLOTS and 1 <= capacity <= MAX_CAPACITY):
            raise ValueError(f"slots 1..{MAX_SLOTS}, capacity 1..{MAX_CAPACITY}")
        self.name, self.path = name, shm_path(name)
        self.size = size = _size(slots, capacity)
        self._stopped = True
        reclaim_stale()
        fd = os.memfd_create(PREFIX + name, os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
        try:
            os.fchmod(fd, 0o600)
            os.ftruncate(fd, size)
            try:
                os.posix_fallocate(fd, 0, size)  # every page now: no SIGBUS when memory runs out later
            except OSError as exc:
                raise ShmNoRoom(f"shm://{name}: no room for its {size / 1e6:.1f} MB ring "
                                f"({exc.strerror or exc})") from None
            fcntl.fcntl(fd, fcntl.F_ADD_SEALS, SEALS)
            if not _lock(fd, LOCK_HOST):  # (a fresh file: nobody else has it)
                raise can.CanInitializationError(f"shm://{name}: cannot lock its own ring")
            self.seg = _Segment(fd, size)
        except BaseException:
            if getattr(self, "seg", None) is None:
                os.close(fd)
            raise
        w = self.seg.words
        w[W_VERSION], w[W_SLOTS], w[W_CAP], w[W_CLOSED], w[W_HOST] = VERSION, slots, capacity, 0, os.getpid()
        w[W_MAGIC] = MAGIC  # last: a handle opening now sees a complete header or none
        try:
            with _DirLock():
                state, why = _inspect(self.path)
                if state in ("live", "foreign"):
                    raise can.CanInitializationError(f"shm://{name}: {self.path} {why}" if state == "foreign"
                                                     else f"shm://{name} is already {why}")
                if state == "stale":
                    os.unlink(self.path)
                try:
                    os.symlink(f"/proc/{os.getpid()}/fd/{fd}", self.path)
                except OSError as exc:
                    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                        raise ShmNoRoom(f"shm://{name}: no room in {SHM_DIR} for its name "
                                        f"({exc.strerror})") from None
                    raise can.CanInitializationError(f"shm://{name}: cannot name it in {SHM_DIR} "
                                                     f"({exc.strerror or exc})") from None
        except BaseException:
            self.seg.close()
            raise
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
            if os.readlink(self.path) == f"/proc/{os.getpid()}/fd/{self.seg.fd}":
                os.unlink(self.path)  # (only our own link: a later host's stays)
        except OSError:
            pass
        self.seg.close()

    def __enter__(self) -> "ShmHost":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class ShmBus(can.BusABC):
    """A python-can bus on ``shm://NAME`` (module docstring). CAN FD, 11- and 29-bit IDs."""

    timed_recv_ends = True  # recv(timeout) returns at its timeout (cosim.hil.wallclock.selectable)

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
        what = f"shm://{channel}"
        path = shm_path(channel)
        try:
            fd = _open_ring(path)
        except FileNotFoundError:
            why = "its host is gone" if os.path.islink(path) else "nothing hosts it"
            raise can.CanInitializationError(f"no bus {what} on this machine ({why})") from None
        except OSError as exc:
            raise can.CanInitializationError(f"{what}: cannot be opened ({exc.strerror or exc})") from None
        try:
            slots, cap = _check_ring(fd, what)
            if not _held(fd, LOCK_HOST):
                host = struct.unpack("<I", os.pread(fd, 4, 4 * W_HOST))[0]
                raise can.CanInitializationError(f"{what}: its host (process {host}) is gone")
            self.seg = seg = _Segment(fd, _size(slots, cap))
            w = seg.words
            if w[W_CLOSED]:
                raise can.CanInitializationError(f"{what} has been closed")
            mine = next((s for s in range(slots) if _lock(fd, LOCK_SLOT0 + s)), None)  # the kernel arbitrates
            if mine is None:
                raise can.CanInitializationError(f"{what}: all {slots} slots in use")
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
            ext = bool(flags & F_EXT)
            return can.Message(timestamp=time.time(), arbitration_id=fid & (0x1FFFFFFF if ext else 0x7FF),
                               is_extended_id=ext,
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
        fd = self.seg.fd
        if not _held(fd, LOCK_HOST):
            raise can.CanOperationError(f"{self.channel_info}: its host (process {w[W_HOST]}) is gone")
        for p in self._peers:
            pid = w[p[0] + S_PID]
            if pid and p[4] != self.slot and not _held(fd, LOCK_SLOT0 + p[4]):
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
                if seg.words[self._own + S_PID] == os.getpid():
                    seg.words[self._own + S_PID] = 0
            except (OSError, ValueError):
                pass
            seg.close()  # (closing the descriptor drops the slot's lock)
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
        return 3 if isinstance(exc, ShmNoRoom) else 2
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
