"""The lockstep step, compiled, run in chunks of steps (docs/compiled-step.md).

One communication step k, everything inside one nopython function (`run_chunk`, one pass of its loop):

    bridge_begin(k)                     the acceptance window is step k
    Network FMUs: step start            each advanced to t_k (its initial Event Mode at k = 0); what
                                        it sends is queued at its instant (cosim.step.netfmu)
    faults: step start                  silences, babbling nodes (then the injected arrays)
    SYNC(k), every robot's sensor frame into the bus model at t_k (through the fault manipulator;
                                        with authentication they carry the plant side's MAC)
    the bus model plays [t_k, t_k + dt):
        a delivery: the manipulator (loss, bit flips), the log buffer, the receivers at t_done:
            the controller nodes listening to the ID (all but the sender, none that is off the
            bus; a local bus's SYNC: its one robot), then the plant bridge for frames of a node
            or a foreign node; what a node sends is queued at that bus time and competes in
            the same step
            then every Network FMU: the frame, or Confirm to its sender (Bus Error for a lost
            frame; Arbitration Lost under DISCARD_AND_NOTIFY), and an event at t_done; what they
            send is queued at their instants
        a timer: the sensor deadline of the nodes in its mask that have not answered; bit 62 - j:
            Network FMU j's own instant (a countdown tick, nextEventTime)
    faults: step end                    reordered frames whose successor never came
    bridge_settle(k)                    deadline misses, the watchdog
    sampler rows                        the trace, the bus series, the peaks
    the plants' doStep                  by address: fmi2SetReal / fmi2DoStep / fmi2GetReal, or the
                                        fmi3 calls ([plant] fmi = 3; plant_fmus.compiled.step_plants)

`run_chunk(*X, k0, k1)` runs steps k0..k1-1 and stops early (at a step boundary, or after the
first phase of a step) when a buffer the Python shell drains or grows is short of room for one
more step, when the fault manipulator needs Python (injected arrays), or when an FMU call or
the bus model fails; it returns (status, next step). Nothing in it allocates or raises.

Compile time: numba compiles a function per call site with all of its arguments, so no helper
here takes the whole system (`Lock`), not even `run_chunk`: Python passes it the Lock's fields
as its arguments (`run_chunk(*X, k0, k1)`), and every call passes the arrays it needs; each
part (node, bridge, bus model, sampler) is called from one place.

Calls: a numba call that is not inlined passes each array of a state tuple as 7-11 scalars
(the step as a function took 2091, the node's helpers 350-590, the bus model's 131-141), so the
functions the step calls for every frame are inline="always" (docs/compiled-step.md, "Calls");
what runs rarely (faults, weight exchanges, FMU errors) stays a call.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from wmr_cosim.bus.compiled.codec import K_WEIGHT, M_KIND, encode_sensor, encode_sync
from wmr_cosim.bus.compiled.frames import frames_append, frames_clear
from wmr_cosim.bus.compiled.secoc import PDU_SENSOR, PDU_SYNC
from wmr_cosim.bus.compiled.sched import (C_FREE_N, C_OBS_N, EV_DELIVERY, EV_END, P_DLEN, P_FID, P_FLAGS, P_ORIGIN,
                                          sched_add_timer, sched_begin_step, sched_busy_ns, sched_end_step,
                                          sched_enqueue, sched_next, sched_pending, sched_release)
from wmr_cosim.plant_fmus.compiled import step_plants

from .bridge import FL_OFFLINE, bridge_accept, bridge_begin, bridge_settle, bridge_sign
from .faults import F_OFF_CHANGED, SIDE_CONTROLLER, SIDE_PLANT, fault_begin_step, fault_deliver, fault_end_step, \
    fault_send, fault_totals
from .netfmu import nf_deliver, nf_step_start, nf_timer
from .node import node_answer, node_take, sends_heartbeat, sends_weights
from .nodestate import (I_CMD_ID, I_DONE_STEP, I_HB_ID, I_TMR_DELAY, I_TMR_PENDING, I_TMR_STEP, I_WRECV_N, I_WSENT_N,
                        N_DROPS, N_HOLDS, N_TIMEOUT_STEPS)
from .parallel import (C_DONE, C_K, C_POSTED, C_R, C_TAKEN, FR_BQ, FR_DLEN, FR_FID, FR_FLAGS, FR_LOG, FR_POOL,
                       P_BUSY, P_ERR, P_NFR, P_ON, atomic_claim, atomic_load, atomic_store, cpu_relax,
                       worker_answer)
from .sampler import S_EXCH_N, S_OBS_MARK, S_RECORD_EVERY, sample_step, track_currents, track_voltages

__all__ = ["Lock", "run_chunk", "STOP_DONE", "STOP_ROOM", "STOP_FMU", "STOP_POOL", "STOP_INJECT", "STOP_RANGE",
           "N_XIV", "X_R", "X_NODES", "X_STEP_NS", "X_SYNC_ID", "X_NETWORK", "X_PER_STEP", "X_CODE", "X_NOW",
           "X_FILTERED", "X_K", "X_WLOG_ROOM", "X_OFFLINE_MASK", "X_FAULTS", "X_INJECT_K", "X_PHASE",
           "X_REPLACED", "STOP_NETFMU", "STOP_PARALLEL"]

_JIT = dict(cache=True, nogil=True, _nrt=False)
_INLINE = dict(_JIT, inline="always")
STOP_DONE, STOP_ROOM, STOP_FMU, STOP_POOL, STOP_INJECT, STOP_RANGE, STOP_NETFMU, STOP_PARALLEL = range(8)
# Lock.iv
(X_R, X_NODES, X_STEP_NS, X_SYNC_ID, X_NETWORK, X_PER_STEP, X_CODE, X_NOW, X_FILTERED, X_K, X_WLOG_ROOM,
 X_OFFLINE_MASK, X_FAULTS, X_INJECT_K, X_PHASE, X_POOL_ROOM, X_REPLACED) = range(17)
N_XIV = 17


class Lock(NamedTuple):
    iv: np.ndarray  # int64[N_XIV]
    fv: np.ndarray  # float64[1]: dt
    L: tuple  # bus.compiled.codec.Layouts
    B: tuple  # cosim.step.bridge.BridgeState
    BE: tuple  # Events of the plant side (bridge, manipulator)
    S: tuple  # bus.compiled.sched.Sched
    Nd: tuple  # cosim.step.nodestate.Nodes
    Ct: tuple  # cosim.step.nodestate.Ctls
    WS: tuple  # cosim.step.nodestate.Senders
    WR: tuple  # cosim.step.nodestate.Receivers
    KW: tuple  # HMAC context of the weight key (or a dummy)
    KC: tuple  # HMAC context of the command key (or a dummy)
    OUT: tuple  # Frames: what a node sent in its last call
    F: tuple  # cosim.step.faults.FaultState (a dummy without injected faults)
    Q: tuple  # Frames: what the manipulator lets through, for the bus model
    y: np.ndarray  # float64[R, 9]: the FMU outputs
    fn: np.ndarray  # int64[4]: SetReal/SetFloat64, DoStep, GetReal/GetFloat64, FMI version
    comps: np.ndarray  # int64[R]
    ft: np.ndarray  # float64[R]: each FMU's time
    vr_in: np.ndarray  # uint32[2]
    vr_out: np.ndarray  # uint32[9]
    fstatus: np.ndarray  # int32[R]
    SR: tuple  # cosim.step.sampler.SamplerRows
    log: tuple  # Frames: delivered frames for the log writer (t = end of frame, wire)
    interest: np.ndarray  # int64[2048]: bit r set if node r listens to the ID
    known: np.ndarray  # uint8[2048]: some node listens to the ID (offline or not)
    wire_robot: np.ndarray  # int64[W]: robot of a local wire (-1: a shared wire)
    buf: np.ndarray  # uint8[64] scratch
    ev: np.ndarray  # int64[4] scratch of sched_next
    ftot: np.ndarray  # float64[n] the fault counters (FAULT_SERIES) for the sampler
    itot: np.ndarray  # int64[8] scratch of fault_totals
    NF: tuple  # cosim.step.netfmu.NetFmus: the Network FMUs (none: NF.cfg[0] == 0)
    PN: tuple  # cosim.step.parallel.ParNodes: the worker thread's task and scratch (off: PN.iv[P_ON] == 0)


@njit(**_INLINE)
def _enqueue(S, F, Q, faults, iv, origin, fid, flags, dlen, data, t_ns):
    """A frame handed to the bus model (through the manipulator when faults are injected)."""
    if not faults:
        if sched_enqueue(S, fid, flags, dlen, data, origin, t_ns) == -1:
            iv[X_CODE] = -2
        return
    # int64 arguments: one compilation for every call site (they pass literals, int16 and int32 columns)
    _enqueue_faulty(S, F, Q, iv, np.int64(origin), np.int64(fid), np.int64(flags), np.int64(dlen), data,
                    np.int64(t_ns))


@njit(**_JIT)
def _enqueue_faulty(S, F, Q, iv, origin, fid, flags, dlen, data, t_ns):
    frames_clear(Q)
    fault_send(F, origin, fid, flags, dlen, data, t_ns, Q)
    _drain_q(S, Q, iv)


@njit(**_JIT)
def _drain_q(S, Q, iv):
    for i in range(Q.n[0]):
        if sched_enqueue(S, Q.fid[i], Q.flags[i], Q.dlen[i], Q.data[i], Q.origin[i], Q.t[i]) == -1:
            iv[X_CODE] = -2
    frames_clear(Q)


@njit(**_JIT)
def _drain_out(S, F, Q, faults, iv, OUT):
    """What the Network FMUs sent (NF.OUT), each frame at its instant, through the manipulator."""
    for i in range(OUT.n[0]):
        _enqueue(S, F, Q, faults, iv, OUT.origin[i], OUT.fid[i], OUT.flags[i], OUT.dlen[i], OUT.data[i], OUT.t[i])
    frames_clear(OUT)


@njit(**_JIT)
def _apply_offline(F, B, iv, R, n_nodes):
    """The manipulator's silences into the bridge (plant side) and the dispatch mask (controllers)."""
    mask = np.int64(0)
    for r in range(n_nodes):
        if F.offline[SIDE_CONTROLLER, r]:
            mask |= np.int64(1) << r
    iv[X_OFFLINE_MASK] = mask
    for r in range(R):
        B.flags[r, FL_OFFLINE] = F.offline[SIDE_PLANT, r]
    F.iv[F_OFF_CHANGED] = 0


