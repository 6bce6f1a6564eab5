"""The controller nodes, compiled: each robot's controller wrapped in bus I/O.

A node sees only what the bus carries. It acts on SYNC(k) plus its own sensor frame of step
k: it runs the controller kernel (`controller.fast.step_kernel`), sends its command frame for
step k and, every `period` steps (staggered by robot), the segment frames of its NN weights
(`bus.compiled.weights`). Weight frames of its graph neighbours are reassembled and verified
(`bus.compiled.weights_rx`, with erasure parity `bus.compiled.fec`); every complete array is
folded into the consensus term.

One implementation for both clocks: the lockstep chunk calls `node_handle` for every frame
routed to a node and every sensor deadline; a real-time controller process calls it through
`cosim.step.nodeview.ControllerNode` on the frames python-can delivers. What a node sends is
appended to the `out` frame buffer (the caller puts it on the bus, in order); a sensor
deadline it wants is left in its `iv[I_TMR_*]` (the caller arms a timer).

Every node's state is stacked in a few arrays with the robot first (`Nodes`, `Ctls`,
`Senders`, `Receivers`): the compiled code takes a fixed number of arrays whatever the
number of robots, and each helper takes only the arrays it works on.

Surviving faults (the behaviour of the former Python node, rule for rule):

* **Lost sensor frame**: SYNC(k) arms a deadline `sensor_wait_ns` later. If the sensor frame
  of step k has not come by then, the node runs the controller on its last measurement if
  that is at most `sensor_hold_steps` steps old, else it commands 0 V (counted, an event, the
  heartbeat state "fault") until a measurement comes again.
* **Implausible steps**: a sensor frame is used only if its step is newer than the last one
  and either equals the last SYNC's step or is at most `sensor_hold_steps + 2` past the last
  measurement. A SYNC arms a deadline only for the next few steps.
* **A gap** (the controller was not stepped for more than max(1, `sensor_hold_steps`) steps):
  the velocity-difference filter restarts from the new measurement, after a long outage the
  next weight exchange is a key-frame, and with re-entry "retime" the reference is delayed
  so that the stopped robot starts inside its barriers (`cosim.step.reentry`); the same
  search is retried every 0.1 s while the robot stands at 0 V after a barrier violation.
* **Neighbours**: arrays are accepted only from graph neighbours, complete, CRC-verified and
  finite; a neighbour without an accepted array for `neighbour_timeout_steps` is dropped from
  the consensus sum and rejoins with its next array.
* **Authenticated frames**: command, heartbeat, SYNC and sensor frames carry a truncated MAC
  (`bus.compiled.secoc`), weight arrays a freshness value and a MAC (`bus.secoc`). A SYNC or
  sensor frame is checked before anything else: a bad MAC is counted (`bad_mac`, the last
  column of `Nodes.rej`) and the frame dropped, so a forged frame changes no state and the
  genuine frame of its step is still taken.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from wmr_cosim.bus.compiled.codec import (SENS_OMEGA, SENS_STEP, SENS_THETA, SENS_V, SENS_X, SENS_Y, decode,
                                          encode_command, encode_heartbeat)
from wmr_cosim.bus.compiled.fec import FT_PARITY, FecState, fec_parity, fec_take, parity_count
from wmr_cosim.bus.compiled.frames import FL_ERR, FL_EXT, FL_RTR, frames_append
from wmr_cosim.bus.compiled.secoc import PDU_COMMAND, PDU_HEARTBEAT, PDU_SENSOR, PDU_SYNC, frame_mac_ok, frame_sign
from wmr_cosim.bus.compiled.weights import (E_OK, L_FMT, L_FRAMES, L_SEQ, L_TRUNCATED, S_FORCE_KEY, SenderConfig,
                                            SenderState, sender_encode)
from wmr_cosim.bus.compiled.weights_rx import PV_PENDING, ReceiverConfig, ReceiverState, receiver_feed
from wmr_cosim.controller.fast import step_kernel

from .nodestate import (REJ_BAD_MAC, NEVER, NB_ROBOT, NB_PRESENT, NB_SEEN, NB_DROPPED, NB_ORDER, I_INDEX, I_SYNC_ID,
                        I_SENSOR_ID, I_CMD_ID, I_HB_ID, I_PERIOD, I_OFFSET, I_HB_PERIOD, I_WAIT_NS, I_HOLD, I_WINDOW,
                        I_MAX_GAP, I_NBR_TIMEOUT, I_RETIME, I_LEARN, I_HAS_SENDER, I_HAS_RX, I_HAS_FEC, I_HAS_ACC,
                        I_AUTH, I_MAC_BYTES, I_STRIDE_01, I_STRIDE_001, I_STEPS_10, I_STEPS_2, I_N_NBR, I_SYNC_STEP,
                        I_MEAS_STEP, I_DONE_STEP, I_CTRL_STEP, I_NBR_CHECK, I_REF_DELAY, I_VIOL_SINCE, I_VIOLATING,
                        I_SENSOR_TIMEOUT, I_CTRL_K, I_ACC_COUNT, I_N_ORDER, I_TMR_PENDING, I_TMR_DELAY, I_TMR_STEP,
                        I_WSENT_N, I_WRECV_N, I_EV_N, N_CMDS, N_WEX, N_WFRAMES, N_WACC, N_VIOL, N_SAT, N_IGNORED,
                        N_HOLDS, N_TIMEOUT_STEPS, N_STALE_SENS, N_IMPL_SENS, N_RESTARTS, N_DROPS, N_REJOINS,
                        N_WENC_ERR, N_PARITY, N_EV_DROPPED, N_WLOG_DROPPED, F_DT, F_U_LIMIT, F_PARITY, F_ACC_T1,
                        F_ACC_T2, F_X, F_Y, F_TH, F_V, F_W, F_UR, F_UL, F_A_SUM, F_ZMAX, EV_NO_SENSOR,
                        EV_RESUME_BARRIER, EV_VIOLATION, EV_SENSOR_BACK, EV_RESTART, EV_RETIME, EV_RETIME_WAIT,
                        EV_WEIGHTS_NOT_SENT, EV_REJOIN, EV_DROP)
from .reentry import retime_search

__all__ = ["node_handle", "node_take", "node_answer", "sends_weights", "sends_heartbeat"]

_JIT = dict(cache=True, nogil=True, _nrt=False)
_INLINE = dict(_JIT, inline="always")
_NOT_DATA = FL_EXT | FL_RTR | FL_ERR


# ------------------------------------------------------------------------------------- helpers

@njit(**_JIT)
def _event(iv, ev, evf, r, k, code, a, b, x, y):
    """One event of node r (kept up to the buffer's rows, else counted as dropped)."""
    i = iv[r, I_EV_N]
    if i >= ev.shape[1]:
        iv[r, N_EV_DROPPED] += 1
        return
    row = ev[r, i]
    row[0] = k
    row[1] = code
    row[2] = a
    row[3] = b
    evf[r, i, 0] = x
    evf[r, i, 1] = y
    iv[r, I_EV_N] = i + 1


@njit(**_JIT)
def _sender(WS, r):
    c = WS.cfg[r]
    cfg = SenderConfig(c[0], c[1], c[2], c[3], c[4], c[5], c[6], WS.cfgf[r, 0], c[8], c[9], c[10], c[11], c[12],
                       c[13], c[14], c[15], c[16], c[17], c[18], c[19], c[20])
    S = SenderState(WS.v[r], WS.mirror[r], WS.recon, WS.absd, WS.idx, WS.hist, WS.stream, WS.head, WS.mac)
    return cfg, S


@njit(**_JIT)
def _receiver(WR, r):
    c = WR.cfg[r]
    cfg = ReceiverConfig(c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11], c[12], c[13],
                         c[14], c[15], c[16], c[17], WR.senders[r], WR.fids[r], WR.id_slot[r])
    R = ReceiverState(WR.pv[r], WR.segs[r], WR.have[r], WR.mirror[r], WR.latest[r], WR.rejects[r], WR.counts[r],
                      WR.cand, WR.head, WR.mac)
    D = FecState(WR.gv[r], WR.dmask[r], WR.dpay[r], WR.pmask[r], WR.ppay[r], WR.fcounts[r], WR.A, WR.B, WR.missing,
                 WR.prow, WR.fout, WR.nout)
    return cfg, R, D


