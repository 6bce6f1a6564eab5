"""One run of a scenario into a run directory (the files: `cosim.records.rundir`).

Files are written into a staging directory beside DIR and moved in only when the run
has finished, so an interrupted or failed run never leaves files that look complete.

With checkpoints (``run_scenario(..., checkpoint_every=S)``, CLI ``--checkpoint-every``)
the staging directory is DIR/checkpoint/ instead (see `cosim.checkpoint`): the state
is saved there every S simulated seconds, `resume_run(DIR)` (``wmr-cosim resume DIR``)
continues from the last checkpoint after a crash or kill, and the completed run's files
are moved into DIR as usual and DIR/checkpoint/ removed. Starting a checkpointed run
removes the run files of an earlier run in DIR first, so that a run in progress never
sits beside complete-looking results.
"""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
from wmr_cosim.controller import Knowledge, load_knowledge

from wmr_cosim.timebase import period_steps

from .checkpoint import (
    Checkpointer,
    CheckpointError,
    checkpoint_dir,
    load_state_file,
    read_pointer,
)
from .engine import Cosimulation
from .records.metrics import (
    bus_metrics,
    consensus_spread,
    node_rejects,
    robot_metrics,
    run_metrics,
)
from .records.rundir import (
    commit,
    lock_dir,
    run_files,
    run_lock,
    stage_dir,
    write_run_files,
)
from .scenario import Scenario, load_scenario


def fit_window(sc: Scenario) -> Scenario:
    """If the knowledge window does not fit the duration, use the last 10 % of the run."""
    t1, t2 = sc.run.knowledge_window
    if t2 > sc.run.duration + 1e-9:
        d = sc.run.duration
        return sc.with_overrides({"run.knowledge_window": [0.9 * d, d]})
    return sc


def knowledge_of(sim: Cosimulation) -> Knowledge | None:
    accs = [n.acc for n in sim.nodes]
    if any(a is None or a.count == 0 for a in accs):
        return None
    sc = sim.sc
    return Knowledge(W_bar=np.stack([a.mean() for a in accs]), robots=sc.names, grid=sc.controller.rbf,
                     window=tuple(sc.run.knowledge_window), samples=int(accs[0].count),
                     scenario={"name": sc.run.name, "sha256": sc.sha256()}, learning=sc.run.learning,
                     freeze_beta=bool(sc.controller.freeze_beta))


def lockstep_metrics(sim: Cosimulation) -> dict:
    """metrics.json of a finished (or interrupted) lockstep co-simulation."""
    s = sim.system
    sc, nodes, sampler = sim.sc, s.nodes, s.sampler
    duration = sim.k * sim.dt
    robots = {}
    for r, node in enumerate(nodes):
        robots[sc.robots[r].name] = robot_metrics(
            sampler.trace, r, z_max=node.z_max, violations=node.counts["barrier_violations"], W=node.ctrl.W,
            u_peak=sampler.u_peak[r], i_peak=sampler.i_peak[r], duration=duration,
            u_applied_peak=sampler.u_applied_peak[r], commands_applied=sim.k - int(s.bridge.misses[r]))
    bus = bus_metrics(s.sched, s.bridge, node_rejects(s.cat.rejects.as_dict(), nodes),
                      weight_exchanges=sum(n.counts["weight_exchanges"] for n in nodes),
                      weight_arrays_accepted=int(sum(n.counts["weight_arrays_accepted"] for n in nodes)))
    return run_metrics(sc, steps=sim.k, dt=sim.dt, robots=robots, consensus=consensus_spread([n.ctrl.W for n in nodes]),
                       bus=bus, wall_s=sim.wall_s, faults=s.fault_report())


def _finish(sim: Cosimulation, sc: Scenario, stage: Path, out_dir: Path) -> dict:
    """Write the run files of a finished co-simulation into `stage`, then move them into `out_dir`."""
    s = sim.system
    metrics = lockstep_metrics(sim)
    kn = knowledge_of(sim) if sc.run.learning != "static" else None
    final = {"k": np.array(sim.k), "y": s.y.copy(), "W": np.stack([nd.ctrl.W for nd in s.nodes]),
             "beta": np.stack([nd.ctrl.beta for nd in s.nodes])}
    for r, p in enumerate(s.plants):
        final[f"fmu_state_{r}"] = np.frombuffer(p.get_state_bytes(), dtype=np.uint8)
    orbits = s.sampler.orbits(sc.run.duration)
    extras = s.sampler.fault_series()
    events = s.all_events()
    trace = s.sampler.trace
    sim.close()
    write_run_files(stage, sc=sc, trace=trace, metrics=metrics, recording_id=f"{sc.run.name}-{sc.sha256()[:12]}",
                    orbits=orbits, final=final, knowledge=kn, extra_scalars=extras, events=events)
    commit(stage, out_dir, run_files(sc))
    return metrics


