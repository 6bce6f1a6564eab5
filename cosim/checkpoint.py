"""Checkpoints of a lockstep co-simulation, and resuming from them.

``wmr-cosim run SCENARIO --out DIR --checkpoint-every S`` stages the run in
``DIR/checkpoint/`` instead of a hidden directory beside DIR, and every S seconds of
*simulated* time writes the whole co-simulation there (`Cosimulation.state()`): every
FMU's state by FMI state serialization, every controller (weights, beta, filters,
neighbour arrays in their consensus order, knowledge accumulator), every node's step
counters, measurement and flags, the weight senders (seq, mirror = error-feedback base,
pending key-frame) and receivers (per-peer reassembly buffers, delta bases, rejects),
the erasure decoders, the bus model (queued and in-flight frames field by field, timers,
statistics), the plant bridge (voltages, last command steps, watchdog, counters), the
fault injector (its Generator's state and draw buffer, held and captured frames), the
trace, NN-input samples and fault series (what the Rerun recording and metrics.json are
made from), the events, and the byte length of bus.log.

Files in DIR/checkpoint/::

    checkpoint.json         pointer: step, state file name and sha256, scenario sha256,
                            bus.log byte length, sha256 of those bytes, last timestamp and epoch,
                            checkpoint period, the run id of the results DIR held at the start
    state-<step>.npz        the state: numpy arrays plus the JSON part (no pickle)
    scenario.resolved.toml  the scenario being run (every override applied)
    bus.log                 the candump log so far
    lock                    held (flock) by the process running or resuming the run

A checkpoint is written to a temporary file, flushed to disk and renamed; then the
pointer is replaced the same way; only then is the previous state file removed. A
process killed at any moment leaves a pointer to a complete checkpoint (or none).

``wmr-cosim resume DIR`` checks bus.log's first `log_bytes` bytes against the recorded
sha256 (a log that is shorter, edited, or not a regular file is refused), truncates it to
that length (frames logged after the checkpoint are dropped, not duplicated), restores the
state into a freshly built co-simulation of the recorded scenario and runs to the end; the
result (FMU outputs, weights, trace, metrics except wall time, bus.log) is bit-identical to
an uninterrupted run. No file of the checkpoint is opened through a symlink (O_NOFOLLOW; a
symlinked file or checkpoint/ is refused). When the run completes, its files and DIR are
swapped (`records.rundir.commit`): the old DIR, DIR/checkpoint/ with it, is removed, so a
finished run always supersedes its checkpoint. A DIR whose results are not the ones it held
when the checkpointed run started (newer results) is not resumed.
"""
from __future__ import annotations

import errno
import hashlib
import io
import json
import math
import os
import stat
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from wmr_cosim.bus.logtime import check_epoch
from wmr_cosim.errors import ARCHIVE_ERRORS, UserError

from .records.rundir import atomic_write

FORMAT = "wmr-cosim/checkpoint"
VERSION = 4  # 2: log_sha256 and results; 3: the compiled step's state, without the weight senders' and
#   receivers' configuration (its crc_fn is an address in the process that wrote it); 4: the nodes'
#   rejects have a bad_mac column, authenticated runs MAC SYNC, sensor and heartbeat frames (issue 23)
CHECKPOINT_DIR = "checkpoint"
POINTER = "checkpoint.json"
_JSON_KEY = "__state_json__"


class CheckpointError(UserError, ValueError):
    """A checkpoint that cannot be used (one line; a user error: exit code 2)."""


# ---------------------------------------------------------------------------------------
# nested state <-> (JSON, arrays)


def _split(obj: Any, arrays: dict, path: str = "s") -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError(f"{path}: object arrays cannot be checkpointed")
        key = f"a{len(arrays)}"
        arrays[key] = obj
        return {"$a": key}
    if isinstance(obj, (bytes, bytearray, memoryview)):
        key = f"a{len(arrays)}"
        arrays[key] = np.frombuffer(bytes(obj), dtype=np.uint8)
        return {"$b": key}
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"{path}: non-string key {k!r}")
            if k.startswith("$"):
                raise TypeError(f"{path}: reserved key {k!r}")
            out[k] = _split(v, arrays, f"{path}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [_split(v, arrays, f"{path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, (bool, type(None), str)):
        return obj
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (int, float)):
        return obj
    raise TypeError(f"{path}: cannot checkpoint a {type(obj).__name__}")


