"""Preallocated numpy trace of a run: what the master records every `record_period`.

No per-sample Python objects: `Trace.allocate` makes every array once, the master
writes sample k in place and advances the fill counter::

    tr = Trace.allocate(names, n_samples=T, n_weights=N, n_snapshots=K, l_e=params.l_e)
    k = tr.n
    tr.t[k] = t; tr.x[:, k] = xs; tr.z[:, k, :] = zs; ...      # (or tr.record(...))
    tr.n += 1
    tr.add_snapshot(t, W)                                     # full W_hat every ~1 s

Arrays (R robots, T samples, K snapshots, N neurons; valid up to `n` / `n_snap`):

    t (T,)                      s
    x, y, theta, xd, yd (R,T)   m, m, rad, m, m (pose and desired position)
    z (R,T,4)                   z1, z2, z3_1, z3_2
    z_ratio (R,T,4)             |z| / l_e
    f (R,T,2)                   true f (evaluation oracle, docs/errata.md)
    fhat (R,T,2)                NN output W_hat^T Phi
    w_norm (R,T,2)              |W_hat[:, j]| per output channel j
    u (R,T,2)                   u_R, u_L [V]
    i (R,T,2)                   i_R, i_L [A]
    beta (R,T,2)                beta_hat
    bus_load (T,)               percent, over the last record window
    w_snap_t (K,)               s
    w_snap (R,K,N,2) float32    full W_hat snapshots

Unwritten float samples are NaN. `save_npz` / `load_npz` use `np.savez_compressed`
and `allow_pickle=False` (names are a unicode string array, extra metadata a JSON
string); they store only the valid part plus the capacity, so a loaded trace can be
filled further (checkpoints) or read (reports).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from wmr_cosim.errors import ARCHIVE_ERRORS, UserError

__all__ = ["Trace", "TraceError", "SERIES", "DEFAULT_L_E"]

DEFAULT_L_E = (0.35, 0.35, 1.5, 1.2)
FORMAT_VERSION = 1

# per-sample arrays: name -> trailing shape after (R, T) ("" for (T,) arrays without robots)
SERIES: dict[str, tuple[int, ...] | None] = {
    "x": (), "y": (), "theta": (), "xd": (), "yd": (),
    "z": (4,), "z_ratio": (4,), "f": (2,), "fhat": (2,), "w_norm": (2,),
    "u": (2,), "i": (2,), "beta": (2,),
    "bus_load": None,  # (T,)
}


class TraceError(UserError, ValueError):
    """An empty, inconsistent or unreadable trace."""


def _spare_bytes() -> int:
    """Half the memory the kernel reports available (`feasibility.memory_limit`'s rule)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024 // 2
    except (OSError, ValueError, IndexError):
        pass
    return 4 << 30


@dataclass(eq=False)
class Trace:
    names: tuple[str, ...]
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    xd: np.ndarray
    yd: np.ndarray
    z: np.ndarray
    z_ratio: np.ndarray
    f: np.ndarray
    fhat: np.ndarray
    w_norm: np.ndarray
    u: np.ndarray
    i: np.ndarray
    beta: np.ndarray
    bus_load: np.ndarray
    w_snap_t: np.ndarray
    w_snap: np.ndarray
    l_e: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_L_E))
    n: int = 0  # samples written
    n_snap: int = 0  # snapshots written
    meta: dict[str, Any] = field(default_factory=dict)  # JSON-able (scenario name, hash, ...)

    # -- construction -----------------------------------------------------------
    @classmethod
    def allocate(cls, names: list[str] | tuple[str, ...], n_samples: int, n_weights: int, n_snapshots: int,
                 *, l_e=DEFAULT_L_E, meta: dict | None = None) -> "Trace":
        names = tuple(str(s) for s in names)
        R, T, K, N = len(names), int(n_samples), int(n_snapshots), int(n_weights)
        if R < 1:
            raise TraceError("a trace needs at least one robot")
        if T < 0 or K < 0 or N < 0:
            raise TraceError(f"negative size: n_samples={T}, n_snapshots={K}, n_weights={N}")
        arrays: dict[str, np.ndarray] = {"t": np.full(T, np.nan)}
        for name, tail in SERIES.items():
            shape = (T,) if tail is None else (R, T, *tail)
            arrays[name] = np.full(shape, np.nan)
        arrays["w_snap_t"] = np.full(K, np.nan)
        arrays["w_snap"] = np.zeros((R, K, N, 2), dtype=np.float32)
        l_e = np.asarray(l_e, dtype=float).reshape(4)
        return cls(names=names, l_e=l_e, meta=dict(meta or {}), **arrays)

    # -- sizes ------------------------------------------------------------------------
    @staticmethod
    def floats_per_sample(n_robots: int) -> int:
        """float64 values per trace sample (`allocate`): t, bus_load and every robot's series."""
        per_robot = sum(math.prod(tail) for tail in SERIES.values() if tail is not None)
        return 1 + sum(1 for tail in SERIES.values() if tail is None) + n_robots * per_robot

    @property
    def n_robots(self) -> int:
        return len(self.names)

    @property
    def capacity(self) -> int:
        return int(self.t.shape[0])

    @property
    def snap_capacity(self) -> int:
        return int(self.w_snap_t.shape[0])

    @property
    def n_weights(self) -> int:
        return int(self.w_snap.shape[2])

    def __len__(self) -> int:
        return self.n

    # -- filling (convenience; the master may equally write the arrays directly) -------
    def record(self, t: float, **values: Any) -> int:
        """Write one sample at index n (only the given series) and advance n. Returns the index."""
        k = self.n
        if k >= self.capacity:
            raise TraceError(f"trace full ({self.capacity} samples)")
        self.t[k] = t
        for name, val in values.items():
            if name not in SERIES:
                raise TraceError(f"unknown trace series {name!r}")
            arr = getattr(self, name)
            if SERIES[name] is None:
                arr[k] = val
            else:
                arr[:, k] = val
        self.n = k + 1
        return k

    def add_snapshot(self, t: float, weights: np.ndarray) -> int:
        """Store a full W_hat of every robot, shape (R, N, 2). Returns the snapshot index."""
        k = self.n_snap
        if k >= self.snap_capacity:
            raise TraceError(f"snapshot buffer full ({self.snap_capacity} snapshots)")
        self.w_snap_t[k] = t
        self.w_snap[:, k] = weights
        self.n_snap = k + 1
        return k

    # -- views ---------------------------------------------------------------------------
    def truncated(self) -> "Trace":
        """A trace of views of the valid part (no copy): arrays end at n / n_snap."""
        n, m = self.n, self.n_snap
        arrays = {"t": self.t[:n], "w_snap_t": self.w_snap_t[:m], "w_snap": self.w_snap[:, :m]}
        for name, tail in SERIES.items():
            a = getattr(self, name)
            arrays[name] = a[:n] if tail is None else a[:, :n]
        return Trace(names=self.names, l_e=self.l_e, n=n, n_snap=m, meta=dict(self.meta), **arrays)

    def require_samples(self, what: str = "this") -> None:
        if self.n < 1:
            raise TraceError(f"the trace is empty (no samples recorded): nothing to use for {what}")

    def robot_index(self, robot: int | str) -> int:
        """Index of a robot given by name or by 1-based number (as in the paper: robot 2)."""
        if isinstance(robot, str):
            if robot not in self.names:
                raise TraceError(f"no robot named {robot!r} (robots: {', '.join(self.names)})")
            return self.names.index(robot)
        k = int(robot)
        if not 1 <= k <= self.n_robots:
            raise TraceError(f"robot number {k} out of range 1..{self.n_robots}")
        return k - 1

    # -- files -------------------------------------------------------------------------------
    def save_npz(self, path: str | Path) -> Path:
        path = Path(path)
        tr = self.truncated()
        arrays: dict[str, np.ndarray] = {
            "format_version": np.array(FORMAT_VERSION),
            "names": np.array(self.names, dtype=np.str_),
            "l_e": np.asarray(self.l_e, dtype=float),
            "capacity": np.array([self.capacity, self.snap_capacity, self.n_weights], dtype=np.int64),
            "meta_json": np.array(json.dumps(self.meta, sort_keys=True)),
            "t": tr.t, "w_snap_t": tr.w_snap_t, "w_snap": tr.w_snap,
        }
        for name in SERIES:
            arrays[name] = getattr(tr, name)
        # np.savez_compressed appends .npz to names without it; write to the exact path instead
        with open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        return path

    def arrays(self) -> dict[str, np.ndarray]:
        """Copies of the filled part: t, w_snap_t, w_snap and every series (checkpoints)."""
        n, m = self.n, self.n_snap
        d = {"t": self.t[:n].copy(), "w_snap_t": self.w_snap_t[:m].copy(), "w_snap": self.w_snap[:, :m].copy()}
        for name, tail in SERIES.items():
            a = getattr(self, name)
            d[name] = (a[:n] if tail is None else a[:, :n]).copy()
        return d

    def put(self, data, n: int, m: int) -> None:
        """Fill the first n samples and m snapshots from `data` (as `arrays()` gives them)."""
        if n > self.capacity or m > self.snap_capacity:
            raise ValueError("the samples do not fit this trace")
        self.t[:n] = data["t"]
        self.w_snap_t[:m] = data["w_snap_t"]
        self.w_snap[:, :m] = data["w_snap"]
        for name, tail in SERIES.items():
            dst = getattr(self, name)
            if tail is None:
                dst[:n] = data[name]
            else:
                dst[:, :n] = data[name]
        self.n, self.n_snap = n, m

    @classmethod
    def load_npz(cls, path: str | Path) -> "Trace":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise TraceError(f"trace file not found: {path}") from None
        except ARCHIVE_ERRORS as exc:
            # (a truncated or damaged archive: BadZipFile, zlib.error from a damaged member, zip
            # features Python does not read: NotImplementedError, an encrypted member: RuntimeError)
            msg = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
            raise TraceError(f"{path}: not a readable trace file ({msg})") from None
        need = {"format_version", "names", "l_e", "capacity", "meta_json", "t", "w_snap_t", "w_snap", *SERIES}
        missing = sorted(need - set(data))
        if missing:
            raise TraceError(f"{path}: not a trace file (missing {', '.join(missing)})")
        try:  # whole archives whose arrays lie (sizes, types, metadata): one line, never an allocation of them
            return cls._from_arrays(path, data)
        except TraceError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, OverflowError, MemoryError, AttributeError) as exc:
            msg = str(exc).splitlines()[0][:80] if str(exc) else type(exc).__name__
            raise TraceError(f"{path}: not a consistent trace file ({msg})") from None

    @classmethod
    def _from_arrays(cls, path: Path, data: dict) -> "Trace":
        if int(data["format_version"]) != FORMAT_VERSION:
            raise TraceError(f"{path}: trace format {int(data['format_version'])}, expected {FORMAT_VERSION}")
        names = [str(s) for s in data["names"].reshape(-1)]
        T, K, N = (int(v) for v in data["capacity"])
        n, m = int(data["t"].shape[0]), int(data["w_snap_t"].shape[0])
        if n > T or m > K or N < 0:
            raise TraceError(f"{path}: inconsistent sizes")
        if tuple(data["w_snap"].shape[2:]) != (N, 2):
            raise TraceError(f"{path}: inconsistent sizes (weight snapshots of {N} weights)")
        # the free capacity is kept (a checkpoint's trace is filled further) unless it is more than
        # this machine could hold: then the trace holds its samples only
        per_sample = 8 * (1 + sum(1 if tail is None else len(names) * math.prod(tail) for tail in SERIES.values()))
        if (T - n) * per_sample + (K - m) * 8 * (1 + len(names) * N * 2) > _spare_bytes():
            T, K = n, m
        meta = json.loads(str(data["meta_json"]))
        if not isinstance(meta, dict):
            raise TraceError(f"{path}: trace metadata is not a JSON object")
        tr = cls.allocate(names, T, N, K, l_e=data["l_e"], meta=meta)
        try:
            tr.put(data, n, m)
        except ValueError as exc:
            raise TraceError(f"{path}: inconsistent array shapes ({exc})") from None
        return tr

    def equals(self, other: "Trace") -> bool:
        """Same robots, bounds, metadata and valid data (NaN-aware)."""
        a, b = self.truncated(), other.truncated()
        if a.names != b.names or a.n != b.n or a.n_snap != b.n_snap or a.meta != b.meta:
            return False
        if not np.array_equal(a.l_e, b.l_e):
            return False
        for f in fields(Trace):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if isinstance(va, np.ndarray) and not np.array_equal(va, vb, equal_nan=va.dtype.kind == "f"):
                return False
        return True
