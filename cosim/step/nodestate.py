"""The controller nodes' state, laid out for the compiled code: the arrays every node's state
is stacked in (`Nodes`, `Ctls`, `Senders`, `Receivers`, robot first), the columns of their
integer and float tables, the node's counters and reject reasons, and the texts of its event
codes. The behaviour that reads and writes them is `cosim.step.node`.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from wmr_cosim.bus.catalog import REJECT_REASONS

__all__ = ["Nodes", "Ctls", "Senders", "Receivers", "COUNT_KEYS", "NODE_REJECTS", "node_events"]
# (and the column numbers below: I_* of Nodes.iv, F_* of Nodes.fv, NB_* of Nodes.nbr, N_* the counters, EV_* the events)


COUNT_KEYS = ("commands_sent", "weight_exchanges", "weight_frames_sent", "weight_arrays_accepted",
              "barrier_violations", "saturated_commands", "ignored_frames",
              # fault handling
              "sensor_holds", "sensor_timeout_steps", "stale_sensor_frames", "implausible_sensor_frames",
              "filter_restarts", "neighbour_drops", "neighbour_rejoins", "weight_arrays_refused",
              "weight_encode_errors", "parity_frames_sent", "events_dropped", "weight_log_dropped")

# Nodes.rej columns: the catalog's reject reasons, then frames with a bad MAC (SYNC, own sensor frame)
NODE_REJECTS = REJECT_REASONS + ("bad_mac",)
REJ_BAD_MAC = len(REJECT_REASONS)
# Nodes.iv columns: configuration, state, then the counters (COUNT_KEYS) from C0 on
(I_INDEX, I_SYNC_ID, I_SENSOR_ID, I_CMD_ID, I_HB_ID, I_PERIOD, I_OFFSET, I_HB_PERIOD, I_WAIT_NS, I_HOLD, I_WINDOW,
 I_MAX_GAP, I_NBR_TIMEOUT, I_RETIME, I_LEARN, I_HAS_SENDER, I_HAS_RX, I_HAS_FEC, I_HAS_ACC, I_AUTH, I_MAC_BYTES,
 I_STRIDE_01, I_STRIDE_001, I_STEPS_10, I_STEPS_2, I_N_NBR,
 I_SYNC_STEP, I_MEAS_STEP, I_DONE_STEP, I_CTRL_STEP, I_NBR_CHECK, I_REF_DELAY, I_VIOL_SINCE, I_VIOLATING,
 I_SENSOR_TIMEOUT, I_CTRL_K, I_ACC_COUNT, I_N_ORDER, I_TMR_PENDING, I_TMR_DELAY, I_TMR_STEP, I_WSENT_N, I_WRECV_N,
 I_EV_N, C0) = range(45)
(N_CMDS, N_WEX, N_WFRAMES, N_WACC, N_VIOL, N_SAT, N_IGNORED, N_HOLDS, N_TIMEOUT_STEPS, N_STALE_SENS,
 N_IMPL_SENS, N_RESTARTS, N_DROPS, N_REJOINS, N_WREFUSED, N_WENC_ERR, N_PARITY, N_EV_DROPPED,
 N_WLOG_DROPPED) = (C0 + i for i in range(19))
N_IV = C0 + len(COUNT_KEYS)
# Nodes.fv columns
(F_DT, F_U_LIMIT, F_PARITY, F_ACC_T1, F_ACC_T2, F_X, F_Y, F_TH, F_V, F_W, F_UR, F_UL, F_A_SUM, F_ZMAX) = range(14)
N_FV = F_ZMAX + 4
# Nodes.nbr columns (per neighbour slot p); NB_ORDER is a list: column p of row o = the o-th slot in join order
NB_ROBOT, NB_PRESENT, NB_SEEN, NB_DROPPED, NB_ORDER = range(5)
NEVER = 2**62
# node event codes (texts: node_events)
(EV_NO_SENSOR, EV_RESUME_BARRIER, EV_VIOLATION, EV_SENSOR_BACK, EV_RESTART, EV_RETIME, EV_RETIME_WAIT,
 EV_WEIGHTS_NOT_SENT, EV_REJOIN, EV_DROP) = range(1, 11)
OUT_REFUSED = 100  # weight-log outcome beyond the receiver's OUTCOMES: refused by the controller
MAX_WEIGHT_LOG = 100_000
# Senders.cfg columns: SenderConfig's fields in order (threshold in cfgf)
N_SCFG = 21
# Receivers.cfg columns: ReceiverConfig's scalar fields in order
N_RCFG = 18


class Nodes(NamedTuple):
    iv: np.ndarray  # int64[R, N_IV]
    fv: np.ndarray  # float64[R, N_FV]
    rej: np.ndarray  # int64[R, len(NODE_REJECTS)]: each node's catalog rejects and bad MACs
    nbr: np.ndarray  # int64[R, P, 5]: NB_* columns
    nbr_a: np.ndarray  # float64[R, P]: a_ij of each neighbour slot
    nbr_W: np.ndarray  # float64[R, P, N, 2]: the latest accepted array of each neighbour (a view of
    #                    Receivers.latest: the receiver's last verified array is what the node holds)
    slot: np.ndarray  # int16[R, 2048]: WSEG ID of a neighbour -> its slot, else -1
    wsent: np.ndarray  # int64[R, cap, 6]: step, seq, format code, frames incl. parity, parity, truncated
    wrecv: np.ndarray  # int64[R, cap, 5]: step, sender, seq, frames, outcome (OUTCOMES code or OUT_REFUSED)
    ev: np.ndarray  # int64[R, cap, 6]: step, code, a, b, 0, 0
    evf: np.ndarray  # float64[R, cap, 3]
    si: np.ndarray  # int64[32] scratch
    sf: np.ndarray  # float64[32] scratch
    sb: np.ndarray  # uint8[128] scratch


class Ctls(NamedTuple):
    """The controller kernels' arrays (controller.fast.Kernel), shared with the AdaptiveControllers."""
    W: np.ndarray  # float64[R, N, 2]
    nbr_sum: np.ndarray  # float64[R, N, 2]
    acc_sum: np.ndarray  # float64[R, N, 2]: the knowledge window's sum of W
    beta: np.ndarray  # float64[R, 2]
    xi_prev: np.ndarray  # float64[R, 2]
    varrho: np.ndarray  # float64[R, 2]
    tel: np.ndarray  # float64[R, TEL_SIZE]
    traj: np.ndarray  # float64[R, T_SIZE]
    ref: np.ndarray  # float64[R, REF_SIZE]
    ref2: np.ndarray  # float64[REF_SIZE] scratch of the re-entry search
    P: np.ndarray  # float64[R, P_SIZE]
    gbuf: np.ndarray  # float64[R, G]
    axes: np.ndarray  # float64[G]: the RBF lattice (one spec for every robot)
    axes_n: np.ndarray  # int64[6]


