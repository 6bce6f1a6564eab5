"""One run of a scenario into a run directory (the files and the swap: `cosim.records.rundir`).

Before anything is simulated, DIR is checked (`rundir.check_output`: not a file, not a
dangling symlink, a name the staging directory fits beside, a writable parent, no file in it
that no run wrote, none of the run's inputs in it, enough free space) and locked. Files are
written into a staging directory beside DIR; when the run has finished, the stage and DIR
are swapped as directories (`rundir.commit`), so DIR holds the old run or the new one,
whole, whatever happens, and an interrupted or failed run never leaves files that look
complete. A full disk is a `StorageError` (one line, exit 3), the old results untouched.

With checkpoints (``run_scenario(..., checkpoint_every=S)``, CLI ``--checkpoint-every``)
the state is saved in DIR/checkpoint/ every S simulated seconds (see `cosim.checkpoint`);
`resume_run(DIR)` (``wmr-cosim resume DIR``) continues from the last checkpoint after a
crash or kill. DIR keeps its previous results until the run completes; then the run is
swapped in like any other, and the old DIR, checkpoint included, removed: a finished run
always supersedes the checkpoint.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path

import numpy as np
from wmr_cosim.bus.log import APPENDABLE, log_suffix
from wmr_cosim.controller import Knowledge, load_knowledge

from wmr_cosim.leanimport import prefetch
from wmr_cosim.timebase import period_steps

from .checkpoint import (
    Checkpointer,
    CheckpointError,
    checkpoint_dir,
    load_state_file,
    read_pointer,
    verify_log_prefix,
)
from .step.lockstep import Cosimulation
from .records.metrics import (
    bus_metrics,
    consensus_spread,
    robot_metrics,
    run_metrics,
)
from .records.rundir import (
    STORAGE_ERRNOS,
    check_output,
    commit,
    lock_dir,
    read_manifest,
    resolve_out,
    run_files,
    run_inputs,
    run_lock,
    stage_dir,
    storage_error,
    write_run_files,
)
from .scenario import Scenario, load_scenario
from .parts import fit_window  # (re-exported: the studies and tests import it from here)


def knowledge_of(sim: Cosimulation) -> Knowledge | None:
    accs = [n.acc for n in sim.nodes]
    if any(a is None or a.count == 0 for a in accs):
        return None
    return knowledge_from(sim.sc, np.stack([a.mean() for a in accs]), int(accs[0].count))


def knowledge_from(sc: Scenario, W_bar: np.ndarray, samples: int) -> Knowledge:
    """The knowledge file's contents: W_bar (robots, N, 2) of a run of `sc` over its knowledge window."""
    return Knowledge(W_bar=W_bar, robots=sc.names, grid=sc.controller.rbf, window=tuple(sc.run.knowledge_window),
                     samples=int(samples), scenario={"name": sc.run.name, "sha256": sc.sha256()},
                     learning=sc.run.learning, freeze_beta=bool(sc.controller.freeze_beta))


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
    bus = bus_metrics(s.sched, s.bridge, sim.rejected_frames(),
                      weight_exchanges=sum(n.counts["weight_exchanges"] for n in nodes),
                      weight_arrays_accepted=int(sum(n.counts["weight_arrays_accepted"] for n in nodes)))
    m = run_metrics(sc, steps=sim.k, dt=sim.dt, robots=robots, consensus=consensus_spread([n.ctrl.W for n in nodes]),
                    bus=bus, wall_s=sim.wall_s, faults=sim.fault_report())
    if s.netfmus:  # [[network_fmus]]: what each Network FMU sent and received (cosim.step.netview)
        m["network_fmus"] = s.netfmus.report()
    return m