@njit(**_INLINE)
def _phase_a(iv, B, BE, F, S, Q, k):
    """The step's start up to the injected arrays (which Python builds when they are due)."""
    bridge_begin(B, k)
    if iv[X_FAULTS]:  # a call only with faults (it passes the fault state's 300 arguments)
        _faults_begin(iv, B, BE, F, S, Q, k)


@njit(**_JIT)
def _faults_begin(iv, B, BE, F, S, Q, k):
    frames_clear(Q)
    fault_begin_step(F, BE, k, Q)
    _drain_q(S, Q, iv)
    if F.iv[F_OFF_CHANGED]:
        _apply_offline(F, B, iv, iv[X_R], iv[X_NODES])


# ------------------------------------------------------------------ parallel nodes (cosim.step.parallel)

@njit(**_INLINE)
def _row(dst, src, r):
    a = dst[r]
    b = src[r]
    for i in range(a.shape[0]):
        a[i] = b[i]


@njit(**_JIT)
def _rows(fv, beta, xi_prev, varrho, tel, gbuf, ref, fv2, beta2, xi_prev2, varrho2, tel2, gbuf2, ref2, r):
    _row(fv2, fv, r)
    _row(beta2, beta, r)
    _row(xi_prev2, xi_prev, r)
    _row(varrho2, varrho, r)
    _row(tel2, tel, r)
    _row(gbuf2, gbuf, r)
    _row(ref2, ref, r)


