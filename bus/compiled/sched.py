"""The bus model, compiled: `bus.timing.BusScheduler` (one wire) and `bus.network.BusNetwork`
(several wires) as arrays and callback-free nopython functions (docs/compiled-step.md, "The bus
model's event loop").

The caller drives the step::

    sched_begin_step(S)
    while True:
        ev = sched_next(S, out)         # EV_DELIVERY: out = pool index, wire, t_start, t_done
        if ev == EV_END: break          # EV_TIMER:    out = node mask, step, t_ns
        ... react: sched_enqueue(S, ...) at t_done (or the timer's t), sched_add_timer(S, ...)
        sched_release(S, idx)           # after a delivery has been handled
    sched_end_step(S)                   # k += 1

What a reaction queues competes from then on in the same step, as what `on_delivery`/`on_timer`
queue in the Python. The rules are those of the Python models, decision by decision:

* **Scheduler mode** (`network=False`, one wire; `BusScheduler.advance`): a frame that crossed the
  previous step's end is delivered first (if it is still on the wire at this step's end, nothing
  else happens in the step: no timer, no arbitration). Then, while the bus time `now` is before
  the step end: due timers fire one by one (time <= `now`: a timer that falls in a transmission
  fires after that frame's delivery), future frames sent by `now` become ready, the lowest
  (ID, seqno) starts; an idle wire waits for the next future frame or timer. Timers of several
  nodes for the same (time, step), added one after the other while the entry is pending, share
  one entry (a node mask).
* **Network mode** (`network=True`; `BusNetwork.advance`): one event loop over every wire: the
  earliest of (a frame's end on any wire, a timer, an idle wire's arbitration); at equal times
  deliveries (by end, then start order) before timers before arbitrations (lower wire first).
  Timers fire exactly at their time, also during a transmission, and are not merged. A frame may
  stay on its wire for several steps. SYNC (route -1) goes on every step-carrying wire, one pool
  entry each.

Heap keys are (ID, seqno) for ready frames, (t_enqueue, seqno) for frames sent after the step
start, (t, seqno) for timers; seqno is one counter over all wires (the Python has one per wire:
the order within a wire is the same). Frame times and bits per data length come from
`bus.timing.frame_time_ns`/`frame_bits` (the table is filled by calling them), 11-bit timing for
every frame as in the Python. IDs outside 0..2047 count as the last ("other") kind and travel on
wire 0, as `cosim.assembly.make_network`'s route sends them.

Codes, not exceptions: `sched_enqueue` returns -1 when the pool is full, -2 for a data length
the bus cannot carry (> 64, or > 8 on classic CAN; the Python raises at the frame's arbitration);
`sched_add_timer` returns -1 when the timer table is full, -2 for a node outside 0..62.

Observation: one row of `obs` per delivery (OB_* columns: kind index, ID, wire, origin,
t_enqueue, t_start, t_done, data bytes 0..7 as a little-endian int64, bytes past dlen 0): what
`BusSeries` and the logs need. A full buffer drops the row and counts it in `ctr[C_OBS_LOST]`
(the statistics still count the frame); the caller drains it between chunks (`obs_rows`,
`obs_clear`) and sizes it as `max_deliveries_per_step(...)` times the chunk's steps, so that
nothing is dropped. `obs_capacity=0` switches observation off (nothing counted as lost).
"""
from __future__ import annotations

from typing import Callable, Mapping, NamedTuple, Sequence

import numpy as np
from numba import njit, typeof, types
from numba.core.types import int64, none

from ..timing import frame_bits, frame_time_ns
from .heap import _hpop, _hpush, _hremove

__all__ = ["Sched", "make_sched", "kind_table", "route_table", "max_deliveries_per_step",
           "sched_enqueue", "sched_add_timer", "sched_begin_step", "sched_next", "sched_release", "sched_end_step",
           "sched_drop",
           "sched_pending", "sched_busy_ns", "sched_wire_busy_ns", "obs_clear",
           "pending", "busy_ns",
           "EV_END", "EV_DELIVERY", "EV_TIMER"]