class _Outcomes(NamedTuple):  # bus.compiled.weights_rx.Outcomes over the Receivers' buffer
    n: np.ndarray
    rows: np.ndarray


@njit(**_JIT)
def _recompute_sum(nbr, nbr_a, nbr_W, n_order, S):
    """nbr_sum = sum_j a_ij W_j over present neighbours, in join order; returns a_sum."""
    n = S.shape[0] * S.shape[1]
    s = S.reshape(n)  # flat loops over the C-contiguous rows: vectorized (an inner loop of 2 is not)
    for i in range(n):
        s[i] = 0.0
    a_sum = 0.0
    for o in range(n_order):
        p = nbr[o, NB_ORDER]
        a = nbr_a[p]
        w = nbr_W[p].reshape(n)
        for i in range(n):
            s[i] += a * w[i]
        a_sum += a
    return a_sum


@njit(**_INLINE)
def _take_outcomes(Nd, Ct, WR, r):
    """The receiver's array decisions of this call: into the weight log; accepted arrays into the
    consensus term (the former on_outcome / on_array hooks, in their order)."""
    iv = Nd.iv
    nbr = Nd.nbr[r]
    for i in range(WR.on[0]):
        sender = WR.orows[i, 0]
        code = WR.orows[i, 3]
        step = iv[r, I_SYNC_STEP] if iv[r, I_SYNC_STEP] > iv[r, I_DONE_STEP] else iv[r, I_DONE_STEP]
        j = iv[r, I_WRECV_N]
        logged = j < Nd.wrecv.shape[1]
        if logged:
            w = Nd.wrecv[r, j]
            w[0] = step
            w[1] = sender
            w[2] = WR.orows[i, 1]
            w[3] = WR.orows[i, 2]
            w[4] = code
            iv[r, I_WRECV_N] = j + 1
        else:
            iv[r, N_WLOG_DROPPED] += 1
        if code != 0:
            continue
        p = -1
        for q in range(iv[r, I_N_NBR]):
            if nbr[q, NB_ROBOT] == sender:
                p = q
        if p < 0 or not WR.pv[r, p, PV_PENDING]:
            continue
        WR.pv[r, p, PV_PENDING] = 0
        # Nd.nbr_W[r, p] is a view of the receiver's latest array of slot p (no copy): finite and
        # of the right shape, as the receiver accepts nothing else (the former set_neighbour's checks)
        if not nbr[p, NB_PRESENT]:
            nbr[p, NB_PRESENT] = 1
            nbr[iv[r, I_N_ORDER], NB_ORDER] = p
            iv[r, I_N_ORDER] += 1
        Nd.fv[r, F_A_SUM] = _recompute_sum(nbr, Nd.nbr_a[r], Nd.nbr_W[r], iv[r, I_N_ORDER], Ct.nbr_sum[r])
        # on_array: counted, seen, the neighbour timeout check, a rejoin
        iv[r, N_WACC] += 1
        done = iv[r, I_DONE_STEP]
        nbr[p, NB_SEEN] = done
        T = iv[r, I_NBR_TIMEOUT]
        if T and done + T + 1 < iv[r, I_NBR_CHECK]:
            iv[r, I_NBR_CHECK] = done + T + 1
        if nbr[p, NB_DROPPED]:
            nbr[p, NB_DROPPED] = 0
            iv[r, N_REJOINS] += 1
            _event(iv, Nd.ev, Nd.evf, r, done, EV_REJOIN, sender, 0, 0.0, 0.0)
    WR.on[0] = 0