@njit(**_INLINE)
def _par_rows(Nd, Ct, Nd2, Ct2, r):
    """Robot r's rows from (Nd, Ct) into (Nd2, Ct2): parallel.PRIVATE_ROWS, in and back (a call
    that takes only those arrays: the calls of the parallel step pass as few arguments as they can)."""
    _rows(Nd.fv, Ct.beta, Ct.xi_prev, Ct.varrho, Ct.tel, Ct.gbuf, Ct.ref, Nd2.fv, Ct2.beta, Ct2.xi_prev,
          Ct2.varrho, Ct2.tel, Ct2.gbuf, Ct2.ref, r)


@njit(**_JIT)  # (a call, once a step: inlined, it made the serial step's code slower by 10 %)
def _par_post(ctl, piv, fr, lens, out_n, S, iv, niv, flags, r, k, now, zeros):
    """Node r's answer of step k to the worker (its rows are in the worker's arrays); its command
    (and heartbeat) queued without data."""
    out_n[0] = 0  # (the worker's OUT)
    ctl[C_R] = r
    ctl[C_K] = k
    atomic_store(ctl, C_POSTED, ctl[C_POSTED] + 1)
    piv[P_BUSY] = r
    n = 2 if sends_heartbeat(niv, r, k) else 1
    piv[P_NFR] = n
    for j in range(n):
        fr[j, FR_FID] = niv[r, I_CMD_ID] if j == 0 else niv[r, I_HB_ID]
        fr[j, FR_FLAGS] = flags
        fr[j, FR_DLEN] = lens[r, j]
        fr[j, FR_LOG] = -1
        fr[j, FR_BQ] = -1
        fr[j, FR_POOL] = sched_enqueue(S, fr[j, FR_FID], flags, fr[j, FR_DLEN], zeros, r, now)  # (data: at the join)
        if fr[j, FR_POOL] < 0:
            iv[X_CODE] = -2


