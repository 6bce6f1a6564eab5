"""Learned knowledge (42): W-bar = mean of W^ over a time window, stored as .npz + JSON metadata.

Files: `NAME.npz` holds one array `W_bar` of shape (robots, N, 2), float64 (saved without
pickle, loaded with allow_pickle=False). `NAME.json` holds the metadata:

    format ("wmr-cosim/knowledge"), version, robots (names), shape, grid {lo, hi, n}, width,
    window [t1, t2], samples, scenario {name, sha256}, learning, freeze_beta, sha256 (of the
    W_bar bytes, C order, little-endian float64)

`load_knowledge` checks every field and raises KnowledgeError (one line) on any mismatch:
missing or unreadable files, a pickle or anything not a plain npz, wrong shape or grid,
non-finite values, a checksum that does not match.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wmr_cosim.errors import ARCHIVE_ERRORS, UserError

from .params import RBFSpec

FORMAT = "wmr-cosim/knowledge"
VERSION = 1
META_MAX_BYTES = 1 << 20  # a knowledge .json is a few hundred bytes (a 64-robot one some kB)


class KnowledgeError(UserError, ValueError):
    """A learned-knowledge file that cannot be used; the message is one line."""


class KnowledgeAccumulator:
    """Running mean of W over [t1, t2] (samples at the control steps: the time mean of (42))."""

    def __init__(self, t1: float, t2: float, shape: tuple[int, ...]):
        if not (0 <= t1 < t2):
            raise ValueError(f"knowledge window must satisfy 0 <= t1 < t2, got [{t1}, {t2}]")
        self.t1, self.t2 = float(t1), float(t2)
        self.sum = np.zeros(shape)
        self.count = 0

    def update(self, t: float, W: np.ndarray) -> None:
        if self.t1 <= t <= self.t2:
            self.sum += W
            self.count += 1

    def mean(self) -> np.ndarray:
        if self.count == 0:
            raise ValueError(f"no samples in the knowledge window [{self.t1}, {self.t2}] s")
        return self.sum / self.count


def _digest(W: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(W, dtype="<f8").tobytes()).hexdigest()


@dataclass
class Knowledge:
    W_bar: np.ndarray  # (robots, N, 2)
    robots: list[str]
    grid: RBFSpec
    window: tuple[float, float]
    samples: int = 0
    scenario: dict = field(default_factory=dict)  # {"name": ..., "sha256": ...}
    learning: str = "cooperative"
    freeze_beta: bool = False

    def for_robot(self, k: int) -> np.ndarray:
        return self.W_bar[k]

    def metadata(self) -> dict:
        return {
            "format": FORMAT, "version": VERSION, "robots": list(self.robots),
            "shape": list(self.W_bar.shape),
            "grid": {"lo": list(self.grid.lo), "hi": list(self.grid.hi), "n": list(self.grid.n)},
            "width": self.grid.width, "window": list(self.window), "samples": int(self.samples),
            "scenario": dict(self.scenario), "learning": self.learning, "freeze_beta": bool(self.freeze_beta),
            "sha256": _digest(self.W_bar),
        }


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix == ".json":
        p = p.with_suffix(".npz")
    if p.suffix != ".npz":
        p = p.with_name(p.name + ".npz")
    return p, p.with_suffix(".json")


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_knowledge(path: str | Path, kn: Knowledge) -> tuple[Path, Path]:
    """Write NAME.npz and NAME.json atomically (each to a temp file, then renamed)."""
    W = np.ascontiguousarray(kn.W_bar, dtype=np.float64)
    if W.ndim != 3 or W.shape[2] != 2 or W.shape[1] != kn.grid.size or W.shape[0] != len(kn.robots):
        raise ValueError(f"W_bar shape {W.shape} does not match robots={len(kn.robots)}, N={kn.grid.size}")
    if not np.all(np.isfinite(W)):
        raise ValueError("W_bar contains non-finite values")
    kn.W_bar = W
    npz, meta = _paths(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(npz, lambda fh: np.savez(fh, W_bar=W))
    text = json.dumps(kn.metadata(), indent=2).encode()
    _atomic_write(meta, lambda fh: fh.write(text))
    return npz, meta


def _need(meta: dict, key: str, kind, where: str):
    if key not in meta:
        raise KnowledgeError(f"{where}: missing field {key!r}")
    val = meta[key]
    if kind is float:
        ok = isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val)
    else:
        ok = isinstance(val, kind) and not (kind is int and isinstance(val, bool))
    if not ok:
        raise KnowledgeError(f"{where}: field {key!r} has the wrong type")
    return val


def load_knowledge(path: str | Path, expect_grid: RBFSpec | None = None,
                   expect_robots: int | None = None) -> Knowledge:
    npz, meta_path = _paths(path)
    where = str(meta_path)
    for f in (meta_path, npz):
        if f.exists() and not f.is_file():  # a directory, or a FIFO that reading would block on
            raise KnowledgeError(f"{f}: not a regular file")
    try:
        if meta_path.is_file() and meta_path.stat().st_size > META_MAX_BYTES:
            raise KnowledgeError(f"{meta_path}: {meta_path.stat().st_size} bytes, not a knowledge metadata file "
                                 f"(at most {META_MAX_BYTES})")
        meta = json.loads(meta_path.read_text())
    except KnowledgeError:
        raise
    except FileNotFoundError:
        raise KnowledgeError(f"{meta_path}: metadata file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise KnowledgeError(f"{where}: not valid JSON metadata ({type(exc).__name__})") from None
    if not isinstance(meta, dict):
        raise KnowledgeError(f"{where}: metadata must be a JSON object")
    if meta.get("format") != FORMAT:
        raise KnowledgeError(f"{where}: not a wmr-cosim knowledge file (format {meta.get('format')!r})")
    if _need(meta, "version", int, where) != VERSION:
        raise KnowledgeError(f"{where}: unsupported version {meta['version']}")
    robots = _need(meta, "robots", list, where)
    shape = _need(meta, "shape", list, where)
    grid = _need(meta, "grid", dict, where)
    width = _need(meta, "width", float, where)
    window = _need(meta, "window", list, where)
    digest = _need(meta, "sha256", str, where)
    try:
        spec = RBFSpec(lo=tuple(float(v) for v in grid["lo"]), hi=tuple(float(v) for v in grid["hi"]),
                       n=tuple(int(v) for v in grid["n"]), width=float(width))
    except (KeyError, TypeError, ValueError):
        raise KnowledgeError(f"{where}: field 'grid' must have lo, hi, n lists") from None
    if not (len(spec.lo) == len(spec.hi) == len(spec.n)):
        raise KnowledgeError(f"{where}: grid lo, hi, n lengths differ")
    if len(window) != 2 or not all(isinstance(v, (int, float)) for v in window):
        raise KnowledgeError(f"{where}: field 'window' must be [t1, t2]")
    if not all(isinstance(r, str) for r in robots):
        raise KnowledgeError(f"{where}: field 'robots' must be a list of names")
    if shape != [len(robots), spec.size, 2]:
        raise KnowledgeError(f"{where}: shape {shape} does not match {len(robots)} robots x {spec.size} neurons x 2")
    if expect_grid is not None and (tuple(map(float, expect_grid.lo)) != spec.lo or tuple(map(float, expect_grid.hi)) != spec.hi
                                    or tuple(map(int, expect_grid.n)) != spec.n
                                    or float(expect_grid.width) != spec.width):
        raise KnowledgeError(f"{where}: RBF grid {spec} does not match the controller's {expect_grid}")
    if expect_robots is not None and len(robots) != expect_robots:
        raise KnowledgeError(f"{where}: knowledge for {len(robots)} robots, scenario has {expect_robots}")
    if not npz.is_file():  # is_zipfile() is False for a missing file too: say which it is
        raise KnowledgeError(f"{npz}: weights file not found")
    try:
        if not zipfile.is_zipfile(npz):
            raise KnowledgeError(f"{npz}: not an npz archive")
        with np.load(npz, allow_pickle=False) as data:
            if set(data.files) != {"W_bar"}:
                raise KnowledgeError(f"{npz}: expected exactly one array 'W_bar', found {sorted(data.files)}")
            W = data["W_bar"]
    except KnowledgeError:
        raise
    except FileNotFoundError:
        raise KnowledgeError(f"{npz}: weights file not found") from None
    except ARCHIVE_ERRORS as exc:
        raise KnowledgeError(f"{npz}: unreadable weights ({type(exc).__name__}: {str(exc).splitlines()[0][:80]})") from None
    if W.dtype != np.float64 or list(W.shape) != shape:
        raise KnowledgeError(f"{npz}: W_bar is {W.dtype} {list(W.shape)}, metadata says float64 {shape}")
    if not np.all(np.isfinite(W)):
        raise KnowledgeError(f"{npz}: W_bar contains non-finite values")
    if _digest(W) != digest:
        raise KnowledgeError(f"{npz}: checksum mismatch (sha256 of W_bar differs from the metadata)")
    return Knowledge(W_bar=W, robots=list(robots), grid=spec, window=(float(window[0]), float(window[1])),
                     samples=int(meta.get("samples", 0)), scenario=dict(meta.get("scenario", {})),
                     learning=str(meta.get("learning", "")), freeze_beta=bool(meta.get("freeze_beta", False)))
