"""Co-simulation master: steps the plant FMUs and bridges their I/O to the CAN bus.

One communication step k (lockstep mode, DESIGN.md "One communication step"):

1. The plant bridge reads each FMU's outputs and queues SYNC(k) and every robot's
   sensor frame at t_k = k dt.
2. The bus model (`bus.timing.BusScheduler`) plays the step's bus time: whenever the
   wire is idle the lowest queued ID wins; each frame is handed to the python-can bus
   when its transmission ends. Nodes react to what they receive during the step: on
   SYNC(k) + their sensor frame they compute and queue their command (and, at their
   exchange period, their weight segments) at that instant. Frames that do not fit in
   the step wait for the next one (bulk weights lose arbitration to SYNC/commands).
3. The bridge takes, per robot, the command frame of step k if it arrived in time
   (only from the robot's own controller ID, only for the current step or newer);
   otherwise it holds the last command (counted as a deadline miss).
4. Every FMU does one doStep of dt; observers record.

Time is an integer count of nanoseconds (no float drift); t = k dt_ns * 1e-9.
Same scenario and seed give bit-identical results.
"""
from __future__ import annotations

import math
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can
import numpy as np

from bus import open_bus
from bus.catalog import Catalog
from bus.timing import BusScheduler
from bus.weights import WeightSender
from controller import AdaptiveController, Knowledge
from controller.oracle import true_f_scalar
from plant_fmus import OUTPUT_NAMES
from plant_fmus.fmu import PlantFMU

from .node import ControllerNode, NodePort
from .scenario import Scenario
from .trace import Trace

# indices into the FMU output vector
_X, _Y, _TH, _V, _W, _WR, _WL, _IR, _IL = range(9)
assert OUTPUT_NAMES == ("x", "y", "theta", "v", "omega", "omega_R", "omega_L", "i_R", "i_L")


