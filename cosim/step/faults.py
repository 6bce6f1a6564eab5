"""The fault manipulator, compiled: between the nodes, the plant bridge and the bus.

The rules of the scenario's ``[faults]`` (the former `cosim.faults.FaultInjector`, its
docstring): at **enqueue** (`fault_send`) a fixed or random extra delay in steps,
duplication, reordering (a frame waits for the next frame of its ID and goes after it),
silence (a node's frames never reach the bus); at **delivery** (`fault_deliver`) loss (the
frame took its bus time, nobody gets it, it is not logged) and a bit flip in a copy of the
payload; at the **step start** (`fault_begin_step`) silences start and end and babbling
nodes queue their frames; at the **step end** (`fault_end_step`) reordered frames whose
successor never came go out. Foreign weight arrays (valid, stale, incomplete, corrupted,
non-finite) are built in Python between two phases of the step start
(`cosim.step.faultview.FaultManipulator.inject`), because they draw from the normal
distribution, which is drawn by numpy itself in the same stream (`cosim.step.pcg`).

Every frame the manipulator lets through, delays, duplicates or creates is appended to a
queue (`Frames`, with its time and origin) that the caller moves into its bus in order: the
lockstep chunk into the bus model, a real-time process into its send heap.

Random decisions come from one PCG64 stream seeded from ``run.seed`` (a separate stream),
drawn in simulation order through a block of 4096 uniforms, as before: the same scenario and
seed give bit-identical runs.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from wmr_cosim.bus.compiled.frames import frames_append

from .events import ev_add
from .pcg import next_double, uint8_full

__all__ = ["FaultState", "fault_send", "fault_deliver", "fault_begin_step", "fault_end_step", "fault_totals", "fault_observe",
           "INJECTED", "F_OFF_CHANGED"]

INJECTED = ("lost", "corrupted", "delayed", "duplicated", "reordered", "silenced")
C_LOST, C_CORRUPTED, C_DELAYED, C_DUPLICATED, C_REORDERED, C_SILENCED = range(6)
# FaultState.iv
(F_K_START, F_K_STOP, F_DT_NS, F_ANY_SEND, F_ANY_DELIVER, F_UPOS, F_N_SIL, F_N_BAB, F_N_HELD, F_HELD_SEQ,
 F_INJECTED_FRAMES, F_CORR_N, F_OFF_CHANGED, F_BRS_FLAGS, F_CORR_LOST) = range(15)
N_FIV = 15
# FaultState.bab columns
B_ID, B_DLC, B_PAYLOAD, B_K0, B_T_STOP, B_PERIOD, B_NEXT, B_PENDING, B_N, B_DELIVERED = range(10)
PAYLOAD_RANDOM, PAYLOAD_ZEROS, PAYLOAD_ONES = range(3)
# FaultState.held columns
H_FID, H_ORIGIN, H_T, H_K, H_FLAGS, H_DLEN, H_SEQ, H_USED = range(8)
# event codes (texts: cosim.step.faultview)
EV_SILENT, EV_BACK, EV_BABBLE_START, EV_BABBLE_STOP = range(20, 24)
SIDE_CONTROLLER, SIDE_PLANT = 0, 1
WEIGHT_KIND = 3  # KINDS index of "weight"
UBLOCK = 4096


class FaultState(NamedTuple):
    iv: np.ndarray  # int64[N_FIV]
    pcg: np.ndarray  # uint64[6]: the PCG64 state (cosim.step.pcg)
    ubuf: np.ndarray  # float64[4096]: the current block of uniforms (iv[F_UPOS] used)
    kind: np.ndarray  # int8[2048]: KINDS index of an ID (-1: not a kind the manipulator acts on)
    p: np.ndarray  # float64[4, 5]: loss, bit flip, duplicate, reorder probability per kind
    d: np.ndarray  # int64[2, 5]: fixed and random extra delay [steps] per kind
    counts: np.ndarray  # int64[6, 5]: INJECTED x KINDS
    sil: np.ndarray  # int64[S, 4]: side, robot, first step, stop step
    offline: np.ndarray  # uint8[2, R]: (controller, plant) side of each robot off the bus
    bab: np.ndarray  # int64[B, 10]: the babbling nodes (B_* columns)
    bab_rate: np.ndarray  # float64[B]: their rate [Hz] (for the event text)
    held: np.ndarray  # int64[H, 8]: reordered frames waiting for their successor (H_* columns)
    held_data: np.ndarray  # uint8[H, 64]
    cap_robot: np.ndarray  # int64[2048]: WSEG ID of a robot whose arrays are captured -> slot, else -1
    cap_iv: np.ndarray  # int64[C, 3]: seq (-1 none), frames, complete frames
    cap_frames: np.ndarray  # uint8[C, max_count, 64]: the exchange being captured
    cap_complete: np.ndarray  # uint8[C, max_count, 64]: the last complete exchange
    corrupted: np.ndarray  # int64[cap, 2]: (sender, seq) of weight frames with a flipped bit
    flip: np.ndarray  # uint8[64]: the flipped copy of a frame's data
    robot: np.ndarray  # int16[2048]: robot of an ID in the catalog (-1 none)
    wl: np.ndarray  # int64[8]: WSEG header: seq shift, seq mask, header bytes, index shift, index mask,
    #                 count shift, count mask, max count


@njit(cache=True, nogil=True, _nrt=False)
def _u(F):
    """The next uniform [0, 1) from the block (a new block of 4096 when it is used up)."""
    pos = F.iv[F_UPOS]
    if pos >= F.ubuf.shape[0]:
        for i in range(F.ubuf.shape[0]):
            F.ubuf[i] = next_double(F.pcg)
        pos = 0
    F.iv[F_UPOS] = pos + 1
    return F.ubuf[pos]


@njit(cache=True, nogil=True, _nrt=False)
def _kind(F, fid):
    return F.kind[fid] if 0 <= fid < 2048 else -1


@njit(cache=True, nogil=True, _nrt=False)
def _held_find(F, fid):
    for h in range(F.held.shape[0]):
        if F.held[h, H_USED] and F.held[h, H_FID] == fid:
            return h
    return -1


@njit(cache=True, nogil=True, _nrt=False)
def _release_held(F, fid, t_ns, q):
    if F.iv[F_N_HELD] == 0:
        return
    h = _held_find(F, fid)
    if h < 0:
        return
    H = F.held[h]
    t = H[H_T] if H[H_T] > t_ns else t_ns
    frames_append(q, H[H_FID], H[H_FLAGS], H[H_DLEN], F.held_data[h], H[H_ORIGIN], 0, t)
    H[H_USED] = 0
    F.iv[F_N_HELD] -= 1


@njit(cache=True, nogil=True, _nrt=False)
def fault_send(F, origin, fid, flags, dlen, data, t_ns, q):
    """A frame handed to the bus by a node (origin r >= 0) or the plant side (-1): what the bus
    gets goes into q (nothing, the frame, the frame later, a held frame, a duplicate)."""
    ki = _kind(F, fid)
    if origin >= 0 and F.offline[SIDE_CONTROLLER, origin]:
        if ki >= 0:
            F.counts[C_SILENCED, ki] += 1
        return
    k = t_ns // F.iv[F_DT_NS]
    if ki < 0 or not F.iv[F_ANY_SEND] or not (F.iv[F_K_START] <= k < F.iv[F_K_STOP]):
        _release_held(F, fid, t_ns, q)
        frames_append(q, fid, flags, dlen, data, origin, 0, t_ns)
        return
    extra = F.d[0, ki]
    if F.d[1, ki]:
        extra += np.int64(_u(F) * (F.d[1, ki] + 1))
    if extra:
        F.counts[C_DELAYED, ki] += 1
        t_ns += extra * F.iv[F_DT_NS]
    if F.p[3, ki] and _held_find(F, fid) < 0 and _u(F) < F.p[3, ki]:
        F.counts[C_REORDERED, ki] += 1
        for h in range(F.held.shape[0]):
            if not F.held[h, H_USED]:
                H = F.held[h]
                H[H_FID], H[H_ORIGIN], H[H_T], H[H_K] = fid, origin, t_ns, k
                H[H_FLAGS], H[H_DLEN], H[H_USED] = flags, dlen, 1
                F.iv[F_HELD_SEQ] += 1
                H[H_SEQ] = F.iv[F_HELD_SEQ]
                for j in range(dlen):
                    F.held_data[h, j] = data[j]
                F.iv[F_N_HELD] += 1
                return
        return  # (no slot: cannot happen, one per ID and the table holds every ID the kinds have)
    frames_append(q, fid, flags, dlen, data, origin, 0, t_ns)
    _release_held(F, fid, t_ns, q)
    if F.p[2, ki] and _u(F) < F.p[2, ki]:
        F.counts[C_DUPLICATED, ki] += 1
        frames_append(q, fid, flags, dlen, data, origin, 0, t_ns)


@njit(cache=True, nogil=True, _nrt=False)
def _babble(F, i, t_ns, q):
    b = F.bab[i]
    n = b[B_DLC]
    buf = F.flip
    if b[B_PAYLOAD] == PAYLOAD_RANDOM:
        uint8_full(F.pcg, buf, n)
    else:
        v = 0xFF if b[B_PAYLOAD] == PAYLOAD_ONES else 0
        for j in range(n):
            buf[j] = v
    b[B_PENDING] = 1
    b[B_NEXT] = t_ns + b[B_PERIOD]
    b[B_N] += 1
    frames_append(q, b[B_ID], F.iv[F_BRS_FLAGS], n, buf, -3 - i, 0, t_ns)


@njit(cache=True, nogil=True, _nrt=False)
def _capture(F, c, dlen, data):
    """Keep the frames of the robot's last complete exchange (for stale replays)."""
    wl = F.wl
    hb = wl[2]
    if dlen != 64:
        return
    h = np.int64(0)
    for j in range(hb):
        h |= np.int64(data[j]) << (8 * j)
    seq = (h >> wl[0]) & wl[1]
    index = (h >> wl[3]) & wl[4]
    count = (h >> wl[5]) & wl[6]
    if not (1 <= count <= wl[7] and index < wl[7]):
        return
    iv = F.cap_iv[c]
    if iv[0] != seq:
        iv[0] = seq
        iv[1] = 0
    n = iv[1]
    if n < F.cap_frames.shape[1]:
        for j in range(64):
            F.cap_frames[c, n, j] = data[j]
        iv[1] = n + 1
    if iv[1] >= count and index < count:
        for m in range(iv[1]):
            for j in range(64):
                F.cap_complete[c, m, j] = F.cap_frames[c, m, j]
        iv[2] = iv[1]


