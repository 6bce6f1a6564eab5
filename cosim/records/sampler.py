"""Sampling a run into its trace: one observer for both clocks.

The engine calls `sample(k, y, u)` every step (a sample is taken every `record_every`
steps), `track_voltages(u)` before and `track_currents(y)` after the plants' doStep.
What a sample holds:

* pose of every robot (FMU outputs), its reference point (`trajectories[r]`, delayed by
  the node's re-entry delay when a node says so), voltages applied, currents;
* with in-process controller nodes: z, |z|/l_e, f^, beta^, the NN input X (kept for the
  offline approximation check, `X`), the true f (evaluation oracle, from the plant's
  parameters; never seen by a controller), the weight norms, and every `snap_every`
  steps a snapshot of all weights; without nodes (the real-time plant side: telemetry
  stays in the controller processes) those series stay NaN;
* the bus load of the window since the last sample (`sched.busy_ns`);
* with injected faults: the cumulative fault counters (`fault_totals()`), for the
  recording's /extra/<name> series.
"""
from __future__ import annotations

import math

import numpy as np
from wmr_cosim.controller.oracle import true_f_scalar
from wmr_cosim.controller.telemetry import (
    TEL_BETA,
    TEL_DXV1,
    TEL_DXV2,
    TEL_FHAT,
    TEL_RATIO,
    TEL_X,
    TEL_X4,
    TEL_X5,
    TEL_XI1,
    TEL_XI2,
    TEL_XV1,
    TEL_XV2,
    TEL_Z,
)
from wmr_cosim.plant_fmus import OUTPUT_NAMES
from wmr_cosim.timebase import period_steps

from .trace import Trace

__all__ = ["Sampler", "FAULT_SERIES"]

_X, _Y, _TH, _V, _W, _WR, _WL, _IR, _IL = range(9)
assert OUTPUT_NAMES == ("x", "y", "theta", "v", "omega", "omega_R", "omega_L", "i_R", "i_L")

FAULT_SERIES = ("lost", "corrupted", "delayed", "duplicated", "reordered", "silenced", "babble", "injected",
                "deadline_misses", "zero_voltage_steps", "sensor_holds", "sensor_timeout_steps",
                "weight_rejects", "neighbour_drops")


