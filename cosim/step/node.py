"""The controller node, compiled: one robot's controller wrapped in bus I/O.

A node sees only what the bus carries. It acts on SYNC(k) plus its own sensor frame of step
k: it runs the controller kernel (`controller.fast.step_kernel`), sends its command frame for
step k and, every `period` steps (staggered by robot), the segment frames of its NN weights
(`bus.compiled.weights`). Weight frames of its graph neighbours are reassembled and verified
(`bus.compiled.weights_rx`, with erasure parity `bus.compiled.fec`); every complete array is
folded into the consensus term.

One implementation for both clocks: the lockstep chunk calls `node_on_frame` and
`node_on_timer` on the frames of its bus model; a real-time controller process calls them
through `cosim.step.nodeview.ControllerNode` on the frames python-can delivers. Frames the
node sends are appended to `Node.out` (the caller puts them on the bus, in order); a sensor
deadline is requested in `st.iv[I_TMR_*]` (the caller arms a timer).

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
* **Authenticated frames**: command frames carry a truncated MAC; weight arrays a freshness
  value and a MAC (`bus.secoc`).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from wmr_cosim.bus.compiled.codec import (K_WEIGHT, M_KIND, SENS_OMEGA, SENS_STEP, SENS_THETA, SENS_V, SENS_X,
                                          SENS_Y, decode, encode_command, encode_heartbeat)
from wmr_cosim.bus.compiled.fec import fec_feed, fec_parity, parity_count
from wmr_cosim.bus.compiled.frames import FL_ERR, FL_EXT, FL_RTR, frames_append
from wmr_cosim.bus.compiled.sha256 import hmac_sha256
from wmr_cosim.bus.compiled.weights import (E_OK, L_FRAMES, L_FMT, L_SEQ, L_TRUNCATED, sender_encode,
                                            sender_force_keyframe)
from wmr_cosim.bus.compiled.weights_rx import FEED_ACCEPTED, PV_PENDING, receiver_feed
from wmr_cosim.controller.fast import step_kernel

from .events import ev_add
from .reentry import retime_search

__all__ = ["Node", "NodeState", "node_on_frame", "node_on_timer", "COUNT_KEYS", "NODE_EVENTS"]

COUNT_KEYS = ("commands_sent", "weight_exchanges", "weight_frames_sent", "weight_arrays_accepted",
              "barrier_violations", "saturated_commands", "ignored_frames",
              # fault handling
              "sensor_holds", "sensor_timeout_steps", "stale_sensor_frames", "implausible_sensor_frames",
              "filter_restarts", "neighbour_drops", "neighbour_rejoins", "weight_arrays_refused",
              "weight_encode_errors", "parity_frames_sent", "events_dropped", "weight_log_dropped")
(N_CMDS, N_WEX, N_WFRAMES, N_WACC, N_VIOL, N_SAT, N_IGNORED, N_HOLDS, N_TIMEOUT_STEPS, N_STALE_SENS,
 N_IMPL_SENS, N_RESTARTS, N_DROPS, N_REJOINS, N_WREFUSED, N_WENC_ERR, N_PARITY, N_EV_DROPPED,
 N_WLOG_DROPPED) = range(19)

# int64 scalars of NodeState.iv: configuration first, then the state
(I_INDEX, I_SYNC_ID, I_SENSOR_ID, I_PERIOD, I_OFFSET, I_HB_PERIOD, I_WAIT_NS, I_HOLD, I_WINDOW, I_MAX_GAP,
 I_NBR_TIMEOUT, I_RETIME, I_LEARN, I_HAS_SENDER, I_HAS_RX, I_HAS_FEC, I_HAS_ACC, I_AUTH, I_MAC_BYTES, I_STRIDE_01,
 I_STRIDE_001, I_STEPS_10, I_STEPS_2, I_N_NBR,
 # state
 I_SYNC_STEP, I_MEAS_STEP, I_DONE_STEP, I_CTRL_STEP, I_NBR_CHECK, I_REF_DELAY, I_VIOL_SINCE, I_VIOLATING,
 I_SENSOR_TIMEOUT, I_CTRL_K, I_ACC_COUNT, I_N_ORDER, I_TMR_PENDING, I_TMR_DELAY, I_TMR_STEP, I_WSENT_N,
 I_WRECV_N, I_OUT_SEQ) = range(42)
N_IV = 42
# float64 scalars of NodeState.fv
(F_DT, F_U_LIMIT, F_PARITY, F_ACC_T1, F_ACC_T2, F_X, F_Y, F_TH, F_V, F_W, F_UR, F_UL, F_A_SUM) = range(13)
N_FV = 13
NEVER = 2**62
_NOT_DATA = FL_EXT | FL_RTR | FL_ERR

# node event codes (texts: NODE_EVENTS)
(EV_NO_SENSOR, EV_RESUME_BARRIER, EV_VIOLATION, EV_SENSOR_BACK, EV_RESTART, EV_RETIME, EV_RETIME_WAIT,
 EV_WEIGHTS_NOT_SENT, EV_REJOIN, EV_DROP) = range(1, 11)
# outcome codes beyond the receiver's (its OUTCOMES): refused by the controller
OUT_REFUSED = 100
MAX_WEIGHT_LOG = 100_000


class NodeState(NamedTuple):
    iv: np.ndarray  # int64[N_IV]
    fv: np.ndarray  # float64[N_FV]
    counts: np.ndarray  # int64[len(COUNT_KEYS)]
    z_max: np.ndarray  # float64[4]: max |z|/l_e over every controller step
    rejects: np.ndarray  # int64[len(REJECT_REASONS)]: the node's catalog rejects
    nbr_robot: np.ndarray  # int64[P]: neighbour robots, in receiver slot order
    nbr_a: np.ndarray  # float64[P]: a_ij
    nbr_present: np.ndarray  # uint8[P]: in the consensus sum (an array accepted and not dropped)
    nbr_order: np.ndarray  # int64[P]: slots in the order they joined the sum (first iv[I_N_ORDER])
    nbr_seen: np.ndarray  # int64[P]: step of the last accepted array, -1 none
    nbr_dropped: np.ndarray  # uint8[P]
    nbr_W: np.ndarray  # float64[P, N, 2]: the latest accepted array of each neighbour
    slot_of_fid: np.ndarray  # int16[2048]: WSEG ID of a neighbour -> its slot, else -1
    raw: np.ndarray  # int64[16] decode scratch
    val: np.ndarray  # float64[16]
    buf: np.ndarray  # uint8[128] encode / MAC scratch
    rt: np.ndarray  # float64[4] re-entry search result
    wsent: np.ndarray  # int64[cap, 6]: step, seq, format code, frames incl. parity, parity frames, truncated
    wrecv: np.ndarray  # int64[cap, 5]: step, sender, seq, frames, outcome code (OUTCOMES, OUT_REFUSED)


class Ctl(NamedTuple):
    """The controller kernel's arrays (controller.fast.Kernel), shared with the AdaptiveController."""
    W: np.ndarray
    nbr_sum: np.ndarray
    beta: np.ndarray
    xi_prev: np.ndarray
    varrho: np.ndarray
    tel: np.ndarray
    traj: np.ndarray
    ref: np.ndarray
    ref2: np.ndarray  # scratch of the re-entry search
    P: np.ndarray
    axes: np.ndarray
    axes_n: np.ndarray
    gbuf: np.ndarray
    acc_sum: np.ndarray  # (N, 2): the knowledge window's sum of W


