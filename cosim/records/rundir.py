"""The run directory: the one atomic write, staging, commit, lock, and the files of a finished run.

DIR/
    trace.rrd                Rerun recording with its default blueprint
    metrics.json             see `records.metrics`
    bus.log                  candump log of every frame on the bus
    scenario.resolved.toml   the scenario with every default filled in
    trace.npz                the numpy trace (for reports and plots; no pickle)
    orbits.npz               NN inputs X and true f over the last 10 % (offline approximation checks)
    knowledge.npz + .json    learning runs: W_bar over the knowledge window
    final_state.npz          the state at the end: FMU outputs y (R, 9) and serialized FMU
                             states, weights W (R, N, 2), beta (R, 2), step k

Files are written into a staging directory beside DIR (`stage_dir`) and moved in only
when the run has finished (`commit`), so an interrupted or failed run never leaves files
that look complete. Every file written on its own goes through `atomic_write`: a
temporary file in the same directory, flushed (and fsynced where asked), renamed over
the target. Nothing here knows an engine: the writers take the trace, arrays and dicts.
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import IO, Callable

import numpy as np
from wmr_cosim.controller import Knowledge, save_knowledge

from wmr_cosim.errors import UserError

from .metrics import clean_json
from .recorder import write_rrd

__all__ = ["RUN_FILES", "run_files", "run_lock", "atomic_write", "write_json_atomic", "stage_dir", "commit", "lock_dir",
           "write_run_files", "DirectoryLocked"]

RUN_FILES = ("trace.rrd", "metrics.json", "bus.log", "scenario.resolved.toml", "trace.npz", "orbits.npz",
             "knowledge.npz", "knowledge.json", "final_state.npz")


def run_files(sc) -> tuple[str, ...]:
    """The files a run of `sc` writes: RUN_FILES with the scenario's own `[bus] log` name
    (none if the log is off)."""
    names = [n for n in RUN_FILES if n != "bus.log"]
    if sc.bus.log:
        names.insert(2, sc.bus.log)
    return tuple(names)


class DirectoryLocked(UserError):
    """Another process holds the run directory's lock."""


def fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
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


def stage_dir(out_dir: Path) -> Path:
    """A fresh staging directory beside `out_dir` (same file system: the commit is a rename)."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))


def commit(stage: Path, out_dir: Path, names: tuple[str, ...] = RUN_FILES) -> None:
    """Move the run files `names` of `stage` into `out_dir` (replacing an older run's), remove `stage`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in set(names) | set(RUN_FILES):
        old = out_dir / name
        if old.exists():
            old.unlink()
    for f in stage.iterdir():
        if f.name not in names:
            continue  # checkpoint files
        f.chmod(0o644)  # temp files are created 0600
        os.replace(f, out_dir / f.name)
    shutil.rmtree(stage, ignore_errors=True)


def _flock(path: Path, error: UserError):
    """Hold an exclusive lock on `path` for the life of this process (the kernel releases it on a
    kill); raise `error` if another process holds it. Returns the open file (close to release)."""
    fh = open(path, "a+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise error from None
    return fh


def lock_dir(d: Path, what: str, error: type[UserError] = DirectoryLocked):
    """Hold `d`/lock (a checkpoint directory) while running or resuming its run."""
    return _flock(d / "lock", error(f"{what}: another process is running or resuming this run"))


def run_lock(out_dir: Path):
    """Hold the lock of run directory `out_dir` (a hidden file beside it) for this process's run:
    two runs into one directory at once would lose one result; the second gets one line."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return _flock(out_dir.parent / f".{out_dir.name}.lock",
                  DirectoryLocked(f"{out_dir}: another run is writing this run directory"))


def write_run_files(stage: Path, *, sc, trace, metrics: dict, recording_id: str, orbits: dict | None = None,
                    final: dict | None = None, knowledge: Knowledge | None = None,
                    extra_scalars: dict | None = None, events=None) -> None:
    """Write the files of a finished run into `stage` (bus.log is already there if logged).

    `trace` is truncated to its samples here; `metrics` gets a "knowledge" entry if
    `knowledge` is given; metrics.json is written last."""
    trace = trace.truncated()
    if trace.n:
        trace.save_npz(stage / "trace.npz")
        resolved = stage / "scenario.resolved.toml"
        write_rrd(trace, stage / "trace.rrd", bounds=sc.controller.l_e, recording_id=recording_id,
                  extra_scalars=extra_scalars or None, events=events or None, metrics=metrics,
                  scenario_toml=resolved.read_text(encoding="utf-8") if resolved.exists() else sc.to_toml())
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
