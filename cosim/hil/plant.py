"""Real time: the plant process (`wmr-cosim plant`): the FMUs and the bridge under the wall clock.

The overview of real-time mode is `cosim.hil.realtime`'s docstring."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Callable

import can
import numpy as np
from wmr_cosim.bus.url import open_bus, parse_bus_url
from wmr_cosim.controller import Knowledge


from ..assembly import assemble_plant
from ..parts import faults_of
from . import rtsetup
from .wallclock import BusLost, WallClock
from .engine import Engine
from ..faults import ORIGIN_MASTER, merge_reports, process_faults
from .faults import RealtimeFaults
from ..records.sampler import FAULT_SERIES
from ..records.controller_record import merge_records
from ..records.metrics import bus_metrics, clean_json, consensus_spread, robot_metrics, run_metrics
from ..records.rundir import (
    commit,
    run_files,
    run_lock,
    stage_dir,
    write_run_files,
)
from .rtsetup import RtOptions
from ..scenario import Scenario

from .common import check_realtime_scenario, close_bus, held_failures, plant_claim, relay_warning
from .controller import _bus_options



class PlantLoop(Engine):
    """The real-time plant side: plants, bridge and sampler (`assembly.assemble_plant`) under the
    `WallClock` on `bus`; the controllers are elsewhere on that bus."""

    def __init__(self, sc: Scenario, bus: can.BusABC, *, fmu_path=None, log_path=None, progress: bool = False,
                 bus_url: str = "", check: Callable[[], None] | None = None, rt: RtOptions | None = None):
        check_realtime_scenario(sc)
        rt = rt or RtOptions()
        system = assemble_plant(sc, fmu_path=fmu_path, log_path=log_path)
        self.clock: WallClock
        clock = FaultWallClock if faults_of(sc).injects else WallClock
        super().__init__(system, clock(system, bus, bus_url=bus_url, check=check, spin_s=rt.spin_s,
                                       quiet_gc=rt.quiet_gc), progress=progress)

    @property
    def trace(self):
        return self.system.sampler.trace

    @property
    def events(self):
        return self.system.bridge.events

    @property
    def cmd_timeout_steps(self) -> int:
        return self.system.bridge.timeout_steps

    def wait_for_controllers(self, timeout: float) -> float:
        return self.clock.wait_for_controllers(timeout)

    def metrics(self, controllers: dict[int, dict] | None = None, wall_s: float | None = None) -> dict:
        """metrics.json: lockstep's per-robot keys where the plant side can compute them, plus "realtime"."""
        s, clock = self.system, self.clock
        sc = s.sc
        controllers = controllers or {}
        k = clock.steps_done
        duration = k * self.dt
        robots = {}
        for r, rb in enumerate(sc.robots):
            cs = controllers.get(r, {})
            z_max = np.asarray(cs.get("z_max_ratio", [math.nan] * 4), dtype=float)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # z, f, f^ are NaN: telemetry is in the controllers
                m = robot_metrics(s.sampler.trace, r, z_max=z_max, violations=0, W=np.full((1, 2), np.nan),
                                  u_peak=s.sampler.u_peak[r], i_peak=s.sampler.i_peak[r], duration=duration,
                                  u_applied_peak=s.sampler.u_applied_peak[r],
                                  commands_applied=k - int(s.bridge.misses[r]))
            m["constraint_violations"] = cs.get("barrier_violations")
            m["w_norm"] = cs.get("w_norm")
            if not cs:
                m["z_max_ratio"] = None
            robots[rb.name] = m
        have_all = len(controllers) == sc.n_robots and all("commands_sent" in c for c in controllers.values())
        bus = bus_metrics(
            s.sched, s.bridge, s.cat.rejects.as_dict(),
            weight_exchanges=(sum(c["weight_exchanges"] for c in controllers.values()) if have_all
                              else int(clock.weight_exchanges.sum())),
            weight_arrays_accepted=(sum(c["weight_arrays_accepted"] for c in controllers.values())
                                    if have_all else None),
            frames=dict(sorted(clock.frames_seen.items())))
        bus["modelled"] = "load and latency of the frames seen, modelled by the compiled bus model (bus.compiled.sched)"
        return run_metrics(sc, steps=k, dt=self.dt, robots=robots, consensus=None, bus=bus,
                           wall_s=clock.loop_wall_s if wall_s is None else wall_s,
                           realtime=clock.report(controllers))

    def close(self) -> None:
        self.system.close()


