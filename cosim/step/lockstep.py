"""The compiled lockstep co-simulation: the chunks of steps and the Python around them.

`Cosimulation(scenario, ...)` builds the system (`cosim.step.system.LockstepSystem`) and runs it
with `run()`: chunks of `chunk_steps` steps of the compiled step (`cosim.step.chunk.run_chunk`,
without the GIL), and between chunks what needs Python: the log buffer handed to the writer
threads, buffers grown, progress, checkpoints, FMU errors turned into `PlantFMUError`.
Steps are bit-identical whatever the chunk length (a chunk ends only at a step boundary).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from wmr_cosim.bus.compiled import sched_host
from wmr_cosim.bus.logtime import LOG_EPOCH
from wmr_cosim.controller import Knowledge
from wmr_cosim.plant_fmus.compiled import failure, store_times
from wmr_cosim.errors import UserError
from wmr_cosim.plant_fmus.fmu import PlantFMUError

from wmr_cosim.bus.compiled.frames import from_messages

from ..faults import ORIGIN_INJECT
from ..feasibility import check_feasible
from ..records.metrics import node_rejects
from ..scenario import Scenario
from .chunk import (STOP_DONE, STOP_FMU, STOP_INJECT, STOP_NETFMU, STOP_PARALLEL, STOP_POOL, STOP_RANGE, STOP_ROOM,
                    X_CODE, X_FILTERED, run_chunk)
from .parallel import NodeWorker
from .sampler import S_EXCH_N, S_N, S_NSNAP
from .system import LockstepSystem

__all__ = ["Cosimulation", "PlantOutOfRange"]


class PlantOutOfRange(UserError):
    """A robot's plant state left what its sensor frame can carry (parameters that validate, such
    as an enormous friction or disturbance amplitude, that drive the plant beyond any sensor):
    the run ends with one line naming the robot, exit 2, nothing written."""


class Cosimulation:
    """A lockstep co-simulation of a scenario, compiled (module docstring)."""

    def __init__(self, scenario: Scenario, *, fmu_path: str | Path | None = None,
                 knowledge: Knowledge | None = None, log_path: str | Path | None = None,
                 progress: bool = False, backend: str = "numba", log_append: bool = False,
                 transport: str = "direct", chunk_steps: int = 500, log_epoch: int = LOG_EPOCH,
                 parallel_nodes: bool = False):
        if backend != "numba":
            raise ValueError("the compiled co-simulation runs the numba controller kernel (backend='numba')")
        if transport != "direct":
            raise ValueError("the compiled co-simulation has one transport: the modelled bus (transport='direct')")
        check_feasible(scenario)  # before anything is built: bus load, step cycle, memory
        self.sc = scenario
        self.system = LockstepSystem(scenario, fmu_path=fmu_path, knowledge=knowledge, log_path=log_path,
                                     log_append=log_append, chunk_steps=chunk_steps, log_epoch=log_epoch,
                                     parallel_nodes=parallel_nodes)
        self.progress = progress
        self.dt = scenario.run.dt
        self.n_steps = scenario.run.n_steps
        self.k = 0
        self.wall_s = 0.0
        self.chunk_steps = max(1, int(chunk_steps))

    # -- running ----------------------------------------------------------------------------------
    def _chunk(self, k1: int) -> None:
        s = self.system
        while self.k < k1:
            with NodeWorker(s.X):  # (parallel nodes: the worker thread of this chunk; else nothing)
                status, k = run_chunk(*s.X, self.k, min(k1, self.k + self.chunk_steps))
            self.k = int(k)
            s.drain_log()
            if s.netfmus:
                s.netfmus.drain()
            if status == STOP_DONE:
                continue
            if status == STOP_ROOM:
                s.grow()
                continue
            if status == STOP_INJECT:
                s.inject(self.k)
                continue
            store_times(s.plants, s.X.ft)
            if status == STOP_RANGE:
                r = int(s.X.iv[X_CODE])
                raise PlantOutOfRange(f"{self.sc.robots[r].name}: its plant state left what its sensor frame carries "
                                      f"at t = {self.k * self.dt:.3f} s; the parameters of robots[{r}].plant "
                                      "(friction, disturbance, motor constants) drive it beyond any sensor")
            if status == STOP_FMU:
                r, call = failure(int(s.X.iv[X_CODE]), s.fmi)
                p = s.plants[r]
                msgs = [text for st, _, text in p.drain_log() if st > 1] or [text for _, _, text in list(p.log)[-5:]]
                raise PlantFMUError(p.name, call, int(s.X.fstatus[r]), msgs)
            if status == STOP_NETFMU:
                raise s.netfmus.error(int(s.X.iv[X_CODE]), self.sc)
            if status == STOP_PARALLEL:  # (never expected: frame_lengths decides which nodes run in parallel)
                r = int(s.X.iv[X_CODE])
                raise RuntimeError(f"parallel nodes: {self.sc.robots[r].name}'s controller sent other frames than "
                                   "were queued for it; run without parallel nodes")
            if status == STOP_POOL:
                raise RuntimeError("the bus model's frame pool overflowed (more frames queued than it holds)")
        store_times(s.plants, s.X.ft)
        s.sync_records()

    def run(self, until_step: int | None = None, *, checkpoint=None) -> None:
        """Step to `until_step` (default: the end). `checkpoint(sim)` is called after every step
        whose index is a multiple of `checkpoint.every_steps` (if given). With `progress`:
        `cosim.progress.Progress` on stderr (a bar on a terminal, a few plain lines otherwise)."""
        from ..progress import Progress

        n = self.n_steps if until_step is None else min(until_step, self.n_steps)
        every = checkpoint.every_steps if checkpoint is not None else 0
        prog = Progress(self.sc.run.name, n, start=self.k, quiet=not self.progress)
        show = max(1, min(self.chunk_steps, (n - self.k) // 200))
        t0 = time.perf_counter()
        try:
            while self.k < n:
                target = n
                if every:
                    target = min(n, (self.k // every + 1) * every)
                if self.progress:
                    target = min(target, self.k + show)
                self._chunk(target)
                if every and self.k % every == 0 and self.k < n:
                    self.wall_s += time.perf_counter() - t0
                    checkpoint(self)
                    t0 = time.perf_counter()
                prog.update(self.k, extra=f"t = {self.k * self.dt:.1f} s")
        finally:
            self.wall_s += time.perf_counter() - t0
            prog.close()

    # -- checkpoints ------------------------------------------------------------------------------
    def state(self) -> dict:
        """Everything that evolves, as arrays and plain values (no pickle). Valid between steps."""
        s = self.system
        if s.netfmus:
            raise UserError("checkpoints: a run with Network FMUs ([[network_fmus]]) cannot be checkpointed "
                            "(an FMU's state is not saved)")
        SR = s.SR
        n = int(SR.iv[S_N])
        return {
            "k": self.k, "wall_s": self.wall_s, "y": s.y.copy(), "ft": s.X.ft.copy(),
            "x_iv": s.X.iv.copy(),
            "fmu": [p.get_state_bytes() for p in s.plants],
            "bridge": s.bridge.state(),
            "nodes": s.ns.state(),
            "faults": s.faults.state() if s.faults is not None else None,
            "sched": sched_host.state(s.S),
            "sampler": {"iv": SR.iv.copy(), "fv": SR.fv.copy(), "trace": {"n": n, "n_snap": int(SR.iv[S_NSNAP]),
                                                                          **s.sampler.trace.arrays()},
                        "X": SR.X[:, :n].copy(), "peaks": np.stack([SR.u_peak, SR.u_applied_peak, SR.i_peak]),
                        "stats": SR.stats[:n].copy(), "backlog": SR.backlog[:n].copy(), "w_first": SR.w_first.copy(),
                        "exch": SR.exch[:int(SR.iv[S_EXCH_N])].copy(), "fault_rec": SR.fault_rec[:n].copy()},
        }

    def load_state(self, st: dict) -> None:
        s = self.system
        if len(st["fmu"]) != len(s.plants):
            raise ValueError("checkpoint is for a different number of robots")
        if (st.get("faults") is None) != (s.faults is None):
            raise ValueError("checkpoint and scenario disagree about injected faults")
        self.k = int(st["k"])
        self.wall_s = float(st["wall_s"])
        s.y[:] = st["y"]
        for p, b in zip(s.plants, st["fmu"]):
            p.set_state_bytes(bytes(b))
        s.X.ft[:] = st["ft"]
        store_times(s.plants, s.X.ft)
        s.bridge.load_state(st["bridge"])
        s.ns.load_state(st["nodes"])
        if s.faults is not None:
            s.faults.load_state(st["faults"])
        P = np.asarray(st["sched"]["pool"]).shape[0]
        if P > s.S.pool.shape[0]:  # the run had grown its frame pool (an overloaded bus)
            s.S = sched_host.grow_pool(s.S, P)
            s.sched.S = s.S
        sched_host.load_state(s.S, st["sched"])
        sp = st["sampler"]
        SR = s.SR
        n = int(sp["trace"]["n"])
        s.sampler.trace.put(sp["trace"], n, int(sp["trace"]["n_snap"]))
        SR.iv[:] = sp["iv"]
        SR.fv[:] = sp["fv"]
        SR.X[:, :n] = sp["X"]
        SR.u_peak[:], SR.u_applied_peak[:], SR.i_peak[:] = sp["peaks"]
        SR.stats[:n] = sp["stats"]
        SR.backlog[:n] = sp["backlog"]
        SR.w_first[:] = sp["w_first"]
        ex = np.asarray(sp["exch"], np.int64).reshape(-1, 5)
        if ex.shape[0] > SR.exch.shape[0]:
            s.SR = SR = SR._replace(exch=np.zeros((ex.shape[0] + 64, 5), np.int64))
        SR.exch[:ex.shape[0]] = ex
        SR.fault_rec[:n] = sp["fault_rec"]
        s.relock()
        s.X.iv[:] = st["x_iv"]

    # -- the parts, for callers and tests ----------------------------------------------------------
    @property
    def nodes(self):
        return self.system.nodes

    @property
    def plants(self):
        return self.system.plants

    @property
    def trace(self):
        return self.system.sampler.trace

    @property
    def y(self):
        return self.system.y

    @property
    def sched(self):
        return self.system.sched

    @property
    def bridge(self):
        return self.system.bridge

    @property
    def u(self):
        return self.system.bridge.u

    @property
    def cat(self):
        return self.system.cat

    @property
    def logger(self):
        return self.system.logger

    @property
    def faults(self):
        return self.system.faults

    @property
    def R(self) -> int:
        return self.sc.n_robots

    def filtered_weight_frames(self) -> int:
        """Weight frames of robots no node listens to (the former NodePort's "weight_not_neighbour")."""
        return int(self.system.X.iv[X_FILTERED])

    def plant_rejects(self) -> dict[str, int]:
        return self.system.bridge.rejects()

    def all_events(self) -> list[tuple[float, str, str]]:
        """Bridge, manipulator and node events, by time: (t [s], text, level)."""
        s = self.system
        dt = self.dt
        ev = [(round(t, 9), text, level) for t, text, level in s.bridge.events]
        for n, rb in zip(s.nodes, self.sc.robots):
            ev.extend((round(k * dt, 9), f"controller:{rb.name}: {text}", level) for k, text, level in n.events)
        ev.sort(key=lambda e: e[0])
        return ev

    def fault_report(self) -> dict:
        """The `faults` section of metrics.json: what was injected, how the bridge and nodes reacted."""
        from ..faults import node_fault_counts

        s = self.system
        dt = self.dt
        ctrls = {rb.name: node_fault_counts(n, dt) for n, rb in zip(s.nodes, self.sc.robots)}
        events = self.all_events()
        return {
            "injected": s.faults.report() if s.faults is not None else {},
            "plant": s.bridge.report(),
            "controllers": ctrls,
            "weight_frames_not_neighbour": self.filtered_weight_frames(),
            "neighbour_timeout_s": s.timing.neighbour_timeout_steps * dt,
            "events": [{"t": t, "level": lv, "text": text} for t, text, lv in events[:1000]],
            "events_total": len(events) + s.bridge.events_dropped + sum(n.counts["events_dropped"] for n in s.nodes),
        }

    def inject(self, msgs, *, origin: int = ORIGIN_INJECT) -> int:
        """Frames of a foreign node (an attacker, a fuzzer, a replay): they enter the modelled bus at
        the start of the next step (t = k dt, queued before its SYNC and sensor frames; arbitration
        then orders them by ID, equal IDs first come first), and are delivered, manipulated by the
        scenario's faults and logged as any frame. Call it between `run(until_step=...)` calls.
        ValueError for a frame no CAN FD bus carries (more than 64 data bytes). Returns the count."""
        msgs = list(msgs)
        for m in msgs:
            if len(m.data) > 64:
                raise ValueError(f"frame 0x{m.arbitration_id:X}: {len(m.data)} data bytes (CAN FD carries at most 64)")
        return self.system.enqueue_frames(from_messages(msgs, origin=origin), self.k)

    def tap(self, fn) -> None:
        """`fn(origin, msg)` for every frame the modelled bus delivers from now on (what bus.log
        holds; origin: the robot whose node sent it, ORIGIN_MASTER for the plant side, negative
        for foreign frames), called between chunks in delivery order."""
        self.system.taps.append(fn)

    def rejected_frames(self) -> dict[str, int]:
        """Frames rejected by the plant side's catalog plus every node's (metrics.json bus.rejected)."""
        return node_rejects(self.plant_rejects(), self.nodes)

    def close(self) -> None:
        self.system.close()

    def __enter__(self) -> "Cosimulation":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