class Node(NamedTuple):
    st: NodeState
    ctl: Ctl
    wcfg: tuple  # bus.compiled.weights.SenderConfig
    ws: tuple  # SenderState
    rcfg: tuple  # ReceiverConfig
    wr: tuple  # ReceiverState
    fec: tuple  # FecState
    outc: tuple  # Outcomes of the receiver (drained by the node itself)
    kw: tuple  # HMAC context of the weight key (SecOC) or a dummy
    kc: tuple  # HMAC context of the command key (SecOC) or a dummy
    ev: tuple  # Events
    out: tuple  # Frames: what the node sends, in order


# ------------------------------------------------------------------------------------ sending

@njit(cache=True, nogil=True)
def _send(N, L, fid, dlen, data):
    """Append one frame to the node's out buffer (the catalog's flags, origin = the robot)."""
    st = N.st
    frames_append(N.out, fid, L.scal[10], dlen, data, st.iv[I_INDEX], 0, 0)


@njit(cache=True, nogil=True)
def _event(N, k, code, a, b, x, y):
    E = N.ev
    if E.n[0] >= E.rows.shape[0]:
        N.st.counts[N_EV_DROPPED] += 1
        return
    ev_add(E, k, code, a, b, 0, 0, x, y, 0.0)


# ------------------------------------------------------------------------------------ receive

