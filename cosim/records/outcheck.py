"""Checks before a run writes anything: where the output goes (`resolve_out`), what DIR may already
hold (`check_output`, `check_results_dir`, `check_file_output`), the manifest of a finished run
(`read_manifest`, `incomplete_run`) and the room it needs (`estimate_bytes`).

Part of the run directory (`records.rundir`, whose docstring gives the rules); `rundir` re-exports
every public name."""
from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Iterable


from wmr_cosim.bus.log import SUFFIXES as LOG_FORMATS, log_suffix
from wmr_cosim.bus.logtime import check_epoch

from .atomic import STORAGE_ERRNOS

from .runfiles import (CHECKPOINT, EXTRA, LOG_SUFFIXES, MANIFEST, MANIFEST_FORMAT, OLD, OutputError,
                       RUN_FILES, STAGE, SUFFIX_LEN, run_files, write_json_atomic)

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
