"""The names of a run directory's files, its errors, and the one atomic write of a file.

Part of the run directory (`records.rundir`, whose docstring gives the rules); `rundir` re-exports
every public name."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import IO, Callable


from wmr_cosim.bus.log import SUFFIXES as LOG_FORMATS
from wmr_cosim.bus.topology import log_names
from wmr_cosim.errors import UserError

from .atomic import file_mode
from .metrics import clean_json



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
