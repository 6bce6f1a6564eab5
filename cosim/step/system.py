"""Scenario -> the compiled lockstep system: every array the chunk works on (`chunk.Lock`) and the
Python views the records read.

The one place that builds a compiled co-simulation: the catalog's layout tables, the plant
FMUs (called by address), the plant bridge, the controller nodes, the bus model (one wire, or a
network for `bus.topology = "local"`), the sampler rows over the trace, the log writers, the
fault manipulator when the scenario injects faults.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from wmr_cosim.bus.compiled.codec import compile_layouts
from wmr_cosim.bus.compiled.frames import make_frames, to_messages
from wmr_cosim.bus.compiled import sched as cs
from wmr_cosim.bus.compiled import sched_host
from wmr_cosim.bus.compiled import sched_stats
from wmr_cosim.bus.log import log_channel
from wmr_cosim.bus.logtime import LOG_EPOCH
from wmr_cosim.bus.logwriter import LogWriter
from wmr_cosim.bus.topology import log_names, segment_index, segments
from wmr_cosim.controller.fast import trajectory_vector
from wmr_cosim.controller.trajectory import REF_SIZE
from wmr_cosim.plant_fmus.compiled import comp_addresses, function_addresses, plant_times, value_references
from wmr_cosim.timebase import period_steps, to_ns

from ..parts import check_lockstep_url, faults_of, make_catalog, make_secoc, node_timing, plant_of, \
    security_of
from ..records.sampler import DEADLINE_MERGE_S, DEADLINE_SPAN_S, FAULT_SERIES, BusSeries, DeadlineLog, Sampler
from ..scenario import Scenario
from .plants import open_plants
from .bridge import PlantBridge
from .chunk import (N_XIV, X_FAULTS, X_INJECT_K, X_NETWORK, X_NODES, X_PER_STEP, X_PHASE, X_POOL_ROOM, X_R,
                    X_REPLACED, X_STEP_NS, X_SYNC_ID, X_WLOG_ROOM, Lock)
from .faultview import FaultManipulator, dummy_faults
from .nodeview import NodeSet
from .nodestate import F_U_LIMIT
from .parallel import P_ON, frame_lengths, make_par, par_view
from .sampler import (N_SIV, PLANT_COLS, S_BUS, S_EXCH_N, S_N, S_NODES, S_NSNAP, S_NWIRES, S_RECORD_EVERY,
                      S_SNAP_EVERY, S_WEIGHT_KIND, SamplerRows)

__all__ = ["LockstepSystem", "SchedView"]


class SchedView:
    """What the records read of the compiled bus model (`BusScheduler`'s / `BusNetwork`'s attributes)."""

    def __init__(self, S, kind_names: list[str], names: list[str]):
        self.S = S
        self.kind_names = list(kind_names)
        self.names = list(names)
        self.step_ns = int(S.cfg[cs.CF_STEP])
        if len(self.names) > 1:
            self.per_bus = self._per_bus  # several buses: each one's figures (records.metrics)

    @property
    def busy_ns(self) -> int:
        return cs.busy_ns(self.S)

    def pending(self) -> int:
        return cs.pending(self.S)

    @property
    def max_backlog(self) -> int:
        return int(self.S.ctr[cs.C_MAX_BACKLOG])

    def stats(self) -> dict:
        return sched_stats.stats_dict(self.S, self.kind_names)

    def queued_ids(self) -> list[int]:
        """IDs of the frames queued or on a wire, in pool order (`BusScheduler`'s ready, future and
        in-flight frames; as many as `pending()` on one wire)."""
        pool = self.S.pool
        st = pool[:, cs.P_STATE]
        return [int(f) for f in pool[(st == cs.PS_QUEUED) | (st == cs.PS_WIRE), cs.P_FID]]

    def _per_bus(self) -> dict:
        return sched_stats.per_bus_dict(self.S, self.names, self.kind_names)


class _Group:
    """Several log writers, one per bus of a network (each bus's own log)."""

    def __init__(self, writers: list[LogWriter]):
        self.writers = writers

    def stop(self) -> None:
        for w in self.writers:
            w.stop()


def serial_reason(sc) -> str | None:
    """Why a scenario's nodes answer on one thread even with parallel nodes asked for, or None."""
    if sc.n_robots < 2:
        return "one robot"
    if faults_of(sc).injects:
        return "injected faults (the manipulator reads every frame's data)"
    if sc.network_fmus:
        return "Network FMUs (they read every frame's data)"
    return None


class LockstepSystem:
    """Everything one compiled lockstep co-simulation is made of (module docstring)."""

    def __init__(self, sc: Scenario, *, fmu_path=None, knowledge=None, log_path=None, log_append: bool = False,
                 chunk_steps: int = 500, log_epoch: int = LOG_EPOCH, parallel_nodes: bool = False):
        check_lockstep_url(sc.bus.url)
        self.sc = sc
        self.log_epoch = log_epoch  # the logs' time base: candump stamps are log_epoch + t (bus.logtime)
        run, R = sc.run, sc.n_robots
        self.cat = cat = make_catalog(sc)
        self.L = compile_layouts(cat)
        self.timing = tm = node_timing(sc)
        self.fmi = plant_of(sc).fmi  # the plants' FMI version: PlantFMU (2) or PlantFMU3 (3) instances
        self.plants: list = []
        self.writers: list[LogWriter] = []
        self.taps: list = []  # Cosimulation.tap
        self.netfmus = None  # [[network_fmus]]: cosim.step.netview.NetworkFmuSet
        try:
            self.plants = open_plants(sc, fmu_path, compiled_log=True)
            self.y = np.array([p.outputs() for p in self.plants])
            sec = security_of(sc)
            dt = run.dt
            self.bridge = PlantBridge(sc.names, cat, dt, tm.command_timeout_steps, conflict=sec.conflict,
                                      u_max=sec.command_u_max, secoc=make_secoc(sc),
                                      deadline_merge=max(1, period_steps(DEADLINE_MERGE_S, dt)),
                                      deadline_span=max(1, period_steps(DEADLINE_SPAN_S, dt)))
            from .netview import NetworkFmuSet

            self.netfmus = NetworkFmuSet(sc)
            self.ns = NodeSet(sc, knowledge=knowledge)
            self.nodes = self.ns.nodes
            self._build_sched()
            self._build_sampler()
            self._open_logs(log_path, log_append)
            fc = faults_of(sc)
            self.faults = None
            if fc.injects:
                self.faults = FaultManipulator(fc, seed=run.seed, dt=dt, names=sc.names, catalog=cat,
                                               weight_shape=self.nodes[0].ctrl.W.shape)
                self.bridge.fault_events = self.faults.event_table
            self.chunk_steps = int(chunk_steps)
            self._build_par(parallel_nodes)
            self.X = self._lock()
            self.X.iv[X_PHASE] = -1
            if self.faults is not None:
                self.X.iv[X_FAULTS] = 1
                self.X.iv[X_INJECT_K] = self.faults.next_injection(0)
        except BaseException:
            self.close()
            raise

    # -- construction ---------------------------------------------------------------------------
    def _build_sched(self) -> None:
        sc, cat = self.sc, self.cat
        b = sc.bus
        kind_of_id, kind_names = cs.kind_table(cat.kind_map())
        self.kind_names = kind_names
        segs = segments(sc.n_robots, b.topology)
        self.bus_names = [s.name for s in segs]
        step_ns = to_ns(sc.run.dt)
        W = len(segs)
        route = None
        self.wire_robot = np.full(W, -1, np.int64)
        if W > 1:
            table: dict[int, int] = {}
            for fid in cat.kind_map():
                kind, robot = cat.kind_of(fid)
                if kind == "sync":
                    table[fid] = -1
                elif kind in segs[1].kinds and robot is not None and robot < sc.n_robots:
                    table[fid] = segment_index(segs, kind, robot)
            route = np.zeros(2048, np.int16)
            for fid, w in table.items():
                route[fid] = w
            for i, s in enumerate(segs):
                if s.carries_steps:
                    self.wire_robot[i] = s.robots[0]
        exact = bool(sc.network_fmus)  # Network FMUs' frames may be of any format: each timed in its own
        self.per_step = cs.max_deliveries_per_step(step_ns, b.nominal_bitrate, b.data_bitrate, b.brs or exact, True, W)
        # frames one step can queue: SYNC on every wire, the sensor frames, every node's command,
        # heartbeat and a whole weight exchange with parity (a babbler queues one at a time)
        self.pool_room = W + sc.n_robots * 600 + 64 + 2 * len(faults_of(sc).babble)
        record_every = sc.run.record_every
        self.S = cs.make_sched(W, step_ns, b.nominal_bitrate, b.data_bitrate, b.brs, True, kind_of_id, len(kind_names),
                               route, [i for i, s in enumerate(segs) if s.carries_steps],
                               pool_capacity=max(4096, 2 * self.pool_room), timer_capacity=max(256, 8 * sc.n_robots),
                               obs_capacity=self.per_step * (record_every + 1) + 64, exact_formats=exact)
        self.sched = SchedView(self.S, kind_names, self.bus_names)

    def _build_sampler(self) -> None:
        sc = self.sc
        R = sc.n_robots
        N = self.nodes[0].ctrl.W.shape[0]
        fc = faults_of(sc)
        sp = Sampler(sc, trajectories=[n.ctrl.traj for n in self.nodes], nodes=self.nodes, sched=None,
                     fault_totals=(lambda: [0] * len(FAULT_SERIES)) if fc.injects else None, n_weights=N)
        n_rec = sp.trace.capacity
        sp.bus = BusSeries(self.kind_names, n_rec, sc.names)
        sp.deadlines = DeadlineLog(sc.names, sc.run.dt)
        self.sampler = sp
        tr = sp.trace
        iv = np.zeros(N_SIV, np.int64)
        iv[S_RECORD_EVERY] = sc.run.record_every
        iv[S_SNAP_EVERY] = sp.snap_every
        iv[S_NODES] = 1
        iv[S_WEIGHT_KIND] = self.kind_names.index("weight") if "weight" in self.kind_names else -1
        iv[S_BUS] = 1
        iv[S_NWIRES] = len(self.bus_names)
        K = len(self.kind_names)
        window = self.per_step * (sc.run.record_every + 1) + 64
        plant = np.array([[getattr(rb.plant, c) for c in PLANT_COLS] for rb in sc.robots], np.float64)
        trajs = np.stack([trajectory_vector(n.ctrl.traj) for n in self.nodes])
        fault_rec = sp.fault_rec if sp.fault_rec is not None else np.zeros((n_rec, 0))
        self.bus_exchanges = None
        n_ex = max(64, 4 * sc.run.n_steps // max(1, self.timing.weight_period_steps) * max(1, R) // max(1, R) + 64)
        self.SR = SamplerRows(iv, np.array([sc.run.dt, 0.0]), tr.t, tr.x, tr.y, tr.theta, tr.xd, tr.yd, tr.z,
                              tr.z_ratio, tr.f, tr.fhat, tr.w_norm, tr.u, tr.i, tr.beta, tr.bus_load, tr.w_snap_t,
                              tr.w_snap, sp.X, sp.u_peak, sp.u_applied_peak, sp.u_limit, sp.i_peak, plant, trajs,
                              np.zeros(REF_SIZE), sp.bus.stats, sp.bus.backlog, np.zeros((K, window), np.int64),
                              np.zeros((K, window), np.int64), np.zeros(K, np.int64), np.full(32, -1, np.int64),
                              np.zeros((n_ex, 5), np.int64), fault_rec)

    def _build_par(self, wanted: bool) -> None:
        """Parallel nodes (cosim.step.parallel): only asked for, fault-free, without Network FMUs,
        with two nodes or more; a node whose command or heartbeat might not encode answers serial."""
        ns = self.ns
        Nd, Ct = ns.Nd, ns.Ct
        self.par = make_par(len(self.nodes), Nd, Ct, self.per_step)
        self.parallel_nodes = bool(wanted and serial_reason(self.sc) is None)
        if self.parallel_nodes:
            lens = self.par["lens"]
            frame_lengths(self.L, ns.KC, Nd.iv, np.ascontiguousarray(Nd.fv[:, F_U_LIMIT]),
                          np.int64(self.sc.run.n_steps), lens, np.zeros(128, np.uint8))
            self.par["iv"][P_ON] = 1

    def _open_logs(self, log_path, append: bool) -> None:
        self.log_buf = make_frames(max(16384, 64 * self.per_step))
        self.logger = None
        if log_path is None:
            return
        sc = self.sc
        url = sc.bus.url
        if len(self.bus_names) > 1:
            names = log_names(Path(log_path).name, sc.n_robots, sc.bus.topology)
            for name, bus_name in zip(names, self.bus_names):
                self.writers.append(LogWriter(Path(log_path).parent / name, f"{log_channel(url)}-{bus_name}",
                                              append=append, epoch=self.log_epoch))
            self.logger = _Group(self.writers)
        else:
            self.writers.append(LogWriter(log_path, log_channel(url), append=append, epoch=self.log_epoch))
            self.logger = self.writers[0]

    def _lock(self) -> Lock:
        sc = self.sc
        R = sc.n_robots
        iv = np.zeros(N_XIV, np.int64)
        iv[X_R] = R
        iv[X_NODES] = len(self.nodes)
        iv[X_STEP_NS] = to_ns(sc.run.dt)
        iv[X_SYNC_ID] = self.cat.frame_id("sync")
        iv[X_NETWORK] = 1 if len(self.bus_names) > 1 else 0
        iv[X_PER_STEP] = self.per_step
        iv[X_WLOG_ROOM] = 0 if self.ns.logs_final() else 2 * self.per_step
        iv[X_POOL_ROOM] = self.pool_room
        iv[X_REPLACED] = self.netfmus.replaced_mask
        interest = np.zeros(2048, np.int64)
        for r, n in enumerate(self.nodes):
            for fid in n.interested():
                interest[fid] |= 1 << r
        known = (interest != 0).astype(np.uint8)
        vr_in, vr_out = value_references(self.plants)
        ns = self.ns
        F = self.faults.F if self.faults is not None else (self.X.F if hasattr(self, "X") else dummy_faults(R))
        return Lock(iv, np.array([sc.run.dt]), self.L, self.bridge.S, self.bridge.E, self.S, ns.Nd, ns.Ct, ns.WS,
                    ns.WR, ns.KW, ns.KC, ns.OUT, F, make_frames(8), self.y, function_addresses(self.plants),
                    comp_addresses(self.plants), plant_times(self.plants), vr_in, vr_out,
                    np.zeros(R, np.int32), self.SR, self.log_buf, interest, known, self.wire_robot,
                    np.zeros(64, np.uint8), np.zeros(4, np.int64), np.zeros(len(FAULT_SERIES)), np.zeros(8, np.int64),
                    self.netfmus.NF, par_view(self.par, ns.Nd, ns.Ct, ns.KC))

    def relock(self) -> None:
        """Rebuild the chunk's tuple after a view replaced an array (grown logs); the FMU times stay."""
        old = self.X
        self.X = self._lock()._replace(iv=old.iv, ft=old.ft, Q=old.Q)

    # -- between chunks -------------------------------------------------------------------------
    def enqueue_frames(self, F, k: int) -> int:
        """Frames of a foreign node into the bus model at t = k dt (`Cosimulation.inject`)."""
        from wmr_cosim.bus.compiled.sched import sched_enqueue

        t_ns = np.int64(k * int(self.X.iv[X_STEP_NS]))
        n = int(F.n[0])
        for i in range(n):
            args = (self.S, np.int64(F.fid[i]), np.int64(F.flags[i]), np.int64(F.dlen[i]), F.data[i],
                    np.int64(F.origin[i]), t_ns)
            if sched_enqueue(*args) == -1:  # the pool is full: a larger one (as between chunks)
                self.S = sched_host.grow_pool(self.S, 2 * self.S.pool.shape[0])
                self.sched.S = self.S
                self.relock()
                sched_enqueue(self.S, *args[1:])
        return n

    def drain_log(self) -> None:
        """Hand the chunk's delivered frames to the log writers (they copy; the buffer is reused)
        and to the taps (`Cosimulation.tap`)."""
        F = self.log_buf
        n = int(F.n[0])
        if n and self.taps:
            for i, m in enumerate(to_messages(F, 0, n)):
                for fn in self.taps:
                    fn(int(F.origin[i]), m)
        if n and self.writers:
            if len(self.writers) == 1:
                self.writers[0].submit(F, 0, n)
            else:
                wires = F.wire[:n]
                for w, wr in enumerate(self.writers):
                    idx = np.flatnonzero(wires == w)
                    if idx.size:
                        sub = make_frames(idx.size)
                        for name in ("fid", "flags", "dlen", "origin", "wire", "t", "t2", "data"):
                            getattr(sub, name)[:idx.size] = getattr(F, name)[idx]
                        sub.n[0] = idx.size
                        wr.submit(sub, 0, idx.size)
        F.n[0] = 0

    def grow(self) -> None:
        """Room for the next chunk: longer weight logs and exchange rows where they run short."""
        self.ns.grow_logs(2 * self.per_step)
        if int(self.S.ctr[cs.C_FREE_N]) < self.pool_room:
            self.S = sched_host.grow_pool(self.S, 2 * self.S.pool.shape[0])
            self.sched.S = self.S
        SR = self.SR
        if SR.exch.shape[0] - int(SR.iv[S_EXCH_N]) < 4 * self.per_step:
            ex = np.zeros((2 * SR.exch.shape[0] + 4 * self.per_step, 5), np.int64)
            ex[:SR.exch.shape[0]] = SR.exch
            self.SR = SR._replace(exch=ex)
        self.relock()
        self.X.iv[X_WLOG_ROOM] = 0 if self.ns.logs_final() else 2 * self.per_step

    def inject(self, k: int) -> None:
        """The injected weight arrays of step k (Python: they draw from numpy's normal distribution)."""
        X = self.X
        from wmr_cosim.bus.compiled.sched import sched_enqueue
        from .chunk import X_CODE

        def enqueue(fid, flags, data, origin, t_ns):
            d = np.zeros(64, np.uint8)
            d[:len(data)] = np.frombuffer(data, np.uint8)
            if sched_enqueue(self.S, np.int64(fid), np.int64(flags), np.int64(len(data)), d, np.int64(origin),
                             np.int64(t_ns)) == -1:
                X.iv[X_CODE] = -2

        self.faults.inject(k, enqueue)
        X.iv[X_INJECT_K] = self.faults.next_injection(k + 1)

    def sync_records(self) -> None:
        """The Python records' view of the compiled ones: the trace's fill counters, the weight
        exchanges of the bus series, the deadline episodes (before metrics, recording, plots)."""
        SR, sp = self.SR, self.sampler
        sp.trace.n = int(SR.iv[S_N])
        sp.trace.n_snap = int(SR.iv[S_NSNAP])
        sp.bus.exchanges = [[int(v) for v in row] for row in SR.exch[:int(SR.iv[S_EXCH_N])]]
        dl = sp.deadlines
        dl.open = {}
        dl.rows = []
        B = self.bridge.S
        dl.rows = [[int(v) for v in row] for row in B.dl_rows[:int(B.dl_iv[0])]]
        dl.open = {int(ep[0]): [int(v) for v in ep] for ep in B.dl_open if ep[3] > 0}
        dl.dropped = self.bridge.deadline_dropped()
        if sp.fault_rec is not None and self.faults is not None:
            pass  # (the compiled step fills the sampler's fault_rec rows in place)

    def close(self) -> None:
        if self.netfmus is not None:
            self.netfmus.close()
            self.netfmus = None
        for p in self.plants:
            try:
                p.close()
            except Exception:  # noqa: BLE001 - closing must not mask the run's own outcome
                pass
        self.plants = []
        for w in self.writers:
            try:
                w.stop()
            except Exception:  # noqa: BLE001
                pass
        self.writers = []