@njit(cache=True, nogil=True, _nrt=False)
def fault_deliver(F, E, origin, fid, dlen, data, k, t_ns, q):
    """A frame whose transmission ended at t_ns in step k: 0 lost, 1 delivered as it is,
    2 delivered with one bit flipped (the copy in F.flip). A babbler queues its next frame."""
    if origin <= -3 and -3 - origin < F.bab.shape[0]:  # a babbling node (a Network FMU: ORIGIN_BASE - j)
        i = -3 - origin
        b = F.bab[i]
        b[B_PENDING] = 0
        b[B_DELIVERED] += 1
        if b[B_NEXT] < b[B_T_STOP]:
            _babble(F, i, b[B_NEXT] if b[B_NEXT] > t_ns else t_ns, q)
        else:
            ev_add(E, t_ns, EV_BABBLE_STOP, b[B_ID], b[B_DELIVERED], 0, 0, 0.0, 0.0, 0.0)
    ki = _kind(F, fid)
    if origin >= 0 and 0 <= fid < 2048 and F.cap_robot[fid] >= 0:
        _capture(F, F.cap_robot[fid], dlen, data)
    if ki < 0 or not F.iv[F_ANY_DELIVER] or not (F.iv[F_K_START] <= k < F.iv[F_K_STOP]):
        return 1
    if F.p[0, ki] and _u(F) < F.p[0, ki]:
        F.counts[C_LOST, ki] += 1
        return 0
    if F.p[1, ki] and _u(F) < F.p[1, ki]:
        F.counts[C_CORRUPTED, ki] += 1
        n_bits = 8 * dlen
        if n_bits:
            bit = np.int64(_u(F) * n_bits)
            if bit > n_bits - 1:
                bit = n_bits - 1
            for j in range(dlen):
                F.flip[j] = data[j]
            F.flip[bit // 8] ^= np.uint8(1 << (bit % 8))
            if ki == WEIGHT_KIND:  # remember which array the flipped frame belonged to (header as sent)
                wl = F.wl
                h = np.int64(0)
                for j in range(wl[2]):
                    h |= np.int64(data[j]) << (8 * j)
                c = F.iv[F_CORR_N]
                if c < F.corrupted.shape[0]:
                    F.corrupted[c, 0] = F.robot[fid]
                    F.corrupted[c, 1] = (h >> wl[0]) & wl[1]
                    F.iv[F_CORR_N] = c + 1
                else:
                    F.iv[F_CORR_LOST] += 1
            return 2
    return 1


@njit(cache=True, nogil=True, _nrt=False)
def fault_begin_step(F, E, k, q):
    """Step k begins: silences start and end (F.offline; iv[F_OFF_CHANGED] set), babblers start."""
    dt_ns = F.iv[F_DT_NS]
    t0 = k * dt_ns
    for s in range(F.iv[F_N_SIL]):
        side, r, ka, kb = F.sil[s, 0], F.sil[s, 1], F.sil[s, 2], F.sil[s, 3]
        want = 1 if ka <= k < kb else 0
        if want != F.offline[side, r]:
            F.offline[side, r] = want
            F.iv[F_OFF_CHANGED] = 1
            ev_add(E, k, EV_SILENT if want else EV_BACK, side, r, 0, 0, 0.0, 0.0, 0.0)
    for i in range(F.iv[F_N_BAB]):
        b = F.bab[i]
        if k == b[B_K0]:
            ev_add(E, k, EV_BABBLE_START, b[B_ID], i, 0, 0, F.bab_rate[i], 0.0, 0.0)
        if not b[B_PENDING] and k >= b[B_K0] and b[B_NEXT] < b[B_T_STOP] and b[B_NEXT] < t0 + dt_ns:
            _babble(F, i, b[B_NEXT] if b[B_NEXT] > t0 else t0, q)


@njit(cache=True, nogil=True, _nrt=False)
def fault_end_step(F, k, q):
    """Reordered frames whose successor never came: out at the end of the next step, in the order
    they were held."""
    if F.iv[F_N_HELD] == 0:
        return
    t_end = (k + 1) * F.iv[F_DT_NS]
    while True:
        best = -1
        for h in range(F.held.shape[0]):
            if F.held[h, H_USED] and F.held[h, H_K] < k and (best < 0 or F.held[h, H_SEQ] < F.held[best, H_SEQ]):
                best = h
        if best < 0:
            return
        H = F.held[best]
        frames_append(q, H[H_FID], H[H_FLAGS], H[H_DLEN], F.held_data[best], H[H_ORIGIN], 0, t_end)
        H[H_USED] = 0
        F.iv[F_N_HELD] -= 1


@njit(cache=True, nogil=True, _nrt=False)
def fault_totals(F, out):
    """lost, corrupted, delayed, duplicated, reordered, silenced, babble frames, injected frames."""
    for c in range(6):
        s = 0
        for ki in range(F.counts.shape[1]):
            s += F.counts[c, ki]
        out[c] = s
    b = 0
    for i in range(F.iv[F_N_BAB]):
        b += F.bab[i, B_DELIVERED]
    out[6] = b
    out[7] = F.iv[F_INJECTED_FRAMES]


@njit(cache=True, nogil=True, _nrt=False)
def fault_observe(F, fid, dlen, data):
    """A frame another process sent, as this one received it (real time: the weight frames a stale
    replay repeats are captured where they arrive)."""
    if 0 <= fid < 2048 and F.cap_robot[fid] >= 0:
        _capture(F, F.cap_robot[fid], dlen, data)