def warm_up_plant(sc: Scenario, fmu_path=None) -> float:
    """Run every compiled path of a throwaway plant side of `sc` once; returns the seconds it took.

    The plant side's bridge, bus model and fault manipulator are compiled code: their first call
    in a fresh process loads (or, without a cache, compiles) it, far longer than a step period.
    Paid here, before the plant waits for the controllers, it cannot cost the first steps their
    deadlines. The copy takes one command per robot, settles a step with them and one without
    (the deadline and watchdog paths), models a step's frames, steps every plant once and, with
    injected faults, passes a frame through the manipulator."""
    t = time.perf_counter()
    s = assemble_plant(sc, fmu_path=fmu_path)
    try:
        cat, b = s.cat, s.bridge
        b.begin(0)
        for r in range(sc.n_robots):
            b.accept(cat.encode_command(r, 0, 0.0, 0.0))
            s.sched.enqueue(cat.frame_id("command", r), 8)
        b.settle(0)
        b.begin(1)
        b.settle(1)
        s.sched.advance()
        s.sampler.sample(0, s.y, b.u)
        for r, p in enumerate(s.plants):
            s.y[r] = p.step(0.0, 0.0, sc.run.dt)
        if faults_of(sc).injects:
            fw = RealtimeFaults(process_faults(faults_of(sc), "plant", None, sc.names), seed=sc.run.seed,
                                dt=sc.run.dt, names=sc.names, catalog=cat,
                                weight_shape=(math.prod(sc.controller.rbf.n), 2), event=lambda *a: None,
                                set_offline=lambda *a: None, transmit=lambda m: None, stream=(0,))
            fw.step(0)
            fw.send(ORIGIN_MASTER, cat.encode_sync(0))
            fw.release()
    finally:
        s.close()
    return time.perf_counter() - t


class FaultWallClock(WallClock):
    """The plant side's `WallClock` with the scenario's plant-side faults in front of its bus
    (`faults.process_faults(..., "plant")`: SYNC and sensor frames, the plant sides' silences,
    babbling nodes and injected weight arrays; `RealtimeFaults`, seeded from run.seed, stream 0).
    Delayed and foreign frames due go out at the step's start, after its sensor frames and at
    its end. The cumulative fault counters feed the trace's fault series, as in lockstep."""

    def __init__(self, system, bus, **kw):
        super().__init__(system, bus, **kw)
        s = system
        sc = s.sc
        self._sensor_of = {s.cat.frame_id("sensor", r): r for r in range(sc.n_robots)}
        self.faults = RealtimeFaults(process_faults(faults_of(sc), "plant", None, sc.names), seed=sc.run.seed,
                                     dt=sc.run.dt, names=sc.names, catalog=s.cat,
                                     weight_shape=(math.prod(sc.controller.rbf.n), 2), event=s.bridge.event,
                                     set_offline=s.set_offline, transmit=super()._send, stream=(0,),
                                     clock=time.perf_counter)
        smp = s.sampler
        smp.fault_totals = self.fault_totals
        smp.fault_rec = np.zeros((smp.trace.capacity, len(FAULT_SERIES)))

    def fault_totals(self) -> list[int]:
        tot = self.faults.totals()
        tot["deadline_misses"] = self.s.bridge.deadline_misses
        tot["zero_voltage_steps"] = self.s.bridge.zero_voltage_steps
        return [tot.get(name, 0) for name in FAULT_SERIES]

    def _send(self, msg: can.Message) -> None:
        r = self._sensor_of.get(msg.arbitration_id)
        if r is not None and self.s.bridge.offline[r]:
            return  # that robot's plant side is off the bus (as lockstep: no frame, not counted)
        self.faults.send(ORIGIN_MASTER, msg)

    def on_frame(self, msg: can.Message) -> None:
        self.faults.observe(msg)
        super().on_frame(msg)

    def begin_step(self, k: int) -> None:
        super().begin_step(k)
        self.faults.step(k)

    def exchange(self, k: int) -> None:
        super().exchange(k)
        self.faults.release()

    def end_step(self, k: int) -> None:
        self.faults.release()
        super().end_step(k)