@njit(**_JIT)
def _check_neighbours(Nd, Ct, r, k):
    iv = Nd.iv
    nbr = Nd.nbr[r]
    T = iv[r, I_NBR_TIMEOUT]
    nxt = NEVER
    o = 0
    while o < iv[r, I_N_ORDER]:  # the present neighbours in join order (the former dict order)
        p = nbr[o, NB_ORDER]
        seen = nbr[p, NB_SEEN] if nbr[p, NB_SEEN] >= 0 else k
        if k - seen > T:
            nbr[p, NB_PRESENT] = 0  # drop: out of the order list and the sum
            n = iv[r, I_N_ORDER]
            for q in range(o, n - 1):
                nbr[q, NB_ORDER] = nbr[q + 1, NB_ORDER]
            iv[r, I_N_ORDER] = n - 1
            Nd.fv[r, F_A_SUM] = _recompute_sum(nbr, Nd.nbr_a[r], Nd.nbr_W[r], n - 1, Ct.nbr_sum[r])
            nbr[p, NB_DROPPED] = 1
            iv[r, N_DROPS] += 1
            _event(iv, Nd.ev, Nd.evf, r, k, EV_DROP, nbr[p, NB_ROBOT], k - seen, 0.0, 0.0)
            continue
        if seen + T + 1 < nxt:
            nxt = seen + T + 1
        o += 1
    iv[r, I_NBR_CHECK] = nxt