@njit(**_INLINE)
def _fill(dst, i, src, n):
    if i >= 0:
        row = dst[i]
        for b in range(n):
            row[b] = src[b]


@njit(**_JIT)
def _par_wait(ctl, piv, fr, OUT, bq_data, pool_data, log_data):
    """The join: wait for the worker (`_join` has taken the task back if it had not started),
    check that it sent the frames queued for it, fill in their data wherever they are (the pool,
    the log, the held plant-side frames)."""
    want = ctl[C_POSTED]
    while atomic_load(ctl, C_DONE) < want:
        cpu_relax()
    r = piv[P_BUSY]
    piv[P_BUSY] = -1
    n = piv[P_NFR]
    ok = OUT.n[0] == n
    for j in range(n):
        if not ok or OUT.fid[j] != fr[j, FR_FID] or OUT.dlen[j] != fr[j, FR_DLEN] or OUT.flags[j] != fr[j, FR_FLAGS]:
            ok = False
            break
        src = OUT.data[j]
        _fill(pool_data, fr[j, FR_POOL], src, OUT.dlen[j])
        _fill(log_data, fr[j, FR_LOG], src, OUT.dlen[j])
        _fill(bq_data, fr[j, FR_BQ], src, OUT.dlen[j])
    if not ok and piv[P_ERR] == 0:
        piv[P_ERR] = r + 1
    return r


@njit(**_JIT)
def _bq_flush(B, L, BE, BQ):
    """The plant side's frames held while a frame without data was out, in delivery order."""
    for i in range(BQ.n[0]):
        bridge_accept(B, L, BE, BQ.fid[i], BQ.flags[i], BQ.dlen[i], BQ.data[i])
    frames_clear(BQ)


@njit(**_INLINE)
def _join(PN, S, log, B, L, BE, Nd, Ct, WS, KW):
    if PN.iv[P_BUSY] >= 0:
        ctl = PN.ctl
        want = ctl[C_POSTED]
        if atomic_claim(ctl, C_TAKEN, want - 1, want):  # not started (a preempted worker): answered here
            worker_answer(PN, WS, KW, L)
            atomic_store(ctl, C_DONE, want)
        r = _par_wait(ctl, PN.iv, PN.fr, PN.OUT, PN.BQ.data, S.data, log.data)
        _par_rows(PN.Nd, PN.Ct, Nd, Ct, r)
    if PN.BQ.n[0] > 0:
        _bq_flush(B, L, BE, PN.BQ)


@njit(**_INLINE)
def _par_frame(PN, idx):
    """j if pool entry idx is frame j of the answer out (no data yet), else -1."""
    if PN.iv[P_BUSY] < 0:
        return -1
    for j in range(PN.iv[P_NFR]):
        if PN.fr[j, FR_POOL] == idx:
            return j
    return -1