@njit(cache=True, nogil=True)
def node_on_frame(N, L, fid, flags, dlen, data):
    """Handle one frame routed to this node (its SYNC, its sensor frame, a neighbour's weights)."""
    st = N.st
    iv = st.iv
    if fid == iv[I_SYNC_ID]:
        code = decode(L, fid, flags, dlen, data, st.raw, st.val)
        if code != 0:
            st.rejects[code - 1] += 1
            return
        k = st.raw[0]
        iv[I_SYNC_STEP] = k
        if k > iv[I_DONE_STEP]:
            if iv[I_MEAS_STEP] == k:  # the sensor frame came first
                _compute(N, L, k)
            elif k - iv[I_DONE_STEP] <= iv[I_WINDOW]:
                iv[I_TMR_PENDING] = 1
                iv[I_TMR_DELAY] = iv[I_WAIT_NS]
                iv[I_TMR_STEP] = k
        return
    if fid == iv[I_SENSOR_ID]:
        code = decode(L, fid, flags, dlen, data, st.raw, st.val)
        if code != 0:
            st.rejects[code - 1] += 1
            return
        s = st.raw[SENS_STEP]
        if s <= iv[I_MEAS_STEP]:
            st.counts[N_STALE_SENS] += 1
            return
        if s != iv[I_SYNC_STEP] and s - iv[I_MEAS_STEP] > iv[I_WINDOW]:
            st.counts[N_IMPL_SENS] += 1
            return
        fv = st.fv
        fv[F_X] = st.val[SENS_X]
        fv[F_Y] = st.val[SENS_Y]
        fv[F_TH] = st.val[SENS_THETA]
        fv[F_V] = st.val[SENS_V]
        fv[F_W] = st.val[SENS_OMEGA]
        iv[I_MEAS_STEP] = s
        if s > iv[I_DONE_STEP]:
            if s > iv[I_SYNC_STEP]:  # SYNC(s) lost or late: the sensor frame carries the step
                iv[I_SYNC_STEP] = s
            _compute(N, L, s)
        return
    p = st.slot_of_fid[fid] if 0 <= fid < 2048 else -1
    if p >= 0:
        if iv[I_HAS_RX] and not (flags & _NOT_DATA):  # extended, remote, error frames: not weight frames
            n0 = N.outc.n[0]
            if iv[I_HAS_FEC]:
                fec_feed(N.fec, N.wr, N.rcfg, p, data, dlen, N.outc, N.kw)
            else:
                receiver_feed(N.wr, N.rcfg, p, data, dlen, N.outc, N.kw)
            _take_outcomes(N, n0)
        return
    m = L.id_msg[fid] if 0 <= fid < 2048 else -1
    if m < 0:
        st.rejects[0] += 1  # unknown_id
    else:
        st.counts[N_IGNORED] += 1


@njit(cache=True, nogil=True)
def node_on_timer(N, L, k):
    """The sensor frame of step k has not come in time: hold the last measurement or stop."""
    iv = N.st.iv
    if iv[I_DONE_STEP] >= k or iv[I_SYNC_STEP] != k:
        return  # answered already, or a newer SYNC superseded it
    age = k - iv[I_MEAS_STEP]
    if iv[I_MEAS_STEP] >= 0 and age <= iv[I_HOLD]:
        N.st.counts[N_HOLDS] += 1
        _compute(N, L, k)
    else:
        N.st.counts[N_TIMEOUT_STEPS] += 1
        if not iv[I_SENSOR_TIMEOUT]:
            iv[I_SENSOR_TIMEOUT] = 1
            _event(N, k, EV_NO_SENSOR, age, 0, 0.0, 0.0)
        _act(N, L, k, 0.0, 0.0)


