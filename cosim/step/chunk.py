"""The lockstep step, compiled, run in chunks of steps (docs/compiled-step.md).

One communication step k, everything inside one nopython function (`lock_step`):

    bridge_begin(k)                     the acceptance window is step k
    faults: step start                  silences, babbling nodes, injected arrays
    SYNC(k), every robot's sensor frame into the bus model at t_k (through the fault manipulator)
    the bus model plays [t_k, t_k + dt):
        a delivery: the manipulator (loss, bit flips), the log buffer, the receivers at t_done:
            the controller nodes interested in the ID (all but the sender, none that is off the
            bus), the plant bridge for frames of a node or a foreign node; what a node sends is
            queued at that bus time and competes in the same step
        a timer: the sensor deadline of the nodes in its mask
    faults: step end                    reordered frames whose successor never came
    bridge_settle(k)                    deadline misses, the watchdog
    sampler rows                        the trace, the bus series, the peaks
    the plants' doStep                  fmi2SetReal / fmi2DoStep / fmi2GetReal by address

`run_chunk(X, k0, k1)` runs steps k0..k1-1 and stops early (at a step boundary) when a buffer
the Python shell drains or grows is short of room for one more step, or when an FMU call
fails; it returns (status, next step). Nothing in it allocates or raises.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import literal_unroll, njit

from wmr_cosim.bus.compiled.codec import K_WEIGHT, M_KIND, encode_sensor, encode_sync
from wmr_cosim.bus.compiled.frames import frames_append, frames_clear
from wmr_cosim.bus.compiled.sched import (EV_DELIVERY, EV_END, P_DLEN, P_FID, P_FLAGS, P_ORIGIN, sched_add_timer,
                                          sched_begin_step, sched_busy_ns, sched_end_step, sched_enqueue, sched_next,
                                          sched_pending, sched_release)
from wmr_cosim.plant_fmus.compiled import step_plants

from .bridge import FL_OFFLINE, bridge_accept, bridge_begin, bridge_settle
from .node import I_DONE_STEP, I_TMR_DELAY, I_TMR_PENDING, I_TMR_STEP, node_on_frame, node_on_timer
from .sampler import sample_step, track_currents, track_voltages

__all__ = ["Lock", "run_chunk", "lock_step", "STOP_DONE", "STOP_ROOM", "STOP_FMU", "STOP_POOL",
           "X_R", "X_NODES", "X_STEP_NS", "X_SYNC_ID", "X_NETWORK", "X_PER_STEP", "X_FMU_CODE", "X_NOW",
           "X_FILTERED", "X_K"]

STOP_DONE, STOP_ROOM, STOP_FMU, STOP_POOL = 0, 1, 2, 3
# Lock.iv
(X_R, X_NODES, X_STEP_NS, X_SYNC_ID, X_NETWORK, X_PER_STEP, X_FMU_CODE, X_NOW, X_FILTERED, X_K, X_WLOG_ROOM,
 X_OFFLINE_MASK) = range(12)
N_XIV = 12


class Lock(NamedTuple):
    iv: np.ndarray  # int64[N_XIV]
    fv: np.ndarray  # float64[1]: dt
    L: tuple  # bus.compiled.codec.Layouts
    B: tuple  # cosim.step.bridge.BridgeState
    BE: tuple  # Events of the plant side (bridge, manipulator)
    S: tuple  # bus.compiled.sched.Sched
    nodes: tuple  # UniTuple of cosim.step.node.Node (length n_nodes; one dummy when 0)
    y: np.ndarray  # float64[R, 9]: the FMU outputs
    fn: np.ndarray  # int64[3]: fmi2SetReal, fmi2DoStep, fmi2GetReal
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


@njit(cache=True, nogil=True)
def _flush(X, r, now):
    """Node r's frames into the bus model at `now`, in the order it sent them; its timer request."""
    N = X.nodes[r]
    out = N.out
    S = X.S
    for i in range(out.n[0]):
        if sched_enqueue(S, out.fid[i], out.flags[i], out.dlen[i], out.data[i], r, now) == -1:
            X.iv[X_FMU_CODE] = -2  # the pool is full: the chunk stops
    frames_clear(out)
    iv = N.st.iv
    if iv[I_TMR_PENDING]:
        iv[I_TMR_PENDING] = 0
        sched_add_timer(S, now + iv[I_TMR_DELAY], r, iv[I_TMR_STEP])


@njit(cache=True, nogil=True)
def _dispatch(X, fid, flags, dlen, data, exclude, now):
    """NodePort.dispatch: the online nodes that listen to the ID, in robot order, but the sender."""
    mask = X.interest[fid] if 0 <= fid < 2048 else 0
    mask &= ~X.iv[X_OFFLINE_MASK]
    if mask == 0:
        L = X.L
        m = L.id_msg[fid] if 0 <= fid < 2048 else -1
        if m < 0:
            if X.iv[X_NODES] > 0:
                X.nodes[0].st.rejects[0] += 1  # unknown_id, in the first node's catalog (the port's)
        elif L.msg[m, M_KIND] == K_WEIGHT and not X.known[fid]:
            X.iv[X_FILTERED] += 1  # weight_not_neighbour
        return
    for r in range(X.iv[X_NODES]):
        if (mask >> r) & 1 and r != exclude:
            node_on_frame(X.nodes[r], X.L, fid, flags, dlen, data)
            _flush(X, r, now)


