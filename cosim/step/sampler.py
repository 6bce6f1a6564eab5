"""The sampler's rows, compiled: what `records.sampler.Sampler` records every `record_every` steps.

The trace (`records.trace.Trace`) is written in place: the arrays of `SamplerRows` are the
trace's own. What one sample holds (the rules of `records.sampler`, docstring there):

* pose of every robot (the FMU outputs), its reference point (delayed by the node's re-entry
  delay), the voltages applied, the currents;
* with controller nodes in this process: z, |z|/l_e, f^, beta^, the NN input X, the true f
  (`true_f`, the evaluation oracle from the plant's parameters), at a step whose controller
  step is this step; the weight norms every sample; a snapshot of all weights every
  `snap_every` steps;
* the bus load of the window since the last sample;
* per record window and frame kind: the frame rate, latency p50/p90/max, arbitration delay
  p90/max (from the bus model's observation rows since the last sample), the backlog;
  every NN-weight array as an exchange (sender, seq, frames, first segment queued, last
  delivered);
* the peaks of the commanded and applied voltages and of the currents, every step.

Percentiles are nearest-rank on the sorted window (p90 = the ceil(0.9 n)-th), as before.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from wmr_cosim.controller.fast import _curve_ref, column_norms

from .nodestate import I_CTRL_STEP, I_DONE_STEP, I_REF_DELAY

__all__ = ["SamplerRows", "sample_step", "track_voltages", "track_currents", "true_f", "PLANT_COLS"]

# the plant parameters true_f needs (SamplerRows.plant columns)
PLANT_COLS = ("n_g", "k_tau", "r_a", "m", "J", "R", "r", "k_b", "b_v", "f_v", "b_w", "f_w")
_NG, _KT, _RA, _M, _J, _R, _r, _KB, _BV, _FV, _BW, _FW = range(12)
# SamplerRows.iv
(S_RECORD_EVERY, S_SNAP_EVERY, S_N, S_NSNAP, S_OBS_MARK, S_NODES, S_EXCH_N, S_WEIGHT_KIND, S_BUS, S_NWIRES,
 S_EXCH_LOST) = range(11)
N_SIV = 11
# BusSeries.STATS
ST_RATE, ST_P50, ST_P90, ST_MAX, ST_ARB90, ST_ARBMAX = range(6)


class SamplerRows(NamedTuple):
    iv: np.ndarray  # int64[N_SIV]
    fv: np.ndarray  # float64[2]: dt, busy at the last sample [s]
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
    X: np.ndarray  # (R, n_rec, 6)
    u_peak: np.ndarray
    u_applied_peak: np.ndarray
    u_limit: np.ndarray  # inf where the plant has no supply limit
    i_peak: np.ndarray
    plant: np.ndarray  # float64[R, len(PLANT_COLS)]
    trajs: np.ndarray  # float64[R, T_SIZE]: every robot's reference (controller.fast.trajectory_vector)
    ref: np.ndarray  # float64[REF_SIZE] scratch
    stats: np.ndarray  # float32[n_rec, K, 6]: BusSeries.stats
    backlog: np.ndarray  # float32[n_rec]
    lat: np.ndarray  # int64[K, cap]: the window's latencies per kind (scratch)
    arb: np.ndarray  # int64[K, cap]
    kcnt: np.ndarray  # int64[K] scratch: the window's frames per kind
    w_first: np.ndarray  # int64[32]: queued time of each sender's current array's first segment, -1 none
    exch: np.ndarray  # int64[cap, 5]: sender, seq, frames, first queued, last delivered [ns]
    fault_rec: np.ndarray  # float64[n_rec, n_series] (0 columns without injected faults)


@njit(cache=True, nogil=True, _nrt=False)
def true_f(P, r, x3, dx3, xi1, xi2, xv1, xv2, dxv1, dxv2, v, omega, out):
    """`controller.oracle.true_f_scalar`, operation for operation."""
    ku1 = P[r, _NG] * P[r, _KT] / P[r, _RA]
    m = P[r, _M]
    J = P[r, _J]
    R = P[r, _R]
    rr = P[r, _r]
    c = 2.0 * P[r, _NG] * P[r, _KB] / (rr * rr)
    sv = 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)
    sw = 1.0 if omega > 0 else (-1.0 if omega < 0 else 0.0)
    Fv = (P[r, _BV] * v + P[r, _FV] * sv) / ku1
    Fw = (P[r, _BW] * omega + P[r, _FW] * sw) / ku1
    out[0] = (((m * x3 * x3 + J) * dxv1 + m * x3 * dxv2 + m * x3 * dx3 * xv1) / ku1
              + c * ((x3 * x3 + R * R) * xi1 + x3 * xi2) + x3 * Fv + Fw)
    out[1] = (m * x3 * dxv1 + m * dxv2 + m * dx3 * xv1) / ku1 + c * (x3 * xi1 + xi2) + Fv


@njit(cache=True, nogil=True, _nrt=False)
def _nmax(a, b):
    """numpy's maximum: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@njit(cache=True, nogil=True, _nrt=False)
