"""The compiled controller nodes as objects: construction from a scenario, the real-time entry
(`on_message`), the counters, events and weight logs for the records, checkpoints.

`NodeSet(sc, robots, ...)` builds the stacked arrays of the nodes of `robots` (every robot in
lockstep; one in a real-time controller process); `nodes[i]` is a `ControllerNode`, the view
of row i. A real-time process calls `on_message(msg)`: the frame goes to the compiled
`node_handle`, and what the node sends comes back through `send(msg)` (python-can messages),
in order, before `on_message` returns; a sensor deadline through `timer(delay_ns, step)`,
which calls `on_sensor_deadline(step)` when due.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Callable, Sequence

import numpy as np

from wmr_cosim.bus.compiled import weights as cw
from wmr_cosim.bus.compiled.codec import compile_layouts
from wmr_cosim.bus.compiled.fec import F_REBUILT_ARRAYS, F_REBUILT_FRAMES, make_fec
from wmr_cosim.bus.compiled.frames import flags_of, make_frames, to_messages
from wmr_cosim.bus.compiled.secoc import frame_sign
from wmr_cosim.bus.compiled.sha256 import make_hmac_key, make_sha256
from wmr_cosim.bus.compiled.weights_rx import OUTCOMES, PV_LATEST_SEQ, WEIGHT_REJECT_REASONS, make_receiver
from wmr_cosim.bus.weights import FMT_NAMES, Delivered, ExchangeStats
from wmr_cosim.controller import AdaptiveController
from wmr_cosim.controller.fast import T_CODE
from wmr_cosim.controller.trajectory import REF_SIZE
from wmr_cosim.timebase import period_steps, steps

from . import node as kn
from . import nodestate as ks

__all__ = ["NodeSet", "ControllerNode", "make_node", "U_LIMIT", "MAX_EVENTS", "OUT_REFUSED"]

U_LIMIT = 65.5  # |u| the command frame can carry [V] (DBC range 65.534 V)
MAX_EVENTS = 10_000  # per node; later events are counted, not kept
OUT_BUFFER = 640  # frames one node call can send: a command, a float32 array with parity, a heartbeat
OUT_REFUSED = ks.OUT_REFUSED
_SENDER_FIELDS = cw.SenderConfig._fields
_RECEIVER_SCALARS = tuple(f for f in cw.ReceiverConfig._fields if f not in ("senders", "fids", "id_slot"))
assert len(_SENDER_FIELDS) == ks.N_SCFG and len(_RECEIVER_SCALARS) == ks.N_RCFG


class _Sender:
    """What the records read of a node's weight sender (`WeightSender`'s attributes)."""

    def __init__(self, ns: "NodeSet", i: int, encoding: str):
        self._ns, self._i = ns, i
        self.encoding = encoding

    @property
    def last(self) -> ExchangeStats | None:
        ns, i = self._ns, self._i
        return cw.last_stats(cw.SenderState(ns.WS.v[i], *([None] * 8)))

    @property
    def mirror(self) -> np.ndarray | None:
        """What the receivers hold after the last exchange (`WeightSender.mirror`; a copy), None before the first."""
        WS, i = self._ns.WS, self._i
        if not WS.v[i, cw.S_HAS_MIRROR]:
            return None
        return WS.mirror[i].reshape(self._ns.Ct.W.shape[1:]).copy()

    def force_keyframe(self) -> None:
        self._ns.WS.v[self._i, cw.S_FORCE_KEY] = 1


class _Rejects:
    def __init__(self, d: dict):
        self._d = d

    def as_dict(self) -> dict:
        return dict(sorted((k, v) for k, v in self._d.items() if v))

    @property
    def total(self) -> int:
        return sum(self._d.values())

    def __getitem__(self, k):
        return self._d.get(k, 0)


class _Receiver:
    def __init__(self, ns: "NodeSet", i: int, senders: tuple[int, ...]):
        self._ns, self._i = ns, i
        self.senders = senders

    def latest(self, sender: int) -> Delivered | None:
        """The last array accepted from `sender` (a copy), None before the first."""
        ns, i = self._ns, self._i
        p = self.senders.index(sender)
        seq = int(ns.WR.pv[i, p, PV_LATEST_SEQ])
        if seq < 0:
            return None
        return Delivered(sender, seq, ns.WR.latest[i, p].reshape(ns.Ct.W.shape[1:]).copy())

    @property
    def rejects(self) -> _Rejects:
        a = self._ns.WR.rejects[self._i]
        return _Rejects({name: int(a[j]) for j, name in enumerate(WEIGHT_REJECT_REASONS)})


class _Fec:
    def __init__(self, ns: "NodeSet", i: int):
        self._ns, self._i = ns, i

    @property
    def rebuilt_arrays(self) -> int:
        return int(self._ns.WR.fcounts[self._i, F_REBUILT_ARRAYS])

    @property
    def rebuilt_frames(self) -> int:
        return int(self._ns.WR.fcounts[self._i, F_REBUILT_FRAMES])


class _Acc:
    def __init__(self, ns: "NodeSet", i: int, t1: float, t2: float):
        self._ns, self._i = ns, i
        self.t1, self.t2 = t1, t2

    @property
    def count(self) -> int:
        return int(self._ns.Nd.iv[self._i, ks.I_ACC_COUNT])

    @property
    def sum(self) -> np.ndarray:
        return self._ns.Ct.acc_sum[self._i]

    def mean(self) -> np.ndarray:
        if self.count == 0:
            raise ValueError(f"no samples in the knowledge window [{self.t1}, {self.t2}] s")
        return self.sum / self.count


class ControllerNode:
    """Row i of a `NodeSet`: one robot's compiled node (module docstring)."""

    def __init__(self, ns: "NodeSet", i: int, ctrl: AdaptiveController, robot: int, neighbours: tuple[int, ...],
                 encoding: str, period: int):
        self.ns, self.i = ns, i
        self.index = robot
        self.ctrl = ctrl
        self.cat = ns.cat
        self.dt = ns.dt
        self.neighbours = neighbours
        self.period = period
        self.send: Callable | None = None
        self.timer: Callable | None = None
        iv = ns.Nd.iv[i]
        self.sender = _Sender(ns, i, encoding) if iv[ks.I_HAS_SENDER] else None
        self.receiver = _Receiver(ns, i, neighbours) if iv[ks.I_HAS_RX] else None
        self.fec = _Fec(ns, i) if iv[ks.I_HAS_FEC] else None
        fv = ns.Nd.fv[i]
        self.acc = _Acc(ns, i, float(fv[ks.F_ACC_T1]), float(fv[ks.F_ACC_T2])) if iv[ks.I_HAS_ACC] else None

    # -- the real-time entry ------------------------------------------------------------------
    def interested(self) -> set[int]:
        iv = self.ns.Nd.iv[self.i]
        return {int(iv[ks.I_SYNC_ID]), int(iv[ks.I_SENSOR_ID]), *(self.cat.frame_id("weight", j) for j in self.neighbours)}

    def on_message(self, msg) -> None:
        """Handle one received frame (never raises for bad frames: they are counted)."""
        self.ns.handle(self.i, -1, msg)

    def on_sensor_deadline(self, k: int) -> None:
        self.ns.handle(self.i, int(k), None)

    # -- what the records read ------------------------------------------------------------------
    def _v(self, col: int) -> int:
        return int(self.ns.Nd.iv[self.i, col])

    sensor_id = property(lambda self: self._v(ks.I_SENSOR_ID))
    sync_step = property(lambda self: self._v(ks.I_SYNC_STEP))
    meas_step = property(lambda self: self._v(ks.I_MEAS_STEP))
    done_step = property(lambda self: self._v(ks.I_DONE_STEP))
    ctrl_step = property(lambda self: self._v(ks.I_CTRL_STEP))
    ref_delay_steps = property(lambda self: self._v(ks.I_REF_DELAY))
    violating = property(lambda self: bool(self._v(ks.I_VIOLATING)))
    sensor_timeout = property(lambda self: bool(self._v(ks.I_SENSOR_TIMEOUT)))

    @property
    def z_max(self) -> np.ndarray:
        return self.ns.Nd.fv[self.i, ks.F_ZMAX:ks.F_ZMAX + 4]

    @property
    def u(self) -> tuple[float, float]:
        fv = self.ns.Nd.fv[self.i]
        return float(fv[ks.F_UR]), float(fv[ks.F_UL])

    @property
    def vel(self) -> tuple[float, float]:
        fv = self.ns.Nd.fv[self.i]
        return float(fv[ks.F_V]), float(fv[ks.F_W])

    @property
    def counts(self) -> dict:
        a = self.ns.Nd.iv[self.i, ks.C0:]
        return dict(zip(ks.COUNT_KEYS, (int(v) for v in a)))

    @property
    def events(self) -> list[tuple[int, str, str]]:
        """(step, text, level) of every event kept."""
        Nd, i = self.ns.Nd, self.i
        table = self.ns.event_table
        out = []
        for row, vals in zip(Nd.ev[i, :int(Nd.iv[i, ks.I_EV_N])], Nd.evf[i]):
            text, level = table[int(row[1])](row, vals)
            out.append((int(row[0]), text, level))
        return out

    @property
    def weight_sent(self) -> list[tuple]:
        return self.weight_sent_from(0)

    @property
    def weight_recv(self) -> list[tuple]:
        return self.weight_recv_from(0)

    def weight_sent_from(self, start: int) -> list[tuple]:
        """Rows [start:] of `weight_sent` (a reader that follows the log as a run goes on)."""
        Nd, i = self.ns.Nd, self.i
        return [(int(k), int(q), FMT_NAMES[int(f)], int(n), int(p), bool(tr))
                for k, q, f, n, p, tr in Nd.wsent[i, start:int(Nd.iv[i, ks.I_WSENT_N])]]

    def weight_recv_from(self, start: int) -> list[tuple]:
        """Rows [start:] of `weight_recv`."""
        Nd, i = self.ns.Nd, self.i
        return [(int(k), int(j), int(q), int(n), "refused" if o == OUT_REFUSED else OUTCOMES[int(o)])
                for k, j, q, n, o in Nd.wrecv[i, start:int(Nd.iv[i, ks.I_WRECV_N])]]

    def neighbour_weights(self) -> dict[int, np.ndarray]:
        """robot -> the latest accepted array of each neighbour in the consensus term (the former
        `ctrl.nbr`; copies)."""
        Nd, i = self.ns.Nd, self.i
        return {int(Nd.nbr[i, p, ks.NB_ROBOT]): Nd.nbr_W[i, p].copy() for p in range(len(self.neighbours))
                if Nd.nbr[i, p, ks.NB_PRESENT]}

    def rejects(self) -> dict[str, int]:
        out = {ks.NODE_REJECTS[j]: int(n) for j, n in enumerate(self.ns.Nd.rej[self.i]) if n}
        if self.receiver is not None:
            for key, n in self.receiver.rejects.as_dict().items():
                out[f"weight_{key}"] = n
        return {k: v for k, v in out.items() if v}