@njit(cache=True, nogil=True)
def _deliver(X, idx, wire, t_done):
    S = X.S
    p = S.pool[idx]
    fid = p[P_FID]
    flags = p[P_FLAGS]
    dlen = p[P_DLEN]
    origin = p[P_ORIGIN]
    data = S.data[idx]
    frames_append(X.log, fid, flags, dlen, data, origin, wire, t_done)
    X.iv[X_NOW] = t_done
    if X.iv[X_NETWORK] and fid == X.iv[X_SYNC_ID] and X.wire_robot[wire] >= 0:
        r = X.wire_robot[wire]  # a local bus's SYNC: its one controller
        if not (X.iv[X_OFFLINE_MASK] >> r) & 1:
            node_on_frame(X.nodes[r], X.L, fid, flags, dlen, data)
            _flush(X, r, t_done)
        return
    if origin == -1:
        _dispatch(X, fid, flags, dlen, data, -1, t_done)
        return
    _dispatch(X, fid, flags, dlen, data, origin, t_done)
    bridge_accept(X.B, X.L, X.BE, fid, flags, dlen, data)


@njit(cache=True, nogil=True)
def lock_step(X, k):
    """One communication step (module docstring); False if an FMU call failed."""
    iv = X.iv
    L, B, S = X.L, X.B, X.S
    bridge_begin(B, k)
    t_ns = k * iv[X_STEP_NS]
    buf = X.buf
    n = encode_sync(L, k, buf)
    if sched_enqueue(S, iv[X_SYNC_ID], L.scal[10], n, buf, -1, t_ns) == -1:
        iv[X_FMU_CODE] = -2
    R = iv[X_R]
    for r in range(R):
        if B.flags[r, FL_OFFLINE]:
            continue
        n = encode_sensor(L, r, k, X.y[r], buf)
        if n > 0:
            m = L.kind_msg[2, r + 1]
            if sched_enqueue(S, L.msg[m, 0], L.scal[10], n, buf, -1, t_ns) == -1:
                iv[X_FMU_CODE] = -2
    sched_begin_step(S)
    ev = X.ev
    nodes = X.nodes
    while True:
        e = sched_next(S, ev)
        if e == EV_END:
            break
        if e == EV_DELIVERY:
            _deliver(X, ev[0], ev[1], ev[3])
            sched_release(S, ev[0])
        else:  # a timer: the sensor deadline of the nodes in its mask
            now = ev[2]
            iv[X_NOW] = now
            mask = ev[0]
            step = ev[1]
            r = 0
            while mask:
                if mask & 1 and nodes[r].st.iv[I_DONE_STEP] < step:
                    node_on_timer(nodes[r], L, step)
                    _flush(X, r, now)
                mask >>= 1
                r += 1
    sched_end_step(S)
    bridge_settle(B, X.BE, k)
    SR = X.SR
    obs = S.obs
    sample_step(SR, k, X.y, B.u, nodes, iv[X_NODES], sched_busy_ns(S), obs, S.ctr[10], sched_pending(S), X.ftot)
    if SR.iv[4] == S.ctr[10]:  # every observation row is in the trace: start the next window empty
        S.ctr[10] = 0
        SR.iv[4] = 0
    track_voltages(SR, B.u)
    code = step_plants(X.fn, X.comps, B.u, X.y, X.ft, X.fv[0], X.vr_in, X.vr_out, X.fstatus)
    track_currents(SR, X.y)
    if code >= 0:
        iv[X_FMU_CODE] = code
        return False
    return True


@njit(cache=True, nogil=True)
def _room(X):
    """Room for one more step in the buffers the shell drains (the log) or grows (weight logs)."""
    per = X.iv[X_PER_STEP]
    if X.log.fid.shape[0] - X.log.n[0] < per:
        return False
    room = X.iv[X_WLOG_ROOM]
    if room > 0:
        for r in range(X.iv[X_NODES]):
            st = X.nodes[r].st
            if st.wsent.shape[0] - st.iv[39] < 1 or st.wrecv.shape[0] - st.iv[40] < room:  # I_WSENT_N, I_WRECV_N
                return False
    SR = X.SR
    if SR.exch.shape[0] - SR.iv[6] < per:  # S_EXCH_N
        return False
    return True


@njit(cache=True, nogil=True)
def run_chunk(X, k0, k1):
    """Steps k0..k1-1; (status, next step). STOP_ROOM: drain the log / grow the buffers and call
    again; STOP_FMU: iv[X_FMU_CODE] says which robot's which call failed; STOP_POOL: the bus
    model's frame pool or timer table overflowed."""
    k = k0
    while k < k1:
        if not _room(X):
            X.iv[X_K] = k
            return STOP_ROOM, k
        ok = lock_step(X, k)
        k += 1
        X.iv[X_K] = k
        if X.iv[X_FMU_CODE] == -2:
            return STOP_POOL, k
        if not ok:
            return STOP_FMU, k
    return STOP_DONE, k
