"""The ring of ``shm://NAME`` as every process on it agrees (bus/shm.py is the bus): its layout,
the checks a handle makes before it maps one, its name in /dev/shm, and who is alive on it.

Liveness is by open-file-description locks on bytes of the ring (``F_OFD_SETLK``): byte 0 is
held by the host, byte 1 by the plant side (`claim_plant`), byte 16 + s by the owner of slot
s. The kernel drops such a lock with the last descriptor of its holder, so a process killed
with SIGKILL never looks alive, and a pid reused by another process never makes it look so.
The name ``/dev/shm/wmr-can-NAME`` is a symlink to the host's memfd (``/proc/PID/fd/N``);
`_inspect` says what a name is (absent, a live ring, a stale one, something else) and
`reclaim_stale` removes the stale ones (under a flock of /dev/shm itself, as `ShmHost` names
a new ring, so that no two processes remove each other's fresh link).
"""
from __future__ import annotations

import errno
import fcntl
import os
import platform
import stat
import struct
import sys
import time

import can

__all__ = ["ShmNoRoom", "PlantClaim", "claim_plant", "hosted", "reclaim_stale", "shm_path", "shm_available",
           "MAGIC", "VERSION", "SLOTS", "CAPACITY", "MAX_SLOTS", "MAX_CAPACITY", "SEALS", "SHM_DIR", "PREFIX"]

MAGIC = 0x4D485357  # "WSHM"
VERSION = 2  # 1: a regular file in /dev/shm, pid liveness (refused: it could be truncated under a mapping)
SLOTS = 16  # participants per bus
CAPACITY = 1024  # frames per sender ring (a paper key-frame is 147 segments)
MAX_SLOTS = 64  # what a handle accepts in a header
MAX_CAPACITY = 1 << 16
REC = struct.Struct("<IHBxd64s")  # 80 bytes
HDR_WORDS = 16  # 64-byte header
SLOT_WORDS = 16  # 64 bytes per slot header
W_MAGIC, W_VERSION, W_SLOTS, W_CAP, W_SEQ, W_CLOSED, W_HOST, W_PLANT = range(8)
S_HEAD, S_PID, S_GEN, S_BASE = range(4)
LOCK_HOST, LOCK_PLANT, LOCK_SLOT0 = 0, 1, 16  # bytes of the ring locked (F_OFD_SETLK) by their holder
SEALS = fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW | fcntl.F_SEAL_SEAL
CHECK_S = 0.1  # host/peer liveness check period
SPIN_S = 2e-5  # default spin before sleeping in FUTEX_WAIT
MAX_DATA = 64
_M32 = 0xFFFFFFFF
F_EXT, F_FD, F_BRS, F_ESI, F_RTR, F_ERR = 1, 2, 4, 8, 16, 32
SHM_DIR = "/dev/shm"
PREFIX = "wmr-can-"
DIR_LOCK_S = 5.0  # s a host waits for the /dev/shm lock (held for microseconds by the others)

_FLOCK = struct.Struct("hhqqi4x")  # struct flock on x86-64: type, whence, start, len, pid


class ShmNoRoom(can.CanInitializationError):
    """The machine has no room for the ring (memory, or /dev/shm's inodes): one line, exit 3."""


def shm_available() -> tuple[bool, str]:
    if not sys.platform.startswith("linux"):
        return False, "shm:// needs Linux (futex, memfd)"
    if platform.machine() not in ("x86_64", "AMD64"):
        return False, f"shm:// needs x86-64 (its lock-free rings rely on its store order), not {platform.machine()}"
    if not os.path.isdir(SHM_DIR):
        return False, f"no {SHM_DIR}"
    if not hasattr(os, "memfd_create") or not hasattr(fcntl, "F_OFD_SETLK"):
        return False, "shm:// needs memfd_create and open-file-description locks (Linux 3.17+)"
    return True, ""


def shm_path(name: str) -> str:
    return f"{SHM_DIR}/{PREFIX}{name}"