def _nmin(a, b):
    if a != a or b != b:
        return math.nan
    return a if a <= b else b


@njit(cache=True, nogil=True, _nrt=False)
def track_voltages(S, u):
    """Every step before doStep: the peaks of |u|, commanded and within each plant's supply limit."""
    for r in range(u.shape[0]):
        m = _nmax(abs(u[r, 0]), abs(u[r, 1]))
        S.u_peak[r] = _nmax(S.u_peak[r], m)
        S.u_applied_peak[r] = _nmax(S.u_applied_peak[r], _nmin(m, S.u_limit[r]))


@njit(cache=True, nogil=True, _nrt=False)
def track_currents(S, y):
    """Every step after doStep: the peak of |i_R|, |i_L|."""
    for r in range(y.shape[0]):
        S.i_peak[r] = _nmax(S.i_peak[r], _nmax(abs(y[r, 7]), abs(y[r, 8])))


@njit(cache=True, nogil=True, _nrt=False)
def _sort(a, n):
    """Insertion sort of a[:n] (the window's few latencies per kind; a few hundred at most)."""
    for i in range(1, n):
        v = a[i]
        j = i - 1
        while j >= 0 and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v


@njit(cache=True, nogil=True, _nrt=False, inline='always')
def _bus_window(S, obs, n_obs, j, window):
    """BusSeries.close_window: the rows [mark, n_obs) of the bus model's observations."""
    K = S.stats.shape[1]
    cnt = S.kcnt
    cnt[:] = 0
    wk = S.iv[S_WEIGHT_KIND]
    cap = S.lat.shape[1]
    for o in range(S.iv[S_OBS_MARK], n_obs):
        kind = obs[o, 0]
        t_enq = obs[o, 4]
        t_start = obs[o, 5]
        t_done = obs[o, 6]
        c = cnt[kind]
        if c < cap:
            S.lat[kind, c] = t_done - t_enq
            S.arb[kind, c] = t_start - t_enq
        cnt[kind] = c + 1
        if kind == wk and obs[o, 8] >= 5:  # OB_DLEN
            h = obs[o, 7] & 0xFFFFFFFFFF  # seq:16 | index:12 | count:12 (bus.weights)
            index = (h >> 16) & 0xFFF
            count = (h >> 28) & 0xFFF
            sender = obs[o, 1] & 0x1F
            if index == 0 or S.w_first[sender] < 0:
                S.w_first[sender] = t_enq
            if index == count - 1:
                e = S.iv[S_EXCH_N]
                if e < S.exch.shape[0]:
                    S.exch[e, 0] = sender
                    S.exch[e, 1] = h & 0xFFFF
                    S.exch[e, 2] = count
                    S.exch[e, 3] = S.w_first[sender]
                    S.exch[e, 4] = t_done
                    S.iv[S_EXCH_N] = e + 1
                else:
                    S.iv[S_EXCH_LOST] += 1
                S.w_first[sender] = -1
    S.iv[S_OBS_MARK] = n_obs
    row = S.stats[j]
    for kind in range(K):
        n = cnt[kind]
        if n == 0:
            row[kind, 0] = np.float32(0.0)
            continue
        if n > cap:
            n = cap  # (sized so that this never happens: every frame of a window fits)
        _sort(S.lat[kind], n)
        _sort(S.arb[kind], n)
        p90 = -(-9 * n // 10) - 1
        if p90 > n - 1:
            p90 = n - 1
        row[kind, ST_RATE] = np.float32(n / window)
        row[kind, ST_P50] = np.float32(S.lat[kind, (n - 1) // 2])
        row[kind, ST_P90] = np.float32(S.lat[kind, p90])
        row[kind, ST_MAX] = np.float32(S.lat[kind, n - 1])
        row[kind, ST_ARB90] = np.float32(S.arb[kind, p90])
        row[kind, ST_ARBMAX] = np.float32(S.arb[kind, n - 1])


@njit(cache=True, nogil=True, _nrt=False, inline='always')
def sample_step(S, k, y, u, Ct, niv, n_nodes, busy_ns, obs, n_obs, pending, fault_totals):
    """`Sampler.sample(k, y, u)`: a trace row at every record step, a W snapshot every snap step.

    `Ct` and `niv` are the compiled nodes' controller arrays and scalars (`cosim.step.node`;
    n_nodes = 0 without them), `busy_ns` the bus model's busy time so far, `obs[:n_obs]` its
    observation rows, `pending` its queued frames, `fault_totals` the cumulative fault counters
    (FAULT_SERIES order)."""
    dt = S.fv[0]
    if k % S.iv[S_RECORD_EVERY] == 0:
        j = S.iv[S_N]
        if j < S.t.shape[0]:
            t = k * dt
            S.t[j] = t
            R = y.shape[0]
            for r in range(R):
                S.x[r, j] = y[r, 0]
                S.y[r, j] = y[r, 1]
                S.theta[r, j] = y[r, 2]
            if n_nodes:
                for r in range(n_nodes):
                    d = niv[r, I_REF_DELAY]
                    _curve_ref(S.trajs[r], (k - d) * dt if d else t, S.ref)
                    S.xd[r, j] = S.ref[8]
                    S.yd[r, j] = S.ref[9]
                    if niv[r, I_DONE_STEP] == k and niv[r, I_CTRL_STEP] == k:
                        tel = Ct.tel[r]
                        for q in range(4):
                            S.z[r, j, q] = tel[q]
                            S.z_ratio[r, j, q] = tel[4 + q]
                        S.fhat[r, j, 0] = tel[8]
                        S.fhat[r, j, 1] = tel[9]
                        for q in range(6):
                            S.X[r, j, q] = tel[12 + q]
                        S.beta[r, j, 0] = tel[26]
                        S.beta[r, j, 1] = tel[27]
                        true_f(S.plant, r, tel[17], tel[16], tel[22], tel[23], tel[18], tel[19], tel[20], tel[21],
                               y[r, 3], y[r, 4], S.ref[10:12])
                        S.f[r, j, 0] = S.ref[10]
                        S.f[r, j, 1] = S.ref[11]
                    S.w_norm[r, j, 0], S.w_norm[r, j, 1] = column_norms(Ct.W[r])
            for r in range(R):
                S.u[r, j, 0] = u[r, 0]
                S.u[r, j, 1] = u[r, 1]
                S.i[r, j, 0] = y[r, 7]
                S.i[r, j, 1] = y[r, 8]
            if S.iv[S_BUS]:
                busy = busy_ns * 1e-9
                window = S.iv[S_RECORD_EVERY] * dt if j else dt
                S.bus_load[j] = 100.0 * (busy - S.fv[1]) / window
                S.fv[1] = busy
                _bus_window(S, obs, n_obs, j, window)
                S.backlog[j] = np.float32(pending)
            for q in range(S.fault_rec.shape[1]):
                S.fault_rec[j, q] = fault_totals[q]
            S.iv[S_N] = j + 1
    se = S.iv[S_SNAP_EVERY]
    if se and n_nodes and k % se == 0:
        m = S.iv[S_NSNAP]
        if m < S.w_snap_t.shape[0]:
            S.w_snap_t[m] = k * dt
            for r in range(n_nodes):
                W = Ct.W[r]
                for i in range(W.shape[0]):
                    S.w_snap[r, m, i, 0] = np.float32(W[i, 0])
                    S.w_snap[r, m, i, 1] = np.float32(W[i, 1])
            S.iv[S_NSNAP] = m + 1
