"""Locks, staging and the directory swap of a run directory: `run_lock` / `results_lock`, `stage_dir`,
`commit` (fsync, manifest last, `exchange` or two renames), `discard_old` and `recover`.

Part of the run directory (`records.rundir`, whose docstring gives the states a crash can leave
and what `recover` does with each); `rundir` re-exports every public name."""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import math
import os
import shutil
import signal
import sys
import tempfile
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable


from wmr_cosim.errors import UserError

from .atomic import dir_mode, file_mode

from .runfiles import (CHECKPOINT, DirectoryLocked, LOG_SUFFIXES, MANIFEST, MANIFEST_FORMAT, OLD,
                       OutputError, RUN_FILES, SCRATCH, STAGE, SUFFIX_LEN, fsync_dir, write_json_atomic)
from .outcheck import _export_of, check_dir_name, check_output, read_manifest, resolve_out

# ---------------------------------------------------------------------------------------
# locks


class _Lock:
    """An exclusive flock on `path` held until `close()` (the kernel drops it on a kill).

    The file is opened without following a symlink; after locking, it must still be the
    file at `path` (a holder that finished may have unlinked it), else it is opened again.
    `unlink`: remove the file on close, while still holding the lock."""

    def __init__(self, path: Path, error: UserError, *, unlink: bool):
        self.path, self.unlink, self.fd = Path(path), unlink, None
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    raise OutputError(f"{self.path}: a symlink where a lock file belongs") from None
                raise
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise error from None
            try:
                st = os.lstat(self.path)
            except FileNotFoundError:
                os.close(fd)
                continue
            fs = os.fstat(fd)
            if (st.st_dev, st.st_ino) == (fs.st_dev, fs.st_ino):
                self.fd = fd
                return
            os.close(fd)

    def close(self) -> None:
        if self.fd is None:
            return
        if self.unlink:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def results_lock(out_dir: str | Path, kind: str) -> _Lock:
    """Hold the lock of a results directory (a sweep's, `paper`'s, `study`'s) for this process:
    a hidden file beside it, as `run_lock`'s, removed at the end. Two sweeps into one directory
    at once rewrote each other's results.csv (a finished point listed as failed); the second
    gets one line (DirectoryLocked, exit 2). Call after `check_results_dir`."""
    real = check_dir_name(out_dir)
    real.parent.mkdir(parents=True, exist_ok=True)
    return _Lock(real.parent / f".{real.name}.lock",
                 DirectoryLocked(f"{out_dir}: another {kind} (or paper, study, sweep) is writing this directory"),
                 unlink=True)


def lock_dir(d: Path, what: str, error: type[UserError] = DirectoryLocked) -> _Lock:
    """Hold `d`/lock (a checkpoint directory) while running or resuming its run."""
    return _Lock(Path(d) / "lock", error(f"{what}: another process is running or resuming this run"), unlink=False)


class _RunLock(_Lock):
    def __init__(self, real: Path, out_dir):
        super().__init__(real.parent / f".{real.name}.lock",
                         DirectoryLocked(f"{out_dir}: another run is writing this run directory"), unlink=True)
        self.real = real

    def __enter__(self) -> Path:
        return self.real


def run_lock(out_dir: str | Path, *, sc=None, inputs: Iterable[tuple[str, str | Path]] = (),
             estimate: int | None = None) -> _RunLock:
    """Hold the lock of run directory `out_dir` (a hidden file beside it, removed again at the
    end) for this process's run: two runs into one directory at once would lose one result;
    the second gets one line. `check_output` first (nothing is created for a refused DIR), then,
    holding the lock, `recover` DIR from a crashed swap and remove stale stages, then check
    again. `with run_lock(DIR) as real:` gives the resolved directory."""
    inputs = list(inputs)
    real = check_output(out_dir, sc=sc, inputs=inputs, estimate=estimate)
    real.parent.mkdir(parents=True, exist_ok=True)
    lock = _RunLock(real, out_dir)
    try:
        recover(real)
        check_output(out_dir, sc=sc, inputs=inputs, estimate=0)
    except BaseException:
        lock.close()
        raise
    return lock


