"""Network FMUs (FMI-LS-BUS, one CAN terminal each) on the modelled bus, compiled: the importer's
side of FMI 3 Co-Simulation with event mode, called by address (`cosim.step.fmi3calls`).

The lockstep step (`cosim.step.chunk.run_chunk`) calls three entries, each for FMU j:

    nf_event(NF, S, j, t_k)              at the step start (before SYNC(k)): advance to t_k
    nf_rx_frame / nf_rx_confirm /        a delivery on the FMU's wire at t_done: the frame (from
    nf_rx_bus_error, then nf_event       another sender), Confirm (its own frame) or Bus Error
                                         (a frame the fault manipulator lost), then an event at t_done
    nf_event(NF, S, j, t) on a timer     bit 62 - j of a bus-model timer: a countdown tick, a
                                         nextEventTime or an answer (Format Error) that is due

`nf_event(NF, S, j, now)` first plays the FMU's own due instants before `now` (countdown ticks,
nextEventTime, answers), each at its exact time (Rx operations queued for `now` wait for it);
then at `now`: fmi3DoStep from the FMU's time
to `now` (eventHandlingNeeded is read), and, if anything is due (the initial Event Mode, Rx
operations, a tick, a next event time, eventHandlingNeeded), one Event Mode at `now`:

    fmi3EnterEventMode
    a countdown Tx_Clock that is due: fmi3SetClock(active)
    pending Rx operations: fmi3SetBinary(Rx_Data), fmi3SetClock(Rx_Clock active)
    rounds until nothing moves (at most MAX_ROUNDS):
        Tx_Clock active (the countdown tick; a triggered clock by fmi3GetClock) -> fmi3GetBinary(Tx_Data),
        decoded by bus.compiled.lsbus: frames into NF.OUT (t = now, origin, wire), other operations
        counted; a Configuration baud rate that disagrees with the bus -> code NF_CONFIG
        fmi3UpdateDiscreteStates: discreteStatesNeedUpdate, terminateSimulation, nextEventTime
    countdown clock: fmi3GetIntervalDecimal -> the next tick (ns, rounded to nearest)
    fmi3EnterStepMode

Times are integer ns; the FMU gets t * 1e-9 as doubles. The FMU is instantiated with
earlyReturnAllowed = false, so an internal event that only eventHandlingNeeded announces is
handled at the end of the doStep that announced it (the next delivery, timer or step start):
the resolution of such events is that of the importer's communication points, as in any FMI 3
importer without early return. Ticks, nextEventTime and deliveries are exact.

Wanted timers go to the bus model (`sched_add_timer(S, t, 62 - j, -1)`): a timer whose instant
was already played (by a delivery that came first) is stale and does nothing.

The caller enqueues NF.OUT's frames (at their t) and clears it. Codes (the return value of
nf_event; the failing call and status in NF.iv[j]): 0 OK, NF_CALL (a call returned more than
Warning), NF_CONFIG, NF_TERMINATE, NF_ROUNDS (the event iteration did not end), NF_TIMERS (the bus
model's timer table is full). No allocation, no exceptions.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from wmr_cosim.bus.compiled.frames import make_frames
from wmr_cosim.bus.compiled.lsbus import (OP_A, OP_B, OP_CODE, OP_LEN, OP_OFF, lsbus_decode,
                                          lsbus_put_arbitration_lost, lsbus_put_bus_error, lsbus_put_confirm,
                                          lsbus_put_format_error, lsbus_put_transmit, make_op_rows)
from wmr_cosim.bus.compiled.sched import P_FID, P_ORIGIN, P_SEQ, P_STATE, P_T_ENQ, PS_QUEUED, sched_add_timer, sched_drop

from .fmi3calls import addr_of, ccall1, ccall4, ccall5, ccall6, ccall7, ccall8, peek_u8

__all__ = ["NetFmus", "make_netfmus", "nf_event", "nf_deliver", "nf_timer", "nf_step_start", "nf_rx_arbitration_lost", "nf_rx_frame", "nf_rx_confirm", "nf_rx_bus_error",
           "timer_bit", "NF_OK", "NF_CALL", "NF_CONFIG", "NF_TERMINATE", "NF_ROUNDS", "NF_TIMERS", "CODE_NAMES",
           "CALL_NAMES", "COUNTERS", "ORIGIN_BASE", "MAX_ROUNDS"]

_JIT = dict(cache=True, nogil=True, _nrt=False)
NF_OK, NF_CALL, NF_CONFIG, NF_TERMINATE, NF_ROUNDS, NF_TIMERS = range(6)
CODE_NAMES = ("ok", "call", "config", "terminate", "rounds", "timers")
MAX_ROUNDS = 100
ORIGIN_BASE = -1000  # the origin of Network FMU j's frames: ORIGIN_BASE - j
RX_CAP = 1 << 16  # bytes of pending Rx operations per FMU
TX_CAP = 1 << 16  # bytes of one Tx_Data value that are read

# NF.fn[j] columns: the functions' addresses and the instance
(FN_DOSTEP, FN_ENTER_EVENT, FN_ENTER_STEP, FN_UPDATE, FN_GET_CLOCK, FN_SET_CLOCK, FN_GET_BINARY, FN_SET_BINARY,
 FN_GET_INTERVAL, FN_INST, N_FN) = range(11)
FUNCTIONS = ("fmi3DoStep", "fmi3EnterEventMode", "fmi3EnterStepMode", "fmi3UpdateDiscreteStates", "fmi3GetClock",
             "fmi3SetClock", "fmi3GetBinary", "fmi3SetBinary", "fmi3GetIntervalDecimal")
CALL_NAMES = FUNCTIONS
# NF.vr[j]: Rx_Data, Rx_Clock, Tx_Data, Tx_Clock
V_RX_DATA, V_RX_CLOCK, V_TX_DATA, V_TX_CLOCK = range(4)
# NF.iv[j] columns
(I_ORIGIN, I_WIRE, I_COUNTDOWN, I_TF, I_MODE, I_TCD, I_TNEXT, I_TWAKE, I_RXN, I_CALL, I_STATUS, I_CONF_KIND,
 I_CONF_VALUE, I_ARB_BEHAVIOUR, I_BUS_STATUS,
 I_SENT, I_RX_FRAMES, I_CONFIRMS, I_BUS_ERRORS, I_FORMAT_ERRORS_SENT, I_FORMAT_ERRORS_IN, I_IGNORED, I_RX_LOST,
 I_TX_LOST, I_EVENTS, I_ARB_LOST, I_ARM_CD, I_ARM_NEXT, I_ARM_WAKE, N_I) = range(30)
COUNTERS = ("frames_sent", "frames_received", "confirms", "bus_errors", "format_errors_sent",
            "format_errors_received", "ignored_operations", "rx_bytes_dropped", "tx_frames_dropped", "events",
            "arbitration_lost")
_C0 = I_SENT
# NF.cfg
CG_N, CG_NOMINAL, CG_DATA, CG_BIT_NS, N_CG = range(5)


class NetFmus(NamedTuple):
    """The Network FMUs of a system (J of them; J = 0: an empty set of the same types)."""
    cfg: np.ndarray  # int64[N_CG]: J, nominal and data bit rates of the bus, one nominal bit [ns]
    iv: np.ndarray  # int64[max(J, 1), N_I]: the I_* columns
    fn: np.ndarray  # int64[max(J, 1), N_FN]: function addresses and the instance pointer
    vr: np.ndarray  # uint32[max(J, 1), 4]: Rx_Data, Rx_Clock, Tx_Data, Tx_Clock value references
    rx: np.ndarray  # uint8[max(J, 1), RX_CAP]: Rx operations waiting for the next event
    tx: np.ndarray  # uint8[TX_CAP]: the Tx_Data value being decoded
    OUT: tuple  # Frames: what the FMUs sent, for the caller to enqueue (t = the instant)
    R: tuple  # OpRows of the decoder
    b: np.ndarray  # uint8[16]: booleans / clocks for the calls
    d: np.ndarray  # float64[4]: doubles for the calls
    q: np.ndarray  # int32[4]: interval qualifiers
    z: np.ndarray  # int64[4]: sizes and pointers for the Binary calls


def make_netfmus(n: int, nominal: int, data: int) -> NetFmus:
    J = max(1, int(n))
    cfg = np.zeros(N_CG, np.int64)
    cfg[CG_N], cfg[CG_NOMINAL], cfg[CG_DATA] = n, nominal, data
    cfg[CG_BIT_NS] = max(1, -(-10**9 // int(nominal)))
    iv = np.zeros((J, N_I), np.int64)
    for j in range(J):
        iv[j, I_ORIGIN] = ORIGIN_BASE - j
        iv[j, [I_TCD, I_TNEXT, I_TWAKE, I_ARM_CD, I_ARM_NEXT, I_ARM_WAKE, I_CALL, I_CONF_KIND]] = -1
        iv[j, I_MODE] = 1  # after fmi3ExitInitializationMode: Event Mode at its start time
    return NetFmus(cfg, iv, np.zeros((J, N_FN), np.int64), np.zeros((J, 4), np.uint32), np.zeros((J, RX_CAP), np.uint8),
                   np.zeros(TX_CAP, np.uint8), make_frames(1024), make_op_rows(1024), np.zeros(16, np.uint8),
                   np.zeros(4, np.float64), np.zeros(4, np.int32), np.zeros(4, np.int64))


def timer_bit(j: int) -> int:
    return 62 - j


# -- Rx operations waiting for the FMU's next event ------------------------------------------------

@njit(**_JIT)
def nf_rx_frame(NF, j, fid, flags, dlen, data):
    e = lsbus_put_transmit(NF.rx[j], NF.iv[j, I_RXN], fid, flags, dlen, data)
    if e < 0:
        NF.iv[j, I_RX_LOST] += 17 + dlen
        return
    NF.iv[j, I_RXN] = e
    NF.iv[j, I_RX_FRAMES] += 1


@njit(**_JIT)
def nf_rx_confirm(NF, j, fid):
    e = lsbus_put_confirm(NF.rx[j], NF.iv[j, I_RXN], fid)
    if e < 0:
        NF.iv[j, I_RX_LOST] += 12
        return
    NF.iv[j, I_RXN] = e
    NF.iv[j, I_CONFIRMS] += 1


@njit(**_JIT)
def nf_rx_arbitration_lost(NF, j, fid):
    e = lsbus_put_arbitration_lost(NF.rx[j], NF.iv[j, I_RXN], fid)
    if e < 0:
        NF.iv[j, I_RX_LOST] += 12
        return
    NF.iv[j, I_RXN] = e
    NF.iv[j, I_ARB_LOST] += 1


@njit(**_JIT)
def _discard_losers(NF, S, j, start):
    """DISCARD_AND_NOTIFY: FMU j's frames that were queued when the delivered frame started
    (t_enq <= start) lost that arbitration: out of the bus model, Arbitration Lost to j, in the
    order they were queued."""
    origin = NF.iv[j, I_ORIGIN]
    pool = S.pool
    while True:
        best = -1
        for x in range(pool.shape[0]):
            p = pool[x]
            if p[P_STATE] == PS_QUEUED and p[P_ORIGIN] == origin and p[P_T_ENQ] <= start:
                if best < 0 or p[P_SEQ] < pool[best, P_SEQ]:
                    best = x
        if best < 0:
            return
        fid = pool[best, P_FID]
        sched_drop(S, np.int64(best))
        nf_rx_arbitration_lost(NF, j, fid)


@njit(**_JIT)
def nf_rx_bus_error(NF, j, fid, code, flag, is_sender):
    e = lsbus_put_bus_error(NF.rx[j], NF.iv[j, I_RXN], fid, code, flag, is_sender)
    if e < 0:
        NF.iv[j, I_RX_LOST] += 15
        return
    NF.iv[j, I_RXN] = e
    NF.iv[j, I_BUS_ERRORS] += 1


# -- the FMI calls ---------------------------------------------------------------------------------

@njit(**_JIT)
def _fail(iv, call, st):
    iv[I_CALL] = call
    iv[I_STATUS] = st
    return NF_CALL


@njit(**_JIT)
def _set_clock(NF, j, which):
    fn = NF.fn[j]
    NF.b[8] = 1
    return ccall4(fn[FN_SET_CLOCK], fn[FN_INST], addr_of(NF.vr[j]) + 4 * which, np.int64(1), addr_of(NF.b) + 8)


@njit(**_JIT)
def _take_tx(NF, j, now, n):
    """Decode NF.tx[:n] (Tx_Data of FMU j at `now`): frames stay in NF.OUT; NF_OK or NF_CONFIG."""
    iv = NF.iv[j]
    R = NF.R
    OUT = NF.OUT
    pos = 0
    code = NF_OK
    while pos < n:
        R.n[0] = 0
        pos2 = lsbus_decode(NF.tx, pos, n, OUT, R, iv[I_ORIGIN], iv[I_WIRE], now)
        for i in range(R.n[0]):
            row = R.rows[i]
            op = row[OP_CODE]
            if op == 0x10 or op == 0x11:
                iv[I_SENT] += 1
            elif op == 0x40:
                kind = row[OP_A]
                val = row[OP_B]
                if kind == 1 or kind == 2:
                    want = NF.cfg[CG_NOMINAL] if kind == 1 else NF.cfg[CG_DATA]
                    if val != want and iv[I_CONF_KIND] < 0:
                        iv[I_CONF_KIND] = kind
                        iv[I_CONF_VALUE] = val
                        code = NF_CONFIG
                elif kind == 4:
                    iv[I_ARB_BEHAVIOUR] = val
                else:
                    iv[I_IGNORED] += 1
            elif op == 0x41:
                iv[I_BUS_STATUS] = row[OP_A]
            elif op == 0x01:
                iv[I_FORMAT_ERRORS_IN] += 1
            elif op < 0 or op == 0x12:
                # a malformed operation, or CAN XL (not simulated): answered with Format Error one bit later
                e = lsbus_put_format_error(NF.rx[j], iv[I_RXN], NF.tx, row[OP_OFF], row[OP_LEN])
                if e < 0:
                    iv[I_RX_LOST] += 10 + row[OP_LEN]
                else:
                    iv[I_RXN] = e
                    iv[I_FORMAT_ERRORS_SENT] += 1
                    if iv[I_TWAKE] < 0:
                        iv[I_TWAKE] = now + NF.cfg[CG_BIT_NS]
            else:  # Confirm, Arbitration Lost, Bus Error, Wakeup: a bus simulation's operations, or not simulated
                iv[I_IGNORED] += 1
        if pos2 == pos and R.n[0] == 0:  # NF.OUT is full: the rest of the value is dropped
            iv[I_TX_LOST] += 1
            break
        pos = pos2
    return code


@njit(**_JIT)
def _read_tx(NF, j, now):
    fn = NF.fn[j]
    z = NF.z
    z[0] = 0
    z[1] = 0
    st = ccall6(fn[FN_GET_BINARY], fn[FN_INST], addr_of(NF.vr[j]) + 4 * V_TX_DATA, np.int64(1), addr_of(z),
                addr_of(z) + 8, np.int64(1))
    if st > 1:
        return _fail(NF.iv[j], FN_GET_BINARY, st)
    n = z[0]
    p = z[1]
    if n > TX_CAP:
        NF.iv[j, I_TX_LOST] += 1
        n = TX_CAP
    if p == 0:
        n = 0
    for i in range(n):
        NF.tx[i] = peek_u8(p, i)
    return _take_tx(NF, j, now, n)


@njit(**_JIT)
def _play(NF, j, now, force, rx):
    """Advance FMU j to `now` and, if anything is due, one Event Mode at `now` (module docstring);
    `rx`: hand over the pending Rx operations (not at an earlier instant played before a delivery:
    they are for the delivery's time)."""
    iv = NF.iv[j]
    fn = NF.fn[j]
    inst = fn[FN_INST]
    b = NF.b
    event = force or iv[I_MODE] == 1 or (rx and iv[I_RXN] > 0)
    if iv[I_TCD] >= 0 and iv[I_TCD] <= now:
        event = True
    if iv[I_TNEXT] >= 0 and iv[I_TNEXT] <= now:
        event = True
    if iv[I_TWAKE] >= 0 and iv[I_TWAKE] <= now:
        event = True
    if iv[I_MODE] == 0:
        if now > iv[I_TF]:
            b[0] = 0
            b[1] = 0
            b[2] = 0
            t0 = iv[I_TF]
            st = ccall8(fn[FN_DOSTEP], inst, np.float64(t0) * 1e-9, np.float64(now - t0) * 1e-9, np.int32(1),
                        addr_of(b), addr_of(b) + 1, addr_of(b) + 2, addr_of(NF.d))
            if st > 1:
                return _fail(iv, FN_DOSTEP, st)
            iv[I_TF] = now
            if b[1]:
                return NF_TERMINATE
            if b[0]:
                event = True
        if not event:
            return NF_OK
        st = ccall1(fn[FN_ENTER_EVENT], inst)
        if st > 1:
            return _fail(iv, FN_ENTER_EVENT, st)
        iv[I_MODE] = 1
    if now > iv[I_TF]:
        iv[I_TF] = now
    iv[I_EVENTS] += 1
    code = NF_OK
    ticked = False
    cd = iv[I_COUNTDOWN] != 0
    if cd and iv[I_TCD] >= 0 and iv[I_TCD] <= now:
        st = _set_clock(NF, j, V_TX_CLOCK)
        if st > 1:
            return _fail(iv, FN_SET_CLOCK, st)
        ticked = True
        iv[I_TCD] = -1
    if iv[I_TNEXT] >= 0 and iv[I_TNEXT] <= now:
        iv[I_TNEXT] = -1
    if iv[I_TWAKE] >= 0 and iv[I_TWAKE] <= now:
        iv[I_TWAKE] = -1
    if rx and iv[I_RXN] > 0:
        z = NF.z
        z[2] = iv[I_RXN]
        z[3] = addr_of(NF.rx[j])
        st = ccall6(fn[FN_SET_BINARY], inst, addr_of(NF.vr[j]) + 4 * V_RX_DATA, np.int64(1), addr_of(z) + 16,
                    addr_of(z) + 24, np.int64(1))
        if st > 1:
            return _fail(iv, FN_SET_BINARY, st)
        st = _set_clock(NF, j, V_RX_CLOCK)
        if st > 1:
            return _fail(iv, FN_SET_CLOCK, st)
        iv[I_RXN] = 0
    done = False
    for _ in range(MAX_ROUNDS):
        moved = False
        active = False
        if cd:
            active = ticked
            ticked = False
        else:
            b[9] = 0
            st = ccall4(fn[FN_GET_CLOCK], inst, addr_of(NF.vr[j]) + 4 * V_TX_CLOCK, np.int64(1), addr_of(b) + 9)
            if st > 1:
                return _fail(iv, FN_GET_CLOCK, st)
            active = b[9] != 0
        if active:
            c = _read_tx(NF, j, now)
            if c == NF_CALL:
                return c
            if c != NF_OK and code == NF_OK:
                code = c
            moved = True
        for i in range(3, 8):
            b[i] = 0
        NF.d[1] = 0.0
        st = ccall7(fn[FN_UPDATE], inst, addr_of(b) + 3, addr_of(b) + 4, addr_of(b) + 5, addr_of(b) + 6,
                    addr_of(b) + 7, addr_of(NF.d) + 8)
        if st > 1:
            return _fail(iv, FN_UPDATE, st)
        if b[4]:
            return NF_TERMINATE
        iv[I_TNEXT] = -1
        if b[7]:
            t = np.int64(np.floor(NF.d[1] * 1e9 + 0.5))
            if t > now:
                iv[I_TNEXT] = t
        if not b[3] and not moved:
            done = True
            break
    if not done:
        return NF_ROUNDS
    if cd:
        NF.q[0] = 0
        NF.d[2] = 0.0
        st = ccall5(fn[FN_GET_INTERVAL], inst, addr_of(NF.vr[j]) + 4 * V_TX_CLOCK, np.int64(1), addr_of(NF.d) + 16,
                    addr_of(NF.q))
        if st > 1:
            return _fail(iv, FN_GET_INTERVAL, st)
        q = NF.q[0]
        if q == 2:  # fmi3IntervalChanged
            dt = np.int64(np.floor(NF.d[2] * 1e9 + 0.5))
            iv[I_TCD] = now + (dt if dt > 0 else 1)
        elif q == 0:  # fmi3IntervalNotYetKnown
            iv[I_TCD] = -1
    st = ccall1(fn[FN_ENTER_STEP], inst)
    if st > 1:
        return _fail(iv, FN_ENTER_STEP, st)
    iv[I_MODE] = 0
    return code


@njit(**_JIT)
def _due(iv):
    t = np.int64(-1)
    for c in (I_TCD, I_TNEXT, I_TWAKE):
        if iv[c] >= 0 and (t < 0 or iv[c] < t):
            t = iv[c]
    return t


@njit(**_JIT)
def _arm(S, iv, j):
    bit = 62 - j
    for c, a in ((I_TCD, I_ARM_CD), (I_TNEXT, I_ARM_NEXT), (I_TWAKE, I_ARM_WAKE)):
        t = iv[c]
        if t >= 0 and t != iv[a]:
            if sched_add_timer(S, t, bit, np.int64(-1)) < 0:
                return NF_TIMERS
            iv[a] = t
    return NF_OK


@njit(**_JIT)
def nf_event(NF, S, j, now, force):
    """FMU j's due instants before `now`, then `now` (module docstring); a code (NF_*)."""
    iv = NF.iv[j]
    while True:
        t = _due(iv)
        if t < 0 or t >= now or t < iv[I_TF]:
            break
        code = _play(NF, j, t, False, False)
        if code != NF_OK:
            return code
    code = _play(NF, j, now if now > iv[I_TF] else iv[I_TF], force, True)
    if code != NF_OK:
        return code
    return _arm(S, iv, j)


@njit(**_JIT)
def nf_deliver(NF, S, keep, origin, fid, flags, dlen, data, start, now):
    """A delivery at `now` (the frame started at `start`) to every Network FMU (module docstring):
    the frame to the others, Confirm to its sender; a frame the fault manipulator lost (keep == 0):
    Bus Error (CRC) to every FMU, the sender's with isSender and the secondary error flag (receivers
    detect a CRC error: primary); to an FMU in DISCARD_AND_NOTIFY, Arbitration Lost for each of its
    frames that lost to this one (dropped). Then each FMU's event at `now`.
    -1, or 8 * j + code of the first FMU that failed."""
    for j in range(NF.cfg[CG_N]):
        mine = origin == NF.iv[j, I_ORIGIN]
        if keep:
            if mine:
                nf_rx_confirm(NF, j, fid)
            else:
                nf_rx_frame(NF, j, fid, flags, dlen, data)
        else:
            nf_rx_bus_error(NF, j, fid, np.int64(4), np.int64(2) if mine else np.int64(1), mine)
        if NF.iv[j, I_ARB_BEHAVIOUR] == 2 and not mine:
            _discard_losers(NF, S, j, start)
        code = nf_event(NF, S, j, now, False)
        if code != NF_OK:
            return 8 * j + code
    return -1


@njit(**_JIT)
def nf_timer(NF, S, mask, now):
    """A bus-model timer at `now` whose mask has bit 62 - j for FMU j; -1 or 8 * j + code."""
    for j in range(NF.cfg[CG_N]):
        if (mask >> (62 - j)) & 1:
            code = nf_event(NF, S, j, now, False)
            if code != NF_OK:
                return 8 * j + code
    return -1


@njit(**_JIT)
def nf_step_start(NF, S, now):
    """Every FMU advanced to the step start `now` (its initial Event Mode at the first); -1 or 8 * j + code."""
    for j in range(NF.cfg[CG_N]):
        code = nf_event(NF, S, j, now, False)
        if code != NF_OK:
            return 8 * j + code
    return -1
