"""The run directory: the one atomic write, staging, the directory swap, locks, and the files of a run.

DIR/
    trace.rrd                Rerun recording with its default blueprint
    metrics.json             see `records.metrics`
    bus.log                  candump log of every frame on the bus (or the `[bus] log` name)
    scenario.resolved.toml   the scenario with every default filled in
    trace.npz                the numpy trace (for reports and plots; no pickle)
    orbits.npz               NN inputs X and true f over the last 10 % (offline approximation checks)
    knowledge.npz + .json    learning runs: W_bar over the knowledge window
    final_state.npz          the state at the end: FMU outputs y (R, 9) and serialized FMU
                             states, weights W (R, N, 2), beta (R, 2), step k
    .wmr-run.json            the manifest, written last: run id, finish time, the files the run wrote
                             and their sizes
    checkpoint/              only while a checkpointed run is unfinished (`cosim.checkpoint`)

Where. `resolve_out(DIR)` is the directory the user sees: a symlinked DIR (or a symlinked
parent) is followed once, so the results land in the symlink's target, and everything else
(staging, lock, the old run set aside) lives beside that target, on its file system. A
mount point cannot be swapped and is refused.

Staging and the swap. A run writes into a hidden sibling `.NAME.partial-XXXXXXXX`
(`stage_dir`), never into DIR. `commit` fsyncs the staged files, writes the manifest last
(the stage is now complete), then swaps *directories*: `renameat2(RENAME_EXCHANGE)` where the
kernel and file system have it (one atomic step; the old run is then at the stage's name),
else `rename(DIR, .NAME.old-XXXXXXXX)` + `rename(stage, DIR)`. Only then is the old run
discarded (`discard_old`): the files a run wrote are deleted, anything else found in it (a
file the user put there during the run) is moved into the new DIR, or kept with a warning.

States a crash can leave, and what `recover` (run under the lock before the next run or
resume into DIR) does with them:

    DIR old, .partial-X incomplete (no manifest)     remove the stage          -> old run
    DIR old, .partial-X complete (crash before swap) remove the stage          -> old run
    DIR new, .partial-X = old run (after exchange)   discard it                -> new run
                                                     (commit renames it .old-X at once)
    DIR missing, .old-X and .partial-X complete      rename the stage to DIR   -> new run
    DIR missing, .old-X, no complete stage           rename .old-X back to DIR -> old run
    DIR new, .old-X (crash before the discard)       discard it                -> new run

so DIR always holds one whole run (the old or the new one) after `recover`. A stage is
removed only by a process holding DIR's lock (`run_lock`), i.e. when no live run owns it.

What is never done: delete a file the run did not write (`check_output` refuses a DIR holding
foreign files or the run's own inputs, before anything is simulated), follow a symlink
inside a run directory (lstat, O_NOFOLLOW; a symlink in DIR is refused).

Every file written on its own goes through `atomic_write`: a temporary file in the same
directory, flushed (and fsynced where asked), renamed over the target. Nothing here knows an
engine: the writers take the trace, arrays and dicts.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import fcntl
import json
import math
import os
import shutil
import signal
import stat
import sys
import tempfile
import time
import uuid
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import IO, Callable, Iterable

import numpy as np
from wmr_cosim.controller import Knowledge, save_knowledge

from wmr_cosim.bus.log import SUFFIXES as LOG_FORMATS, LogError, convert_log, log_suffix, run_logs
from wmr_cosim.bus.logtime import check_epoch
from wmr_cosim.bus.topology import log_names
from wmr_cosim.errors import UserError

from .atomic import STORAGE_ERRNOS, dir_mode, file_mode, replaced_atomically, storage_error
from .metrics import clean_json

__all__ = ["RUN_FILES", "MANIFEST", "SCRATCH", "run_files", "run_lock", "atomic_write", "write_json_atomic", "stage_dir",
           "commit", "lock_dir", "results_lock", "write_run_files", "DirectoryLocked", "OutputError", "resolve_out",
           "check_output", "check_results_dir", "enclosing_run", "incomplete_run", "record_sizes", "recover", "run_inputs",
           "check_dir_name", "check_file_output", "replaced_atomically", "read_manifest", "log_epoch_of", "estimate_bytes", "storage_error", "STORAGE_ERRNOS"]

RUN_FILES = ("trace.rrd", "metrics.json", "bus.log", "scenario.resolved.toml", "trace.npz", "orbits.npz",
             "knowledge.npz", "knowledge.json", "final_state.npz")
MANIFEST = ".wmr-run.json"
MANIFEST_FORMAT = "wmr-cosim/run"
CHECKPOINT = "checkpoint"  # the name of cosim.checkpoint's directory inside DIR
FULL_DISK_BYTES = 1 << 20  # a failed write with less free space than this was a full disk
LOG_SUFFIXES = LOG_FORMATS  # every CAN log format a run writes or `wmr-cosim export-log` converts to
SCRATCH = ".scratch"  # a run's own scratch directory in its stage (real-time controllers' files): never committed
STAGE = ".partial-"
OLD = ".old-"
SUFFIX_LEN = 8  # tempfile.mkdtemp's random part
EXTRA = 1 + len(STAGE) + SUFFIX_LEN  # ".NAME.partial-XXXXXXXX" is the longest name derived from NAME


def run_files(sc) -> tuple[str, ...]:
    """The files a run of `sc` writes: RUN_FILES with the scenario's own `[bus] log` name
    (none if the log is off)."""
    names = [n for n in RUN_FILES if n != "bus.log"]
    names[2:2] = log_names(sc.bus.log, sc.n_robots, sc.bus.topology)  # one log per bus (bus.topology)
    return tuple(names)


class DirectoryLocked(UserError):
    """Another process holds the run directory's lock."""