def _run_plant(sc: Scenario, bus_url: str, stage: Path | None, *, progress: bool, start_timeout: float,
               check: Callable[[], None] | None = None, collect: Callable[[], dict] | None = None,
               plant_bus: Callable[[], can.BusABC] | None = None,
               started: Callable[[PlantLoop], None] | None = None, rt: RtOptions | None = None,
               setup: dict | None = None, records: Callable[[], dict] | None = None,
               dead: Callable[[], set[int]] | None = None,
               release: Callable[[], None] | None = None, warmed: bool = False) -> dict:
    """The plant loop on `plant_bus()` (default `open_bus(bus_url)`: the URL the controllers use);
    `started(loop)` is called once every controller is present, before the first step. `rt`: the
    real-time options (`cosim.hil.rtsetup`); `setup`: what `rtsetup.apply` obtained for this process
    (applied here when None) and `release` what gives it back (called once the last step is done);
    `warmed`: the caller ran `warm_up_plant` (the compiled bridge, bus model and fault manipulator
    loaded before any deadline) before it set the process up; `records()` (after `collect()`)
    gives the controllers' records to merge (`_Controllers.records`); `dead()` the robots whose
    controller process died (no held-commands failure for them: their death is one)."""
    check_realtime_scenario(sc)
    rt = rt or rtsetup.from_env()
    claim = plant_claim(bus_url)  # (shm://: one plant side per bus; `run --realtime` holds it already)
    try:
        if not warmed:
            warm_up_plant(sc)  # at normal priority: seconds of CPU at SCHED_FIFO would starve others
        if setup is None:
            before = rtsetup.snapshot()
            setup = rtsetup.apply(rt, "plant", bus_url=bus_url)
            release = rtsetup.releaser(before, setup)  # applied here: undone here (the caller may go on)
        return _plant_steps(sc, bus_url, stage, progress=progress, start_timeout=start_timeout, check=check,
                            collect=collect, plant_bus=plant_bus, started=started, rt=rt, setup=setup,
                            records=records, dead=dead, release=release or (lambda: None))
    finally:
        if release is not None:
            release()
        if claim is not None:
            claim.release()


def _plant_steps(sc: Scenario, bus_url: str, stage: Path | None, *, progress: bool, start_timeout: float,
                 check, collect, plant_bus, started, rt: RtOptions, setup: dict, records, dead=None,
                 release: Callable[[], None] = lambda: None) -> dict:
    """`_run_plant` once the process is set up; `release()` gives the real-time levers back."""
    t_wall = time.perf_counter()
    warning = relay_warning(bus_url, sc.run.dt)
    bus = plant_bus() if plant_bus is not None else open_bus(bus_url)
    _bus_options(bus, rt)
    loop = None
    try:
        log = stage / sc.bus.log if (stage is not None and sc.bus.log) else None
        loop = PlantLoop(sc, bus, log_path=log, progress=progress, bus_url=bus_url, check=check, rt=rt)
        waited = loop.wait_for_controllers(start_timeout)
        if warning is not None:  # once the steps begin (an error before them stays the one line); --quiet too
            print(f"wmr-cosim: warning: {warning}", file=sys.stderr)
        if started is not None:
            started(loop)
        if progress:
            print(f"  [{sc.run.name} realtime] controllers of {', '.join(sc.names)} present after {waited:.1f} s; "
                  f"running {sc.run.duration:g} s at dt = {sc.run.dt * 1e3:g} ms", file=sys.stderr)
        lost: BusLost | None = None
        try:
            loop.run()
        except BusLost as exc:  # the relay went away during the steps: keep what was recorded
            lost = exc
            b = loop.system.bridge
            b.event(loop.clock.steps_done * loop.dt, str(exc), "ERROR")
        if lost is None:
            loop.clock.send_end("complete")  # every controller exits at once (cosim.hil.endframe)
        release()  # the last step is done: what follows is no real-time work (rtsetup's docstring)
        controllers = collect() if collect is not None else {}
        got = records() if records is not None else None
        extras = merge_controller_records(loop, got["records"]) if got is not None else _plant_fault_series(loop)
        lists = ("events", "fault_events")  # (the events go to the run's events, not into "realtime.controllers")
        metrics = loop.metrics({r: {k: v for k, v in cs.items() if k not in lists} for r, cs in controllers.items()},
                               wall_s=time.perf_counter() - t_wall)
        metrics["failures"] = list(metrics.get("failures", [])) + held_failures(
            metrics, {sc.robots[r].name for r in (dead() if dead is not None else ())}, faults=faults_of(sc).injects)
        if warning is not None:
            metrics["realtime"]["transport_warning"] = warning
        metrics["complete"] = lost is None
        metrics["realtime"]["options"] = dataclasses.asdict(rt)
        metrics["realtime"]["process_setup"] = {"plant": setup}
        if lost is not None:
            metrics["incomplete_reason"] = str(lost)
        knowledge = None
        if got is not None:
            knowledge = learned_records(sc, got, metrics)
        events = loop.system.all_events() + controller_events(sc, controllers)
        events.sort(key=lambda e: e[0])
        metrics["faults"] = realtime_fault_report(loop, controllers, events)
        final = final_state(loop, got["records"]) if got is not None else None
        # the NN inputs and true f of the last 10 % (lockstep's orbits.npz), with the controllers' records
        orbits = loop.system.sampler.orbits(loop.clock.steps_done * loop.dt) if got and got["records"] else None
        trace = loop.trace
        loop.close()
        if stage is not None:
            write_run_files(stage, sc=sc, trace=trace, metrics=metrics,
                            recording_id=f"{sc.run.name}-realtime-{sc.sha256()[:12]}", events=events,
                            extra_scalars={**(extras or {}), **(loop.clock.rrd_series() or {})} or None,
                            knowledge=knowledge, final=final, orbits=orbits)
        if lost is not None:
            lost.written = stage is not None
            lost.metrics = json.loads(json.dumps(clean_json(metrics)))
            raise lost
        return json.loads(json.dumps(clean_json(metrics)))
    except BaseException as exc:
        if loop is not None:
            _end_on_the_way_out(loop, exc)
        raise
    finally:
        if loop is not None:
            loop.close()
        close_bus(bus)