EV_END, EV_DELIVERY, EV_TIMER = 0, 1, 2
N_IDS = 2048
MAX_DATA = 64

# column and index names; the last name of each group is the group's size
(CF_STEP, CF_NWIRES, CF_NETWORK, CF_NKINDS, CF_NOMINAL, CF_DATA, CF_BRS, CF_FD, CF_POOL, CF_TIMERS, CF_OBS, CF_EXACT,
 N_CFG) = range(13)
# frame-time table columns: dlen + FT_COLS * variant; variant 0 = every frame in the bus's format with
# an 11-bit ID (BusScheduler's rule); with exact formats (CF_EXACT) 1 + _variant(flags): the frame's own
FT_COLS = MAX_DATA + 1
N_VARIANTS = 7  # 0, then (FD BRS, FD, classic) x (11-bit, 29-bit)
(C_K, C_SEQ, C_DSEQ, C_TSEQ, C_TLAST, C_PHASE, C_NOW, C_FREE_N, C_TFREE_N, C_MAX_BACKLOG, C_OBS_N, C_OBS_LOST,
 N_CTR) = range(13)
PH_IDLE, PH_START, PH_LOOP, PH_END = range(4)  # ctr[C_PHASE]
P_FID, P_FLAGS, P_DLEN, P_ORIGIN, P_WIRE, P_STATE, P_T_ENQ, P_SEQ, P_T_START, P_T_DONE, P_DSEQ, N_POOL = range(12)
PS_FREE, PS_QUEUED, PS_WIRE, PS_DONE = range(4)  # pool[:, P_STATE]; PS_DONE: delivered, not yet released
W_BUS_FREE, W_ON_WIRE, W_ARB, W_MAX_BACKLOG, N_WIRE = range(5)
ST_FRAMES, ST_BITS, ST_BUSY, ST_LAT_SUM, ST_LAT_MAX, ST_LAT_STEPS, N_STAT = range(7)
TM_T, TM_SEQ, TM_MASK, TM_STEP, N_TIMER = range(5)
OB_KIND, OB_FID, OB_WIRE, OB_ORIGIN, OB_T_ENQ, OB_T_START, OB_T_DONE, OB_DATA8, OB_DLEN, N_OBS = range(10)
OBS_NAMES = ("kind", "fid", "wire", "origin", "t_enq", "t_start", "t_done", "data8", "dlen")


class Sched(NamedTuple):
    """The bus model's arrays (P pool slots, W wires, K kinds, T timers, O observation rows).

    Heap rows: wire w's ready frames in row w, its future frames in row W + w, the timers in row
    2W; an entry is (key, seqno, slot)."""
    cfg: np.ndarray  # int64[N_CFG]
    ctr: np.ndarray  # int64[N_CTR]
    ft: np.ndarray  # int64[2, 65 * N_VARIANTS]: frame time [ns] (row 0) and bits (row 1) per data length and variant
    ids: np.ndarray  # int16[2, 2048]: kind index (row 0) and wire (row 1, -1: every sync wire) per 11-bit ID
    sync_wires: np.ndarray  # int16[n]
    pool: np.ndarray  # int64[P, N_POOL]: P_* columns
    data: np.ndarray  # uint8[P, 64]: the frames' data (zero past dlen)
    free: np.ndarray  # int32[P]: free pool slots, ctr[C_FREE_N] of them
    heap: np.ndarray  # int64[2W + 1, max(P, T), 3]
    heap_n: np.ndarray  # int64[2W + 1]
    wires: np.ndarray  # int64[W, N_WIRE]: W_* columns; W_ON_WIRE, W_ARB -1 for none
    stats: np.ndarray  # int64[W, K, N_STAT]
    timers: np.ndarray  # int64[T, N_TIMER]
    tm_free: np.ndarray  # int32[T]: free timer slots, ctr[C_TFREE_N] of them
    obs: np.ndarray  # int64[O, N_OBS]: OB_* columns, ctr[C_OBS_N] rows