@njit(**_JIT)
def _fault_series(ftot, itot, F, B, niv, rej, n_nodes):
    """The cumulative fault counters in FAULT_SERIES order (the recording's /extra series)."""
    fault_totals(F, itot)
    for i in range(8):  # lost, corrupted, delayed, duplicated, reordered, silenced, babble, injected
        ftot[i] = itot[i]
    misses = 0
    for r in range(B.cnt.shape[1]):
        misses += B.cnt[0, r]
    ftot[8] = misses
    ftot[9] = B.iv[5]  # zero_voltage_steps
    holds = 0
    tout = 0
    wrej = 0
    drops = 0
    for r in range(n_nodes):
        holds += niv[r, N_HOLDS]
        tout += niv[r, N_TIMEOUT_STEPS]
        drops += niv[r, N_DROPS]
        for j in range(rej.shape[1]):
            wrej += rej[r, j]
    ftot[10] = holds
    ftot[11] = tout
    ftot[12] = wrej
    ftot[13] = drops


@njit(**_JIT)
def _room(iv, log, Nd, SR, S, n_nodes):
    """Room for one more step in the buffers the shell drains (the log) or grows (weight logs, the
    bus model's frame pool: an overloaded bus queues more frames every step)."""
    per = iv[X_PER_STEP]
    if log.fid.shape[0] - log.n[0] < per:
        return False
    if S.ctr[C_FREE_N] < iv[X_POOL_ROOM]:
        return False
    room = iv[X_WLOG_ROOM]
    if room > 0:
        for r in range(n_nodes):
            if Nd.wsent.shape[1] - Nd.iv[r, I_WSENT_N] < 1 or Nd.wrecv.shape[1] - Nd.iv[r, I_WRECV_N] < room:
                return False
    if SR.exch.shape[0] - SR.iv[S_EXCH_N] < per:
        return False
    return True


@njit(**_INLINE)
def _step_start(iv, L, B, S, F, Q, NF, y, buf, faults, flags, R, n_fmus, k):
    """The Network FMUs advanced to t_k (their initial Event Mode at k = 0), then SYNC(k) and every
    robot's sensor frame into the bus model at t_k: STOP_DONE, STOP_NETFMU or STOP_RANGE (robot
    iv[X_CODE]'s outputs are beyond its sensor frame's range)."""
    t_ns = k * iv[X_STEP_NS]
    if n_fmus > 0:
        c = nf_step_start(NF, S, t_ns)
        _drain_out(S, F, Q, faults, iv, NF.OUT)
        if c >= 0:
            iv[X_CODE] = c
            return STOP_NETFMU
    for r in range(-1, R):
        if r < 0:
            n = encode_sync(L, k, buf)
            fid = iv[X_SYNC_ID]
            n = bridge_sign(B, fid, buf, PDU_SYNC, n)  # with authentication: the MAC field (bus.secoc)
        else:
            if B.flags[r, FL_OFFLINE]:
                continue
            n = encode_sensor(L, r, k, y[r], buf)
            fid = L.msg[L.kind_msg[2, r + 1], 0]
            if n < 0:
                iv[X_CODE] = r
                return STOP_RANGE
            n = bridge_sign(B, fid, buf, PDU_SENSOR, n)
        _enqueue(S, F, Q, faults, iv, -1, fid, flags, n, buf, t_ns)
    return STOP_DONE