def _size(slots: int, capacity: int) -> int:
    return 4 * HDR_WORDS + 4 * SLOT_WORDS * slots + REC.size * slots * capacity


def _lock(fd: int, byte: int) -> bool:
    """Take the write lock on `byte` for this open file description; False if another holds it."""
    try:
        fcntl.fcntl(fd, fcntl.F_OFD_SETLK, _FLOCK.pack(fcntl.F_WRLCK, os.SEEK_SET, byte, 1, 0))
        return True
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            return False
        raise


def _held(fd: int, byte: int) -> bool:
    """Does any other open file description hold the lock on `byte`? (F_OFD_GETLK)"""
    try:
        got = fcntl.fcntl(fd, fcntl.F_OFD_GETLK, _FLOCK.pack(fcntl.F_WRLCK, os.SEEK_SET, byte, 1, 0))
    except OSError:
        return False
    return _FLOCK.unpack(got)[0] != fcntl.F_UNLCK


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


def _open_ring(path: str) -> int:
    """A descriptor of the file at `path` (the symlink followed), never blocking (a FIFO, a tty)."""
    return os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY)


def _check_ring(fd: int, what: str) -> tuple[int, int]:
    """(slots, capacity) of the ring behind `fd` after checking every header field, the file's
    size and its seals; CanInitializationError "not a wmr-cosim bus" (one line) otherwise.
    Reads with pread only: nothing is mapped until the ring is known to be whole and sealed."""
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        raise can.CanInitializationError(f"{what} is not a wmr-cosim bus (not a regular file)")
    head = os.pread(fd, 4 * HDR_WORDS, 0)
    if len(head) < 4 * HDR_WORDS:
        raise can.CanInitializationError(f"{what} is not a wmr-cosim bus ({st.st_size} bytes, shorter than a header)")
    magic, version, slots, cap = struct.unpack_from("<4I", head)
    if magic != MAGIC:
        raise can.CanInitializationError(f"{what} is not a wmr-cosim bus (magic 0x{magic:08X})")
    if version != VERSION:
        raise can.CanInitializationError(f"{what} is a wmr-cosim bus of version {version}, not {VERSION} "
                                         "(run the same wmr-cosim everywhere)")
    if not (1 <= slots <= MAX_SLOTS and 1 <= cap <= MAX_CAPACITY):
        raise can.CanInitializationError(f"{what} is not a wmr-cosim bus ({slots} slots of {cap} frames)")
    if st.st_size != _size(slots, cap):
        raise can.CanInitializationError(f"{what} is not a wmr-cosim bus ({st.st_size} bytes, its header says "
                                         f"{_size(slots, cap)})")
    try:
        seals = fcntl.fcntl(fd, fcntl.F_GET_SEALS)
    except OSError:
        seals = 0
    if seals & SEALS != SEALS:
        raise can.CanInitializationError(f"{what} is not a wmr-cosim bus (not a sealed ring: it could be "
                                         "truncated under its readers)")
    return slots, cap


def _inspect(path: str) -> tuple[str, str]:
    """What is at `path`: ("absent", ""), ("live", why) a ring whose host lives, ("stale", why) a
    ring (or a link to one) whose host is gone, or ("foreign", why) something else."""
    try:
        lst = os.lstat(path)
    except FileNotFoundError:
        return "absent", ""
    if stat.S_ISREG(lst.st_mode):  # a version-1 ring (a regular file, pid liveness), or not ours
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        except OSError as exc:
            return "foreign", f"cannot be read ({exc.strerror})"
        try:
            head = os.pread(fd, 4 * HDR_WORDS, 0)
        finally:
            os.close(fd)
        if len(head) == 4 * HDR_WORDS:
            magic, version, _, _, _, closed, host = struct.unpack_from("<7I", head)
            if magic == MAGIC and version == 1:
                if not closed and _alive(host):
                    return "live", f"hosted by process {host} (an older wmr-cosim)"
                return "stale", "a ring of an older wmr-cosim whose host is gone"
        return "foreign", "exists and is not a wmr-cosim bus"
    if not stat.S_ISLNK(lst.st_mode):
        return "foreign", "exists and is not a wmr-cosim bus"
    try:
        fd = _open_ring(path)
    except OSError:
        return "stale", "its host is gone"  # the host's descriptor is closed: the link dangles
    try:
        try:
            _check_ring(fd, path)
        except can.CanInitializationError:
            return "stale", "its link names no ring any more (its host is gone, the pid reused)"
        if not _held(fd, LOCK_HOST):
            return "stale", "its host is gone"
        closed, host = struct.unpack("<2I", os.pread(fd, 8, 4 * W_CLOSED))
        if closed:
            return "stale", "closed by its host"
        return "live", f"hosted by process {host}"
    finally:
        os.close(fd)