def kind_table(kinds: Mapping[int, str]) -> tuple[np.ndarray, list[str]]:
    """(kind_of_id int16[2048], kind names) numbered as `BusScheduler` does: sorted, "other" last."""
    names = sorted(set(kinds.values())) + ["other"]
    idx = {k: i for i, k in enumerate(names)}
    tab = np.full(N_IDS, len(names) - 1, np.int16)
    for fid, k in kinds.items():
        if not 0 <= fid < N_IDS:
            raise ValueError(f"kind table: {fid:#x} is not an 11-bit ID")
        tab[fid] = idx[k]
    return tab, names


def route_table(route: Callable[[int], int | None]) -> np.ndarray:
    """int16[2048] of a `BusNetwork` route function (None, i.e. SYNC: -1)."""
    out = np.zeros(N_IDS, np.int16)
    for fid in range(N_IDS):
        w = route(fid)
        out[fid] = -1 if w is None else w
    return out


def max_deliveries_per_step(step_ns: int, nominal_bitrate: int, data_bitrate: int, brs: bool = True,
                            fd: bool = True, n_wires: int = 1) -> int:
    """A safe bound of deliveries (observation rows) in one step: per wire one frame that ends in
    the step after crossing into it, then frames back to back, each at least the shortest frame."""
    shortest = min(frame_time_ns(n, nominal_bitrate, data_bitrate, fd, brs) for n in range(MAX_DATA + 1 if fd else 9))
    return n_wires * (1 + int(step_ns) // shortest)


def make_sched(n_wires: int, step_ns: int, nominal_bitrate: int, data_bitrate: int, brs: bool, fd: bool,
               kind_of_id: np.ndarray, n_kinds: int, route: np.ndarray | None, sync_wires: Sequence[int],
               pool_capacity: int, timer_capacity: int, obs_capacity: int, network: bool | None = None,
               exact_formats: bool = False) -> Sched:
    """A bus model in its initial state (k = 0). `network` defaults to n_wires > 1; one wire with
    `network=True` follows the BusNetwork rules. `route` None: every frame on wire 0.
    `exact_formats`: each frame is timed in its own format (its flags: CAN FD with or without BRS,
    or classic CAN; an 11- or 29-bit ID; `bus.timing.frame_time_ns`), not in the bus's with an
    11-bit ID (the rule of BusScheduler, the default); the co-simulation sets it when Network FMUs,
    whose frames may be of any format, are on the bus."""
    network = n_wires > 1 if network is None else bool(network)
    if step_ns <= 0 or n_wires < 1 or (n_wires > 1 and not network):
        raise ValueError("make_sched: step_ns > 0, and several wires only in network mode")
    kind_of_id = np.asarray(kind_of_id, np.int16)
    route = np.zeros(N_IDS, np.int16) if route is None else np.asarray(route, np.int16)
    sync = np.asarray(list(sync_wires), np.int16)
    if kind_of_id.shape != (N_IDS,) or route.shape != (N_IDS,) or kind_of_id.min() < 0 or kind_of_id.max() >= n_kinds:
        raise ValueError("make_sched: kind_of_id and route are int16[2048], kinds in 0..n_kinds-1")
    if route.max() >= n_wires or route.min() < -1 or (sync.size and (sync.min() < 0 or sync.max() >= n_wires)):
        raise ValueError("make_sched: routes and sync wires must name wires")
    if network and route.min() < 0 and not sync.size:
        raise ValueError("make_sched: frames routed to every sync wire, but there is none")
    W, P, T, O = int(n_wires), int(pool_capacity), int(timer_capacity), int(obs_capacity)
    ft = np.zeros((2, FT_COLS * N_VARIANTS), np.int64)
    for n in range(MAX_DATA + 1 if fd else 9):
        ft[0, n] = frame_time_ns(n, int(nominal_bitrate), int(data_bitrate), bool(fd), bool(brs))
        ft[1, n] = frame_bits(n, bool(fd))
    for v in range(N_VARIANTS - 1):
        ext, kind = v >= 3, v % 3  # kind 0: FD with BRS, 1: FD, 2: classic (up to 8 bytes)
        for n in range(MAX_DATA + 1 if kind < 2 else 9):
            c = n + FT_COLS * (1 + v)
            ft[0, c] = frame_time_ns(n, int(nominal_bitrate), int(data_bitrate), kind < 2, kind == 0, ext)
            ft[1, c] = frame_bits(n, kind < 2, ext)
    cfg = np.array([step_ns, W, network, n_kinds, nominal_bitrate, data_bitrate, brs, fd, P, T, O,
                    bool(exact_formats)], np.int64)
    ctr = np.zeros(N_CTR, np.int64)
    ctr[C_TLAST] = -1
    ctr[C_FREE_N] = P
    ctr[C_TFREE_N] = T
    wires = np.zeros((W, N_WIRE), np.int64)
    wires[:, W_ON_WIRE] = wires[:, W_ARB] = -1
    return Sched(cfg, ctr, ft, np.stack([kind_of_id, route]), sync, np.zeros((P, N_POOL), np.int64),
                 np.zeros((P, MAX_DATA), np.uint8), np.arange(P - 1, -1, -1, dtype=np.int32),
                 np.zeros((2 * W + 1, max(P, T, 1), 3), np.int64), np.zeros(2 * W + 1, np.int64), wires,
                 np.zeros((W, int(n_kinds), N_STAT), np.int64), np.zeros((T, N_TIMER), np.int64),
                 np.arange(T - 1, -1, -1, dtype=np.int32), np.zeros((O, N_OBS), np.int64))


# -- compilation ------------------------------------------------------------------------------------
# No function here allocates, so none needs numba's reference counting: `_nrt=False` saves an
# incref and a decref of each of the 15 arrays of `S` at every call that is not inlined (atomic
# operations through a function pointer; measured with benchmarks/bench_sched.py: about 3x fewer
# ns per frame). The public functions have explicit signatures: numba otherwise compiles one
# specialization per distinct integer literal a caller passes (sched_enqueue(S, 0x10, 0, 4, ...)
# and sched_enqueue(S, 0x20, 0, 8, ...) would be two compilations of a second each); with them,
# literals are cast to int64 and everything compiles (or loads from the cache) once, at import.
# Inside, helpers get no literal arguments for the same reason (np.int64(0), not 0).
# The helpers of the step's hot path (sched_next and what it calls, sched_enqueue, sched_release)
# are inline="always": a call that is not inlined passes every field of every array of `S` as
# its own argument (131-141 scalars), and the lockstep step makes about 30 such calls a step
# (docs/compiled-step.md, "Calls"). The public functions still compile for Python callers.
_JIT = dict(cache=True, nogil=True, _nrt=False)
_INLINE = dict(_JIT, inline="always")
_ST = typeof(make_sched(1, 1, 1, 1, True, True, np.zeros(N_IDS, np.int16), 1, None, [0], 1, 1, 1))


def _sig(ret, *args):
    return ret(_ST, *args)


_sig_enqueue = int64(_ST, int64, int64, int64, types.Array(types.uint8, 1, "A"), int64, int64)  # data: writable
_sig_out = int64(_ST, types.Array(types.int64, 1, "A"))


# -- binary heaps (bus/compiled/heap.py) ------------------------------------------------------

# -- frames and timers in --------------------------------------------------------------------------

@njit(**_INLINE)
def _mark(S, w):
    """BusNetwork._mark: an idle wire's next arbitration (once it is free and a frame is queued)."""
    wr = S.wires[w]
    if wr[W_ON_WIRE] >= 0:
        return
    W = S.cfg[CF_NWIRES]
    a = max(wr[W_BUS_FREE], S.ctr[C_K] * S.cfg[CF_STEP])
    if S.heap_n[w] > 0:
        wr[W_ARB] = a
    elif S.heap_n[W + w] > 0:
        wr[W_ARB] = max(a, S.heap[W + w, 0, 0])


@njit(**_JIT)
def _ft_col(S, flags, dlen):
    """The frame-time table column of a frame (module docstring of make_sched: exact_formats)."""
    if S.cfg[CF_EXACT] == 0:
        return dlen
    if flags & 1:  # FL_FD
        v = 0 if flags & 2 else 1  # FL_BRS
    else:
        v = 2 if dlen <= 8 else 1  # (a classic frame of more than 8 bytes: the bus refuses it on classic CAN)
    if flags & 8:  # FL_EXT
        v += 3
    return dlen + FT_COLS * (1 + v)


@njit(_sig_enqueue, **_INLINE)
def sched_enqueue(S, fid, flags, dlen, data, origin, t_ns):
    """Queue a frame (the first dlen bytes of data) sent at t_ns: its pool index (SYNC on several
    wires: the first copy's), -1 pool full, -2 a data length the bus cannot carry."""
    if dlen < 0 or dlen > MAX_DATA or (S.cfg[CF_FD] == 0 and dlen > 8):
        return -2
    net = S.cfg[CF_NETWORK] != 0
    w0 = 0
    n = 1
    if net:
        w0 = S.ids[1, fid] if 0 <= fid < N_IDS else 0
        if w0 < 0:
            n = S.sync_wires.shape[0]
    c = S.ctr
    if c[C_FREE_N] < n:
        return -1
    W = S.cfg[CF_NWIRES]
    first = -1
    for j in range(n):
        w = np.int64(w0) if w0 >= 0 else np.int64(S.sync_wires[j])
        c[C_FREE_N] -= 1
        x = np.int64(S.free[c[C_FREE_N]])
        p = S.pool[x]
        c[C_SEQ] += 1
        p[P_FID], p[P_FLAGS], p[P_DLEN], p[P_ORIGIN], p[P_WIRE] = fid, flags, dlen, origin, w
        p[P_STATE], p[P_T_ENQ], p[P_SEQ], p[P_T_START], p[P_T_DONE] = PS_QUEUED, t_ns, c[C_SEQ], 0, 0
        row = S.data[x]
        for b in range(dlen):
            row[b] = data[b]
        for b in range(dlen, MAX_DATA):
            row[b] = 0
        if t_ns <= c[C_K] * S.cfg[CF_STEP]:
            _hpush(S.heap, S.heap_n, w, np.int64(fid), c[C_SEQ], x)
        else:
            _hpush(S.heap, S.heap_n, W + w, np.int64(t_ns), c[C_SEQ], x)
        if net:
            _mark(S, w)
        if j == 0:
            first = x
    return first


@njit(_sig(int64, int64, int64, int64), **_JIT)
def sched_add_timer(S, t_ns, node, step):
    """A timer: EV_TIMER (1 << node, step, t_ns) at bus time t_ns. 0, -1 table full, -2 bad node.
    Scheduler mode merges it into the last added entry if that is pending with the same (t, step)."""
    if node < 0 or node > 62:
        return -2
    c = S.ctr
    last = c[C_TLAST]
    if S.cfg[CF_NETWORK] == 0 and last >= 0 and S.timers[last, TM_T] == t_ns and S.timers[last, TM_STEP] == step:
        S.timers[last, TM_MASK] |= np.int64(1) << node
        return 0
    if c[C_TFREE_N] < 1:
        return -1
    c[C_TFREE_N] -= 1
    x = np.int64(S.tm_free[c[C_TFREE_N]])
    c[C_TSEQ] += 1
    tm = S.timers[x]
    tm[TM_T], tm[TM_SEQ], tm[TM_MASK], tm[TM_STEP] = t_ns, c[C_TSEQ], np.int64(1) << node, step
    c[C_TLAST] = x
    _hpush(S.heap, S.heap_n, 2 * S.cfg[CF_NWIRES], np.int64(t_ns), c[C_TSEQ], x)
    return 0


# -- events out ------------------------------------------------------------------------------------

@njit(**_INLINE)
def _pop_timer(S, out):
    x = _hpop(S.heap, S.heap_n, 2 * S.cfg[CF_NWIRES])
    c = S.ctr
    if c[C_TLAST] == x:
        c[C_TLAST] = -1  # fired: no longer a merge target
    tm = S.timers[x]
    out[0], out[1], out[2], out[3] = tm[TM_MASK], tm[TM_STEP], tm[TM_T], 0
    S.tm_free[c[C_TFREE_N]] = x
    c[C_TFREE_N] += 1
    return EV_TIMER


@njit(**_INLINE)
def _deliver(S, x, w, out):
    """BusScheduler._record and the observer row; out for EV_DELIVERY."""
    p = S.pool[x]
    fid = p[P_FID]
    i = S.ids[0, fid] if 0 <= fid < N_IDS else S.cfg[CF_NKINDS] - 1
    t, start, done, dl = p[P_T_ENQ], p[P_T_START], p[P_T_DONE], p[P_DLEN]
    step = S.cfg[CF_STEP]
    lat = done - t
    st = S.stats[w, i]
    st[ST_FRAMES] += 1
    col = _ft_col(S, p[P_FLAGS], dl)
    st[ST_BITS] += S.ft[1, col]
    st[ST_BUSY] += S.ft[0, col]
    st[ST_LAT_SUM] += lat
    if lat > st[ST_LAT_MAX]:
        st[ST_LAT_MAX] = lat
    steps = done // step - t // step
    if done % step == 0:
        steps -= 1  # ending exactly on the boundary still belongs to the earlier step
    if steps > st[ST_LAT_STEPS]:
        st[ST_LAT_STEPS] = steps
    p[P_STATE] = PS_DONE
    c = S.ctr
    cap = S.obs.shape[0]
    if cap > 0:
        j = c[C_OBS_N]
        if j < cap:
            v = np.int64(0)
            for b in range(8):
                v |= np.int64(S.data[x, b]) << (8 * b)
            o = S.obs[j]
            o[OB_KIND], o[OB_FID], o[OB_WIRE], o[OB_ORIGIN] = i, fid, w, p[P_ORIGIN]
            o[OB_T_ENQ], o[OB_T_START], o[OB_T_DONE], o[OB_DATA8] = t, start, done, v
            o[OB_DLEN] = dl
            c[C_OBS_N] = j + 1
        else:
            c[C_OBS_LOST] += 1
    out[0], out[1], out[2], out[3] = x, w, start, done
    return EV_DELIVERY


@njit(_sig(int64, int64), **_INLINE)
def sched_release(S, idx):
    """Free the pool slot of a delivery the caller has handled: 0, or -1 if idx is not one."""
    if idx < 0 or idx >= S.pool.shape[0] or S.pool[idx, P_STATE] != PS_DONE:
        return -1
    S.pool[idx, P_STATE] = PS_FREE
    S.free[S.ctr[C_FREE_N]] = idx
    S.ctr[C_FREE_N] += 1
    return 0


@njit(_sig(int64, int64), **_JIT)
def sched_drop(S, idx):
    """Take a queued frame (not on a wire) out of the model undelivered: a Network FMU's frame that
    lost arbitration under DISCARD_AND_NOTIFY. 0, or -1 if idx is not a queued frame."""
    if idx < 0 or idx >= S.pool.shape[0] or S.pool[idx, P_STATE] != PS_QUEUED:
        return -1
    W = S.cfg[CF_NWIRES]
    w = S.pool[idx, P_WIRE]
    for row in (w, W + w):
        for i in range(S.heap_n[row]):
            if S.heap[row, i, 2] == idx:
                _hremove(S.heap, S.heap_n, row, i)
                S.pool[idx, P_STATE] = PS_FREE
                S.free[S.ctr[C_FREE_N]] = idx
                S.ctr[C_FREE_N] += 1
                if S.cfg[CF_NETWORK] != 0:
                    _mark(S, w)
                return 0
    return -1


@njit(**_INLINE)
def _start(S, w, now):
    """Future frames of wire w sent by `now` become ready; the least (ID, seqno) starts: its slot."""
    W = S.cfg[CF_NWIRES]
    h, cnt = S.heap, S.heap_n
    while cnt[W + w] > 0 and h[W + w, 0, 0] <= now:
        y = _hpop(h, cnt, W + w)
        _hpush(h, cnt, w, S.pool[y, P_FID], S.pool[y, P_SEQ], y)
    if cnt[w] == 0:
        return -1
    x = _hpop(h, cnt, w)
    p = S.pool[x]
    done = now + S.ft[0, _ft_col(S, p[P_FLAGS], p[P_DLEN])]
    p[P_T_START], p[P_T_DONE], p[P_STATE] = now, done, PS_WIRE
    S.wires[w, W_BUS_FREE] = done
    S.ctr[C_DSEQ] += 1
    p[P_DSEQ] = S.ctr[C_DSEQ]
    return x


@njit(_sig(none), **_INLINE)
def sched_begin_step(S):
    """Step k: backlog statistics (and the network marks its idle wires)."""
    c = S.ctr
    W = S.cfg[CF_NWIRES]
    net = S.cfg[CF_NETWORK] != 0
    total = 0
    for w in range(W):
        b = S.heap_n[w] + S.heap_n[W + w]
        if b > S.wires[w, W_MAX_BACKLOG]:
            S.wires[w, W_MAX_BACKLOG] = b
        total += b
        if net and S.wires[w, W_ON_WIRE] >= 0:
            total += 1  # BusNetwork.pending() counts frames on a wire
    if total > c[C_MAX_BACKLOG]:
        c[C_MAX_BACKLOG] = total
    if net:
        for w in range(W):
            S.wires[w, W_ARB] = -1
            _mark(S, w)
        c[C_PHASE] = PH_LOOP
    else:
        c[C_PHASE] = PH_START


@njit(_sig(none), **_JIT)
def sched_end_step(S):
    S.ctr[C_K] += 1
    S.ctr[C_PHASE] = PH_IDLE


@njit(**_INLINE)
def _next_single(S, out):
    c = S.ctr
    step = S.cfg[CF_STEP]
    t0 = c[C_K] * step
    t_end = t0 + step
    ZERO = np.int64(0)  # not a literal: no specialization of the helpers per constant
    wr = S.wires[0]
    tr = 2 * S.cfg[CF_NWIRES]
    if c[C_PHASE] == PH_START:
        c[C_PHASE] = PH_LOOP
        c[C_NOW] = max(wr[W_BUS_FREE], t0)
        x = wr[W_ON_WIRE]
        if x >= 0:
            if S.pool[x, P_T_DONE] <= t_end:
                wr[W_ON_WIRE] = -1
                return _deliver(S, x, ZERO, out)
            c[C_PHASE] = PH_END  # longer than a whole step: still on the wire
            return EV_END
    if c[C_PHASE] != PH_LOOP:
        return EV_END
    now = c[C_NOW]
    while now < t_end:
        if S.heap_n[tr] > 0 and S.heap[tr, 0, 0] <= now:
            c[C_NOW] = now
            return _pop_timer(S, out)
        x = _start(S, ZERO, now)
        if x < 0:  # idle: until the next frame or timer
            nxt = S.heap[1, 0, 0] if S.heap_n[1] > 0 else t_end
            if S.heap_n[tr] > 0 and S.heap[tr, 0, 0] < nxt:
                nxt = S.heap[tr, 0, 0]
            if nxt < t_end:
                now = nxt
                continue
            break
        done = S.pool[x, P_T_DONE]
        if done <= t_end:
            c[C_NOW] = done
            return _deliver(S, x, ZERO, out)
        wr[W_ON_WIRE] = x  # crosses the step end
        break
    c[C_PHASE] = PH_END
    return EV_END


@njit(**_INLINE)
def _next_network(S, out):
    c = S.ctr
    if c[C_PHASE] != PH_LOOP:
        return EV_END
    step = S.cfg[CF_STEP]
    t_end = c[C_K] * step + step
    W = S.cfg[CF_NWIRES]
    wires, pool = S.wires, S.pool
    while True:
        bw = np.int64(-1)  # the earliest delivery by (t_done, dseq); np.int64: not a literal (see _JIT)
        best_t = np.int64(0)
        for w in range(W):
            x = wires[w, W_ON_WIRE]
            if x >= 0 and pool[x, P_T_DONE] <= t_end:
                if bw < 0 or pool[x, P_T_DONE] < best_t or (
                        pool[x, P_T_DONE] == best_t and pool[x, P_DSEQ] < pool[wires[bw, W_ON_WIRE], P_DSEQ]):
                    bw = w
                    best_t = pool[x, P_T_DONE]
        prio = 0 if bw >= 0 else -1
        if S.heap_n[2 * W] > 0:
            tt = S.heap[2 * W, 0, 0]
            if tt < t_end and (prio < 0 or tt < best_t):
                best_t, prio = tt, 1
        aw = np.int64(-1)
        for w in range(W):
            if wires[w, W_ON_WIRE] < 0 and wires[w, W_ARB] >= 0 and (aw < 0 or wires[w, W_ARB] < wires[aw, W_ARB]):
                aw = w
        if aw >= 0 and wires[aw, W_ARB] < t_end and (prio < 0 or wires[aw, W_ARB] < best_t):
            best_t, prio = wires[aw, W_ARB], 2
        if prio < 0:
            c[C_PHASE] = PH_END
            return EV_END
        if prio == 0:
            x = wires[bw, W_ON_WIRE]
            wires[bw, W_ON_WIRE] = -1
            ev = _deliver(S, x, bw, out)
            _mark(S, bw)
            return ev
        if prio == 1:
            return _pop_timer(S, out)
        wires[aw, W_ARB] = -1
        wires[aw, W_ON_WIRE] = _start(S, aw, best_t)


@njit(_sig_out, **_INLINE)
def sched_next(S, out):
    """The step's next event: EV_DELIVERY (out = pool index, wire, t_start, t_done), EV_TIMER
    (out = node mask, step, t_ns) or EV_END (the step's bus time is played)."""
    if S.cfg[CF_NETWORK] != 0:
        return _next_network(S, out)
    return _next_single(S, out)


@njit(_sig(int64), **_JIT)
def sched_pending(S):
    """Queued frames and frames on a wire (BusScheduler.pending / BusNetwork.pending)."""
    W = S.cfg[CF_NWIRES]
    n = 0
    for w in range(W):
        n += S.heap_n[w] + S.heap_n[W + w] + (S.wires[w, W_ON_WIRE] >= 0)
    return n


@njit(_sig(int64, int64), **_JIT)
def sched_wire_busy_ns(S, w):
    tot = 0
    for i in range(S.stats.shape[1]):
        tot += S.stats[w, i, ST_BUSY]
    return tot


@njit(_sig(int64), **_INLINE)
def sched_busy_ns(S):
    """Bus time of the frames delivered so far; a network's: the mean over its wires (BusNetwork.busy_ns)."""
    W = S.cfg[CF_NWIRES]
    tot = 0
    for w in range(W):
        tot += sched_wire_busy_ns(S, w)
    return tot // W if S.cfg[CF_NETWORK] != 0 else tot


@njit(_sig(none), **_JIT)
def obs_clear(S):
    S.ctr[C_OBS_N] = 0
    S.ctr[C_OBS_LOST] = 0


# -- Python edges (the rest: bus/compiled/sched_host.py) -------------------------------------------

def pending(S: Sched) -> int:
    return int(sched_pending(S))


def busy_ns(S: Sched, wire: int | None = None) -> int:
    """`busy_ns` of the scheduler or the network (mean over the wires), or of one wire."""
    return int(sched_busy_ns(S) if wire is None else sched_wire_busy_ns(S, wire))