class OutputError(UserError):
    """--out cannot take this run (checked before anything is simulated): one line, exit 2."""


def run_inputs(sc) -> list[tuple[str, Path]]:
    """The files a run of `sc` reads, as (label, path): a run directory must not hold them."""
    out = []
    if getattr(sc, "source", None) is not None:
        out.append(("the scenario file", Path(sc.source)))
    if sc.run.learning == "static" and sc.run.knowledge:
        npz = Path(sc.run.knowledge).with_suffix(".npz")
        out += [("run.knowledge", npz), ("run.knowledge", npz.with_suffix(".json"))]
    for label, p in getattr(sc, "input_files", lambda: ())():  # e.g. key files, where a scenario names them
        out.append((label, Path(p)))
    return out


def fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], object], *, durable: bool = False) -> Path:
    """Write `path` through `write(fh)` on a temporary file in the same directory, then rename it.

    `durable`: fsync the file and its directory (checkpoints: the state must survive a
    power cut as well as a kill). A failing writer leaves the old file untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())  # mkstemp makes it 0600: the mode open() would give, as for any file
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    if durable:
        fsync_dir(path.parent)
    return path


def write_json_atomic(path: str | Path, data: dict, *, durable: bool = False) -> Path:
    text = (json.dumps(clean_json(data), indent=2, sort_keys=False) + "\n").encode()
    return atomic_write(path, lambda fh: fh.write(text), durable=durable)


# ---------------------------------------------------------------------------------------
# where a run directory is, and whether it can take a run


def resolve_out(out_dir: str | Path) -> Path:
    """The directory a run into `out_dir` writes: symlinks followed to where the user sees the
    results. OutputError (one line) for a regular file, a dangling symlink, a mount point."""
    real = check_dir_name(out_dir)
    if real.name in ("", ".", ".."):
        raise OutputError(f"{out_dir}: the file-system root cannot be a run directory")
    if os.path.ismount(real):
        raise OutputError(f"{out_dir}: a mount point; a run replaces its whole directory, so use a directory "
                          f"inside it (e.g. --out {out_dir}/run)")
    try:
        cwd = Path(os.path.realpath(os.getcwd()))
    except OSError:
        cwd = None
    if cwd is not None and (real == cwd or real in cwd.parents):
        raise OutputError(f"{out_dir}: the current directory or one holding it; a run replaces its whole "
                          "directory, so name a directory inside it")
    return real


def check_dir_name(out_dir: str | Path, what: str = "--out") -> Path:
    """`out_dir` resolved (symlinks followed) if it is, or can become, a directory; else OutputError:
    a regular file, a symlink to a file or to nothing, a file where a parent should be."""
    out = Path(out_dir)
    if str(out_dir) == "" or "\x00" in str(out_dir):
        raise OutputError(f"{what} {str(out_dir)!r}: not a directory name")
    try:
        if os.path.lexists(out):
            real = Path(os.path.realpath(out))
            if not os.path.exists(real):
                raise OutputError(f"{out}: a symlink to {real}, which does not exist")
            if not real.is_dir():
                kind = "a symlink to a file" if out.is_symlink() else "exists and is not a directory"
                raise OutputError(f"{out}: {kind}; {what} must name a directory")
        else:
            real = _landing(out)
    except OSError as exc:  # ELOOP, ENAMETOOLONG, EACCES while resolving
        raise OutputError(f"{what} {out}: {os.strerror(exc.errno).lower() if exc.errno else exc}") from None
    return real


def _landing(out: Path) -> Path:
    """Where a write to `out` lands: its parent resolved (symlinks followed), its own name kept.
    OutputError if the first existing ancestor is not a directory (OSError is the caller's)."""
    real = Path(os.path.realpath(out.parent)) / out.name
    for a in (real.parent, *real.parent.parents):  # the first existing ancestor must be a directory
        if os.path.lexists(a):
            if not a.is_dir():
                raise OutputError(f"{out}: {a} exists and is not a directory")
            break
    return real


def _existing_ancestor(p: Path) -> Path:
    for a in (p, *p.parents):
        if os.path.isdir(a):
            return a
    return Path("/")


def read_manifest(d: Path) -> dict | None:
    """The manifest of run directory (or complete stage) `d`, or None (none, a symlink, unreadable)."""
    try:
        fd = os.open(Path(d) / MANIFEST, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return None
    try:
        with os.fdopen(fd, "rb") as fh:
            m = json.loads(fh.read(1 << 20).decode("utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not isinstance(m, dict) or m.get("format") != MANIFEST_FORMAT or not isinstance(m.get("files"), list):
        return None
    return m


def log_epoch_of(log: str | Path) -> int:
    """The time base of a CAN log (`bus.logtime`): the ``log_epoch`` of the run whose directory
    holds it (its manifest; exports beside the log too), else 0 (a run from before the epoch, a
    real-time run, a capture: its stamps are read as written)."""
    m = read_manifest(Path(log).parent)
    e = m.get("log_epoch") if m else None
    try:
        return check_epoch(e) if e is not None else 0
    except ValueError:
        return 0


def _log_stem(name: str) -> str | None:
    suffix = log_suffix(name)
    return name[:-len(suffix)] if suffix in LOG_FORMATS else None


def _export_of(name: str, files) -> bool:
    """`name` is a CAN log with the stem of one of `files`' CAN logs (bus.mf4 of bus.log)."""
    stem = _log_stem(name)
    return stem is not None and any(_log_stem(f) == stem for f in files if f != name)


def _checkpoint_file_ok(name: str) -> bool:
    return (name in ("checkpoint.json", "scenario.resolved.toml", "lock") or name.endswith(".tmp")
            or (name.startswith("state-") and name.endswith(".npz")) or name.lower().endswith(LOG_SUFFIXES))


def _foreign(real: Path, allowed: set[str]) -> str | None:
    """The first entry of run directory `real` that no run wrote (a message), or None."""
    try:
        entries = sorted(os.scandir(real), key=lambda e: e.name)
    except OSError as exc:
        return f"cannot be read ({os.strerror(exc.errno).lower()})"
    m = read_manifest(real)
    allowed = allowed | set(RUN_FILES) | {MANIFEST} | set(m["files"] if m else ())
    for e in entries:
        if e.is_symlink():
            return f"{e.name} is a symlink; run directories hold no symlinks (remove it)"
        if e.name == CHECKPOINT and e.is_dir(follow_symlinks=False):
            for c in sorted(os.scandir(e.path), key=lambda c: c.name):
                if c.is_symlink():
                    return f"{CHECKPOINT}/{c.name} is a symlink; run directories hold no symlinks (remove it)"
                if not c.is_file(follow_symlinks=False) or not _checkpoint_file_ok(c.name):
                    return (f"{CHECKPOINT}/{c.name} is not a file a checkpoint writes; a run replaces its whole "
                            "directory (move it, or choose another --out)")
            continue
        if (e.name not in allowed and not _export_of(e.name, allowed)) or not e.is_file(follow_symlinks=False):
            return (f"holds {e.name!r}, which no run wrote; a run replaces its whole directory "
                    "(choose a new or empty --out, or move it)")
    return None


def enclosing_run(real: Path) -> Path | None:
    """The nearest ancestor of `real` that is a run directory (holds a manifest), or None. A run
    directory holds only what its run wrote, so nothing may be written inside one (the collections
    of `wmr-cosim sweep` and `paper` hold run directories, but are none themselves)."""
    for a in Path(real).parents:
        if os.path.lexists(a / MANIFEST):
            return a
    return None


def _not_inside_a_run(out_dir, real: Path) -> None:
    """OutputError (one line) if `real` lies inside a run directory (`enclosing_run`)."""
    outer = enclosing_run(real)
    if outer is not None:
        raise OutputError(f"{out_dir}: inside the run directory {outer}, which would then hold a directory no run "
                          "wrote; choose an --out outside it")


def check_results_dir(out_dir: str | Path, files: Iterable[str], dirs: Iterable[str], kind: str) -> Path:
    """Check, before anything runs, that `out_dir` can take the results of a `kind` ("sweep",
    "paper"): a directory of run directories and tables; returns it resolved (`check_dir_name`).

    OutputError (one line, exit 2) for a run directory, a directory inside one, a symlink in it,
    and an entry that is none of `files` (regular files) or `dirs` (directories; fnmatch patterns
    both), nor a temporary file of `atomic_write` or the hidden stage, old run or lock of one of
    `dirs` (the same rule as `_foreign` for a run). An empty or missing DIR, or the output of an
    earlier `kind` into it, is accepted (its finished runs are reused)."""
    import fnmatch

    real = check_dir_name(out_dir)
    if real.name in ("", ".", ".."):
        raise OutputError(f"{out_dir}: the file-system root cannot hold a {kind}")
    files, dirs = tuple(files), tuple(dirs)
    if os.path.lexists(real / MANIFEST):
        raise OutputError(f"{out_dir}: a run directory ({MANIFEST}); a {kind} does not mix its results into a run "
                          "(choose a new or empty --out)")
    _not_inside_a_run(out_dir, real)
    anc = _existing_ancestor(real)  # where the results (or the directories above them) are created
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{out_dir}: cannot write in {anc} "
                          f"({'read-only file system' if _read_only(anc) else 'permission denied'})")
    _probe_writable(anc, real.name, "--out", out_dir)  # /proc, /sys, a name longer than NAME_MAX
    if not real.is_dir():
        return real
    try:
        entries = sorted(os.scandir(real), key=lambda e: e.name)
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot be read ({os.strerror(exc.errno).lower()})") from None

    def match(name: str, pats: tuple[str, ...]) -> bool:
        return any(fnmatch.fnmatchcase(name, p) for p in pats)

    def hidden_of_dir(name: str) -> bool:  # .NAME.partial-X, .NAME.old-X, .NAME.lock of a run directory
        if not name.startswith("."):
            return False
        for infix in (STAGE, OLD):
            head, sep, tail = name[1:].rpartition(infix)
            if sep and len(tail) == SUFFIX_LEN and match(head, dirs):
                return True
        return name.endswith(".lock") and match(name[1:-len(".lock")], dirs)

    for e in entries:
        if e.is_symlink():
            raise OutputError(f"{out_dir}: {e.name} is a symlink; a {kind} directory holds none (remove it)")
        if e.is_dir(follow_symlinks=False):
            ok = match(e.name, dirs) or hidden_of_dir(e.name)
        elif e.is_file(follow_symlinks=False):
            ok = (match(e.name, files) or hidden_of_dir(e.name)  # or a temporary file of one of `files`:
                  or match(e.name, tuple(f + ".*tmp*" for f in files)))  # report.md.tmp, results.csv.X.tmp
        else:
            ok = False
        if not ok:
            raise OutputError(f"{out_dir}: holds {e.name!r}, which no {kind} wrote; a {kind} writes its runs and "
                              "tables there (choose a new or empty --out, or move it)")
    return real


def record_sizes(d: Path, names: Iterable[str]) -> None:
    """After a tool rewrote files of finished run `d` in place (the paper's verdicts into each
    trace.rrd), its manifest records their new sizes (`incomplete_run` compares them)."""
    d = Path(d)
    m = read_manifest(d)
    if m is None or not isinstance(m.get("sizes"), dict):
        return
    sizes = dict(m["sizes"])
    for n in names:
        if n in m["files"] and os.path.isfile(d / n):
            sizes[n] = os.lstat(d / n).st_size
    if sizes != m["sizes"]:
        write_json_atomic(d / MANIFEST, dict(m, sizes=sizes), durable=True)


def incomplete_run(d: Path, sc) -> str | None:
    """Why run directory `d` does not hold a whole finished run of `sc` (one phrase), or None.

    Cheap (no file is read but the manifest and a trace's zip directory): the manifest must be
    there, every file a run of `sc` writes (`run_files`; a static run no knowledge) and every file
    the manifest lists must be a non-empty regular file of the size the manifest records (runs of
    an older version recorded no sizes: their trace.npz must then have its zip directory, which a
    cut file has lost)."""
    d = Path(d)
    m = read_manifest(d)
    if m is None:
        return f"no {MANIFEST} (an unfinished run)"
    need = [n for n in run_files(sc) if not (sc.run.learning == "static" and n.startswith("knowledge."))]
    sizes = m.get("sizes") if isinstance(m.get("sizes"), dict) else {}
    for name in dict.fromkeys(need + [f for f in m["files"] if isinstance(f, str)]):
        try:
            st = os.lstat(d / name)
        except OSError:
            return f"{name} is missing"
        if not stat.S_ISREG(st.st_mode):
            return f"{name} is not a regular file"
        if st.st_size == 0:
            return f"{name} is empty"
        if name in sizes and sizes[name] != st.st_size:
            return f"{name} is {st.st_size} bytes, the run wrote {sizes[name]}"
    if not sizes:
        import zipfile

        try:
            with zipfile.ZipFile(d / "trace.npz"):
                pass
        except (OSError, zipfile.BadZipFile):
            return "trace.npz cannot be read"
    return None


def estimate_bytes(sc) -> int:
    """A lower bound of what a run of `sc` writes: the candump lines of SYNC, the sensor frames
    and the commands (about 40 bytes each; 10 gzip-compressed, measured 25-30 a frame), and the
    compressed trace (a quarter of its 30 float64 per robot and sample), twice (trace.npz and
    trace.rrd)."""
    steps = int(sc.run.n_steps)
    robots = int(sc.n_robots)
    per_line = 10 if log_suffix(sc.bus.log or "x.log") == ".log.gz" else 40
    log = steps * (1 + 2 * robots) * per_line if sc.bus.log else 0
    samples = steps // max(1, int(sc.run.record_every)) + 1
    return int(log + 2 * samples * robots * 30 * 8 // 4)


def check_output(out_dir: str | Path, *, sc=None, inputs: Iterable[tuple[str, str | Path]] = (),
                 estimate: int | None = None, what: str = "--out") -> Path:
    """Check, before anything is simulated, that a run can write `out_dir`; returns `resolve_out`.

    One line (OutputError, exit 2) for: a regular file or a dangling symlink, a name too long
    for the staging directory beside it, a parent that cannot be written, a DIR holding files
    no run wrote or a symlink, a DIR that is or holds one of the run's `inputs` ((label,
    path) pairs: scenario, knowledge files, key files), and less free space than
    `estimate` bytes (default: `estimate_bytes(sc)`)."""
    real = resolve_out(out_dir)
    anc = _existing_ancestor(real.parent)
    try:
        name_max = os.pathconf(anc, "PC_NAME_MAX")
        path_max = os.pathconf(anc, "PC_PATH_MAX")
    except (OSError, ValueError):
        name_max, path_max = 255, 4096
    n = len(os.fsencode(real.name))
    if n + EXTRA > name_max:
        raise OutputError(f"{what}: the name {real.name[:24]}... is {n} bytes; at most {name_max - EXTRA} "
                          f"(NAME_MAX {name_max} less {EXTRA} for the staging directory beside it)")
    for part in real.parent.relative_to(anc).parts:
        if len(os.fsencode(part)) > name_max:
            raise OutputError(f"{what}: the directory name {part[:24]}... is longer than NAME_MAX {name_max}")
    if len(os.fsencode(str(real))) + EXTRA + 64 > path_max:
        raise OutputError(f"{what}: the path {str(real)[:24]}... is too long ({len(str(real))} bytes; "
                          f"PATH_MAX {path_max})")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{what}: cannot write in {anc} ({'read-only file system' if _read_only(anc) else 'permission denied'})")
    for label, p in inputs:
        if not p:
            continue
        rp = Path(os.path.realpath(p))
        if rp == real or real in rp.parents:
            raise OutputError(f"{what} {out_dir}: holds this run's input {p} ({label}); a run replaces its whole "
                              "directory, so choose another --out")
    _not_inside_a_run(out_dir, real)
    if real.is_dir():
        names = set(run_files(sc)) if sc is not None else set()
        bad = _foreign(real, names)
        if bad:
            raise OutputError(f"{out_dir}: {bad}")
    if estimate is None and sc is not None:
        estimate = estimate_bytes(sc)
    if estimate:
        try:
            free = shutil.disk_usage(anc).free
        except OSError:
            free = None
        if free is not None and free < estimate:
            raise OutputError(f"{what}: {free / 1e6:.1f} MB free in {anc}, the run writes at least "
                              f"{estimate / 1e6:.1f} MB")
    return real


def _read_only(d: Path) -> bool:
    try:
        return bool(os.statvfs(d).f_flag & os.ST_RDONLY)
    except OSError:
        return False


TMP_EXTRA = 1 + 8 + 4  # the temporary ".XXXXXXXX.tmp" after the name (atomic_write), then the name's suffix


def _probe_writable(anc: Path, name: str, what: str, out) -> None:
    """What `os.access` cannot tell (root "may write" in /proc and /sys; a name longer than the
    file system takes): the name's length against NAME_MAX, and a file really created (and
    removed at once) in `anc`, the directory the output's parents will be made in."""
    try:
        name_max = os.pathconf(anc, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    n = len(os.fsencode(name))
    extra = TMP_EXTRA + len(os.fsencode("".join(Path(name).suffixes[-2:])))  # replaced_atomically: .tmp.log.gz
    if n + extra > name_max:
        shown = str(out) if len(str(out)) <= 80 else f".../{name[:40]}..."
        raise OutputError(f"{what} {shown}: the name is {n} bytes; "
                          f"at most {name_max - extra} (NAME_MAX {name_max} less {extra} for the temporary "
                          "file beside it)")
    try:
        fd, probe = tempfile.mkstemp(dir=anc, prefix=".wmr-probe-")
    except OSError as exc:
        if exc.errno in STORAGE_ERRNOS and exc.errno != errno.EROFS:
            raise  # a full disk: exit 3
        raise OutputError(f"{what} {out}: cannot write in {anc} "
                          f"({os.strerror(exc.errno).lower() if exc.errno else exc})") from None
    os.close(fd)
    os.unlink(probe)


def check_file_output(out: str | Path, *, inputs: Iterable[tuple[str, str | Path]] = (),
                      exports_of: str | Path | None = None, what: str = "--out") -> Path:
    """Check, before anything is written, that a command can write the one file `out` (`compare`'s
    recording, an `export-log` log); returns where it lands (`_landing`).

    OutputError (one line, exit 2) for: no file name, a directory, an ancestor that is a file, a
    parent that cannot be written, a file that is or lies inside one of the command's `inputs`
    ((label, path)), and a file inside a run directory (`enclosing_run`). A run directory holds
    only what its run wrote: a file of the run would be lost, anything else would stop the next
    run into it. The one exception is an export of a CAN log of run `exports_of` beside the log
    and named after it (`_export_of`: bus.asc of bus.log.gz), which goes with the run."""
    out = Path(out)
    if str(out) == "" or "\x00" in str(out) or out.name in ("", ".", ".."):
        raise OutputError(f"{what} {str(out)!r}: not a file name")
    try:
        real = _landing(out)
        if os.path.isdir(real):
            raise OutputError(f"{what} {out}: is a directory")
        if os.path.exists(real) and not stat.S_ISREG(os.stat(real).st_mode):  # /dev/full, a FIFO, a socket
            raise OutputError(f"{what} {out}: exists and is not a regular file (a device, FIFO or socket is never "
                              "replaced)")
    except OSError as exc:  # ELOOP, ENAMETOOLONG, EACCES while resolving
        raise OutputError(f"{what} {out}: {os.strerror(exc.errno).lower() if exc.errno else exc}") from None
    anc = _existing_ancestor(real.parent)
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputError(f"{what}: cannot write in {anc} ({'read-only file system' if _read_only(anc) else 'permission denied'})")
    _probe_writable(anc, real.name, what, out)
    for label, p in inputs:
        rp = Path(os.path.realpath(p))
        if rp == real or rp in real.parents:
            raise OutputError(f"{what} {out}: {'is' if rp == real else 'inside'} {p}, {label}; choose another {what}")
    run = enclosing_run(real)
    if run is None:
        return real
    m = read_manifest(run)
    files = m["files"] if m else []
    if real.parent == run and (real.name in files or real.name in (MANIFEST, CHECKPOINT)):
        raise OutputError(f"{what} {out}: a file of the run in {run} (its {MANIFEST} lists it); choose another {what}")
    own = exports_of is not None and run == Path(os.path.realpath(exports_of))
    if own and real.parent == run and _export_of(real.name, files):
        return real
    where = "another run's directory" if exports_of is not None and not own else "the run directory"
    raise OutputError(f"{what} {out}: inside {where} {run}, which holds only the files its run wrote"
                      f"{' and exports named after its CAN logs' if own else ''}; choose another {what}")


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
        discard_old(d, real if os.path.isdir(real) else None)


def write_run_files(stage: Path, *, sc, trace, metrics: dict, recording_id: str, orbits: dict | None = None,
                    final: dict | None = None, knowledge: Knowledge | None = None,
                    extra_scalars: dict | None = None, events=None) -> None:
    """Write the files of a finished run into `stage` (bus.log is already there if logged).

    `trace` is truncated to its samples here; `metrics` gets a "knowledge" entry if
    `knowledge` is given; metrics.json is written last."""
    trace = trace.truncated()
    if trace.n:
        trace.save_npz(stage / "trace.npz")
        from .recorder import write_rrd  # rerun (0.4 s of imports) only where a recording is written

        resolved = stage / "scenario.resolved.toml"
        try:
            write_rrd(trace, stage / "trace.rrd", bounds=sc.controller.l_e, recording_id=recording_id,
                      extra_scalars=extra_scalars or None, events=events or None, metrics=metrics,
                      scenario_toml=resolved.read_text(encoding="utf-8") if resolved.exists() else sc.to_toml())
        except RuntimeError as exc:  # rerun's file-writer thread dies on a full disk ("shut down prematurely")
            if shutil.disk_usage(stage).free < FULL_DISK_BYTES:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(stage / "trace.rrd")) from exc
            raise
    if orbits is not None:
        atomic_write(stage / "orbits.npz", lambda fh: np.savez_compressed(fh, **orbits))
    if final is not None:
        atomic_write(stage / "final_state.npz", lambda fh: np.savez(fh, **final))
    if not (stage / "scenario.resolved.toml").exists():
        sc.dump_resolved(stage / "scenario.resolved.toml")
    if knowledge is not None:
        save_knowledge(stage / "knowledge", knowledge)
        metrics["knowledge"] = {"file": "knowledge.npz", "window": list(knowledge.window),
                                "samples": knowledge.samples}
    write_json_atomic(stage / "metrics.json", metrics)


# -- exporting a run's CAN logs ------------------------------------------------------------

def export_log(run_dir: str | Path, fmt: str, out: str | Path | None = None) -> list[Path]:
    """Convert a run's CAN logs into format `fmt` (mf4, asc, blf, log, log.gz); returns the files.

    Each log is written beside itself with its stem (bus-local-1.log.gz -> bus-local-1.asc: an
    export goes with its run, `rundir._export_of`), or the one log of a single-bus run to `out`,
    which must not be a file of a run or lie in another run's directory (`rundir.check_file_output`).
    Every output is checked before anything is written and converted into a temporary file beside
    it; the files are renamed into place only when every log has converted."""
    suffix = "." + fmt.strip().lower().lstrip(".")
    if suffix not in LOG_FORMATS:
        raise LogError(f"--to {fmt}: unknown log format; use one of {', '.join(s[1:] for s in LOG_FORMATS)}")
    logs = run_logs(run_dir)
    epoch = log_epoch_of(logs[0][0])  # the run's time base: an MF4 starts at it, on simulated seconds
    if out is not None and len(logs) > 1:
        raise LogError(f"--out {out}: {run_dir} holds {len(logs)} CAN logs, one per bus ({logs[0][0].name} ... "
                       f"{logs[-1][0].name}); leave out --out to export each beside its log")
    jobs = []
    for src, channel in logs:
        dst = Path(out) if out is not None else src.with_name(src.name[:-len(log_suffix(src.name))] + suffix)
        if log_suffix(dst.name) != suffix:
            raise LogError(f"--out {dst}: the name must end in {suffix} (the format of --to)")
        if dst.resolve() == src.resolve():
            raise LogError(f"{src}: is already {suffix}")
        check_file_output(dst, exports_of=run_dir)
        jobs.append((src, channel, dst))
    with ExitStack() as stack:
        for src, channel, dst in jobs:
            tmp = stack.enter_context(replaced_atomically(dst, suffix=".tmp" + suffix))
            try:
                convert_log(src, tmp, channel, epoch=epoch)
            except OSError as exc:
                if exc.errno in STORAGE_ERRNOS:
                    raise  # writing the export: exit 3 (replaced_atomically)
                raise _unreadable(src, exc) from None
            except (ValueError, EOFError) as exc:
                raise _unreadable(src, exc) from None
    return [dst for _, _, dst in jobs]


def _unreadable(src: Path, exc: BaseException) -> LogError:
    why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return LogError(f"{src}: cannot be read as {log_suffix(src.name)} ({why})")