# ---------------------------------------------------------------------------------------
# staging, the swap, recovery


def stage_dir(out_dir: str | Path) -> Path:
    """A fresh staging directory beside `out_dir`'s resolved location (its file system: the
    commit is a rename)."""
    real = resolve_out(out_dir)
    real.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{real.name}{STAGE}", dir=real.parent))


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_renameat2_fn = None


def _renameat2():
    global _renameat2_fn
    if _renameat2_fn is None:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            fn = libc.renameat2
            fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
            fn.restype = ctypes.c_int
            _renameat2_fn = fn
        except (OSError, AttributeError):
            _renameat2_fn = False
    return _renameat2_fn or None


def exchange(a: Path, b: Path) -> bool:
    """Swap the directory entries `a` and `b` in one atomic step (renameat2 RENAME_EXCHANGE).
    False where the kernel, libc or file system does not offer it; OSError for a real failure."""
    fn = _renameat2()
    if fn is None:
        return False
    if fn(_AT_FDCWD, os.fsencode(str(a)), _AT_FDCWD, os.fsencode(str(b)), _RENAME_EXCHANGE) == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(e, os.strerror(e), str(a), None, str(b))


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def _signals_deferred():
    """SIGINT and SIGTERM wait (blocked) until the block ends: the swap is not cut in the middle
    by a Python-level handler (a kill -9 still is: `recover` handles that)."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    try:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    except (AttributeError, OSError, ValueError):
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def commit(stage: Path, out_dir: str | Path, names: tuple[str, ...] = RUN_FILES, *, meta: dict | None = None) -> Path:
    """Make the complete run in `stage` the run directory `out_dir`; returns the resolved DIR.

    The stage keeps only `names` (anything else in it is the run's own scratch), its files are
    fsynced, the manifest is written last, then the directories are swapped and the old run
    discarded (module docstring: the states a crash can leave). An error before the swap
    raises with the old DIR untouched and the stage left to the caller (who removes it); after
    the swap nothing raises (a leftover is reported and removed by the next `recover`), and the
    stage's name is free again, so a caller's cleanup cannot touch the old run. `meta`: more
    fields of the manifest (a lockstep run's ``log_epoch``, `log_epoch_of`)."""
    stage = Path(stage)
    real = resolve_out(out_dir)
    if stage.parent != real.parent:
        raise ValueError(f"{stage}: not a stage beside {real}")
    files = []
    for e in sorted(os.scandir(stage), key=lambda e: e.name):
        if e.name in names and e.is_file(follow_symlinks=False):
            os.chmod(e.path, file_mode())  # writers outside this module (knowledge.npz) leave mkstemp's 0600
            _fsync_file(Path(e.path))
            files.append(e.name)
        elif e.is_dir(follow_symlinks=False):
            shutil.rmtree(e.path)
        else:
            os.unlink(e.path)
    manifest = {"format": MANIFEST_FORMAT, "version": 1, "run_id": uuid.uuid4().hex,
                "finished_unix": time.time(), "files": files,
                "sizes": {n: os.lstat(stage / n).st_size for n in files}}  # `incomplete_run` checks them
    if meta:
        manifest.update({k: v for k, v in meta.items() if k not in manifest})
    with _signals_deferred():
        write_json_atomic(stage / MANIFEST, manifest, durable=True)  # from here on the stage is complete
        os.chmod(stage, dir_mode())  # mkdtemp made it 0700
        fsync_dir(stage)
        old = real.parent / f".{real.name}{OLD}{stage.name[-SUFFIX_LEN:]}"
        if not os.path.lexists(real):
            os.rename(stage, real)
            fsync_dir(real.parent)
            return real
        if exchange(stage, real):  # one atomic step; the old run now sits at the stage's name
            fsync_dir(real.parent)
            try:
                os.rename(stage, old)
            except OSError as exc:
                _warn(f"{stage}: the previous run stays there ({exc.strerror}); the next run removes it")
                return real
        else:
            os.rename(real, old)
            try:
                os.rename(stage, real)
            except BaseException:
                os.rename(old, real)  # undo: the old run stays
                raise
            fsync_dir(real.parent)
        try:
            discard_old(old, real)
        except OSError as exc:
            _warn(f"{old}: not fully removed ({exc.strerror}); the next run into {real.name} removes it")
    return real


def _warn(text: str) -> None:
    print(f"wmr-cosim: warning: {text}", file=sys.stderr)


def _owned(name: str, manifest: dict | None) -> bool:
    """A file a run (or a stage of one) wrote, by name: the manifest's files where there is one,
    else (a stage, or a run directory of an older version) the run files and logs."""
    if name in (MANIFEST, CHECKPOINT, SCRATCH) or name.endswith(".tmp"):
        return True
    if manifest is not None:
        # the run's files, and exports of its CAN log (`export-log`: bus.log -> bus.mf4 beside it),
        # which describe the old run and go with it
        return name in manifest["files"] or _export_of(name, manifest["files"])
    return name in RUN_FILES or name.lower().endswith(LOG_SUFFIXES)


def discard_old(d: Path, real: Path | None) -> bool:
    """Remove the old run (or an abandoned stage) `d`: the files runs write are deleted
    (symlinks unlinked, never followed); anything else is moved into the run directory
    `real` if it has no entry of that name, else `d` is kept with a warning. True if `d` is gone."""
    d = Path(d)
    manifest = read_manifest(d)
    kept = []
    try:
        entries = list(os.scandir(d))
    except FileNotFoundError:
        return True
    entries.sort(key=lambda e: e.name == MANIFEST)  # the manifest last: it says what else is ours
    for e in entries:
        if _owned(e.name, manifest):
            if e.is_dir(follow_symlinks=False):
                shutil.rmtree(e.path)
            else:
                os.unlink(e.path)
        elif real is not None and os.path.isdir(real) and not os.path.lexists(real / e.name):
            os.rename(e.path, real / e.name)  # the user's, put there during the run: it stays in DIR
        else:
            kept.append(e.name)
    if kept:
        _warn(f"{d} kept: it holds {', '.join(sorted(kept)[:3])}, which no run wrote")
        return False
    os.rmdir(d)
    return True


def _siblings(real: Path, infix: str) -> list[Path]:
    prefix = f".{real.name}{infix}"
    out = []
    try:
        for e in os.scandir(real.parent):
            if (e.name.startswith(prefix) and len(e.name) == len(prefix) + SUFFIX_LEN
                    and e.is_dir(follow_symlinks=False)):
                out.append(Path(e.path))
    except FileNotFoundError:
        pass
    return out


def _finished(d: Path) -> float:
    m = read_manifest(d)
    try:
        return float(m["finished_unix"]) if m else -math.inf
    except (TypeError, ValueError, KeyError):
        return -math.inf


def recover(real: Path) -> None:
    """Finish or undo a swap a crash interrupted, and remove stale stages of `real` (module
    docstring: the states). Call only while holding `run_lock` of `real`."""
    stages, olds = _siblings(real, STAGE), _siblings(real, OLD)
    if not os.path.lexists(real):
        complete = [p for p in stages if read_manifest(p) is not None]
        pick = None
        if complete:  # the new run was complete: finish the swap
            pick = max(complete, key=_finished)
            stages.remove(pick)
        elif olds:  # undo: the old run back in place
            pick = max(olds, key=lambda p: (_finished(p), os.lstat(p).st_mtime))
            olds.remove(pick)
        if pick is not None:
            os.rename(pick, real)
            fsync_dir(real.parent)
    for d in stages + olds:
        try:
            discard_old(d, real if os.path.isdir(real) else None)
        except OSError as exc:  # e.g. a killed run's controller still writing its files into the stage
            _warn(f"{d}: not fully removed ({exc.strerror or exc}); the next run into {real.name} removes it")