@njit(**_JIT)
def _chained(fv, r):
    x, y, th, v, w = fv[r, F_X], fv[r, F_Y], fv[r, F_TH], fv[r, F_V], fv[r, F_W]
    c = math.cos(th)
    s = math.sin(th)
    x3 = x * s - y * c
    return th, x * c + y * s, x3, w, v - x3 * w


@njit(**_JIT)
def _reset_filter(fv, Ct, r):
    _, _, _, xi1, xi2 = _chained(fv, r)
    Ct.xi_prev[r, 0] = xi1
    Ct.xi_prev[r, 1] = xi2
    Ct.varrho[r, 0] = 0.0
    Ct.varrho[r, 1] = 0.0


@njit(**_JIT)
def _retime(Nd, Ct, r, k, gap):
    """Delay the reference so that the (stopped) robot starts as deep inside its barriers as it can."""
    iv = Nd.iv
    x1, x2, x3, xi1, xi2 = _chained(Nd.fv, r)
    now = iv[r, I_REF_DELAY]
    g = gap if gap < iv[r, I_STEPS_10] else iv[r, I_STEPS_10]
    out = Nd.sf
    took = retime_search(Ct.P[r], Ct.traj[r], Ct.ref2, x1, x2, x3, xi1, xi2, k, now, Nd.fv[r, F_DT],
                         iv[r, I_STRIDE_001], g + iv[r, I_STEPS_2], out)
    best_d = np.int64(out[0])
    if took:
        iv[r, I_REF_DELAY] = best_d
        _event(iv, Nd.ev, Nd.evf, r, k, EV_RETIME, best_d, 0, out[1], out[2])
        return True
    if out[2] >= 1.0 and out[1] >= 0.9:
        _event(iv, Nd.ev, Nd.evf, r, k, EV_RETIME_WAIT, 0, 0, 0.0, 0.0)
    return False


@njit(**_INLINE)
def _control(Nd, Ct, WS, r, k):
    """The controller step of step k on the node's measurement: (u_R, u_L), saturated, 0 V at a barrier."""
    iv = Nd.iv
    fv = Nd.fv
    if k - iv[r, I_CTRL_STEP] > iv[r, I_MAX_GAP] + 1 or iv[r, I_SENSOR_TIMEOUT]:  # (rare)
        if iv[r, I_CTRL_STEP] >= 0 and k - iv[r, I_CTRL_STEP] - 1 > iv[r, I_MAX_GAP]:
            # the controller missed steps: restart the filter, a key-frame after a long outage, re-entry
            _reset_filter(fv, Ct, r)
            iv[r, N_RESTARTS] += 1
            gap = k - iv[r, I_CTRL_STEP] - 1
            lim = iv[r, I_NBR_TIMEOUT] if iv[r, I_NBR_TIMEOUT] > iv[r, I_PERIOD] else iv[r, I_PERIOD]
            if iv[r, I_HAS_SENDER] and gap > lim:
                WS.v[r, S_FORCE_KEY] = 1
            _event(iv, Nd.ev, Nd.evf, r, k, EV_RESTART, gap, 0, 0.0, 0.0)
            if iv[r, I_RETIME]:
                _retime(Nd, Ct, r, k, gap)
        if iv[r, I_SENSOR_TIMEOUT] and iv[r, I_MEAS_STEP] == k:
            iv[r, I_SENSOR_TIMEOUT] = 0
            _event(iv, Nd.ev, Nd.evf, r, k, EV_SENSOR_BACK, 0, 0, 0.0, 0.0)
    d = iv[r, I_REF_DELAY]
    t = (k - d) * fv[r, F_DT] if d else k * fv[r, F_DT]
    tel = Ct.tel[r]
    status = step_kernel(t, fv[r, F_X], fv[r, F_Y], fv[r, F_TH], fv[r, F_V], fv[r, F_W], Ct.traj[r], Ct.ref[r],
                         Ct.P[r], Ct.W[r], Ct.nbr_sum[r], fv[r, F_A_SUM], Ct.beta[r], Ct.xi_prev[r], Ct.varrho[r],
                         iv[r, I_CTRL_K], iv[r, I_LEARN] != 0, Ct.axes, Ct.axes_n, Ct.gbuf[r], tel)
    zm = F_ZMAX
    if status:
        iv[r, N_VIOL] += 1
        if not iv[r, I_VIOLATING]:
            _event(iv, Nd.ev, Nd.evf, r, k, EV_VIOLATION, status, 0, t, 0.0)
            iv[r, I_VIOL_SINCE] = k
        iv[r, I_VIOLATING] = 1
        if iv[r, I_RETIME]:
            stride = iv[r, I_STRIDE_01]
            if (k - iv[r, I_VIOL_SINCE]) % stride == stride - 1 and _retime(Nd, Ct, r, k, k - iv[r, I_VIOL_SINCE]):
                _reset_filter(fv, Ct, r)
        uR = 0.0
        uL = 0.0
        for i in range(4):  # fmax: NaN (not computed) keeps the other maximum
            v = tel[4 + i]
            z = fv[r, zm + i]
            if v == v and (v > z or z != z):
                fv[r, zm + i] = v
    else:
        iv[r, I_CTRL_K] += 1
        if iv[r, I_VIOLATING]:
            iv[r, I_VIOLATING] = 0
            _event(iv, Nd.ev, Nd.evf, r, k, EV_RESUME_BARRIER, 0, 0, 0.0, 0.0)
        for i in range(4):  # maximum: NaN propagates
            v = tel[4 + i]
            if v > fv[r, zm + i] or v != v:
                fv[r, zm + i] = v
        uR = tel[10]
        uL = tel[11]
    iv[r, I_CTRL_STEP] = k
    if not (math.isfinite(uR) and math.isfinite(uL)):
        uR = 0.0
        uL = 0.0
    lim = fv[r, F_U_LIMIT]
    if abs(uR) > lim or abs(uL) > lim:
        iv[r, N_SAT] += 1
        uR = min(max(uR, -lim), lim)
        uL = min(max(uL, -lim), lim)
    return uR, uL