@njit(cache=True, nogil=True)
def _take_outcomes(N, n0):
    """The receiver's array decisions since row n0: into the weight log; accepted arrays into the
    consensus term (the former on_outcome / on_array hooks, in their order)."""
    st = N.st
    iv = st.iv
    O = N.outc
    n1 = O.n[0]
    for i in range(n0, n1):
        sender = O.rows[i, 0]
        seq = O.rows[i, 1]
        frames = O.rows[i, 2]
        code = O.rows[i, 3]
        step = iv[I_SYNC_STEP] if iv[I_SYNC_STEP] > iv[I_DONE_STEP] else iv[I_DONE_STEP]
        j = iv[I_WRECV_N]
        logged = j < st.wrecv.shape[0]
        if logged:
            st.wrecv[j, 0] = step
            st.wrecv[j, 1] = sender
            st.wrecv[j, 2] = seq
            st.wrecv[j, 3] = frames
            st.wrecv[j, 4] = code
            iv[I_WRECV_N] = j + 1
        else:
            st.counts[N_WLOG_DROPPED] += 1
        if code == 0:
            p = -1
            for q in range(iv[I_N_NBR]):
                if st.nbr_robot[q] == sender:
                    p = q
            if p >= 0 and N.wr.pv[p, PV_PENDING]:
                N.wr.pv[p, PV_PENDING] = 0
                if not _set_neighbour(N, p):
                    st.counts[N_WREFUSED] += 1
                    if logged:
                        st.wrecv[j, 4] = OUT_REFUSED
                    continue
                _on_array(N, p)
    O.n[0] = n0  # the rows are in the node's weight log now