def _end_on_the_way_out(loop: PlantLoop, exc: BaseException) -> None:
    """The END frame on an error or interrupt path (best effort: the bus may be gone), so that
    the controllers that are there exit at once instead of at their idle timeout."""
    if loop.clock.end_sent is not None or isinstance(exc, BusLost):
        return
    try:
        loop.clock.send_end("interrupted" if isinstance(exc, (KeyboardInterrupt, SystemExit))
                            or type(exc).__name__ == "Terminated" else "error")
    except BaseException:  # noqa: BLE001 - the original error is the one to report
        pass


# ---------------------------------------------------------------------------------------
# the controllers' records in the plant side's run directory


def _plant_fault_series(loop: PlantLoop) -> dict[str, tuple]:
    """The plant side's own fault series (FaultWallClock), none without injected faults."""
    smp = loop.system.sampler
    if smp.fault_rec is None:
        return {}
    return {k: v for k, v in smp.fault_series().items() if k in FAULT_SERIES}


def merge_controller_records(loop: PlantLoop, recs: dict[int, dict]) -> dict[str, tuple]:
    """The controllers' series into the plant side's trace (`merge_records`); returns the fault
    series of the recording: the plant side's plus every controller's, per sample."""
    s = loop.system
    plant = _plant_fault_series(loop)
    if not recs:
        return plant
    merged, ctl = merge_records(s.sampler.trace, s.sc, recs, X=s.sampler.X)
    s.sampler.trace = merged
    if plant:
        for name, v in ctl.items():
            t, a = plant[name]
            plant[name] = (t, a + v)
    return plant


def learned_records(sc: Scenario, got: dict, metrics: dict) -> Knowledge | None:
    """From the controllers' records: `consensus_spread` (lockstep's definition, the final W^ of
    every robot), the final weight norms, and W-bar over the knowledge window (the knowledge file
    of learning runs); both only with every robot's record, else metrics.json says which are missing."""
    recs = got["records"]
    metrics["records"] = {"controllers": [sc.robots[r].name for r in sorted(recs)], "missing": got["missing"]}
    if len(recs) != sc.n_robots:
        return None
    metrics["consensus_spread"] = consensus_spread([recs[r]["W"] for r in range(sc.n_robots)])
    if sc.run.learning == "static" or any(int(recs[r]["acc_count"]) == 0 for r in recs):
        return None
    from ..run import knowledge_from  # (the plant side only: the controller processes start lean)

    W_bar = np.stack([recs[r]["acc_sum"] / int(recs[r]["acc_count"]) for r in range(sc.n_robots)])
    return knowledge_from(sc, W_bar, int(recs[0]["acc_count"]))


