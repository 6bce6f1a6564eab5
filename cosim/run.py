"""One run of a scenario into a run directory.

DIR/
    trace.rrd                Rerun recording with its default blueprint
    metrics.json             see cosim.metrics
    bus.log                  candump log of every frame on the bus (sim-time stamps)
    scenario.resolved.toml   the scenario with every default filled in
    trace.npz                the numpy trace (for reports and plots; no pickle)
    orbits.npz               NN inputs X and true f over the last 10 % (offline approximation checks)
    knowledge.npz + .json    learning runs: W_bar over the knowledge window

Files are written into a staging directory beside DIR and moved in only when the run
has finished, so an interrupted or failed run never leaves files that look complete.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from controller import Knowledge, load_knowledge, save_knowledge

from .master import Cosimulation
from .metrics import cosim_metrics, write_json_atomic
from .recorder import write_rrd
from .scenario import Scenario

RUN_FILES = ("trace.rrd", "metrics.json", "bus.log", "scenario.resolved.toml", "trace.npz", "orbits.npz",
             "knowledge.npz", "knowledge.json")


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


def run_scenario(sc: Scenario, out_dir: str | Path, *, progress: bool = False, fmu_path=None,
                 knowledge: Knowledge | None = None) -> dict:
    """Run `sc` (lockstep) and write its run directory; returns the metrics."""
    out_dir = Path(out_dir)
    if sc.run.learning == "static" and knowledge is None:
        knowledge = load_knowledge(sc.run.knowledge, expect_grid=sc.controller.rbf, expect_robots=sc.n_robots)
    stage = _stage(out_dir)
    try:
        log = stage / sc.bus.log if sc.bus.log else None
        with Cosimulation(sc, fmu_path=fmu_path, knowledge=knowledge, log_path=log, progress=progress) as sim:
            sim.run()
            metrics = cosim_metrics(sim)
            trace = sim.trace.truncated()
            n = trace.n
            tail = trace.t >= trace.t[-1] - 0.1 * sc.run.duration if n else np.zeros(0, bool)
            orbits = {"X": sim.X_rec[:, :n][:, tail], "f": trace.f[:, tail]}
            kn = knowledge_of(sim) if sc.run.learning != "static" else None
        trace.save_npz(stage / "trace.npz")
        np.savez_compressed(stage / "orbits.npz", **orbits)
        write_rrd(trace, stage / "trace.rrd", bounds=sc.controller.l_e, recording_id=f"{sc.run.name}-{sc.sha256()[:12]}")
        sc.dump_resolved(stage / "scenario.resolved.toml")
        if kn is not None:
            save_knowledge(stage / "knowledge", kn)
            metrics["knowledge"] = {"file": "knowledge.npz", "window": list(kn.window), "samples": kn.samples}
        write_json_atomic(stage / "metrics.json", metrics)
        _commit(stage, out_dir)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return metrics