@njit(**_INLINE)
def sends_weights(iv, r, k):
    """Node r sends its weights at step k (every `period` steps, staggered by robot)."""
    return iv[r, I_HAS_SENDER] != 0 and iv[r, I_PERIOD] > 0 and k % iv[r, I_PERIOD] == iv[r, I_OFFSET]


@njit(**_INLINE)
def sends_heartbeat(iv, r, k):
    hb = iv[r, I_HB_PERIOD]
    return hb > 0 and k % hb == iv[r, I_OFFSET] % hb


@njit(**_INLINE)
def _act(Nd, Ct, WS, KW, KC, OUT, L, r, k, uR, uL):
    """Send the command of step k and do the step's periodic work (weights, heartbeat, timeouts)."""
    iv = Nd.iv
    fv = Nd.fv
    fv[r, F_UR] = uR
    fv[r, F_UL] = uL
    buf = Nd.sb
    flags = L.scal[10]
    rob = iv[r, I_INDEX]  # the robot (row r of the arrays is this process's r-th node)
    n = encode_command(L, rob, k, uR, uL, buf)
    if n > 0:
        if iv[r, I_AUTH]:  # MAC over ID (2 bytes LE) + the 8-byte PDU, truncated, zero-padded (bus.secoc)
            n = frame_sign(KC, iv[r, I_CMD_ID], buf, PDU_COMMAND, n, iv[r, I_MAC_BYTES], buf[64:])
        frames_append(OUT, iv[r, I_CMD_ID], flags, n, buf, rob, 0, 0)
        iv[r, N_CMDS] += 1
    t = k * fv[r, F_DT]
    if iv[r, I_HAS_ACC] and fv[r, F_ACC_T1] <= t <= fv[r, F_ACC_T2]:
        # one flat loop over the C-contiguous rows: LLVM vectorizes it (a loop over (2160, 2) with
        # its inner loop of 2 ran as 2160 scalar iterations: about 10 us of every step in the
        # window, 1 us a step over a run; docs/benchmarks.md, "Vectorized loops")
        A = Ct.acc_sum[r].reshape(Ct.acc_sum.shape[1] * Ct.acc_sum.shape[2])
        W = Ct.W[r].reshape(Ct.W.shape[1] * Ct.W.shape[2])
        for i in range(A.shape[0]):
            A[i] += W[i]
        iv[r, I_ACC_COUNT] += 1
    if k >= iv[r, I_NBR_CHECK]:
        _check_neighbours(Nd, Ct, r, k)
    if sends_weights(iv, r, k):
        n0 = OUT.n[0]
        cfg, S = _sender(WS, r)
        status = sender_encode(S, cfg, Ct.W[r], OUT, 0, KW)
        if status != E_OK:
            iv[r, N_WENC_ERR] += 1
            if iv[r, N_WENC_ERR] == 1:
                _event(iv, Nd.ev, Nd.evf, r, k, EV_WEIGHTS_NOT_SENT, status, 0, 0.0, 0.0)
        else:
            nd = OUT.n[0] - n0
            npar = 0
            if nd > 0 and fv[r, F_PARITY] > 0:
                npar = parity_count(nd, fv[r, F_PARITY])
                if npar > 0 and fec_parity(OUT, n0, nd, npar, cfg) < 0:
                    npar = 0
                iv[r, N_PARITY] += npar
            total = nd + npar
            if total:
                iv[r, N_WEX] += 1
                iv[r, N_WFRAMES] += total
                v = WS.v[r]
                j = iv[r, I_WSENT_N]
                if j < Nd.wsent.shape[1]:
                    w = Nd.wsent[r, j]
                    w[0] = k
                    w[1] = v[L_SEQ]
                    w[2] = v[L_FMT]
                    w[3] = total
                    w[4] = total - v[L_FRAMES]
                    w[5] = v[L_TRUNCATED]
                    iv[r, I_WSENT_N] = j + 1
                else:
                    iv[r, N_WLOG_DROPPED] += 1
    if sends_heartbeat(iv, r, k):
        rej = 0
        for i in range(Nd.rej.shape[1]):
            rej += Nd.rej[r, i]
        state = 3 if (iv[r, I_VIOLATING] or iv[r, I_SENSOR_TIMEOUT]) else 2  # HB_STATES fault / running
        n = encode_heartbeat(L, rob, k, state, rej if rej < 0xFFFF else 0xFFFF, buf)
        if n > 0 and iv[r, I_AUTH]:
            n = frame_sign(KC, iv[r, I_HB_ID], buf, PDU_HEARTBEAT, n, iv[r, I_MAC_BYTES], buf[64:])
        if n > 0:
            frames_append(OUT, iv[r, I_HB_ID], flags, n, buf, rob, 0, 0)