@njit(cache=True, nogil=True)
def _set_neighbour(N, p):
    """The latest array of neighbour slot p into the consensus sum; False if not finite."""
    st = N.st
    src = N.wr.latest[p]
    n = src.shape[0]
    for i in range(n):
        if not math.isfinite(src[i]):
            return False
    W = st.nbr_W[p]
    cols = W.shape[1]
    for i in range(n):
        W[i // cols, i % cols] = src[i]
    if not st.nbr_present[p]:
        st.nbr_present[p] = 1
        st.nbr_order[st.iv[I_N_ORDER]] = p
        st.iv[I_N_ORDER] += 1
    _recompute_sum(N)
    return True


@njit(cache=True, nogil=True)
def _recompute_sum(N):
    """nbr_sum = sum_j a_ij W_j and a_sum = sum_j a_ij over present neighbours, in join order."""
    st = N.st
    S = N.ctl.nbr_sum
    S[:, :] = 0.0
    a_sum = 0.0
    for o in range(st.iv[I_N_ORDER]):
        p = st.nbr_order[o]
        a = st.nbr_a[p]
        Wj = st.nbr_W[p]
        for i in range(S.shape[0]):
            for c in range(S.shape[1]):
                S[i, c] += a * Wj[i, c]
        a_sum += a
    st.fv[F_A_SUM] = a_sum


@njit(cache=True, nogil=True)
def _drop_neighbour(N, p):
    st = N.st
    if not st.nbr_present[p]:
        return
    st.nbr_present[p] = 0
    n = st.iv[I_N_ORDER]
    w = 0
    for o in range(n):
        q = st.nbr_order[o]
        if q != p:
            st.nbr_order[w] = q
            w += 1
    st.iv[I_N_ORDER] = w
    _recompute_sum(N)


@njit(cache=True, nogil=True)
def _on_array(N, p):
    st = N.st
    iv = st.iv
    st.counts[N_WACC] += 1
    done = iv[I_DONE_STEP]
    st.nbr_seen[p] = done
    T = iv[I_NBR_TIMEOUT]
    if T and done + T + 1 < iv[I_NBR_CHECK]:
        iv[I_NBR_CHECK] = done + T + 1
    if st.nbr_dropped[p]:
        st.nbr_dropped[p] = 0
        st.counts[N_REJOINS] += 1
        _event(N, done, EV_REJOIN, st.nbr_robot[p], 0, 0.0, 0.0)


# ------------------------------------------------------------------------------------ act

@njit(cache=True, nogil=True)
def _chained(N):
    fv = N.st.fv
    x, y, th, v, w = fv[F_X], fv[F_Y], fv[F_TH], fv[F_V], fv[F_W]
    c = math.cos(th)
    s = math.sin(th)
    x3 = x * s - y * c
    return th, x * c + y * s, x3, w, v - x3 * w


@njit(cache=True, nogil=True)
def _reset_filter(N):
    _, _, _, xi1, xi2 = _chained(N)
    c = N.ctl
    c.xi_prev[0] = xi1
    c.xi_prev[1] = xi2
    c.varrho[0] = 0.0
    c.varrho[1] = 0.0


@njit(cache=True, nogil=True)
def _retime(N, k, gap):
    """Delay the reference so that the (stopped) robot starts as deep inside its barriers as it can."""
    st = N.st
    iv = st.iv
    x1, x2, x3, xi1, xi2 = _chained(N)
    now = iv[I_REF_DELAY]
    g = gap if gap < iv[I_STEPS_10] else iv[I_STEPS_10]
    c = N.ctl
    took = retime_search(c.P, c.traj, c.ref2, x1, x2, x3, xi1, xi2, k, now, st.fv[F_DT], iv[I_STRIDE_001],
                         g + iv[I_STEPS_2], st.rt)
    best_d = np.int64(st.rt[0])
    if took:
        iv[I_REF_DELAY] = best_d
        _event(N, k, EV_RETIME, best_d, 0, st.rt[1], st.rt[2])
        return True
    if st.rt[2] >= 1.0 and st.rt[1] >= 0.9:
        _event(N, k, EV_RETIME_WAIT, 0, 0, 0.0, 0.0)
    return False


@njit(cache=True, nogil=True)
def _restart(N, k):
    """The controller missed steps: restart the velocity difference, make the next exchange a key-frame."""
    st = N.st
    iv = st.iv
    _reset_filter(N)
    st.counts[N_RESTARTS] += 1
    gap = k - iv[I_CTRL_STEP] - 1
    lim = iv[I_NBR_TIMEOUT] if iv[I_NBR_TIMEOUT] > iv[I_PERIOD] else iv[I_PERIOD]
    if iv[I_HAS_SENDER] and gap > lim:
        sender_force_keyframe(N.ws)  # a long outage: whatever the receivers hold, start afresh
    _event(N, k, EV_RESTART, gap, 0, 0.0, 0.0)
    if iv[I_RETIME]:
        _retime(N, k, gap)


@njit(cache=True, nogil=True)
def _compute(N, L, k):
    st = N.st
    iv = st.iv
    fv = st.fv
    c = N.ctl
    if k - iv[I_CTRL_STEP] > iv[I_MAX_GAP] + 1 or iv[I_SENSOR_TIMEOUT]:  # (rare)
        if iv[I_CTRL_STEP] >= 0 and k - iv[I_CTRL_STEP] - 1 > iv[I_MAX_GAP]:
            _restart(N, k)
        if iv[I_SENSOR_TIMEOUT] and iv[I_MEAS_STEP] == k:
            iv[I_SENSOR_TIMEOUT] = 0
            _event(N, k, EV_SENSOR_BACK, 0, 0, 0.0, 0.0)
    d = iv[I_REF_DELAY]
    t = (k - d) * fv[F_DT] if d else k * fv[F_DT]
    status = step_kernel(t, fv[F_X], fv[F_Y], fv[F_TH], fv[F_V], fv[F_W], c.traj, c.ref, c.P, c.W, c.nbr_sum,
                         fv[F_A_SUM], c.beta, c.xi_prev, c.varrho, iv[I_CTRL_K], iv[I_LEARN] != 0, c.axes,
                         c.axes_n, c.gbuf, c.tel)
    if status:
        st.counts[N_VIOL] += 1
        if not iv[I_VIOLATING]:
            _event(N, k, EV_VIOLATION, status, 0, t, 0.0)
            iv[I_VIOL_SINCE] = k
        iv[I_VIOLATING] = 1
        if iv[I_RETIME]:
            stride = iv[I_STRIDE_01]
            if (k - iv[I_VIOL_SINCE]) % stride == stride - 1 and _retime(N, k, k - iv[I_VIOL_SINCE]):
                _reset_filter(N)
        uR = 0.0
        uL = 0.0
        for i in range(4):  # fmax: NaN (not computed) keeps the other maximum
            v = c.tel[4 + i]
            if v == v and (v > st.z_max[i] or st.z_max[i] != st.z_max[i]):
                st.z_max[i] = v
    else:
        iv[I_CTRL_K] += 1
        if iv[I_VIOLATING]:
            iv[I_VIOLATING] = 0
            _event(N, k, EV_RESUME_BARRIER, 0, 0, 0.0, 0.0)
        for i in range(4):  # maximum: NaN propagates
            v = c.tel[4 + i]
            if v > st.z_max[i] or v != v:
                st.z_max[i] = v
        uR = c.tel[10]
        uL = c.tel[11]
    iv[I_CTRL_STEP] = k
    if not (math.isfinite(uR) and math.isfinite(uL)):
        uR = 0.0
        uL = 0.0
    lim = fv[F_U_LIMIT]
    if abs(uR) > lim or abs(uL) > lim:
        st.counts[N_SAT] += 1
        uR = min(max(uR, -lim), lim)
        uL = min(max(uL, -lim), lim)
    _act(N, L, k, uR, uL)


@njit(cache=True, nogil=True)
def _act(N, L, k, uR, uL):
    """Send the command of step k and do the step's periodic work (weights, heartbeat, timeouts)."""
    st = N.st
    iv = st.iv
    fv = st.fv
    r = iv[I_INDEX]
    fv[F_UR] = uR
    fv[F_UL] = uL
    iv[I_DONE_STEP] = k
    buf = st.buf
    n = encode_command(L, r, k, uR, uL, buf)
    if n > 0:
        if iv[I_AUTH]:  # MAC over ID (2 bytes LE) + the 8-byte PDU, truncated, zero-padded (bus.secoc)
            fid = L.msg[L.kind_msg[1, r + 1], 0]
            m = buf[64:]
            m[0] = fid & 0xFF
            m[1] = (fid >> 8) & 0xFF
            for j in range(8):
                m[2 + j] = buf[j]
            hmac_sha256(N.kc, m, 0, 10, m, 16)
            mb = iv[I_MAC_BYTES]
            for j in range(8):
                buf[8 + j] = m[16 + j] if j < mb else 0
        _send(N, L, L.msg[L.kind_msg[1, r + 1], 0], n, buf)
        st.counts[N_CMDS] += 1
    t = k * fv[F_DT]
    if iv[I_HAS_ACC] and fv[F_ACC_T1] <= t <= fv[F_ACC_T2]:
        A = N.ctl.acc_sum
        W = N.ctl.W
        for i in range(A.shape[0]):
            for c in range(A.shape[1]):
                A[i, c] += W[i, c]
        iv[I_ACC_COUNT] += 1
    if k >= iv[I_NBR_CHECK]:
        _check_neighbours(N, k)
    if iv[I_HAS_SENDER] and iv[I_PERIOD] > 0 and k % iv[I_PERIOD] == iv[I_OFFSET]:
        out = N.out
        n0 = out.n[0]
        status = sender_encode(N.ws, N.wcfg, N.ctl.W, out, 0, N.kw)
        if status != E_OK:
            st.counts[N_WENC_ERR] += 1
            if st.counts[N_WENC_ERR] == 1:
                _event(N, k, EV_WEIGHTS_NOT_SENT, status, 0, 0.0, 0.0)
        else:
            nd = out.n[0] - n0
            np_ = 0
            if nd > 0 and fv[F_PARITY] > 0:
                np_ = parity_count(nd, fv[F_PARITY])
                if np_ > 0 and fec_parity(out, n0, nd, np_, N.wcfg) < 0:
                    np_ = 0
                st.counts[N_PARITY] += np_
            total = nd + np_
            if total:
                st.counts[N_WEX] += 1
                st.counts[N_WFRAMES] += total
                v = N.ws.v
                j = iv[I_WSENT_N]
                if j < st.wsent.shape[0]:
                    st.wsent[j, 0] = k
                    st.wsent[j, 1] = v[L_SEQ]
                    st.wsent[j, 2] = v[L_FMT]
                    st.wsent[j, 3] = total
                    st.wsent[j, 4] = total - v[L_FRAMES]
                    st.wsent[j, 5] = v[L_TRUNCATED]
                    iv[I_WSENT_N] = j + 1
                else:
                    st.counts[N_WLOG_DROPPED] += 1
    hb = iv[I_HB_PERIOD]
    if hb > 0 and k % hb == iv[I_OFFSET] % hb:
        rej = 0
        for i in range(st.rejects.shape[0]):
            rej += st.rejects[i]
        state = 3 if (iv[I_VIOLATING] or iv[I_SENSOR_TIMEOUT]) else 2  # HB_STATES fault / running
        n = encode_heartbeat(L, r, k, state, rej if rej < 0xFFFF else 0xFFFF, buf)
        if n > 0:
            _send(N, L, L.msg[L.kind_msg[4, r + 1], 0], n, buf)


@njit(cache=True, nogil=True)
def _check_neighbours(N, k):
    st = N.st
    iv = st.iv
    T = iv[I_NBR_TIMEOUT]
    nxt = NEVER
    o = 0
    while o < iv[I_N_ORDER]:  # the present neighbours in join order (the former dict order)
        p = st.nbr_order[o]
        seen = st.nbr_seen[p] if st.nbr_seen[p] >= 0 else k
        if k - seen > T:
            _drop_neighbour(N, p)  # removes slot o: the next one moves up
            st.nbr_dropped[p] = 1
            st.counts[N_DROPS] += 1
            _event(N, k, EV_DROP, st.nbr_robot[p], k - seen, 0.0, 0.0)
            continue
        if seen + T + 1 < nxt:
            nxt = seen + T + 1
        o += 1
    iv[I_NBR_CHECK] = nxt


_BARRIER = ("z1", "z2", "z3")
_NOT_SENT = {1: "weights must have the configured shape", 2: "weights contain NaN or inf: refusing to send",
             3: "weights exceed the float16 range (|w| > 65504.0); use weight_encoding = 'float32'",
             4: "weights round to inf in float16; use weight_encoding = 'float32'",
             5: "the weight exchange does not fit the node's frame buffer",
             6: "a delta of more than 65535 entries"}


def node_events(dt: float) -> dict:
    """The texts of the node's event codes (`cosim.step.events.format_events`)."""
    from .events import TIME_STEP

    return {
        EV_NO_SENSOR: (TIME_STEP, lambda r, v: (f"no sensor frame for {int(r[2])} steps: commanding 0 V", "WARN")),
        EV_RESUME_BARRIER: (TIME_STEP, lambda r, v: ("errors back inside the barriers: control resumes", "INFO")),
        EV_VIOLATION: (TIME_STEP, lambda r, v: (f"barrier violation ({_BARRIER[int(r[2]) - 1]} reached its barrier at "
                                                f"t = {v[0]:.4f} s): commanding 0 V", "ERROR")),
        EV_SENSOR_BACK: (TIME_STEP, lambda r, v: ("sensor frames back: control resumes", "INFO")),
        EV_RESTART: (TIME_STEP, lambda r, v: (f"controller restarts after {int(r[2])} missed steps", "WARN")),
        EV_RETIME: (TIME_STEP, lambda r, v: (f"re-entry: reference delayed by {int(r[2]) * dt:.3f} s "
                                             f"(max |z|/l_e {v[0]:.2f} instead of {v[1]:.2f})", "INFO")),
        EV_RETIME_WAIT: (TIME_STEP, lambda r, v: ("re-entry: no reference delay puts the robot inside its barriers: "
                                                  "waiting", "WARN")),
        EV_WEIGHTS_NOT_SENT: (TIME_STEP, lambda r, v: (f"weights not sent: {_NOT_SENT.get(int(r[2]), 'error')}",
                                                       "ERROR")),
        EV_REJOIN: (TIME_STEP, lambda r, v: (f"neighbour robot {int(r[2]) + 1} rejoins the consensus", "INFO")),
        EV_DROP: (TIME_STEP, lambda r, v: (f"neighbour robot {int(r[2]) + 1} dropped from the consensus "
                                           f"(no verified weights for {int(r[3]) * dt:.2f} s)", "WARN")),
    }


NODE_EVENTS = node_events