def final_state(loop: PlantLoop, recs: dict[int, dict]) -> dict | None:
    """final_state.npz as lockstep writes it (FMU outputs and states, every robot's W^ and beta^, the
    step count), with every robot's record; None otherwise."""
    s = loop.system
    R = s.sc.n_robots
    if len(recs) != R:
        return None
    final = {"k": np.array(loop.clock.steps_done), "y": s.y.copy(), "W": np.stack([recs[r]["W"] for r in range(R)]),
             "beta": np.stack([recs[r]["beta"] for r in range(R)])}
    for r, p in enumerate(s.plants):
        final[f"fmu_state_{r}"] = np.frombuffer(p.get_state_bytes(), dtype=np.uint8)
    return final


def controller_events(sc: Scenario, controllers: dict[int, dict]) -> list[tuple[float, str, str]]:
    """The controllers' node events as lockstep lists them: (t, "controller:NAME: text", level)."""
    dt = sc.run.dt
    out = [(round(int(k) * dt, 9), f"controller:{sc.robots[r].name}: {text}", level)
           for r, cs in sorted(controllers.items()) for k, text, level in cs.get("events", [])]
    out += [(float(t), text, level) for cs in controllers.values() for t, text, level in cs.get("fault_events", [])]
    return out


def realtime_fault_report(loop: PlantLoop, controllers: dict[int, dict], events: list) -> dict:
    """metrics.json "faults" with lockstep's keys (`System.fault_report`): what every process
    injected (added up), the plant bridge's reactions, each controller's, the events."""
    s = loop.system
    sc = s.sc
    injected: dict = {}
    if faults_of(sc).injects:
        reps = [loop.clock.faults.report()] if isinstance(loop.clock, FaultWallClock) else []
        injected = merge_reports(reps + [cs.get("faults_injected", {}) for cs in controllers.values()])
    return {
        "injected": injected,
        "plant": s.bridge.report(),
        "controllers": {sc.robots[r].name: cs["fault_counts"] for r, cs in sorted(controllers.items())
                        if "fault_counts" in cs},
        "weight_frames_not_neighbour": sum(int(cs.get("weight_frames_not_neighbour", 0)) for cs in controllers.values()),
        "neighbour_timeout_s": s.timing.neighbour_timeout_steps * sc.run.dt,
        "events": [{"t": t, "level": lv, "text": text} for t, text, lv in events[:1000]],
        "events_total": len(events) + s.bridge.events_dropped,
    }


def run_plant_process(sc: Scenario, bus_url: str, out_dir: str | Path | None = None, *, progress: bool = False,
                      start_timeout: float = 10.0) -> dict:
    """`wmr-cosim plant`: the plant FMUs and their bus bridge on `bus_url`, controllers elsewhere."""
    if out_dir is None:
        return _run_plant(sc, bus_url, None, progress=progress, start_timeout=start_timeout)
    out_dir = Path(out_dir)
    parse_bus_url(bus_url)
    with run_lock(out_dir):
        stage = stage_dir(out_dir)
        try:
            m = _run_plant(sc, bus_url, stage, progress=progress, start_timeout=start_timeout)
            commit(stage, out_dir, run_files(sc))
        except BusLost as exc:
            if not exc.written:
                shutil.rmtree(stage, ignore_errors=True)
                raise
            commit(stage, out_dir, run_files(sc))  # what was recorded, marked incomplete
            raise _incomplete(exc, out_dir) from None
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return m


def _incomplete(exc: BusLost, out_dir: Path) -> BusLost:
    """The same one line, saying where the incomplete run directory is."""
    new = BusLost(f"{exc}; {out_dir} holds the {exc.steps} steps done, marked incomplete", steps=exc.steps)
    new.written = True
    new.metrics = getattr(exc, "metrics", None)
    return new


# ---------------------------------------------------------------------------------------
# all in one: `wmr-cosim run --realtime`