def run_scenario(sc: Scenario, out_dir: str | Path, *, progress: bool = False, fmu_path=None,
                 knowledge: Knowledge | None = None, checkpoint_every: float | None = None) -> dict:
    """Run `sc` (lockstep) and write its run directory; returns the metrics.

    `checkpoint_every` (simulated seconds): stage in DIR/checkpoint/ and save the state
    there that often, so that `resume_run(DIR)` can continue after a crash or kill.
    """
    out_dir = Path(out_dir)
    if sc.run.learning == "static" and knowledge is None:
        knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    with run_lock(out_dir):
        if checkpoint_every is not None:
            return _run_checkpointed(sc, out_dir, checkpoint_every, progress=progress, fmu_path=fmu_path,
                                     knowledge=knowledge)
        stage = stage_dir(out_dir)
        try:
            log = stage / sc.bus.log if sc.bus.log else None
            with Cosimulation(sc, fmu_path=fmu_path, knowledge=knowledge, log_path=log, progress=progress) as sim:
                sim.run()
                metrics = _finish(sim, sc, stage, out_dir)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return metrics


def _run_checkpointed(sc: Scenario, out_dir: Path, every_s: float, *, progress: bool, fmu_path, knowledge) -> dict:
    if not (every_s > 0 and np.isfinite(every_s)):
        raise CheckpointError(f"--checkpoint-every: must be > 0 s, got {every_s!r}")
    if sc.bus.log and not sc.bus.log.lower().endswith(".log"):
        raise CheckpointError(f"bus.log: checkpoints need a candump .log (or no log), not {sc.bus.log!r}")
    every = period_steps(every_s, sc.run.dt)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = checkpoint_dir(out_dir)
    stage.mkdir(exist_ok=True)
    lock = lock_dir(stage, str(out_dir), CheckpointError)
    try:
        for f in stage.iterdir():  # an older, abandoned checkpoint of this directory
            if f.name != "lock":
                f.unlink() if f.is_file() else shutil.rmtree(f, ignore_errors=True)
        for name in run_files(sc):
            if (out_dir / name).exists():
                (out_dir / name).unlink()
        sc.dump_resolved(stage / "scenario.resolved.toml")
        log = stage / sc.bus.log if sc.bus.log else None
        ck = Checkpointer(stage, every, sc.sha256(), sc.bus.log or None,
                          str(sc.source) if sc.source is not None else None)
        with Cosimulation(sc, fmu_path=fmu_path, knowledge=knowledge, log_path=log, progress=progress) as sim:
            sim.run(checkpoint=ck)
            return _finish(sim, sc, stage, out_dir)
    finally:
        lock.close()


def resume_run(out_dir: str | Path, *, progress: bool = False, fmu_path=None) -> tuple[Scenario, dict]:
    """Continue the checkpointed run in `out_dir` from its last checkpoint; returns (scenario, metrics)."""
    out_dir = Path(out_dir)
    stage, ptr = read_pointer(out_dir)
    with run_lock(out_dir):
        return _resume(out_dir, stage, ptr, progress=progress, fmu_path=fmu_path)


def _resume(out_dir: Path, stage: Path, ptr: dict, *, progress: bool, fmu_path) -> tuple[Scenario, dict]:
    lock = lock_dir(stage, str(out_dir), CheckpointError)
    try:
        sc = load_scenario(stage / ptr["scenario"])
        if sc.sha256() != ptr["scenario_sha256"]:
            raise CheckpointError(f"{stage / ptr['scenario']}: scenario differs from the one checkpointed")
        if ptr.get("source"):  # the file the run was started from (resolved files name it)
            sc = dataclasses.replace(sc, source=Path(ptr["source"]))
        if sc.run.n_steps != ptr["steps_total"]:
            raise CheckpointError(f"{stage / 'checkpoint.json'}: step count differs from the scenario's")
        state = load_state_file(stage, ptr)
        knowledge = None
        if sc.run.learning == "static":
            knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
        log = None
        if ptr["log"] is not None:
            log = stage / ptr["log"]
            if not log.is_file() or log.stat().st_size < ptr["log_bytes"]:
                raise CheckpointError(f"{log}: bus log missing or shorter than at the checkpoint")
            with open(log, "r+b") as fh:  # drop what was logged after the checkpoint
                fh.truncate(ptr["log_bytes"])
        ck = Checkpointer(stage, ptr["every_steps"], ptr["scenario_sha256"], ptr["log"], ptr.get("source"))
        with Cosimulation(sc, fmu_path=fmu_path, knowledge=knowledge, log_path=log, progress=progress,
                          log_append=True) as sim:
            try:
                sim.load_state(state)
            except (KeyError, ValueError, TypeError, IndexError) as exc:
                raise CheckpointError(f"{stage / ptr['state']}: state does not fit the scenario "
                                      f"({type(exc).__name__}: {str(exc).splitlines()[0][:80] if str(exc) else ''})") from None
            if sim.logger is not None:
                sim.logger.last_timestamp = ptr["log_last_timestamp"]
            if sim.k != ptr["step"]:
                raise CheckpointError(f"{stage / ptr['state']}: state is for step {sim.k}, pointer says {ptr['step']}")
            sim.run(checkpoint=ck)
            return sc, _finish(sim, sc, stage, out_dir)
    finally:
        lock.close()