class Senders(NamedTuple):
    cfg: np.ndarray  # int64[R, N_SCFG]: SenderConfig's fields (threshold: cfgf)
    cfgf: np.ndarray  # float64[R, 1]
    v: np.ndarray  # int64[R, 13]
    mirror: np.ndarray  # float64[R, n]
    recon: np.ndarray  # scratch (SenderState's)
    absd: np.ndarray
    idx: np.ndarray
    hist: np.ndarray
    stream: np.ndarray
    head: np.ndarray
    mac: np.ndarray


class Receivers(NamedTuple):
    cfg: np.ndarray  # int64[R, N_RCFG]: ReceiverConfig's scalar fields
    senders: np.ndarray  # int64[R, P]
    fids: np.ndarray  # int64[R, P]
    id_slot: np.ndarray  # int64[R, 2048]
    pv: np.ndarray  # int64[R, P, 8]
    segs: np.ndarray  # uint8[R, P, max_count, per]
    have: np.ndarray  # uint8[R, P, max_count]
    mirror: np.ndarray  # float64[R, P, n]
    latest: np.ndarray  # float64[R, P, n]
    rejects: np.ndarray  # int64[R, 14]
    counts: np.ndarray  # int64[R, 2]
    cand: np.ndarray  # scratch (ReceiverState's)
    head: np.ndarray
    mac: np.ndarray
    gv: np.ndarray  # int64[R, P, 5]: the erasure decoders (FecState's)
    dmask: np.ndarray
    dpay: np.ndarray
    pmask: np.ndarray
    ppay: np.ndarray
    fcounts: np.ndarray  # int64[R, 4]
    A: np.ndarray  # scratch (FecState's)
    B: np.ndarray
    missing: np.ndarray
    prow: np.ndarray
    fout: np.ndarray
    nout: np.ndarray
    on: np.ndarray  # int64[2]: the outcome buffer's rows used, dropped (Outcomes.n)
    orows: np.ndarray  # int64[cap, 4]: Outcomes.rows (each node call takes its rows at once)


_BARRIER = ("z1", "z2", "z3")
_NOT_SENT = {1: "weights must have the configured shape", 2: "weights contain NaN or inf: refusing to send",
             3: "weights exceed the float16 range (|w| > 65504.0); use weight_encoding = 'float32'",
             4: "weights round to inf in float16; use weight_encoding = 'float32'",
             5: "the weight exchange does not fit the node's frame buffer",
             6: "a delta of more than 65535 entries"}


def node_events(dt: float) -> dict:
    """The texts of the node's event codes: code -> (row, vals) -> (text, level)."""
    return {
        EV_NO_SENSOR: lambda r, v: (f"no sensor frame for {int(r[2])} steps: commanding 0 V", "WARN"),
        EV_RESUME_BARRIER: lambda r, v: ("errors back inside the barriers: control resumes", "INFO"),
        EV_VIOLATION: lambda r, v: (f"barrier violation ({_BARRIER[int(r[2]) - 1]} reached its barrier at "
                                    f"t = {v[0]:.4f} s): commanding 0 V", "ERROR"),
        EV_SENSOR_BACK: lambda r, v: ("sensor frames back: control resumes", "INFO"),
        EV_RESTART: lambda r, v: (f"controller restarts after {int(r[2])} missed steps", "WARN"),
        EV_RETIME: lambda r, v: (f"re-entry: reference delayed by {int(r[2]) * dt:.3f} s "
                                 f"(max |z|/l_e {v[0]:.2f} instead of {v[1]:.2f})", "INFO"),
        EV_RETIME_WAIT: lambda r, v: ("re-entry: no reference delay puts the robot inside its barriers: waiting", "WARN"),
        EV_WEIGHTS_NOT_SENT: lambda r, v: (f"weights not sent: {_NOT_SENT.get(int(r[2]), 'error')}", "ERROR"),
        EV_REJOIN: lambda r, v: (f"neighbour robot {int(r[2]) + 1} rejoins the consensus", "INFO"),
        EV_DROP: lambda r, v: (f"neighbour robot {int(r[2]) + 1} dropped from the consensus "
                               f"(no verified weights for {int(r[3]) * dt:.2f} s)", "WARN"),
    }