def _link_or_copy(src: Path, dst: Path) -> None:
    """`src` (a regular file of the checkpoint, never through a symlink) as `dst` in the stage:
    a hard link (same file system: no copy), else a copy."""
    fd = os.open(src, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    try:
        if not os.path.samestat(os.fstat(fd), os.lstat(src)):
            raise CheckpointError(f"{src}: changed while the run was being finished")
        try:
            os.link(src, dst, follow_symlinks=False)
            return
        except OSError:
            pass
        with os.fdopen(os.dup(fd), "rb") as fi, open(dst, "xb") as fo:
            shutil.copyfileobj(fi, fo, 1 << 20)
    finally:
        os.close(fd)


def _finish(sim: Cosimulation, sc: Scenario, stage: Path | None, out_dir: Path, carry: Path | None = None,
            helper=None) -> dict:
    """Write the run files of a finished co-simulation into `stage` (a new one beside `out_dir` if
    None; `carry`: the checkpoint directory whose bus log and scenario are the run's), then swap
    it in as `out_dir`."""
    s = sim.system
    s.sync_records()
    metrics = lockstep_metrics(sim)
    kn = knowledge_of(sim) if sc.run.learning != "static" else None
    final = {"k": np.array(sim.k), "y": s.y.copy(), "W": np.stack([nd.ctrl.W for nd in s.nodes]),
             "beta": np.stack([nd.ctrl.beta for nd in s.nodes])}
    for r, p in enumerate(s.plants):
        final[f"fmu_state_{r}"] = np.frombuffer(p.get_state_bytes(), dtype=np.uint8)
    orbits = s.sampler.orbits(sc.run.duration)
    extras = s.sampler.fault_series()
    events = sim.all_events()
    trace = s.sampler.trace
    sim.close()
    if stage is None:
        stage = stage_dir(out_dir)
    try:
        if carry is not None:
            for name in (sc.bus.log, "scenario.resolved.toml"):
                if name:
                    _link_or_copy(carry / name, stage / name)
        write_run_files(stage, sc=sc, trace=trace, metrics=metrics, recording_id=f"{sc.run.name}-{sc.sha256()[:12]}",
                        orbits=orbits, final=final, knowledge=kn, extra_scalars=extras, events=events, helper=helper)
        commit(stage, out_dir, run_files(sc), meta={"log_epoch": s.log_epoch})  # the log's time base (bus.logtime)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return metrics


def run_scenario(sc: Scenario, out_dir: str | Path, *, progress: bool = False, fmu_path=None,
                 knowledge: Knowledge | None = None, checkpoint_every: float | None = None, helper=None,
                 parallel_nodes: bool = False) -> dict:
    """Run `sc` (lockstep) and write its run directory; returns the metrics.

    `parallel_nodes`: the controller steps on a second thread (cosim.step.parallel; the same
    results, a second core held while the run goes on).

    `checkpoint_every` (simulated seconds): save the state in DIR/checkpoint/ that often, so
    that `resume_run(DIR)` can continue after a crash or kill. `helper`: a
    `records.rrdhelper.RrdHelper` that writes the recording (else Rerun is imported here, in a
    background thread while the steps run).
    """
    out_dir = Path(out_dir)
    if checkpoint_every is not None:
        if not (checkpoint_every > 0 and np.isfinite(checkpoint_every)):
            raise CheckpointError(f"--checkpoint-every: must be > 0 s, got {checkpoint_every!r}")
        if sc.bus.log and log_suffix(sc.bus.log) not in APPENDABLE:
            raise CheckpointError(f"bus.log: checkpoints need a candump .log or .log.gz (or no log), not {sc.bus.log!r}")
        if sc.bus.topology != "shared":
            raise CheckpointError(f"bus.topology: checkpoints need the one shared bus, not {sc.bus.topology!r}")
    check_output(out_dir, sc=sc, inputs=run_inputs(sc))  # before loading anything big
    if helper is None:
        prefetch(".records.recorder", __package__)  # Rerun's import while the steps run (wmr_cosim.leanimport)
    if sc.run.learning == "static" and knowledge is None:
        knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    with run_lock(out_dir, sc=sc, inputs=run_inputs(sc)) as real:
        if checkpoint_every is not None:
            try:
                return _run_checkpointed(sc, real, checkpoint_every, progress=progress, fmu_path=fmu_path,
                                         knowledge=knowledge, helper=helper, parallel_nodes=parallel_nodes)
            except OSError as exc:
                if exc.errno in STORAGE_ERRNOS:
                    raise storage_error(exc, out_dir, checkpoint=True) from None
                raise
        stage = stage_dir(real)
        try:
            log = stage / sc.bus.log if sc.bus.log else None
            with Cosimulation(sc, fmu_path=fmu_path, knowledge=knowledge, log_path=log, progress=progress,
                              parallel_nodes=parallel_nodes) as sim:
                sim.run()
                metrics = _finish(sim, sc, stage, real, helper=helper)
        except OSError as exc:
            shutil.rmtree(stage, ignore_errors=True)
            if exc.errno in STORAGE_ERRNOS:
                raise storage_error(exc, out_dir) from None
            raise
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
        return metrics


def _run_checkpointed(sc: Scenario, real: Path, every_s: float, *, progress: bool, fmu_path, knowledge,
                      helper=None, parallel_nodes: bool = False) -> dict:
    every = period_steps(every_s, sc.run.dt)
    real.mkdir(exist_ok=True)
    ck = checkpoint_dir(real)
    if os.path.lexists(ck):  # an abandoned checkpoint of an earlier run into DIR: this run supersedes it
        shutil.rmtree(ck)  # (check_output refused a symlink or a file no checkpoint writes in it)
    ck.mkdir()
    base = read_manifest(real)
    lock = lock_dir(ck, str(real), CheckpointError)
    try:
        sc.dump_resolved(ck / "scenario.resolved.toml")
        log = ck / sc.bus.log if sc.bus.log else None
        cp = Checkpointer(ck, every, sc.sha256(), sc.bus.log or None, str(sc.source) if sc.source is not None else None,
                          results=base["run_id"] if base else None)
        with Cosimulation(sc, fmu_path=fmu_path, knowledge=knowledge, log_path=log, progress=progress,
                          parallel_nodes=parallel_nodes) as sim:
            sim.run(checkpoint=cp)
            return _finish(sim, sc, None, real, carry=ck, helper=helper)
    finally:
        lock.close()


def resume_run(out_dir: str | Path, *, progress: bool = False, fmu_path=None) -> tuple[Scenario, dict]:
    """Continue the checkpointed run in `out_dir` from its last checkpoint; returns (scenario, metrics)."""
    out_dir = Path(out_dir)
    read_pointer(out_dir)  # one line for what is not a checkpointed run, before anything is created
    resolve_out(out_dir)
    with run_lock(out_dir) as real:  # (also finishes or undoes a swap a crash interrupted)
        stage, ptr = read_pointer(real)
        try:
            return _resume(out_dir, real, stage, ptr, progress=progress, fmu_path=fmu_path)
        except OSError as exc:
            if exc.errno in STORAGE_ERRNOS:
                raise storage_error(exc, out_dir, checkpoint=True) from None
            raise


def _resume(out_dir: Path, real: Path, stage: Path, ptr: dict, *, progress: bool, fmu_path) -> tuple[Scenario, dict]:
    lock = lock_dir(stage, str(out_dir), CheckpointError)
    try:
        cur = read_manifest(real)
        if (cur["run_id"] if cur else None) != ptr.get("results"):
            when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(cur["finished_unix"])) if cur else "?"
            raise CheckpointError(f"{out_dir}: its results (finished {when}) are newer than its checkpoint; resuming "
                                  f"would replace them (remove {out_dir}/{stage.name} to keep them)")
        scen = stage / ptr["scenario"]
        if scen.is_symlink() or not scen.is_file():
            raise CheckpointError(f"{scen}: missing, or a symlink (checkpoint files are never followed)")
        sc = load_scenario(scen)
        if sc.sha256() != ptr["scenario_sha256"]:
            raise CheckpointError(f"{stage / ptr['scenario']}: scenario differs from the one checkpointed")
        if ptr.get("source"):  # the file the run was started from (resolved files name it)
            sc = dataclasses.replace(sc, source=Path(ptr["source"]))
        if sc.run.n_steps != ptr["steps_total"]:
            raise CheckpointError(f"{stage / 'checkpoint.json'}: step count differs from the scenario's")
        check_output(out_dir, inputs=[i for i in run_inputs(sc) if i[0] == "run.knowledge"], estimate=0)
        state = load_state_file(stage, ptr)
        knowledge = None
        if sc.run.learning == "static":
            knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
        log, log_hash, ident = None, None, None
        if ptr["log"] is not None:
            log = stage / ptr["log"]
            log_hash, ident = verify_log_prefix(stage, ptr)
        ck = Checkpointer(stage, ptr["every_steps"], ptr["scenario_sha256"], ptr["log"], ptr.get("source"),
                          results=ptr.get("results"), log_hash=log_hash)
        with Cosimulation(sc, fmu_path=fmu_path, knowledge=knowledge, log_path=log, progress=progress,
                          log_append=True, log_epoch=ptr.get("log_epoch", 0)) as sim:  # (0: checkpointed before the epoch)
            if sim.logger is not None:
                fs = os.fstat(sim.logger.file.fileno())
                if ident is not None and (fs.st_dev, fs.st_ino) != ident:
                    raise CheckpointError(f"{log}: replaced while resuming; not appending to it")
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
            return sc, _finish(sim, sc, None, real, carry=stage)
    finally:
        lock.close()