def _join(obj: Any, arrays) -> Any:
    if isinstance(obj, dict):
        if len(obj) == 1 and "$a" in obj:
            return arrays[obj["$a"]]
        if len(obj) == 1 and "$b" in obj:
            return arrays[obj["$b"]].tobytes()
        return {k: _join(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join(v, arrays) for v in obj]
    return obj


# ---------------------------------------------------------------------------------------
# files


def _open_nofollow(path: Path, flags: int = os.O_RDONLY) -> int:
    """An fd for the regular file `path`, never through a symlink (CheckpointError otherwise)."""
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise CheckpointError(f"{path}: a symlink; checkpoint files are never followed") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise CheckpointError(f"{path}: not a regular file")
    return fd


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with os.fdopen(_open_nofollow(path), "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class LogHash:
    """sha256 of a growing log's first `n` bytes, advanced by reading only the new bytes."""

    def __init__(self, h=None, n: int = 0):
        self.h = h if h is not None else hashlib.sha256()
        self.n = int(n)

    def advance(self, fh, upto: int) -> str:
        """Hash bytes n..upto of the binary file `fh` (reset if the file got shorter)."""
        if upto < self.n:
            self.h, self.n = hashlib.sha256(), 0
        fh.seek(self.n)
        left = upto - self.n
        while left > 0:
            chunk = fh.read(min(left, 1 << 20))
            if not chunk:
                raise OSError(errno.EIO, f"log shorter than {upto} bytes")
            self.h.update(chunk)
            left -= len(chunk)
        self.n = upto
        return self.h.hexdigest()


def _reopen_for_reading(f):
    """The log writer's own file, opened again for reading (the same inode, whatever its path)."""
    try:
        return open(f"/proc/self/fd/{f.fileno()}", "rb")
    except OSError:
        return open(f.name, "rb")


def verify_log_prefix(ckdir: Path, ptr: dict) -> tuple[LogHash, tuple[int, int]]:
    """Check the checkpointed bus log (a regular file, not a symlink, at least `log_bytes` long,
    its first `log_bytes` bytes hashing to `log_sha256`), truncate it to `log_bytes`; returns the
    prefix hash (to continue) and the file's (st_dev, st_ino)."""
    path = ckdir / ptr["log"]
    try:
        fd = _open_nofollow(path, os.O_RDWR)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: bus log missing") from None
    with os.fdopen(fd, "r+b") as fh:
        st = os.fstat(fh.fileno())
        if st.st_size < ptr["log_bytes"]:
            raise CheckpointError(f"{path}: bus log shorter ({st.st_size} bytes) than at the checkpoint "
                                  f"({ptr['log_bytes']})")
        h = LogHash()
        if h.advance(fh, ptr["log_bytes"]) != ptr["log_sha256"]:
            raise CheckpointError(f"{path}: the first {ptr['log_bytes']} bytes differ from the checkpointed log "
                                  "(sha256 mismatch); not appending to it")
        fh.truncate(ptr["log_bytes"])  # drop what was logged after the checkpoint
        fh.flush()
        os.fsync(fh.fileno())
    return h, (st.st_dev, st.st_ino)


def checkpoint_dir(out_dir: str | Path) -> Path:
    return Path(out_dir) / CHECKPOINT_DIR


class Checkpointer:
    """Callable for `Cosimulation.run(checkpoint=...)`: writes DIR/checkpoint/ every `every_steps`."""

    def __init__(self, ckdir: Path, every_steps: int, scenario_sha256: str, log_name: str | None,
                 source: str | None = None, *, results: str | None = None, log_hash: LogHash | None = None):
        self.dir = Path(ckdir)
        self.every_steps = int(every_steps)
        self.scenario_sha256 = scenario_sha256
        self.log_name = log_name
        self.source = source
        self.results = results
        self.log_hash = log_hash if log_hash is not None else LogHash()

    def __call__(self, sim) -> Path:
        return save_checkpoint(sim, self.dir, every_steps=self.every_steps, scenario_sha256=self.scenario_sha256,
                               log_name=self.log_name, source=self.source, results=self.results,
                               log_hash=self.log_hash)


def save_checkpoint(sim, ckdir: Path, *, every_steps: int, scenario_sha256: str, log_name: str | None,
                    source: str | None = None, results: str | None = None, log_hash: LogHash | None = None) -> Path:
    """Write the state of `sim` and then the pointer into `ckdir`. `results`: the run id of the
    results DIR held when this run started (resume refuses if they changed). `log_hash`: the
    running hash of the bus log (only the bytes since the last checkpoint are read)."""
    ckdir = Path(ckdir)
    state = sim.state()
    arrays: dict[str, np.ndarray] = {}
    doc = _split(state, arrays)
    blob = json.dumps(doc, separators=(",", ":")).encode()
    arrays[_JSON_KEY] = np.frombuffer(blob, dtype=np.uint8)
    name = f"state-{sim.k:012d}.npz"
    path = ckdir / name
    atomic_write(path, lambda fh: np.savez(fh, **arrays), durable=True)
    log_bytes, last_ts, log_sha, log_epoch = None, None, None, 0
    if log_name is not None and sim.logger is not None:
        log_epoch = int(getattr(sim.logger, "epoch", 0))
        f = sim.logger.file
        f.flush()
        os.fsync(f.fileno())
        log_bytes = os.fstat(f.fileno()).st_size
        last_ts = sim.logger.last_timestamp
        h = log_hash if log_hash is not None else LogHash()
        with _reopen_for_reading(f) as rf:
            log_sha = h.advance(rf, log_bytes)
    pointer = {
        "format": FORMAT, "version": VERSION, "step": int(sim.k), "steps_total": int(sim.n_steps),
        "t": sim.k * sim.dt, "state": name, "state_sha256": _sha256(path),
        "scenario": "scenario.resolved.toml", "scenario_sha256": scenario_sha256, "source": source,
        "every_steps": int(every_steps), "log": log_name, "log_bytes": log_bytes, "log_sha256": log_sha,
        "log_last_timestamp": last_ts, "results": results,
        "log_epoch": log_epoch,  # the log's time base (bus.logtime); a resume writes on in it
    }
    old = None
    pp = ckdir / POINTER
    if pp.exists():
        try:
            old = json.loads(pp.read_text()).get("state")
        except (OSError, ValueError, AttributeError):
            old = None
    text = (json.dumps(pointer, indent=2) + "\n").encode()
    atomic_write(pp, lambda fh: fh.write(text), durable=True)
    if old and old != name:
        try:
            (ckdir / old).unlink()
        except OSError:
            pass
    return path


def read_pointer(out_dir: str | Path) -> tuple[Path, dict]:
    """(checkpoint dir, pointer) of a run directory; CheckpointError (one line) if there is none usable."""
    out_dir = Path(out_dir)
    ckdir = checkpoint_dir(out_dir)
    pp = ckdir / POINTER
    if not out_dir.is_dir():
        raise CheckpointError(f"{out_dir}: no such run directory")
    if ckdir.is_symlink():
        raise CheckpointError(f"{ckdir}: a symlink; checkpoint directories are never followed")
    if not pp.is_file() and not pp.is_symlink():
        raise CheckpointError(f"{out_dir}: no checkpoint to resume ({CHECKPOINT_DIR}/{POINTER} not found; "
                              "start runs with --checkpoint-every)")
    try:
        with os.fdopen(_open_nofollow(pp), "rb") as fh:
            ptr = json.loads(fh.read().decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CheckpointError(f"{pp}: not a readable checkpoint pointer ({type(exc).__name__})") from None
    if not isinstance(ptr, dict) or ptr.get("format") != FORMAT:
        raise CheckpointError(f"{pp}: not a wmr-cosim checkpoint")
    if ptr.get("version") != VERSION:
        raise CheckpointError(f"{pp}: unsupported checkpoint version {ptr.get('version')!r}")
    need = {"step": int, "steps_total": int, "state": str, "state_sha256": str, "scenario": str,
            "scenario_sha256": str, "every_steps": int}
    for key, tp in need.items():
        v = ptr.get(key)
        if not isinstance(v, tp) or isinstance(v, bool):
            raise CheckpointError(f"{pp}: field {key!r} missing or of the wrong type")
    for key in ("state", "scenario"):
        if Path(ptr[key]).name != ptr[key] or ptr[key] in (".", ".."):
            raise CheckpointError(f"{pp}: field {key!r} must be a file name in {CHECKPOINT_DIR}/")
    if ptr["log"] is not None:
        if not isinstance(ptr["log"], str) or Path(ptr["log"]).name != ptr["log"]:
            raise CheckpointError(f"{pp}: field 'log' must be a file name")
        if not isinstance(ptr.get("log_bytes"), int) or isinstance(ptr["log_bytes"], bool) or ptr["log_bytes"] < 0:
            raise CheckpointError(f"{pp}: field 'log_bytes' missing or of the wrong type")
        sha = ptr.get("log_sha256")
        if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
            raise CheckpointError(f"{pp}: field 'log_sha256' missing or not a sha256")
        lt = ptr.get("log_last_timestamp")
        if lt is not None and not (isinstance(lt, (int, float)) and math.isfinite(lt)):
            raise CheckpointError(f"{pp}: field 'log_last_timestamp' must be a finite number")
    try:
        check_epoch(ptr.get("log_epoch", 0))
    except ValueError as exc:
        raise CheckpointError(f"{pp}: field 'log_epoch': {str(exc).split(': ', 1)[-1]}") from None
    if ptr.get("results") is not None and not isinstance(ptr["results"], str):
        raise CheckpointError(f"{pp}: field 'results' must be a run id or null")
    if ptr.get("source") is not None and not isinstance(ptr["source"], str):
        raise CheckpointError(f"{pp}: field 'source' must be a path or null")
    if not (0 < ptr["step"] < ptr["steps_total"]) or ptr["every_steps"] < 1:
        raise CheckpointError(f"{pp}: inconsistent steps")
    return ckdir, ptr


def load_state_file(ckdir: Path, ptr: dict) -> dict:
    path = ckdir / ptr["state"]
    if not path.is_file() and not path.is_symlink():
        raise CheckpointError(f"{path}: checkpoint state file not found")
    with os.fdopen(_open_nofollow(path), "rb") as fh:  # read once, through no symlink: hashed is what loads
        data = fh.read()
    if hashlib.sha256(data).hexdigest() != ptr["state_sha256"]:
        raise CheckpointError(f"{path}: checksum mismatch (the state file is not the one the pointer names)")
    try:
        if not zipfile.is_zipfile(io.BytesIO(data)):
            raise CheckpointError(f"{path}: not an npz archive")
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        doc = json.loads(arrays.pop(_JSON_KEY).tobytes().decode("utf-8"))
        return _join(doc, arrays)
    except CheckpointError:
        raise
    except (*ARCHIVE_ERRORS, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable checkpoint state ({type(exc).__name__})") from None