class Sampler:
    def __init__(self, sc, *, trajectories, nodes=(), sched=None, fault_totals=None, n_weights: int = 0,
                 mode: str | None = None):
        run = sc.run
        self.dt = run.dt
        self.R = R = sc.n_robots
        self.trajs = list(trajectories)
        self.nodes = list(nodes)
        self.sched = sched
        self.plant_params = [rb.plant for rb in sc.robots]
        self.record_every = run.record_every
        n_rec, self.snap_every, n_snap = self._sizes(sc, bool(self.nodes))
        if not self.nodes:
            n_weights = 0
        meta = {"scenario": run.name, "sha256": sc.sha256()}
        if mode is not None:
            meta["mode"] = mode
        self.trace = Trace.allocate(sc.names, n_rec, n_weights, n_snap, l_e=sc.controller.l_e, meta=meta)
        self.X = np.full((R, n_rec, 6), np.nan)  # NN inputs at the samples (offline approximation)
        self.fault_totals = fault_totals
        self.fault_rec = np.zeros((n_rec, len(FAULT_SERIES))) if fault_totals is not None else None
        self.u_peak = np.zeros(R)  # commanded
        self.u_applied_peak = np.zeros(R)  # after each plant's supply limit u_max (0 = none)
        self.u_limit = np.array([rb.plant.u_max if rb.plant.u_max > 0 else np.inf for rb in sc.robots])
        self.i_peak = np.zeros(R)
        self.busy_prev = 0.0

    @staticmethod
    def _sizes(sc, with_nodes: bool) -> tuple[int, int, int]:
        """(trace samples, steps per W snapshot (0: none), W snapshots) of a run of `sc`."""
        run = sc.run
        n_steps = run.n_steps
        n_rec = n_steps // run.record_every + 1
        if not with_nodes:
            return n_rec, 0, 0
        snap_every = period_steps(max(1.0, run.duration / 500.0), run.dt)
        return n_rec, snap_every, n_steps // snap_every + 1

    @classmethod
    def memory_bytes(cls, sc, *, with_nodes: bool = True) -> int:
        """Bytes the sampler of a run of `sc` preallocates (its trace included): what
        `cosim.feasibility` checks before a run starts."""
        R = sc.n_robots
        n_rec, _, n_snap = cls._sizes(sc, with_nodes)
        n_weights = math.prod(sc.controller.rbf.n) if with_nodes else 0
        faults = getattr(sc, "faults", None)
        fault_cols = len(FAULT_SERIES) if (with_nodes and faults is not None and faults.injects) else 0
        return 8 * (n_rec * (Trace.floats_per_sample(R) + R * 6 + fault_cols) + n_snap) + 4 * R * n_snap * n_weights * 2

    # -- per step ------------------------------------------------------------------------
    def sample(self, k: int, y: np.ndarray, u: np.ndarray) -> None:
        if k % self.record_every == 0:
            self._record(k, y, u)
        if self.snap_every and k % self.snap_every == 0:
            self.trace.add_snapshot(k * self.dt, np.stack([n.ctrl.W for n in self.nodes]))

    def track_voltages(self, u: np.ndarray) -> None:
        a = np.abs(u).max(axis=1)
        np.maximum(self.u_peak, a, out=self.u_peak)
        np.maximum(self.u_applied_peak, np.minimum(a, self.u_limit), out=self.u_applied_peak)

    def track_currents(self, y: np.ndarray) -> None:
        np.maximum(self.i_peak, np.abs(y[:, _IR:_IL + 1]).max(axis=1), out=self.i_peak)

    def _record(self, k: int, y: np.ndarray, u: np.ndarray) -> None:
        tr = self.trace
        j = tr.n
        if j >= tr.capacity:
            return
        dt = self.dt
        t = k * dt
        tr.t[j] = t
        tr.x[:, j] = y[:, _X]
        tr.y[:, j] = y[:, _Y]
        tr.theta[:, j] = y[:, _TH]
        if self.nodes:
            for r, node in enumerate(self.nodes):
                c = node.ctrl
                delay = node.ref_delay_steps
                tr.xd[r, j], tr.yd[r, j] = c.traj.position((k - delay) * dt if delay else t)
                if node.done_step == k and node.ctrl_step == k:
                    tel = c.tel
                    tr.z[r, j] = tel[TEL_Z]
                    tr.z_ratio[r, j] = tel[TEL_RATIO]
                    tr.fhat[r, j] = tel[TEL_FHAT]
                    self.X[r, j] = tel[TEL_X]
                    tr.beta[r, j] = tel[TEL_BETA]
                    tr.f[r, j] = true_f_scalar(self.plant_params[r], tel[TEL_X5], tel[TEL_X4], tel[TEL_XI1],
                                               tel[TEL_XI2], tel[TEL_XV1], tel[TEL_XV2], tel[TEL_DXV1],
                                               tel[TEL_DXV2], y[r, _V], y[r, _W])
                W = c.W
                tr.w_norm[r, j] = np.sqrt(np.einsum("ij,ij->j", W, W))
        else:
            for r, traj in enumerate(self.trajs):
                tr.xd[r, j], tr.yd[r, j] = traj.position(t)
        tr.u[:, j] = u
        tr.i[:, j] = y[:, _IR:_IL + 1]
        if self.sched is not None:
            busy = self.sched.busy_ns * 1e-9
            window = self.record_every * dt if j else dt
            tr.bus_load[j] = 100.0 * (busy - self.busy_prev) / window
            self.busy_prev = busy
        if self.fault_rec is not None:
            self.fault_rec[j] = self.fault_totals()
        tr.n = j + 1

    # -- results ---------------------------------------------------------------------------
    def fault_series(self) -> dict[str, tuple]:
        """Cumulative fault counters at the samples, for the recording's /extra/<name> entities."""
        if self.fault_rec is None:
            return {}
        n = self.trace.n
        t = self.trace.t[:n]
        return {name: (t, self.fault_rec[:n, i]) for i, name in enumerate(FAULT_SERIES)}

    def orbits(self, duration: float) -> dict:
        """NN inputs X and true f over the last 10 % of the run (offline approximation checks)."""
        tr = self.trace.truncated()
        n = tr.n
        tail = tr.t >= tr.t[-1] - 0.1 * duration if n else np.zeros(0, bool)
        return {"X": self.X[:, :n][:, tail], "f": tr.f[:, tail]}

    def state(self) -> dict:
        tr = self.trace
        n = tr.n
        d = {"n": n, "n_snap": tr.n_snap, **tr.arrays()}
        return {"trace": d, "X": self.X[:, :n].copy(),
                "fault_rec": None if self.fault_rec is None else self.fault_rec[:n].copy(),
                "u_peak": self.u_peak.copy(), "u_applied_peak": self.u_applied_peak.copy(), "i_peak": self.i_peak.copy(), "busy_prev": self.busy_prev}

    def load_state(self, st: dict) -> None:
        d = st["trace"]
        n = int(d["n"])
        self.trace.put(d, n, int(d["n_snap"]))
        self.X[:, :n] = st["X"]
        if (st["fault_rec"] is None) != (self.fault_rec is None):
            raise ValueError("checkpoint and scenario disagree about injected faults")
        if self.fault_rec is not None:
            self.fault_rec[:n] = st["fault_rec"]
        self.u_peak[:] = st["u_peak"]
        self.u_applied_peak[:] = st["u_applied_peak"]
        self.i_peak[:] = st["i_peak"]
        self.busy_prev = float(st["busy_prev"])
