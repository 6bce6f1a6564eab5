"""A real-time controller process's own records, and their merge into the run's one trace.

In lockstep the sampler reads every node's telemetry in the master's process. In real
time each controller runs in its own OS process (`cosim.hil.realtime`), so each records
its own: `ControllerRecord` keeps, at the trace's sample steps (every `record_every`
steps, where the controller itself was stepped for that step), the telemetry vector
(`controller.telemetry`: z, |z|/l_e, f^, beta^, the NN input and filter states; at a step that
reached a barrier its z and |z|/l_e, as lockstep's sampler records them) with the
measured v, omega, the weight norms and, every `snap_every` steps as in lockstep, a
full W^ snapshot; per sample also the process's cumulative fault counters (the
controller-side `FAULT_SERIES`) and the node's reference delay (`ref_delay_steps`, set by a
re-entry after an outage). At the end it writes one npz (no pickle) with those,
the final W^ and beta^, the knowledge accumulator (sum and count over the knowledge
window), the node's events and counters, written to a temporary file and renamed
(`records.rundir.atomic_write`): the file is whole or absent.

`merge_records` (the plant side, after the run) puts every robot's series into the
plant's trace at the same sample index (step k is sample k // record_every in both),
with the true f computed here from the telemetry and the measured velocities (the
evaluation oracle, as lockstep's sampler does from the same quantities), so the one
recording (`trace.rrd`) and `trace.npz` show plant and controllers together under the
default blueprint, with lockstep's entity paths. The plant side samples each robot's desired
position on the schedule; where a controller's reference runs behind it (a re-entry), the
merge puts in the reference that controller tracked, as lockstep's sampler does, so the
tracking errors and pos_rms are against the reference the robot was given.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from wmr_cosim.controller.oracle import true_f_scalar
from wmr_cosim.controller import telemetry as tl
from wmr_cosim.errors import ARCHIVE_ERRORS

from .rundir import atomic_write
from .sampler import FAULT_SERIES, Sampler
from .trace import Trace

__all__ = ["ControllerRecord", "load_record", "merge_records", "CONTROLLER_SERIES", "RecordError"]

FORMAT = "wmr-cosim/controller-record"
# the FAULT_SERIES a controller process counts (the plant side counts the others)
CONTROLLER_SERIES = ("lost", "corrupted", "delayed", "duplicated", "reordered", "silenced", "babble", "injected",
                     "sensor_holds", "sensor_timeout_steps", "weight_rejects", "neighbour_drops")


class RecordError(ValueError):
    """A controller record that cannot be used (missing, truncated, another scenario)."""


class ControllerRecord:
    """Robot r's telemetry in its controller process (module docstring). `on_command(k)` after
    the node has sent its command of step k; `save(path)` at the end."""

    def __init__(self, sc, node, fault_totals=None):
        self.node = node
        self.r = node.index
        self.re = int(sc.run.record_every)
        _, self.snap_every, _ = Sampler._sizes(sc, True)
        self.fault_totals = fault_totals  # () -> dict of CONTROLLER_SERIES counters, or None
        self.k: list[int] = []
        self.tel: list[np.ndarray] = []
        self.vel: list[tuple[float, float]] = []
        self.w_norm: list[np.ndarray] = []
        self.faults: list[list[int]] = []
        self.ref_delay: list[int] = []
        self.snap_k: list[int] = []
        self.snaps: list[np.ndarray] = []
        self.meta = {"scenario": sc.run.name, "sha256": sc.sha256(), "robot": sc.robots[self.r].name}

    def on_command(self, k: int) -> None:
        node = self.node
        if k % self.re == 0 and node.ctrl_step == k:
            c = node.ctrl
            self.k.append(k)
            self.tel.append(c.tel.copy())
            self.vel.append(node.vel)
            W = c.W
            self.w_norm.append(np.sqrt(np.einsum("ij,ij->j", W, W)))
            self.ref_delay.append(int(node.ref_delay_steps))
            if self.fault_totals is not None:
                tot = self.fault_totals()
                self.faults.append([int(tot.get(name, 0)) for name in CONTROLLER_SERIES])
        if self.snap_every and k % self.snap_every == 0:
            self.snap_k.append(k)
            self.snaps.append(node.ctrl.W.astype(np.float32))

    def arrays(self) -> dict[str, np.ndarray]:
        node = self.node
        n = len(self.k)
        N = node.ctrl.W.shape[0]
        acc = node.acc
        events = [[int(k), str(t), str(lv)] for k, t, lv in node.events]
        return {
            "format": np.array(FORMAT), "meta_json": np.array(json.dumps(self.meta, sort_keys=True)),
            "k": np.asarray(self.k, dtype=np.int64),
            "tel": np.asarray(self.tel, dtype=float).reshape(n, tl.TEL_SIZE),
            "vel": np.asarray(self.vel, dtype=float).reshape(n, 2),
            "w_norm": np.asarray(self.w_norm, dtype=float).reshape(n, 2),
            "ref_delay": np.asarray(self.ref_delay, dtype=np.int64).reshape(n),
            "faults": np.asarray(self.faults, dtype=np.int64).reshape(len(self.faults), len(CONTROLLER_SERIES)),
            "snap_k": np.asarray(self.snap_k, dtype=np.int64),
            "snaps": np.asarray(self.snaps, dtype=np.float32).reshape(len(self.snaps), N, 2),
            "W": node.ctrl.W.copy(), "beta": np.asarray(node.ctrl.beta, dtype=float).copy(),
            "acc_sum": acc.sum.copy() if acc is not None else np.zeros((0, 2)),
            "acc_count": np.array(acc.count if acc is not None else 0),
            "z_max": node.z_max.copy(),
            "events_json": np.array(json.dumps(events)),
        }

    def save(self, path: str | Path) -> Path:
        data = self.arrays()
        return atomic_write(path, lambda fh: np.savez(fh, **data))  # (uncompressed: quick on the way out)


def load_record(path: str | Path, sc, r: int) -> dict:
    """The arrays of robot r's record for scenario `sc`; RecordError (one line) for anything else."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        if str(d["format"]) != FORMAT:
            raise RecordError(f"{path}: not a controller record")
        meta = json.loads(str(d["meta_json"]))
        d["events"] = [tuple(e) for e in json.loads(str(d["events_json"]))]
    except FileNotFoundError:
        raise RecordError(f"{path}: missing") from None
    except (*ARCHIVE_ERRORS, TypeError) as exc:
        raise RecordError(f"{path}: unreadable ({type(exc).__name__})") from None
    if meta.get("robot") != sc.robots[r].name:
        raise RecordError(f"{path}: a record of {meta.get('robot')!r}, not of {sc.robots[r].name}")
    n = len(d["k"])
    if (d["tel"].shape != (n, tl.TEL_SIZE) or d["vel"].shape != (n, 2) or d["w_norm"].shape != (n, 2)
            or d.setdefault("ref_delay", np.zeros(n, dtype=np.int64)).shape != (n,)):
        raise RecordError(f"{path}: inconsistent array shapes")
    return d