class _Port:
    """The master's own bus interface (plant side)."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus


@dataclass
class BridgeCounters:
    deadline_misses: int = 0  # steps a robot had no command for the current step in time
    stale_commands: int = 0  # command frames for an older step
    foreign_commands: int = 0  # command frames whose ID is not a robot of this scenario
    commands_applied: int = 0
    rejected_frames: dict = field(default_factory=dict)


class Cosimulation:
    """Lockstep co-simulation of a scenario: FMUs, in-process controller nodes, modelled bus."""

    def __init__(self, scenario: Scenario, *, fmu_path: str | Path | None = None,
                 knowledge: Knowledge | None = None, log_path: str | Path | None = None,
                 progress: bool = False, backend: str = "numba"):
        self.sc = sc = scenario
        run = sc.run
        self.R = R = sc.n_robots
        self.dt = run.dt
        self.dt_ns = int(round(run.dt * 1e9))
        self.n_steps = run.n_steps
        self.progress = progress
        if fmu_path is None:
            from plant_fmus.build import default_fmu
            fmu_path = default_fmu()
        self.fmu_path = Path(fmu_path)
        # --- plants -----------------------------------------------------------------------
        self.plants: list[PlantFMU] = []
        for r, rb in enumerate(sc.robots):
            x, y, th, v, w = rb.initial_pose()
            self.plants.append(PlantFMU(self.fmu_path, params=asdict(rb.plant), x0=x, y0=y, theta0=th,
                                        v0=v, omega0=w, name=rb.name))
        self.plant_params = [rb.plant for rb in sc.robots]
        self.y = np.array([p.outputs() for p in self.plants])  # (R, 9) latest outputs
        self.u = np.zeros((R, 2))  # applied voltages
        self.last_cmd_step = np.full(R, -1, dtype=np.int64)
        # --- bus ----------------------------------------------------------------------------
        url = sc.bus.url
        if url.startswith("virtual://"):
            url = f"{url}-{uuid.uuid4().hex[:8]}"  # private channel: runs in one process never mix
        self.url = url
        self.cat = Catalog()
        self.master_bus = open_bus(url)
        self.node_bus = open_bus(url)
        self.port = _Port(self.master_bus)
        self.sched = BusScheduler(self.dt_ns, sc.bus.nominal_bitrate, sc.bus.data_bitrate, brs=sc.bus.brs,
                                  kinds=self.cat.kind_map())
        self.cmd_ids = {self.cat.frame_id("command", r): r for r in range(R)}
        self.counters = BridgeCounters()
        self.logger = can.Logger(str(log_path)) if log_path else None
        # --- controller nodes ----------------------------------------------------------
        learning = run.learning
        rho = sc.controller.rho if learning == "cooperative" else 0.0
        from dataclasses import replace
        cparams = replace(sc.controller, rho=rho)
        A = sc.graph
        period_steps = max(1, int(round(sc.bus.weight_period / run.dt)))
        hb_steps = int(round(sc.bus.heartbeat_period / run.dt)) if sc.bus.heartbeat_period > 0 else 0
        self.nodes: list[ControllerNode] = []
        self._node_now = 0
        for r, rb in enumerate(sc.robots):
            neighbours = tuple(j for j in range(R) if A[r, j] != 0) if learning == "cooperative" else ()
            learn = learning != "static"
            W0 = knowledge.for_robot(r) if (knowledge is not None and learning == "static") else None
            ctrl = AdaptiveController(cparams, rb.make_trajectory(), run.dt,
                                      neighbours={j: A[r, j] for j in neighbours}, W0=W0, learn=learn,
                                      backend=backend)
            sender = None
            if learning == "cooperative" and R > 1:
                sender = WeightSender.from_config(r, ctrl.W.shape, sc.bus)
            node = ControllerNode(r, ctrl, Catalog(), run.dt, neighbours=neighbours, weight_sender=sender,
                                  weight_period_steps=period_steps, weight_offset=(r * period_steps) // R,
                                  knowledge_window=run.knowledge_window if learn else None,
                                  heartbeat_period_steps=hb_steps, send=self._make_send(r))
            self.nodes.append(node)
        self.node_port = NodePort(self.node_bus, self.nodes)
        # --- observers ----------------------------------------------------------------
        self.k = 0
        self.record_every = run.record_every
        n_rec = self.n_steps // self.record_every + 1
        snap_every_s = max(1.0, run.duration / 500.0)
        self.snap_every = max(1, int(round(snap_every_s / run.dt)))
        n_snap = self.n_steps // self.snap_every + 1
        self.trace = Trace.allocate(sc.names, n_rec, self.nodes[0].ctrl.W.shape[0], n_snap,
                                    l_e=sc.controller.l_e, meta={"scenario": run.name, "sha256": sc.sha256()})
        self.X_rec = np.full((R, n_rec, 6), np.nan)  # NN inputs at the trace samples (offline approximation)
        self.i_peak = np.zeros(R)
        self.u_peak = np.zeros(R)
        self._busy_prev = 0.0
        self.wall_s = 0.0

    # -- bus glue ------------------------------------------------------------------------
    def _make_send(self, r: int):
        enqueue = self.sched.enqueue

        def send(msg: can.Message) -> None:
            # a node's frame enters its controller's transmit queue when the node sends it
            enqueue(msg.arbitration_id, len(msg.data), self._node_now, (r, msg))
        return send

    def _on_delivery(self, d) -> None:
        origin, msg = d.item
        msg.timestamp = d.t_done * 1e-9
        if self.logger is not None:
            self.logger.on_message_received(msg)
        self._node_now = d.t_done
        if origin is self.port:
            self.master_bus.send(msg)
            self.node_port.recv_one()
        else:
            self.node_port.transmit(msg, self.nodes[origin])
            self._master_recv(self.master_bus.recv(0))

    def _drain_master(self) -> None:
        recv = self.master_bus.recv
        msg = recv(0)
        while msg is not None:
            self._master_recv(msg)
            msg = recv(0)

    def _master_recv(self, msg) -> None:
        """The plant bridge's receive path: commands of this scenario's robots, nothing else."""
        if msg is None:
            return
        r = self.cmd_ids.get(msg.arbitration_id)
        if r is None:
            kind = self.cat.kind_of(msg.arbitration_id)
            if kind is None:
                self.cat.rejects.add("unknown_id")
            elif kind[0] == "command":
                self.counters.foreign_commands += 1
            return  # weights, heartbeats: not for the plant side
        fr = self.cat.decode(msg)
        if fr is None:
            return
        step = int(fr.fields["step"])
        if step < self.k or step <= self.last_cmd_step[r]:
            self.counters.stale_commands += 1
            return
        self.u[r, 0] = fr.fields["u_R"]
        self.u[r, 1] = fr.fields["u_L"]
        self.last_cmd_step[r] = step

    # -- main loop -------------------------------------------------------------------------
    def step(self) -> None:
        k = self.k
        t_ns = k * self.dt_ns
        cat, sched, y = self.cat, self.sched, self.y
        port = self.port
        m = cat.encode_sync(k)
        sched.enqueue(m.arbitration_id, len(m.data), t_ns, (port, m))
        for r in range(self.R):
            m = cat.encode_sensor(r, k, y[r])
            sched.enqueue(m.arbitration_id, len(m.data), t_ns, (port, m))
        sched.advance(on_delivery=self._on_delivery)
        self._drain_master()  # anything else on the channel
        self.node_port.drain()
        for r in range(self.R):
            if self.last_cmd_step[r] == k:
                self.counters.commands_applied += 1
            else:
                self.counters.deadline_misses += 1
        if k % self.record_every == 0:
            self._record(k)
        if k % self.snap_every == 0:
            self.trace.add_snapshot(k * self.dt, np.stack([n.ctrl.W for n in self.nodes]))
        np.maximum(self.u_peak, np.abs(self.u).max(axis=1), out=self.u_peak)
        for r, p in enumerate(self.plants):
            y[r] = p.step(self.u[r, 0], self.u[r, 1], self.dt)
        np.maximum(self.i_peak, np.abs(y[:, _IR:_IL + 1]).max(axis=1), out=self.i_peak)
        self.k = k + 1

    def _record(self, k: int) -> None:
        tr = self.trace
        j = tr.n
        if j >= tr.capacity:
            return
        t = k * self.dt
        tr.t[j] = t
        y = self.y
        tr.x[:, j] = y[:, _X]
        tr.y[:, j] = y[:, _Y]
        tr.theta[:, j] = y[:, _TH]
        for r, node in enumerate(self.nodes):
            c = node.ctrl
            xd, yd = c.traj.position(t)
            tr.xd[r, j] = xd
            tr.yd[r, j] = yd
            if node.done_step == k:
                tel = c.tel
                tr.z[r, j] = tel[0:4]
                tr.z_ratio[r, j] = tel[4:8]
                tr.fhat[r, j] = tel[8:10]
                self.X_rec[r, j] = tel[12:18]
                tr.beta[r, j] = tel[26:28]
                tr.f[r, j] = true_f_scalar(self.plant_params[r], tel[17], tel[16], tel[22], tel[23], tel[18],
                                           tel[19], tel[20], tel[21], y[r, _V], y[r, _W])
            W = c.W
            tr.w_norm[r, j] = np.sqrt(np.einsum("ij,ij->j", W, W))
        tr.u[:, j] = self.u
        tr.i[:, j] = y[:, _IR:_IL + 1]
        busy = self.sched.busy_ns * 1e-9
        window = self.record_every * self.dt if j else self.dt
        tr.bus_load[j] = 100.0 * (busy - self._busy_prev) / window
        self._busy_prev = busy
        tr.n = j + 1

    def run(self, until_step: int | None = None) -> None:
        n = self.n_steps if until_step is None else min(until_step, self.n_steps)
        t0 = time.perf_counter()
        report_every = max(1, n // 20)
        show = self.progress
        start_k = self.k
        while self.k < n:
            self.step()
            if show and (self.k - start_k) % report_every == 0:
                el = time.perf_counter() - t0
                frac = (self.k - start_k) / max(1, n - start_k)
                eta = el / frac * (1 - frac) if frac > 0 else 0.0
                print(f"\r  [{self.sc.run.name}] {100 * frac:5.1f} %  t = {self.k * self.dt:7.1f} s  "
                      f"wall {el:6.1f} s  eta {eta:5.0f} s", end="", file=sys.stderr, flush=True)
        if show:
            print(file=sys.stderr)
        self.wall_s += time.perf_counter() - t0

    def close(self) -> None:
        for p in self.plants:
            p.close()
        for b in (self.master_bus, self.node_bus):
            try:
                b.shutdown()
            except Exception:  # noqa: BLE001
                pass
        if self.logger is not None:
            self.logger.stop()
            self.logger = None

    def __enter__(self) -> "Cosimulation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