@njit(**_INLINE)
def _weights_in(Nd, Ct, WR, KW, r, p, dlen, data):
    """A neighbour's weight frame into the node's receiver (through its erasure decoder)."""
    cfg, R, D = _receiver(WR, r)
    O = _Outcomes(WR.on, WR.orows)
    if Nd.iv[r, I_HAS_FEC]:  # the erasure decoder in front of the receiver (bus.fec.ErasureDecoder's order)
        if fec_take(D, cfg, p, data, dlen) != FT_PARITY:
            receiver_feed(R, cfg, p, data, dlen, O, KW)
        for i in range(D.nout[0]):
            receiver_feed(R, cfg, p, D.out[i], cfg.length, O, KW)
    else:
        receiver_feed(R, cfg, p, data, dlen, O, KW)
    _take_outcomes(Nd, Ct, WR, r)


# ------------------------------------------------------------------------------------- the entry

@njit(**_INLINE)  # (Python's entry for real time)
def node_handle(Nd, Ct, WS, WR, KW, KC, OUT, L, r, timer_step, fid, flags, dlen, data):
    """Node r takes one frame (timer_step < 0) or the sensor deadline of step `timer_step`."""
    k, zero = node_take(Nd, Ct, WR, KW, KC, L, r, timer_step, fid, flags, dlen, data)
    if k >= 0:
        node_answer(Nd, Ct, WS, KW, KC, OUT, L, r, k, zero)


@njit(**_INLINE)
def node_answer(Nd, Ct, WS, KW, KC, OUT, L, r, k, zero):
    """Node r answers step k (`node_take`): its controller step (0 V if `zero`: no measurement),
    its command and the step's periodic work. Reads and writes only row r of the node arrays and
    Nd's scratch (si, sf, sb), Ct.ref2 and KC's context: a second thread with its own scratch can
    run it for one node while the step goes on (cosim.step.parallel)."""
    uR = 0.0
    uL = 0.0
    if not zero:
        uR, uL = _control(Nd, Ct, WS, r, k)
    _act(Nd, Ct, WS, KW, KC, OUT, L, r, k, uR, uL)