def merge_records(trace: Trace, sc, records: dict[int, dict],
                  X: np.ndarray | None = None) -> tuple[Trace, dict[str, tuple]]:
    """A copy of the plant side's `trace` with every recorded robot's controller series (z,
    |z|/l_e, f^, true f, beta^, weight norms, W^ snapshots) at the sample index k // record_every,
    the desired position of the reference the controller tracked (behind the schedule by its
    `ref_delay` steps, which hold between its samples, after a re-entry); and the controllers'
    fault series summed per sample ({name: values}, held between a controller's samples), to add
    to the plant side's. `X` (robots x samples x 6, the
    sampler's NN-input array, as lockstep's sampler fills it): the recorded NN inputs go in too."""
    tr = trace.truncated()
    n = tr.n
    re = int(sc.run.record_every)
    N = next((d["W"].shape[0] for d in records.values()), 0)
    snap_k = sorted({int(k) for d in records.values() for k in d["snap_k"]})
    out = Trace.allocate(tr.names, n, N, len(snap_k), l_e=tr.l_e, meta=tr.meta)
    out.put({**tr.arrays(), "w_snap_t": np.zeros(0), "w_snap": np.zeros((tr.n_robots, 0, N, 2))}, n, 0)
    faults = np.zeros((n, len(CONTROLLER_SERIES)))
    any_faults = False
    for r, d in records.items():
        k = d["k"]
        j = k // re
        ok = (k % re == 0) & (j < n)
        j, tel, vel = j[ok], d["tel"][ok], d["vel"][ok]
        out.z[r, j] = tel[:, tl.TEL_Z]
        out.z_ratio[r, j] = tel[:, tl.TEL_RATIO]
        out.fhat[r, j] = tel[:, tl.TEL_FHAT]
        out.beta[r, j] = tel[:, tl.TEL_BETA]
        out.w_norm[r, j] = d["w_norm"][ok]
        if X is not None:
            X[r, j] = tel[:, tl.TEL_X]
        plant = sc.robots[r].plant
        for i, jj in enumerate(j):
            t = tel[i]
            out.f[r, jj] = true_f_scalar(plant, t[tl.TEL_X5], t[tl.TEL_X4], t[tl.TEL_XI1], t[tl.TEL_XI2],
                                         t[tl.TEL_XV1], t[tl.TEL_XV2], t[tl.TEL_DXV1], t[tl.TEL_DXV2],
                                         vel[i, 0], vel[i, 1])
        delay = d["ref_delay"][ok]
        if np.any(delay):  # the delay holds between the controller's samples
            traj = sc.robots[r].make_trajectory()
            dt = sc.run.dt
            for jj, dl in enumerate(_held(n, j, delay)):
                if dl:
                    out.xd[r, jj], out.yd[r, jj] = traj.position((jj * re - int(dl)) * dt)
        fr = d["faults"]
        if len(fr) == len(k):
            any_faults = True
            faults += _held(n, j, fr[ok])  # a counter holds its value between samples
    if N:
        idx = {k: m for m, k in enumerate(snap_k)}
        out.w_snap_t[:len(snap_k)] = np.asarray(snap_k, dtype=float) * sc.run.dt
        for r, d in records.items():
            for kk, W in zip(d["snap_k"], d["snaps"]):
                out.w_snap[r, idx[int(kk)]] = W
        out.n_snap = len(snap_k)
    series = {name: faults[:, i] for i, name in enumerate(CONTROLLER_SERIES)} if any_faults else {}
    return out, series


def _held(n: int, j: np.ndarray, values: np.ndarray) -> np.ndarray:
    """`values` recorded at the increasing sample indices `j`, held over all `n` samples: each
    sample gets the last value recorded at or before it, zero before the first."""
    out = np.zeros((n, *values.shape[1:]), dtype=values.dtype)
    pos = np.searchsorted(j, np.arange(n), side="right") - 1  # the last recorded sample at or before each
    out[pos >= 0] = values[pos[pos >= 0]]
    return out


assert set(CONTROLLER_SERIES) <= set(FAULT_SERIES)
