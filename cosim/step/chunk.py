"""The lockstep step, compiled, run in chunks of steps (docs/compiled-step.md).

One communication step k, everything inside one nopython function (`lock_step`):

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

`run_chunk(X, k0, k1)` runs steps k0..k1-1 and stops early (at a step boundary, or after the
first phase of a step) when a buffer the Python shell drains or grows is short of room for one
more step, when the fault manipulator needs Python (injected arrays), or when an FMU call or
the bus model fails; it returns (status, next step). Nothing in it allocates or raises.

Compile time: numba compiles a function per call site with all of its arguments, so no helper
here takes the whole system (`Lock`): `lock_step` unpacks it and every call passes the arrays
it needs; each part (node, bridge, bus model, sampler) is called from one place.

Calls: a numba call that is not inlined passes each array of a state tuple as 7-11 scalars
(`lock_step` itself took 2091, the node's helpers 350-590, the bus model's 131-141), so the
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
from .node import node_handle
from .nodestate import (I_DONE_STEP, I_TMR_DELAY, I_TMR_PENDING, I_TMR_STEP, I_WRECV_N, I_WSENT_N, N_DROPS, N_HOLDS,
                        N_TIMEOUT_STEPS)
from .sampler import S_EXCH_N, S_OBS_MARK, S_RECORD_EVERY, sample_step, track_currents, track_voltages

__all__ = ["Lock", "run_chunk", "STOP_DONE", "STOP_ROOM", "STOP_FMU", "STOP_POOL", "STOP_INJECT", "STOP_RANGE",
           "N_XIV", "X_R", "X_NODES", "X_STEP_NS", "X_SYNC_ID", "X_NETWORK", "X_PER_STEP", "X_CODE", "X_NOW",
           "X_FILTERED", "X_K", "X_WLOG_ROOM", "X_OFFLINE_MASK", "X_FAULTS", "X_INJECT_K", "X_PHASE",
           "X_REPLACED", "STOP_NETFMU"]

_JIT = dict(cache=True, nogil=True, _nrt=False)
_INLINE = dict(_JIT, inline="always")
STOP_DONE, STOP_ROOM, STOP_FMU, STOP_POOL, STOP_INJECT, STOP_RANGE, STOP_NETFMU = range(7)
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


@njit(**_INLINE)
def lock_step(X, k):
    """One communication step after its first phase (module docstring): STOP_DONE, or STOP_RANGE /
    STOP_FMU (iv[X_CODE] says which robot)."""
    iv = X.iv
    L, B, BE, S, F, Q = X.L, X.B, X.BE, X.S, X.F, X.Q
    Nd, Ct, WS, WR, KW, KC, OUT = X.Nd, X.Ct, X.WS, X.WR, X.KW, X.KC, X.OUT
    faults = iv[X_FAULTS] != 0
    t_ns = k * iv[X_STEP_NS]
    buf = X.buf
    flags = L.scal[10]
    R = iv[X_R]
    n_nodes = iv[X_NODES]
    NF = X.NF
    n_fmus = NF.cfg[0]
    if n_fmus > 0:  # the Network FMUs advanced to t_k (their initial Event Mode at k = 0), before SYNC(k)
        c = nf_step_start(NF, S, t_ns)
        _drain_out(S, F, Q, faults, iv, NF.OUT)
        if c >= 0:
            iv[X_CODE] = c
            return STOP_NETFMU
    # SYNC(k) and the sensor frames
    for r in range(-1, R):
        if r < 0:
            n = encode_sync(L, k, buf)
            fid = iv[X_SYNC_ID]
            n = bridge_sign(B, fid, buf, PDU_SYNC, n)  # with authentication: the MAC field (bus.secoc)
        else:
            if B.flags[r, FL_OFFLINE]:
                continue
            n = encode_sensor(L, r, k, X.y[r], buf)
            fid = L.msg[L.kind_msg[2, r + 1], 0]
            if n < 0:
                iv[X_CODE] = r  # the plant's outputs are beyond its sensor frame's range
                return STOP_RANGE
            n = bridge_sign(B, fid, buf, PDU_SENSOR, n)
        _enqueue(S, F, Q, faults, iv, -1, fid, flags, n, buf, t_ns)
    # the bus time of the step
    sched_begin_step(S)
    ev = X.ev
    log = X.log
    while True:
        e = sched_next(S, ev)
        if e == EV_END:
            break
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
        if e == EV_DELIVERY:
            idx = ev[0]
            wire = ev[1]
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
                frames_append(log, fid, fl, dlen, data, origin, wire, now)
                if iv[X_NETWORK] and fid == iv[X_SYNC_ID] and X.wire_robot[wire] >= 0:
                    r = X.wire_robot[wire]  # a local bus's SYNC: its one controller
                    if not (iv[X_OFFLINE_MASK] >> r) & 1:
                        targets = np.int64(1) << r
                else:
                    mask = X.interest[fid] if 0 <= fid < 2048 else np.int64(0)
                    mask &= ~(iv[X_OFFLINE_MASK] | iv[X_REPLACED])
                    if mask == 0:
                        m = L.id_msg[fid] if 0 <= fid < 2048 else -1
                        if m < 0:
                            if n_nodes > 0:
                                Nd.rej[0, 0] += 1  # unknown_id, in the first node's catalog (the port's)
                        elif L.msg[m, M_KIND] == K_WEIGHT and not X.known[fid]:
                            iv[X_FILTERED] += 1  # weight frames of robots no node listens to
                    elif origin >= 0:
                        targets = mask & ~(np.int64(1) << origin)
                    else:
                        targets = mask
                    to_bridge = origin != -1
        else:  # a timer: the sensor deadline of the nodes in its mask that have not answered
            now = ev[2]
            timer_step = ev[1]
            mask = ev[0]
            tmask = mask
            for r in range(n_nodes):
                if (mask >> r) & 1 and Nd.iv[r, I_DONE_STEP] < timer_step:
                    targets |= np.int64(1) << r
        iv[X_NOW] = now
        for r in range(n_nodes):
            if not (targets >> r) & 1:
                continue
            node_handle(Nd, Ct, WS, WR, KW, KC, OUT, L, r, timer_step, fid, fl, dlen, data)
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
                return STOP_NETFMU
        if to_bridge:
            bridge_accept(B, L, BE, fid, fl, dlen, data)
        if idx >= 0:
            sched_release(S, idx)
    sched_end_step(S)
    if faults:
        frames_clear(Q)
        fault_end_step(F, k, Q)
        _drain_q(S, Q, iv)
    bridge_settle(B, BE, k)
    SR = X.SR
    if faults and k % SR.iv[S_RECORD_EVERY] == 0:
        _fault_series(X.ftot, X.itot, F, B, Nd.iv, WR.rejects, n_nodes)
    sample_step(SR, k, X.y, B.u, Ct, Nd.iv, n_nodes, sched_busy_ns(S), S.obs, S.ctr[C_OBS_N], sched_pending(S),
                X.ftot)
    if SR.iv[S_OBS_MARK] == S.ctr[C_OBS_N]:  # every observation row is in the trace: the next window starts empty
        S.ctr[C_OBS_N] = 0
        SR.iv[S_OBS_MARK] = 0
    track_voltages(SR, B.u)
    code = step_plants(X.fn, X.comps, B.u, X.y, X.ft, X.fv[0], X.vr_in, X.vr_out, X.fstatus)
    track_currents(SR, X.y)
    if code >= 0:
        iv[X_CODE] = code
        return STOP_FMU
    return STOP_DONE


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


@njit(**_JIT)
def run_chunk(X, k0, k1):
    """Steps k0..k1-1; (status, next step). STOP_ROOM: drain the log / grow the buffers and call
    again; STOP_INJECT: build the injected arrays of step k (its first phase is done) and call
    again; STOP_FMU: iv[X_CODE] says which robot's which call failed; STOP_RANGE: robot iv[X_CODE]'s
    plant left its sensor frame's range; STOP_POOL: the bus model's pool or timer table is full."""
    iv = X.iv
    k = k0
    while k < k1:
        if iv[X_PHASE] != k:  # the step's first phase (not yet done for k)
            if not _room(iv, X.log, X.Nd, X.SR, X.S, iv[X_NODES]):
                iv[X_K] = k
                return STOP_ROOM, k
            _phase_a(iv, X.B, X.BE, X.F, X.S, X.Q, k)
            iv[X_PHASE] = k
            if iv[X_FAULTS] and iv[X_INJECT_K] == k:
                iv[X_K] = k
                return STOP_INJECT, k
        status = lock_step(X, k)
        if status == STOP_RANGE:  # nothing of the step beyond its first phase has happened
            iv[X_K] = k
            return STOP_RANGE, k
        k += 1
        iv[X_K] = k
        if iv[X_CODE] == -2:
            return STOP_POOL, k
        if status != STOP_DONE:
            return status, k
    return STOP_DONE, k
