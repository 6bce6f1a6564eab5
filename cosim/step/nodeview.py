"""The compiled controller node as an object: construction from a scenario, the real-time entry
(`on_message`), the counters, events and weight logs for the records, checkpoints.

`make_node(sc, r, send, timer=..., knowledge=...)` builds robot r's node (`cosim.step.node.Node`:
its arrays) and returns `ControllerNode`, which the lockstep chunk uses through `.N` and a
real-time controller process through `on_message(msg)`: the frame goes to the compiled
`node_on_frame`, and what the node sends comes back through `send(msg)` (python-can
messages), in order, before `on_message` returns; a sensor deadline through
`timer(delay_ns, step)`, which calls `on_sensor_deadline(step)` when due.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable

import numpy as np

from wmr_cosim.bus.catalog import REJECT_REASONS, Catalog
from wmr_cosim.bus.compiled import weights as cw
from wmr_cosim.bus.compiled.codec import compile_layouts
from wmr_cosim.bus.compiled.fec import F_REBUILT_ARRAYS, F_REBUILT_FRAMES, make_fec
from wmr_cosim.bus.compiled.frames import flags_of, make_frames, to_messages
from wmr_cosim.bus.compiled.sha256 import make_hmac_key, make_sha256
from wmr_cosim.bus.compiled.weights_rx import OUTCOMES, make_outcomes, make_receiver, rejects_dict
from wmr_cosim.bus.weights import FMT_NAMES, ExchangeStats
from wmr_cosim.controller import AdaptiveController, KnowledgeAccumulator
from wmr_cosim.controller.fast import T_CODE
from wmr_cosim.timebase import period_steps, steps

from . import node as kn
from .events import events_state, format_events, load_events_state, make_events

__all__ = ["ControllerNode", "make_node", "U_LIMIT", "MAX_EVENTS", "OUT_REFUSED"]

U_LIMIT = 65.5  # |u| the command frame can carry [V] (DBC range 65.534 V)
MAX_EVENTS = 10_000  # per node; later events are counted, not kept
OUT_BUFFER = 640  # frames one node call can send: a command, a float32 array with parity, a heartbeat
OUT_REFUSED = kn.OUT_REFUSED


class _Counts(dict):
    """`node.counts` of the former Python node: a dict view of the compiled counters (read-only copy)."""


class _Sender:
    """What the records read of the weight sender (`WeightSender`'s attributes)."""

    def __init__(self, node: "ControllerNode", encoding: str):
        self._n = node
        self.encoding = encoding

    @property
    def last(self) -> ExchangeStats | None:
        return cw.last_stats(self._n.N.ws)

    def force_keyframe(self) -> None:
        self._n.N.ws.v[cw.S_FORCE_KEY] = 1


class _Rejects:
    def __init__(self, d: dict):
        self._d = d

    def as_dict(self) -> dict:
        return dict(sorted(self._d.items()))

    @property
    def total(self) -> int:
        return sum(self._d.values())

    def __getitem__(self, k):
        return self._d.get(k, 0)


class _Receiver:
    def __init__(self, node: "ControllerNode", senders: tuple[int, ...]):
        self._n = node
        self.senders = senders

    @property
    def rejects(self) -> _Rejects:
        return _Rejects(rejects_dict(self._n.N.wr))


class _Fec:
    def __init__(self, node: "ControllerNode"):
        self._n = node

    @property
    def rebuilt_arrays(self) -> int:
        return int(self._n.N.fec.counts[F_REBUILT_ARRAYS])

    @property
    def rebuilt_frames(self) -> int:
        return int(self._n.N.fec.counts[F_REBUILT_FRAMES])


class _Acc:
    def __init__(self, node: "ControllerNode", t1: float, t2: float):
        self._n = node
        self.t1, self.t2 = t1, t2

    @property
    def count(self) -> int:
        return int(self._n.N.st.iv[kn.I_ACC_COUNT])

    @property
    def sum(self) -> np.ndarray:
        return self._n.N.ctl.acc_sum

    def mean(self) -> np.ndarray:
        if self.count == 0:
            raise ValueError(f"no samples in the knowledge window [{self.t1}, {self.t2}] s")
        return self.sum / self.count


def _weight_log_size(sc, r: int, neighbours) -> tuple[int, int]:
    """Initial rows of the weight logs (they grow between chunks, up to MAX_WEIGHT_LOG)."""
    ex = sc.run.n_steps // max(1, period_steps(sc.bus.weight_period, sc.run.dt)) + 2
    return min(kn.MAX_WEIGHT_LOG, ex + 16), min(kn.MAX_WEIGHT_LOG, ex * max(1, len(neighbours)) * 2 + 64)


class ControllerNode:
    """One robot's compiled node (module docstring)."""

    def __init__(self, index: int, ctrl: AdaptiveController, catalog: Catalog, dt: float, *,
                 neighbours: tuple[int, ...] = (), sender_cfg=None, encoding: str = "float16",
                 weight_period_steps: int = 0, weight_offset: int = 0,
                 knowledge_window: tuple[float, float] | None = None, heartbeat_period_steps: int = 0,
                 send: Callable | None = None, timer: Callable | None = None, sensor_wait_ns: int = 0,
                 sensor_hold_steps: int = 0, neighbour_timeout_steps: int = 0, weight_parity: float = 0.0,
                 reentry: str = "wait", secoc=None, u_limit: float = U_LIMIT, log_rows: tuple[int, int] = (64, 256)):
        if reentry not in ("wait", "retime"):
            raise ValueError(f"reentry must be 'wait' or 'retime', got {reentry!r}")
        if ctrl._fast is None:
            raise ValueError("the compiled node needs the numba controller kernel (backend='numba')")
        if ctrl._fast.traj[T_CODE] == 0.0:
            raise ValueError("the compiled node needs a trajectory the kernel evaluates (a scenario kind)")
        self.index = r = int(index)
        self.ctrl = ctrl
        self.cat = catalog
        self.L = compile_layouts(catalog)
        self.dt = dt
        self.neighbours = tuple(neighbours)
        self.send = send
        self.timer = timer
        self.secoc = secoc
        self.period = int(weight_period_steps)
        self.reentry = reentry
        self.parity = float(weight_parity)
        learn = ctrl.learn
        N, cols = ctrl.W.shape
        P = len(self.neighbours)
        iv = np.zeros(kn.N_IV, np.int64)
        iv[kn.I_INDEX] = r
        iv[kn.I_SYNC_ID] = catalog.frame_id("sync")
        iv[kn.I_SENSOR_ID] = catalog.frame_id("sensor", r)
        iv[kn.I_PERIOD] = self.period
        iv[kn.I_OFFSET] = int(weight_offset)
        iv[kn.I_HB_PERIOD] = int(heartbeat_period_steps)
        iv[kn.I_WAIT_NS] = int(sensor_wait_ns)
        hold = int(sensor_hold_steps)
        iv[kn.I_HOLD] = hold
        iv[kn.I_WINDOW] = hold + 2
        iv[kn.I_MAX_GAP] = max(1, hold)
        iv[kn.I_NBR_TIMEOUT] = int(neighbour_timeout_steps)
        iv[kn.I_RETIME] = 1 if reentry == "retime" else 0
        iv[kn.I_LEARN] = 1 if learn else 0
        iv[kn.I_HAS_SENDER] = 1 if sender_cfg is not None else 0
        iv[kn.I_HAS_RX] = 1 if (P and learn) else 0
        iv[kn.I_HAS_FEC] = 1 if (P and learn and self.parity > 0) else 0
        iv[kn.I_HAS_ACC] = 1 if (knowledge_window is not None and learn) else 0
        iv[kn.I_AUTH] = 1 if secoc is not None else 0
        iv[kn.I_MAC_BYTES] = secoc.mac_bytes if secoc is not None else 8
        iv[kn.I_STRIDE_01] = period_steps(0.1, dt)
        iv[kn.I_STRIDE_001] = period_steps(0.01, dt)
        iv[kn.I_STEPS_10] = steps(10.0, dt)
        iv[kn.I_STEPS_2] = steps(2.0, dt)
        iv[kn.I_N_NBR] = P
        iv[[kn.I_SYNC_STEP, kn.I_MEAS_STEP, kn.I_DONE_STEP, kn.I_CTRL_STEP]] = -1
        iv[kn.I_NBR_CHECK] = kn.NEVER
        iv[kn.I_VIOL_SINCE] = -1
        fv = np.zeros(kn.N_FV)
        fv[kn.F_DT] = dt
        fv[kn.F_U_LIMIT] = min(float(u_limit), U_LIMIT)
        fv[kn.F_PARITY] = self.parity
        if knowledge_window is not None:
            fv[kn.F_ACC_T1], fv[kn.F_ACC_T2] = knowledge_window
        slot = np.full(2048, -1, np.int16)
        for p, j in enumerate(self.neighbours):
            slot[catalog.frame_id("weight", j)] = p
        ws_rows, wr_rows = log_rows
        st = kn.NodeState(iv, fv, np.zeros(len(kn.COUNT_KEYS), np.int64), np.zeros(4),
                          np.zeros(len(REJECT_REASONS), np.int64), np.array(self.neighbours, np.int64).reshape(P),
                          np.array([ctrl.a.get(j, 0.0) for j in self.neighbours], np.float64).reshape(P),
                          np.zeros(P, np.uint8), np.zeros(P, np.int64), np.full(P, -1, np.int64),
                          np.zeros(P, np.uint8), np.zeros((P, N, cols)), slot, np.zeros(16, np.int64), np.zeros(16),
                          np.zeros(128, np.uint8), np.zeros(4), np.zeros((ws_rows, 6), np.int64),
                          np.zeros((wr_rows, 5), np.int64))
        k = ctrl._fast
        from wmr_cosim.controller.trajectory import REF_SIZE

        ctl = kn.Ctl(ctrl.W, ctrl.nbr_sum, ctrl.beta, ctrl.xi_prev, ctrl.varrho, ctrl.tel, k.traj, k.ref,
                     np.zeros(REF_SIZE), k.P, k.axes, k.axes_n, k.gbuf, np.zeros((N, cols)))
        if sender_cfg is not None:
            wcfg, ws = sender_cfg
        else:
            wcfg, ws = cw.make_sender(r, (1, 1), "float16", catalog=catalog)
        senders = self.neighbours if (P and learn) else ()
        rcfg, wr = make_receiver(senders, (N, cols), catalog=catalog, secoc=secoc)
        fec = make_fec(rcfg)
        kw = cw.make_weight_mac(secoc)
        kc = make_hmac_key(secoc.command_key) if secoc is not None else make_sha256()
        self.N = kn.Node(st, ctl, wcfg, ws, rcfg, wr, fec, make_outcomes(64), kw, kc, make_events(MAX_EVENTS),
                         make_frames(OUT_BUFFER))
        self.sender = _Sender(self, encoding) if sender_cfg is not None else None
        self.receiver = _Receiver(self, senders) if (P and learn) else None
        self.fec = _Fec(self) if iv[kn.I_HAS_FEC] else None
        self.acc = _Acc(self, *knowledge_window) if iv[kn.I_HAS_ACC] else None
        self._event_table = kn.node_events(dt)
        self._buf = np.zeros(64, np.uint8)

    # -- the real-time entry ------------------------------------------------------------------
    def interested(self) -> set[int]:
        st = self.N.st
        return {int(st.iv[kn.I_SYNC_ID]), int(st.iv[kn.I_SENSOR_ID]),
                *(self.cat.frame_id("weight", j) for j in self.neighbours)}

    def on_message(self, msg) -> None:
        """Handle one received frame (never raises for bad frames: they are counted)."""
        data = msg.data
        n = len(data)
        buf = self._buf
        if n > 64:
            buf[:] = np.frombuffer(bytes(data[:64]), np.uint8)
        else:
            buf[:n] = np.frombuffer(bytes(data), np.uint8)
        kn.node_on_frame(self.N, self.L, int(msg.arbitration_id), flags_of(msg), n, buf)
        self._emit()

    def on_sensor_deadline(self, k: int) -> None:
        kn.node_on_timer(self.N, self.L, int(k))
        self._emit()

    def _emit(self) -> None:
        N = self.N
        out = N.out
        if out.n[0]:
            msgs = to_messages(out, time_scale=0.0)
            out.n[0] = 0
            if self.send is not None:
                for m in msgs:
                    self.send(m)
        iv = N.st.iv
        if iv[kn.I_TMR_PENDING]:
            iv[kn.I_TMR_PENDING] = 0
            if self.timer is not None:
                self.timer(int(iv[kn.I_TMR_DELAY]), int(iv[kn.I_TMR_STEP]))

    # -- what the records read ------------------------------------------------------------------
    def _i(self, i: int) -> int:
        return int(self.N.st.iv[i])

    sync_step = property(lambda self: self._i(kn.I_SYNC_STEP))
    meas_step = property(lambda self: self._i(kn.I_MEAS_STEP))
    done_step = property(lambda self: self._i(kn.I_DONE_STEP))
    ctrl_step = property(lambda self: self._i(kn.I_CTRL_STEP))
    ref_delay_steps = property(lambda self: self._i(kn.I_REF_DELAY))
    violating = property(lambda self: bool(self._i(kn.I_VIOLATING)))
    sensor_timeout = property(lambda self: bool(self._i(kn.I_SENSOR_TIMEOUT)))

    @property
    def z_max(self) -> np.ndarray:
        return self.N.st.z_max

    @property
    def u(self) -> tuple[float, float]:
        fv = self.N.st.fv
        return float(fv[kn.F_UR]), float(fv[kn.F_UL])

    @property
    def counts(self) -> dict:
        return _Counts(zip(kn.COUNT_KEYS, (int(v) for v in self.N.st.counts)))

    @property
    def events(self) -> list[tuple[int, str, str]]:
        """(step, text, level) of every event kept."""
        E = self.N.ev
        steps = [int(k) for k in E.rows[:int(E.n[0]), 0]]
        return [(k, text, level) for k, (_, text, level) in zip(steps, format_events(E, self._event_table, self.dt))]

    @property
    def weight_sent(self) -> list[tuple]:
        st = self.N.st
        return [(int(k), int(q), FMT_NAMES[int(f)], int(n), int(p), bool(tr))
                for k, q, f, n, p, tr in st.wsent[:int(st.iv[kn.I_WSENT_N])]]

    @property
    def weight_recv(self) -> list[tuple]:
        st = self.N.st
        return [(int(k), int(j), int(q), int(n), "refused" if o == OUT_REFUSED else OUTCOMES[int(o)])
                for k, j, q, n, o in st.wrecv[:int(st.iv[kn.I_WRECV_N])]]

    def rejects(self) -> dict[str, int]:
        out = {REJECT_REASONS[i]: int(n) for i, n in enumerate(self.N.st.rejects) if n}
        if self.receiver is not None:
            for key, n in self.receiver.rejects.as_dict().items():
                out[f"weight_{key}"] = n
        return {k: v for k, v in out.items() if v}

    def grow_logs(self) -> "ControllerNode":
        """Double the weight logs that are short of room (between chunks; at most MAX_WEIGHT_LOG rows)."""
        st = self.N.st
        new = {}
        for name, used in (("wsent", kn.I_WSENT_N), ("wrecv", kn.I_WRECV_N)):
            a = getattr(st, name)
            cap = a.shape[0]
            if cap < kn.MAX_WEIGHT_LOG and cap - int(st.iv[used]) < max(64, cap // 4):
                b = np.zeros((min(kn.MAX_WEIGHT_LOG, 2 * cap), a.shape[1]), a.dtype)
                b[:cap] = a
                new[name] = b
        if new:
            self.N = self.N._replace(st=st._replace(**new))
        return self

    def log_room(self) -> bool:
        """True if both weight logs are at their final size (no growth needed any more)."""
        st = self.N.st
        return st.wsent.shape[0] >= kn.MAX_WEIGHT_LOG and st.wrecv.shape[0] >= kn.MAX_WEIGHT_LOG

    # -- checkpoints ------------------------------------------------------------------------
    def state(self) -> dict:
        N = self.N
        c = self.ctrl
        st = {name: np.array(getattr(N.st, name), copy=True) for name in kn.NodeState._fields}
        return {"st": st, "ctl": {"W": c.W.copy(), "nbr_sum": c.nbr_sum.copy(), "beta": c.beta.copy(),
                                  "xi_prev": c.xi_prev.copy(), "varrho": c.varrho.copy(), "tel": c.tel.copy(),
                                  "ref": N.ctl.ref.copy(), "gbuf": N.ctl.gbuf.copy(), "acc_sum": N.ctl.acc_sum.copy()},
                "ws": cw.state(N.ws), "wr": cw.state(N.wr), "fec": cw.state(N.fec), "ev": events_state(N.ev)}

    def load_state(self, d: dict) -> None:
        N = self.N
        for name in kn.NodeState._fields:
            a = np.asarray(d["st"][name])
            cur = getattr(N.st, name)
            if a.shape != cur.shape:  # a grown log
                N = N._replace(st=N.st._replace(**{name: a.astype(cur.dtype).copy()}))
            else:
                cur[...] = a
        self.N = N
        c = self.ctrl
        for name in ("W", "nbr_sum", "beta", "xi_prev", "varrho", "tel"):
            getattr(c, name)[...] = d["ctl"][name]
        N.ctl.ref[...] = d["ctl"]["ref"]
        N.ctl.gbuf[...] = d["ctl"]["gbuf"]
        N.ctl.acc_sum[...] = d["ctl"]["acc_sum"]
        cw.load_state(N.ws, d["ws"])
        cw.load_state(N.wr, d["wr"])
        cw.load_state(N.fec, d["fec"])
        load_events_state(N.ev, d["ev"])


def make_node(sc, r: int, send: Callable | None = None, *, timer: Callable | None = None, knowledge=None,
              backend: str = "numba") -> ControllerNode:
    """Robot r's controller node: the one construction for every clock and process.

    `send(msg)` takes the node's frames (real time); `timer(delay_ns, step)` schedules
    `node.on_sensor_deadline(step)`; `knowledge` is W-bar for static runs."""
    from wmr_cosim.cosim.assembly import faults_of, make_catalog, make_secoc, node_timing, security_of

    if backend != "numba":
        raise ValueError("the compiled node runs the numba controller kernel only (backend='numba')")
    run, R, A = sc.run, sc.n_robots, sc.graph
    fc = faults_of(sc)
    tm = node_timing(sc)
    learning = run.learning
    cparams = replace(sc.controller, rho=sc.controller.rho if learning == "cooperative" else 0.0)
    neighbours = tuple(j for j in range(R) if A[r, j] != 0) if learning == "cooperative" else ()
    learn = learning != "static"
    W0 = knowledge.for_robot(r) if (knowledge is not None and learning == "static") else None
    ctrl = AdaptiveController(cparams, sc.robots[r].make_trajectory(), run.dt,
                              neighbours={j: A[r, j] for j in neighbours}, W0=W0, learn=learn, backend="numba")
    secoc = make_secoc(sc)
    cat = make_catalog(sc)
    sender = (cw.sender_from_config(r, ctrl.W.shape, sc.bus, catalog=cat, secoc=secoc)
              if (learning == "cooperative" and R > 1) else None)
    period = tm.weight_period_steps
    return ControllerNode(r, ctrl, cat, run.dt, neighbours=neighbours, sender_cfg=sender,
                          encoding=sc.bus.weight_encoding, weight_period_steps=period,
                          weight_offset=(r * period) // R, knowledge_window=run.knowledge_window if learn else None,
                          heartbeat_period_steps=tm.heartbeat_period_steps, send=send, timer=timer,
                          sensor_wait_ns=tm.sensor_wait_ns, sensor_hold_steps=fc.sensor_hold_steps,
                          neighbour_timeout_steps=tm.neighbour_timeout_steps, weight_parity=fc.weight_parity,
                          reentry=fc.reentry, secoc=secoc, u_limit=security_of(sc).command_u_max,
                          log_rows=_weight_log_size(sc, r, neighbours))