@njit(**_JIT)
def run_chunk(iv, fv, L, B, BE, S, Nd, Ct, WS, WR, KW, KC, OUT, F, Q, y, fn, comps, ft, vr_in, vr_out, fstatus,
              SR, log, interest, known, wire_robot, buf, ev, ftot, itot, NF, PN, k0, k1):
    """Steps k0..k1-1; (status, next step). STOP_ROOM: drain the log / grow the buffers and call
    again; STOP_INJECT: build the injected arrays of step k (its first phase is done) and call
    again; STOP_FMU: iv[X_CODE] says which robot's which call failed; STOP_RANGE: robot iv[X_CODE]'s
    plant left its sensor frame's range; STOP_POOL: the bus model's pool or timer table is full.

    The step is written out in this loop (module docstring; its start is `_step_start`), neither
    a call (it would pass about 2000 scalar arguments a step) nor an inlined function: numba's
    inliner copies a callee's IR block by block, each block with the callee's whole scope, and
    the step's 7500 statements cost 37 s of the cold compile that way (docs/compiled-step.md,
    "Calls"). One exit: every stop breaks out of the loop. The Lock's fields are its arguments, not
    the Lock: numba loads a tuple variable whole at every use, and the Lock's 33 uses here, 2091
    scalars each, were a third of what LLVM's SROA pass had to split."""
    faults = iv[X_FAULTS] != 0  # (Python sets these between chunks)
    flags = L.scal[10]
    R = iv[X_R]
    n_nodes = iv[X_NODES]
    n_fmus = NF.cfg[0]
    par = PN.iv[P_ON] != 0  # (set only without faults and Network FMUs)
    status = STOP_DONE
    k = k0
    while k < k1:
        if iv[X_PHASE] != k:  # the step's first phase (not yet done for k)
            if not _room(iv, log, Nd, SR, S, n_nodes):
                status = STOP_ROOM
                break
            _phase_a(iv, B, BE, F, S, Q, k)
            iv[X_PHASE] = k
            if faults and iv[X_INJECT_K] == k:
                status = STOP_INJECT
                break
        status = _step_start(iv, L, B, S, F, Q, NF, y, buf, faults, flags, R, n_fmus, k)
        if status == STOP_RANGE:  # nothing of the step beyond its first phase has happened
            break
        if status == STOP_NETFMU:
            k += 1
            break
        # the bus time of the step
        sched_begin_step(S)
        while True:
            e = sched_next(S, ev)
            timer_step = -1
            targets = np.int64(0)
            to_bridge = False
            fid = -1
            fl = 0
            dlen = 0
            origin = -1
            idx = -1
            data = buf
            keep = 1
            tmask = np.int64(0)
            unknown = False
            filtered = False
            pj = -1
            now = ev[2]  # a timer's time (a delivery's is ev[3])
            wire = ev[1]  # a delivery's wire (a timer's step)
            if e == EV_DELIVERY:
                idx = ev[0]
                now = ev[3]
                p = S.pool[idx]
                fid = p[P_FID]
                fl = p[P_FLAGS]
                dlen = p[P_DLEN]
                origin = p[P_ORIGIN]
                data = S.data[idx]
                if faults:
                    frames_clear(Q)
                    keep = fault_deliver(F, BE, origin, fid, dlen, data, k, now, Q)
                    _drain_q(S, Q, iv)
                    if keep == 2:
                        data = F.flip
                if keep:
                    if iv[X_NETWORK] and fid == iv[X_SYNC_ID] and wire_robot[wire] >= 0:
                        r = wire_robot[wire]  # a local bus's SYNC: its one controller
                        if not (iv[X_OFFLINE_MASK] >> r) & 1:
                            targets = np.int64(1) << r
                    else:
                        mask = interest[fid] if 0 <= fid < 2048 else np.int64(0)
                        mask &= ~(iv[X_OFFLINE_MASK] | iv[X_REPLACED])
                        if mask == 0:
                            m = L.id_msg[fid] if 0 <= fid < 2048 else -1
                            if m < 0:
                                unknown = n_nodes > 0  # unknown_id, in the first node's catalog (the port's)
                            elif L.msg[m, M_KIND] == K_WEIGHT and not known[fid]:
                                filtered = True  # weight frames of robots no node listens to
                        elif origin >= 0:
                            targets = mask & ~(np.int64(1) << origin)
                        else:
                            targets = mask
                        to_bridge = origin != -1
            elif e != EV_END:  # a timer: the sensor deadline of the nodes in its mask that have not answered
                timer_step = ev[1]
                mask = ev[0]
                tmask = mask
                for r in range(n_nodes):
                    if (mask >> r) & 1 and Nd.iv[r, I_DONE_STEP] < timer_step:
                        targets |= np.int64(1) << r
            if par and PN.iv[P_BUSY] >= 0:  # an answer is out on the worker (cosim.step.parallel): the join?
                b = PN.iv[P_BUSY]
                pj = _par_frame(PN, idx) if idx >= 0 and keep else -1
                if e == EV_END or (targets >> b) & 1 or (pj >= 0 and targets != 0) or (unknown and b == 0):
                    # the end of the bus time, node b takes this event, a node reads this frame of b's
                    # answer, or node 0's reject counts change (b's heartbeat reads them)
                    _join(PN, S, log, B, L, BE, Nd, Ct, WS, KW)
                    pj = -1
            if e == EV_END:
                break
            if keep and idx >= 0:
                li = frames_append(log, fid, fl, dlen, data, origin, wire, now)
                if pj >= 0:  # a frame of the answer out, delivered before its data: they go into its record at the join
                    PN.fr[pj, FR_LOG] = li
                    PN.fr[pj, FR_POOL] = -1
                if unknown:
                    Nd.rej[0, 0] += 1
                if filtered:
                    iv[X_FILTERED] += 1
            iv[X_NOW] = now
            for r in range(n_nodes):
                if not (targets >> r) & 1:
                    continue
                ka, zero = node_take(Nd, Ct, WR, KW, KC, L, r, timer_step, fid, fl, dlen, data)
                if ka < 0:
                    pass
                elif (par and PN.iv[P_BUSY] < 0 and not zero and PN.lens[r, 0] > 0
                      and not sends_weights(Nd.iv, r, ka)):
                    _par_rows(Nd, Ct, PN.Nd, PN.Ct, r)
                    _par_post(PN.ctl, PN.iv, PN.fr, PN.lens, PN.OUT.n, S, iv, Nd.iv, flags, np.int64(r), ka, now, buf)
                else:
                    node_answer(Nd, Ct, WS, KW, KC, OUT, L, r, ka, zero)
                for i in range(OUT.n[0]):  # what the node sent, at this bus time, in its order
                    _enqueue(S, F, Q, faults, iv, r, OUT.fid[i], OUT.flags[i], OUT.dlen[i], OUT.data[i], now)
                frames_clear(OUT)
                if Nd.iv[r, I_TMR_PENDING]:
                    Nd.iv[r, I_TMR_PENDING] = 0
                    sched_add_timer(S, now + Nd.iv[r, I_TMR_DELAY], r, Nd.iv[r, I_TMR_STEP])
            if n_fmus > 0:  # the Network FMUs: the frame (Confirm to its sender, Bus Error if lost), or their timer
                if idx >= 0:
                    c = nf_deliver(NF, S, keep, origin, fid, fl, dlen, data, ev[2], now)
                else:
                    c = nf_timer(NF, S, tmask, now)
                _drain_out(S, F, Q, faults, iv, NF.OUT)
                if c >= 0:
                    iv[X_CODE] = c
                    status = STOP_NETFMU
                    break
            if to_bridge:
                if par and (PN.iv[P_BUSY] >= 0 or PN.BQ.n[0] > 0):  # held in order while a frame has no data
                    bi = frames_append(PN.BQ, fid, fl, dlen, data, origin, 0, now)
                    if bi < 0:
                        iv[X_CODE] = -2
                    elif pj >= 0:
                        PN.fr[pj, FR_BQ] = bi
                else:
                    bridge_accept(B, L, BE, fid, fl, dlen, data)
            if idx >= 0:
                sched_release(S, idx)
        if status == STOP_DONE and par and PN.iv[P_ERR]:  # (the answer out was joined at EV_END)
            iv[X_CODE] = PN.iv[P_ERR] - 1
            status = STOP_PARALLEL
        if status != STOP_DONE:
            k += 1
            break
        sched_end_step(S)
        if faults:
            frames_clear(Q)
            fault_end_step(F, k, Q)
            _drain_q(S, Q, iv)
        bridge_settle(B, BE, k)
        if faults and k % SR.iv[S_RECORD_EVERY] == 0:
            _fault_series(ftot, itot, F, B, Nd.iv, WR.rejects, n_nodes)
        sample_step(SR, k, y, B.u, Ct, Nd.iv, n_nodes, sched_busy_ns(S), S.obs, S.ctr[C_OBS_N], sched_pending(S),
                    ftot)
        if SR.iv[S_OBS_MARK] == S.ctr[C_OBS_N]:  # every observation row is in the trace: the next window starts empty
            S.ctr[C_OBS_N] = 0
            SR.iv[S_OBS_MARK] = 0
        track_voltages(SR, B.u)
        code = step_plants(fn, comps, B.u, y, ft, fv[0], vr_in, vr_out, fstatus)
        track_currents(SR, y)
        k += 1
        if code >= 0:
            iv[X_CODE] = code
            status = STOP_FMU
            break
        if iv[X_CODE] == -2:
            status = STOP_POOL
            break
    iv[X_K] = k
    return status, k
