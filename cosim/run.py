"""One run of a scenario into a run directory.

DIR/
    trace.rrd                Rerun recording with its default blueprint
    metrics.json             see cosim.metrics
    bus.log                  candump log of every frame on the bus (sim-time stamps)
    scenario.resolved.toml   the scenario with every default filled in
    trace.npz                the numpy trace (for reports and plots; no pickle)
    orbits.npz               NN inputs X and true f over the last 10 % (offline approximation checks)
    knowledge.npz + .json    learning runs: W_bar over the knowledge window
    final_state.npz          the state at the end: FMU outputs y (R, 9) and serialized FMU
                             states, weights W (R, N, 2), beta (R, 2), step k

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
import fcntl
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from wmr_cosim.controller import Knowledge, load_knowledge, save_knowledge

from .master import Cosimulation
from .metrics import cosim_metrics, write_json_atomic
from .recorder import write_rrd
from .scenario import Scenario

RUN_FILES = ("trace.rrd", "metrics.json", "bus.log", "scenario.resolved.toml", "trace.npz", "orbits.npz",
             "knowledge.npz", "knowledge.json", "final_state.npz")


def fit_window(sc: Scenario) -> Scenario:
    """If the knowledge window does not fit the duration, use the last 10 % of the run."""
    t1, t2 = sc.run.knowledge_window
    if t2 > sc.run.duration + 1e-9:
        d = sc.run.duration
        return sc.with_overrides({"run.knowledge_window": [0.9 * d, d]})
    return sc


def _stage(out_dir: Path) -> Path:
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))


def _commit(stage: Path, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES:
        old = out_dir / name
        if old.exists():
            old.unlink()
    for f in stage.iterdir():
        if f.name not in RUN_FILES:
            continue  # checkpoint files
        f.chmod(0o644)  # temp files are created 0600
        os.replace(f, out_dir / f.name)
    shutil.rmtree(stage, ignore_errors=True)


def knowledge_of(sim: Cosimulation) -> Knowledge | None:
    accs = [n.acc for n in sim.nodes]
    if any(a is None or a.count == 0 for a in accs):
        return None
    sc = sim.sc
    return Knowledge(W_bar=np.stack([a.mean() for a in accs]), robots=sc.names, grid=sc.controller.rbf,
                     window=tuple(sc.run.knowledge_window), samples=int(accs[0].count),
                     scenario={"name": sc.run.name, "sha256": sc.sha256()}, learning=sc.run.learning,
                     freeze_beta=bool(sc.controller.freeze_beta))


def _finish(sim: Cosimulation, sc: Scenario, stage: Path, out_dir: Path) -> dict:
    """Write the run files of a finished co-simulation into `stage`, then move them into `out_dir`."""
    metrics = cosim_metrics(sim)
    trace = sim.trace.truncated()
    n = trace.n
    tail = trace.t >= trace.t[-1] - 0.1 * sc.run.duration if n else np.zeros(0, bool)
    orbits = {"X": sim.X_rec[:, :n][:, tail], "f": trace.f[:, tail]}
    kn = knowledge_of(sim) if sc.run.learning != "static" else None
    final = {"k": np.array(sim.k), "y": sim.y.copy(), "W": np.stack([nd.ctrl.W for nd in sim.nodes]),
             "beta": np.stack([nd.ctrl.beta for nd in sim.nodes])}
    for r, p in enumerate(sim.plants):
        final[f"fmu_state_{r}"] = np.frombuffer(p.get_state_bytes(), dtype=np.uint8)
    extras = sim.fault_series()
    events = sim.all_events()
    sim.close()
    trace.save_npz(stage / "trace.npz")
    np.savez_compressed(stage / "orbits.npz", **orbits)
    with open(stage / "final_state.npz", "wb") as fh:
        np.savez(fh, **final)
    write_rrd(trace, stage / "trace.rrd", bounds=sc.controller.l_e, recording_id=f"{sc.run.name}-{sc.sha256()[:12]}",
              extra_scalars=extras, events=events)
    sc.dump_resolved(stage / "scenario.resolved.toml")
    if kn is not None:
        save_knowledge(stage / "knowledge", kn)
        metrics["knowledge"] = {"file": "knowledge.npz", "window": list(kn.window), "samples": kn.samples}
    write_json_atomic(stage / "metrics.json", metrics)
    _commit(stage, out_dir)
    return metrics


def _lock(stage: Path):
    """Hold DIR/checkpoint/lock for the life of this process's run (released by the kernel on a kill)."""
    from .checkpoint import CheckpointError

    fh = open(stage / "lock", "a+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise CheckpointError(f"{stage.parent}: another process is running or resuming this run") from None
    return fh


def run_scenario(sc: Scenario, out_dir: str | Path, *, progress: bool = False, fmu_path=None,
                 knowledge: Knowledge | None = None, checkpoint_every: float | None = None) -> dict:
    """Run `sc` (lockstep) and write its run directory; returns the metrics.

    `checkpoint_every` (simulated seconds): stage in DIR/checkpoint/ and save the state
    there that often, so that `resume_run(DIR)` can continue after a crash or kill.
    """
    out_dir = Path(out_dir)
    if sc.run.learning == "static" and knowledge is None:
        knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    if checkpoint_every is not None:
        return _run_checkpointed(sc, out_dir, checkpoint_every, progress=progress, fmu_path=fmu_path,
                                 knowledge=knowledge)
    stage = _stage(out_dir)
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
    from .checkpoint import CheckpointError, Checkpointer, checkpoint_dir

    if not (every_s > 0 and np.isfinite(every_s)):
        raise CheckpointError(f"--checkpoint-every: must be > 0 s, got {every_s!r}")
    if sc.bus.log and not sc.bus.log.lower().endswith(".log"):
        raise CheckpointError(f"bus.log: checkpoints need a candump .log (or no log), not {sc.bus.log!r}")
    every = max(1, int(round(every_s / sc.run.dt)))
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = checkpoint_dir(out_dir)
    stage.mkdir(exist_ok=True)
    lock = _lock(stage)
    try:
        for f in stage.iterdir():  # an older, abandoned checkpoint of this directory
            if f.name != "lock":
                f.unlink() if f.is_file() else shutil.rmtree(f, ignore_errors=True)
        for name in RUN_FILES:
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
    from .checkpoint import CheckpointError, Checkpointer, load_state_file, read_pointer
    from .scenario import load_scenario

    out_dir = Path(out_dir)
    stage, ptr = read_pointer(out_dir)
    lock = _lock(stage)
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