@njit(**_INLINE)  # one call site in the lockstep step
def node_take(Nd, Ct, WR, KW, KC, L, r, timer_step, fid, flags, dlen, data):
    """Node r takes one frame (timer_step < 0) or the sensor deadline of step `timer_step`: the
    step it answers now (its `done` step from here on) and whether without a measurement (0 V),
    or (-1, False)."""
    iv = Nd.iv
    k = -1  # the step the node answers now (-1: none)
    zero = False  # answer it with 0 V without a controller step (no measurement)
    if timer_step >= 0:
        s = timer_step
        if iv[r, I_DONE_STEP] >= s or iv[r, I_SYNC_STEP] != s:
            return -1, False  # answered already, or a newer SYNC superseded it
        age = s - iv[r, I_MEAS_STEP]
        if iv[r, I_MEAS_STEP] >= 0 and age <= iv[r, I_HOLD]:
            iv[r, N_HOLDS] += 1
        else:
            iv[r, N_TIMEOUT_STEPS] += 1
            if not iv[r, I_SENSOR_TIMEOUT]:
                iv[r, I_SENSOR_TIMEOUT] = 1
                _event(iv, Nd.ev, Nd.evf, r, s, EV_NO_SENSOR, age, 0, 0.0, 0.0)
            zero = True
        k = s
    elif fid == iv[r, I_SYNC_ID]:
        code = decode(L, fid, flags, dlen, data, Nd.si, Nd.sf)
        if code != 0:
            Nd.rej[r, code - 1] += 1
            return -1, False
        if iv[r, I_AUTH] and not frame_mac_ok(KC, fid, data, PDU_SYNC, dlen, iv[r, I_MAC_BYTES], Nd.sb):
            Nd.rej[r, REJ_BAD_MAC] += 1  # forged: dropped before it counts for anything
            return -1, False
        s = Nd.si[0]
        iv[r, I_SYNC_STEP] = s
        if s > iv[r, I_DONE_STEP]:
            if iv[r, I_MEAS_STEP] == s:  # the sensor frame came first
                k = s
            elif s - iv[r, I_DONE_STEP] <= iv[r, I_WINDOW]:
                iv[r, I_TMR_PENDING] = 1
                iv[r, I_TMR_DELAY] = iv[r, I_WAIT_NS]
                iv[r, I_TMR_STEP] = s
    elif fid == iv[r, I_SENSOR_ID]:
        code = decode(L, fid, flags, dlen, data, Nd.si, Nd.sf)
        if code != 0:
            Nd.rej[r, code - 1] += 1
            return -1, False
        if iv[r, I_AUTH] and not frame_mac_ok(KC, fid, data, PDU_SENSOR, dlen, iv[r, I_MAC_BYTES], Nd.sb):
            Nd.rej[r, REJ_BAD_MAC] += 1  # forged: the genuine frame of its step is still taken
            return -1, False
        s = Nd.si[SENS_STEP]
        if s <= iv[r, I_MEAS_STEP]:
            iv[r, N_STALE_SENS] += 1
            return -1, False
        if s != iv[r, I_SYNC_STEP] and s - iv[r, I_MEAS_STEP] > iv[r, I_WINDOW]:
            iv[r, N_IMPL_SENS] += 1
            return -1, False
        fv = Nd.fv
        fv[r, F_X] = Nd.sf[SENS_X]
        fv[r, F_Y] = Nd.sf[SENS_Y]
        fv[r, F_TH] = Nd.sf[SENS_THETA]
        fv[r, F_V] = Nd.sf[SENS_V]
        fv[r, F_W] = Nd.sf[SENS_OMEGA]
        iv[r, I_MEAS_STEP] = s
        if s > iv[r, I_DONE_STEP]:
            if s > iv[r, I_SYNC_STEP]:  # SYNC(s) lost or late: the sensor frame carries the step
                iv[r, I_SYNC_STEP] = s
            k = s
    else:
        p = Nd.slot[r, fid] if 0 <= fid < 2048 else -1
        if p >= 0:
            if iv[r, I_HAS_RX] and not (flags & _NOT_DATA):  # extended, remote, error frames: not weights
                _weights_in(Nd, Ct, WR, KW, r, p, dlen, data)
            return -1, False
        m = L.id_msg[fid] if 0 <= fid < 2048 else -1
        if m < 0:
            Nd.rej[r, 0] += 1  # unknown_id
        else:
            iv[r, N_IGNORED] += 1
        return -1, False
    if k >= 0:
        iv[r, I_DONE_STEP] = k
    return k, zero