def hosted(name: str) -> bool:
    """Is ``shm://NAME`` a ring whose host is alive?"""
    return _inspect(shm_path(name))[0] == "live"


class _DirLock:
    """flock on /dev/shm itself while a ring's name is created or a stale one removed (so that two
    hosts never remove each other's fresh link); held for microseconds."""

    def __enter__(self):
        self.fd = os.open(SHM_DIR, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        deadline = time.monotonic() + DIR_LOCK_S
        while True:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return self
            except BlockingIOError:
                if time.monotonic() > deadline:
                    os.close(self.fd)
                    raise can.CanInitializationError(f"{SHM_DIR} stays locked by another process") from None
                time.sleep(0.005)

    def __exit__(self, *exc) -> None:
        os.close(self.fd)  # (closing drops the flock)


def reclaim_stale() -> list[str]:
    """Remove every ``wmr-can-*`` entry of /dev/shm whose ring's host is gone (a host killed with
    SIGKILL leaves its link); returns the names removed. Called by every new host."""
    removed = []
    with _DirLock():
        try:
            names = [n for n in os.listdir(SHM_DIR) if n.startswith(PREFIX)]
        except OSError:
            return removed
        for n in names:
            p = f"{SHM_DIR}/{n}"
            state, _ = _inspect(p)
            if state == "stale":
                try:
                    os.unlink(p)
                    removed.append(n)
                except OSError:
                    pass
    return removed


class PlantClaim:
    """This process is the plant side of ``shm://NAME`` while it holds the ring's plant lock (byte
    1): one plant per bus. CanInitializationError (one line) if another process holds it."""

    def __init__(self, name: str):
        self.name = name
        what = f"shm://{name}"
        try:
            fd = _open_ring(shm_path(name))
        except FileNotFoundError:
            raise can.CanInitializationError(f"no bus {what} on this machine (nothing hosts it)") from None
        except OSError as exc:
            raise can.CanInitializationError(f"{what}: cannot be opened ({exc.strerror or exc})") from None
        try:
            _check_ring(fd, what)
            if not _lock(fd, LOCK_PLANT):
                pid = struct.unpack("<I", os.pread(fd, 4, 4 * W_PLANT))[0]
                raise can.CanInitializationError(f"{what} already has a plant side (process {pid}: another run "
                                                 "--realtime or wmr-cosim plant on this bus)")
            os.pwrite(fd, struct.pack("<I", os.getpid()), 4 * W_PLANT)
        except BaseException:
            os.close(fd)
            raise
        self.fd = fd
        self.count = 1

    def release(self) -> None:
        self.count -= 1
        if self.count > 0 or self.fd is None:
            return
        try:
            os.pwrite(self.fd, struct.pack("<I", 0), 4 * W_PLANT)
        except OSError:
            pass
        os.close(self.fd)  # drops the lock
        self.fd = None
        _CLAIMS.pop(self.name, None)

    def __enter__(self) -> "PlantClaim":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


_CLAIMS: dict[str, PlantClaim] = {}


def claim_plant(name: str) -> PlantClaim:
    """The plant claim of ``shm://NAME`` (`PlantClaim`); a second claim by this process shares the first."""
    held = _CLAIMS.get(name)
    if held is not None and held.fd is not None:
        held.count += 1
        return held
    claim = _CLAIMS[name] = PlantClaim(name)
    return claim