def _log_rows(sc, neighbours) -> tuple[int, int]:
    """Initial rows of the weight logs (they grow between chunks, up to MAX_WEIGHT_LOG)."""
    ex = sc.run.n_steps // max(1, period_steps(sc.bus.weight_period, sc.run.dt)) + 2
    return min(ks.MAX_WEIGHT_LOG, ex + 16), min(ks.MAX_WEIGHT_LOG, ex * max(1, len(neighbours)) * 2 + 64)


class NodeSet:
    """The compiled nodes of some robots of a scenario, their arrays stacked (module docstring)."""

    def __init__(self, sc, robots: Sequence[int] | None = None, *, knowledge=None, send: Callable | None = None,
                 timer: Callable | None = None):
        from wmr_cosim.cosim.parts import faults_of, make_catalog, make_secoc, node_timing, security_of

        robots = list(range(sc.n_robots)) if robots is None else [int(r) for r in robots]
        self.robots = robots
        n_nodes = len(robots)
        run, R, A = sc.run, sc.n_robots, sc.graph
        self.dt = dt = run.dt
        fc = faults_of(sc)
        tm = node_timing(sc)
        learning = run.learning
        learn = learning != "static"
        self.cat = cat = make_catalog(sc)
        self.L = compile_layouts(cat)
        self.secoc = secoc = make_secoc(sc)
        cparams = replace(sc.controller, rho=sc.controller.rho if learning == "cooperative" else 0.0)
        nbrs = [tuple(j for j in range(R) if A[r, j] != 0) if learning == "cooperative" else () for r in robots]
        P = max([len(x) for x in nbrs] + [1])
        ctrls = []
        for r, nb in zip(robots, nbrs):
            W0 = knowledge.for_robot(r) if (knowledge is not None and learning == "static") else None
            c = AdaptiveController(cparams, sc.robots[r].make_trajectory(), dt, neighbours={j: A[r, j] for j in nb},
                                   W0=W0, learn=learn, backend="numba")
            if c._fast.traj[T_CODE] == 0.0:
                raise ValueError(f"robots[{r}].trajectory: the compiled node evaluates the scenario kinds only")
            ctrls.append(c)
        N, cols = ctrls[0].W.shape
        k0 = ctrls[0]._fast
        G = k0.gbuf.shape[0]
        Ct = ks.Ctls(np.zeros((n_nodes, N, cols)), np.zeros((n_nodes, N, cols)), np.zeros((n_nodes, N, cols)),
                     np.zeros((n_nodes, 2)), np.zeros((n_nodes, 2)), np.zeros((n_nodes, 2)),
                     np.zeros((n_nodes, ctrls[0].tel.shape[0])), np.zeros((n_nodes, k0.traj.shape[0])),
                     np.zeros((n_nodes, REF_SIZE)), np.zeros(REF_SIZE), np.zeros((n_nodes, k0.P.shape[0])),
                     np.zeros((n_nodes, G)), k0.axes.copy(), k0.axes_n.copy())
        for i, c in enumerate(ctrls):  # the controllers' arrays become rows of the stacked ones
            for name in ("W", "nbr_sum", "beta", "xi_prev", "varrho", "tel"):
                getattr(Ct, name)[i] = getattr(c, name)
                setattr(c, name, getattr(Ct, name)[i])
            Ct.traj[i] = c._fast.traj
            Ct.P[i] = c._fast.P
            c._fast.ref = Ct.ref[i]
            c._fast.gbuf = Ct.gbuf[i]
        self.Ct = Ct
        ws_rows = max(_log_rows(sc, nb)[0] for nb in nbrs)
        wr_rows = max(_log_rows(sc, nb)[1] for nb in nbrs)
        Nd = ks.Nodes(np.zeros((n_nodes, ks.N_IV), np.int64), np.zeros((n_nodes, ks.N_FV)),
                      np.zeros((n_nodes, len(ks.NODE_REJECTS)), np.int64), np.zeros((n_nodes, P, 5), np.int64),
                      np.zeros((n_nodes, P)), np.zeros((n_nodes, P, N, cols)), np.full((n_nodes, 2048), -1, np.int16),
                      np.zeros((n_nodes, ws_rows, 6), np.int64), np.zeros((n_nodes, wr_rows, 5), np.int64),
                      np.zeros((n_nodes, MAX_EVENTS, 6), np.int64), np.zeros((n_nodes, MAX_EVENTS, 3)),
                      np.zeros(32, np.int64), np.zeros(32), np.zeros(128, np.uint8))
        self.Nd = Nd
        period = tm.weight_period_steps
        hold = int(fc.sensor_hold_steps)
        for i, (r, nb, c) in enumerate(zip(robots, nbrs, ctrls)):
            iv, fv = Nd.iv[i], Nd.fv[i]
            iv[ks.I_INDEX] = r
            iv[ks.I_SYNC_ID] = cat.frame_id("sync")
            iv[ks.I_SENSOR_ID] = cat.frame_id("sensor", r)
            iv[ks.I_CMD_ID] = cat.frame_id("command", r)
            iv[ks.I_HB_ID] = cat.frame_id("heartbeat", r)
            iv[ks.I_PERIOD] = period
            iv[ks.I_OFFSET] = (r * period) // R
            iv[ks.I_HB_PERIOD] = tm.heartbeat_period_steps
            iv[ks.I_WAIT_NS] = tm.sensor_wait_ns
            iv[ks.I_HOLD] = hold
            iv[ks.I_WINDOW] = hold + 2
            iv[ks.I_MAX_GAP] = max(1, hold)
            iv[ks.I_NBR_TIMEOUT] = tm.neighbour_timeout_steps
            iv[ks.I_RETIME] = 1 if fc.reentry == "retime" else 0
            iv[ks.I_LEARN] = 1 if learn else 0
            iv[ks.I_HAS_SENDER] = 1 if (learning == "cooperative" and R > 1) else 0
            iv[ks.I_HAS_RX] = 1 if (nb and learn) else 0
            iv[ks.I_HAS_FEC] = 1 if (nb and learn and fc.weight_parity > 0) else 0
            iv[ks.I_HAS_ACC] = 1 if learn else 0
            iv[ks.I_AUTH] = 1 if secoc is not None else 0
            iv[ks.I_MAC_BYTES] = secoc.mac_bytes if secoc is not None else 8
            iv[ks.I_STRIDE_01] = period_steps(0.1, dt)
            iv[ks.I_STRIDE_001] = period_steps(0.01, dt)
            iv[ks.I_STEPS_10] = steps(10.0, dt)
            iv[ks.I_STEPS_2] = steps(2.0, dt)
            iv[ks.I_N_NBR] = len(nb)
            for col in (ks.I_SYNC_STEP, ks.I_MEAS_STEP, ks.I_DONE_STEP, ks.I_CTRL_STEP, ks.I_VIOL_SINCE):
                iv[col] = -1
            iv[ks.I_NBR_CHECK] = ks.NEVER
            fv[ks.F_DT] = dt
            fv[ks.F_U_LIMIT] = min(float(security_of(sc).command_u_max), U_LIMIT)
            fv[ks.F_PARITY] = float(fc.weight_parity)
            fv[ks.F_ACC_T1], fv[ks.F_ACC_T2] = run.knowledge_window
            for p, j in enumerate(nb):
                Nd.nbr[i, p, ks.NB_ROBOT] = j
                Nd.nbr[i, p, ks.NB_SEEN] = -1
                Nd.nbr_a[i, p] = c.a.get(j, 0.0)
                Nd.slot[i, cat.frame_id("weight", j)] = p
        # weight senders and receivers, stacked
        # (no node sends without cooperative learning: a one-row placeholder, whatever the network's size)
        NS = N if (learning == "cooperative" and R > 1) else 1
        scfgs = [cw.sender_from_config(r, (NS, cols), sc.bus, catalog=cat, secoc=secoc) for r in robots]
        S0 = scfgs[0][1]
        self.WS = ks.Senders(np.array([[getattr(cfg, f) if f != "threshold" else 0 for f in _SENDER_FIELDS]
                                       for cfg, _ in scfgs], np.int64),
                             np.array([[cfg.threshold] for cfg, _ in scfgs], np.float64),
                             np.zeros((n_nodes, S0.v.shape[0]), np.int64), np.zeros((n_nodes, NS * cols)),
                             S0.recon, S0.absd, S0.idx, S0.hist, S0.stream, S0.head, S0.mac)
        rxs = [make_receiver(nb if (nb and learn) else (), (N, cols), catalog=cat, secoc=secoc) for nb in nbrs]
        fecs = [make_fec(rc) for rc, _ in rxs]
        pad = [make_receiver(tuple(range(P)), (N, cols), catalog=cat, secoc=secoc)]  # the P-slot shapes
        rc0, R0 = pad[0]
        D0 = make_fec(rc0)

        def stack(get, like):
            out = np.zeros((n_nodes,) + like.shape, like.dtype)
            for i, (rc, Rs) in enumerate(rxs):
                a = get(rc, Rs, fecs[i])
                out[i, :a.shape[0]] = a
            return out

        ids = np.stack([rc.id_slot for rc, _ in rxs]) if n_nodes else np.zeros((0, 2048), np.int64)
        self.WR = ks.Receivers(
            np.array([[getattr(rc, f) for f in _RECEIVER_SCALARS] for rc, _ in rxs], np.int64),
            stack(lambda rc, Rs, D: rc.senders, rc0.senders), stack(lambda rc, Rs, D: rc.fids, rc0.fids), ids,
            stack(lambda rc, Rs, D: Rs.pv, R0.pv), stack(lambda rc, Rs, D: Rs.segs, R0.segs),
            stack(lambda rc, Rs, D: Rs.have, R0.have), stack(lambda rc, Rs, D: Rs.mirror, R0.mirror),
            stack(lambda rc, Rs, D: Rs.latest, R0.latest), stack(lambda rc, Rs, D: Rs.rejects, R0.rejects),
            stack(lambda rc, Rs, D: Rs.counts, R0.counts), R0.cand, R0.head, R0.mac,
            stack(lambda rc, Rs, D: D.gv, D0.gv), stack(lambda rc, Rs, D: D.dmask, D0.dmask),
            stack(lambda rc, Rs, D: D.dpay, D0.dpay), stack(lambda rc, Rs, D: D.pmask, D0.pmask),
            stack(lambda rc, Rs, D: D.ppay, D0.ppay), stack(lambda rc, Rs, D: D.counts, D0.counts),
            D0.A, D0.B, D0.missing, D0.prow, D0.out, D0.nout, np.zeros(2, np.int64), np.zeros((64, 4), np.int64))
        self.Nd = Nd = Nd._replace(nbr_W=self.WR.latest.reshape(n_nodes, P, N, cols))  # (a view: node.py)
        self.KW = cw.make_weight_mac(secoc)
        self.KC = make_hmac_key(secoc.command_key) if secoc is not None else make_sha256()
        self.OUT = make_frames(OUT_BUFFER)
        self.event_table = ks.node_events(dt)
        self.nodes = [ControllerNode(self, i, c, r, nb, sc.bus.weight_encoding, period)
                      for i, (r, nb, c) in enumerate(zip(robots, nbrs, ctrls))]
        for n in self.nodes:
            n.send, n.timer = send, timer
        self._buf = np.zeros(64, np.uint8)

    def set_session(self, nonce: bytes) -> None:
        """Switch every MAC key to the session of `nonce` (bus.secoc; a real-time controller, at the
        plant side's authenticated HELLO). The compiled contexts are rewritten in place."""
        if self.secoc is None:
            return
        self.secoc = self.secoc.session(nonce)
        for old, new in ((self.KW, cw.make_weight_mac(self.secoc)), (self.KC, make_hmac_key(self.secoc.command_key))):
            for a, b in zip(old, new):
                a[...] = b

    def sign(self, msg, pdu: int):
        """This process's MAC on a secured frame it builds in Python (a "ready" heartbeat) in place,
        the compiled rule of the node (`bus.compiled.secoc`); returns msg."""
        if self.secoc is None:
            return msg
        n = len(msg.data)
        buf = np.zeros(64 + 64, np.uint8)
        buf[:n] = np.frombuffer(bytes(msg.data), np.uint8)
        if frame_sign(self.KC, int(msg.arbitration_id), buf, pdu, n, self.secoc.mac_bytes, buf[64:]) == n:
            msg.data = bytearray(buf[:n].tobytes())
        return msg

    def args(self) -> tuple:
        """The arrays `node_handle` takes, in its order (before L)."""
        return (self.Nd, self.Ct, self.WS, self.WR, self.KW, self.KC, self.OUT)

    def handle(self, i: int, timer_step: int, msg) -> None:
        """Node i takes `msg` (or its sensor deadline of `timer_step`); then its frames and timer."""
        if msg is not None:
            data = msg.data
            n = len(data)
            buf = self._buf
            m = min(n, 64)
            buf[:m] = np.frombuffer(bytes(data[:m]), np.uint8)
            kn.node_handle(self.Nd, self.Ct, self.WS, self.WR, self.KW, self.KC, self.OUT, self.L, i, -1,
                           int(msg.arbitration_id), flags_of(msg), n, buf)
        else:
            kn.node_handle(self.Nd, self.Ct, self.WS, self.WR, self.KW, self.KC, self.OUT, self.L, i, timer_step,
                           -1, 0, 0, self._buf)
        node = self.nodes[i]
        out = self.OUT
        if out.n[0]:
            msgs = to_messages(out, time_scale=0.0)
            out.n[0] = 0
            if node.send is not None:
                for m in msgs:
                    node.send(m)
        iv = self.Nd.iv[i]
        if iv[ks.I_TMR_PENDING]:
            iv[ks.I_TMR_PENDING] = 0
            if node.timer is not None:
                node.timer(int(iv[ks.I_TMR_DELAY]), int(iv[ks.I_TMR_STEP]))

    def grow_logs(self, need: int) -> bool:
        """Grow the weight logs short of `need` free rows (between chunks; doubling, at most
        MAX_WEIGHT_LOG rows, where the compiled node counts what it cannot keep); True if grown."""
        Nd = self.Nd
        new = {}
        for name, used in (("wsent", ks.I_WSENT_N), ("wrecv", ks.I_WRECV_N)):
            a = getattr(Nd, name)
            cap = a.shape[1]
            free = cap - int(Nd.iv[:, used].max(initial=0))
            if cap < ks.MAX_WEIGHT_LOG and free < max(need, 64):
                b = np.zeros((a.shape[0], min(ks.MAX_WEIGHT_LOG, max(2 * cap, cap - free + 2 * need)), a.shape[2]),
                             a.dtype)
                b[:, :cap] = a
                new[name] = b
        if new:
            self.Nd = Nd._replace(**new)
        return bool(new)

    def logs_final(self) -> bool:
        return self.Nd.wsent.shape[1] >= ks.MAX_WEIGHT_LOG and self.Nd.wrecv.shape[1] >= ks.MAX_WEIGHT_LOG

    # -- checkpoints ------------------------------------------------------------------------
    _SCRATCH = {"Nodes": ("si", "sf", "sb", "nbr_W"), "Ctls": ("ref2", "axes", "axes_n"),
                "Senders": ("recon", "absd", "idx", "hist", "stream", "head", "mac"),
                "Receivers": ("cand", "head", "mac", "A", "B", "missing", "prow", "fout", "nout", "on", "orows")}
    # the weight senders' and receivers' configuration: built from the scenario, never taken from a
    # checkpoint (its crc_fn column is the address of the library CRC-32 in THIS process: a
    # checkpoint's address, from another process, would be called by the compiled CRC)
    _CONFIG = {"Nodes": (), "Ctls": (), "Senders": ("cfg", "cfgf"), "Receivers": ("cfg", "senders", "fids", "id_slot")}

    def state(self) -> dict:
        out = {}
        for name in ("Nd", "Ct", "WS", "WR"):
            X = getattr(self, name)
            skip = self._SCRATCH[type(X).__name__] + self._CONFIG[type(X).__name__]
            out[name] = {f: np.array(getattr(X, f), copy=True) for f in X._fields if f not in skip}
        return out

    def load_state(self, st: dict) -> None:
        for name in ("Nd", "Ct", "WS", "WR"):
            X = getattr(self, name)
            new = {}
            config = self._CONFIG[type(X).__name__]
            for f, a in st[name].items():
                if f in config:
                    continue
                a = np.asarray(a)
                cur = getattr(X, f)
                if a.shape != cur.shape:  # a grown log
                    new[f] = a.astype(cur.dtype).copy()
                else:
                    cur[...] = a
            if new:
                setattr(self, name, X._replace(**new))


def make_node(sc, r: int, send: Callable | None = None, *, timer: Callable | None = None,
              knowledge=None) -> ControllerNode:
    """Robot r's node alone (a real-time controller process): `send(msg)` takes its frames,
    `timer(delay_ns, step)` schedules `node.on_sensor_deadline(step)`; `knowledge` is W-bar for
    static runs."""
    return NodeSet(sc, [r], knowledge=knowledge, send=send, timer=timer).nodes[0]
